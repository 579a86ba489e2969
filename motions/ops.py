"""Clip operations: blending, resampling, root-motion split, mirroring, and the
crowd sampler the runtime calls every frame (:class:`ClipBank`).

Every operation is vectorised over frames and characters; the only Python loops are
over joints or clip layers.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from . import quat
from ._validate import as_array, frozen
from .clip import Clip, ClipError
from .kinematics import _resolve_backend, global_pose, numba_kernels, run_kernel
from .skeleton import Skeleton

# -- blending ------------------------------------------------------------------------------


def _normalised_weights(weights, k: int, n: int) -> np.ndarray:
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim == 1:
        if w.shape != (k,):
            raise ClipError(f"weights: expected shape ({k},) or ({k}, {n}), got {w.shape}")
        w = np.broadcast_to(w[:, None], (k, n))
    elif w.shape != (k, n):
        raise ClipError(f"weights: expected shape ({k},) or ({k}, {n}), got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ClipError("weights: contain NaN or infinity")
    if np.any(w < 0):
        idx = tuple(int(i) for i in np.argwhere(w < 0)[0])
        raise ClipError(f"weights: negative weight {float(w[idx]):g} at index {idx}")
    total = w.sum(axis=0)
    if np.any(total <= 0):
        i = int(np.flatnonzero(total <= 0)[0])
        raise ClipError(f"weights: character {i} has total weight {float(total[i]):g}; need > 0")
    return w / total


def blend(rotations: np.ndarray, weights, roots: np.ndarray | None = None
          ) -> tuple[np.ndarray, np.ndarray | None]:
    """Weighted blend of K poses for N characters at once.

    rotations: (K, N, J, 4) local rotations of K poses (clips sampled, layers).
    weights: (K,) or (K, N), non-negative, normalised here to sum to 1 per character.
    roots: optional (K, N, 3) root translations, blended linearly.
    Returns rotations (N, J, 4) and roots (N, 3) (None when not given).

    Rotations are averaged by sign-aligned nlerp: each pose's quaternions are flipped
    into the hemisphere of the most heavily weighted pose (first on ties), summed with
    the weights and renormalised. For two poses this is nlerp; for poses within ~60
    degrees of each other it is within 0.3 degrees of the true weighted mean.
    """
    rotations = np.asarray(rotations, dtype=np.float64)
    if rotations.ndim != 4 or rotations.shape[-1] != 4:
        raise ClipError(f"rotations: expected shape (K, N, J, 4), got {rotations.shape}")
    k, n = rotations.shape[:2]
    w = _normalised_weights(weights, k, n)
    ref = rotations[np.argmax(w, axis=0), np.arange(n)]                  # (N, J, 4)
    dots = np.einsum("knjc,njc->knj", rotations, ref)
    signed = np.where(dots[..., None] < 0, -rotations, rotations)
    out = np.einsum("kn,knjc->njc", w, signed)
    out /= np.linalg.norm(out, axis=-1, keepdims=True)
    if roots is None:
        return out, None
    roots = np.asarray(roots, dtype=np.float64)
    if roots.shape != (k, n, 3):
        raise ClipError(f"roots: expected shape ({k}, {n}, 3), got {roots.shape}")
    return out, np.einsum("kn,knc->nc", w, roots)


# -- resampling ------------------------------------------------------------------------------


def resample(clip: Clip, fps: float) -> Clip:
    """The clip at a new frame rate: slerp for rotations, linear for the root, nearest
    frame for contacts. The duration is kept (down to a whole number of new frames)."""
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        raise ClipError(f"fps: expected a number, got {fps!r}") from None
    if not np.isfinite(fps) or fps <= 0:
        raise ClipError(f"fps: must be a positive number, got {fps!r}")
    count = int(np.floor(clip.duration * fps + 1e-9)) + 1
    times = np.arange(count) / fps
    rot, root = clip.sample(times)
    contacts = None
    if clip.contacts is not None:
        nearest = np.clip(np.rint(times * clip.fps).astype(np.int64), 0, clip.frame_count - 1)
        contacts = clip.contacts[nearest]
    return Clip(clip.skeleton, fps, rot, root, name=clip.name, contacts=contacts)


# -- root motion -----------------------------------------------------------------------------


def yaw_quaternion(angle) -> np.ndarray:
    """Rotations (..., 4) by ``angle`` radians about +Y."""
    angle = np.asarray(angle, dtype=np.float64)
    q = np.zeros(angle.shape + (4,))
    q[..., 1] = np.sin(angle / 2)
    q[..., 3] = np.cos(angle / 2)
    return q


def heading(rotations: np.ndarray, rest_rotation: np.ndarray | None = None) -> np.ndarray:
    """Facing angle about +Y (radians, 0 = facing +Z, +pi/2 = facing +X) of global
    rotations (..., 4), measured relative to ``rest_rotation`` (the rest pose faces +Z).

    The facing is the rotated +Z axis projected on the ground; where it points nearly
    straight up or down the twist of the rotation about +Y is used instead."""
    q = np.asarray(rotations, dtype=np.float64)
    if rest_rotation is not None:
        q = quat.multiply(q, quat.conjugate(rest_rotation))
    f = quat.rotate(q, np.array([0.0, 0.0, 1.0]))
    flat = np.hypot(f[..., 0], f[..., 2]) < 1e-6
    h = np.arctan2(f[..., 0], f[..., 2])
    twist = 2.0 * np.arctan2(q[..., 1], q[..., 3])
    return np.where(flat, twist, h)


@dataclass(frozen=True, eq=False)
class RootMotion:
    """The root's travel over the ground, split off a clip by :func:`split_root_motion`.

    fps: frames per second of the clip.
    heading: (T,) radians about +Y per frame, unwrapped (0 faces +Z).
    velocity: (T, 3) m/s, the root's ground velocity in the heading frame (x left,
        z forward; y always 0): frame t's is the step to frame t + 1 (the last frame
        repeats the previous one).
    yaw_rate: (T,) rad/s, heading change to the next frame (last repeats).
    start: (3,) the root's ground position (x, 0, z) at frame 0.
    """

    fps: float
    heading: np.ndarray
    velocity: np.ndarray
    yaw_rate: np.ndarray
    start: np.ndarray

    @property
    def speed(self) -> np.ndarray:
        """(T,) m/s ground speed."""
        return np.linalg.norm(self.velocity, axis=-1)


def split_root_motion(clip: Clip, heading_smoothing: float = 0.0) -> tuple[Clip, RootMotion]:
    """Split a clip into in-place motion and root motion.

    The in-place clip keeps the root's height and its rotation less the heading, with
    the root's ground position at x = z = 0; :func:`apply_root_motion` puts the two back
    together (to 1e-9 m / 1e-9 rad).

    heading_smoothing: seconds; the heading is the root's facing averaged over this
        window (a walk's pelvis swings a few degrees each step: with smoothing that
        swing stays in the in-place clip and the root motion turns smoothly). 0 takes
        the facing of every frame, so the in-place clip faces +Z exactly."""
    if not (np.isfinite(heading_smoothing) and heading_smoothing >= 0):
        raise ClipError(f"heading_smoothing: must be >= 0 seconds, got {heading_smoothing!r}")
    sk = clip.skeleton
    r0 = clip.rotations[:, 0]
    h = np.unwrap(heading(r0, sk.rest_rotation[0]))
    half = int(round(heading_smoothing * clip.fps / 2))
    if half > 0 and len(h) > 1:
        padded = np.pad(h, half, mode="reflect", reflect_type="odd")  # keeps a steady turn steady
        h = np.convolve(padded, np.full(2 * half + 1, 1.0 / (2 * half + 1)), mode="valid")
    rot = np.array(clip.rotations)
    rot[:, 0] = quat.multiply(yaw_quaternion(-h), r0)
    root = np.array(clip.root_translation)
    ground = root * [1.0, 0.0, 1.0]
    root[:, [0, 2]] = 0.0
    t = clip.frame_count
    if t > 1:
        step = np.diff(ground, axis=0) * clip.fps
        vel = quat.rotate(yaw_quaternion(-h[:-1]), step)
        vel = np.concatenate([vel, vel[-1:]])
        rate = np.diff(h) * clip.fps
        rate = np.concatenate([rate, rate[-1:]])
    else:
        vel = np.zeros((1, 3))
        rate = np.zeros(1)
    vel[:, 1] = 0.0
    in_place = Clip(sk, clip.fps, rot, root, name=f"{clip.name}-in-place", contacts=clip.contacts)
    motion = RootMotion(clip.fps, frozen(h), frozen(vel), frozen(rate), frozen(ground[0]))
    return in_place, motion


def apply_root_motion(clip: Clip, motion: RootMotion, start=None, start_heading: float | None = None,
                      name: str | None = None) -> Clip:
    """Put root motion back onto an in-place clip (the inverse of
    :func:`split_root_motion`), optionally from another ground position and heading."""
    t = clip.frame_count
    if motion.heading.shape != (t,):
        raise ClipError(f"motion: {motion.heading.shape[0]} frames of root motion for a clip of {t} frames")
    h0 = motion.heading[0] if start_heading is None else float(start_heading)
    h = np.concatenate([[h0], h0 + np.cumsum(motion.yaw_rate[:-1] / motion.fps)])
    if start_heading is None:
        h = np.array(motion.heading)  # exact when replaying in place
    p0 = motion.start if start is None else as_array(ClipError, "start", start, np.float64, (3,))
    steps = quat.rotate(yaw_quaternion(h[:-1]), motion.velocity[:-1]) / motion.fps
    ground = np.concatenate([p0[None] * [1.0, 0.0, 1.0], p0 * [1.0, 0.0, 1.0] + np.cumsum(steps, axis=0)])
    rot = np.array(clip.rotations)
    rot[:, 0] = quat.multiply(yaw_quaternion(h), rot[:, 0])
    root = np.array(clip.root_translation)
    root[:, [0, 2]] += ground[:, [0, 2]]
    return Clip(clip.skeleton, clip.fps, rot, root, name=name or clip.name.removesuffix("-in-place"),
                contacts=clip.contacts)


# -- loops -----------------------------------------------------------------------------------
#
# A looping sampler (Clip.sample(loop=True), ClipBank, the runtime's locomotion) takes a
# clip's last frame to stand for its first: it plays frames 0 .. T-2 and wraps from frame
# T-2 to frame 0 over one frame interval. A seamless loop therefore has its last frame
# equal to its first (the pose; the root one stride further on) and changes across the wrap
# as it does inside the clip (its velocity is continuous there too).


def _log(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3), radians, of unit quaternions (..., 4) (the short arc)."""
    q = np.where(q[..., 3:] < 0, -q, q)
    s = np.linalg.norm(q[..., :3], axis=-1, keepdims=True)
    w = q[..., 3:]
    small = s < 1e-9
    scale = np.where(small, 2.0 / np.maximum(w, 1e-12), 2.0 * np.arctan2(s, w) / np.where(small, 1.0, s))
    return q[..., :3] * scale


