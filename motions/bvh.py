"""BVH (Biovision hierarchy) motion capture: read and write.

Two levels:

- :func:`read_raw` / :func:`loads` give a :class:`BvhData`, the file as it is: every
  joint with its OFFSET, its CHANNELS in the file's order, its End Sites, and the
  motion as a (T, C) array of channel values in file units and degrees. Writing a
  ``BvhData`` back (:func:`write`, :func:`dumps`) reproduces every offset and channel
  value (to the printed precision, 1e-6 by default), so read -> write -> read is exact.
- :func:`read` gives a :class:`motions.Clip` in the project's conventions (metres via
  ``scale``, +Y up via ``up``, radians and unit quaternions), and :func:`write` also
  takes a ``Clip``.

Conventions and choices (see DESIGN.md):

- Rotation channels compose in the order listed, as intrinsic rotations: for
  ``CHANNELS 3 Zrotation Xrotation Yrotation`` the joint's local rotation is
  ``R = Rz(z) @ Rx(x) @ Ry(y)`` (column vectors), what every BVH reader does. Any
  order and any subset of the three axes is accepted, per joint.
- Position channels replace the OFFSET component on their axis (as Blender, Motion
  Builder and most readers do); the others keep the OFFSET.
- The Clip carries the first root's translation only. Position channels on other
  joints (some exporters give every joint six channels) stay in ``BvhData`` for the
  round trip; the Clip's skeleton uses their OFFSET.
- End Sites are not joints of the Skeleton: they stay in ``BvhData.joints[j].end_sites``
  (file units) as bone-tip information and are written back.
- ``up="z"`` converts a Z-up file to +Y up by a rotation of -90 degrees about X,
  ``(x, y, z) -> (x, z, -y)``: a Z-up character facing -Y (Blender's convention) then
  faces +Z. Offsets and root translation are rotated, local rotations conjugated, so
  the skeleton's rest pose (all channels zero) stands along +Y.
- The frame rate is the header's ``Frame Time`` (``fps=`` overrides it: CMU files
  converted by some tools carry a wrong one). A rate within 1e-4 of a whole number
  (``Frame Time: .0083333``) is read as that whole number.
- A ``Frames:`` count that disagrees with the data rows warns (:class:`BvhWarning`)
  and the data wins. A row with the wrong number of values, a value that is not a
  number, missing braces or keywords raise :class:`BvhError` naming the source, the
  line and the numbers.
"""

from __future__ import annotations

import io
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import quat
from .atomic import write_text
from .clip import Clip
from .skeleton import Skeleton

__all__ = ["BvhData", "BvhError", "BvhJoint", "BvhWarning", "dumps", "loads", "read", "read_raw",
           "write"]

_CHANNELS = {c.lower(): c for c in ("Xposition", "Yposition", "Zposition",
                                     "Xrotation", "Yrotation", "Zrotation")}
_AXIS = {"X": 0, "Y": 1, "Z": 2}
_S = np.sqrt(0.5)
#: Z-up file frame -> project frame (+Y up): -90 degrees about X.
_UP_ROTATION = {"y": None, "z": np.array([-_S, 0.0, 0.0, _S])}


class BvhError(ValueError):
    """A BVH file (or text) is malformed; the message names the source and the line."""


class BvhWarning(UserWarning):
    """A BVH file is inconsistent in a way the reader can resolve (it says how)."""


@dataclass(frozen=True, eq=False)
class BvhJoint:
    """One JOINT or ROOT of a BVH hierarchy, in file units.

    parent: index of the parent joint, -1 for a ROOT.
    offset: (3,) the OFFSET.
    channels: channel names in the file's order, e.g. ("Zrotation", "Xrotation", "Yrotation").
    end_sites: OFFSETs of the End Sites directly under this joint (usually 0 or 1).
    line: where the joint is declared in its source (0 when built in code).
    """

    name: str
    parent: int
    offset: np.ndarray
    channels: tuple[str, ...]
    end_sites: tuple[np.ndarray, ...] = ()
    line: int = 0

    @property
    def rotation_order(self) -> str:
        """The axes of the rotation channels in order, e.g. ``"ZXY"`` ('' for none)."""
        return "".join(c[0] for c in self.channels if c.endswith("rotation"))


