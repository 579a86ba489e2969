"""Which way a humanoid mesh stands, which way it faces, and what its units are.

A mesh from another tool may be stored z-up (scanners, 3ds Max), face -z or +x, and be
in centimetres (Maya, Unreal), decimetres (MakeHuman) or inches. Rigging it in the
wrong frame gives a rig whose left arm is the character's right and whose toes point
backwards, at a confidence that looks fine; in the wrong units, a 17 m person. So the
rigger reads both from the mesh, before anything else:

- **Up**: a standing humanoid has a pair of feet at its bottom. Along a candidate
  axis, the surface in the lowest 3 % of the extent is rasterised in the plane across
  the axis (cells of 1 % of the extent) and split into connected pieces: the axis is
  an up axis when the two largest pieces are foot-sized (each at least 0.2 % of the
  extent squared, a foot's sole is 0.7-0.9 %), similar (the smaller at least 40 % of
  the larger), nothing else at the bottom is comparable (a third piece under 30 % of
  the smaller foot: a chair's four legs fail), and the extent along the axis is at
  least 70 % of the largest (the depth of a body, 20-30 % of its height, never is; a
  T-pose's arm span, about its height, is, but its bottom along the arms is one hand).
- **Front**: the toes are ahead of the ankles. For each foot, the centre of its sole
  minus the centre of the shin just above it (6-9 % of the height up) points forward;
  measured on the project's bodies it is 3.4-5.6 % of the height, both feet agreeing
  within a few degrees. The front axis is the horizontal axis nearest the two feet's
  mean direction.
- **Units**: glTF and the library are in metres. ``units="auto"`` keeps metres when the
  body is 0.25-3 m tall and otherwise takes the one of cm, mm, dm and inches that gives
  a person's height (0.5-2.6 m); a height two units could explain (68 units: 0.68 m in
  cm, 1.73 m in inches) is refused with both readings rather than guessed.

- **Floor**: a scan that kept the floor, or a figure on a base, has one wide piece at
  its bottom, not two feet. Along each candidate axis, a floor is looked for first
  (:func:`floor_top`) and the feet above it; the rigger leaves the floor's surface out.

A given up or front axis is checked against the same evidence: when the feet say
clearly that the mesh stands or faces another way, rigging stops with a message that
names the axis to pass, instead of returning a mirrored or backwards rig.

Written here because no library does it: this is the project's own heuristic, on
scipy.ndimage's labelling.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import ndimage

from .skeleton_fit import RigError

#: Metres per unit of each unit name ``RigSettings.units`` accepts (besides "auto").
UNITS = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001, "in": 0.0254}
UNIT_NAMES = {"m": "metres", "dm": "decimetres", "cm": "centimetres", "mm": "millimetres",
              "in": "inches"}
#: Heights (metres) ``units="auto"`` takes as metres as they are.
METRE_HEIGHTS = (0.25, 3.0)
#: Heights (metres) a person may have, for choosing another unit.
PERSON_HEIGHTS = (0.5, 2.6)

AXIS_NAMES = ("x", "-x", "y", "-y", "z", "-z")

#: Fractions of the extent along the candidate up axis.
SOLE_SLAB = 0.03
CELL = 0.01
SHIN_BAND = (0.06, 0.09)
#: Foot piece: least area (fraction of extent squared), least ratio smaller/larger,
#: largest ratio third/smaller; least extent along up relative to the largest extent.
MIN_FOOT_AREA = 0.002
MIN_FOOT_RATIO = 0.4
MAX_THIRD_RATIO = 0.3
MIN_UP_EXTENT = 0.7
#: The toes-ahead-of-ankle distance (fraction of the height) that counts as evidence,
#: and the least cosine between the two feet's directions.
MIN_FOOT_LEAD = 0.015
MIN_FEET_AGREEMENT = 0.5
#: Floor or base under the feet (:func:`floor_top`): slice thickness, search depth and
#: how many slices the footprint must stay small (fractions of the extent), the least
#: footprint (fraction of the extent squared) and the drop that ends it.
FLOOR_SLICE = 0.005
FLOOR_SEARCH = 0.08
FLOOR_STAY = 5
MIN_FLOOR_AREA = 0.02
FLOOR_DROP = 0.4
FLOOR_MARGIN = 0.0015
FLOOR_WIDER = 2.5
#: A floor piece's least area, as a fraction of the height squared (two soles: ~1.6 %).
FLOOR_PIECE_AREA = 0.01
#: ``front="auto"``: the feet's direction within ~37 degrees of an axis.
MIN_AUTO_FRONT_COS = 0.8
#: A given front axis is refused when the feet point more than 60 degrees from it.
MIN_GIVEN_FRONT_COS = 0.5


def axis_vector(name: str) -> np.ndarray:
    """'x', '-x', 'y', '-y', 'z', '-z' -> unit vector (3,)."""
    key = str(name).strip().lower()
    sign = -1.0 if key.startswith("-") else 1.0
    key = key.lstrip("+-")
    if key not in ("x", "y", "z"):
        raise RigError(f"axis {name!r}: expected one of x, -x, y, -y, z, -z (or auto)")
    return sign * np.eye(3)[("x", "y", "z").index(key)]


@dataclass(frozen=True)
class Feet:
    """The pair of feet found at the bottom of a mesh along an up axis.

    areas: the two foot pieces' footprints, fractions of the extent squared.
    direction: (3,) the mean sole-minus-shin vector (input frame, fraction of the
        extent), or None when no shin was found above a foot.
    agreement: cosine between the two feet's directions (1: parallel).
    """

    up: str
    areas: tuple[float, float]
    direction: tuple[float, float, float] | None
    agreement: float

    @property
    def lead(self) -> float:
        """How far the soles reach ahead of the shins (fraction of the extent)."""
        return 0.0 if self.direction is None else float(np.linalg.norm(self.direction))

    def facing(self) -> np.ndarray | None:
        """Unit vector the toes point along, or None when the feet do not say."""
        if self.direction is None or self.lead < MIN_FOOT_LEAD or self.agreement < MIN_FEET_AGREEMENT:
            return None
        return np.asarray(self.direction) / self.lead


@dataclass(frozen=True)
class Orientation:
    """What :func:`resolve_orientation` found and chose.

    up, front: the axes the rig uses (given, or detected for "auto").
    detected_up: the axes with a pair of feet at their bottom.
    facing: the horizontal axis the feet point along (None: they do not say clearly).
    feet: the feet along ``up`` (None when none were found there).
    floor: the height along ``up`` (input units) up to which the mesh is a floor patch
        or base under the feet (:func:`floor_top`), to be left out; None: none.
    """

    up: str
    front: str
    detected_up: tuple[str, ...] = ()
    facing: str | None = None
    feet: Feet | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)
    floor: float | None = None

    def to_json(self) -> dict:
        return asdict(self)


def surface_samples(vertices, faces, count: int = 30000, seed: int = 0) -> np.ndarray:
    """(count, 3) points spread uniformly by area over the triangles (a fixed seed, so
    the same mesh always gives the same points)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = area.sum()
    if not np.isfinite(total) or total <= 0:
        raise RigError("the mesh has no area: its triangles are all degenerate")
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(f), count, p=area / total)
    s = np.sqrt(rng.random(count))[:, None]
    r = rng.random(count)[:, None]
    return (1 - s) * a[pick] + s * (1 - r) * b[pick] + s * r * c[pick]


