"""Preparing a clip as it is imported: trim, mirror, loop, in place.

These are the edits an animator makes when a motion-capture take goes into a game or a
crowd: Mixamo's trim and "In Place", Unity's "Loop Time" / "Loop Pose" and "Bake Into
Pose" for the root's position. :func:`edit_clip` applies a :class:`ClipEdit` in a fixed
order, whatever order the options were given in:

1. trim: keep the frames from ``start`` to ``end`` seconds (either may be open);
2. mirror: left and right swapped (:func:`motions.ops.mirror`);
3. loop: a seamless loop (:func:`motions.ops.make_loop`): the cut is moved by up to
   ``loop_search`` of the frames to where the motion best matches itself, and the
   residual is spread where no planted foot moves (plants as the retargeting finds
   them, :mod:`motions.contacts`), so the feet stay planted; a clip whose root turns by
   more than :data:`TURN_KEPT_DEG` keeps its turn (each cycle carries on from the last);
4. in place: the root's ground travel removed (its height and every rotation kept),
   for engines that move the character themselves.

The algorithms are the package's own; this module only composes them and reports what
each step did (:class:`EditReport`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .clip import Clip, ClipError

__all__ = ["ClipEdit", "EditReport", "TURN_KEPT_DEG", "edit_clip", "parse_trim"]

#: A looped clip whose root turns by more than this (degrees, first to last frame) is a
#: turning loop: its turn is kept rather than closed.
TURN_KEPT_DEG = 30.0


@dataclass(frozen=True)
class ClipEdit:
    """What :func:`edit_clip` does (module docstring for the order).

    trim: (start, end) seconds from the clip's first frame, either None for open; None
        keeps every frame.
    mirror: swap left and right.
    loop: make a seamless loop.
    loop_search: the largest fraction of the (trimmed) clip the loop's cut may drop,
        from both ends together, to find frames that match (0: loop exactly the frames
        given); below 0.5.
    in_place: remove the root's ground travel.
    name: the edited clip's name (None keeps the clip's).
    """

    trim: tuple[float | None, float | None] | None = None
    mirror: bool = False
    loop: bool = False
    loop_search: float = 0.3
    in_place: bool = False
    name: str | None = None

    def __post_init__(self):
        if self.trim is not None:
            if len(self.trim) != 2:
                raise ClipError(f"trim: expected (start, end) seconds, got {self.trim!r}")
            for t in self.trim:
                if t is not None and not (isinstance(t, (int, float)) and math.isfinite(t) and t >= 0):
                    raise ClipError(f"trim: times must be seconds >= 0, got {self.trim!r}")
            start, end = self.trim
            if start is not None and end is not None and end <= start:
                raise ClipError(f"trim: the end ({end:g} s) must come after the start ({start:g} s)")
        if not (isinstance(self.loop_search, (int, float)) and 0 <= self.loop_search < 0.5):
            raise ClipError(f"loop_search: a fraction within [0, 0.5), got {self.loop_search!r}")

    @property
    def changes_anything(self) -> bool:
        return self.trim is not None or self.mirror or self.loop or self.in_place


@dataclass(frozen=True)
class EditReport:
    """What :func:`edit_clip` did.

    frames_in, frames_out: frame counts before and after.
    start_s, end_s: the span of the original clip that was kept (seconds from its first
        frame; after the loop's cut).
    mirrored: whether left and right were swapped.
    seam_before_deg, seam_after_deg: when looped, the largest joint rotation between the
        last frame and the first before and after (0 in a seamless loop); else None.
    turn_kept_deg: when looped, the root's turn kept as a turning loop (0 when closed).
    feet_planted: when looped, whether the loop kept the planted feet still (False when
        the skeleton's feet could not be found: the residual was then spread evenly).
    travel_removed_m: when put in place, the ground distance the root had travelled.
    """

    frames_in: int
    frames_out: int
    start_s: float
    end_s: float
    mirrored: bool = False
    seam_before_deg: float | None = None
    seam_after_deg: float | None = None
    turn_kept_deg: float | None = None
    feet_planted: bool | None = None
    travel_removed_m: float | None = None

    def summary(self) -> str:
        """One line in words."""
        parts = [f"{self.frames_out} frames ({self.start_s:.3f}-{self.end_s:.3f} s of the original)"]
        if self.mirrored:
            parts.append("mirrored")
        if self.seam_after_deg is not None:
            loop = f"looped: seam {self.seam_before_deg:.1f} -> {self.seam_after_deg:.2f} degrees"
            if self.turn_kept_deg:
                loop += f", turning {self.turn_kept_deg:.0f} degrees a cycle"
            if not self.feet_planted:
                loop += " (feet not found: residual spread evenly)"
            parts.append(loop)
        if self.travel_removed_m is not None:
            parts.append(f"in place ({self.travel_removed_m:.2f} m of travel removed)")
        return ", ".join(parts)

    def to_json(self) -> dict:
        return dict(self.__dict__)


def parse_trim(text: str) -> tuple[float | None, float | None]:
    """``"1.5:4"`` -> (1.5, 4.0); ``":4"`` and ``"1.5:"`` leave a side open."""
    if not isinstance(text, str) or text.count(":") != 1:
        raise ClipError(f"trim {text!r}: expected START:END in seconds, e.g. 1.5:4 (either may be empty)")

    def seconds(part: str) -> float | None:
        part = part.strip()
        if not part:
            return None
        try:
            value = float(part)
        except ValueError:
            raise ClipError(f"trim {text!r}: {part!r} is not a number of seconds") from None
        return value

    start, end = (seconds(p) for p in text.split(":"))
    return ClipEdit(trim=(start, end)).trim  # validated there


def _trim(clip: Clip, trim) -> tuple[Clip, int]:
    """The trimmed clip and its first frame's index in ``clip``."""
    start, end = trim
    t, fps = clip.frame_count, clip.fps
    last = (t - 1) / fps
    if start is not None and start > last + 0.5 / fps:
        raise ClipError(f"trim: the start ({start:g} s) is beyond the clip's last frame at {last:.3f} s")
    if end is not None and end > last + 0.5 / fps:
        raise ClipError(f"trim: the end ({end:g} s) is beyond the clip's last frame at {last:.3f} s "
                        f"(leave it empty to keep the rest)")
    s = 0 if start is None else int(round(start * fps))
    e = t - 1 if end is None else int(round(end * fps))
    if e - s < 1:
        raise ClipError(f"trim: {start}-{end} s keeps fewer than 2 frames at {fps:g} fps")
    return clip.slice(s, e + 1), s


def _feet(clip: Clip) -> tuple[str, str] | None:
    from .mapping import MappingError, humanoid_map

    try:
        bones = humanoid_map(clip.skeleton)
    except MappingError:
        return None
    if "leftFoot" not in bones or "rightFoot" not in bones:
        return None
    return bones["leftFoot"], bones["rightFoot"]


def _turn_deg(clip: Clip) -> float:
    from .ops import heading

    h = np.unwrap(heading(clip.rotations[:, 0], clip.skeleton.rest_rotation[0]))
    return float(np.degrees(h[-1] - h[0]))


def _loop(clip: Clip, search: float) -> tuple[Clip, dict, int]:
    """The looped clip, the report's loop fields, and how many frames the cut dropped
    at the start."""
    from .contacts import detect_contacts
    from .ops import loop_cut, loop_seam_report, make_loop
    from .retarget import RetargetSettings

    if clip.frame_count < 4:
        raise ClipError(f"loop: a loop needs at least 4 frames, the clip has {clip.frame_count}")
    turn = _turn_deg(clip)
    keep_turn = abs(turn) > TURN_KEPT_DEG
    before = float(loop_seam_report(clip, keep_turn=keep_turn).pop.max())
    feet = _feet(clip)
    start, _end = loop_cut(clip, search, keep_turn=keep_turn)
    if feet is not None:
        plants = detect_contacts(clip, *feet, settings=RetargetSettings().contacts)
        out = make_loop(clip, max_trim=search, contacts=plants, feet=feet, keep_turn=keep_turn)
    else:
        out = make_loop(clip, max_trim=search, keep_turn=keep_turn)
    after = float(loop_seam_report(out, keep_turn=keep_turn).pop.max())
    fields = {"seam_before_deg": before, "seam_after_deg": after,
              "turn_kept_deg": _turn_deg(out) if keep_turn else 0.0, "feet_planted": feet is not None}
    return out, fields, start


def _in_place(clip: Clip) -> tuple[Clip, float]:
    root = np.array(clip.root_translation)
    travel = float(np.linalg.norm(root[-1, [0, 2]] - root[0, [0, 2]]))
    root[:, [0, 2]] = root[0, [0, 2]]
    return clip.replace(root_translation=root), travel


def edit_clip(clip: Clip, edit: ClipEdit) -> tuple[Clip, EditReport]:
    """``clip`` trimmed, mirrored, looped and put in place as ``edit`` says, in that
    order, and what was done. ClipError (naming the problem) when the edit does not fit
    the clip: a trim beyond its end, too few frames to loop."""
    if not isinstance(edit, ClipEdit):
        raise ClipError(f"edit: expected a ClipEdit, got {type(edit).__name__}")
    frames_in, fps = clip.frame_count, clip.fps
    first = 0
    out = clip
    if edit.trim is not None:
        out, first = _trim(out, edit.trim)
    if edit.mirror:
        out = out.mirror()
    fields: dict = {}
    if edit.loop:
        out, fields, dropped = _loop(out, edit.loop_search)
        first += dropped
    if edit.in_place:
        out, fields["travel_removed_m"] = _in_place(out)
    if edit.name is not None:
        out = out.replace(name=edit.name)
    report = EditReport(frames_in=frames_in, frames_out=out.frame_count, start_s=first / fps,
                        end_s=(first + out.frame_count - 1) / fps, mirrored=edit.mirror, **fields)
    return out, report