def _exp(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) of rotation vectors (..., 3), radians."""
    a = np.linalg.norm(r, axis=-1, keepdims=True)
    k = np.where(a < 1e-9, 0.5 - a * a / 48.0, np.sin(a / 2) / np.where(a < 1e-9, 1.0, a))
    return np.concatenate([r * k, np.cos(a / 2)], axis=-1)


def _net_turn(clip: Clip) -> float:
    """Radians about +Y the root's facing turns from the first to the last frame."""
    h = heading(clip.rotations[[0, -1], 0], clip.skeleton.rest_rotation[0])
    return float(np.angle(np.exp(1j * (h[1] - h[0]))))


def _wrapped_first(clip: Clip, keep_turn: bool) -> np.ndarray:
    """(J, 4) frame 0 as the frame after the last one: frame 0 itself, or with
    ``keep_turn`` its root turned on by the clip's net heading change (the next cycle
    of a turning loop carries on turning)."""
    q = np.array(clip.rotations[0])
    if keep_turn:
        q[0] = quat.multiply(yaw_quaternion(_net_turn(clip)), q[0])
    return q


def _step_frames(clip: Clip, keep_turn: bool) -> np.ndarray:
    """(T - 1,) radians: the heading frame of each step of the root (constant for a
    straight loop; a linear ramp over the net turn with ``keep_turn``)."""
    h0 = heading(clip.rotations[0, 0], clip.skeleton.rest_rotation[0])
    n = clip.frame_count - 1
    turn = _net_turn(clip) if keep_turn else 0.0
    return float(h0) + turn * (np.arange(n) + 0.5) / n


