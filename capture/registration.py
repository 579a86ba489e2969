"""Contour-coherence registration of wide-baseline range scans, rigid then piecewise rigid.

The method is the seed's (Wang, Choi, Medioni, "3D modeling from wide baseline range
scans using contour coherence", CVPR 2014, sections 3.2-3.3; issue 5 item 7). Scans a
quarter turn apart barely overlap, so shape-based ICP has little to hold on to; but
the *silhouette* of one scan must agree with the silhouettes that the other scans cast
into its camera. For every ordered pair (i observed, j predicted):

1. observed contour: the occluding-contour pixels of scan i's own depth image (silhouette
   boundary plus the near side of depth jumps, not the image border;
   :func:`capture.scan.apparent_contour`), each with its outward normal and the viewing
   ray through it (moved half a pixel outward, where the edge lies on average);
2. predicted contour: scan j's points re-projected into camera i and z-buffered into a
   depth image (:func:`capture.scan.splat`), whose occluding contour is taken the same
   way; each contour pixel remembers the 3D point of scan j behind it (the outermost one
   in the pixel, for sub-pixel accuracy). Points that cannot lie on camera i's apparent
   contour are pruned: their normal must be nearly perpendicular to camera i's viewing
   ray (within 60 degrees at first, 78 at the end) and, projected into the image, point
   the way the contour's outward normal does (this drops the false contour that scan j's
   own data boundary makes inside the silhouette);
3. correspondences: for each predicted point, the closest observed contour pixel in the
   image whose outward normal agrees (cKDTree, k nearest), within a distance gate that
   shrinks geometrically over the first iterations; a predicted point that falls outside
   the observed silhouette is misaligned for sure and keeps the initial, wide gate;
4. energy (the paper's Eq. 1): the distance in metres between the 3D point of scan j,
   mapped into camera i by the current poses, and the viewing ray of camera i through
   the observed contour pixel; the solve minimises its component across the contour
   (``residual="plane"``, the distance to the plane through the ray tangent to the
   contour, which converges far faster, as point-to-plane ICP does) or all of it
   (``"ray"``), summed over all pairs, over all camera poses jointly (the first scan
   fixed): Levenberg-Marquardt (``scipy.optimize.least_squares(method="lm")``, analytic
   Jacobian), each pose updated by a rotation vector about the subject's centre and a
   translation;
5. correspondences are re-found and the solve repeated (an ICP-like outer loop with
   Huber re-weighting) until the poses stop moving or the residual stalls; every
   iteration's gate, correspondences and RMS Eq. 1 distance are recorded.

Piecewise rigid (:func:`register_piecewise`): the front scan is segmented into body parts
(:class:`BodyParts`: the part whose surface is nearest, each part's cross-section fitted
round the bones of a given skeleton; :func:`estimate_body_parts` guesses the skeleton
from the front scan alone), the labels are propagated to the other scans after the rigid
alignment (nearest labelled point, nearest scans first; where none is near, the nearest
part surface again), and every part of every
non-front scan gets its own rigid correction, solved jointly against the contours of the
same part in the other scans (a part's contour only pairs with the same part's), with a
penalty that keeps each joint where both its parent and child part put it and a weak
prior toward the rigid result (trust-region solve with a sparse analytic Jacobian).

Comparison: :func:`icp_point_to_plane` runs Open3D's point-to-plane ICP from the same
start (each scan onto the previous one).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import sparse
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from .scan import (
    Contour,
    Intrinsics,
    RangeScan,
    apparent_contour,
    check_pose,
    pixel_rays,
    project,
    rigid_inverse,
    splat,
    transform_points,
)


class RegistrationError(ValueError):
    """Registration cannot run on its input (no scans, empty scan, no contour, ...)."""


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class ContourSettings:
    """How contours are found and paired.

    depth_jump_px: a neighbour farther by more than this many pixel footprints
        (``z / f`` metres each) makes a depth discontinuity, i.e. an occluding contour
        (8 px = a surface steeper than 83 degrees to the image plane).
    splat_fill_px: holes this size (about twice it, in pixels) are closed when another
        scan's points are z-buffered into a camera, so sampling gaps do not make contours.
    max_normal_cos, final_max_normal_cos: a predicted contour point is kept only when its
        surface normal makes more than acos(this) with the viewing ray; the bound goes
        linearly from the first (0.5: 60 degrees, forgiving for the first, coarse
        iterations and noisy normals) to the second (0.2: 78 degrees) as the distance gate
        shrinks. Points on a scan's own data boundary near the other camera's outline are
        not on its apparent contour and bias the result (on the synthetic subject, 0.5
        throughout leaves about 2 mm of error, 0.2 at the end about 0.5 mm).
    min_orientation_cos: the outward normals of a predicted point (its projected 3D normal
        and its contour's 2D normal) and of the observed contour pixel it pairs with must
        agree within acos(this) (0.5: 60 degrees).
    observed_offset_px: the observed contour ray passes this far (times max(|n_u|, |n_v|)
        of the outward normal n) outside the contour pixel's centre, where the silhouette
        edge lies on average (0.5 px).
    max_pair_angle: pairs of cameras whose optical axes differ by more than this (radians,
        default 150 degrees) are not compared: nearly opposite cameras see the same
        outline from behind, with contours biased inward by perspective.
    max_points_per_pair: at most this many correspondences per ordered pair (an even
        random subsample, fixed seed) to bound the cost.
    candidates: a predicted point pairs with the nearest of this many nearest observed
        contour pixels whose outward normal agrees with its own.
    """

    depth_jump_px: float = 8.0
    splat_fill_px: int = 1
    max_normal_cos: float = 0.5
    final_max_normal_cos: float = 0.2
    min_orientation_cos: float = 0.5
    observed_offset_px: float = 0.5
    max_pair_angle: float = float(np.radians(150.0))
    max_points_per_pair: int = 3000
    candidates: int = 8


@dataclass(frozen=True)
class RegistrationSettings:
    """The outer (correspondence) loop and the solve.

    max_distance_px: (start, end) distance gate for contour pairs, pixels; it shrinks
        geometrically from start to end over ``anneal_iterations`` outer iterations.
        The start must exceed the initial misalignment seen in the image.
    max_iterations: outer iterations at most.
    min_iterations: outer iterations at least (the gate must have shrunk to its end).
    tolerance_rad, tolerance_m: converged when no pose moved more than these in one
        outer iteration (after the gate reached its end)...
    stall_iterations, stall_tolerance: ...or when the last step was under ten times those
        and the RMS residual has not improved by more than ``stall_tolerance`` (relative)
        for ``stall_iterations`` iterations: the estimate then only jitters with the
        re-found correspondences. (A large step with a flat residual is not a stall: the
        rotation about the axis perpendicular to two views a quarter turn apart changes
        the residual very little and converges slowly.)
    huber_px: Huber threshold for the re-weighting, in pixel footprints at the point's
        depth (2 px).
    residual: what the solve minimises: "plane" (default), the component of the Eq. 1
        point-to-ray offset across the observed contour, i.e. the distance to the plane
        through the camera centre that contains the ray and the contour's tangent; or
        "ray", the full Eq. 1 point-to-ray distance. "plane" lets the contours slide along
        each other between correspondence updates, as point-to-plane ICP does, and
        converges in far fewer iterations (the bunny from 15 degrees off: all of 20 starts
        within 1 degree, where "ray" stalls at 5-10 degrees after 40 iterations). The
        recorded residual is always the Eq. 1 point-to-ray RMS.
    max_nfev: function evaluations per Levenberg-Marquardt solve at most.
    contours: :class:`ContourSettings`.
    """

    max_distance_px: tuple[float, float] = (40.0, 4.0)
    anneal_iterations: int = 10
    max_iterations: int = 40
    min_iterations: int = 12
    tolerance_rad: float = float(np.radians(0.01))
    tolerance_m: float = 5e-5
    stall_iterations: int = 5
    stall_tolerance: float = 0.005
    huber_px: float = 2.0
    residual: str = "plane"
    max_nfev: int = 100
    contours: ContourSettings = field(default_factory=ContourSettings)

    def __post_init__(self):
        a, b = self.max_distance_px
        if not (a >= b > 0):
            raise RegistrationError(f"max_distance_px: need start >= end > 0, got ({a}, {b})")
        if self.residual not in ("ray", "plane"):
            raise RegistrationError(f"residual: 'ray' or 'plane', got {self.residual!r}")
        if self.max_iterations < 1 or self.min_iterations < 0:
            raise RegistrationError(f"max_iterations {self.max_iterations} must be >= 1 and "
                                    f"min_iterations {self.min_iterations} >= 0")

    def contours_at(self, iteration: int) -> ContourSettings:
        """The contour settings of an outer iteration (the normal bound annealed)."""
        c = self.contours
        t = min(1.0, iteration / max(self.anneal_iterations, 1))
        return replace(c, max_normal_cos=c.max_normal_cos + t * (c.final_max_normal_cos - c.max_normal_cos))

    def converged(self, history: list[IterationRecord]) -> bool:
        """Whether the outer loop may stop after the last record of ``history``."""
        it = len(history)
        if it < max(self.min_iterations, self.anneal_iterations + 1):
            return False
        last = history[-1]
        if last.step_rad < self.tolerance_rad and last.step_m < self.tolerance_m:
            return True
        n = self.stall_iterations
        settled = [h.rms_before for h in history[self.anneal_iterations:]]
        small = last.step_rad < 10 * self.tolerance_rad and last.step_m < 10 * self.tolerance_m
        if n > 0 and len(settled) > n and small:
            best_before = min(settled[:-n])
            return min(settled[-n:]) > best_before * (1.0 - self.stall_tolerance)
        return False

    def gate(self, iteration: int) -> float:
        a, b = self.max_distance_px
        t = min(1.0, iteration / max(self.anneal_iterations, 1))
        return float(a * (b / a) ** t)


@dataclass(frozen=True)
class PiecewiseSettings:
    """Piecewise-rigid refinement.

    joint_weight: weight of the joint-connection residual (metres) relative to one
        contour correspondence; each joint counts as this squared many correspondences.
    prior_weight: weight of a prior that holds each part's total correction near the rigid
        result (its rotation in radians times ``part_scale``, and the displacement of its
        joint in metres): it keeps parts without contour evidence in place and stops
        unobservable motions (a limb's twist about its own axis) from drifting.
    root_prior_weight: the prior's weight on the root part (the torso) instead, or None
        (the same): the rigid registration already placed the root, a correction of it
        only moves the whole scan, while a limb moves on its own between key poses.
    part_scale: metres; converts a part's rotation to a displacement for the prior.
    label_max_distance: labels propagate to points at most this far (metres) from a
        labelled point; farther points stay unlabelled and pair with nothing.
    label_near: points farther than this (metres) from every labelled point are labelled
        by the nearest part surface (:meth:`BodyParts.label`, the front scan's shapes)
        instead of their nearest labelled point's part; None: always the nearest point's.
    registration: the outer loop (its gate usually starts small: the rigid result is close).
    """

    joint_weight: float = 20.0
    prior_weight: float = 1.0
    root_prior_weight: float | None = None
    part_scale: float = 0.3
    label_max_distance: float = 0.15
    label_near: float | None = 0.03
    registration: RegistrationSettings = field(default_factory=lambda: RegistrationSettings(
        max_distance_px=(12.0, 3.0), anneal_iterations=6, max_iterations=25, min_iterations=8,
        tolerance_rad=float(np.radians(0.05)), tolerance_m=2e-4))

    def part_priors(self, n_parts: int) -> np.ndarray:
        """(P,) the prior's weight per part (the root first)."""
        w = np.full(n_parts, self.prior_weight, np.float64)
        if self.root_prior_weight is not None:
            w[0] = self.root_prior_weight
        return w


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class IterationRecord:
    """One outer iteration: the gate used, the correspondences found, the RMS Eq. 1
    distance (metres) over them before and after the solve, and the largest pose step."""

    iteration: int
    max_distance_px: float
    correspondences: int
    rms_before: float
    rms_after: float
    step_rad: float
    step_m: float


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """Camera-to-world poses ``(K, 4, 4)`` of the scans (scan 0's as given), the per-
    iteration record, whether it converged, and the wall time."""

    poses: np.ndarray
    history: tuple[IterationRecord, ...]
    converged: bool
    wall_s: float

    @property
    def residual(self) -> float:
        """The final RMS Eq. 1 distance (metres)."""
        return self.history[-1].rms_after if self.history else float("nan")


@dataclass(frozen=True, eq=False)
class BodyParts:
    """A body split into rigid parts for piecewise registration, in the front scan's
    world frame.

    names: (P,) part names; parents: (P,) int, parent part (-1 for the root, which
        must be part 0); parents[p] < p.
    joints: (P, 3) the joint linking part p to its parent (the root's: its centre).
    bones: (B, 2, 3) segments used to label points (:meth:`label`);
    bone_part: (B,) the part each bone belongs to.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    joints: np.ndarray
    bones: np.ndarray
    bone_part: np.ndarray

    def __post_init__(self):
        p = len(self.names)
        parents = np.asarray(self.parents, np.int64)
        joints = np.asarray(self.joints, np.float64)
        bones = np.asarray(self.bones, np.float64)
        bp = np.asarray(self.bone_part, np.int64)
        if parents.shape != (p,) or joints.shape != (p, 3):
            raise RegistrationError(f"body parts: {p} names but parents {parents.shape}, "
                                    f"joints {joints.shape}")
        if p == 0 or parents[0] != -1 or np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, p)):
            raise RegistrationError(f"body parts: parents must have parents[0] = -1 and 0 <= parents[p] < p, "
                                    f"got {parents.tolist()}")
        if bones.ndim != 3 or bones.shape[1:] != (2, 3) or bp.shape != (len(bones),) or len(bones) == 0:
            raise RegistrationError(f"body parts: bones {bones.shape} / bone_part {bp.shape} must be "
                                    f"(B, 2, 3) / (B,)")
        if np.any((bp < 0) | (bp >= p)):
            raise RegistrationError(f"body parts: bone_part values must be in 0..{p - 1}, "
                                    f"got {sorted(set(bp.tolist()))}")
        if not (np.all(np.isfinite(joints)) and np.all(np.isfinite(bones))):
            raise RegistrationError("body parts: joints and bones must be finite")
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "parents", parents)
        object.__setattr__(self, "joints", joints)
        object.__setattr__(self, "bones", bones)
        object.__setattr__(self, "bone_part", bp)

    def __len__(self) -> int:
        return len(self.names)

    def shapes(self, points: np.ndarray, min_points: int = 20) -> np.ndarray:
        """(P, 3, 3) float64 each part's cross-section on these surface points, as the
        quadratic form ``M`` with ``q^T M q = 1`` for offsets ``q`` from the part's bones to
        its surface (:meth:`label`)."""
        return self.label_and_shapes(points, min_points)[1]

    def label_and_shapes(self, points: np.ndarray, min_points: int = 20) -> tuple[np.ndarray, np.ndarray]:
        """(:meth:`label`, :meth:`shapes`) of the same points, computed once."""
        return self._label(np.asarray(points, np.float64).reshape(-1, 3), None, min_points)

    def label(self, points: np.ndarray, shapes: np.ndarray | None = None, min_points: int = 20) -> np.ndarray:
        """Part index ``(N,)`` of each surface point: the part whose *surface* is nearest,
        i.e. the least distance to the part's bones less the part's radius in that
        direction.

        Nearest-axis labelling gives the upper arm the side of the chest: a point on the
        breast is 10 cm from the upper arm's axis and 14 cm from the spine's, though it
        lies on the torso's surface and 8 cm from the arm's. Propagated to the profile
        views, such labels carried the chest by the arm's correction, 8-14 mm off, and
        Poisson knotted the two layers into handles. So the points are first labelled by
        the nearest axis; each part's cross-section is then fitted to the offsets of its
        points from its bones, as an ellipsoid ``q^T M q = 1`` (least squares; a torso is
        twice as wide as it is deep), or as a circle of their median distance where that
        fit is not a proper ellipsoid (parts with fewer than ``min_points`` points get
        radius 0); and the points are labelled again by their distance less the part's
        radius along their offset. ``shapes`` (P, 3, 3) gives the cross-sections instead
        (:meth:`shapes` of other points: the front scan's, for the other views)."""
        return self._label(np.asarray(points, np.float64).reshape(-1, 3), shapes, min_points)[0]

    def _label(self, p: np.ndarray, shapes, min_points: int) -> tuple[np.ndarray, np.ndarray]:
        off = _segment_offsets(p, self.bones)                        # (N, B, 3)
        d = np.linalg.norm(off, axis=2)                              # (N, B)
        n, n_parts = len(p), len(self)
        part_d = np.full((n, n_parts), np.inf, np.float32)           # (N, P): nearest bone of each part
        part_q = np.zeros((n, n_parts, 3), np.float32)
        rows = np.arange(n)
        for k in np.unique(self.bone_part):                          # a loop over the parts, not points
            mine = np.flatnonzero(self.bone_part == k)
            b = mine[np.argmin(d[:, mine], axis=1)]
            part_d[:, k] = d[rows, b]
            part_q[:, k] = off[rows, b]
        if shapes is None:
            first = np.argmin(part_d, axis=1)
            shapes = np.array([_cross_section(part_q[first == k, k], min_points) for k in range(n_parts)])
        shapes = np.asarray(shapes, np.float64)
        u = part_q / np.maximum(part_d, 1e-9)[..., None]
        quad = np.einsum("npi,pij,npj->np", u, shapes, u)            # 1 / radius^2 along each offset
        radius = np.where(quad > 0, 1.0 / np.sqrt(np.maximum(quad, 1e-12)), 0.0)
        return np.argmin(part_d - radius, axis=1).astype(np.int64), shapes


def _cross_section(q: np.ndarray, min_points: int) -> np.ndarray:
    """(3, 3) the quadratic form ``M`` of an ellipsoid ``q^T M q = 1`` fitted (linear least
    squares in M's six entries, held by a 0.1 % ridge toward the sphere of the offsets'
    median length, which fixes the directions the offsets do not reach: along a bone) to
    offsets ``q`` (N, 3) from a part's bones to its surface points; that sphere where the
    fit is not positive definite or its radii leave 0.3-3 times the median; zero (radius
    0) for fewer than ``min_points``."""
    q = np.asarray(q, np.float64)
    if len(q) < min_points:
        return np.zeros((3, 3))
    r0 = float(np.median(np.linalg.norm(q, axis=1)))
    if r0 <= 0:
        return np.zeros((3, 3))
    x, y, z = q.T / r0
    a = np.stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z], axis=1)
    ridge = 1e-3 * len(q)
    iso = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    m = np.linalg.solve(a.T @ a + ridge * np.eye(6), a.T @ np.ones(len(q)) + ridge * iso)
    mm = np.array([[m[0], m[3], m[4]], [m[3], m[1], m[5]], [m[4], m[5], m[2]]])
    ev = np.linalg.eigvalsh(mm)
    if ev[0] > 0 and np.all((ev ** -0.5 > 0.3) & (ev ** -0.5 < 3.0)):
        return mm / r0 ** 2
    return np.eye(3) / r0 ** 2


@dataclass(frozen=True, eq=False)
class PiecewiseResult:
    """Per-part corrections on top of the rigid poses.

    poses: (K, 4, 4) the rigid camera-to-world poses it started from.
    part_transforms: (K, P, 4, 4) world-frame rigid corrections: a point of scan k with
        label p maps to ``part_transforms[k, p] @ poses[k] @ p_camera`` (identity for
        scan 0 and for unlabelled points, which use the root's correction).
    labels: K arrays ``(N_k,)`` of part labels of each scan's valid pixels (order of
        ``RangeScan.pixel_index``; -1 = unlabelled).
    history: the outer loop's records; ``rigid_residual``: the RMS Eq. 1 distance of the
        rigid poses under the part-restricted correspondences (iteration 0, before any
        part moved); ``residual``: after.
    """

    poses: np.ndarray
    part_transforms: np.ndarray
    labels: tuple[np.ndarray, ...]
    history: tuple[IterationRecord, ...]
    converged: bool
    wall_s: float

    @property
    def rigid_residual(self) -> float:
        return self.history[0].rms_before if self.history else float("nan")

    @property
    def residual(self) -> float:
        return self.history[-1].rms_after if self.history else float("nan")

    def world_points(self, k: int, scan: RangeScan) -> np.ndarray:
        """The valid points of scan ``k`` in the world frame, each part corrected."""
        p = scan.points("camera")
        lab = self.labels[k]
        if len(lab) != len(p):
            raise RegistrationError(f"scan {k} ({scan.name!r}) has {len(p)} valid pixels, the "
                                    f"result labelled {len(lab)}")
        m = self.part_transforms[k][np.maximum(lab, 0)] @ self.poses[k]
        return np.einsum("nij,nj->ni", m[:, :3, :3], p) + m[:, :3, 3]


# --------------------------------------------------------------------------- geometry helpers


def _skew(v: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3) cross-product matrices."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1),
                     np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], axis=1)


