"""Fitting the canonical humanoid skeleton to a voxel volume, anatomically guided.

The volume is in the canonical frame (+Y up, facing +Z, the character's left on +X).
Instead of Pinocchio's discrete embedding of a template into a medial sphere graph,
the fit finds body landmarks in the volume and places each joint from the local shape
of the limb it belongs to:

1. **Legs and crotch.** The two feet are the two components of the lowest slab; the
   crotch is the lowest height at which the volume below it joins them (a bisection
   over 3-D connected components), raised to where the midline first cuts deep into
   the pelvis when the thighs touch below it. Each leg's centre line is the centroid
   of its horizontal cross-sections: the ankle and knee sit on it at anatomical
   heights, the hip joint at the thigh's centroid just below the crotch; the depths
   of hip and knee joints are fixed shares of the pelvis' and the knee's sections
   from the back (a centroid is pulled forward by the thigh's front muscles, back by
   the calf and hamstrings).
2. **Arms.** Fingertips are the points of the upper body farthest from the chest along
   the volume (geodesic distance, Dijkstra on the 26-connected voxel graph). From each
   fingertip, level sets of the geodesic distance cut the arm into cross-sections
   perpendicular to it whatever the pose (T, A, arms down): their centroids are the
   arm's medial curve and their sizes its cross-section profile. The wrist is where
   the profile narrows from palm (and thumb) to wrist, or the hand's length from the
   fingertip for a hand without that narrowing; the arm meets the torso where the
   profile doubles within 4 % of the height. The upper arm's axis is the line through
   its own sections, placed between the silhouette's edges nearer the outer one (the
   humerus lies nearer the deltoid's side than the muscle bulk). The shoulder joint is
   on that axis at the centre of the deltoid cap, where the outer contour of the
   frontal silhouette curves in over the shoulder: that works for an arm hanging
   against the chest (it merges with the torso far below the shoulder) and a heavy
   deltoid or latissimus alike. A raised arm (a T-pose) whose contour runs on into the
   trapezius has its shoulder above the armpit, where a vertical ray down from the
   axis first runs on into the torso; failing both, the joint lies just past the
   junction. The elbow is the bend of the medial curve (continuous two-segment fit)
   weighed with the anatomical ratio, or the ratio alone for a straight arm, its depth
   behind the middle of the arm's section. An upper arm much shorter or longer than a
   person's (a shoulder placed down an arm that lies against the torso) fails a check;
   the arms' symmetry is judged by their bones' lengths, so each arm may have its own
   pose.
3. **Neck and head.** Horizontal cross-sections of the head-neck column give the chin
   (where the face's front edge recedes most over 1.5 % of the height, the lips' gap
   closed), the narrowest neck and the shoulder line; the neck joint is averaged from
   those, a fixed depth behind the throat; the head joint (skull base) sits a fixed
   share of the head's height above the chin, but not much above the nape (where the
   back of the sections steps back from the neck to the occiput: a toy's or a
   cartoon's big head sits on its neck there too), and never behind the neck joint.
4. **Spine** joints divide the torso's centre line between hips and neck.

Each step scores how much it trusts what it found; the fit's confidence is the
smallest score, and :class:`RigError` is raised below ``FitSettings.min_confidence``
(a chair, a mesh lying down, a lone limb) with the failing checks in its message.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from motions import Skeleton
from motions.humanoid import CANONICAL_BONES

from .voxelgraph import VoxelGraph
from .voxels import VoxelGrid

NAMES: tuple[str, ...] = tuple(b for b, _ in CANONICAL_BONES)
INDEX = {n: i for i, n in enumerate(NAMES)}
PARENTS = np.array([-1 if p is None else INDEX[p] for _, p in CANONICAL_BONES], np.int64)


class RigError(ValueError):
    """The mesh cannot be rigged as a humanoid with enough confidence.

    confidence: the fit's confidence in [0, 1] (0 when no fit was possible);
    checks: {check name: score in [0, 1]}.
    """

    def __init__(self, message: str, confidence: float = 0.0, checks: dict | None = None):
        super().__init__(message)
        self.confidence = float(confidence)
        self.checks = dict(checks or {})


@dataclass(frozen=True)
class FitSettings:
    """Settings of :func:`fit_skeleton`. Lengths are fractions of the body height H.

    The proportions start from anatomical tables (Winter's segment lengths, the
    canonical humanoid) and were adjusted on the MakeHuman base body and its four
    bodies.json variants (the joint cubes), the only anatomical ground truth here,
    and checked on the parametric human of ``capture.subjects``; they are a prior for
    the placement along each limb, the limb's own shape decides the rest.

    min_confidence: below this the fit raises :class:`RigError`.
    ankle_height: ankle joint above the sole (Winter: malleolus 0.039 H).
    knee_height, knee_ratio, knee_blend: the knee is ``knee_blend`` of the way from
        "``knee_height`` above the sole" to "``knee_ratio`` of the way from ankle to
        hip joint" (thigh and shank are about equally long).
    knee_depth_fraction: knee joint depth, as a fraction of the leg's section from
        back to front at the knee (hamstrings and calf behind it outweigh the patella).
    hip_above_crotch: hip joint centres above the crotch.
    hip_depth_fraction: hip joint depth, as a fraction of the pelvis section from
        back to front at the hip height.
    pelvis_above_hips: the hips (pelvis) joint above the hip joint centres.
    hand_length: wrist to fingertip (Winter 0.108 H), for a hand whose section does
        not narrow to the wrist (no thumb standing out: a mitten, a fist).
    wrist_narrowing: the palm-to-wrist narrowing (wrist section over palm section)
        below which the narrowing marks the wrist.
    wrist_level, wrist_beyond: the wrist lies ``wrist_beyond`` past the point where
        the sections have narrowed ``wrist_level`` of the way from the palm's to the
        narrowest (interpolated between bands: a level near the bottom of the
        narrowing, where the profile flattens, would jump by bands).
    elbow_ratio: elbow position from the shoulder towards the wrist along the arm.
    straight_elbow_ratio: the same for a straight arm, where the proportion is the
        only cue: the canonical humanoid's upper arm over upper arm plus forearm
        (0.172 / (0.172 + 0.145), after Winter's 0.186 / 0.146).
    elbow_blend: weight of the medial curve's bend against the ratio for a bent arm.
    elbow_min_bend: degrees of bend below which an arm counts as straight.
    elbow_depth_fraction: elbow joint depth, as a fraction of the arm's section from
        back to front (the trochlea lies behind the flexors).
    arm_section_growth: upper-arm sections larger than this times the lower upper
        arm's already reach into the armpit and are left out of its axis.
    arm_outer_fraction: the humerus's axis lies this fraction of the upper arm's
        width in from its outer edge (frontal silhouette); None keeps the centroids.
    shoulder_cap_drop, shoulder_cap_depth: the shoulder joint lies on the upper arm's
        axis ``shoulder_cap_depth`` cap radii before the point where the outer contour
        has curved in to ``shoulder_cap_drop`` of its distance from the axis (the
        deltoid cap round the humeral head).
    shoulder_cap_max: a cap wider than this many half-widths of the free upper arm is
        not the deltoid's (past a raised arm the contour runs up the neck and head).
    shoulder_beyond_junction: without such a cap or an armpit, the shoulder joint
        lies on the upper arm's axis this far past the point where the arm's
        cross-sections meet the torso.
    shoulder_min_lateral: a cap whose joint would lie nearer the midline than this is
        not a shoulder's (MakeHuman's and the parametric human's lie 0.10 H out).
    upper_arm_range: the plausible upper arm, shoulder to elbow joint (MakeHuman's five
        bodies 0.137-0.150 H, the parametric human 0.16 H); a fitted one well outside
        it fails the fit's check (see :func:`_upper_arm_score`).
    armpit_growth, armpit_max_drop: without a cap (a T-pose, the contour running on
        into the trapezius), an arm raised to at most ``armpit_max_drop`` degrees below
        horizontal has its shoulder joint above the armpit: where a vertical ray down
        from the axis first stays inside the silhouette for ``armpit_growth`` times the
        free arm's vertical thickness.
    shoulder_front_depth, shoulder_front_blend: the shoulder joint's depth is the mean,
        weighted ``shoulder_front_blend``, of "``shoulder_front_depth`` behind the front
        of the shoulder" and the upper arm's section centroids.
    head_fraction: head joint (skull base) between the chin and the top of the head.
    nape_step: the nape is where the back of the sections has moved this share of the
        way from the back of the neck to the back of the head.
    head_above_nape: the head joint lies at most this far above the nape.
    head_depth_fraction: its depth, as a fraction of the head section back to front.
    neck_below_chin, neck_below_narrowest: neck joint below the chin, and below the
        narrowest neck section (two of its estimates, averaged).
    neck_behind_throat: the neck joint's depth behind the front of the neck.
    spine_fractions: spine, chest, upperChest between hips and neck.
    """

    min_confidence: float = 0.5
    ankle_height: float = 0.042
    knee_height: float = 0.283
    knee_ratio: float = 0.50
    knee_blend: float = 0.5
    knee_depth_fraction: float = 0.52
    hip_above_crotch: float = 0.045
    pelvis_above_hips: float = 0.006
    hip_depth_fraction: float = 0.44
    hand_length: float = 0.108
    wrist_narrowing: float = 0.8
    wrist_level: float = 0.3
    wrist_beyond: float = 0.010
    elbow_ratio: float = 0.48
    straight_elbow_ratio: float = 0.543
    elbow_blend: float = 0.3
    elbow_min_bend: float = 20.0
    elbow_depth_fraction: float = 0.4
    arm_section_growth: float = 1.3
    arm_outer_fraction: float | None = 0.45
    shoulder_cap_drop: float = 0.8
    shoulder_cap_depth: float = 0.6
    shoulder_cap_max: float = 2.5
    shoulder_beyond_junction: float = 0.008
    shoulder_min_lateral: float = 0.05
    armpit_growth: float = 2.0
    armpit_max_drop: float = 40.0
    upper_arm_range: tuple[float, float] = (0.11, 0.21)
    shoulder_front_depth: float = 0.034
    shoulder_front_blend: float = 0.5
    head_fraction: float = 0.352
    nape_step: float = 0.5
    head_above_nape: float = 0.02
    head_depth_fraction: float = 0.32
    neck_below_chin: float = 0.017
    neck_below_narrowest: float = 0.011
    neck_behind_throat: float = 0.038
    spine_fractions: tuple[float, float, float] = (0.09, 0.40, 0.70)


@dataclass(frozen=True, eq=False)
class SkeletonFit:
    """The fitted joints (canonical frame) and how much the fit trusts them.

    positions: (J, 3) metres, in the order of ``motions.humanoid.CANONICAL_BONES``.
    confidence: the smallest check score, in [0, 1].
    checks: {check: score}; landmarks: {name: (3,) list} of what was found on the way.
    """

    positions: np.ndarray
    confidence: float
    checks: dict
    landmarks: dict = field(default_factory=dict)

    @property
    def names(self) -> tuple[str, ...]:
        return NAMES

    @property
    def parents(self) -> np.ndarray:
        return PARENTS

    def joint(self, name: str) -> np.ndarray:
        return self.positions[INDEX[name]]

    def as_dict(self) -> dict[str, list[float]]:
        return {n: [float(c) for c in p] for n, p in zip(NAMES, self.positions)}

    def end_points(self) -> dict[int, list[np.ndarray]]:
        """Points the end joints reach to (for skinning): the head to the top of the head
        and the jaw, the hands to the fingertips, the toes to the toe tips."""
        m = self.landmarks
        out = {INDEX["head"]: [np.asarray(m["head_top"]), np.asarray(m["jaw"])]}
        for side in ("left", "right"):
            out[INDEX[f"{side}Hand"]] = [np.asarray(m[f"{side}_fingertip"])]
            out[INDEX[f"{side}Toes"]] = [np.asarray(m[f"{side}_toe_tip"])]
        return out

    def skeleton(self) -> Skeleton:
        """The canonical topology with identity rest rotations at these positions."""
        return Skeleton.from_positions(NAMES, PARENTS, self.positions)


# --------------------------------------------------------------------------- helpers


def _score(value: float, good: float, bad: float) -> float:
    """1 at ``good``, 0 at ``bad``, linear between (either direction)."""
    if good == bad:
        return float(value == good)
    t = (value - bad) / (good - bad)
    return float(np.clip(t, 0.0, 1.0))


def _axes(grid: VoxelGrid):
    h = grid.size
    return [grid.origin[k] + (np.arange(grid.shape[k]) + 0.5) * h for k in range(3)]


def _line_fit(t: np.ndarray, pts: np.ndarray, w: np.ndarray | None = None):
    """Least-squares line p(t) = a + b t through points (N, k) at parameters t (N,)."""
    w = np.ones_like(t) if w is None else w
    A = np.stack([np.ones_like(t), t], 1) * np.sqrt(w)[:, None]
    coef, *_ = np.linalg.lstsq(A, pts * np.sqrt(w)[:, None], rcond=None)
    return coef[0], coef[1]


def _kink_fit(t: np.ndarray, pts: np.ndarray, margin: int = 3):
    """Best continuous two-segment polyline through points (N, 3) ordered by t
    (least squares over every candidate break). Returns (break parameter, break point,
    angle between the segments in degrees, mean squared residual) or None."""
    best = None
    ones = np.ones_like(t)
    for k in range(margin, len(t) - margin):
        tk = t[k]
        A = np.stack([ones, t - tk, np.maximum(t - tk, 0.0)], 1)
        coef, *_ = np.linalg.lstsq(A, pts, rcond=None)
        r = float(((A @ coef - pts) ** 2).sum()) / len(t)
        if best is None or r < best[0]:
            best = (r, float(tk), coef)
    if best is None:
        return None
    r, tk, coef = best
    d1, d2 = coef[1], coef[1] + coef[2]
    c = float(d1 @ d2 / (np.linalg.norm(d1) * np.linalg.norm(d2) + 1e-12))
    return tk, coef[0], float(np.degrees(np.arccos(np.clip(c, -1, 1)))), r


def _interp_rows(t: np.ndarray, tq: float, rows: np.ndarray) -> np.ndarray:
    return np.array([np.interp(tq, t, rows[:, k]) for k in range(rows.shape[1])])


# --------------------------------------------------------------------------- legs


@dataclass
class _Legs:
    crotch: float
    masks: tuple[np.ndarray, np.ndarray]       # left, right (grid-shaped bool)
    x_mid: float                               # the midline between the feet


def _lowest_join(solid: np.ndarray, seed_a, seed_b, lo: int, hi: int):
    """Smallest slice count j in (lo, hi] such that the volume below slice j joins the two
    seeds (bisection over 3-D connected components); None when not even hi joins them.
    Also returns the labels of the volume below j - 1 (seeds still apart)."""
    def labels(jc: int):
        lab, _ = ndimage.label(solid[:, :jc, :])
        return lab

    def joined(jc: int) -> bool:
        lab = labels(jc)
        return lab[seed_a] != 0 and lab[seed_a] == lab[seed_b]

    if not joined(hi):
        return None, None
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if joined(mid):
            hi = mid
        else:
            lo = mid
    return hi, labels(lo)


def _find_legs(grid: VoxelGrid, floor: float, H: float, checks: dict) -> _Legs:
    xs, ys, zs = _axes(grid)
    h = grid.size
    solid = grid.solid
    slab = int(np.searchsorted(ys, floor + 0.06 * H))
    lab, n = ndimage.label(solid[:, :slab, :])
    sizes = np.bincount(lab.ravel(), minlength=n + 1)[1:]
    order = np.argsort(-sizes)
    total = sizes.sum()
    big = sizes[order] >= 0.1 * total
    n_big = int(big.sum())
    checks["two_feet"] = 1.0 if n_big == 2 else (0.3 if n_big > 2 else 0.0)
    if n_big < 2:
        raise RigError(f"no pair of feet: the lowest {0.06 * H:.2f} m of the volume is "
                       f"{n_big} piece(s), a standing humanoid shows two", 0.0, checks)
    feet = [lab == order[0] + 1, lab == order[1] + 1]
    if xs[np.nonzero(feet[0])[0]].mean() < xs[np.nonzero(feet[1])[0]].mean():
        feet = feet[::-1]                                   # left (+x) first
    seeds = [tuple(np.argwhere(f)[0]) for f in feet]
    j_top = int(np.searchsorted(ys, floor + 0.85 * H))
    j0, lab0 = _lowest_join(solid, seeds[0], seeds[1], slab, j_top)
    if j0 is None:
        raise RigError("the two feet do not join below 85 % of the height: not one body", 0.0, checks)
    crotch = float(ys[j0 - 1] + h / 2)
    # Thighs pressed together (closer than a voxel) join below the real crotch. There
    # the midline cuts only a thin contact band of the section, at and above the
    # crotch it cuts through the pelvis: take the crotch where the midline's depth
    # reaches 0.4 of the section's depth for good.
    x_mid = 0.5 * (xs[np.nonzero(feet[0])[0]].mean() + xs[np.nonzero(feet[1])[0]].mean())
    im = int(np.argmin(np.abs(xs - x_mid)))
    mid_depth = solid[im, :j_top, :].sum(axis=1)
    near_mid = np.abs(xs - x_mid) < 0.12 * H
    full_depth = solid[near_mid, :j_top, :].any(axis=0).sum(axis=1)
    deep = mid_depth >= 0.4 * np.maximum(full_depth, 1)
    run = max(2, int(round(0.03 * H / h)))
    starts = [j for j in range(slab, j_top - run) if deep[j:j + run].all()]
    bridged = False
    if starts:
        c_mid = float(ys[starts[0]] - h / 2)
        bridged = c_mid > crotch + 0.01 * H
        crotch = max(crotch, c_mid)
    checks["legs_apart"] = 0.8 if bridged else 1.0
    jc = int(np.searchsorted(ys, crotch))
    lab_c, _ = ndimage.label(solid[:, :jc, :])
    ids = {int(lab_c[s_]) for s_ in seeds} - {0}
    legs = np.zeros_like(solid)
    legs[:, :jc, :] = np.isin(lab_c, list(ids))
    side = (xs > x_mid)[:, None, None]
    left = legs & side
    right = legs & ~side
    rel = (crotch - floor) / H
    checks["crotch_height"] = min(_score(rel, 0.40, 0.25), _score(rel, 0.52, 0.65))
    nl, nr = left.sum(), right.sum()
    checks["leg_symmetry"] = _score(min(nl, nr) / max(nl, nr), 0.8, 0.5)
    return _Legs(crotch, (left, right), x_mid)


def _largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 4-connected component of a 2-D mask (the pelvis' section, not a hand
    hanging beside it); the mask itself when empty."""
    lab, n = ndimage.label(mask)
    if n <= 1:
        return mask
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return lab == int(np.argmax(sizes))


def _leg_profile(mask: np.ndarray, xs, zs):
    cnt = mask.sum(axis=(0, 2)).astype(np.float64)
    cx = np.einsum("ijk,i->j", mask, xs) / np.maximum(cnt, 1)
    cz = np.einsum("ijk,k->j", mask, zs) / np.maximum(cnt, 1)
    return cnt, cx, cz


def _fit_leg(grid, mask, floor, H, crotch, s: FitSettings, side: str, out: dict, marks: dict):
    xs, ys, zs = _axes(grid)
    cnt, cx, cz = _leg_profile(mask, xs, zs)
    have = cnt > 0
    y = ys[have]
    c = np.stack([cx[have], cz[have]], 1)
    # Shank line (above the foot) and thigh line (below the crotch).
    ya = floor + s.ankle_height * H
    sel = (y > floor + 0.06 * H) & (y < floor + 0.12 * H)
    a0, a1 = _line_fit(y[sel], c[sel])
    ankle_xz = a0 + a1 * ya
    yh = crotch + s.hip_above_crotch * H
    # Hip joint: x of the thigh just below the crotch, z a fixed fraction into the
    # depth of the pelvis section at the hip height (the thigh's own centroid lies
    # in front of the joint, the buttocks behind it).
    sel = (y > crotch - 0.05 * H) & (y < crotch - 0.005)
    hip_x = float(np.average(c[sel, 0], weights=cnt[have][sel]))
    jh = int(np.clip(np.searchsorted(ys, yh), 0, len(ys) - 1))
    prof = _largest_component(grid.solid[:, jh, :] & (np.abs(xs - hip_x) < 0.12 * H)[:, None])
    kk = np.flatnonzero(prof.any(axis=0))
    z0, z1 = zs[kk[0]] - grid.size / 2, zs[kk[-1]] + grid.size / 2
    hip_xz = np.array([hip_x, z0 + s.hip_depth_fraction * (z1 - z0)])
    yk_ratio = ya + s.knee_ratio * (yh - ya)
    yk_height = floor + s.knee_height * H
    yk = s.knee_blend * yk_ratio + (1 - s.knee_blend) * yk_height
    knee_xz = _interp_rows(y, yk, ndimage.uniform_filter1d(c, 3, axis=0))
    # Knee depth: a share of the leg's section from the back (the hamstrings and calf
    # behind the joint outweigh the patella in front; the centroid lies behind it).
    jk = int(np.clip(np.searchsorted(ys, yk), 0, len(ys) - 1))
    kk = np.flatnonzero(mask[:, jk, :].any(axis=0))
    if len(kk):
        z0, z1 = zs[kk[0]] - grid.size / 2, zs[kk[-1]] + grid.size / 2
        knee_xz[1] = z0 + s.knee_depth_fraction * (z1 - z0)
    out[f"{side}Foot"] = np.array([ankle_xz[0], ya, ankle_xz[1]])
    out[f"{side}LowerLeg"] = np.array([knee_xz[0], yk, knee_xz[1]])
    out[f"{side}UpperLeg"] = np.array([hip_xz[0], yh, hip_xz[1]])
    # Toes: the ball of the foot, most of the way from the ankle to the toe tip.
    foot = mask & (ys[None, :, None] < floor + 0.03 * H)
    idx = np.argwhere(foot)
    zf = zs[idx[:, 2]]
    front = idx[zf >= zf.max() - 0.01 * H]          # the toes' front, not one voxel of it
    tip_p = grid.centres(front).mean(axis=0)
    t = np.array([ankle_xz[0], ya, ankle_xz[1]])
    toes = t + 0.68 * (tip_p - t)
    toes[1] = floor + 0.3 * (ya - floor)
    out[f"{side}Toes"] = toes
    marks[f"{side}_toe_tip"] = tip_p


# --------------------------------------------------------------------------- arms


def _arm_bands(g: VoxelGraph, tip: int, bw: float, max_d: float):
    d = g.geodesic(tip, limit=max_d)
    ok = np.isfinite(d)
    band = np.floor(d[ok] / bw).astype(np.int64)
    nb = int(band.max()) + 1
    P = g.points[ok]
    cnt = np.bincount(band, minlength=nb).astype(np.float64)
    cen = np.stack([np.bincount(band, P[:, k], nb) for k in range(3)], 1) / np.maximum(cnt, 1)[:, None]
    zr = np.stack([np.full(nb, np.inf), np.full(nb, -np.inf)], 1)
    np.minimum.at(zr[:, 0], band, P[:, 2])
    np.maximum.at(zr[:, 1], band, P[:, 2])
    return cnt, cen, zr


def _outer_profile(sil: np.ndarray, origin: np.ndarray, h: float, p0: np.ndarray, u: np.ndarray,
                   n: np.ndarray, ts: np.ndarray, max_o: float) -> np.ndarray:
    """Distance ``o(t)`` along ``n`` from the points ``p0 + u t`` of a line (2-D, the
    frontal plane) to the edge of the silhouette ``sil`` (nx, ny); 0 where the point
    itself is outside, ``max_o`` where no edge is that near."""
    ks = (np.arange(max(int(max_o / (0.5 * h)), 1)) + 1) * 0.5 * h
    pts = p0[None, None, :] + ts[:, None, None] * u[None, None, :] + ks[None, :, None] * n[None, None, :]
    ij = np.floor((pts - origin[None, None, :2]) / h).astype(np.int64)
    for k in range(2):
        np.clip(ij[..., k], 0, sil.shape[k] - 1, out=ij[..., k])
    inside = sil[ij[..., 0], ij[..., 1]]
    o = np.where(inside.all(axis=1), max_o, ks[np.argmax(~inside, axis=1)] - 0.25 * h)
    c = np.floor((p0[None, :] + ts[:, None] * u[None, :] - origin[None, :2]) / h).astype(np.int64)
    on = sil[np.clip(c[:, 0], 0, sil.shape[0] - 1), np.clip(c[:, 1], 0, sil.shape[1] - 1)]
    return np.where(on, o, 0.0)


def _normal(u: np.ndarray, side: str) -> np.ndarray:
    """The unit normal of the 2-D direction ``u`` on the arm's outer side: upwards, or
    away from the body for an arm hanging straight down."""
    n = np.array([u[1], -u[0]])
    if n[1] < 0 or (abs(n[1]) < 1e-9 and n[0] * (1.0 if side == "left" else -1.0) < 0):
        n = -n
    return n


def _outer_axis(sil, origin, h, tt, a0, a1, side, fraction):
    """The upper arm's axis in the frontal plane, re-placed between its silhouette's
    edges: ``fraction`` of the arm's width from the outer edge (the humerus lies nearer
    the deltoid's side than the centroid does, the bulk of the biceps, triceps and
    coracobrachialis being on the inner side). Sections whose inner edge is not free
    (the arm against the torso) keep the centroid line."""
    L1 = float(np.linalg.norm(a1[:2]))
    if L1 < 1e-9 or len(tt) < 3:
        return a0, a1
    u = a1[:2] / L1
    n = _normal(u, side)
    base = a0[None, :2] + tt[:, None] * a1[None, :2]
    reach = 0.25                                    # metres: wider than any arm
    o = _outer_profile(sil, origin, h, base[0], u, n, (tt - tt[0]) * L1, reach)
    i = _outer_profile(sil, origin, h, base[0], u, -n, (tt - tt[0]) * L1, reach)
    ok = (o > 0) & (i > 0) & (o < reach) & (i < reach) & (i < 2.0 * o) & (o < 2.0 * i)
    if ok.sum() < 3:
        return a0, a1
    shift = (o - fraction * (o + i))[ok]
    xy = base[ok] + shift[:, None] * n[None, :]
    b0, b1 = _line_fit(tt[ok], xy)
    return np.array([b0[0], b0[1], a0[2]]), np.array([b1[0], b1[1], a1[2]])


def _shoulder_cap(sil, origin, h, a0, a1, t_lo, t_hi, side, s: FitSettings):
    """The shoulder joint's parameter on the upper arm's axis line ``a0 + a1 t`` from
    the outer contour of the frontal silhouette (None when no cap is found).

    Along the free upper arm the contour on the arm's outer side (the side away from
    the torso, upwards for a raised arm) runs parallel to the axis at the arm's
    half-width; over the shoulder it curves in, round the deltoid cap, whose centre of
    curvature is the head of the humerus. The joint lies ``shoulder_cap_depth`` cap
    radii (the contour's largest distance from the axis) before the point where the
    contour has fallen to ``shoulder_cap_drop`` of that distance. The contour does not
    depend on where the arm's cross-sections meet the torso: an arm hanging against
    the chest merges with it far below the shoulder, a heavy deltoid or latissimus
    pulls the sections' centroids off the joint."""
    L1 = float(np.linalg.norm(a1[:2]))
    if L1 < 1e-9:
        return None
    u = a1[:2] / L1
    n = _normal(u, side)
    ts = np.arange(t_lo, t_hi, 0.5 * h)
    if len(ts) < 8:
        return None
    o = ndimage.uniform_filter1d(_outer_profile(sil, origin, h, a0[:2], u, n, ts * L1, 0.25 * (t_hi - t_lo)),
                                 3)
    run = np.maximum.accumulate(o)
    low = o < s.shoulder_cap_drop * run
    drop = np.flatnonzero(low[:-2] & low[1:-1] & low[2:])
    # The cap curves in for good: within 1.5 cap radii the contour falls to half the
    # cap's height (a narrowing above the elbow, where the contour widens again, is no
    # cap).
    span = 1.5 * run / (0.5 * h * L1)
    drop = [j for j in drop if j > 0 and o[j:j + max(3, int(span[j])) + 1].min() < 0.5 * run[j]]
    if not drop:
        return None
    j = int(drop[0])
    cap = float(run[j])
    # A deltoid cap is at most a few times the free arm's half-width: a larger one is
    # the trapezius, neck and head seen past a raised arm's shoulder.
    free = float(np.median(o[:max(j // 3, 1)]))
    if cap > s.shoulder_cap_max * max(free, h):
        return None
    o0, o1 = o[j - 1], o[j]
    f = float(np.clip((s.shoulder_cap_drop * cap - o0) / (o1 - o0), 0.0, 1.0)) if o1 != o0 else 0.0
    t_drop = ts[j - 1] + f * (ts[j] - ts[j - 1])
    return t_drop - s.shoulder_cap_depth * cap / L1, cap


def _armpit(sil: np.ndarray, origin: np.ndarray, h: float, a0: np.ndarray, a1: np.ndarray,
            t_lo: float, t_hi: float, s: FitSettings):
    """The shoulder joint's parameter on the upper arm's axis line ``a0 + a1 t`` of a
    raised arm from the armpit (None for an arm hanging steeper than
    ``s.armpit_max_drop`` degrees below horizontal, or where no armpit is found).

    From each point of the axis a vertical ray goes down through the frontal
    silhouette ``sil``: along the free upper arm it leaves the arm after the arm's
    vertical thickness; over the armpit it runs on into the torso below. The shoulder
    joint lies above the armpit, where the ray first stays inside for
    ``s.armpit_growth`` times the free arm's thickness: along the arm within 1 cm of
    MakeHuman's shoulder joints on four of its five bodies, 2.5 cm on the fifth, from a
    T-pose to 30 degrees below horizontal, where the contour above the arm often shows
    no deltoid cap (it runs on into the trapezius).
    Returns (parameter, the free arm's vertical thickness in metres)."""
    L1 = float(np.linalg.norm(a1[:2]))
    if L1 < 1e-9:
        return None
    u = a1[:2] / L1                                 # towards the torso
    if np.degrees(np.arcsin(np.clip(u[1], -1.0, 1.0))) > s.armpit_max_drop:
        return None
    ts = np.arange(t_lo, t_hi, 0.5 * h)
    if len(ts) < 8:
        return None
    reach = 0.25                                    # metres: deeper than any arm
    d = _outer_profile(sil, origin, h, a0[:2] + t_lo * a1[:2], u, np.array([0.0, -1.0]),
                       (ts - t_lo) * L1, reach)
    d = ndimage.uniform_filter1d(d, 3)
    free = float(np.median(d[:max(len(ts) // 6, 3)]))
    if not 0 < free < 0.5 * reach:
        return None
    up = np.flatnonzero(d >= s.armpit_growth * free)
    if len(up) == 0 or up[0] == 0:
        return None
    j = int(up[0])
    f = float(np.clip((s.armpit_growth * free - d[j - 1]) / max(d[j] - d[j - 1], 1e-9), 0.0, 1.0))
    return ts[j - 1] + f * (ts[j] - ts[j - 1]), free


def _front_of(solid: np.ndarray, origin: np.ndarray, h: float, xy) -> float | None:
    """The largest z of the volume in the column through (x, y), or None if empty."""
    i, j = (int(np.floor((xy[k] - origin[k]) / h)) for k in range(2))
    if not (0 <= i < solid.shape[0] and 0 <= j < solid.shape[1]):
        return None
    kk = np.flatnonzero(solid[i, j])
    return None if len(kk) == 0 else float(origin[2] + (kk[-1] + 1.0) * h)


def _upper_arm_score(length: float, good: tuple[float, float]) -> float:
    """Score of the upper arm's length (shoulder to elbow, a fraction of the height):
    1 within ``good``, 0 at 0.04 H shorter or 0.05 H longer. A shoulder placed down
    the arm (an arm lying against the torso, merging with it far below the shoulder,
    with no cue above) makes it much shorter than a person's (0.13-0.17 H)."""
    return min(_score(length, good[0], good[0] - 0.04), _score(length, good[1], good[1] + 0.05))


def _narrowing_point(t: np.ndarray, seg: np.ndarray, palm: int, level: float) -> float:
    """The parameter (metres of geodesic distance, ``t`` per band) where the section
    sizes ``seg`` (bands ``palm`` onwards) first fall to ``level`` of the way from the
    palm's size ``seg[0]`` down to their minimum, linearly interpolated between the two
    bands around it."""
    thresh = seg.min() + level * (seg[0] - seg.min())
    b = int(np.argmax(seg <= thresh))
    if b == 0:
        return float(t[palm])
    f = (seg[b - 1] - thresh) / max(seg[b - 1] - seg[b], 1e-9)
    return float(t[palm + b - 1] + f * (t[palm + b] - t[palm + b - 1]))


def _fit_arm(g: VoxelGraph, tip: int, H: float, s: FitSettings, side: str, out: dict, marks: dict,
             checks: dict, h: float, sil: np.ndarray, solid: np.ndarray, origin: np.ndarray, x_mid: float):
    bw = h
    cnt, cen, zr = _arm_bands(g, tip, bw, 0.75 * H)
    t = (np.arange(len(cnt)) + 0.5) * bw           # geodesic distance of each band
    nb = len(cnt)
    valid = cnt > 0

    def band(dist):
        return int(np.clip(round(dist / bw), 0, nb - 1))

    # Wrist: where the cross-section narrows from the palm (with the thumb) to the
    # wrist; a hand no wider there than its wrist (a mitten) gives no such cue, and the
    # wrist is then the hand's length (Winter: 0.108 H) from the fingertip.
    b_palm0, b_palm1 = band(0.03 * H), band(0.12 * H)
    palm = b_palm0 + int(np.argmax(cnt[b_palm0:b_palm1 + 1]))
    b_w1 = band(0.17 * H)
    seg = cnt[palm:b_w1 + 1]
    cmin = seg.min()
    smooth = ndimage.uniform_filter1d(cen, 3, axis=0)
    if cmin <= s.wrist_narrowing * cnt[palm]:
        wrist_t = _narrowing_point(t, seg, palm, s.wrist_level) + s.wrist_beyond * H
        wrist_b = band(wrist_t)
    else:
        # The hand's length in a straight line from the fingertip (geodesic distances
        # on the voxel graph run a few per cent long).
        reach = np.linalg.norm(smooth - g.points[tip], axis=1)
        ok_b = np.flatnonzero(valid & (reach >= s.hand_length * H))
        wrist_b = int(ok_b[0]) if len(ok_b) else band(s.hand_length * H)
        if wrist_b > 0 and reach[wrist_b] > reach[wrist_b - 1]:
            f = (s.hand_length * H - reach[wrist_b - 1]) / (reach[wrist_b] - reach[wrist_b - 1])
            wrist_t = t[wrist_b - 1] + float(np.clip(f, 0.0, 1.0)) * bw
        else:
            wrist_t = t[wrist_b]
    checks[f"{side}_wrist"] = 1.0 if cmin <= s.wrist_narrowing * cnt[palm] else 0.8
    marks[f"{side}_wrist_narrowing"] = float(cmin / max(cnt[palm], 1.0))
    # Junction with the torso: the profile jumps above the arm's own cross-section.
    # The arm itself thickens slowly towards the shoulder; at the junction the level
    # sets start to cut the torso and their size doubles within 0.04 H.
    start = band(0.22 * H)
    lag = max(3, int(round(0.04 * H / bw)))
    junction_b = None
    for b in range(max(start, lag), nb - 2):
        if all(cnt[b + q] > 2.0 * cnt[b + q - lag] for q in range(3)):
            junction_b = b
            break
    found_junction = junction_b is not None
    checks[f"{side}_arm_junction"] = 1.0 if found_junction else 0.0
    if junction_b is None:
        junction_b = band(0.40 * H)
    t_j = t[junction_b]
    wrist = _interp_rows(t[valid], wrist_t, smooth[valid])

    def shoulder_t(ua):
        """The shoulder's parameter along the geodesic curve, the upper arm's line
        (through the band centroids ``ua``), the cap's radius and which cue placed it:
        the outer contour's cap where it is found beyond the junction, else the armpit
        of a raised arm, else just past the junction."""
        a0, a1 = _line_fit(t[ua], cen[ua])
        if s.arm_outer_fraction is not None:
            a0, a1 = _outer_axis(sil, origin, h, t[ua], a0, a1, side, s.arm_outer_fraction)
        t_junc = t_j + s.shoulder_beyond_junction * H
        cap = _shoulder_cap(sil, origin, h, a0, a1, t[ua[0]], t_j + 0.25 * H, side, s)
        # (A cap on the far side of the neck is the head's, seen past the shoulder.)
        if cap is not None and cap[0] >= t_junc - 0.03 * H and \
                abs(a0[0] + a1[0] * cap[0] - x_mid) >= s.shoulder_min_lateral * H:
            return cap[0], a0, a1, cap[1], "cap"
        pit = _armpit(sil, origin, h, a0, a1, t[ua[0]], t_j + 0.25 * H, s)
        if pit is not None:
            return pit[0], a0, a1, None, "armpit"
        return t_junc, a0, a1, None, "junction"

    # A first upper-arm line from the sections below the junction, for the shoulder.
    lo_b = wrist_b + int(0.65 * (junction_b - wrist_b))
    ua0 = np.arange(lo_b, junction_b)
    ua0 = ua0[valid[ua0]]
    if len(ua0) < 3:
        ua0 = np.arange(max(junction_b - 4, 0), junction_b + 1)
    sh_t, *_, cue = shoulder_t(ua0)
    if not found_junction and cue == "armpit":
        # A raised arm whose sections widen too gradually into the shoulder (a heavy
        # deltoid and trapezius): the armpit stands in for the junction.
        junction_b, t_j = band(sh_t), t[band(sh_t)]
    # Elbow: the bend of the medial curve between wrist and junction.
    lo, hi = wrist_b + 2, min(junction_b, band(sh_t)) - 2
    idx = np.arange(lo, hi + 1)
    idx = idx[valid[idx]]
    kink = _kink_fit(t[idx], cen[idx], margin=max(3, len(idx) // 6)) if len(idx) >= 10 else None
    # The anatomical ratio along the curve between shoulder and wrist; where the arm
    # is bent, a weighted mean of the bend and the ratio (two independent estimates;
    # the bend of the centroid curve is pulled by the bulk of the biceps and forearm
    # flexors, so it weighs less). A straight arm has no other cue than the proportion
    # of the upper arm to the forearm.
    angle = kink[2] if kink is not None else 0.0
    bent = kink is not None and angle >= s.elbow_min_bend
    ratio = s.elbow_ratio if bent else s.straight_elbow_ratio
    ratio_t = sh_t - ratio * (sh_t - wrist_t)
    by_ratio = _interp_rows(t[valid], ratio_t, smooth[valid])
    if bent:
        w = s.elbow_blend
        elbow = w * kink[1] + (1 - w) * by_ratio
        eb = band(w * kink[0] + (1 - w) * ratio_t)
    else:
        elbow = by_ratio
        eb = band(ratio_t)
    # Depth: the elbow's axis (trochlea, capitulum) lies behind the middle of the arm,
    # the flexors in front of it; a fixed share of the section's depth from its back.
    near = np.arange(max(eb - 1, 0), min(eb + 2, nb))
    near = near[valid[near]]
    if len(near):
        z0, z1 = float(zr[near, 0].min()) - h / 2, float(zr[near, 1].max()) + h / 2
        elbow[2] = z0 + s.elbow_depth_fraction * (z1 - z0)
    ua = np.arange(eb + 2, junction_b)
    ua = ua[valid[ua]]
    if len(ua) >= 6:
        # Only the arm's own sections: not those already reaching into the armpit.
        base_cnt = np.median(cnt[ua[:len(ua) // 2]])
        ua = ua[cnt[ua] <= s.arm_section_growth * base_cnt]
    if len(ua) < 3:
        ua = np.arange(max(eb - 1, 0), junction_b + 1)
    sh_t, a0, a1, cap, cue = shoulder_t(ua)
    if not found_junction and cue == "armpit":
        checks[f"{side}_arm_junction"] = 0.9
    shoulder = a0 + a1 * sh_t
    # Depth: the front of the shoulder lies a nearly constant depth in front of the
    # joint (the anterior deltoid over the humeral head); behind it a muscular back
    # (latissimus, teres, trapezius) or the arm's own sections pull a centroid off.
    # The line's slope in z is unreliable where a muscular arm blends into the torso.
    z_sections = float(np.median(cen[ua, 2]))
    front = _front_of(solid, origin, h, shoulder[:2])
    if front is not None:
        shoulder[2] = s.shoulder_front_blend * (front - s.shoulder_front_depth * H) + \
            (1 - s.shoulder_front_blend) * z_sections
    else:
        shoulder[2] = z_sections
    arm_len = sh_t
    checks[f"{side}_arm_length"] = min(_score(arm_len / H, 0.30, 0.18), _score(arm_len / H, 0.47, 0.6))
    marks[f"{side}_upper_arm"] = float(np.linalg.norm(shoulder - elbow) / H)
    checks[f"{side}_upper_arm"] = _upper_arm_score(marks[f"{side}_upper_arm"], s.upper_arm_range)
    out[f"{side}Hand"] = wrist
    out[f"{side}LowerArm"] = elbow
    out[f"{side}UpperArm"] = shoulder
    marks[f"{side}_fingertip"] = g.points[tip]
    marks[f"{side}_arm_junction"] = cen[junction_b]
    marks[f"{side}_elbow_bend_deg"] = float(angle)
    marks[f"{side}_shoulder_cap"] = float(cap) if cap is not None else 0.0
    marks[f"{side}_shoulder_cue"] = cue
    marks[f"{side}_bands"] = [int(wrist_b), int(eb), int(junction_b), int(palm)]


# --------------------------------------------------------------------------- head, neck, spine


def _central_sections(grid: VoxelGrid, mask: np.ndarray, j_lo: int, j_hi: int, x_mid: float,
                      z_mid: float):
    """Per horizontal slice j in [j_lo, j_hi): the 2-D component nearest (x_mid, z_mid).
    Rows (j, area in cells, x extent, z min, z max, centroid x, centroid z); empty
    slices have area 0 and NaN elsewhere. One labelling for all slices (a structure
    that connects only within a slice)."""
    xs, ys, zs = _axes(grid)
    j_lo, j_hi = max(j_lo, 0), min(j_hi, grid.shape[1])
    sub = mask[:, j_lo:j_hi, :]
    structure = np.zeros((3, 3, 3), bool)
    structure[:, 1, :] = ndimage.generate_binary_structure(2, 1)
    lab, n = ndimage.label(sub, structure)
    rows = np.full((j_hi - j_lo, 7), np.nan)
    rows[:, 0] = np.arange(j_lo, j_hi)
    rows[:, 1] = 0
    if n == 0:
        return rows
    ii, jj, kk = np.nonzero(lab)
    ll = lab[ii, jj, kk]
    d = (xs[ii] - x_mid) ** 2 + (zs[kk] - z_mid) ** 2
    # Per slice, the label of its voxel nearest the reference point.
    order = np.lexsort((d, jj))
    first = order[np.r_[True, np.diff(jj[order]) != 0]]
    chosen = np.zeros(n + 1, bool)
    chosen[ll[first]] = True
    m = chosen[ll]
    ii, jj, kk = ii[m], jj[m], kk[m]
    cnt = np.bincount(jj, minlength=j_hi - j_lo).astype(np.float64)
    have = cnt > 0
    rows[:, 1] = cnt
    x, z = xs[ii], zs[kk]
    big = np.full(j_hi - j_lo, np.inf)
    xmin = big.copy()
    np.minimum.at(xmin, jj, x)
    xmax = -big
    np.maximum.at(xmax, jj, x)
    zmin = big.copy()
    np.minimum.at(zmin, jj, z)
    zmax = -big
    np.maximum.at(zmax, jj, z)
    rows[have, 2] = (xmax - xmin)[have] + grid.size
    rows[have, 3] = zmin[have]
    rows[have, 4] = zmax[have]
    rows[have, 5] = (np.bincount(jj, x, j_hi - j_lo) / np.maximum(cnt, 1))[have]
    rows[have, 6] = (np.bincount(jj, z, j_hi - j_lo) / np.maximum(cnt, 1))[have]
    return rows


def _nape(y: np.ndarray, zmin: np.ndarray, ok: np.ndarray, neck_y: float, chin: float, top: float,
          step: float, h: float) -> float | None:
    """The nape's height (metres) from the back edges ``zmin`` of the head-neck column's
    horizontal sections at heights ``y`` (``ok``: non-empty): going up from the back
    of the neck's most forward point (between the narrowest neck ``neck_y`` and 0.3 of
    the head above the chin), the first section whose back edge lies ``step`` of the
    way back to the back of the head. None where the head does not stand out behind the
    neck by a voxel ``h``."""
    head = ok & (y > chin) & (y < top)
    neck = np.flatnonzero(ok & (y >= neck_y) & (y <= chin + 0.3 * (top - chin)))
    if len(neck) == 0 or not head.any():
        return None
    k0 = neck[int(np.argmax(zmin[neck]))]
    back_neck, back_head = zmin[k0], float(np.min(zmin[head]))
    if back_neck - back_head < h:
        return None
    reached = np.flatnonzero(ok & (y > y[k0]) & (zmin <= back_neck - step * (back_neck - back_head)))
    if len(reached) == 0:
        return None
    return float(y[reached[0]] - h / 2)


def _chin_step(front: np.ndarray, H: float, h: float) -> int:
    """The chin in the front edges ``front`` (metres, one per horizontal section ``h``
    apart, going up): the step between sections k and k + 1 where the edge recedes
    most, going down, within the stretch of 0.015 H over which it recedes most (a chin
    that recedes over several sections outweighs a nose's single step). The edge is
    closed over 0.02 H first: a voxel column on the midline can find the gap between
    the lips, whose step back would outweigh the chin's."""
    front = ndimage.grey_closing(front, size=max(3, int(round(0.02 * H / h))), mode="nearest")
    w = int(np.clip(round(0.015 * H / h), 1, len(front) - 1))
    i = int(np.argmax(front[w:] - front[:-w]))
    return i + int(np.argmax(np.diff(front[i:i + w + 1])))


def _fit_head_neck(grid, upper, top, H, x_mid, z_mid, shoulder_y, s: FitSettings, out, marks, checks):
    xs, ys, zs = _axes(grid)
    h = grid.size
    j_lo = int(np.searchsorted(ys, shoulder_y - 0.05 * H))
    j_hi = int(np.searchsorted(ys, top)) + 1
    sec = _central_sections(grid, upper, j_lo, j_hi, x_mid, z_mid)
    y = ys[sec[:, 0].astype(int)]
    area, width, zmin, zmax, cz = sec[:, 1], sec[:, 2], sec[:, 3], sec[:, 4], sec[:, 6]
    ok = area > 0
    head_sel = np.flatnonzero(ok & (y > max(shoulder_y, top - 0.25 * H)) & (y < top - 0.07 * H))
    if len(head_sel) < 4:
        raise RigError("no head found above the shoulders", 0.0, checks)
    k = _chin_step(zmax[head_sel], H, h)
    chin = 0.5 * (y[head_sel[k]] + y[head_sel[k + 1]])
    head_h = top - chin
    checks["head_size"] = min(_score(head_h / H, 0.11, 0.06), _score(head_h / H, 0.2, 0.3))
    # Narrowest neck between the shoulder joints and the chin.
    sel = np.flatnonzero(ok & (y > shoulder_y) & (y < chin))
    if len(sel) == 0:
        raise RigError("no neck found between the shoulders and the chin", 0.0, checks)
    amin = area[sel].min()
    k_neck = int(np.round(np.median(sel[area[sel] <= amin * 1.06])))
    neck_min_y = y[k_neck]
    # Neck joint: the mean of "below the chin", "below the narrowest neck" and, where
    # a shoulder line (the section widening to 2.5 neck widths) is found, "halfway
    # between it and the narrowest neck".
    estimates = [chin - s.neck_below_chin * H, neck_min_y - s.neck_below_narrowest * H]
    below = np.flatnonzero(ok & (y < neck_min_y) & (width > 2.5 * width[k_neck]))
    if len(below):
        shoulder_top = y[below.max()] + h / 2
        if shoulder_top > shoulder_y - 0.02 * H:
            estimates.append(0.5 * (neck_min_y + shoulder_top))
        marks["shoulder_line"] = [x_mid, shoulder_top, z_mid]
    neck_y = float(np.mean(estimates))
    # Head joint (skull base): a share of the head's height above the chin, but not
    # more than a little above the nape, where the back of the sections moves back from
    # the neck to the occiput (MakeHuman's joint-head lies within 0.6 cm of it on four
    # of its five bodies). A head of other proportions than a person's (a toy's, a
    # cartoon's: a fifth of the height) sits on its neck at the nape too.
    head_y = chin + s.head_fraction * head_h
    nape = _nape(y, zmin, ok, neck_min_y, chin, top, s.nape_step, h)
    if nape is not None:
        head_y = min(head_y, nape + s.head_above_nape * H)
        marks["nape"] = [x_mid, nape, z_mid]
    # Neck depth: a fixed depth behind the throat (the cervical spine lies in the back
    # half of the neck, behind the larynx and trachea); the section's centroid would be
    # pulled back by a heavy trapezius or hair.
    zmax_f = np.nan_to_num(zmax, nan=z_mid)
    neck_z = np.interp(neck_y, y, zmax_f) - s.neck_behind_throat * H
    kh = int(np.argmin(np.abs(y - head_y)))
    # The skull base rests on the cervical spine: a fixed share of the head's section
    # from its back (the face in front), but never behind the neck joint (a head with
    # no face, or one much deeper than the neck, would put it behind the neck).
    head_z = max(zmin[kh] + s.head_depth_fraction * (zmax[kh] - zmin[kh]), neck_z)
    out["neck"] = np.array([x_mid, neck_y, neck_z])
    out["head"] = np.array([x_mid, head_y, head_z])
    kj = int(np.argmin(np.abs(y - (chin + 0.015 * H))))
    jaw = [x_mid, y[kj], zmin[kj] + 0.75 * (zmax[kj] - zmin[kj])]
    marks.update(chin=[x_mid, chin, z_mid], neck_min=[x_mid, neck_min_y, cz[k_neck]], jaw=jaw,
                 head_top=[x_mid, top, head_z])


# --------------------------------------------------------------------------- the fit


#: Joints whose position depends on the arm's pose: mirrored, they are compared by the
#: length of their bone from the parent, not by position.
_ARM_POSE_JOINTS = ("LowerArm", "Hand")


def _asymmetry(out: dict, x_mid: float) -> float:
    """The largest difference (metres) between mirrored joints: positions mirrored
    about the plane x = ``x_mid`` for the legs, the shoulders and the upper arms'
    roots; bone lengths for the elbows and wrists (each arm may be in its own pose)."""
    asym = []
    for n_ in NAMES:
        if not n_.startswith("left"):
            continue
        p, q = out[n_], out["right" + n_[4:]]
        if n_[4:] in _ARM_POSE_JOINTS:
            parent = NAMES[PARENTS[INDEX[n_]]][4:]
            lp = np.linalg.norm(p - out["left" + parent])
            lq = np.linalg.norm(q - out["right" + parent])
            asym.append(abs(lp - lq))
        else:
            asym.append(np.linalg.norm([p[0] - x_mid + (q[0] - x_mid), p[1] - q[1], p[2] - q[2]]))
    return float(max(asym))


def fit_skeleton(grid: VoxelGrid, settings: FitSettings = FitSettings()) -> SkeletonFit:
    """Fit the canonical humanoid to ``grid`` (canonical frame); see the module docstring."""
    s = settings
    solid = grid.solid
    xs, ys, zs = _axes(grid)
    h = grid.size
    occupied = np.flatnonzero(solid.any(axis=(0, 2)))
    if len(occupied) < 16:
        raise RigError(f"the volume is only {len(occupied)} voxels tall: too coarse to fit a skeleton")
    floor = ys[occupied[0]] - h / 2
    top = ys[occupied[-1]] + h / 2
    H = top - floor
    checks: dict[str, float] = {}
    marks: dict = {"floor": float(floor), "top": float(top), "height": float(H)}
    out: dict[str, np.ndarray] = {}

    legs = _find_legs(grid, floor, H, checks)
    crotch = legs.crotch
    marks["crotch"] = crotch
    for side, mask in zip(("left", "right"), legs.masks):
        _fit_leg(grid, mask, floor, H, crotch, s, side, out, marks)
    ul, ur = out["leftUpperLeg"], out["rightUpperLeg"]
    x_mid = 0.5 * (ul[0] + ur[0])
    hips = 0.5 * (ul + ur)
    hips[1] += s.pelvis_above_hips * H
    hips[2] += 0.005 * H
    out["hips"] = hips

    # Upper body: everything but the legs below the crotch.
    upper = solid & ~legs.masks[0] & ~legs.masks[1]
    lab, n = ndimage.label(upper)
    if n > 1:
        sizes = np.bincount(lab.ravel())
        sizes[0] = 0
        upper = lab == int(np.argmax(sizes))
    g = VoxelGraph(upper, grid.origin, h)
    # Chest root: the deepest voxel of the midline at 0.3 H above the crotch.
    yr = crotch + 0.3 * H
    near = np.flatnonzero((np.abs(g.points[:, 1] - yr) < 2 * h) & (np.abs(g.points[:, 0] - x_mid) < 0.05 * H))
    if len(near) == 0:
        raise RigError("no torso above the crotch", 0.0, checks)
    centre = g.points[near].mean(axis=0)
    root = int(near[np.argmin(np.linalg.norm(g.points[near] - centre, axis=1))])
    z_mid = float(g.points[root, 2])
    d0 = g.geodesic(root)
    sil = solid.any(axis=2)                         # the frontal silhouette
    lateral = np.abs(g.points[:, 0] - x_mid) > 0.08 * H
    for side, sign in (("left", 1.0), ("right", -1.0)):
        cand = np.flatnonzero(lateral & (np.sign(g.points[:, 0] - x_mid) == sign) & np.isfinite(d0))
        if len(cand) == 0:
            raise RigError(f"no {side} arm: nothing lateral of the torso on the {side}", 0.0, checks)
        tip = int(cand[np.argmax(d0[cand])])
        _fit_arm(g, tip, H, s, side, out, marks, checks, h, sil, solid, grid.origin, x_mid)
    shoulder_y = 0.5 * (out["leftUpperArm"][1] + out["rightUpperArm"][1])
    _fit_head_neck(grid, upper, top, H, x_mid, z_mid, shoulder_y, s, out, marks, checks)

    # Spine: fractions of the way from hips to neck, on the torso's centre line.
    neck = out["neck"]
    j0 = int(np.searchsorted(ys, hips[1]))
    j1 = int(np.searchsorted(ys, neck[1]))
    sec = _central_sections(grid, upper | legs.masks[0] | legs.masks[1], j0, j1 + 1, x_mid, z_mid)
    sy = ys[sec[:, 0].astype(int)]
    szc = np.nan_to_num(sec[:, 6], nan=z_mid)
    for name, f in zip(("spine", "chest", "upperChest"), s.spine_fractions):
        yq = hips[1] + f * (neck[1] - hips[1])
        zq = np.interp(yq, sy, szc)
        out[name] = np.array([x_mid, yq, zq])
    # Shoulders (clavicles): a fifth of the way from the neck base to the shoulder joint.
    for side in ("left", "right"):
        sh = out[f"{side}UpperArm"]
        base = np.array([x_mid, sh[1], out["upperChest"][2]])
        out[f"{side}Shoulder"] = base + 0.2 * (sh - base)

    # Plausibility of the whole: symmetry of mirrored joints, order along the body.
    checks["symmetry"] = _score(_asymmetry(out, x_mid) / H, 0.05, 0.15)
    order_ok = (out["head"][1] > out["neck"][1] > out["leftUpperArm"][1] - 0.05 * H
                and out["hips"][1] > out["leftLowerLeg"][1] > out["leftFoot"][1])
    checks["joint_order"] = 1.0 if order_ok else 0.0

    positions = np.stack([out[n_] for n_ in NAMES])
    confidence = float(min(checks.values()))
    fit = SkeletonFit(positions, confidence, checks,
                      {k: (v if isinstance(v, str) else np.asarray(v).tolist() if not np.isscalar(v)
                           else float(v))
                       for k, v in marks.items()})
    if confidence < s.min_confidence:
        worst = sorted(checks.items(), key=lambda kv: kv[1])[:3]
        raise RigError(f"the mesh does not look like a standing humanoid (confidence "
                       f"{confidence:.2f} < {s.min_confidence:.2f}; weakest checks: "
                       + ", ".join(f"{k} {v:.2f}" for k, v in worst) + ")" + _hint(worst[0][0]),
                       confidence, checks)
    return fit


def _hint(check: str) -> str:
    """What to do about the failing ``check`` (empty where there is nothing to add)."""
    if check.endswith(("_upper_arm", "_arm_junction", "_arm_length")):
        return (": the arms could not be told apart from the torso (an arm held against the "
                "body, or out of reach); capture the subject with the arms held away from the "
                "body, in an A- or T-pose")
    return ""