def _across(u: np.ndarray) -> np.ndarray:
    """(2, 3) an orthonormal basis of the plane across unit vector ``u``."""
    e1 = np.cross(u, np.eye(3)[int(np.argmin(np.abs(u)))])
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(u, e1)])


def _pieces(q: np.ndarray):
    """The connected pieces that 2-D points ``q`` (N, 2) fill on a grid of :data:`CELL`
    (one-cell gaps between samples of one surface closed): (labels grid, areas (n,)
    (fractions of the extent squared), each point's cell (N, 2), the grid's origin (2,))."""
    origin = q.min(axis=0)
    cell = np.floor((q - origin) / CELL).astype(np.int64)
    grid = np.zeros(tuple(cell.max(axis=0) + 1), bool)
    grid[cell[:, 0], cell[:, 1]] = True
    grid = ndimage.binary_closing(np.pad(grid, 2), iterations=1)[2:-2, 2:-2]
    labels, n = ndimage.label(grid, structure=np.ones((3, 3), bool))
    return labels, np.bincount(labels.ravel(), minlength=n + 1)[1:] * CELL ** 2, cell, origin


def floor_top(points: np.ndarray, up: str) -> float | None:
    """The height along ``up`` (input units) below which ``points`` (surface samples)
    are a floor patch or a base the figure stands on, or None when there is none.

    Rule: in slices 0.5 % of the extent thick from the bottom, the footprint (cells of
    1 % of the extent the samples fill) of the lowest slices is a floor when one
    connected piece of it is at least 2 % of the extent squared (two soles are two
    pieces of 0.7-1.1 % each); within the lowest 8 % of the extent the footprint falls
    to 40 % of it or less and stays there for the next 2.5 %; and the floor's footprint
    is at least 2.5 times the bounding rectangle of what stands on it there (1st to
    99th percentiles; feet on a 1.2 m floor patch: about 16 times; a pillar's flat end
    or a chair's backrest edge: about 1). The floor's top is the highest sample below
    that slice outside the footprint of what stands on it, plus a margin of 0.15 % of
    the extent.
    """
    u = axis_vector(up)
    h = points @ u
    lo, extent = float(h.min()), float(np.ptp(h))
    if extent <= 0:
        return None
    q = points @ _across(u).T / extent
    step = FLOOR_SLICE * extent
    k_of = np.floor((h - lo) / step).astype(np.int64)
    n_slices = int(np.ceil(FLOOR_SEARCH / FLOOR_SLICE)) + FLOOR_STAY
    area = np.zeros(n_slices)
    for k in range(n_slices):
        sel = q[k_of == k]
        if len(sel):
            area[k] = len(np.unique(np.floor(sel / CELL).astype(np.int64), axis=0)) * CELL ** 2
    base = area[:2].max()
    if base < MIN_FLOOR_AREA or _pieces(q[k_of < 2])[1].max(initial=0.0) < MIN_FLOOR_AREA:
        return None     # a figure's two soles are two pieces, each well under a floor's area
    for k in range(1, n_slices - FLOOR_STAY):
        if area[k:k + FLOOR_STAY].max() <= FLOOR_DROP * base:
            break
    else:
        return None
    # What stands on it must be much narrower than it (a pillar's flat end is as wide
    # as the pillar, a chair's backrest as its top edge).
    cell = np.floor(q / CELL).astype(np.int64)
    above = (k_of >= k) & (k_of < k + FLOOR_STAY)
    # (from the second slice on: the first may still hold a scanned floor's rounded rim)
    standing = (k_of > k) & (k_of <= k + FLOOR_STAY)
    lo_q, hi_q = np.percentile(q[standing], [1, 99], axis=0) if standing.sum() > 10 else (0.0, np.inf)
    if base < FLOOR_WIDER * float(np.prod(np.asarray(hi_q) - lo_q)):
        return None
    # The floor's top: the highest sample below slice k outside the footprint of what
    # stands on it (slices k and above, a cell around), plus a margin.
    feet = {tuple(c + d) for c in np.unique(cell[above], axis=0)
            for d in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))}
    below = np.flatnonzero(k_of < k)
    alone = np.array([tuple(c) not in feet for c in cell[below]], bool)
    top = float(h[below[alone]].max()) if alone.any() else lo + k * step
    return top + FLOOR_MARGIN * extent