def rotvec_to_matrix(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vectors ``(N, 3)`` -> matrices ``(N, 3, 3)``."""
    w = np.asarray(w, np.float64).reshape(-1, 3)
    th = np.linalg.norm(w, axis=1)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6, np.sin(th) / ths)
    b = np.where(small, 0.5 - th**2 / 24, (1 - np.cos(th)) / ths**2)
    k = _skew(w)
    return np.eye(3) + a[:, None, None] * k + b[:, None, None] * (k @ k)


def _right_jacobian(w: np.ndarray) -> np.ndarray:
    """SO(3) right Jacobians ``(N, 3, 3)``: d(R(w) v)/dw = -R(w) [v]x J_r(w)."""
    th = np.linalg.norm(w, axis=1)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th**2 / 24, (1 - np.cos(th)) / ths**2)
    b = np.where(small, 1.0 / 6 - th**2 / 120, (th - np.sin(th)) / ths**3)
    k = _skew(w)
    return np.eye(3) - a[:, None, None] * k + b[:, None, None] * (k @ k)


def rotation_angle(m: np.ndarray) -> np.ndarray:
    """Rotation angle (radians) of 4x4 or 3x3 matrices ``(..., n, n)``."""
    r = np.asarray(m)[..., :3, :3]
    c = (np.trace(r, axis1=-2, axis2=-1) - 1) / 2
    return np.arccos(np.clip(c, -1.0, 1.0))


def registration_error(estimate: np.ndarray, truth: np.ndarray, centre) -> tuple[float, float]:
    """How far an estimated camera-to-world pose puts a scan from where the true pose puts
    it: (the rotation angle of ``estimate @ inv(truth)`` in radians, the displacement in
    metres it gives the world point ``centre``, e.g. the subject's centre). Unlike the
    error of the camera's centre this does not grow with the camera's distance."""
    d = np.asarray(estimate, np.float64) @ rigid_inverse(truth)
    c = np.asarray(centre, np.float64)
    return float(rotation_angle(d)), float(np.linalg.norm(d[:3, :3] @ c + d[:3, 3] - c))


def initial_turn_poses(front_pose, count: int = 4, step: float = -np.pi / 2) -> np.ndarray:
    """Camera poses ``(count, 4, 4)`` in the front key pose's frame for a subject that turns
    by ``step`` radians about the world +y axis (the turning axis, through the origin)
    between key poses while the sensor stays put: key pose k's camera is the front camera
    rotated by ``-k step`` about y.

    The default, -90 degrees (clockwise seen from above), is the capture protocol's order:
    front, left profile (the subject's left side toward the sensor), back, right profile.
    """
    front = check_pose(front_pose, "front pose", RegistrationError)
    if count < 1:
        raise RegistrationError(f"initial_turn_poses: count must be >= 1, got {count}")
    out = np.zeros((count, 4, 4))
    for k in range(count):
        a = -k * step
        r = np.eye(4)
        r[0, 0], r[0, 2], r[2, 0], r[2, 2] = np.cos(a), np.sin(a), -np.sin(a), np.cos(a)
        out[k] = r @ front
    return out


def _segment_offsets(p: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Offsets ``(N, B, 3)`` float32 (metres) from each segment ``(B, 2, 3)``'s nearest
    point to each point ``(N, 3)``; chunked."""
    a = seg[:, 0]
    d = seg[:, 1] - seg[:, 0]
    dd = np.maximum(np.einsum("bi,bi->b", d, d), 1e-18)
    out = np.empty((len(p), len(seg), 3), np.float32)
    for s in range(0, len(p), 20000):  # chunks bound memory (N x B x 3), not a per-point loop
        q = p[s:s + 20000, None, :] - a[None]
        t = np.clip(np.einsum("nbi,bi->nb", q, d) / dd, 0.0, 1.0)
        out[s:s + 20000] = q - t[..., None] * d[None]
    return out


# --------------------------------------------------------------------------- per-scan data


@dataclass(eq=False)
class _View:
    """What registration needs of one scan: its points and normals in its own camera
    frame, its observed contour with rays, and optional part labels."""

    scan: RangeScan
    points: np.ndarray        # (N, 3) camera frame
    normals: np.ndarray       # (N, 3) camera frame
    contour: Contour
    rays: np.ndarray          # (M, 3) unit rays through the (offset) contour pixels
    planes: np.ndarray        # (M, 3) unit normals of the planes through ray and contour tangent
    contour_uv: np.ndarray    # (M, 2) offset contour positions
    labels: np.ndarray | None = None          # (N,) part per point
    contour_labels: np.ndarray | None = None  # (M,)


def _view(scan: RangeScan, k: int, cs: ContourSettings) -> _View:
    if not isinstance(scan, RangeScan):
        raise RegistrationError(f"scan {k}: expected a capture.scan.RangeScan, got {type(scan).__name__}")
    n = scan.valid_count
    if n == 0:
        raise RegistrationError(f"scan {k} ({scan.name!r}): 0 valid depth pixels")
    if n < 50:
        raise RegistrationError(f"scan {k} ({scan.name!r}): only {n} valid depth pixels (need >= 50)")
    c = apparent_contour(scan.depth, scan.intrinsics, scan.valid, cs.depth_jump_px)
    if len(c) < 10:
        raise RegistrationError(f"scan {k} ({scan.name!r}): {len(c)} occluding-contour pixels "
                                f"(need >= 10): the silhouette has no usable outline")
    intr = scan.intrinsics
    # A pixel is on the contour when a 4-neighbour is outside, so its centre lies between
    # 0 and max(|n_u|, |n_v|) pixels inside the true edge: on average half that.
    uv = c.uv + cs.observed_offset_px * np.max(np.abs(c.normal), axis=1, keepdims=True) * c.normal
    rays = pixel_rays(uv, intr)
    tangent = np.stack([-c.normal[:, 1], c.normal[:, 0]], axis=1)
    rays_t = pixel_rays(uv + tangent, intr)
    planes = np.cross(rays, rays_t)
    planes /= np.linalg.norm(planes, axis=1, keepdims=True)
    # Orient so that the outward side is positive: the plane normal points outward.
    out_ray = pixel_rays(uv + c.normal, intr)
    planes *= np.sign(np.sum(planes * out_ray, axis=1))[:, None]
    return _View(scan=scan, points=scan.points("camera"), normals=scan.camera_normals(),
                 contour=c, rays=rays, planes=planes, contour_uv=uv)


# --------------------------------------------------------------------------- correspondences


@dataclass
class _Pairs:
    """Correspondences of one outer iteration, all pairs stacked."""

    src_block: np.ndarray   # (C,) parameter block moving the 3D point (-1 = fixed)
    dst_block: np.ndarray   # (C,) parameter block moving the observing camera (-1 = fixed)
    world: np.ndarray       # (C, 3) the 3D point in the world under the current estimate
    dst_rot: np.ndarray     # (C, 3, 3) current world-to-camera rotation of the observer
    dst_trans: np.ndarray   # (C, 3)
    ray: np.ndarray         # (C, 3) observed ray (camera frame of the observer)
    plane: np.ndarray       # (C, 3) observed contour plane normal
    scale: np.ndarray       # (C,) metres per pixel at the point (for the Huber threshold)

    @classmethod
    def empty(cls) -> _Pairs:
        z = np.zeros((0, 3))
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), z, np.zeros((0, 3, 3)), z, z, z,
                   np.zeros(0))

    @classmethod
    def concat(cls, parts: list[_Pairs]) -> _Pairs:
        if not parts:
            return cls.empty()
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("src_block", "dst_block", "world", "dst_rot", "dst_trans", "ray", "plane", "scale")))

    def __len__(self) -> int:
        return len(self.src_block)


