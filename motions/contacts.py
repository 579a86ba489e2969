"""Foot contacts: which foot is planted in which frame, from a clip's joint motion.

A foot is in contact when its foot (ankle) joint, or its toe joint, is both low (near
its own floor level, estimated from the clip) and slow. Entering contact needs both
tests under their thresholds; leaving needs one of them over the threshold times
``1 + hysteresis`` (a Schmitt trigger), so a foot resting at the edge of a threshold
does not flicker. Runs shorter than ``min_duration`` are then removed (gaps first, then
contacts). Everything is vectorised over frames.

Public pipelines use a displacement test alone (HumanML3D: about 0.9 m/s); the height
test and hysteresis follow MotionBuilder's stabiliser (REFERENCES.md, "IK and foot
plants").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .clip import Clip
from .kinematics import global_pose


class ContactError(ValueError):
    """Bad input to contact detection (unknown joint, bad threshold)."""


@dataclass(frozen=True)
class ContactSettings:
    """Thresholds of :func:`detect_contacts` (metres, seconds).

    height_threshold: a joint is low when within this of its floor level.
    speed_threshold: a joint is slow under this speed (m/s).
    hysteresis: leaving contact needs height or speed over (1 + hysteresis) x threshold.
    min_duration: contacts and gaps shorter than this (seconds) are removed.
    floor_percentile: a joint type's floor level is this percentile of its height
        over the clip (both feet together, so a one-legged hop still finds it).
    """

    height_threshold: float = 0.05
    speed_threshold: float = 0.5
    hysteresis: float = 0.5
    min_duration: float = 0.05
    floor_percentile: float = 5.0

    def __post_init__(self):
        for name in ("height_threshold", "speed_threshold", "min_duration", "hysteresis"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0 or (v == 0 and name in ("height_threshold", "speed_threshold")):
                raise ContactError(f"{name}: must be a positive number, got {v!r}")
        if not 0 <= self.floor_percentile <= 50:
            raise ContactError(f"floor_percentile: must be within [0, 50], got {self.floor_percentile!r}")


def _joint(clip: Clip, joint, what: str) -> int:
    sk = clip.skeleton
    if isinstance(joint, (int, np.integer)):
        if not 0 <= int(joint) < sk.joint_count:
            raise ContactError(f"{what}: joint index {int(joint)} out of range (0..{sk.joint_count - 1})")
        return int(joint)
    if joint not in sk.index:
        raise ContactError(f"{what}: no joint named {joint!r} in the skeleton ({sk.joint_count} joints)")
    return sk.index[joint]


def _runs(mask: np.ndarray):
    """Run-length encoding along axis 0 of a (T,) bool array: starts, lengths, values."""
    t = len(mask)
    change = np.flatnonzero(np.diff(mask.astype(np.int8))) + 1
    starts = np.concatenate([[0], change])
    lengths = np.diff(np.concatenate([starts, [t]]))
    return starts, lengths, mask[starts]


def _drop_short(mask: np.ndarray, value: bool, min_frames: int, interior_only: bool) -> np.ndarray:
    if min_frames <= 1 or len(mask) == 0:
        return mask
    starts, lengths, values = _runs(mask)
    short = (values == value) & (lengths < min_frames)
    if interior_only:  # a gap at either end of the clip is not a gap between contacts
        short[0] = False
        short[-1] = False
    out = mask.copy()
    for s, n in zip(starts[short], lengths[short]):  # loop over short runs only
        out[s:s + n] = not value
    return out


def schmitt(enter: np.ndarray, leave: np.ndarray) -> np.ndarray:
    """Hysteresis along axis 0: on from a frame where ``enter`` holds until one where
    ``leave`` holds (``leave`` wins where both hold). Vectorised: the state at t is on
    when the latest enter-frame up to t is later than the latest leave-frame."""
    t = enter.shape[0]
    idx = np.arange(t).reshape((t,) + (1,) * (enter.ndim - 1))
    last_enter = np.maximum.accumulate(np.where(enter & ~leave, idx, -1), axis=0)
    last_leave = np.maximum.accumulate(np.where(leave, idx, -1), axis=0)
    return last_enter > last_leave


def joint_heights_speeds(clip: Clip, joints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World positions (T, K, 3), heights (T, K) and speeds (T, K) m/s of joints
    (central differences in time)."""
    _, pos = global_pose(clip.skeleton, clip.rotations, clip.root_translation, joints=joints)
    p = pos[:, joints]
    if clip.frame_count > 1:
        speed = np.linalg.norm(np.gradient(p, axis=0), axis=-1) * clip.fps
    else:
        speed = np.zeros(p.shape[:2])
    return p, p[..., 1], speed