@dataclass(frozen=True, eq=False)
class BvhData:
    """A BVH file as written: hierarchy, frame time, and the (T, C) channel values
    (file units for positions, degrees for rotations) in hierarchy order."""

    joints: tuple[BvhJoint, ...]
    frame_time: float
    motion: np.ndarray
    source: str = "<bvh>"
    channel_start: tuple[int, ...] = field(init=False, repr=False)

    def __post_init__(self):
        starts, n = [], 0
        for j in self.joints:
            starts.append(n)
            n += len(j.channels)
        object.__setattr__(self, "channel_start", tuple(starts))
        motion = np.asarray(self.motion, dtype=np.float64)
        if motion.ndim != 2 or motion.shape[1] != n:
            raise BvhError(f"{self.source}: motion has shape {motion.shape}, expected (T, {n}) "
                           f"for the {n} channels of the hierarchy")
        object.__setattr__(self, "motion", motion)

    @property
    def channel_count(self) -> int:
        return int(self.motion.shape[1])

    @property
    def frame_count(self) -> int:
        return int(self.motion.shape[0])

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    def channel_values(self, joint: int | str) -> np.ndarray:
        """(T, len(channels)) values of one joint's channels."""
        j = self.names.index(joint) if isinstance(joint, str) else int(joint)
        s = self.channel_start[j]
        return self.motion[:, s:s + len(self.joints[j].channels)]

    # -- to and from the project's Clip ------------------------------------------

    def to_clip(self, scale: float = 1.0, up: str = "y", name: str | None = None,
                fps: float | None = None) -> Clip:
        """The motion as a :class:`Clip` (metres = file units * ``scale``, +Y up)."""
        scale = _check_scale(scale, self.source)
        rot_up = _up_rotation(up, self.source)
        if len(set(self.names)) != len(self.names):
            seen: dict[str, int] = {}
            for j in self.joints:
                if j.name in seen:
                    raise BvhError(f"{self.source}: line {j.line}: joint name {j.name!r} repeats the "
                                   f"joint on line {seen[j.name]}; joint names must be unique")
                seen[j.name] = j.line
        t = self.frame_count
        offsets = np.array([j.offset for j in self.joints], dtype=np.float64) * scale
        rotations = np.empty((t, len(self.joints), 4))
        for k, joint in enumerate(self.joints):
            rotations[:, k] = _channel_rotation(joint, self.channel_values(k))
        root = np.broadcast_to(offsets[0], (t, 3)).copy()
        values = self.channel_values(0)
        for c, ch in enumerate(self.joints[0].channels):
            if ch.endswith("position"):
                root[:, _AXIS[ch[0]]] = values[:, c] * scale
        rest_rot = np.tile(quat.IDENTITY, (len(self.joints), 1))
        if rot_up is not None:
            offsets = quat.rotate(rot_up, offsets)
            root = quat.rotate(rot_up, root)
            rotations = quat.multiply(quat.multiply(rot_up, rotations), quat.conjugate(rot_up))
        skeleton = Skeleton(self.names, [j.parent for j in self.joints], offsets, rest_rot)
        rate = _frame_rate(self.frame_time, self.source) if fps is None else float(fps)
        if not np.isfinite(rate) or rate <= 0:
            raise BvhError(f"{self.source}: fps must be a positive number, got {fps!r}")
        if name is None:
            name = Path(self.source).stem if self.source and not self.source.startswith("<") else "bvh"
        return Clip(skeleton, rate, rotations, root, name=name)

    @classmethod
    def from_clip(cls, clip: Clip, *, scale: float = 1.0, up: str = "y", order: str = "ZXY",
                  template: BvhData | None = None, end_sites: dict | None = None) -> BvhData:
        """The BVH form of ``clip``: file units = metres / ``scale``, ``up="z"`` writes a
        Z-up file (the inverse of reading with ``up="z"``).

        Channels: ``template``'s (a ``BvhData`` of the same joints, e.g. the file the
        clip was read from: its channel orders, End Sites and non-root position
        channels are kept, the latter written as the joint's offset); otherwise the root
        gets ``Xposition Yposition Zposition`` and every joint three rotation channels
        in ``order``. ``end_sites``: {joint name: offset (3,) metres} for leaf joints;
        without it (and without a template) a leaf gets a zero-length End Site.
        BVH has no rest rotations: the skeleton's ``rest_rotation`` is not written, the
        clip's local rotations are (so the animation is reproduced exactly).
        """
        if not isinstance(clip, Clip):
            raise TypeError(f"from_clip: expected a motions.Clip, got {type(clip).__name__}")
        scale = _check_scale(scale, "from_clip")
        rot_up = _up_rotation(up, "from_clip")
        order = order.upper()
        if sorted(order) != ["X", "Y", "Z"]:
            raise BvhError(f"from_clip: order must be a permutation of XYZ, got {order!r}")
        skel = clip.skeleton
        names = skel.names
        offsets = skel.rest_translation.copy()
        root = clip.root_translation.copy()
        rotations = clip.rotations
        if rot_up is not None:
            inv = quat.conjugate(rot_up)
            offsets = quat.rotate(inv, offsets)
            root = quat.rotate(inv, root)
            rotations = quat.multiply(quat.multiply(inv, rotations), rot_up)
        offsets /= scale
        root /= scale
        if template is not None:
            if tuple(template.names) != tuple(names):
                raise BvhError(f"from_clip: template {template.source} has joints {template.names[:4]}..., "
                               f"the clip {clip.name!r} has {names[:4]}...; they must be the same joints")
            chans = [j.channels for j in template.joints]
            ends = [j.end_sites for j in template.joints]
        else:
            chans, ends = [], []
            leaf = [len(c) == 0 for c in skel.children]
            for k, n in enumerate(names):
                rot = tuple(f"{a}rotation" for a in order)
                chans.append((("Xposition", "Yposition", "Zposition") + rot) if k == 0 else rot)
                if end_sites is not None and n in end_sites:
                    ends.append((np.asarray(end_sites[n], dtype=np.float64) / scale,))
                else:
                    ends.append((np.zeros(3),) if leaf[k] else ())
        columns = []
        joints = []
        for k, n in enumerate(names):
            ch = chans[k]
            values = np.empty((clip.frame_count, len(ch)))
            rot_order = "".join(c[0] for c in ch if c.endswith("rotation"))
            angles = _euler_degrees(rotations[:, k], rot_order, f"joint {n!r}")
            r = 0
            for c, name in enumerate(ch):
                if name.endswith("rotation"):
                    values[:, c] = angles[:, r]
                    r += 1
                else:
                    axis = _AXIS[name[0]]
                    values[:, c] = root[:, axis] if k == 0 else offsets[k, axis]
            columns.append(values)
            joints.append(BvhJoint(n, int(skel.parents[k]), offsets[k].copy(), tuple(ch),
                                   tuple(np.asarray(e, dtype=np.float64) for e in ends[k])))
        motion = np.concatenate(columns, axis=1) if columns else np.zeros((clip.frame_count, 0))
        return cls(tuple(joints), 1.0 / clip.fps, motion, source=clip.name)