def _predicted_contour(xc: np.ndarray, nc: np.ndarray, intr: Intrinsics, shape: tuple[int, int],
                       cs: ContourSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The apparent contour of points ``xc`` (camera frame, normals ``nc``) as this camera
    sees them: (point index (P,), its image position (P, 2), the contour's outward normal
    (P, 2)), pruned to points that can be on an apparent contour."""
    depth, index = splat(xc, intr, shape, fill_px=cs.splat_fill_px)
    c = apparent_contour(depth, intr, depth > 0, cs.depth_jump_px)
    if len(c) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2))
    h, w = shape
    pt = index[c.rows, c.cols]
    # Sub-pixel: of the points landing in a contour pixel near its z-buffer depth, take the
    # outermost along the contour normal.
    uv, z = project(xc, intr)
    cmap = np.full(h * w, -1, np.int64)
    cmap[c.rows * w + c.cols] = np.arange(len(c))
    col = np.rint(uv[:, 0])
    row = np.rint(uv[:, 1])
    inside = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    cand = np.flatnonzero(inside)
    ci = cmap[row[cand].astype(np.int64) * w + col[cand].astype(np.int64)]
    keep = ci >= 0
    cand, ci = cand[keep], ci[keep]
    near = z[cand] <= c.depth[ci] * (1 + cs.depth_jump_px / min(intr.fx, intr.fy))
    cand, ci = cand[near], ci[near]
    if len(cand):
        outward = np.einsum("ni,ni->n", uv[cand] - c.uv[ci], c.normal[ci])
        order = np.lexsort((-outward, ci))
        first = np.ones(len(order), bool)
        first[1:] = ci[order][1:] != ci[order][:-1]
        best = order[first]
        pt[ci[best]] = cand[best]
    # Prune: normal nearly perpendicular to the ray, projected normal pointing outward.
    x = xc[pt]
    n = nc[pt]
    ray = x / np.linalg.norm(x, axis=1, keepdims=True)
    cos_ray = np.abs(np.einsum("ni,ni->n", n, ray))
    zz = x[:, 2]
    n2 = np.stack([intr.fx * (n[:, 0] * zz - x[:, 0] * n[:, 2]),
                   intr.fy * (n[:, 1] * zz - x[:, 1] * n[:, 2])], axis=1)
    n2 /= np.maximum(np.linalg.norm(n2, axis=1, keepdims=True), 1e-12)
    agree = np.einsum("ni,ni->n", n2, c.normal) >= cs.min_orientation_cos
    ok = (cos_ray <= cs.max_normal_cos) & agree & (np.linalg.norm(n, axis=1) > 0.5)
    pt, nrm = pt[ok], c.normal[ok]
    pt, first = np.unique(pt, return_index=True)
    return pt, uv[pt], nrm[first]


def _pair_correspondences(obs: _View, src_cam: np.ndarray, src_normals: np.ndarray,
                          src_labels: np.ndarray | None, gate: float, gate_outside: float,
                          cs: ContourSettings, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Correspondences of one ordered pair: (index into the source points, index into the
    observed contour), given the source points and normals in the observer's camera."""
    intr = obs.scan.intrinsics
    pt, uv, n2 = _predicted_contour(src_cam, src_normals, intr, obs.scan.shape, cs)
    if len(pt) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if src_labels is not None:
        lab = src_labels[pt]
        keep = lab >= 0
        pt, uv, n2, lab = pt[keep], uv[keep], n2[keep], lab[keep]
    # A predicted contour point outside the observed silhouette is misaligned for sure
    # (not a data edge of the other scan): it keeps the wide gate all along.
    h, w = obs.scan.shape
    col, row = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
    inside_img = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    outside = ~inside_img
    outside[inside_img] = ~obs.scan.valid[row[inside_img], col[inside_img]]
    limit = np.where(outside, max(gate, gate_outside), gate)
    # The nearest observed contour pixel that faces the same way (of the k nearest).
    if src_labels is not None:
        # Same-part pairs only: the label is a far-away third coordinate.
        big = 1e6
        tree = cKDTree(np.column_stack([obs.contour_uv, obs.contour_labels * big]))
        query = np.column_stack([uv, lab * big])
    else:
        tree = cKDTree(obs.contour_uv)
        query = uv
    k = min(cs.candidates, len(obs.contour_uv))
    d, o = tree.query(query, k=k, distance_upper_bound=float(limit.max()) if len(limit) else 1.0)
    d, o = d.reshape(len(query), k), o.reshape(len(query), k)
    valid = np.isfinite(d) & (d <= limit[:, None])
    om = np.where(valid, o, 0)
    facing = np.einsum("nki,ni->nk", obs.contour.normal[om], n2) >= cs.min_orientation_cos
    good = valid & facing
    first = np.argmax(good, axis=1)
    ok = good[np.arange(len(good)), first]
    pt, o = pt[ok], om[np.flatnonzero(ok), first[ok]]
    if len(pt) > cs.max_points_per_pair:
        sel = np.sort(rng.choice(len(pt), cs.max_points_per_pair, replace=False))
        pt, o = pt[sel], o[sel]
    return pt, o


# --------------------------------------------------------------------------- the solve


class _Problem:
    """Residuals and analytic Jacobian of the stacked contour (and joint) terms for
    parameter blocks of 6 (rotation vector about the block's pivot, translation), each a
    world-frame correction ``p -> R(w) (p - c) + c + t`` applied on the left of the
    current estimate.

    For a pair, with P the point's current world position, (s, d) its source and
    observer blocks and (A, b) the observer's current world-to-camera transform:
    ``Q = R_s (P - c_s) + c_s + t_s``, ``W = R_d^T (Q - c_d - t_d)``,
    ``X = A (W + c_d) + b``; the residual is ``(I - r r^T) X`` (ray) or ``m . X`` (plane).
    """

    def __init__(self, pairs: _Pairs, weights: np.ndarray, pivots: np.ndarray, residual: str,
                 extra=None):
        self.p = pairs
        self.w = weights
        self.pivots = pivots
        self.nb = len(pivots)
        self.m = 3 if residual == "ray" else 1
        self.residual = residual
        self.extra = extra  # object with fun(x) and jac(x) (sparse) for joint/damping terms
        sb, db = pairs.src_block, pairs.dst_block
        self.s_ok, self.d_ok = sb >= 0, db >= 0
        self.sbi, self.dbi = np.maximum(sb, 0), np.maximum(db, 0)
        if residual == "ray":
            self.proj = np.eye(3) - pairs.ray[:, :, None] * pairs.ray[:, None, :]
        else:
            self.proj = pairs.plane[:, None, :]

    def _parts(self, x: np.ndarray):
        p = self.p
        xb = x.reshape(self.nb, 6)
        rot = rotvec_to_matrix(xb[:, :3])
        eye = np.eye(3)
        rs = np.where(self.s_ok[:, None, None], rot[self.sbi], eye)
        ts = np.where(self.s_ok[:, None], xb[self.sbi, 3:], 0.0)
        rd = np.where(self.d_ok[:, None, None], rot[self.dbi], eye)
        td = np.where(self.d_ok[:, None], xb[self.dbi, 3:], 0.0)
        cs_ = self.pivots[self.sbi]
        cd = self.pivots[self.dbi]
        pc = p.world - cs_
        q = (rs @ pc[:, :, None])[:, :, 0] + cs_ + ts
        wv = (np.swapaxes(rd, 1, 2) @ (q - cd - td)[:, :, None])[:, :, 0]
        xcam = (p.dst_rot @ (wv + cd)[:, :, None])[:, :, 0] + p.dst_trans
        return xb, rs, rd, pc, wv, xcam

    def _contour_residual(self, x: np.ndarray, weighted: bool = True) -> np.ndarray:
        xcam = self._parts(x)[-1]
        r = (self.proj @ xcam[:, :, None])[:, :, 0]
        return r * self.w[:, None] if weighted else r

    def fun(self, x: np.ndarray) -> np.ndarray:
        r = self._contour_residual(x).ravel()
        if self.extra is not None:
            r = np.concatenate([r, self.extra.fun(x)])
        return r

    def jac_sparse(self, x: np.ndarray):
        xb, rs, rd, pc, wv, _ = self._parts(x)
        jr = _right_jacobian(xb[:, :3])
        b = self.p.dst_rot @ np.swapaxes(rd, 1, 2)                  # A R_d^T
        pb = (self.proj @ b) * self.w[:, None, None]
        js = np.concatenate([-(pb @ (rs @ (_skew(pc) @ jr[self.sbi]))), pb], axis=2)
        jw = self.p.dst_rot @ (_skew(wv) @ jr[self.dbi])
        jd = np.concatenate([(self.proj @ jw) * self.w[:, None, None], -pb], axis=2)
        n, m = len(self.p), self.m
        rows = np.arange(n * m).reshape(n, m)
        ri, ci, vals = [], [], []
        for jac, blk, ok in ((js, self.sbi, self.s_ok), (jd, self.dbi, self.d_ok)):
            rr = np.broadcast_to(rows[ok][:, :, None], (int(ok.sum()), m, 6))
            cc = np.broadcast_to((blk[ok] * 6)[:, None, None] + np.arange(6)[None, None, :], rr.shape)
            ri.append(rr.ravel())
            ci.append(cc.ravel())
            vals.append(jac[ok].ravel())
        jac = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(ri), np.concatenate(ci))),
                                shape=(n * m, self.nb * 6))
        if self.extra is not None:
            jac = sparse.vstack([jac, self.extra.jac(x)], format="csr")
        return jac

    def jac_dense(self, x: np.ndarray) -> np.ndarray:
        return self.jac_sparse(x).toarray()

    def distances(self, x: np.ndarray) -> np.ndarray:
        """Unweighted residual magnitudes (metres) of the contour pairs at ``x``."""
        return np.linalg.norm(self._contour_residual(x, weighted=False), axis=1)

    def contour_rms(self, x: np.ndarray) -> float:
        """RMS of the Eq. 1 point-to-ray distances (metres) at ``x``, whatever the residual."""
        if len(self.p) == 0:
            return float("nan")
        xcam = self._parts(x)[-1]
        ray = self.p.ray
        perp = xcam - np.einsum("ni,ni->n", xcam, ray)[:, None] * ray
        return float(np.sqrt(np.mean(np.einsum("ni,ni->n", perp, perp))))