def detect_contacts(clip: Clip, left_foot, right_foot, toes=None, *, height_threshold: float | None = None,
                    speed_threshold: float | None = None, hysteresis: float | None = None,
                    min_duration: float | None = None, settings: ContactSettings | None = None
                    ) -> np.ndarray:
    """Per-frame foot contacts, (T, 2) bool: column 0 the left foot, 1 the right.

    left_foot, right_foot: the foot (ankle) joints, by name or index.
    toes: optional (left toe, right toe) joints; a foot is then in contact when its
        ankle or its toe is (heel strike to toe off).
    Thresholds default to :class:`ContactSettings`; keyword arguments override them.
    Heights are relative to each joint type's floor level estimated from the clip, so
    the result does not depend on where the floor is or how high the ankle sits.
    """
    base = settings or ContactSettings()
    s = ContactSettings(
        height_threshold=base.height_threshold if height_threshold is None else height_threshold,
        speed_threshold=base.speed_threshold if speed_threshold is None else speed_threshold,
        hysteresis=base.hysteresis if hysteresis is None else hysteresis,
        min_duration=base.min_duration if min_duration is None else min_duration,
        floor_percentile=base.floor_percentile)
    feet = [_joint(clip, left_foot, "left_foot"), _joint(clip, right_foot, "right_foot")]
    groups = [feet]
    if toes is not None:
        if len(toes) != 2:
            raise ContactError(f"toes: expected (left toe, right toe), got {len(toes)} joints")
        groups.append([_joint(clip, toes[0], "toes[0]"), _joint(clip, toes[1], "toes[1]")])
    joints = [j for g in groups for j in g]
    _, h, v = joint_heights_speeds(clip, joints)
    h = h.reshape(len(h), len(groups), 2)
    v = v.reshape(len(v), len(groups), 2)
    floor = np.percentile(h.transpose(1, 0, 2).reshape(len(groups), -1), s.floor_percentile, axis=1)
    rel = h - floor[None, :, None]
    k = 1.0 + s.hysteresis
    enter = ((rel < s.height_threshold) & (v < s.speed_threshold)).any(axis=1)        # (T, 2)
    leave = ((rel > s.height_threshold * k) | (v > s.speed_threshold * k)).all(axis=1)
    state = schmitt(enter, leave)
    min_frames = int(round(s.min_duration * clip.fps))
    for f in range(2):
        col = _drop_short(state[:, f], False, min_frames, interior_only=True)
        state[:, f] = _drop_short(col, True, min_frames, interior_only=False)
    return state


def contact_runs(contacts: np.ndarray) -> list[list[tuple[int, int]]]:
    """Per foot, the contact runs as (first frame, last frame + 1)."""
    contacts = np.asarray(contacts, dtype=bool)
    out = []
    for f in range(contacts.shape[1]):
        starts, lengths, values = _runs(contacts[:, f])
        out.append([(int(s), int(s + n)) for s, n, v in zip(starts, lengths, values) if v])
    return out


@dataclass(frozen=True)
class GaitStatistics:
    """Walking figures from foot contacts.

    cadence: steps per minute (heel strikes of both feet).
    stance_ratio: (2,) fraction of each foot's gait cycle spent in contact.
    cycle: (2,) mean gait-cycle (stride) duration in seconds, per foot.
    strides: (2,) number of complete cycles measured per foot.
    """

    cadence: float
    stance_ratio: np.ndarray
    cycle: np.ndarray
    strides: np.ndarray


def gait_statistics(contacts: np.ndarray, fps: float) -> GaitStatistics:
    """Cadence and stance ratio from (T, 2) contacts. A cycle runs from one heel strike
    (contact onset) of a foot to its next; only complete cycles count."""
    contacts = np.asarray(contacts, dtype=bool)
    runs = contact_runs(contacts)
    stance, cycle, strides, onsets_all = [], [], [], []
    for f in range(2):
        r = [(a, b) for a, b in runs[f] if a > 0]  # an onset at frame 0 is not a heel strike
        onsets = np.array([a for a, _ in r])
        onsets_all.extend(onsets.tolist())
        if len(r) < 2:
            stance.append(np.nan)
            cycle.append(np.nan)
            strides.append(0)
            continue
        cyc = np.diff(onsets)
        dur = np.array([b - a for a, b in r[:-1]])
        stance.append(float(np.sum(dur) / np.sum(cyc)))
        cycle.append(float(np.mean(cyc)) / fps)
        strides.append(len(cyc))
    onsets_all = np.sort(np.array(onsets_all))
    cadence = float("nan")
    if len(onsets_all) >= 2:
        cadence = 60.0 * (len(onsets_all) - 1) / ((onsets_all[-1] - onsets_all[0]) / fps)
    return GaitStatistics(cadence, np.array(stance), np.array(cycle), np.array(strides))