def floor_faces(vertices, faces, up: str, top: float) -> np.ndarray:
    """(F,) bool: the triangles of the floor or base under the feet, for a floor whose
    top is at height ``top`` along ``up`` (:func:`floor_top`): the pieces of surface
    lying wholly below it (pieces joined by shared vertices) with an area of at least
    1 % of the height squared. The flat bottom of a sole standing on a separate floor
    is a smaller piece, and stays."""
    from scipy import sparse
    from scipy.sparse.csgraph import connected_components

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    h = v @ axis_vector(up)
    low = np.flatnonzero((h[f] <= top).all(axis=1))
    drop = np.zeros(len(f), bool)
    if len(low) == 0:
        return drop
    fl = f[low]
    incidence = sparse.csr_matrix((np.ones(fl.size), (np.repeat(np.arange(len(low)), 3), fl.ravel())),
                                  shape=(len(low), len(v)))
    _, label = connected_components(incidence @ incidence.T, directed=False)
    t = v[fl]
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    height = float(np.ptp(h[np.unique(f)]))
    drop[low[np.bincount(label, weights=area)[label] >= FLOOR_PIECE_AREA * height ** 2]] = True
    return drop


def find_feet(points: np.ndarray, up: str) -> Feet | None:
    """The pair of feet at the bottom of ``points`` (surface samples) along axis
    ``up``, or None (see the module docstring for the rule)."""
    u = axis_vector(up)
    h = points @ u
    extent = float(np.ptp(h))
    if extent <= 0 or extent < MIN_UP_EXTENT * float(np.ptp(points, axis=0).max()):
        return None
    basis = _across(u)
    q = points @ basis.T / extent                              # (N, 2) across, in extents
    low = h < h.min() + SOLE_SLAB * extent
    q_low = q[low]
    labels, areas, cell, origin = _pieces(q_low)
    n = len(areas)
    if n < 2:
        return None
    order = np.argsort(-areas)
    big, small = areas[order[0]], areas[order[1]]
    third = areas[order[2]] if n > 2 else 0.0
    if small < MIN_FOOT_AREA or small < MIN_FOOT_RATIO * big or third >= MAX_THIRD_RATIO * small:
        return None
    # Each foot's lead: its sole's centre minus the centre of the shin above it.
    shin = (h > h.min() + SHIN_BAND[0] * extent) & (h < h.min() + SHIN_BAND[1] * extent)
    q_shin = q[shin]
    shin_cell = np.floor((q_shin - origin) / CELL).astype(np.int64)
    inside = (shin_cell >= 0).all(axis=1) & (shin_cell < np.array(labels.shape)).all(axis=1)
    low_label = labels[cell[:, 0], cell[:, 1]]
    leads = []
    for k in order[:2]:
        above = ndimage.binary_dilation(labels == k + 1, iterations=3)
        on = np.zeros(len(q_shin), bool)
        on[inside] = above[shin_cell[inside, 0], shin_cell[inside, 1]]
        if on.sum() < 10:
            break
        leads.append(q_low[low_label == k + 1].mean(axis=0) - q_shin[on].mean(axis=0))
    direction, agreement = None, 0.0
    if len(leads) == 2:
        n0, n1 = (float(np.linalg.norm(d)) for d in leads)
        agreement = float(leads[0] @ leads[1] / max(n0 * n1, 1e-12))
        direction = tuple(float(x) for x in ((leads[0] + leads[1]) / 2) @ basis)
    return Feet(up, (float(big), float(small)), direction, agreement)