@dataclass(frozen=True, eq=False)
class SeamReport:
    """The loop seam of a clip as a looping sampler plays it (the last frame stands for
    the first, see the note at the top of this section). Angles in degrees.

    joints: (J,) joint names.
    pop: (J,) rotation between the last frame and the first: an instantaneous jump at
        the wrap (0 in a seamless loop).
    seam_step: (J,) rotation from frame T-2 to frame 0, the change played over the
        wrap's frame interval.
    step_p95, step_median: (J,) 95th percentile and median of the per-frame changes
        inside the clip (frame t to t + 1, t < T - 2).
    seam_accel, accel_p95: (J,) degrees per frame: the largest change of the per-frame
        rotation vector on either side of the wrap, and the 95th percentile inside.
    root_height_jump: metres, the root's height at the last frame less the first.
    root_velocity_jump: (3,) m/s, the root's velocity out of the wrap (frame 0 to 1)
        less the velocity into it (frame T-2 to T-1), in the root's heading frame.
    root_velocity_change_p95: m/s, 95th percentile of the root velocity's change from
        one step to the next inside the clip.
    """

    joints: tuple[str, ...]
    pop: np.ndarray
    seam_step: np.ndarray
    step_p95: np.ndarray
    step_median: np.ndarray
    seam_accel: np.ndarray
    accel_p95: np.ndarray
    root_height_jump: float
    root_velocity_jump: np.ndarray
    root_velocity_change_p95: float

    def ratio(self, floor: float = 0.5) -> np.ndarray:
        """(J,) seam step over the inside's 95th-percentile step (which is floored at
        ``floor`` degrees, so joints that barely move do not divide by ~0)."""
        return self.seam_step / np.maximum(self.step_p95, floor)

    def worst(self) -> tuple[str, float, float]:
        """(joint, seam step, its 95th-percentile step) of the joint with the largest ratio."""
        j = int(np.argmax(self.ratio()))
        return self.joints[j], float(self.seam_step[j]), float(self.step_p95[j])

    def summary(self) -> str:
        """One line: the worst pop and seam step, and the root's jumps."""
        jp = int(np.argmax(self.pop))
        joint, step, p95 = self.worst()
        return (f"pop {self.pop[jp]:.1f} deg at {self.joints[jp]}; seam step {step:.1f} deg at {joint} "
                f"(inside p95 {p95:.1f}); root height jump {self.root_height_jump * 1000:.1f} mm, "
                f"velocity jump {np.linalg.norm(self.root_velocity_jump):.2f} m/s "
                f"(inside p95 {self.root_velocity_change_p95:.2f})")


def _steps(rotations: np.ndarray) -> np.ndarray:
    """(T - 1, J, 3) radians: rotation vectors from each frame to the next, in the
    joint's local frame (``q[t + 1] = q[t] exp(step[t])``)."""
    return _log(quat.multiply(quat.conjugate(rotations[:-1]), rotations[1:]))


def loop_seam_report(clip: Clip, keep_turn: bool = False) -> SeamReport:
    """Measure how ``clip`` jumps where a looping sampler wraps it (:class:`SeamReport`).

    keep_turn: the clip is a turning loop: its root's next cycle carries on from the
        last frame's heading (the net turn is not a jump), as for a turn-in-place cycle.
    Needs at least 4 frames.
    """
    t = clip.frame_count
    if t < 4:
        raise ClipError(f"loop_seam_report: a loop needs at least 4 frames, got {t}")
    r = clip.rotations
    first = _wrapped_first(clip, keep_turn)
    played = np.concatenate([r[:-1], first[None]])             # frames 0 .. T-2, then frame 0 again
    steps = _steps(played)                                       # (T-1, J, 3); the last is the wrap
    mag = np.degrees(np.linalg.norm(steps, axis=-1))
    acc = np.degrees(np.linalg.norm(np.diff(np.concatenate([steps, steps[:1]]), axis=0), axis=-1))
    # acc[k] = step[k+1] - step[k]; acc[-2] and acc[-1] involve the wrap's step
    pop = np.degrees(np.linalg.norm(_log(quat.multiply(quat.conjugate(r[-1]), first)), axis=-1))
    root = clip.root_translation
    frames = _step_frames(clip, keep_turn)
    vel = quat.rotate(yaw_quaternion(-frames), np.diff(root, axis=0)) * clip.fps   # (T-1, 3)
    dv = np.linalg.norm(np.diff(vel, axis=0), axis=-1)
    return SeamReport(
        joints=tuple(clip.skeleton.names), pop=frozen(pop), seam_step=frozen(mag[-1]),
        step_p95=frozen(np.percentile(mag[:-1], 95, axis=0)), step_median=frozen(np.median(mag[:-1], axis=0)),
        seam_accel=frozen(acc[-2:].max(axis=0)), accel_p95=frozen(np.percentile(acc[:-2], 95, axis=0)),
        root_height_jump=float(root[-1, 1] - root[0, 1]), root_velocity_jump=frozen(vel[0] - vel[-1]),
        root_velocity_change_p95=float(np.percentile(dv, 95)))


#: Pose distance of :func:`loop_cut`: metres of root height that count as one radian.
_HEIGHT_PER_RADIAN = 0.1


def loop_cut(clip: Clip, max_trim: float = 0.1, window: int = 2, keep_turn: bool = False) -> tuple[int, int]:
    """Cut points ``(start, end)`` where the clip's pose best matches itself, so that
    frames ``start .. end`` (``end`` standing for ``start``) make the best loop.

    max_trim: the largest fraction of the clip's frame intervals the cut may drop, from
        the start and the end together (so at least ``1 - max_trim`` of the cycle is kept).
    window: frames either side of the cut compared as well (the pose's motion matters,
        not the pose alone, as in motion graphs, Kovar et al. 2002).
    keep_turn: the root's heading is left out of the comparison (a turning loop).

    The distance between frames a and b is the mean over joints and over the window of
    the squared rotation angle (radians^2) between them, plus the squared root-height
    difference at 0.1 m per radian. Of equally good cuts the one keeping more frames wins.
    """
    t = clip.frame_count
    if t < 4:
        raise ClipError(f"loop_cut: a loop needs at least 4 frames, got {t}")
    if not 0 <= max_trim < 0.5:
        raise ClipError(f"max_trim: must be a fraction within [0, 0.5), got {max_trim!r}")
    if window < 0:
        raise ClipError(f"window: must be >= 0 frames, got {window!r}")
    m = int(np.floor(max_trim * (t - 1) + 1e-9))
    if m == 0:
        return 0, t - 1
    r = np.array(clip.rotations)
    if keep_turn:
        h = heading(r[:, 0], clip.skeleton.rest_rotation[0])
        r[:, 0] = quat.multiply(yaw_quaternion(-h), r[:, 0])
    y = clip.root_translation[:, 1] / _HEIGHT_PER_RADIAN
    s, e = np.meshgrid(np.arange(m + 1), np.arange(t - 1 - m, t), indexing="ij")
    ok = (s + (t - 1 - e)) <= m
    s, e = s[ok], e[ok]
    total = np.zeros(len(s))
    count = np.zeros(len(s))
    for k in range(-window, window + 1):           # a loop over the window's few offsets
        a, b = s + k, e + k
        valid = (a >= 0) & (b <= t - 1) & (a < t) & (b >= 0)
        ang = quat.angle_between(r[a[valid]], r[b[valid]])           # (n, J)
        total[valid] += np.mean(ang ** 2, axis=-1) + (y[a[valid]] - y[b[valid]]) ** 2
        count[valid] += 1
    cost = total / count
    best = np.flatnonzero(cost <= cost.min() * (1 + 1e-6) + 1e-12)
    i = best[np.argmax((e - s)[best])]
    return int(s[i]), int(e[i])


