"""Skinning weights on the original mesh: bone heat and geodesic voxel binding.

Bones. Every joint of the fitted skeleton owns one or more segments: one to each of
its children, and for the end joints (head, hands, toes) one to the landmark they
point at (top of the head, fingertip, toe tip). A vertex weighted to a joint moves
with that joint's transform.

Bone heat (Baran & Popovic 2007). For each joint i solve
``(K + M H) w_i = M H p_i`` with ``K = -L`` the cotangent Laplacian (stiffness
matrix), ``M`` the lumped vertex areas (so the system is the area-weighted
``(-Delta + H) w = H p``), ``H = c / d^2`` with ``d`` the distance from the vertex to
its nearest *visible* bone (the segment from the vertex to the bone stays inside the
voxel volume; "nearest" measured to the limb's surface, ``WeightSettings.radius_share``)
and ``p_i`` marking the vertices whose nearest visible bone is ``i``.
One sparse factorisation, one back-substitution per joint (all joints at once as a
matrix right-hand side). The factorisation's fill-in grows faster than the vertex
count (Pinocchio spends 95 of its 106 s there at 334K vertices), so above
``max_solve_vertices`` the system is solved on a clustered copy of the mesh and the
weights are carried back to every vertex by inverse-distance interpolation from the
nearest coarse vertices of the same surface region.

Geodesic voxel binding (Dionne & de Lasa 2013). Geodesic distances through the
voxel volume (Dijkstra on the 26-connected voxel graph) from the voxels each joint's
segments pass through; weight ``1 / ((1 - a) d + a d^2)^2`` with ``d`` in voxels and
falloff ``a`` (default 0.2), measured beyond the vertex's nearest bone (the
path in to the bone, the limb's radius, would otherwise flatten the falloff on thick
limbs); each vertex reads the distances of its voxel (the
nearest inside voxel for vertices outside the volume, so disconnected pieces such as
buttons, hair or a prop are weighted from the volume too).

For both, the arms' weights then fade out between 1 and 2 arm radii from the arm's
bones (``WeightSettings.arm_envelope``, :func:`limb_envelope`): a close arm's weights
otherwise spread down the torso's side, which then follows the arm when it rises.

Both keep the 4 largest influences per vertex, renormalised
(:func:`avatars.mesh.normalize_weights`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import linalg as sla
from scipy.spatial import cKDTree

from avatars.mesh import INFLUENCES, normalize_weights

from .voxelgraph import VoxelGraph
from .voxels import VoxelGrid


class WeightError(ValueError):
    """Skinning weights cannot be computed (bad mesh, no bones)."""


@dataclass(frozen=True)
class WeightSettings:
    """Settings of :func:`compute_weights`.

    method: "heat" (bone heat, default) or "geodesic" (voxel geodesic binding).
    heat_c: the constant c of H = c / d^2. Pinocchio uses 1; the heat then spreads
        over about the distance to the bone, and the neck's heat reaches most of the
        head (MakeHuman's own weights: influence sets matched at 67 % precision). 8
        shortens the spread by sqrt(8) (89 % precision, 90 % recall) and still blends
        smoothly across every joint.
    max_solve_vertices: above this the heat system is solved on a clustered mesh of
        about this many vertices and interpolated back.
    falloff: geodesic binding's alpha.
    beyond_nearest: measure each bone's geodesic distance beyond the vertex's nearest
        bone's, not from the bone itself. Dionne & de Lasa's distance from the bone
        includes, for every bone alike, the way from the vertex in to its own bone: the
        limb's radius, which flattens the falloff on a thick limb (the thigh blends
        with the pelvis and the shank across its whole width: MakeHuman's influence
        sets matched at 77 % precision, and the jump's deepest crouch lost 11 % of the
        body's volume; beyond the nearest: 93 %, and 5 %, less than bone heat's 6 %).
    geodesic_limit: geodesic distances are followed up to this fraction of the body
        height (beyond it a bone's weight is negligible next to a nearer bone's).
    min_weight: influences below this share of a vertex's total are dropped before
        renormalising (the 4 largest are kept in any case).
    radius_share: bone heat's nearest bone (the ``p_i`` and ``H`` of each vertex) is the
        one with the least distance less this share of the body's radius at the bone's
        closest point: with 1, the distance to the limb's surface rather than to its
        axis. By the axis alone (0, Pinocchio's rule) the thin upper arm beside a broad
        torso is nearer than the spine for the chest's sides and front below the
        armpit, so they follow the arm. Re-posed into the VRM T-pose, MakeHuman's flank
        8-25 cm below the shoulder moved 0.75 cm mean / 3.35 cm p95 with 0, 0.30 / 1.42
        with MakeHuman's own weights, 0.21 / 1.06 with 1; on the parametric human (arms
        25 degrees from the body) 5.3 -> 4.0 cm mean, on the scanned ada 5.6 -> 3.5 cm.
        MakeHuman's influence sets match as well (precision / recall 0.93 / 0.95 with 0
        and with 1); 2 takes the torso too far into the limbs (pooled precision 0.79).
    geodesic_radius_share: the same for geodesic binding: each bone's geodesic distance
        less this share of the body's radius at the bone's closest point. The torso's
        bones then reach their own flank before a close arm does: the flank above moved
        1.34 cm mean / 7.1 cm p95 on MakeHuman with 0, 0.54 / 3.5 with 0.5, and on the
        parametric human 11.3 -> 6.0 cm mean (the T-pose's volume +11.7 -> +7.0 %). More
        spreads the broad bones' influence everywhere: MakeHuman's pooled precision
        0.89 with 0, 0.88 with 0.5, 0.85 with 0.7, 0.82 with 1.
    arm_envelope: (inner, outer): the upper and lower arms' weights fade out (smoothly)
        from ``inner`` to ``outer`` times the arm's radius at the bone's closest point,
        measured from the bone, and the rest of the vertex's weight takes their share;
        None: off. Both methods spread an arm held close to the body onto the torso's
        side: 8-25 cm below the shoulder the parametric human's flank (arms 25 degrees
        from the body) carried 0.3-0.45 of the upper arm's weight 7-12 cm from its axis,
        and raising the arms into the T-pose dragged it 4.1 cm on average (9.5 cm
        p95), and the T-pose's volume grew 5.9 %: the torso flared out under the arms.
        With (1.0, 2.0): 0.44 cm (4.0 p95) and +2.2 %; geodesic binding 6.0 -> 1.7 cm;
        on ada scanned by the simulated Kinect 4.3 -> 0.6 cm and +8.0 -> +3.5 %.
        On MakeHuman the flank moved 0.21 -> 0.01 cm (its artist's weights: 0.30), and
        its influence sets match better (precision / recall per vertex 0.925 / 0.947 ->
        0.950 / 0.946, pooled 0.879 / 0.899 -> 0.914 / 0.896). The price is paid in
        the armpit, which stretches instead: the 99th percentile of edges within 15 cm
        of a shoulder grows 1.78 -> 1.99 times its length on MakeHuman (its artist's
        weights: 1.76) and 1.95 -> 3.49 on the parametric human, whose arm is 25
        degrees from the torso (2.36 -> 3.43 on ada). A wider band trades back:
        (1.0, 2.5) 1.13 cm and 2.86, (1.0, 3.0) 1.70 cm and 2.56. It costs 15 ms at
        13K vertices, 0.11 s at 214K.
    """

    method: str = "heat"
    heat_c: float = 8.0
    max_solve_vertices: int = 40_000
    falloff: float = 0.2
    beyond_nearest: bool = True
    geodesic_limit: float = 0.3
    min_weight: float = 0.01
    radius_share: float = 1.0
    geodesic_radius_share: float = 0.5
    arm_envelope: tuple[float, float] | None = (1.0, 2.0)

    def __post_init__(self):
        if self.method not in ("heat", "geodesic"):
            raise WeightError(f"weights method must be 'heat' or 'geodesic', got {self.method!r}")
        if not 0 <= self.falloff <= 1:
            raise WeightError(f"falloff must lie in [0, 1], got {self.falloff}")
        if self.arm_envelope is not None:
            inner, outer = self.arm_envelope
            if not (np.isfinite(inner) and np.isfinite(outer) and 0 < inner < outer):
                raise WeightError(f"arm_envelope: expected (inner, outer) radii with 0 < inner < outer, "
                                  f"got {self.arm_envelope!r}")


@dataclass(frozen=True, eq=False)
class Bones:
    """Joint segments: ``start``/``end`` (S, 3) and ``joint`` (S,) owner of each."""

    start: np.ndarray
    end: np.ndarray
    joint: np.ndarray
    joint_count: int


def skeleton_bones(positions: np.ndarray, parents: np.ndarray, tips: dict | None = None) -> Bones:
    """Segments of every joint: to each child, and from any joint to each point of
    ``tips[j]`` (points an end joint reaches to: fingertip, top of the head); a
    childless joint without tips gets a short stub along its parent bone."""
    tips = tips or {}
    positions = np.asarray(positions, np.float64)
    parents = np.asarray(parents)
    j = len(positions)
    starts, ends, owner = [], [], []
    has_child = np.zeros(j, bool)
    for c in range(j):
        p = parents[c]
        if p >= 0:
            starts.append(positions[p])
            ends.append(positions[c])
            owner.append(p)
            has_child[p] = True
    for k in range(j):
        ends_k = [np.asarray(t, np.float64) for t in tips.get(k, [])]
        if not ends_k and not has_child[k]:
            p = parents[k]
            d = positions[k] - positions[p] if p >= 0 else np.array([0.0, 0.1, 0.0])
            ends_k = [positions[k] + 0.3 * d]
        for end in ends_k:
            starts.append(positions[k])
            ends.append(end)
            owner.append(k)
    return Bones(np.array(starts), np.array(ends), np.array(owner), j)


# --------------------------------------------------------------------------- geometry


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray):
    """Distances (N, S) from points (N, 3) to segments a->b (S, 3) and the closest
    points (N, S, 3). Where the closest point is an end of the segment, a small share
    (10 %) of how far the point lies beyond that end is added: two bones meeting at a
    joint are otherwise exactly as near to the points around it, and the tie would be
    broken by joint order (left before right) instead of geometry."""
    ab = b - a
    denom = np.maximum((ab * ab).sum(1), 1e-18)
    t_raw = ((points[:, None, :] - a[None]) * ab[None]).sum(-1) / denom[None]
    t = np.clip(t_raw, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    beyond = np.abs(t_raw - t) * np.sqrt(denom)[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1) + 0.1 * beyond, closest


def joint_distances(points: np.ndarray, bones: Bones, chunk: int = 65536):
    """(N, J) distance from each point to the nearest segment of each joint, and
    (N, J, 3) the closest point on it."""
    n = len(points)
    dist = np.full((n, bones.joint_count), np.inf)
    close = np.zeros((n, bones.joint_count, 3))
    for s0 in range(0, n, chunk):
        p = points[s0:s0 + chunk]
        d, c = _segment_distance(p, bones.start, bones.end)
        for s in range(len(bones.joint)):          # loop over segments (bones), not vertices
            jj = bones.joint[s]
            better = d[:, s] < dist[s0:s0 + chunk, jj]
            dist[s0:s0 + chunk, jj] = np.where(better, d[:, s], dist[s0:s0 + chunk, jj])
            close[s0:s0 + chunk, jj] = np.where(better[:, None], c[:, s], close[s0:s0 + chunk, jj])
    return dist, close


def _inside(grid: VoxelGrid, solid: np.ndarray, pts: np.ndarray) -> np.ndarray:
    idx = np.floor((pts - grid.origin) / grid.size).astype(np.int64)
    shape = np.asarray(solid.shape)
    ok = np.all((idx >= 0) & (idx < shape), axis=-1)
    idx = np.clip(idx, 0, shape - 1)
    return ok & solid[idx[..., 0], idx[..., 1], idx[..., 2]]


def cotangent_laplacian(vertices: np.ndarray, faces: np.ndarray):
    """(K, M): the cotangent stiffness matrix K = -L (symmetric positive
    semi-definite, K_ij = -(cot a + cot b) / 2) and the lumped (barycentric) vertex
    areas M (V,). Obtuse or degenerate triangles are handled by clamping each cotangent
    to [-1e3, 1e3]."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    n = len(v)
    tri = v[f]
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, o = f[:, (k + 1) % 3], f[:, (k + 2) % 3], k
        u = tri[:, (k + 1) % 3] - tri[:, o]
        w = tri[:, (k + 2) % 3] - tri[:, o]
        cross = np.linalg.norm(np.cross(u, w), axis=1)
        cot = (u * w).sum(1) / np.maximum(cross, 1e-20)
        cot = np.clip(cot, -1e3, 1e3) * 0.5
        rows += [i, j]
        cols += [j, i]
        vals += [-cot, -cot]
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    x = np.concatenate(vals)
    off = sparse.csr_matrix((x, (r, c)), shape=(n, n))
    diag = -np.asarray(off.sum(axis=1)).ravel()
    K = off + sparse.diags(diag)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    M = np.bincount(f.ravel(), np.repeat(area / 3.0, 3), minlength=n)
    return K.tocsc(), M


# --------------------------------------------------------------------------- bone heat


def _city_block_radius(grid: VoxelGrid) -> np.ndarray:
    """(nx, ny, nz) float32 voxels from each inside voxel to the outside, city-block."""
    return ndimage.distance_transform_cdt(grid.solid, metric="taxicab").astype(np.float32)


def _limb_radius(grid: VoxelGrid, points: np.ndarray, radius: np.ndarray | None = None) -> np.ndarray:
    """(...) metres from each point (..., 3) inside the volume to its outside (0 outside):
    the body's radius at a bone's point. From the city-block distance transform
    (``radius``, :func:`_city_block_radius`, computed when not given): 12 ms instead of
    the exact transform's 130-300 ms, and exact for a limb whose axis lies in a
    coordinate plane (the way out along the third axis is perpendicular to it; at most
    22 % long for a diagonal axis); on MakeHuman it matched the weights as well."""
    radius = _city_block_radius(grid) if radius is None else radius
    return radius[tuple(np.moveaxis(grid.index_of(points), -1, 0))] * grid.size


def _visible_nearest(points: np.ndarray, grid: VoxelGrid, bones: Bones, candidates: int = 4,
                     samples: int = 10, radius_share: float = 0.0):
    """Per point: index of the nearest joint whose closest segment point is visible
    through the volume (else the nearest joint, flagged), and its distance. "Nearest"
    ranks by the distance less ``radius_share`` times the body's radius at the bone's
    closest point (the volume's city-block distance field there)."""
    dist, close = joint_distances(points, bones)
    k = min(candidates, bones.joint_count)
    rank = dist
    if radius_share:
        rank = dist - radius_share * _limb_radius(grid, close)
    order = np.argsort(rank, axis=1)[:, :k]                       # (N, k)
    d_k = np.take_along_axis(dist, order, 1)
    c_k = np.take_along_axis(close, order[..., None], 1)          # (N, k, 3)
    # A slightly grown volume: a surface vertex may sit in a voxel the carving missed.
    solid = ndimage.binary_dilation(grid.solid, iterations=1)
    ts = np.linspace(0.1, 1.0, samples)
    seg = points[:, None, None, :] + ts[None, None, :, None] * (c_k[:, :, None, :] - points[:, None, None, :])
    vis = _inside(grid, solid, seg).all(axis=2)                   # (N, k)
    first = np.argmax(vis, axis=1)
    any_vis = vis.any(axis=1)
    first = np.where(any_vis, first, 0)
    j = np.take_along_axis(order, first[:, None], 1)[:, 0]
    d = np.take_along_axis(d_k, first[:, None], 1)[:, 0]
    return j, d, any_vis, dist


def _cluster_mesh(vertices: np.ndarray, faces: np.ndarray, target: int):
    """A coarse copy of the mesh by vertex clustering on a regular grid sized for about
    ``target`` vertices. Returns coarse (vertices, faces) and, per fine vertex, its
    cluster (coarse vertex) index."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    lo = v.min(0)
    n = len(v)
    # Cell size from the surface area: about target cells hold surface.
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    cell = float(np.sqrt(area / target))
    for _ in range(8):
        key = np.floor((v - lo) / cell).astype(np.int64)
        dims = key.max(0) + 1
        flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
        uniq, cluster = np.unique(flat, return_inverse=True)
        if len(uniq) <= 1.3 * target or len(uniq) >= n:
            break
        cell *= np.sqrt(len(uniq) / target)
    m = len(uniq)
    cnt = np.bincount(cluster, minlength=m)
    cv = np.stack([np.bincount(cluster, v[:, k], m) for k in range(3)], 1) / cnt[:, None]
    cf = cluster[f]
    keep = (cf[:, 0] != cf[:, 1]) & (cf[:, 1] != cf[:, 2]) & (cf[:, 0] != cf[:, 2])
    cf = cf[keep]
    _, first = np.unique(np.sort(cf, axis=1), axis=0, return_index=True)
    return cv, cf[np.sort(first)], cluster


def _heat_solve(vertices, faces, grid, bones, c, radius_share=0.0):
    j, d, any_vis, _ = _visible_nearest(vertices, grid, bones, radius_share=radius_share)
    n = len(vertices)
    K, M = cotangent_laplacian(vertices, faces)
    Hd = c / np.maximum(d, 1e-3 * grid.size) ** 2
    # Vertices that see no bone (props outside the volume) still get a weak pull to
    # the nearest one so that every component of the surface has a solution.
    Hd = np.where(any_vis, Hd, 0.01 * Hd)
    MH = np.maximum(M, 1e-12) * Hd
    A = (K + sparse.diags(MH)).tocsc()
    lu = sla.splu(A, permc_spec="COLAMD")
    B = np.zeros((n, bones.joint_count))
    B[np.arange(n), j] = MH
    W = lu.solve(B)
    return np.clip(W, 0.0, 1.0)


def bone_heat(vertices: np.ndarray, faces: np.ndarray, grid: VoxelGrid, bones: Bones,
              settings: WeightSettings = WeightSettings()) -> np.ndarray:
    """(V, J) bone-heat weights (rows not yet normalised)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if len(v) <= settings.max_solve_vertices:
        return _heat_solve(v, f, grid, bones, settings.heat_c, settings.radius_share)
    cv, cf, cluster = _cluster_mesh(v, f, settings.max_solve_vertices)
    Wc = _heat_solve(cv, cf, grid, bones, settings.heat_c, settings.radius_share)
    # Carry back: inverse-distance weights over the nearest coarse vertices, trusting
    # only those about as near as the nearest (no bleeding across a gap to the next
    # finger).
    tree = cKDTree(cv)
    dd, ii = tree.query(v, k=4)
    dd = np.maximum(dd, 1e-9)
    near = dd <= 1.5 * dd[:, :1] + 1e-9
    wgt = np.where(near, 1.0 / dd ** 2, 0.0)
    # The vertex's own cluster always counts.
    own = ii == cluster[:, None]
    wgt = np.where(own, np.maximum(wgt, 1.0 / dd[:, :1] ** 2), wgt)
    wgt /= wgt.sum(1, keepdims=True)
    return np.einsum("vk,vkj->vj", wgt, Wc[ii])


# --------------------------------------------------------------------------- geodesic binding


def _bone_voxels(g: VoxelGraph, grid: VoxelGrid, bones: Bones, joint: int) -> np.ndarray:
    """Graph nodes of the inside voxels the joint's segments pass through (the nearest
    inside voxel where a segment runs outside the volume)."""
    segs = np.flatnonzero(bones.joint == joint)
    pts = []
    for s in segs:
        length = np.linalg.norm(bones.end[s] - bones.start[s])
        k = max(2, int(np.ceil(length / (0.5 * grid.size))) + 1)
        t = np.linspace(0, 1, k)[:, None]
        pts.append(bones.start[s] + t * (bones.end[s] - bones.start[s]))
    pts = np.concatenate(pts)
    idx = grid.index_of(pts)
    flat = np.ravel_multi_index(tuple(idx.T), grid.shape)
    nodes = g.node[flat]
    nodes = nodes[nodes >= 0]
    if len(nodes) == 0:
        nodes = np.array([g.nearest_node(p) for p in pts[[0, len(pts) // 2, -1]]])
    return np.unique(nodes)


def geodesic_falloff(D: np.ndarray, falloff: float, beyond_nearest: bool = True) -> np.ndarray:
    """Dionne & de Lasa's weights ``1 / ((1 - a) d + a d^2)^2`` (rows not normalised)
    from geodesic distances ``D`` (V, J) in voxels (inf: beyond the limit), with
    ``d = D + 1``, or with ``d = D - min_j D + 1`` (each bone's distance beyond the
    vertex's nearest bone) when ``beyond_nearest``."""
    shift = 1.0
    if beyond_nearest:
        nearest = D.min(axis=1, keepdims=True)
        shift = 1.0 - np.where(np.isfinite(nearest), nearest, 0.0)
    dv = D + shift                                  # d, the one (V, J) array
    far = ~np.isfinite(dv)
    dv[far] = 1.0
    w = dv * falloff
    w += 1 - falloff
    w *= dv                                         # (1 - a) d + a d^2
    np.square(w, out=w)
    np.reciprocal(w, out=w)
    w[far] = 0.0
    return w


def geodesic_binding(vertices: np.ndarray, grid: VoxelGrid, bones: Bones,
                     settings: WeightSettings = WeightSettings(), graph: VoxelGraph | None = None
                     ) -> np.ndarray:
    """(V, J) geodesic voxel binding weights (rows not yet normalised)."""
    g = graph if graph is not None else VoxelGraph(grid.solid, grid.origin, grid.size)
    # Each vertex reads the voxel it lies in, or the nearest inside voxel.
    idx = grid.index_of(vertices)
    flat = np.ravel_multi_index(tuple(idx.T), grid.shape)
    node = g.node[flat].astype(np.int64)
    outside = np.flatnonzero(node < 0)
    if len(outside):
        _, nn = cKDTree(g.points).query(np.asarray(vertices, np.float64)[outside])
        node[outside] = nn
    height = float(np.ptp(g.points[:, 1])) + grid.size
    limit = settings.geodesic_limit * height
    D = np.empty((len(vertices), bones.joint_count))
    for j in range(bones.joint_count):                     # one Dijkstra per joint
        D[:, j] = g.geodesic(_bone_voxels(g, grid, bones, j), limit=limit)[node] / grid.size
    if settings.geodesic_radius_share:
        # Per voxel the vertices read (as their distances are), at the voxel's centre.
        radius = _city_block_radius(grid)
        used, back = np.unique(node, return_inverse=True)
        less = np.empty((len(used), bones.joint_count), np.float32)
        for s in range(0, len(used), 32768):                # bounded (n, J, 3) temporaries
            _, close = joint_distances(g.points[used[s:s + 32768]], bones)
            less[s:s + 32768] = _limb_radius(grid, close, radius)
        D = np.maximum(D - settings.geodesic_radius_share * less[back.ravel()] / grid.size, 0.0)
    W = geodesic_falloff(D, settings.falloff, settings.beyond_nearest)
    # A vertex farther than the limit from every bone (a distant prop) takes its
    # nearest joint.
    empty = W.sum(1) <= 0
    if empty.any():
        dist, _ = joint_distances(np.asarray(vertices, np.float64)[empty], bones)
        W[np.flatnonzero(empty), np.argmin(dist, 1)] = 1.0
    return W


# --------------------------------------------------------------------------- both


def limb_envelope(W: np.ndarray, vertices: np.ndarray, grid: VoxelGrid, bones: Bones, joints,
                  inner: float, outer: float, chunk: int = 65536) -> np.ndarray:
    """(V, J) weights, rows summing to 1, where the weights of ``joints`` fade out with the
    distance from their bones: kept within ``inner`` times the limb's radius at the
    bone's closest point (the volume's city-block distance field there, at least one
    voxel), smoothly down to 0 at ``outer`` times it; the vertex's other joints take
    their share. A row left with no weight keeps its original weights (a piece that
    only the limb reaches)."""
    W = np.asarray(W, np.float64)
    W = W / np.maximum(W.sum(1, keepdims=True), 1e-300)
    joints = np.asarray(list(joints), np.int64)
    if not len(joints):
        return W
    seg = np.isin(bones.joint, joints)
    remap = {int(j): k for k, j in enumerate(joints)}
    sub = Bones(bones.start[seg], bones.end[seg], np.array([remap[int(j)] for j in bones.joint[seg]]),
                len(joints))
    radius = _city_block_radius(grid)
    # Only rows the limb weighs (the arm, the torso beside it); shares under 1e-3 are
    # left as they are (top_influences drops those under min_weight anyway).
    rows = np.flatnonzero(W[:, joints].max(1) > 1e-3)
    v = np.asarray(vertices, np.float64)[rows]
    out = W.copy()
    for s0 in range(0, len(v), chunk):                   # bounded (n, k, 3) temporaries
        dist, close = joint_distances(v[s0:s0 + chunk], sub)
        r = np.maximum(_limb_radius(grid, close, radius), grid.size)
        t = np.clip((outer - dist / r) / (outer - inner), 0.0, 1.0)
        at = rows[s0:s0 + chunk]
        out[np.ix_(at, joints)] *= t * t * (3.0 - 2.0 * t)               # smoothstep
    empty = out.sum(1) <= 1e-9
    out[empty] = W[empty]
    return out / np.maximum(out.sum(1, keepdims=True), 1e-300)     # an all-zero row stays zero


def top_influences(W: np.ndarray, min_weight: float = 0.0):
    """The 4 largest influences of each row of (V, J) weights, renormalised:
    (joints (V, 4) uint16, weights (V, 4) float32)."""
    W = np.asarray(W, np.float64)
    total = W.sum(1, keepdims=True)
    if np.any(total <= 0):
        k = int(np.flatnonzero(total[:, 0] <= 0)[0])
        raise WeightError(f"vertex {k} received no weight from any joint")
    W = W / total
    k = min(INFLUENCES, W.shape[1])
    top = np.argsort(-W, axis=1, kind="stable")[:, :k]
    w = np.take_along_axis(W, top, 1)
    w = np.where(w >= min_weight, w, 0.0)
    w[:, 0] = np.maximum(w[:, 0], 1e-12)
    if k < INFLUENCES:
        top = np.pad(top, ((0, 0), (0, INFLUENCES - k)))
        w = np.pad(w, ((0, 0), (0, INFLUENCES - k)))
    return normalize_weights(top, w)


def compute_weights(vertices: np.ndarray, faces: np.ndarray, grid: VoxelGrid, bones: Bones,
                    settings: WeightSettings = WeightSettings(), graph: VoxelGraph | None = None,
                    arms=()):
    """Skinning influences of every mesh vertex: (joints (V, 4) uint16, weights (V, 4)
    float32 summing to 1) and the dense (V, J) weights before truncation.

    arms: the indices of the upper and lower arm joints, whose weights
        ``settings.arm_envelope`` bounds (:func:`limb_envelope`); empty: none."""
    v = np.asarray(vertices, np.float64)
    if settings.method == "heat":
        W = bone_heat(v, faces, grid, bones, settings)
        # Rows the diffusion left empty (numerically): fall back to the nearest joint.
        empty = W.sum(1) <= 1e-9
        if empty.any():
            dist, _ = joint_distances(v[empty], bones)
            W[empty, np.argmin(dist, 1)] = 1.0
    else:
        W = geodesic_binding(v, grid, bones, settings, graph)
    if settings.arm_envelope is not None and len(arms):
        W = limb_envelope(W, v, grid, bones, arms, *settings.arm_envelope)
    jt, wt = top_influences(W, settings.min_weight)
    return jt, wt, W