def _hint(setting: str, value: str) -> str:
    return f"{setting}={value!r} (--{setting} {value})"


def resolve_orientation(vertices, faces, up: str = "y", front: str = "z",
                        points: np.ndarray | None = None) -> Orientation:
    """Choose (``"auto"``) or check the up and front axes of a humanoid mesh.

    A given axis is kept unless the feet contradict it clearly; then :class:`RigError`
    names the axis the mesh stands or faces along. ``"auto"`` raises RigError when the
    mesh does not say. ``points``: surface samples, if already drawn.
    """
    up = str(up).strip().lower()
    front = str(front).strip().lower()
    for value in (up, front):
        if value != "auto":
            axis_vector(value)
    p = surface_samples(vertices, faces) if points is None else points
    floors = {a: floor_top(p, a) for a in AXIS_NAMES}
    found = {a: find_feet(p if floors[a] is None else p[p @ axis_vector(a) > floors[a]], a)
             for a in AXIS_NAMES}
    standing = tuple(a for a, feet in found.items() if feet is not None)
    notes = []
    if up == "auto":
        if not standing:
            raise RigError("up='auto': no axis of the mesh has a pair of feet at its bottom, so it "
                           "does not look like a standing humanoid; give its up axis (--up)")
        if len(standing) > 1:
            raise RigError(f"up='auto': the mesh has a pair of feet at its bottom along each of "
                           f"{', '.join(standing)}; give its up axis (--up)")
        up = standing[0]
        notes.append(f"stands along {up}")
    elif found[up] is None and len(standing) == 1:
        raise RigError(f"up={up!r}: the mesh has no pair of feet at its bottom along {up}, but it "
                       f"has one along {standing[0]}: it stands along {standing[0]}; rig it with "
                       f"{_hint('up', standing[0])} or up='auto'")
    feet = found[up]
    if floors[up] is not None:
        notes.append(f"stands on a floor or base up to {floors[up]:.4g} along {up} (left out)")
    facing = None
    cos = {}
    if feet is not None and feet.facing() is not None:
        d = feet.facing()
        u = axis_vector(up)
        cos = {a: float(d @ axis_vector(a)) for a in AXIS_NAMES if abs(axis_vector(a) @ u) < 0.5}
        best = max(cos, key=cos.get)
        facing = best if cos[best] >= MIN_AUTO_FRONT_COS else None
        toes = "(" + ", ".join(f"{x:.2f}" for x in d) + ")"
    if front == "auto":
        if feet is None:
            raise RigError(f"front='auto': no pair of feet at the bottom along {up} to tell the "
                           f"front from; give the front axis (--front)")
        if facing is None:
            why = (f"the toes point along {toes}, between the axes" if cos else
                   "the feet do not reach ahead of the ankles clearly")
            raise RigError(f"front='auto': {why}; give the front axis (--front)")
        front = facing
        notes.append(f"faces {front} (toes ahead of the ankles)")
    elif facing is not None and cos.get(front, 1.0) < MIN_GIVEN_FRONT_COS:
        best = facing
        angle = float(np.degrees(np.arccos(np.clip(cos.get(front, 0.0), -1.0, 1.0))))
        harm = ("its left and right would be swapped" if angle > 135 else
                f"it would be turned {angle:.0f} degrees from the body")
        raise RigError(f"front={front!r}: the toes point along {best} (direction {toes}, "
                       f"{angle:.0f} degrees from {front}), so the character faces {best}; rigged "
                       f"as facing {front}, {harm}; rig it with {_hint('front', best)} or "
                       f"front='auto'")
    return Orientation(up, front, standing, facing, feet, tuple(notes), floors[up])