def _apply(x: np.ndarray, pivots: np.ndarray) -> np.ndarray:
    """The blocks' corrections as world-frame 4x4 matrices ``(B, 4, 4)``:
    ``p -> R (p - c) + c + t``."""
    xb = x.reshape(-1, 6)
    r = rotvec_to_matrix(xb[:, :3])
    g = np.tile(np.eye(4), (len(xb), 1, 1))
    g[:, :3, :3] = r
    g[:, :3, 3] = pivots - np.einsum("nij,nj->ni", r, pivots) + xb[:, 3:]
    return g


def _solve(problem: _Problem, dense: bool, max_nfev: int) -> np.ndarray:
    x0 = np.zeros(problem.nb * 6)
    if len(problem.p) == 0:
        return x0
    if dense:
        res = least_squares(problem.fun, x0, jac=problem.jac_dense, method="lm", x_scale="jac",
                            max_nfev=max_nfev)
    else:
        res = least_squares(problem.fun, x0, jac=problem.jac_sparse, method="trf", x_scale="jac",
                            tr_solver="lsmr", max_nfev=max_nfev)
    return res.x


def _huber_weights(d: np.ndarray, scale: np.ndarray, k: float) -> np.ndarray:
    t = k * scale
    return np.sqrt(np.where(d <= t, 1.0, t / np.maximum(d, 1e-12)))