# ----------------------------------------------------------------------------- helpers


def _check_scale(scale, source) -> float:
    try:
        s = float(scale)
    except (TypeError, ValueError):
        raise BvhError(f"{source}: scale must be a number, got {scale!r}") from None
    if not np.isfinite(s) or s <= 0:
        raise BvhError(f"{source}: scale must be a positive number, got {scale!r}")
    return s


def _up_rotation(up, source):
    key = str(up).lower().lstrip("+")
    if key not in _UP_ROTATION:
        raise BvhError(f"{source}: up must be 'y' or 'z', got {up!r}")
    return _UP_ROTATION[key]


def _frame_rate(frame_time: float, source: str) -> float:
    fps = 1.0 / frame_time
    whole = round(fps)
    if whole > 0 and abs(fps - whole) <= 1e-4 * fps:
        return float(whole)
    return fps


def _channel_rotation(joint: BvhJoint, values: np.ndarray) -> np.ndarray:
    """(T, 4) local rotations from a joint's channel values (degrees), in listed order."""
    q = np.tile(quat.IDENTITY, (values.shape[0], 1))
    for c, ch in enumerate(joint.channels):
        if not ch.endswith("rotation"):
            continue
        half = np.radians(values[:, c]) * 0.5
        qa = np.zeros((values.shape[0], 4))
        qa[:, _AXIS[ch[0]]] = np.sin(half)
        qa[:, 3] = np.cos(half)
        q = quat.multiply(q, qa)
    return q