def resolve_units(height: float, units: str = "auto") -> tuple[str, float]:
    """(unit name, metres per unit) for a body ``height`` units tall.

    ``units``: one of :data:`UNITS`, taken as given, or "auto" (see the module doc).
    """
    units = str(units).strip().lower()
    if units in UNITS:
        return units, UNITS[units]
    if units != "auto":
        raise RigError(f"units {units!r}: expected auto or one of {', '.join(UNITS)}")
    if not np.isfinite(height) or height <= 0:
        raise RigError(f"the mesh has no height ({height})")
    if METRE_HEIGHTS[0] <= height <= METRE_HEIGHTS[1]:
        return "m", 1.0
    fits = [u for u, s in UNITS.items() if u != "m" and PERSON_HEIGHTS[0] <= height * s <= PERSON_HEIGHTS[1]]
    readings = ", ".join(f"{height * UNITS[u]:.2f} m if {UNIT_NAMES[u]}" for u in fits)
    if len(fits) == 1:
        return fits[0], UNITS[fits[0]]
    if not fits:
        raise RigError(f"units='auto': the mesh is {height:.4g} units tall, which is no person's "
                       f"height in any of {', '.join(UNIT_NAMES.values())}; give its units "
                       f"(--units) if it is meant to be this size")
    raise RigError(f"units='auto': the mesh is {height:.4g} units tall: {readings}; give its "
                   f"units (--units {' or --units '.join(fits)})")


__all__ = ["AXIS_NAMES", "Feet", "Orientation", "UNITS", "axis_vector", "find_feet", "floor_faces",
           "floor_top", "resolve_orientation", "resolve_units", "surface_samples"]