def _check_inputs(scans, initial_poses) -> tuple[list[RangeScan], np.ndarray]:
    scans = list(scans)
    if len(scans) < 2:
        raise RegistrationError(f"registration needs at least 2 scans, got {len(scans)}")
    if initial_poses is None:
        poses = initial_turn_poses(scans[0].pose if isinstance(scans[0], RangeScan) else np.eye(4),
                                   len(scans))
    else:
        try:
            poses = np.array(initial_poses, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise RegistrationError(f"initial poses: not an array ({exc})") from None
        if poses.shape != (len(scans), 4, 4):
            raise RegistrationError(f"initial poses: expected ({len(scans)}, 4, 4), got {poses.shape}")
        for k in range(len(scans)):
            check_pose(poses[k], f"initial pose of scan {k}", RegistrationError)
    return scans, poses


def _centre(views: list[_View], poses: np.ndarray) -> np.ndarray:
    return np.mean([transform_points(poses[k], v.points).mean(axis=0) for k, v in enumerate(views)], axis=0)


def _pair_ok(poses: np.ndarray, i: int, j: int, cs: ContourSettings) -> bool:
    c = float(np.dot(poses[i][:3, 2], poses[j][:3, 2]))
    return np.arccos(np.clip(c, -1, 1)) <= cs.max_pair_angle


# --------------------------------------------------------------------------- rigid


def register_rigid(scans, initial_poses=None, settings: RegistrationSettings | None = None,
                   progress=None) -> RegistrationResult:
    """Contour-coherence rigid registration of ``K >= 2`` range scans.

    scans: RangeScans (their own ``pose`` is ignored except scan 0's when
        ``initial_poses`` is None).
    initial_poses: (K, 4, 4) camera-to-world starts; scan 0's stays fixed and defines the
        frame. Default: :func:`initial_turn_poses` of scan 0's pose (90-degree turns).
    progress: a callable(IterationRecord, poses (K, 4, 4)) called after each outer
        iteration, or True for a tqdm progress bar (iterations, residual), or None.

    Raises RegistrationError for fewer than 2 scans, a scan with no valid pixels or no
    occluding contour, or no contour correspondences at all in the first iteration.
    """
    t0 = time.perf_counter()
    s = settings or RegistrationSettings()
    cs = s.contours
    scans, poses = _check_inputs(scans, initial_poses)
    views = [_view(sc, k, cs) for k, sc in enumerate(scans)]
    k_n = len(views)
    rng = np.random.default_rng(0)
    history: list[IterationRecord] = []
    converged = False
    report, close = _reporter(progress, "contour coherence (rigid)", s.max_iterations)
    try:
        for it in range(s.max_iterations):
            gate = s.gate(it)
            pivot = _centre(views, poses)
            pairs = _collect(views, poses, None, gate, s.max_distance_px[0], s.contours_at(it), rng)
            if len(pairs) == 0:
                raise RegistrationError(
                    f"iteration {it}: no contour correspondences between any pair of the {k_n} scans "
                    f"within {gate:.1f} px: are the initial poses right (scans a quarter turn apart)?")
            pivots = np.tile(pivot, (k_n - 1, 1))
            prob = _Problem(pairs, np.ones(len(pairs)), pivots, s.residual)
            zero = np.zeros(prob.nb * 6)
            prob.w = _huber_weights(prob.distances(zero), pairs.scale, s.huber_px)
            x = _solve(prob, dense=True, max_nfev=s.max_nfev)
            g = _apply(x, pivots)
            poses = poses.copy()
            poses[1:] = g @ poses[1:]
            history.append(_record(it, gate, prob, x))
            report(history[-1], poses)
            if s.converged(history):
                converged = True
                break
    finally:
        close()
    return RegistrationResult(poses=poses, history=tuple(history), converged=converged,
                              wall_s=time.perf_counter() - t0)


def _record(it: int, gate: float, prob: _Problem, x: np.ndarray) -> IterationRecord:
    xb = x.reshape(-1, 6)
    return IterationRecord(it, gate, len(prob.p), prob.contour_rms(np.zeros_like(x)), prob.contour_rms(x),
                           float(np.max(np.linalg.norm(xb[:, :3], axis=1))),
                           float(np.max(np.linalg.norm(xb[:, 3:], axis=1))))


def _reporter(progress, desc: str, total: int):
    """(report(record, state), close()) for a progress argument: callable, True or None."""
    if progress is True:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=desc, unit="it", leave=False)

        def report(rec, _state):
            bar.update(1)
            bar.set_postfix_str(f"{rec.correspondences} pairs, {1000 * rec.rms_after:.2f} mm")

        return report, bar.close
    if progress is None or progress is False:
        return (lambda rec, state: None), (lambda: None)
    if not callable(progress):
        raise RegistrationError(f"progress: expected a callable, True or None, got {type(progress).__name__}")
    return progress, (lambda: None)