def _parabola(n: int, into: np.ndarray, out: np.ndarray) -> np.ndarray:
    """(n + 1, ...) offsets over frames 0..n, zero at both ends, whose per-frame change
    grows linearly so that it adds ``out - into`` to the change into the wrap less the
    change out of it: ``K (u^2 - u) / 2``, u = i / n, K = (out - into) n^2 / (n - 1)."""
    u = (np.arange(n + 1) / n).reshape((n + 1,) + (1,) * np.ndim(into))
    return (out - into) * (n * n / max(n - 1, 1)) * (u * u - u) / 2


def _held(clip: Clip, contacts: np.ndarray, feet) -> np.ndarray:
    """(T - 1, J) bool: frame steps over which a foot that the joint moves (the joint is
    the foot, an ancestor or a descendant of it) is planted at both ends."""
    j = clip.skeleton.joint_count
    par = clip.skeleton.parents
    held = np.zeros((clip.frame_count - 1, j), dtype=bool)
    planted = contacts[1:] & contacts[:-1]                        # (T-1, 2)
    for k, foot in enumerate(feet):                               # a loop over the two feet
        moved = np.zeros(j, dtype=bool)
        a = foot
        while a >= 0:                                             # the foot and its ancestors
            moved[a] = True
            a = par[a]
        below = np.zeros(j, dtype=bool)
        below[foot] = True
        for c in range(j):                                        # parents come before children
            below[c] |= par[c] >= 0 and below[par[c]]
        held[:, moved | below] |= planted[:, k:k + 1]
    return held


def _ramps(held: np.ndarray, need: np.ndarray, cap: np.ndarray) -> np.ndarray:
    """(n + 1, J) closure progress per joint, 0 at the first frame and 1 at the last.

    held: (n, J) frame steps that must not move (a planted foot); need: (J,) radians of
    residual to spread; cap: (J,) radians per frame the closure should not exceed.
    The residual goes first into the joint's last free run of steps (so every plant
    before it keeps its pose; a plant after it continues into frame 0, which the last
    frame becomes), up to ``cap`` per step, then into its other free steps up to
    ``cap``, then evenly into the rest. Without held steps the ramp is linear."""
    n, j = held.shape
    w = np.ones((n, j))
    for k in range(j):                                            # a loop over joints
        free = ~held[:, k]
        if free.all() or not free.any() or need[k] <= 0:
            continue
        last = int(np.flatnonzero(free)[-1])
        first = last
        while first > 0 and free[first - 1]:
            first -= 1
        tiers = np.zeros((3, n), dtype=bool)
        tiers[0, first:last + 1] = True
        tiers[1] = free & ~tiers[0]
        tiers[2] = ~free
        left, rate = float(need[k]), np.zeros(n)
        for i, tier in enumerate(tiers):                          # three tiers
            size = int(tier.sum())
            if size == 0:
                continue
            amount = left if i == 2 else min(left, cap[k] * size)
            rate[tier] = amount / size
            left -= amount
        w[:, k] = rate
    u = np.concatenate([np.zeros((1, j)), np.cumsum(w, axis=0)])
    return u / u[-1]


def make_loop(clip: Clip, max_trim: float = 0.0, window: int = 2, match_velocity: bool = False,
              keep_turn: bool = False, contacts=None, feet=None, keep_facing: bool = True,
              name: str | None = None) -> Clip:
    """``clip`` made into a seamless loop (for a sampler whose last frame stands for the first).

    1. Cut (``max_trim`` > 0): frames ``start .. end`` of :func:`loop_cut`, where the
       clip's motion best matches itself.
    2. Close ("loop closure"): the residual at the seam is spread over the cycle. Each
       joint's rotation gets a right-multiplied offset ``exp(u[i] r)`` in its local frame
       (tangent space), ``r`` the rotation vector from the last frame to the first and
       ``u`` a ramp from 0 at the first frame to 1 at the last (linear in time), so the
       last frame lands exactly on the first. The root's height is closed by the root's
       ramp; its ground path (the stride) is kept.
    3. With ``contacts`` ((T, 2) bool, left and right; ``True`` takes the clip's own) and
       ``feet`` (the left and right foot joints, names or indices), a joint's ramp stays
       flat while a foot it moves (the joint is the foot, above it or below it; the root
       moves both) is planted: the residual goes into the joint's last run of unplanted
       frames, at up to its median per-frame change, then its other unplanted frames, and
       only then the planted ones. Every plant before that last run keeps its pose, and a
       plant after it runs on into frame 0, which the last frame becomes; so the feet stay
       planted as :mod:`motions.contacts` finds them.
    match_velocity: also make the per-frame change across the wrap equal the change out
        of it, by a parabola (zero at both ends) on every joint, the root's height and
        the root's ground velocity (whose stride it keeps). It bends the velocity of the
        whole cycle (a planted foot then slides), so it is off by default.
    keep_turn: the clip is a turning loop: its root's net heading change is kept, and
        the next cycle carries on from it.
    keep_facing: keep the root's mean heading over the cycle, which closing a heading
        drift would turn by about half the drift, by turning every frame's root about +Y
        by the same angle: the cycle faces where it travels as before (a runtime that
        moves a loop along its mean facing keeps it straight). This constant turn moves
        planted feet about the root; retarget or re-plant afterwards, or pass False.

    Contacts of the clip (when present) are cut with the frames, the last set to the first.
    Returns a new clip of ``end - start + 1`` frames. Without ``match_velocity`` no joint
    turns by more than its pop ``|r|`` (by ``u[i] |r|`` at frame i), and its per-frame
    change alters by at most ``|r|`` times the ramp's largest step (``|r| / n`` linear).
    """
    if clip.frame_count < 4:
        raise ClipError(f"make_loop: a loop needs at least 4 frames, got {clip.frame_count}")
    s, e = loop_cut(clip, max_trim, window, keep_turn)
    if contacts is True:
        contacts = clip.contacts
    if contacts is not None:
        contacts = as_array(ClipError, "contacts", contacts, bool, (clip.frame_count, 2))[s:e + 1]
        if feet is None or len(feet) != 2:
            raise ClipError("feet: contacts need the (left, right) foot joints")
        idx = clip.skeleton.index
        try:
            feet = [int(f) if isinstance(f, (int, np.integer)) else idx[f] for f in feet]
        except KeyError as exc:
            raise ClipError(f"feet: no joint {exc} in the skeleton") from None
    c = clip.slice(s, e + 1)
    n = c.frame_count - 1
    r = c.rotations
    first = _wrapped_first(c, keep_turn)
    jump = _log(quat.multiply(quat.conjugate(r[-1]), first))            # (J, 3): r[-1] exp(jump) = first
    if contacts is None:
        u = np.broadcast_to((np.arange(n + 1) / n)[:, None], (n + 1, c.skeleton.joint_count))
    else:
        mag = np.linalg.norm(_steps(r), axis=-1)                         # (n, J) radians per frame
        cap = np.maximum(np.median(mag, axis=0), np.radians(0.5))
        u = _ramps(_held(c, contacts, feet), np.linalg.norm(jump, axis=-1), cap)     # (T, J)
    offset = u[..., None] * jump
    root = np.array(c.root_translation)
    y = root[:, 1]
    height = y + u[:, 0] * (y[0] - y[-1])
    if match_velocity:
        steps = _steps(r)
        offset = offset + _parabola(n, steps[-1], steps[0])
        dy = np.diff(y)
        height = height + _parabola(n, np.asarray(dy[-1]), np.asarray(dy[0]))
        frames = _step_frames(c, keep_turn)
        step = quat.rotate(yaw_quaternion(-frames), np.diff(c.root_translation, axis=0))   # (n, 3)
        ramp = np.diff(_parabola(n, step[-1], step[0]), axis=0)
        ramp[:, 1] = 0.0
        ground = np.cumsum(quat.rotate(yaw_quaternion(frames), step + ramp), axis=0)
        root[1:, [0, 2]] = c.root_translation[0, [0, 2]] + ground[:, [0, 2]]
    rot = quat.normalize(quat.multiply(r, _exp(offset)))
    rot[-1] = first
    if keep_facing:
        rest = c.skeleton.rest_rotation[0]
        mean = [np.angle(np.mean(np.exp(1j * heading(q[:-1, 0], rest)))) for q in (rot, r)]
        rot[:, 0] = quat.multiply(yaw_quaternion(mean[1] - mean[0]), rot[:, 0])
    root[:, 1] = height
    root[-1, 1] = root[0, 1]
    out_contacts = None
    if c.contacts is not None:
        out_contacts = np.array(c.contacts)
        out_contacts[-1] = out_contacts[0]
    return Clip(c.skeleton, c.fps, rot, root, name=name or c.name, contacts=out_contacts)