def _euler_degrees(q: np.ndarray, order: str, what: str) -> np.ndarray:
    """(T, len(order)) intrinsic Euler angles in degrees, unwrapped over time.

    For fewer than three axes the missing ones are appended to decompose, and the
    rotation must not need them (else BvhError: the channels cannot express it)."""
    from scipy.spatial.transform import Rotation

    t = q.shape[0]
    if not order:
        angles = np.zeros((t, 0))
        full = ""
    else:
        full = order + "".join(a for a in "XYZ" if a not in order)
        with warnings.catch_warnings():  # at gimbal lock any of the equivalent triples is right
            warnings.filterwarnings("ignore", message=".*[Gg]imbal lock.*")
            angles = Rotation.from_quat(q).as_euler(full, degrees=False)
    if len(order) < 3 and t:
        rest = angles[:, len(order):] if order else None
        if order:
            bad = np.abs(rest) > 1e-6
            worst = float(np.max(np.abs(rest))) if rest.size else 0.0
        else:
            w = np.clip(np.abs(q[:, 3]), 0.0, 1.0)
            worst = float(np.max(2.0 * np.arccos(w)))
            bad = np.array([worst > 1e-6])
        if np.any(bad):
            raise BvhError(f"{what}: channels {order or '(none)'} cannot express its rotation "
                           f"(needs {np.degrees(worst):.4g} degrees about the missing axes)")
    angles = angles[:, :len(order)]
    if t > 1:
        angles = np.unwrap(angles, axis=0)
    return np.degrees(angles)


# ----------------------------------------------------------------------------- reading


def read(source, scale: float = 1.0, up: str = "y", name: str | None = None,
         fps: float | None = None) -> Clip:
    """A BVH file (path) or BVH text as a :class:`Clip`.

    scale: metres per file unit (CMU's ASF units: 0.0254 / 0.45 = 0.05644 m).
    up: the file's up axis, ``"y"`` or ``"z"``; the clip is always +Y up.
    name: the clip's name (default: the file's stem).
    fps: overrides the header's frame rate.
    """
    return read_raw(source).to_clip(scale=scale, up=up, name=name, fps=fps)


def read_raw(source) -> BvhData:
    """A BVH file (path, or text containing a newline / starting with HIERARCHY, or
    bytes) as :class:`BvhData`, exactly as written."""
    if isinstance(source, bytes):
        return loads(_decode(source, "<bytes>"), "<bytes>")
    if isinstance(source, str) and ("\n" in source or "\r" in source
                                    or source.lstrip()[:9].upper() == "HIERARCHY"):
        return loads(source, "<text>")
    path = Path(os.fspath(source))
    return loads(_decode(path.read_bytes(), str(path)), str(path))