def _collect(views: list[_View], poses: np.ndarray, part_g: np.ndarray | None, gate: float,
             gate_outside: float, cs: ContourSettings, rng: np.random.Generator) -> _Pairs:
    """Correspondences of all compared ordered pairs at the current estimate.

    part_g: None (rigid: one block per scan k >= 1, block k - 1) or (K, P, 4, 4) current
    per-part corrections (piecewise: views carry point and contour labels; block
    (k - 1) P + part). Scan 0's blocks are fixed (-1).
    """
    out = []
    k_n = len(views)
    n_parts = 1 if part_g is None else part_g.shape[1]
    for i in range(k_n):
        for j in range(k_n):
            if i == j or not _pair_ok(poses, i, j, cs):
                continue
            vi, vj = views[i], views[j]
            if part_g is None:
                mj = poses[j][None]
                mi = poses[i][None]
                lab_j = np.zeros(len(vj.points), np.int64)
            else:
                mj = part_g[j] @ poses[j]          # (P, 4, 4) camera j -> world, per part
                mi = part_g[i] @ poses[i]
                lab_j = np.maximum(vj.labels, 0)
            # Source points into the world by their part, then into camera i of that part.
            to_world = mj[lab_j]
            world = np.einsum("nij,nj->ni", to_world[:, :3, :3], vj.points) + to_world[:, :3, 3]
            nrm_w = np.einsum("nij,nj->ni", to_world[:, :3, :3], vj.normals)
            inv_i = rigid_inverse(mi)[lab_j]
            xc = np.einsum("nij,nj->ni", inv_i[:, :3, :3], world) + inv_i[:, :3, 3]
            nc = np.einsum("nij,nj->ni", inv_i[:, :3, :3], nrm_w)
            pt, o = _pair_correspondences(vi, xc, nc, vj.labels if part_g is not None else None,
                                          gate, gate_outside, cs, rng)
            if len(pt) == 0:
                continue
            part = lab_j[pt]
            inv_obs = inv_i[pt]
            out.append(_Pairs(
                src_block=np.full(len(pt), -1) if j == 0 else (j - 1) * n_parts + part,
                dst_block=np.full(len(pt), -1) if i == 0 else (i - 1) * n_parts + part,
                world=world[pt], dst_rot=inv_obs[:, :3, :3], dst_trans=inv_obs[:, :3, 3],
                ray=vi.rays[o], plane=vi.planes[o], scale=xc[pt, 2] / vi.scan.intrinsics.fx))
    return _Pairs.concat(out)


# --------------------------------------------------------------------------- piecewise rigid


def propagate_labels(points: list[np.ndarray], labels0: np.ndarray, order: list[int],
                     max_distance: float, near: float | None = None, fallback=None) -> list[np.ndarray]:
    """Labels for every scan's world points: scan 0's are given; the others, in
    ``order``, take the label of the nearest already-labelled point (of scan 0 and the
    scans labelled before them) when it is within ``max_distance`` metres, else -1.
    With ``near`` and ``fallback`` (points (M, 3) -> labels (M,)), a point whose nearest
    labelled point is farther than ``near`` (but within ``max_distance``) takes
    ``fallback``'s label instead: a nearest neighbour a few centimetres away is as likely
    on the next part (the back of the chest beside the arm's back) as on its own."""
    out: list[np.ndarray | None] = [None] * len(points)
    out[0] = np.asarray(labels0, np.int64)
    pool_p = [points[0][out[0] >= 0]]
    pool_l = [out[0][out[0] >= 0]]
    for k in order:
        tree = cKDTree(np.concatenate(pool_p))
        lab = np.concatenate(pool_l)
        d, idx = tree.query(points[k], distance_upper_bound=max_distance)
        ok = np.isfinite(d)
        out[k] = np.where(ok, lab[np.minimum(idx, len(lab) - 1)], -1)
        if fallback is not None and near is not None:
            far = ok & (d > near)
            if far.any():
                out[k][far] = fallback(points[k][far])
        pool_p.append(points[k][ok])
        pool_l.append(out[k][ok])
    return out


class _JointTerms:
    """Joint-connection and prior residuals of the piecewise problem (metres)."""

    def __init__(self, parts: BodyParts, part_g: np.ndarray, pivots: np.ndarray, n_parts: int,
                 weight: float, damping, part_scale: float):
        """damping: the prior's weight, one for all parts or one per parameter block
        ``(K - 1) * P`` (scan k >= 1, part p at ``(k - 1) * P + p``)."""
        from scipy.spatial.transform import Rotation

        # The prior holds each part's *total* correction near identity (the rigid result):
        # its rotation vector (first order: current + step) and how far its joint moved.
        g = part_g[1:].reshape(-1, 4, 4)
        self.rot_cur = Rotation.from_matrix(g[:, :3, :3]).as_rotvec()
        self.off_cur = pivots - np.tile(parts.joints, (part_g.shape[0] - 1, 1))
        k_n = part_g.shape[0]
        child = np.flatnonzero(parts.parents >= 0)
        kk, cc = np.meshgrid(np.arange(1, k_n), child, indexing="ij")
        kk, cc = kk.ravel(), cc.ravel()
        pp = parts.parents[cc]
        joint = parts.joints[cc]
        self.a = np.einsum("nij,nj->ni", part_g[kk, cc][:, :3, :3], joint) + part_g[kk, cc][:, :3, 3]
        self.b = np.einsum("nij,nj->ni", part_g[kk, pp][:, :3, :3], joint) + part_g[kk, pp][:, :3, 3]
        self.bc = (kk - 1) * n_parts + cc   # child block
        self.bp = (kk - 1) * n_parts + pp   # parent block
        self.pivots = pivots
        self.nb = len(pivots)
        self.wj = weight
        self.wd = np.broadcast_to(np.asarray(damping, np.float64), (self.nb,))
        self.scale = part_scale

    def _moved(self, x, blk, p):
        xb = x.reshape(self.nb, 6)
        r = rotvec_to_matrix(xb[blk, :3])
        c = self.pivots[blk]
        return (r @ (p - c)[:, :, None])[:, :, 0] + c + xb[blk, 3:], r

    def fun(self, x: np.ndarray) -> np.ndarray:
        qa, _ = self._moved(x, self.bc, self.a)
        qb, _ = self._moved(x, self.bp, self.b)
        xb = x.reshape(self.nb, 6)
        damp = np.concatenate([(xb[:, :3] + self.rot_cur) * self.scale, xb[:, 3:] + self.off_cur],
                              axis=1) * self.wd[:, None]
        return np.concatenate([(self.wj * (qa - qb)).ravel(), damp.ravel()])

    def jac(self, x: np.ndarray):
        xb = x.reshape(self.nb, 6)
        n = len(self.a)
        rows3 = np.arange(3 * n).reshape(n, 3)
        ri, ci, vals = [], [], []
        for blk, p, sign in ((self.bc, self.a, 1.0), (self.bp, self.b, -1.0)):
            _, r = self._moved(x, blk, p)
            jr = _right_jacobian(xb[blk, :3])
            jw = -(r @ (_skew(p - self.pivots[blk]) @ jr))
            j = np.concatenate([jw, np.broadcast_to(np.eye(3), jw.shape)], axis=2) * (sign * self.wj)
            rr = np.broadcast_to(rows3[:, :, None], (n, 3, 6))
            cc = np.broadcast_to((blk * 6)[:, None, None] + np.arange(6)[None, None, :], rr.shape)
            ri.append(rr.ravel())
            ci.append(cc.ravel())
            vals.append(j.ravel())
        d = np.tile(np.r_[np.full(3, self.scale), np.ones(3)], self.nb) * np.repeat(self.wd, 6)
        ri.append(3 * n + np.arange(6 * self.nb))
        ci.append(np.arange(6 * self.nb))
        vals.append(d)
        return sparse.csr_matrix((np.concatenate(vals), (np.concatenate(ri), np.concatenate(ci))),
                                 shape=(3 * n + 6 * self.nb, 6 * self.nb))