def repeat_loop(clip: Clip, count: int, keep_turn: bool = False, name: str | None = None) -> Clip:
    """``count`` cycles of a loop (last frame = first) played one after the other as one
    clip of ``count * (T - 1) + 1`` frames: each cycle's root carries on from where the
    previous one ended (one stride on, and with ``keep_turn`` turned by the net turn).
    Useful to process a loop with tools that do not know it is cyclic (plants straddling
    the seam become one), then :meth:`Clip.slice` one cycle from the middle."""
    if count < 1:
        raise ClipError(f"count: must be >= 1, got {count!r}")
    n = clip.frame_count - 1
    if n < 1:
        raise ClipError("repeat_loop: a loop needs at least 2 frames")
    turn = _net_turn(clip) if keep_turn else 0.0
    r, p = clip.rotations, clip.root_translation
    rel = (p - p[0]) * [1.0, 0.0, 1.0]
    stride = rel[-1]
    rots, roots = [], []
    start = p[0] * [1.0, 0.0, 1.0]
    for k in range(count):                          # a loop over a few cycles
        yaw = yaw_quaternion(k * turn)
        rk = np.array(r[:n] if k < count - 1 else r)
        rk[:, 0] = quat.multiply(yaw, rk[:, 0])
        pk = np.array(p[:n] if k < count - 1 else p)
        pk[:, [0, 2]] = (start + quat.rotate(yaw, rel[:len(pk)]))[:, [0, 2]]
        start = start + quat.rotate(yaw, stride)
        rots.append(rk)
        roots.append(pk)
    contacts = None
    if clip.contacts is not None:
        contacts = np.concatenate([clip.contacts[:n]] * (count - 1) + [clip.contacts])
    return Clip(clip.skeleton, clip.fps, np.concatenate(rots), np.concatenate(roots),
                name=name or clip.name, contacts=contacts)


# -- interior discontinuities ------------------------------------------------------------------


@dataclass(frozen=True)
class Jump:
    """A discontinuity inside a clip, found by :func:`interior_jumps`.

    frame: the jump is the change from frame ``frame`` to ``frame + 1``.
    joint: the joint's name.
    degrees: that change (the rotation angle between the two frames).
    typical: degrees, the joint's 95th-percentile per-frame change over the clip.
    excess: degrees, how far the change's rotation vector is from the mean of its two
        neighbours' (half the second difference of the per-frame change).
    score: ``excess`` over the joint's robust spread of it (see :func:`interior_jumps`).
    """

    frame: int
    joint: str
    degrees: float
    typical: float
    excess: float
    score: float


