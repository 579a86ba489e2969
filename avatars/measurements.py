"""Body measurements of an avatar, JSON-ready, in metres, m² and m³.

The library stores them in each capture's ``capture.json`` so a subject's timeline can
be compared without loading meshes. Everything is vectorised numpy over the triangles
(about 0.1 s for a 300K-vertex mesh); trimesh's own ``is_watertight`` and ``volume``
give the same figures (the tests check that) but take about 1 s at that size.

Tape-measure figures (inseam, chest / waist / hip girth) come from horizontal
cross-sections of the mesh, located with the skeleton (so only for humanoid skeletons:
VRM names, or ones :func:`motions.mapping.humanoid_map` maps):

- A section at height y is the set of segments where the plane cuts the triangles
  (:func:`horizontal_section`, the same segments as ``trimesh.intersections.mesh_plane``;
  the tests check that). Segments sharing a mesh edge belong to one loop, so loops are
  the connected components of the segment graph: one sparse-graph pass, no per-loop
  Python. A point is inside a loop when a ray from it crosses the loop an odd number of
  times; where loops nest (a mesh assembled from overlapping parts) the outermost one
  enclosing the point counts.
- Girth at height y: the perimeter of the convex hull of the torso loop, the one
  enclosing the torso axis (the spine joints interpolated to y) -- what a tape measure
  laid around the body reads. Where the torso loop also encloses an arm bone (an arm
  touching the torso), the triangles with a vertex skinned mostly to the arm are left out
  of the hull.
- chest: the largest girth between the chest and upperChest joints; waist: the smallest
  between the hips and chest joints; hips: the largest between 2 cm above the crotch and
  half-way from the hips joint to the spine joint. Each band is sampled at 9 heights,
  then 6 more around the best one.
- inseam: floor (lowest vertex) to crotch, the highest y at which the two thigh bones
  still lie in different loops: scanned down from the hips joint in 2 cm steps, then
  bisected to 0.25 mm.

Faces are pre-selected per band, so the ~60 sections cost about 0.1 s at 300K
vertices (all of :func:`measure`: about 0.22 s). trimesh's own ``mesh.section`` gives
the same segments but needs networkx (and shapely for polygons) to split them into
loops, which this project does not depend on.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from .avatar import Avatar

#: The keys :func:`measure` returns, in order.
KEYS = ("height_m", "arm_span_m", "inseam_m", "chest_girth_m", "waist_girth_m", "hip_girth_m",
        "bone_lengths_m", "surface_area_m2", "watertight", "volume_m3", "vertex_count",
        "face_count")

#: The section-based keys (None unless the skeleton is humanoid).
SECTION_KEYS = ("inseam_m", "chest_girth_m", "waist_girth_m", "hip_girth_m")


def measure(avatar: Avatar) -> dict:
    """Measurements of ``avatar`` in its capture frame (+Y up, facing +Z).

    Returns a JSON-ready dict:
        height_m: float, extent of the mesh along y (metres).
        arm_span_m: float, extent of the mesh along x, the character's left-right axis.
        inseam_m, chest_girth_m, waist_girth_m, hip_girth_m: float metres from horizontal
            sections (see the module docstring), or None when the skeleton is not
            humanoid or the section is not found (no crotch, no torso loop).
        bone_lengths_m: {joint name: float}, rest distance of each joint from its
            parent (roots omitted), from ``avatar.skeleton.bone_lengths``.
        surface_area_m2: float, total triangle area.
        watertight: bool, every edge is shared by exactly two triangles.
        volume_m3: float enclosed volume when the mesh is watertight and consistently
            wound (negative if wound inside-out), else None.
        vertex_count, face_count: int.
    """
    mesh = avatar.mesh
    lo, hi = mesh.bounds
    extent = hi - lo
    watertight, consistent = edge_manifold(mesh.faces, mesh.vertex_count)
    area, volume = area_and_volume(mesh.vertices, mesh.faces)
    body = body_measurements(avatar)
    return {
        "height_m": float(extent[1]),
        "arm_span_m": float(extent[0]),
        **body,
        "bone_lengths_m": bone_lengths(avatar),
        "surface_area_m2": area,
        "watertight": watertight,
        "volume_m3": volume if consistent else None,
        "vertex_count": mesh.vertex_count,
        "face_count": mesh.face_count,
    }


def bone_lengths(avatar: Avatar) -> dict[str, float]:
    """{joint name: metres from its parent in the rest pose}, roots omitted."""
    skeleton = avatar.skeleton
    lengths = skeleton.bone_lengths
    return {name: float(lengths[j]) for j, name in enumerate(skeleton.names)
            if skeleton.parents[j] >= 0}


def area_and_volume(vertices: np.ndarray, faces: np.ndarray) -> tuple[float, float]:
    """Total area (m²) and signed enclosed volume (m³) of the triangles ``faces`` (F, 3)
    over ``vertices`` (V, 3) metres.

    The volume (divergence theorem: tetrahedra from the vertex mean to each face) is
    meaningful only for a closed, consistently wound mesh; it is positive when the faces
    wind counter-clockwise seen from outside. Centring on the vertex mean keeps the
    signed sum well conditioned far from the origin. Both figures share one cross
    product per face: ``a . ((b - a) x (c - a)) = a . (b x c)``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    v = v - v.mean(axis=0)
    f = np.asarray(faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e1, e2 = b - a, c - a
    cx = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
    cy = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
    cz = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    area = 0.5 * np.sqrt(cx * cx + cy * cy + cz * cz).sum()
    volume = (a[:, 0] * cx + a[:, 1] * cy + a[:, 2] * cz).sum() / 6.0
    return float(area), float(volume)


def edge_manifold(faces: np.ndarray, vertex_count: int) -> tuple[bool, bool]:
    """(watertight, watertight and consistently wound) for triangles ``faces`` (F, 3).

    Watertight: every undirected edge belongs to exactly two triangles. Consistently
    wound: in addition the two triangles traverse their shared edge in opposite
    directions. One sort of the 3F directed edges decides both.
    """
    f = np.asarray(faces, dtype=np.int64)
    a = f.reshape(-1)
    b = f[:, [1, 2, 0]].reshape(-1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    # Key: undirected edge in the high bits, direction in the lowest bit.
    keys = np.sort((lo * vertex_count + hi) * 2 + (a > b))
    if len(keys) % 2:
        return False, False
    edge = keys >> 1
    first, second = edge[0::2], edge[1::2]
    paired = np.array_equal(first, second)
    watertight = bool(paired and np.all(first[1:] != second[:-1]))
    consistent = watertight and bool(np.all(keys[0::2] != keys[1::2]))
    return watertight, consistent


# --------------------------------------------------------------------------- sections

#: Metres: coarse step of the crotch scan, and the bisection's final bracket.
CROTCH_STEP_M = 0.02
CROTCH_TOLERANCE_M = 0.00025
#: Heights sampled per girth band, then refined around the best one.
BAND_SAMPLES = 9
BAND_REFINE = 6
#: Metres above the crotch where the hip band starts (the section surely holds both thighs).
HIP_BAND_ABOVE_CROTCH_M = 0.02

_TORSO_CHAIN = ("hips", "spine", "chest", "upperChest", "neck", "head")
_ARM_CHAINS = tuple((f"{s}UpperArm", f"{s}LowerArm", f"{s}Hand") for s in ("left", "right"))
_LEG_BONES = tuple(f"{s}{p}" for s in ("left", "right") for p in ("UpperLeg", "LowerLeg"))
_BONES = _TORSO_CHAIN + tuple(b for c in _ARM_CHAINS for b in c) + _LEG_BONES


class Section:
    """The horizontal cross-section of a mesh at height ``y``.

    segments: (S, 2, 2) float64, each segment's two end points as (x, z).
    loops: (S,) int, the loop (connected component of segments sharing mesh edges) of
        each segment; ``loop_count`` loops in all.
    faces: (S, 3) the vertex indices of the triangle each segment cuts.
    """

    __slots__ = ("y", "segments", "loops", "loop_count", "faces")

    def __init__(self, y: float, segments: np.ndarray, loops: np.ndarray, loop_count: int,
                 faces: np.ndarray):
        self.y, self.segments, self.loops, self.loop_count = y, segments, loops, loop_count
        self.faces = faces

    def enclosing(self, points: np.ndarray) -> np.ndarray:
        """(P,) the outermost loop enclosing each (x, z) point of ``points`` (P, 2), or -1.

        Crossing parity of a ray along +x per loop; among nested loops enclosing a point
        the one with the widest bounding box wins."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out = np.full(len(pts), -1, dtype=np.int64)
        if self.loop_count == 0 or len(pts) == 0:
            return out
        a, b = self.segments[:, 0], self.segments[:, 1]
        px, pz = pts[:, 0:1], pts[:, 1:2]
        straddle = (a[:, 1] > pz) != (b[:, 1] > pz)                       # (P, S)
        dz = np.where(b[:, 1] == a[:, 1], 1.0, b[:, 1] - a[:, 1])
        x_cross = a[:, 0] + (pz - a[:, 1]) * (b[:, 0] - a[:, 0]) / dz
        crosses = straddle & (px < x_cross)
        n = self.loop_count
        flat = (np.arange(len(pts))[:, None] * n + self.loops[None, :])[crosses]
        inside = (np.bincount(flat, minlength=len(pts) * n).reshape(len(pts), n) % 2) == 1
        count = inside.sum(axis=1)
        if count.max() > 1:  # nested loops: prefer the widest
            inside = np.where(inside, self._loop_sizes()[None, :], -1.0)
        return np.where(count > 0, np.argmax(inside, axis=1), -1)

    def _loop_sizes(self) -> np.ndarray:
        p = self.segments.reshape(-1, 2)
        lab = np.repeat(self.loops, 2)
        n = self.loop_count
        lo = np.full((n, 2), np.inf)
        hi = np.full((n, 2), -np.inf)
        np.minimum.at(lo, lab, p)
        np.maximum.at(hi, lab, p)
        return np.prod(hi - lo, axis=1)

    def points(self, loop: int, keep: np.ndarray | None = None) -> np.ndarray:
        """(N, 2) the (x, z) first end points of the segments of one loop (of a closed
        loop, every point once); keep: (S,) bool, only those segments."""
        mask = self.loops == loop
        if keep is not None:
            mask &= keep
        return self.segments[mask, 0]

    def hull_perimeter(self, loop: int, keep: np.ndarray | None = None) -> float:
        """Perimeter (metres) of the convex hull of one loop: its tape-measure girth."""
        return convex_hull_perimeter(self.points(loop, keep))


def convex_hull_perimeter(points: np.ndarray) -> float:
    """Perimeter of the convex hull of 2-D ``points`` (N, 2); 0 when degenerate."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(p) < 3:
        return float(2 * np.linalg.norm(p[-1] - p[0])) if len(p) == 2 else 0.0
    from scipy.spatial import ConvexHull, QhullError

    try:
        ring = p[ConvexHull(p).vertices]
    except QhullError:  # all points on a line (or one point): twice their extent
        return float(2 * np.linalg.norm(p.max(0) - p.min(0)))
    return float(np.linalg.norm(ring - np.roll(ring, 1, axis=0), axis=1).sum())


class _Slicer:
    """Horizontal sections of one triangle mesh; :meth:`band` keeps only the faces that
    reach into a height range, so many sections of one band cost little."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, ymin=None, ymax=None):
        self.v = vertices
        self.f = faces
        if ymin is None or ymax is None:
            vy = vertices[:, 1]
            y0, y1, y2 = vy[faces[:, 0]], vy[faces[:, 1]], vy[faces[:, 2]]
            ymin = np.minimum(np.minimum(y0, y1), y2)
            ymax = np.maximum(np.maximum(y0, y1), y2)
        self.ymin, self.ymax = ymin, ymax

    def band(self, lo: float, hi: float) -> _Slicer:
        keep = np.flatnonzero((self.ymax > lo) & (self.ymin <= hi))
        return _Slicer(self.v, self.f[keep], self.ymin[keep], self.ymax[keep])

    def section(self, y: float) -> Section:
        """The section at height ``y``. A vertex exactly at ``y`` counts as below the
        plane (symbolic perturbation), so every cut face yields exactly one segment."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        cut = np.flatnonzero((self.ymin <= y) & (self.ymax > y))
        if len(cut) == 0:
            return Section(y, np.zeros((0, 2, 2)), np.zeros(0, np.int64), 0,
                           np.zeros((0, 3), np.int64))
        f = self.f[cut]
        above = self.v[f, 1] > y                                       # (k, 3)
        crossing = above != np.roll(above, -1, axis=1)                 # edge i: vertex i -> i+1
        skip = np.argmin(crossing, axis=1)                             # the one uncut edge
        rows = np.arange(len(f))
        ends = []
        keys = []
        n_v = len(self.v)
        for k in (1, 2):
            e = (skip + k) % 3
            i0, i1 = f[rows, e], f[rows, (e + 1) % 3]
            p, q = self.v[i0], self.v[i1]
            t = (y - p[:, 1]) / (q[:, 1] - p[:, 1])
            ends.append(np.stack([p[:, 0] + t * (q[:, 0] - p[:, 0]),
                                  p[:, 2] + t * (q[:, 2] - p[:, 2])], axis=1))
            keys.append(np.minimum(i0, i1).astype(np.int64) * n_v + np.maximum(i0, i1))
        segments = np.stack(ends, axis=1)
        uniq, node = np.unique(np.concatenate(keys), return_inverse=True)
        a, b = node[:len(f)], node[len(f):]
        graph = coo_matrix((np.ones(len(f)), (a, b)), shape=(len(uniq), len(uniq)))
        count, label = connected_components(graph, directed=False)
        return Section(y, segments, label[a].astype(np.int64), int(count), f)


def horizontal_section(vertices: np.ndarray, faces: np.ndarray, y: float) -> Section:
    """The cross-section of the triangles ``faces`` over ``vertices`` (V, 3) by the plane
    at height ``y`` (normal +Y), as segments grouped into loops."""
    v = np.asarray(vertices, dtype=np.float64)
    return _Slicer(v, np.asarray(faces, dtype=np.int64)).section(float(y))


def vrm_joints(avatar: Avatar) -> dict[str, int] | None:
    """{VRM bone: joint index} for every VRM bone the skeleton has (shoulders, feet
    and toes too), or None when it is not humanoid."""
    from motions.humanoid import REQUIRED_BONES
    from motions.mapping import VRM_BONES, MappingError, humanoid_map

    index = avatar.skeleton.index
    if REQUIRED_BONES <= set(index):
        return {b: index[b] for b in VRM_BONES if b in index}
    try:
        return {b: index[j] for b, j in humanoid_map(avatar.skeleton).items()}
    except MappingError:
        return None


def humanoid_joints(avatar: Avatar) -> dict[str, int] | None:
    """{VRM bone: joint index} for the humanoid bones the skeleton has, or None when it is
    not humanoid (neither VRM-named nor mapped by :func:`motions.mapping.humanoid_map`)."""
    from motions.humanoid import REQUIRED_BONES
    from motions.mapping import MappingError, humanoid_map

    skeleton = avatar.skeleton
    index = skeleton.index
    if REQUIRED_BONES <= set(index):
        return {b: index[b] for b in _BONES if b in index}
    try:
        mapping = humanoid_map(skeleton)
    except MappingError:
        return None
    return {b: index[j] for b, j in mapping.items() if b in _BONES}


def bind_positions(avatar: Avatar) -> np.ndarray:
    """(J, 3) where the joints were when the mesh was bound (from the inverse bind
    matrices), in the mesh's frame; the rest pose when those are unusable."""
    try:
        bind = np.linalg.inv(avatar.mesh.inverse_bind.astype(np.float64))[:, :3, 3]
    except np.linalg.LinAlgError:
        return np.asarray(avatar.skeleton.rest_positions)
    return bind if np.isfinite(bind).all() else np.asarray(avatar.skeleton.rest_positions)


def _on_chain(chain: list[np.ndarray], y: float) -> np.ndarray:
    """(x, z) of the polyline ``chain`` at height ``y`` (clamped to its end joints)."""
    pts = np.asarray(chain)
    order = np.argsort(pts[:, 1], kind="stable")
    ys, xs, zs = pts[order, 1], pts[order, 0], pts[order, 2]
    return np.array([np.interp(y, ys, xs), np.interp(y, ys, zs)])


def _bone_crossings(chains, y: float) -> np.ndarray:
    """(P, 2) the (x, z) points where the bones of ``chains`` pass height ``y``."""
    out = []
    for chain in chains:
        for a, b in zip(chain[:-1], chain[1:]):
            lo, hi = min(a[1], b[1]), max(a[1], b[1])
            if lo <= y <= hi and hi > lo:
                t = (y - a[1]) / (b[1] - a[1])
                p = a + t * (b - a)
                out.append((p[0], p[2]))
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


class _Body:
    """The avatar's mesh and humanoid joints, with the section probes of :func:`body_measurements`."""

    def __init__(self, avatar: Avatar, bones: dict[str, int]):
        mesh = avatar.mesh
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        self.mesh = mesh
        self.slicer = _Slicer(vertices, np.asarray(mesh.faces, dtype=np.int64))
        self.floor = float(vertices[:, 1].min())
        pos = bind_positions(avatar)
        self.j = {b: pos[i] for b, i in bones.items()}
        self.torso = [self.j[n] for n in _TORSO_CHAIN if n in self.j]
        self.arms = [[self.j[n] for n in chain if n in self.j] for chain in _ARM_CHAINS]
        for arm in self.arms:  # the hand reaches on past its joint by about half its forearm
            if len(arm) >= 2:
                arm.append(arm[-1] + 0.5 * (arm[-1] - arm[-2]))
        self.legs = [[self.j[f"{s}UpperLeg"], self.j[f"{s}LowerLeg"]] for s in ("left", "right")]
        self._arm_roots = [bones[b] for b in ("leftUpperArm", "rightUpperArm")]
        self._skeleton = avatar.skeleton
        self._arm_vertex = None

    @property
    def arm_vertex(self) -> np.ndarray:
        """(V,) bool: the vertex's strongest influence is an arm joint (upper arm or below)."""
        if self._arm_vertex is None:
            parents = self._skeleton.parents
            arm = np.zeros(len(parents), bool)
            arm[self._arm_roots] = True
            for j in range(len(parents)):  # topological order: parents come first
                if parents[j] >= 0 and arm[parents[j]]:
                    arm[j] = True
            w = self.mesh.weights
            strongest = self.mesh.joints[np.arange(len(w)), np.argmax(w, axis=1)]
            self._arm_vertex = arm[strongest.astype(np.int64)]
        return self._arm_vertex

    def y(self, bone: str) -> float:
        return float(self.j[bone][1])

    def girth(self, slicer: _Slicer, y: float) -> float | None:
        """Tape-measure girth of the torso at height ``y``, or None (no torso loop there).
        Where an arm touches the torso (its bone lies inside the torso loop), the
        triangles with a vertex skinned mostly to the arm are left out of the hull."""
        sec = slicer.section(y)
        probes = np.concatenate([_on_chain(self.torso, y)[None], _bone_crossings(self.arms, y)])
        loops = sec.enclosing(probes)
        torso = loops[0]
        if torso < 0:
            return None
        if np.any(loops[1:] == torso):  # an arm touches the torso: leave out its triangles
            keep = ~self.arm_vertex[sec.faces].any(axis=1)
            if not np.any(keep & (sec.loops == torso)):
                return None
            return sec.hull_perimeter(torso, keep)
        return sec.hull_perimeter(torso)

    def legs_apart(self, slicer: _Slicer, y: float) -> bool:
        sec = slicer.section(y)
        left, right = sec.enclosing(np.stack([_on_chain(leg, y) for leg in self.legs]))
        return bool(left >= 0 and right >= 0 and left != right)

    def crotch(self) -> float | None:
        """Height of the crotch: the highest y where the thighs are in separate loops."""
        knee = max(self.y("leftLowerLeg"), self.y("rightLowerLeg"))
        top = max(self.y("hips"), self.y("leftUpperLeg"), self.y("rightUpperLeg"))
        if not top > knee:
            return None
        slicer = self.slicer.band(knee - 1e-6, top)
        heights = np.arange(top, knee, -CROTCH_STEP_M)
        above = None
        for y in heights:
            if self.legs_apart(slicer, y):
                break
            above = y
        else:
            return None
        if above is None:  # apart even at the hips joint: no crotch below it
            return None
        lo, hi = float(y), float(above)
        while hi - lo > CROTCH_TOLERANCE_M:
            mid = 0.5 * (lo + hi)
            if self.legs_apart(slicer, mid):
                lo = mid
            else:
                hi = mid
        return lo

    def band_extreme(self, lo: float, hi: float, largest: bool) -> float | None:
        """The largest (or smallest) torso girth between heights ``lo`` and ``hi``."""
        if not hi > lo:
            return None
        slicer = self.slicer.band(lo, hi)
        ys = np.linspace(lo, hi, BAND_SAMPLES)
        values = [self.girth(slicer, y) for y in ys]
        found = [(g, y) for g, y in zip(values, ys) if g is not None]
        if not found:
            return None
        pick = max if largest else min
        best, y_best = pick(found)
        step = ys[1] - ys[0]
        for y in np.linspace(y_best - step, y_best + step, BAND_REFINE + 2)[1:-1]:
            if lo <= y <= hi and y != y_best:
                g = self.girth(slicer, y)
                if g is not None:
                    best = pick(best, g)
        return float(best)


def body_measurements(avatar: Avatar) -> dict:
    """{"inseam_m", "chest_girth_m", "waist_girth_m", "hip_girth_m"}: metres, or None each
    when the skeleton is not humanoid or the section is not found (module docstring)."""
    out = dict.fromkeys(SECTION_KEYS)
    bones = humanoid_joints(avatar)
    if bones is None:
        return out
    body = _Body(avatar, bones)
    joints = body.j
    crotch = body.crotch()
    if crotch is not None:
        out["inseam_m"] = crotch - body.floor
    hips, spine = body.y("hips"), body.y("spine")
    chest = body.y("chest") if "chest" in joints else spine + 0.4 * (_top(joints) - spine)
    upper = body.y("upperChest") if "upperChest" in joints else chest + 0.5 * (_top(joints) - chest)
    out["chest_girth_m"] = body.band_extreme(chest, upper, largest=True)
    out["waist_girth_m"] = body.band_extreme(hips, chest, largest=False)
    hip_lo = (crotch + HIP_BAND_ABOVE_CROTCH_M if crotch is not None
              else min(body.y("leftUpperLeg"), body.y("rightUpperLeg")))
    out["hip_girth_m"] = body.band_extreme(hip_lo, hips + 0.5 * (spine - hips), largest=True)
    return out


def _top(joints: Mapping[str, np.ndarray]) -> float:
    """Height of the neck joint, else the head joint."""
    return float(joints["neck"][1] if "neck" in joints else joints["head"][1])