def register_piecewise(scans, rigid, parts: BodyParts, settings: PiecewiseSettings | None = None,
                       progress=None) -> PiecewiseResult:
    """Piecewise-rigid contour coherence on top of a rigid registration.

    scans: the K RangeScans; rigid: their :class:`RegistrationResult` (or (K, 4, 4)
    poses); parts: the body split of the front scan (scan 0) in the world frame
    (:class:`BodyParts`, e.g. from a fitted skeleton or :func:`estimate_body_parts`).

    Scan 0's points are labelled by the nearest part surface (:meth:`BodyParts.label`);
    the labels are propagated to the other scans, nearest first (:func:`propagate_labels`;
    points farther than ``label_near`` from every labelled point are labelled by the part
    surfaces too). Each part p of each scan
    k >= 1 gets a world-frame rigid correction ``G_kp`` (about its joint), scan 0's stay
    identity; the corrections are solved jointly against part-restricted contour
    correspondences (a part's predicted contour pairs only with the same part's observed
    contour), plus ``joint_weight * (G_kp(j_p) - G_kq(j_p))`` for each joint j_p between
    part p and its parent q, plus a small damping (trust-region reflective solve with a
    sparse analytic Jacobian). The outer loop re-finds correspondences as in
    :func:`register_rigid`. ``progress`` as there (the state passed is ``part_transforms``).
    """
    t0 = time.perf_counter()
    ps = settings or PiecewiseSettings()
    s = ps.registration
    if not isinstance(parts, BodyParts):
        raise RegistrationError(f"parts: expected a BodyParts, got {type(parts).__name__}")
    poses = rigid.poses if isinstance(rigid, RegistrationResult) else rigid
    scans, poses = _check_inputs(scans, poses)
    views = [_view(sc, k, s.contours) for k, sc in enumerate(scans)]
    k_n, p_n = len(views), len(parts)
    world = [transform_points(poses[k], v.points) for k, v in enumerate(views)]
    lab0, shapes = parts.label_and_shapes(world[0])
    z0 = poses[0][:3, 2]
    order = sorted(range(1, k_n), key=lambda k: -float(np.dot(poses[k][:3, 2], z0)))
    labels = propagate_labels(world, lab0, order, ps.label_max_distance, ps.label_near,
                              lambda q: parts.label(q, shapes))
    for k, v in enumerate(views):
        v.labels = labels[k]
        img = np.full(v.scan.shape[0] * v.scan.shape[1], -1, np.int64)
        img[v.scan.pixel_index] = labels[k]
        v.contour_labels = img.reshape(v.scan.shape)[v.contour.rows, v.contour.cols]
    part_g = np.tile(np.eye(4), (k_n, p_n, 1, 1))
    rng = np.random.default_rng(0)
    history: list[IterationRecord] = []
    converged = False
    nb = (k_n - 1) * p_n
    report, close = _reporter(progress, "contour coherence (piecewise)", s.max_iterations)
    try:
        for it in range(s.max_iterations):
            gate = s.gate(it)
            pairs = _collect(views, poses, part_g, gate, s.max_distance_px[0], s.contours_at(it), rng)
            if len(pairs) == 0:
                raise RegistrationError(f"piecewise iteration {it}: no part-to-part contour correspondences "
                                        f"within {gate:.1f} px")
            # Pivots: each part's joint where the current correction puts it (root: its centre).
            kk = np.repeat(np.arange(1, k_n), p_n)
            pp = np.tile(np.arange(p_n), k_n - 1)
            g = part_g[kk, pp]
            pivots = np.einsum("nij,nj->ni", g[:, :3, :3], parts.joints[pp]) + g[:, :3, 3]
            priors = np.tile(ps.part_priors(p_n), k_n - 1)
            extra = _JointTerms(parts, part_g, pivots, p_n, ps.joint_weight, priors, ps.part_scale)
            prob = _Problem(pairs, np.ones(len(pairs)), pivots, s.residual, extra)
            zero = np.zeros(nb * 6)
            prob.w = _huber_weights(prob.distances(zero), pairs.scale, s.huber_px)
            x = _solve(prob, dense=False, max_nfev=s.max_nfev)
            delta = _apply(x, pivots).reshape(k_n - 1, p_n, 4, 4)
            part_g = part_g.copy()
            part_g[1:] = delta @ part_g[1:]
            history.append(_record(it, gate, prob, x))
            report(history[-1], part_g)
            if s.converged(history):
                converged = True
                break
    finally:
        close()
    return PiecewiseResult(poses=poses, part_transforms=part_g, labels=tuple(labels), history=tuple(history),
                           converged=converged, wall_s=time.perf_counter() - t0)


#: Part names of the nine-part body (VRM 1.0 bone names for the limbs).
BODY_PART_NAMES = ("torso", "leftUpperArm", "leftLowerArm", "rightUpperArm", "rightLowerArm",
                   "leftUpperLeg", "leftLowerLeg", "rightUpperLeg", "rightLowerLeg")
BODY_PART_PARENTS = (-1, 0, 1, 0, 3, 0, 5, 0, 7)

# Joint heights and offsets as fractions of stature (Drillis & Contini 1966, as tabulated
# by Winter, "Biomechanics and Motor Control of Human Movement"): shoulder 0.818, hip
# 0.530, knee 0.285, ankle 0.039; upper arm 0.186, forearm 0.146, hand 0.108; shoulder
# breadth 0.259 (joint centres about 0.11 each side), hip joints about 0.05 each side.
_SHOULDER, _HIP, _KNEE, _ANKLE = 0.818, 0.530, 0.285, 0.039
_UPPER_ARM, _FOREARM, _HAND = 0.186, 0.146, 0.108
_SHOULDER_X, _HIP_X = 0.11, 0.05
_DEPTH = 0.035
_LIMB_DEPTH = 0.02


def body_parts_from_joints(joints: dict) -> BodyParts:
    """The nine-part body from joint positions (world, metres), keyed by VRM names:
    ``hips, neck, head`` (top of the head), ``leftUpperArm`` (shoulder),
    ``leftLowerArm`` (elbow), ``leftHand`` (wrist), ``leftHandEnd`` (finger tips),
    ``leftUpperLeg`` (hip), ``leftLowerLeg`` (knee), ``leftFoot`` (ankle), ``leftToes``
    and the ``right*`` twins. Each part's bones run between its joints; the torso also
    owns the collar and pelvis bones."""
    need = ["hips", "neck", "head"] + [f"{s}{j}" for s in ("left", "right") for j in
                                       ("UpperArm", "LowerArm", "Hand", "HandEnd", "UpperLeg", "LowerLeg",
                                        "Foot", "Toes")]
    missing = [k for k in need if k not in joints]
    if missing:
        raise RegistrationError(f"body_parts_from_joints: missing joints {missing}")
    j = {k: np.asarray(joints[k], np.float64) for k in need}
    bones, part = [], []

    def bone(a, b, p):
        bones.append((j[a], j[b]))
        part.append(p)

    for a, b in (("hips", "neck"), ("neck", "head"), ("neck", "leftUpperArm"), ("neck", "rightUpperArm"),
                 ("hips", "leftUpperLeg"), ("hips", "rightUpperLeg")):
        bone(a, b, 0)
    for side, base in (("left", 1), ("right", 3)):
        bone(f"{side}UpperArm", f"{side}LowerArm", base)
        bone(f"{side}LowerArm", f"{side}Hand", base + 1)
        bone(f"{side}Hand", f"{side}HandEnd", base + 1)
    for side, base in (("left", 5), ("right", 7)):
        bone(f"{side}UpperLeg", f"{side}LowerLeg", base)
        bone(f"{side}LowerLeg", f"{side}Foot", base + 1)
        bone(f"{side}Foot", f"{side}Toes", base + 1)
    pivots = [j["hips"]] + [j[f"{s}{n}"] for s, n in (("left", "UpperArm"), ("left", "LowerArm"),
                                                        ("right", "UpperArm"), ("right", "LowerArm"),
                                                        ("left", "UpperLeg"), ("left", "LowerLeg"),
                                                        ("right", "UpperLeg"), ("right", "LowerLeg"))]
    return BodyParts(names=BODY_PART_NAMES, parents=np.array(BODY_PART_PARENTS), joints=np.array(pivots),
                     bones=np.array(bones), bone_part=np.array(part))


