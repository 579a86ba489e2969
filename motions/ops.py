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
