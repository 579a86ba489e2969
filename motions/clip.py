"""``Clip``: a uniformly sampled animation of one skeleton, immutable."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from . import quat
from ._validate import as_array, frozen, unit_quaternions
from .skeleton import Skeleton


class ClipError(ValueError):
    """A clip's arrays are inconsistent with each other or with its skeleton."""


@dataclass(frozen=True, eq=False)
class Clip:
    """Local joint rotations and the root's translation, sampled at ``fps``.

    skeleton: the skeleton the clip animates.
    fps: frames per second (> 0).
    rotations: (T, J, 4) local rotations (x, y, z, w), T >= 1.
    root_translation: (T, 3) metres, joint 0's local translation per frame.
    name: the clip's name.
    contacts: optional (T, 2) bool foot-contact flags (left, right).
    """

    skeleton: Skeleton
    fps: float
    rotations: np.ndarray
    root_translation: np.ndarray
    name: str = "clip"
    contacts: np.ndarray | None = None

    def __post_init__(self):
        if not isinstance(self.skeleton, Skeleton):
            raise ClipError(f"skeleton: expected a motions.Skeleton, got {type(self.skeleton).__name__}")
        try:
            fps = float(self.fps)
        except (TypeError, ValueError):
            raise ClipError(f"fps: expected a number, got {self.fps!r}") from None
        if not np.isfinite(fps) or fps <= 0:
            raise ClipError(f"fps: must be a positive number, got {fps!r}")
        j = self.skeleton.joint_count
        rot = as_array(ClipError, "rotations", self.rotations, np.float64, (None, j, 4))
        if rot.shape[0] == 0:
            raise ClipError("rotations: a clip needs at least one frame, got 0")
        t = rot.shape[0]
        rot = unit_quaternions(ClipError, "rotations", rot)
        root = as_array(ClipError, "root_translation", self.root_translation, np.float64, (t, 3))
        if not isinstance(self.name, str):
            raise ClipError(f"name: expected a string, got {type(self.name).__name__}")
        contacts = self.contacts
        if contacts is not None:
            contacts = frozen(as_array(ClipError, "contacts", contacts, bool, (t, 2)))
        object.__setattr__(self, "fps", fps)
        object.__setattr__(self, "rotations", frozen(rot))
        object.__setattr__(self, "root_translation", frozen(root))
        object.__setattr__(self, "contacts", contacts)

    def __repr__(self) -> str:
        return (f"Clip({self.name!r}, {self.frame_count} frames at {self.fps:g} fps, "
                f"{self.skeleton.joint_count} joints)")

    @property
    def frame_count(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return (self.frame_count - 1) / self.fps

    @cached_property
    def times(self) -> np.ndarray:
        """(T,) seconds of each frame, read-only."""
        return frozen(np.arange(self.frame_count) / self.fps)

    def sample(self, times, loop: bool = False, interpolation: str = "slerp"
               ) -> tuple[np.ndarray, np.ndarray]:
        """Pose at arbitrary times, for many characters at once.

        times: (N,) seconds; outside ``[0, duration]`` they clamp, or wrap when
            ``loop`` (a looping clip's last frame is taken to equal its first).
        interpolation: "slerp" (exact arc, the default) or "nlerp" (normalised linear
            interpolation on the short arc, as the runtime's ClipBank does).
        Returns rotations (N, J, 4) (interpolated between neighbouring frames) and root
        translations (N, 3) (linear). Each character's result depends only on its own
        time: sampling N characters at once equals sampling them one by one, exactly.
        """
        if interpolation not in ("slerp", "nlerp"):
            raise ClipError(f"interpolation: expected 'slerp' or 'nlerp', got {interpolation!r}")
        times = np.atleast_1d(np.asarray(times, dtype=np.float64))
        if times.ndim != 1:
            raise ClipError(f"times: expected shape (N,), got {times.shape}")
        if not np.all(np.isfinite(times)):
            raise ClipError("times: contains NaN or infinity")
        last = self.frame_count - 1
        if last == 0:
            n = len(times)
            return (np.broadcast_to(self.rotations[0], (n,) + self.rotations.shape[1:]).copy(),
                    np.broadcast_to(self.root_translation[0], (n, 3)).copy())
        f = times * self.fps
        f = np.mod(f, last) if loop else np.clip(f, 0.0, last)
        i0 = np.minimum(np.floor(f).astype(np.int64), last - 1)
        a = f - i0
        if interpolation == "slerp":
            rot = quat.slerp(self.rotations[i0], self.rotations[i0 + 1], a[:, None])
        else:
            q0, q1 = self.rotations[i0], self.rotations[i0 + 1]
            q1 = np.where(np.sum(q0 * q1, axis=-1, keepdims=True) < 0, -q1, q1)
            rot = q0 * (1.0 - a)[:, None, None] + q1 * a[:, None, None]
            rot /= np.linalg.norm(rot, axis=-1, keepdims=True)
        root = (self.root_translation[i0] * (1.0 - a)[:, None]
                + self.root_translation[i0 + 1] * a[:, None])
        return rot, root

    # -- derived clips (implemented in motions.ops) ---------------------------------------

    def replace(self, **changes) -> Clip:
        """A copy with some fields replaced (validated like a new clip)."""
        fields = dict(skeleton=self.skeleton, fps=self.fps, rotations=self.rotations,
                      root_translation=self.root_translation, name=self.name, contacts=self.contacts)
        unknown = set(changes) - set(fields)
        if unknown:
            raise ClipError(f"replace: unknown field(s) {sorted(unknown)}; fields are {sorted(fields)}")
        fields.update(changes)
        return Clip(**fields)

    def slice(self, start: int = 0, stop: int | None = None) -> Clip:
        """Frames ``start:stop`` as a new clip (e.g. ``clip.slice(1)`` drops a T-pose frame 0)."""
        t = self.frame_count
        s = slice(start, stop).indices(t)
        if s[1] - s[0] <= 0:
            raise ClipError(f"slice: frames {start}:{stop} of a {t}-frame clip are empty")
        sl = slice(s[0], s[1])
        return self.replace(rotations=self.rotations[sl], root_translation=self.root_translation[sl],
                            contacts=None if self.contacts is None else self.contacts[sl])

    def resample(self, fps: float) -> Clip:
        """The clip at a new frame rate (see :func:`motions.ops.resample`)."""
        from .ops import resample

        return resample(self, fps)

    def mirror(self, pairs: dict[str, str] | None = None) -> Clip:
        """The clip mirrored left/right (see :func:`motions.ops.mirror`)."""
        from .ops import mirror

        return mirror(self, pairs)

    def split_root_motion(self, heading_smoothing: float = 0.0):
        """(in-place clip, RootMotion) (see :func:`motions.ops.split_root_motion`)."""
        from .ops import split_root_motion

        return split_root_motion(self, heading_smoothing)