def _axis_through(pivot: np.ndarray, points: np.ndarray, default: np.ndarray, min_points: int) -> np.ndarray:
    """(3,) unit direction of the line through ``pivot`` that best fits ``points`` (M, 3)
    (the leading eigenvector of their second moment about the pivot), pointing toward
    them; ``default`` for fewer than ``min_points`` points."""
    if len(points) < min_points:
        return default
    q = points - pivot
    w, v = np.linalg.eigh(q.T @ q)
    d = v[:, -1]
    return d if float(np.mean(q @ d)) > 0 else -d


def estimate_body_parts(points_world: np.ndarray, min_arm_points: int = 50) -> BodyParts:
    """A nine-part body guessed from the front scan alone, for when no skeleton is known
    yet (registration runs before rigging). The subject stands on y = 0 facing +z, its
    left along +x, arms away from the body (A- or T-pose).

    Stature H is the highest point. Joint heights and lateral offsets are standard
    anthropometric fractions of H (Drillis & Contini), centred on the torso's median x and
    0.035 H behind its front surface's median z. The arms follow the points beside the
    torso (farther than 0.14 H from the centre line, between 0.45 H and 0.80 H high, on
    that side), moved 0.02 H back (the front scan sees a limb's front): the upper arm is
    the line through the shoulder that best fits those within an upper arm's length of
    it, the forearm and hand the line through the elbow that fits those beyond it, so a
    forearm held forward bends the arm at the elbow instead of tilting it all; without
    enough such points a segment keeps the principal axis of them all, and without those
    the arm hangs straight down. Legs run straight down from the hips, feet point +z."""
    p = np.asarray(points_world, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 100:
        raise RegistrationError(f"estimate_body_parts: need (N >= 100, 3) points, got {p.shape}")
    h = float(p[:, 1].max())
    if h < 0.5:
        raise RegistrationError(f"estimate_body_parts: the highest point is {h:.3f} m above the floor; "
                                f"expected a standing person (floor at y = 0)")
    band = (p[:, 1] > 0.55 * h) & (p[:, 1] < 0.75 * h)
    cx = float(np.median(p[band, 0])) if band.any() else float(np.median(p[:, 0]))
    # The front scan sees the front surface, about 0.035 H in front of the joint centres.
    cz = (float(np.median(p[band, 2])) if band.any() else float(np.median(p[:, 2]))) - _DEPTH * h
    j: dict[str, np.ndarray] = {
        "hips": np.array([cx, _HIP * h, cz]),
        "neck": np.array([cx, _SHOULDER * h, cz]),
        "head": np.array([cx, h, cz]),
    }
    for side, sx in (("left", 1.0), ("right", -1.0)):
        sh = np.array([cx + sx * _SHOULDER_X * h, _SHOULDER * h, cz])
        off = (p[:, 0] - cx) * sx
        arm = p[(off > 0.14 * h) & (p[:, 1] > 0.45 * h) & (p[:, 1] < 0.80 * h)]
        d = np.array([0.0, -1.0, 0.0])
        if len(arm) >= min_arm_points:
            c = arm.mean(axis=0)
            _, _, vt = np.linalg.svd(arm - c, full_matrices=False)
            d = vt[0] if vt[0][1] < 0 else -vt[0]
        # Each segment's own axis, through its joint: a forearm held forward (MakeHuman's
        # A-pose) bent the one axis through both, and the upper arm's bone left its points.
        # The front scan sees a limb's front, about _LIMB_DEPTH H before its axis.
        axis_pts = arm - [0.0, 0.0, _LIMB_DEPTH * h]
        d_upper = _axis_through(sh, axis_pts[np.linalg.norm(axis_pts - sh, axis=1) < _UPPER_ARM * h], d,
                                min_arm_points)
        elbow = sh + _UPPER_ARM * h * d_upper
        beyond = ((axis_pts - elbow) @ d_upper > 0) & \
            (np.linalg.norm(axis_pts - elbow, axis=1) < (_FOREARM + _HAND) * h)
        d_fore = _axis_through(elbow, axis_pts[beyond], d_upper, min_arm_points)
        j[f"{side}UpperArm"] = sh
        j[f"{side}LowerArm"] = elbow
        j[f"{side}Hand"] = elbow + _FOREARM * h * d_fore
        j[f"{side}HandEnd"] = j[f"{side}Hand"] + _HAND * h * d_fore
        hip = np.array([cx + sx * _HIP_X * h, _HIP * h, cz])
        j[f"{side}UpperLeg"] = hip
        j[f"{side}LowerLeg"] = np.array([hip[0], _KNEE * h, cz])
        j[f"{side}Foot"] = np.array([hip[0], _ANKLE * h, cz])
        j[f"{side}Toes"] = np.array([hip[0], 0.0, cz + 0.08 * h])
    return body_parts_from_joints(j)


def contour_residual(scans, poses, gate_px: float = 10.0, settings: RegistrationSettings | None = None,
                     part_transforms: np.ndarray | None = None, labels=None) -> tuple[float, int]:
    """(RMS Eq. 1 point-to-ray distance in metres, correspondences) of scans at given poses,
    with one fixed distance gate (pixels) and the final contour settings, for comparing
    registrations on equal terms. With ``part_transforms`` (K, P, 4, 4) and ``labels``
    (per-scan arrays, as in :class:`PiecewiseResult`) the correspondences are restricted to
    equal parts and the points moved by their part's correction."""
    s = settings or RegistrationSettings()
    scans, poses = _check_inputs(scans, poses)
    cs = s.contours_at(10**6)
    views = [_view(sc, k, cs) for k, sc in enumerate(scans)]
    if part_transforms is not None:
        if labels is None or len(labels) != len(views):
            raise RegistrationError("contour_residual: part_transforms need per-scan labels")
        for v, lab in zip(views, labels):
            v.labels = np.asarray(lab, np.int64)
            img = np.full(v.scan.shape[0] * v.scan.shape[1], -1, np.int64)
            img[v.scan.pixel_index] = v.labels
            v.contour_labels = img.reshape(v.scan.shape)[v.contour.rows, v.contour.cols]
        part_transforms = np.asarray(part_transforms, np.float64)
    pairs = _collect(views, poses, part_transforms, gate_px, gate_px, cs, np.random.default_rng(0))
    n_blocks = (len(views) - 1) * (1 if part_transforms is None else part_transforms.shape[1])
    prob = _Problem(pairs, np.ones(len(pairs)), np.zeros((n_blocks, 3)), s.residual)
    return prob.contour_rms(np.zeros(n_blocks * 6)), len(pairs)


# --------------------------------------------------------------------------- ICP baseline


@dataclass(frozen=True)
class IcpSettings:
    """Open3D point-to-plane ICP, the shape-based baseline.

    max_correspondence_distance: metres (5 cm); voxel: downsampling before ICP (metres,
    0 = none); normal_radius / normal_max_nn: Open3D normal estimation; max_iterations.
    """

    max_correspondence_distance: float = 0.05
    voxel: float = 0.01
    normal_radius: float = 0.05
    normal_max_nn: int = 30
    max_iterations: int = 60


def icp_point_to_plane(scans, initial_poses=None, settings: IcpSettings | None = None) -> RegistrationResult:
    """Open3D point-to-plane ICP (``registration_icp`` with
    ``TransformationEstimationPointToPlane``) from the same start as
    :func:`register_rigid`: scan k (k >= 1) is registered onto scan k - 1, starting from
    their initial relative pose, and the results are chained from scan 0's pose.
    ``history`` holds one record per pair (its inlier RMSE as ``rms_after``)."""
    import open3d as o3d

    t0 = time.perf_counter()
    s = settings or IcpSettings()
    scans, init = _check_inputs(scans, initial_poses)

    def cloud(k: int, sc: RangeScan):
        if not isinstance(sc, RangeScan) or sc.valid_count == 0:
            raise RegistrationError(f"scan {k}: no valid depth pixels for ICP")
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sc.points("camera")))
        if s.voxel > 0:
            pc = pc.voxel_down_sample(s.voxel)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=s.normal_radius,
                                                                 max_nn=s.normal_max_nn))
        pc.orient_normals_towards_camera_location(np.zeros(3))
        return pc

    clouds = [cloud(k, sc) for k, sc in enumerate(scans)]
    poses = init.copy()
    history = []
    est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    crit = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=s.max_iterations)
    for k in range(1, len(scans)):
        rel0 = rigid_inverse(init[k - 1]) @ init[k]
        r = o3d.pipelines.registration.registration_icp(clouds[k], clouds[k - 1],
                                                         s.max_correspondence_distance, rel0, est, crit)
        poses[k] = poses[k - 1] @ np.asarray(r.transformation)
        history.append(IterationRecord(k - 1, float("nan"), int(len(r.correspondence_set)), float("nan"),
                                       float(r.inlier_rmse), float("nan"), float("nan")))
    return RegistrationResult(poses=poses, history=tuple(history), converged=True,
                              wall_s=time.perf_counter() - t0)