def _decode(data: bytes, source: str) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        return data.decode("latin-1")


class _Tokens:
    """Header tokens with their line numbers."""

    def __init__(self, lines: list[str], source: str):
        self.source = source
        self.items: list[tuple[str, int]] = []
        for i, line in enumerate(lines):
            for tok in line.split():
                self.items.append((tok, i + 1))
        self.pos = 0
        self.last_line = len(lines)

    def fail(self, line: int, what: str) -> BvhError:
        return BvhError(f"{self.source}: line {line}: {what}")

    def peek(self) -> tuple[str, int] | None:
        return self.items[self.pos] if self.pos < len(self.items) else None

    def next(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            raise self.fail(self.last_line, f"file ends where {what} was expected")
        tok = self.items[self.pos]
        self.pos += 1
        return tok

    def expect(self, word: str, what: str) -> int:
        tok, line = self.next(what)
        if tok.upper() != word.upper():
            raise self.fail(line, f"expected {word!r} {what}, found {tok!r}")
        return line

    def rest_of_line(self, line: int) -> list[str]:
        out = []
        while self.pos < len(self.items) and self.items[self.pos][1] == line:
            out.append(self.items[self.pos][0])
            self.pos += 1
        return out

    def number(self, what: str) -> float:
        tok, line = self.next(what)
        try:
            v = float(tok)
        except ValueError:
            raise self.fail(line, f"{what}: {tok!r} is not a number") from None
        if not np.isfinite(v):
            raise self.fail(line, f"{what}: {tok!r} is not a finite number")
        return v


def loads(text: str, source: str = "<text>") -> BvhData:
    """Parse BVH text (any line endings, tabs or spaces, padded lines)."""
    lines = text.splitlines()
    motion_at = None
    for i, line in enumerate(lines):
        s = line.split(None, 1)
        if s and s[0].upper() == "MOTION":
            motion_at = i
            break
    header = lines if motion_at is None else lines[:motion_at]
    tk = _Tokens(header, source)
    first = tk.peek()
    if first is None:
        raise BvhError(f"{source}: line 1: empty file, expected 'HIERARCHY'")
    tk.expect("HIERARCHY", "at the start of the file")
    joints: list[dict] = []
    while tk.peek() is not None:
        tok, line = tk.peek()
        if tok.upper() != "ROOT":
            raise tk.fail(line, f"expected 'ROOT' (or 'MOTION'), found {tok!r}")
        _parse_joint(tk, joints, -1)
    if not joints:
        raise tk.fail(len(header) or 1, "the hierarchy has no ROOT joint")
    if motion_at is None:
        raise BvhError(f"{source}: line {len(lines)}: file ends without a 'MOTION' section "
                       f"(truncated after the hierarchy?)")
    n_channels = sum(len(j["channels"]) for j in joints)
    frames_declared, frame_time, data_start = _parse_motion_header(lines, motion_at, source)
    motion = _parse_rows(lines, data_start, n_channels, source)
    if motion.shape[0] == 0:
        raise BvhError(f"{source}: line {len(lines)}: no motion data after 'Frame Time' "
                       f"(declared {frames_declared} frames)")
    if frames_declared != motion.shape[0]:
        warnings.warn(f"{source}: line {motion_at + 2}: 'Frames: {frames_declared}' but the file holds "
                      f"{motion.shape[0]} rows of motion; using the {motion.shape[0]} rows",
                      BvhWarning, stacklevel=2)
    built = tuple(BvhJoint(j["name"], j["parent"], np.array(j["offset"]), tuple(j["channels"]),
                           tuple(np.array(e) for e in j["end_sites"]), j["line"]) for j in joints)
    return BvhData(built, frame_time, motion, source=source)


def _parse_joint(tk: _Tokens, joints: list[dict], parent: int) -> None:
    kw, line = tk.next("'ROOT' or 'JOINT'")
    name_tokens = tk.rest_of_line(line)
    brace_on_line = bool(name_tokens) and name_tokens[-1] == "{"
    if brace_on_line:
        name_tokens = name_tokens[:-1]
    if not name_tokens:
        raise tk.fail(line, f"{kw} without a joint name")
    name = " ".join(name_tokens)
    if not brace_on_line:
        tok, bl = tk.next(f"'{{' after {kw} {name!r}")
        if tok != "{":
            raise tk.fail(bl, f"expected '{{' after {kw} {name!r} (line {line}), found {tok!r}")
    index = len(joints)
    joint = {"name": name, "parent": parent, "offset": None, "channels": [], "end_sites": [],
             "line": line}
    joints.append(joint)
    has_channels = False
    while True:
        peek = tk.peek()
        if peek is None:
            raise tk.fail(tk.last_line, f"missing '}}' for joint {name!r} opened on line {line} "
                          f"(the hierarchy ends before it is closed)")
        tok, tline = peek
        up = tok.upper()
        if tok == "}":
            tk.next("'}'")
            break
        if up == "OFFSET":
            tk.next("OFFSET")
            if joint["offset"] is not None:
                raise tk.fail(tline, f"joint {name!r} has a second OFFSET")
            joint["offset"] = [tk.number(f"OFFSET of joint {name!r}") for _ in range(3)]
        elif up == "CHANNELS":
            tk.next("CHANNELS")
            if has_channels:
                raise tk.fail(tline, f"joint {name!r} has a second CHANNELS line")
            has_channels = True
            ctok, cline = tk.next(f"the channel count of joint {name!r}")
            try:
                count = int(ctok)
            except ValueError:
                raise tk.fail(cline, f"CHANNELS of joint {name!r}: count {ctok!r} is not an integer") \
                    from None
            if count < 0 or count > 6:
                raise tk.fail(cline, f"CHANNELS of joint {name!r}: count {count} is outside 0..6")
            listed = tk.rest_of_line(cline)
            if len(listed) != count:
                raise tk.fail(cline, f"CHANNELS of joint {name!r} declares {count} channels but "
                              f"lists {len(listed)}: {' '.join(listed) or '(none)'}")
            for c in listed:
                if c.lower() not in _CHANNELS:
                    raise tk.fail(cline, f"joint {name!r}: unknown channel {c!r} (expected X/Y/Z "
                                  f"position or rotation)")
            canon = [_CHANNELS[c.lower()] for c in listed]
            if len(set(canon)) != len(canon):
                raise tk.fail(cline, f"joint {name!r}: a channel repeats in {' '.join(listed)}")
            joint["channels"] = canon
        elif up == "JOINT":
            if joint["offset"] is None:
                raise tk.fail(tline, f"joint {name!r} (line {line}) has no OFFSET before its children")
            _parse_joint(tk, joints, index)
        elif up == "END":
            tk.next("End Site")
            rest = tk.rest_of_line(tline)
            if rest[:1] and rest[-1] == "{":
                rest = rest[:-1]
                brace = True
            else:
                brace = False
            if [r.upper() for r in rest] != ["SITE"]:
                raise tk.fail(tline, f"expected 'End Site', found 'End {' '.join(rest)}'")
            if not brace:
                tk.expect("{", f"after End Site (line {tline})")
            tk.expect("OFFSET", f"in the End Site of joint {name!r}")
            site = [tk.number(f"End Site OFFSET of joint {name!r}") for _ in range(3)]
            tok2, l2 = tk.next(f"'}}' closing the End Site of joint {name!r}")
            if tok2 != "}":
                raise tk.fail(l2, f"expected '}}' closing the End Site of joint {name!r} (line {tline}), "
                              f"found {tok2!r}")
            joint["end_sites"].append(site)
        elif up in ("ROOT", "MOTION", "HIERARCHY"):
            raise tk.fail(tline, f"found {tok!r} inside joint {name!r} opened on line {line}: "
                          f"a '}}' is missing")
        else:
            raise tk.fail(tline, f"unexpected {tok!r} in joint {name!r} (line {line}); expected "
                          f"OFFSET, CHANNELS, JOINT, End Site or '}}'")
    if joint["offset"] is None:
        raise tk.fail(line, f"joint {name!r} has no OFFSET")


_FRAMES = re.compile(r"^\s*frames\s*:\s*(\S*)\s*$", re.IGNORECASE)
_FRAME_TIME = re.compile(r"^\s*frame\s+time\s*:\s*(\S*)\s*$", re.IGNORECASE)


def _parse_motion_header(lines: list[str], motion_at: int, source: str) -> tuple[int, float, int]:
    """Frames count, frame time and the index of the first data line."""
    i = motion_at + 1
    found: dict[str, tuple[str, int]] = {}
    while i < len(lines) and len(found) < 2:
        line = lines[i]
        if not line.strip():
            i += 1
            continue
        m = _FRAMES.match(line)
        if m and "frames" not in found:
            found["frames"] = (m.group(1), i + 1)
            i += 1
            continue
        m = _FRAME_TIME.match(line)
        if m and "time" not in found:
            found["time"] = (m.group(1), i + 1)
            i += 1
            continue
        break
    if "frames" not in found:
        first = next((k for k in range(motion_at + 1, len(lines)) if lines[k].strip()), motion_at)
        raise BvhError(f"{source}: line {first + 1}: expected 'Frames: N' after MOTION "
                       f"(line {motion_at + 1})")
    if "time" not in found:
        raise BvhError(f"{source}: line {min(i + 1, len(lines))}: expected 'Frame Time: SECONDS' after "
                       f"'Frames:' (line {found['frames'][1]})")
    tok, line = found["frames"]
    try:
        frames = int(tok)
    except ValueError:
        raise BvhError(f"{source}: line {line}: frame count {tok!r} is not a whole number") from None
    if frames < 0:
        raise BvhError(f"{source}: line {line}: frame count {frames} is negative")
    tok, line = found["time"]
    try:
        ft = float(tok)
    except ValueError:
        raise BvhError(f"{source}: line {line}: frame time {tok!r} is not a number") from None
    if not np.isfinite(ft) or ft <= 0:
        raise BvhError(f"{source}: line {line}: frame time {tok!r} must be a positive number of seconds")
    return frames, ft, i


def _parse_rows(lines: list[str], start: int, n_channels: int, source: str) -> np.ndarray:
    """(T, C) values of the data lines from ``start``; blank lines are skipped."""
    rows = lines[start:]
    if not rows:
        return np.zeros((0, n_channels))
    block = "\n".join(rows)
    raw = np.frombuffer(block.encode("utf-8"), dtype=np.uint8)
    space = (raw == 32) | (raw == 9) | (raw == 13) | (raw == 10) | (raw == 11) | (raw == 12)
    starts = np.flatnonzero(~space & np.concatenate(([True], space[:-1])))
    newlines = np.flatnonzero(raw == 10)
    row_of_token = np.searchsorted(newlines, starts, side="right")
    counts = np.bincount(row_of_token, minlength=len(rows))
    used = np.flatnonzero(counts > 0)
    bad = used[counts[used] != n_channels]
    if len(bad):
        r = int(bad[0])
        lineno = start + r + 1
        if r == used[-1] and counts[r] < n_channels:
            raise BvhError(f"{source}: line {lineno}: truncated motion: the last frame has "
                           f"{int(counts[r])} of {n_channels} channel values")
        raise BvhError(f"{source}: line {lineno}: frame {int(np.searchsorted(used, r))} has "
                       f"{int(counts[r])} values, but the hierarchy declares {n_channels} channels")
    tokens = block.split()
    try:
        values = np.array(tokens, dtype=np.float64)
    except ValueError:
        for k, tok in enumerate(tokens):
            try:
                float(tok)
            except ValueError:
                r = int(row_of_token[k])
                col = k - int(np.searchsorted(row_of_token, r))
                raise BvhError(f"{source}: line {start + r + 1}: channel value {col + 1} of "
                               f"{n_channels}, {tok!r}, is not a number") from None
        raise
    finite = np.isfinite(values)
    if not np.all(finite):
        k = int(np.argmin(finite))
        r = int(row_of_token[k])
        raise BvhError(f"{source}: line {start + r + 1}: channel value {tokens[k]!r} is not finite")
    return values.reshape(len(used), n_channels)


# ----------------------------------------------------------------------------- writing


def dumps(data, precision: int = 6, **from_clip_args) -> str:
    """BVH text of a :class:`BvhData` or a :class:`Clip` (``from_clip_args`` go to
    :meth:`BvhData.from_clip`: scale, up, order, template, end_sites).

    Joints are written depth-first, as BVH requires; a skeleton stored in another
    topological order (glTF's, for one) reads back depth-first, same names."""
    if isinstance(data, Clip):
        data = BvhData.from_clip(data, **from_clip_args)
    elif from_clip_args:
        raise TypeError(f"dumps: {sorted(from_clip_args)} apply to a Clip only, not to BvhData")
    if not isinstance(data, BvhData):
        raise TypeError(f"dumps: expected a Clip or BvhData, got {type(data).__name__}")
    fmt = f"%.{int(precision)}f"

    def vec(v) -> str:
        return " ".join(fmt % float(x) for x in v)

    out = ["HIERARCHY"]
    children: list[list[int]] = [[] for _ in data.joints]
    for k, j in enumerate(data.joints):
        if j.parent >= 0:
            children[j.parent].append(k)

    def emit(k: int, depth: int) -> None:
        j = data.joints[k]
        pad = "\t" * depth
        out.append(f"{pad}{'ROOT' if j.parent < 0 else 'JOINT'} {j.name}")
        out.append(f"{pad}{{")
        out.append(f"{pad}\tOFFSET {vec(j.offset)}")
        out.append(f"{pad}\tCHANNELS {len(j.channels)}" + "".join(f" {c}" for c in j.channels))
        for c in children[k]:
            emit(c, depth + 1)
        for e in j.end_sites:
            out.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {vec(e)}", f"{pad}\t}}"])
        out.append(f"{pad}}}")

    for k, j in enumerate(data.joints):
        if j.parent < 0:
            emit(k, 0)
    out.append("MOTION")
    out.append(f"Frames: {data.frame_count}")
    out.append(f"Frame Time: {data.frame_time:.10g}")
    # BVH lists joints depth-first and the channels follow that order; a skeleton stored
    # in another (still topological) order has its columns reordered to match.
    order = _depth_first(data.joints, children)
    starts = data.channel_start
    columns = [np.arange(starts[k], starts[k] + len(data.joints[k].channels), dtype=int) for k in order]
    columns = np.concatenate(columns) if columns else np.zeros(0, int)
    buf = io.StringIO()
    if data.channel_count:
        np.savetxt(buf, data.motion[:, columns], fmt=fmt, delimiter=" ")
    else:
        buf.write("\n" * data.frame_count)
    return "\n".join(out) + "\n" + buf.getvalue()


def _depth_first(joints, children) -> list[int]:
    order: list[int] = []
    stack = [k for k in range(len(joints)) if joints[k].parent < 0][::-1]
    while stack:
        k = stack.pop()
        order.append(k)
        stack.extend(reversed(children[k]))
    return order


def write(path, data, precision: int = 6, **from_clip_args) -> Path:
    """Write a :class:`Clip` or :class:`BvhData` as a BVH file (see :func:`dumps`);
    written to a temporary file and renamed into place."""
    path = Path(os.fspath(path))
    text = dumps(data, precision=precision, **from_clip_args)
    return write_text(path, text)