def _jump_scores(clip: Clip, loop: bool, floor: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame changes (S, J) in degrees, their excess over the neighbours' mean (S, J)
    in degrees and its score (S, J), for the steps that have two neighbours (all T - 2
    played steps of a loop, the wrap's neighbours included; steps 1 .. T-3 otherwise,
    rows 0 and -1 then being 0)."""
    r = clip.rotations
    steps = _steps(r[:-1] if loop else r)                       # a loop plays 0 .. T-2, then 0
    if loop:
        wrap = _log(quat.multiply(quat.conjugate(r[-2]), r[0]))[None]
        steps = np.concatenate([steps, wrap])                      # (T-1, J, 3), cyclic
        around = np.concatenate([steps[-1:], steps, steps[:1]])
        excess = np.linalg.norm(steps - 0.5 * (around[:-2] + around[2:]), axis=-1)
    else:
        excess = np.zeros(steps.shape[:2])
        excess[1:-1] = np.linalg.norm(steps[1:-1] - 0.5 * (steps[:-2] + steps[2:]), axis=-1)
    mag = np.degrees(np.linalg.norm(steps, axis=-1))
    excess = np.degrees(excess)
    spread = np.maximum(np.median(excess if loop else excess[1:-1], axis=0), floor)
    return mag, excess, excess / spread


def interior_jumps(clip: Clip, factor: float = 8.0, loop: bool = True, floor: float = 0.25) -> list[Jump]:
    """Discontinuities inside a clip: frame steps where a joint's rotation jumps rather
    than moves fast (a mocap cycle stitched from two halves, a bad splice).

    A joint's per-frame change (rotation vector from frame t to t + 1, its local frame)
    is a jump when (1) it differs from the mean of its two neighbouring changes (the
    second difference of the change, i.e. the joint's jerk) by more than ``factor`` times
    the joint's robust spread of that difference (its median over the clip, floored at
    ``floor`` degrees), (2) it is larger than both neighbouring changes and (3) larger
    than the joint's 95th-percentile change over the clip. Fast smooth motion has a
    small second difference, a velocity kink (a foot strike) is not larger than both
    sides, and a sharp but small peak of a joint's speed is not among its largest
    changes; a pose step is all three. On the DeepMimic cycles the stitch scores 10 to
    106, a foot strike about 5, and the retargeted walk's sharpest knee motion 8.3 (a
    borderline false positive: its change is 1.1 times its 95th percentile). A jump
    against the joint's motion, which makes its change smaller, is not reported.

    loop: the clip is a loop (its last frame stands for the first): the steps next to
        the wrap take the wrap as their neighbour; the wrap itself is not reported (see
        :func:`loop_seam_report`). Otherwise the first and last steps are not judged.
    Returns the jumps, largest score first. Needs at least 4 frames.
    """
    t = clip.frame_count
    if t < 4:
        raise ClipError(f"interior_jumps: needs at least 4 frames, got {t}")
    if not (np.isfinite(factor) and factor > 0):
        raise ClipError(f"factor: must be a positive number, got {factor!r}")
    mag, excess, score = _jump_scores(clip, loop, floor)
    around = np.pad(mag, ((1, 1), (0, 0)), mode="wrap" if loop else "edge")
    p95 = np.percentile(mag, 95, axis=0)
    hit = (score > factor) & (mag > around[:-2]) & (mag > around[2:]) & (mag > p95)
    if loop:
        hit[-1] = False                                             # the wrap
    names = clip.skeleton.names
    found = [Jump(int(s), names[j], float(mag[s, j]), float(p95[j]), float(excess[s, j]), float(score[s, j]))
             for s, j in np.argwhere(hit)]
    return sorted(found, key=lambda jump: -jump.score)


def _close_jump(clip: Clip, frame: int, joints: np.ndarray, contacts, feet, before: float) -> Clip:
    """``clip`` (a straight loop) with the change of ``joints`` (K,) from ``frame`` to
    ``frame + 1`` made the mean of its two neighbouring changes, by loop closure with the
    jump at the wrap (see :func:`remove_jumps`): the share ``before`` of the excess bends
    the frames before the jump, the rest (the cycle played backwards) the frames after it."""
    n = clip.frame_count - 1
    out = clip
    passes = []
    if before > 0:
        passes.append(((frame + 1 + np.arange(n + 1)) % n, before))         # ends on the jump
    if before < 1:
        passes.append(((frame + n - np.arange(n + 1)) % n, 1.0))            # backwards: the rest
    for order, share in passes:                                  # one or two
        r = out.rotations[order]                                  # the jump is the last step
        steps = _steps(r)
        excess = steps[-1, joints] - 0.5 * (steps[-2, joints] + steps[0, joints])     # (K, 3)
        r[-1, joints] = quat.multiply(r[-2, joints], _exp(steps[-1, joints] - share * excess))
        rc = Clip(out.skeleton, out.fps, r, out.root_translation[order], name=out.name)
        cs = None if contacts is None else contacts[order]
        fixed = make_loop(rc, contacts=cs, feet=feet if cs is not None else None)
        back = np.argsort(order[:-1])                             # rotated index of each old frame
        out = out.replace(rotations=np.concatenate([fixed.rotations[back], fixed.rotations[back[:1]]]))
    return out


def _root_step_excess(root: np.ndarray) -> np.ndarray:
    """(n,) metres: how far each step of a straight loop's root (n + 1, 3) is from the
    mean of its two neighbouring steps (cyclic: the last step is followed by the first)."""
    d = np.diff(root, axis=0)
    return np.linalg.norm(d - 0.5 * (np.roll(d, 1, axis=0) + np.roll(d, -1, axis=0)), axis=-1)


def _smooth_root_step(root: np.ndarray, frame: int) -> np.ndarray:
    """(n + 1, 3) a straight loop's root positions with the step from ``frame`` to
    ``frame + 1`` made the mean of its neighbours', the excess spread evenly over all
    steps: the total travel (the stride) and the seam are unchanged."""
    d = np.diff(root, axis=0)
    n = len(d)
    excess = d[frame] - 0.5 * (d[frame - 1] + d[(frame + 1) % n])                 # (3,)
    d = d + excess / n
    d[frame] -= excess
    return np.concatenate([root[:1], root[0] + np.cumsum(d, axis=0)])


def remove_jumps(clip: Clip, factor: float = 8.0, contacts=None, feet=None, passes: int = 3,
                 before: float = 0.5, root_floor: float = 1e-3, name: str | None = None) -> Clip:
    """A straight loop (last frame = first, the root one stride on) with the jumps of
    :func:`interior_jumps` (``factor`` as there) taken out by contact-aware loop closure.

    A jump's excess is its change less the mean of its two neighbouring changes. For
    each frame with jumps (largest score first) the cycle is rotated to start just after
    the jump, so the jump sits at the wrap; the jumping joints' pose at the end is turned
    back by the share ``before`` of the excess, and :func:`make_loop` spreads that over
    the cycle (``contacts``, (T, 2) bool, left/right, ``True`` for the clip's own, and
    ``feet``: where no foot that the joint moves is planted). The rest of the excess is
    taken out the same way with the cycle played backwards, so it bends the frames after
    the jump. Then the cycle is rotated back. ``before`` = 1 keeps the pose of the frame
    after the jump and bends the frames before it, 0 the other way round; the default
    0.5 splits the jump evenly between the two sides (neither is taken to be right, and
    each frame moves by at most about half the excess). Without contacts each pass's
    change grows linearly over the cycle.

    Where the root's position jumps (a step, the wrap's included, differs from the mean
    of its two neighbours by more than ``factor`` times the median of that difference,
    floored at ``root_floor`` metres), the step is made the mean and the difference
    spread evenly over the cycle's steps, so the stride is kept. Other joints, the
    cadence and the loop's pose at the seam are unchanged, the root's facing only by the
    constant turn of make_loop's ``keep_facing``. Each pass closes every frame found,
    then re-detects, up to ``passes`` passes. An excess of ``d`` degrees in a cycle of
    ``n`` frame intervals changes a free joint's other per-frame changes by up to
    ``d / n`` (the planted-foot ramp bunches it where the foot is free, at up to the
    joint's median change per frame).

    For a turning loop, remove jumps before bending it (as :mod:`motions.defaults` does).
    Contacts of the clip (when present) are kept as they are.
    """
    if contacts is True:
        contacts = clip.contacts
    if contacts is not None:
        contacts = as_array(ClipError, "contacts", contacts, bool, (clip.frame_count, 2))
        if feet is None or len(feet) != 2:
            raise ClipError("feet: contacts need the (left, right) foot joints")
        try:
            feet = [int(f) if isinstance(f, (int, np.integer)) else clip.skeleton.index[f] for f in feet]
        except KeyError as exc:
            raise ClipError(f"feet: no joint {exc} in the skeleton") from None
    if not 0 <= before <= 1:
        raise ClipError(f"before: must be a fraction within [0, 1], got {before!r}")
    idx = clip.skeleton.index
    out = clip
    for _ in range(passes):                                     # a few passes
        found = interior_jumps(out, factor)
        excess = _root_step_excess(out.root_translation)
        steps = np.flatnonzero(excess > factor * max(float(np.median(excess)), root_floor))
        if not found and not len(steps):
            break
        for frame in dict.fromkeys(j.frame for j in found):    # the jump frames, largest score first
            joints = np.array(sorted({idx[j.joint] for j in found if j.frame == frame}))
            out = _close_jump(out, frame, joints, contacts, feet, before)
        for frame in steps[np.argsort(-excess[steps])]:          # the root's position steps
            out = out.replace(root_translation=_smooth_root_step(out.root_translation, int(frame)))
    return Clip(clip.skeleton, clip.fps, out.rotations, out.root_translation, name=name or clip.name,
                contacts=clip.contacts)


# -- mirroring -------------------------------------------------------------------------------

_SIDE_SWAPS = tuple((re.compile(p), r) for p, r in (
    # (pattern, replacement) turning one side's name into the other's, most specific first
    (r"^left", "right"), (r"^right", "left"), (r"^Left", "Right"), (r"^Right", "Left"),
    (r"^LEFT", "RIGHT"), (r"^RIGHT", "LEFT"),
    (r"Left", "Right"), (r"Right", "Left"), (r"left", "right"), (r"right", "left"),
    (r"([._\-])L$", r"\1R"), (r"([._\-])R$", r"\1L"), (r"([._\-])l$", r"\1r"), (r"([._\-])r$", r"\1l"),
    (r"^L(?=[A-Z_.\-])", "R"), (r"^R(?=[A-Z_.\-])", "L"),
    (r"^l(?=[a-z])", "r"), (r"^r(?=[a-z])", "l"),
    (r"([._\-])l(?=[._\-])", r"\1r"), (r"([._\-])r(?=[._\-])", r"\1l"),
))


def _other_side(name: str, names: set[str]) -> str | None:
    for pattern, repl in _SIDE_SWAPS:
        other, hits = pattern.subn(repl, name, count=1)
        if hits and other != name and other in names:
            return other
    return None


def mirror_pairs(names) -> dict[str, str]:
    """Left/right joint pairs found by name: ``left*``/``right*`` (VRM, canonical),
    ``Left*``/``Right*`` anywhere in the name (Mixamo, CMU), ``*_L``/``*.R`` suffixes,
    ``L*``/``R*`` prefixes (``LHipJoint``), and CMU ASF's ``lfemur``/``rfemur``. A name is
    paired only when its partner exists. Returns a symmetric dict (both directions)."""
    pool = set(names)
    pairs: dict[str, str] = {}
    for n in names:
        if n in pairs:
            continue
        other = _other_side(n, pool)
        if other is not None and other not in pairs:
            pairs[n] = other
            pairs[other] = n
    return pairs


def mirror(clip: Clip, pairs: dict[str, str] | None = None, name: str | None = None) -> Clip:
    """The clip mirrored across the character's sagittal (YZ) plane: x -> -x.

    pairs: joint name -> its mirror twin (symmetric; names absent map to themselves);
        default :func:`mirror_pairs` of the skeleton's names.

    The twins' tracks are swapped and reflected. A reflected rotation is
    ``(x, -y, -z, w)``; where the rest frames of twins are not themselves mirror images
    (non-identity rest rotations) the rest rotations are folded in as pre- and
    post-rotations, so for any skeleton whose rest joint positions are mirror-symmetric,
    FK of the mirrored clip puts every joint at the reflection of its twin's position.
    Contacts swap columns.
    """
    sk = clip.skeleton
    if pairs is None:
        pairs = mirror_pairs(sk.names)
    idx = sk.index
    twin = np.arange(sk.joint_count)
    for a, b in pairs.items():
        if a not in idx or b not in idx:
            missing = a if a not in idx else b
            raise ClipError(f"pairs: joint {missing!r} is not in the skeleton ({sk.joint_count} joints)")
        if pairs.get(b, a) != a:
            raise ClipError(f"pairs: {a!r} -> {b!r} but {b!r} -> {pairs[b]!r}; pairs must be symmetric")
        twin[idx[a]] = idx[b]
        twin[idx[b]] = idx[a]
    if twin[0] != 0:
        raise ClipError(f"pairs: the root joint {sk.names[0]!r} must be its own mirror, "
                        f"not {sk.names[twin[0]]!r}")
    par = sk.parents
    for j in range(sk.joint_count):
        pj, pt = par[j], par[twin[j]]
        if (pj < 0) != (pt < 0) or (pj >= 0 and twin[pj] != pt):
            raise ClipError(f"pairs: joint {sk.names[j]!r} and its twin {sk.names[twin[j]]!r} have "
                            f"parents that are not twins; the hierarchy must be left/right symmetric")
    flip = np.array([1.0, -1.0, -1.0, 1.0])
    rest_g, _ = global_pose(sk, sk.rest_rotation, sk.rest_translation[0])
    ident = np.tile(quat.IDENTITY, (sk.joint_count, 1))
    rest_gp = np.where((par >= 0)[:, None], rest_g[np.maximum(par, 0)], ident)
    rest_gp_twin = rest_gp[twin]
    pre = quat.multiply(quat.conjugate(rest_gp), rest_gp_twin * flip)
    post = quat.multiply(quat.conjugate(rest_g[twin] * flip), rest_g)
    rot = quat.multiply(pre, quat.multiply(clip.rotations[:, twin] * flip, post))
    root = clip.root_translation * [-1.0, 1.0, 1.0]
    contacts = None if clip.contacts is None else clip.contacts[:, ::-1]
    return Clip(sk, clip.fps, rot, root, name=name or f"{clip.name}-mirrored", contacts=contacts)


# -- the crowd sampler -----------------------------------------------------------------------


class ClipBank:
    """Clips of one skeleton stacked into flat float32 arrays, sampled for a crowd.

    The runtime's per-frame call: each of N characters plays K layers (a clip index, a
    time, a weight each); :meth:`sample` returns the blended local rotations (N, J, 4)
    and root translations (N, 3), float32, ready for :class:`~motions.kinematics.FastFK`.
    Interpolation between frames is nlerp (not slerp: within 1e-4 rad of slerp at
    30 fps, and cheap), blending as in :func:`blend`.

    backend: "auto" (numba when installed, else numpy), "numba" or "numpy".
    threads: numba threads (None: one for small crowds, see
        :data:`motions.kinematics.PARALLEL_MIN_CHARACTERS`).
    """

    def __init__(self, clips, backend: str = "auto", threads: int | None = None):
        clips = list(clips)
        if not clips:
            raise ClipError("clips: a ClipBank needs at least one clip, got 0")
        sk = clips[0].skeleton
        for i, c in enumerate(clips):
            if not isinstance(c, Clip):
                raise ClipError(f"clips[{i}]: expected a Clip, got {type(c).__name__}")
            diff = sk.topology_difference(c.skeleton) if c.skeleton is not sk else None
            if diff is not None:
                raise ClipError(f"clips[{i}] {c.name!r}: skeleton differs from clips[0]'s: {diff}")
        self.skeleton: Skeleton = sk
        self.backend = _resolve_backend(backend)
        self.threads = threads
        self.names = tuple(c.name for c in clips)
        self.count = np.array([c.frame_count for c in clips], dtype=np.int64)
        self.start = np.concatenate([[0], np.cumsum(self.count)[:-1]]).astype(np.int64)
        self.fps = np.array([c.fps for c in clips], dtype=np.float64)
        self.duration = (self.count - 1) / self.fps
        self.frames = np.ascontiguousarray(np.concatenate([c.rotations for c in clips]), dtype=np.float32)
        self.roots = np.ascontiguousarray(np.concatenate([c.root_translation for c in clips]),
                                          dtype=np.float32)
        self._soa: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.names)

    def _inputs(self, clip_index, times, weights):
        clip_index = np.asarray(clip_index)
        times = np.asarray(times, dtype=np.float64)
        if clip_index.ndim == 1:
            clip_index = clip_index[:, None]
        if times.ndim == 1:
            times = times[:, None]
        if clip_index.ndim != 2 or times.shape != clip_index.shape:
            raise ClipError(f"clip_index and times: expected equal shapes (N, K), got "
                            f"{clip_index.shape} and {times.shape}")
        if not np.issubdtype(clip_index.dtype, np.integer):
            raise ClipError(f"clip_index: expected integers, got dtype {clip_index.dtype}")
        clip_index = clip_index.astype(np.int64)
        bad = (clip_index < 0) | (clip_index >= len(self))
        if np.any(bad):
            i = tuple(int(v) for v in np.argwhere(bad)[0])
            raise ClipError(f"clip_index: {int(clip_index[i])} at index {i} is out of range "
                            f"(the bank holds {len(self)} clips)")
        if not np.all(np.isfinite(times)):
            raise ClipError("times: contain NaN or infinity")
        n, k = clip_index.shape
        if weights is None:
            weights = np.full((n, k), 1.0 / k)
        w = np.asarray(weights, dtype=np.float64)
        if w.ndim == 1 and k == 1:
            w = w[:, None]
        if w.shape != (n, k):
            raise ClipError(f"weights: expected shape ({n}, {k}), got {w.shape}")
        w = np.ascontiguousarray(_normalised_weights(w.T, k, n).T)
        return np.ascontiguousarray(clip_index), np.ascontiguousarray(times), w

    def sample(self, clip_index, times, weights=None, loop: bool = True,
               out: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Blended poses for N characters.

        clip_index: (N, K) or (N,) ints into the bank; times: same shape, seconds
            (wrapped when ``loop``, else clamped to each clip's duration);
        weights: (N, K), default equal; normalised per character.
        out: optional (rotations (N, J, 4), roots (N, 3)) float32 arrays to fill.
        Returns rotations (N, J, 4) and roots (N, 3), float32.
        """
        clip_index, times, w = self._inputs(clip_index, times, weights)
        n = clip_index.shape[0]
        j = self.skeleton.joint_count
        if out is None:
            out = (np.empty((n, j, 4), np.float32), np.empty((n, 3), np.float32))
        rot_out, root_out = out
        if rot_out.shape != (n, j, 4) or root_out.shape != (n, 3) or rot_out.dtype != np.float32 \
                or root_out.dtype != np.float32:
            raise ClipError(f"out: expected float32 arrays of shapes {(n, j, 4)} and {(n, 3)}, got "
                            f"{rot_out.dtype} {rot_out.shape} and {root_out.dtype} {root_out.shape}")
        if self.backend == "numba":
            run_kernel(numba_kernels().sample_blend, n, self.threads, self.frames, self.roots, self.start,
                       self.count, self.fps, clip_index, times, w, bool(loop), rot_out, root_out)
        else:
            rot, root = self._sample_numpy(clip_index, times, w, loop)
            rot_out[...] = rot
            root_out[...] = root
        return rot_out, root_out

    def _sample_numpy(self, clip_index, times, w, loop):
        # component-major float32 (4, F, J): every step below is elementwise on
        # contiguous arrays (no reductions over a length-4 axis, which numpy does slowly)
        if self._soa is None:
            self._soa = np.ascontiguousarray(self.frames.transpose(2, 0, 1))
        n, k = clip_index.shape
        last = self.count[clip_index] - 1                                    # (N, K)
        f = times * self.fps[clip_index]
        safe_last = np.maximum(last, 1)
        if loop:
            f = f - np.floor(f / safe_last) * safe_last
            f = np.where(f >= safe_last, 0.0, f)
        else:
            f = np.clip(f, 0.0, safe_last)
        i = np.minimum(np.floor(f).astype(np.int64), safe_last - 1)
        single = last == 0
        a = np.where(single, 0.0, f - i)
        i = np.where(single, 0, i)
        i0 = self.start[clip_index] + i
        i1 = i0 + (~single)
        q0 = self._soa[:, i0]                                                # (4, N, K, J)
        q1 = self._soa[:, i1]
        d = q0[0] * q1[0] + q0[1] * q1[1] + q0[2] * q1[2] + q0[3] * q1[3]
        a32 = a.astype(np.float32)[:, :, None]
        b = np.where(d < 0, -a32, a32)
        q = q0 * (1.0 - a32) + q1 * b
        q *= 1.0 / np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        # blend (as blend(): align to the heaviest layer, weighted sum, renormalise)
        kref = np.argmax(w, axis=1)
        ref = q[:, np.arange(n), kref]                                       # (4, N, J)
        dots = (q[0] * ref[0][:, None] + q[1] * ref[1][:, None] + q[2] * ref[2][:, None]
                + q[3] * ref[3][:, None])
        wk = w.astype(np.float32)[:, :, None]
        signed_w = np.where(dots < 0, -wk, wk)                               # (N, K, J)
        out = np.sum(q * signed_w, axis=2)                                   # (4, N, J)
        out *= 1.0 / np.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2] + out[3] * out[3])
        a2 = a[..., None]
        r = self.roots[i0].astype(np.float64) * (1.0 - a2) + self.roots[i1].astype(np.float64) * a2
        root = np.sum(r * w[..., None], axis=1)
        return out.transpose(1, 2, 0), root
