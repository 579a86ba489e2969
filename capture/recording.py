"""Recorded capture sessions: the folder format every live or simulated session writes
and the pipeline reads, plus a reader for TUM RGB-D frames.

Folder format (``FORMAT = 1``)::

    <session>/
      session.json          {"format": 1, "created": ISO time, "sensor": {...},
                             "settings": {...}, "poses": [labels in capture order]}
      intrinsics.json       {"width", "height", "fx", "fy", "cx", "cy", "depth_unit": 0.001,
                             "model"}: OpenCV pinhole of the depth image (colour is
                             registered to depth: same pixels)
      frames.jsonl          one JSON object per line, in capture order:
                             {"pose": "front", "frame": 0, "timestamp": 12.345 (s),
                              "tilt_deg": -27.0 or null, "accel": [x, y, z] m/s^2 or null,
                              "depth": "depth/front/000000.png",
                              "color": "color/front/000000.png",
                              "camera_to_world": 4x4 (ground truth, simulated only)}
      depth/<pose>/NNNNNN.png   16-bit PNG, depth in millimetres, 0 = no reading
      color/<pose>/NNNNNN.png   8-bit RGB PNG
      poses/<pose>.json         done marker: {"pose", "frames", "finished", ...}; a pose
                                is complete only when this exists and its frame count
                                matches frames.jsonl

``accel`` is the measured gravity vector (pointing at the floor) in the camera's OpenCV
frame (x right, y down, z forward): a level sensor reads about (0, 9.81, 0). ``tilt_deg``
is the motor's reported elevation (degrees, positive up) as the device reports it.
Degrees appear only in this file; :class:`Frame` carries radians.

Frames are written as they arrive: both PNGs first (each to a temporary name, renamed
into place), then the frames.jsonl line, flushed. A session that stops mid-pose leaves
that pose without a done marker; :class:`RecordingWriter` discards its frames on resume.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from motions.atomic import atomic_file, write_text

FORMAT = 1
DEPTH_UNIT = 0.001  # metres per stored depth count
_MAX_DEPTH = 65.535


class RecordingError(ValueError):
    """A recorded session or frame is missing, corrupt or inconsistent."""


# --------------------------------------------------------------------------- data


@dataclass(frozen=True)
class Intrinsics:
    """OpenCV pinhole intrinsics of a depth image (pixels; (0, 0) is the centre of the
    top-left pixel)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = "pinhole"

    def __post_init__(self):
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"intrinsics: image size must be positive, got {self.width}x{self.height}")
        if not all(math.isfinite(v) and v > 0 for v in (self.fx, self.fy)):
            raise ValueError(f"intrinsics: focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if not all(math.isfinite(v) for v in (self.cx, self.cy)):
            raise ValueError(f"intrinsics: principal point must be finite, got ({self.cx}, {self.cy})")

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) float64 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def fov(self) -> tuple[float, float]:
        """Horizontal and vertical field of view in radians."""
        return (2 * math.atan(self.width / (2 * self.fx)), 2 * math.atan(self.height / (2 * self.fy)))

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera at another resolution (pixel centres kept consistent)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(width, height, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                          (self.cy + 0.5) * sy - 0.5, self.model)

    def to_open3d(self):
        import open3d as o3d

        return o3d.camera.PinholeCameraIntrinsic(self.width, self.height, self.fx, self.fy,
                                                 self.cx, self.cy)

    def to_json(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "depth_unit": DEPTH_UNIT, "model": self.model}

    @classmethod
    def from_json(cls, data: dict, where: str = "intrinsics") -> Intrinsics:
        try:
            return cls(int(data["width"]), int(data["height"]), float(data["fx"]), float(data["fy"]),
                       float(data["cx"]), float(data["cy"]), str(data.get("model", "pinhole")))
        except (KeyError, TypeError, ValueError) as exc:
            raise RecordingError(f"{where}: missing or malformed field ({exc})") from None


#: The TUM RGB-D benchmark's default (ROS) intrinsics for its registered 640x480 frames.
TUM_INTRINSICS = Intrinsics(640, 480, 525.0, 525.0, 319.5, 239.5)
#: TUM depth PNGs store depth * 5000.
TUM_DEPTH_SCALE = 5000.0


@dataclass(frozen=True, eq=False)
class Frame:
    """One depth + colour frame as it left a sensor (or a recording).

    depth: (H, W) float32 metres, 0 = no reading.
    color: (H, W, 3) uint8 RGB registered to depth, or None.
    timestamp: seconds (sensor clock; simulated sensors use a virtual clock from 0).
    tilt: motor elevation in radians as the device reports it (positive up), or None.
    accel: (3,) measured gravity in the camera's OpenCV frame, m/s^2, or None.
    pose: key-pose label (set by the session / recording), or None.
    index: frame number within its pose.
    camera_to_world: (4, 4) ground-truth camera pose (simulated sensors), or None.
    """

    depth: np.ndarray
    color: np.ndarray | None = None
    timestamp: float = 0.0
    tilt: float | None = None
    accel: np.ndarray | None = None
    pose: str | None = None
    index: int = 0
    camera_to_world: np.ndarray | None = None

    @property
    def where(self) -> str:
        return describe_frame(self.pose, self.index)

    @property
    def valid_fraction(self) -> float:
        return float(np.count_nonzero(self.depth > 0)) / self.depth.size


def describe_frame(pose: str | None, index: int) -> str:
    return f"frame {index} of pose {pose!r}" if pose is not None else f"frame {index}"


def validate_depth(depth, where: str, *, allow_empty: bool = False) -> np.ndarray:
    """``depth`` as a float32 (H, W) array, or a RecordingError naming ``where`` when it
    has the wrong shape, NaN/inf or negative values, or (unless ``allow_empty``) no
    valid pixel at all."""
    d = np.asarray(depth)
    if d.ndim != 2 or d.size == 0:
        raise RecordingError(f"{where}: depth must be a non-empty (H, W) image, got shape {d.shape}")
    d = d.astype(np.float32, copy=False)
    finite = np.isfinite(d)
    if not finite.all():
        n = int(d.size - np.count_nonzero(finite))
        v, u = np.argwhere(~finite)[0]
        raise RecordingError(f"{where}: {n} depth pixels are NaN or infinite (first at row {v}, "
                             f"column {u}); 0 means no reading")
    if d.min() < 0:
        v, u = np.argwhere(d < 0)[0]
        raise RecordingError(f"{where}: negative depth {float(d[v, u]):.4f} m at row {v}, column {u}")
    if not allow_empty and not np.any(d > 0):
        raise RecordingError(f"{where}: 0 valid depth pixels (all {d.shape[1]}x{d.shape[0]} are 0)")
    return d


# --------------------------------------------------------------------------- PNG I/O


def write_depth_png(path, depth, where: str = "depth") -> None:
    """Write metres as a 16-bit millimetre PNG (0 stays 0)."""
    from PIL import Image

    d = validate_depth(depth, where, allow_empty=True)
    if d.max() > _MAX_DEPTH:
        raise RecordingError(f"{where}: depth {float(d.max()):.3f} m does not fit a 16-bit "
                             f"millimetre PNG (max {_MAX_DEPTH} m)")
    mm = np.rint(d.astype(np.float64) / DEPTH_UNIT).astype(np.uint16)
    _atomic_save(Path(path), Image.fromarray(mm), compress_level=1)


def read_depth_png(path, where: str | None = None, scale: float = DEPTH_UNIT) -> np.ndarray:
    """A 16-bit PNG as float32 metres (``value * scale``)."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    where = where or str(path)
    try:
        with Image.open(path) as im:
            im.load()
            mode = im.mode
            arr = np.array(im)
    except FileNotFoundError:
        raise RecordingError(f"{where}: depth image {path} is missing") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise RecordingError(f"{where}: depth image {path} is corrupt or truncated ({exc})") from None
    if mode not in ("I;16", "I;16B", "I;16L", "I") or arr.ndim != 2:
        raise RecordingError(f"{where}: depth image {path} is {mode} {arr.shape}, expected a "
                             f"single-channel 16-bit PNG")
    if arr.min() < 0 or arr.max() > 65535:
        raise RecordingError(f"{where}: depth image {path} has values outside 0..65535")
    return (arr.astype(np.float64) * scale).astype(np.float32)


def write_color_png(path, color, where: str = "color") -> None:
    from PIL import Image

    c = np.asarray(color)
    if c.dtype != np.uint8 or c.ndim != 3 or c.shape[2] != 3:
        raise RecordingError(f"{where}: colour must be an (H, W, 3) uint8 image, got {c.dtype} {c.shape}")
    _atomic_save(Path(path), Image.fromarray(c), compress_level=1)


def read_color_png(path, where: str | None = None) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    where = where or str(path)
    try:
        with Image.open(path) as im:
            im.load()
            arr = np.array(im.convert("RGB"))
    except FileNotFoundError:
        raise RecordingError(f"{where}: colour image {path} is missing") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise RecordingError(f"{where}: colour image {path} is corrupt or truncated ({exc})") from None
    return arr


def _atomic_save(path: Path, image, **kw) -> None:
    # Frames are many and the session is re-recordable: no fsync per PNG (the session's
    # JSON files, written last, are fsynced).
    with atomic_file(path, fsync=False) as fh:
        image.save(fh, format="PNG", **kw)


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


# --------------------------------------------------------------------------- frame records


@dataclass(frozen=True)
class FrameRecord:
    """One line of frames.jsonl (metadata; the images stay on disk until loaded)."""

    pose: str
    index: int
    timestamp: float
    tilt: float | None
    accel: tuple[float, float, float] | None
    depth: str
    color: str | None
    camera_to_world: tuple | None = None
    extra: dict = field(default_factory=dict)

    @property
    def where(self) -> str:
        return describe_frame(self.pose, self.index)

    def to_json(self) -> dict:
        out = {"pose": self.pose, "frame": self.index, "timestamp": self.timestamp,
               "tilt_deg": None if self.tilt is None else round(math.degrees(self.tilt), 6),
               "accel": None if self.accel is None else [float(a) for a in self.accel],
               "depth": self.depth, "color": self.color}
        if self.camera_to_world is not None:
            out["camera_to_world"] = [list(r) for r in self.camera_to_world]
        out.update(self.extra)
        return out

    @classmethod
    def from_json(cls, data: dict, where: str) -> FrameRecord:
        try:
            pose = data["pose"]
            index = int(data["frame"])
            if not isinstance(pose, str) or not pose:
                raise ValueError(f"pose {pose!r} is not a label")
            tilt = data.get("tilt_deg")
            accel = data.get("accel")
            if accel is not None:
                accel = tuple(float(a) for a in accel)
                if len(accel) != 3:
                    raise ValueError(f"accel has {len(accel)} components, expected 3")
            c2w = data.get("camera_to_world")
            if c2w is not None:
                m = np.asarray(c2w, dtype=np.float64)
                if m.shape != (4, 4) or not np.isfinite(m).all():
                    raise ValueError(f"camera_to_world must be a finite 4x4 matrix, got shape {m.shape}")
                c2w = tuple(tuple(r) for r in m.tolist())
            known = {"pose", "frame", "timestamp", "tilt_deg", "accel", "depth", "color", "camera_to_world"}
            return cls(pose, index, float(data["timestamp"]),
                       None if tilt is None else math.radians(float(tilt)), accel,
                       str(data["depth"]), None if data.get("color") is None else str(data["color"]),
                       c2w, {k: v for k, v in data.items() if k not in known})
        except (KeyError, TypeError, ValueError) as exc:
            raise RecordingError(f"{where}: malformed frame record ({exc})") from None


def _read_jsonl(path: Path, tolerate_torn_tail: bool) -> list[FrameRecord]:
    """Frame records of ``path``. A last line without its newline is the trace of a
    crash while appending: dropped when ``tolerate_torn_tail``, an error otherwise."""
    if not path.exists():
        return []
    text = path.read_text(encoding="utf-8")
    lines = text.split("\n")
    torn = lines[-1] != ""
    if torn and not tolerate_torn_tail:
        raise RecordingError(f"{path}: line {len(lines)} is incomplete (the session stopped while "
                             f"writing it); resume the session to repair the recording")
    records = []
    for k, line in enumerate(lines[:-1] if torn or lines[-1] == "" else lines, start=1):
        if not line.strip():
            continue
        try:
            data = json.loads(line)
        except json.JSONDecodeError as exc:
            raise RecordingError(f"{path}: line {k} is not JSON ({exc.msg})") from None
        if not isinstance(data, dict):
            raise RecordingError(f"{path}: line {k} is not a JSON object")
        records.append(FrameRecord.from_json(data, f"{path.name} line {k}"))
    return records


def _read_json(path: Path, what: str) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RecordingError(f"{path}: {what} is missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{path}: {what} is not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise RecordingError(f"{path}: {what} must be a JSON object")
    return data


def _check_label(label: str) -> str:
    if not isinstance(label, str) or not label or not all(c.isalnum() or c in "-_" for c in label):
        raise RecordingError(f"pose label {label!r}: use letters, digits, '-' and '_' only")
    return label


# --------------------------------------------------------------------------- writing


class RecordingWriter:
    """Writes a session folder frame by frame; reopening an existing folder resumes it.

    On open an existing folder must have the same format and intrinsics; frames of poses
    without a done marker (interrupted) are discarded, files and lines, so that pose is
    captured again from its first frame.
    """

    def __init__(self, root, intrinsics: Intrinsics, sensor: dict | None = None,
                 settings: dict | None = None, poses=(), created: str | None = None):
        """created: the session's recording time (ISO 8601) written into a new
        session.json, default now; a simulated session may set its own clock."""
        self.root = Path(root)
        self.intrinsics = intrinsics
        self.root.mkdir(parents=True, exist_ok=True)
        session_path = self.root / "session.json"
        intr_path = self.root / "intrinsics.json"
        if session_path.exists():
            info = _read_json(session_path, "session description")
            if info.get("format") != FORMAT:
                raise RecordingError(f"{session_path}: format {info.get('format')!r}, expected {FORMAT}")
            old = Intrinsics.from_json(_read_json(intr_path, "intrinsics"), str(intr_path))
            if old != intrinsics:
                raise RecordingError(f"{self.root}: the session was recorded at {old.width}x{old.height} "
                                     f"fx={old.fx:.2f}, the sensor now gives {intrinsics.width}x"
                                     f"{intrinsics.height} fx={intrinsics.fx:.2f}; use a new folder")
            old_sensor = info.get("sensor", {}).get("kind")
            if sensor is not None and old_sensor is not None and sensor.get("kind") != old_sensor:
                raise RecordingError(f"{self.root}: the session was recorded with sensor {old_sensor!r}, "
                                     f"not {sensor.get('kind')!r}; use a new folder")
            self.info = info
            self.resumed = True
        else:
            self.info = {"format": FORMAT, "created": created or _now(), "sensor": sensor or {},
                         "settings": settings or {}, "poses": list(poses)}
            write_text(intr_path, json.dumps(intrinsics.to_json(), indent=2) + "\n")
            write_text(session_path, json.dumps(self.info, indent=2) + "\n")
            self.resumed = False
        self._records = _read_jsonl(self.root / "frames.jsonl", tolerate_torn_tail=True)
        self.completed: dict[str, dict] = {}
        for marker in sorted((self.root / "poses").glob("*.json")):
            data = _read_json(marker, "pose done marker")
            label = marker.stem
            n = sum(1 for r in self._records if r.pose == label)
            if data.get("frames") == n and n > 0:
                self.completed[label] = data
            else:  # a marker that does not match its frames: the pose is not complete
                marker.unlink()
        keep = [r for r in self._records if r.pose in self.completed]
        dropped = {r.pose for r in self._records if r.pose not in self.completed}
        for label in dropped:
            self._discard_files(label)
        if len(keep) != len(self._records) or (self.root / "frames.jsonl").exists():
            self._records = keep
            self._rewrite_index()
        self.discarded_poses = sorted(dropped)
        self._file = open(self.root / "frames.jsonl", "a", encoding="utf-8")
        self._current: str | None = None
        self._count = 0

    def _discard_files(self, label: str) -> None:
        for kind in ("depth", "color"):
            shutil.rmtree(self.root / kind / label, ignore_errors=True)

    def _rewrite_index(self) -> None:
        text = "".join(json.dumps(r.to_json()) + "\n" for r in self._records)
        write_text(self.root / "frames.jsonl", text)

    def frame_count(self, label: str) -> int:
        return sum(1 for r in self._records if r.pose == label)

    def begin_pose(self, label: str) -> None:
        """Start (or restart) capturing pose ``label``: earlier frames of it are discarded."""
        _check_label(label)
        if label in self.completed:
            raise RecordingError(f"pose {label!r} is already complete in {self.root}")
        if self.frame_count(label):
            self._file.close()
            self._records = [r for r in self._records if r.pose != label]
            self._rewrite_index()
            self._file = open(self.root / "frames.jsonl", "a", encoding="utf-8")
        self._discard_files(label)
        self._current = label
        self._count = 0

    def write(self, frame: Frame) -> FrameRecord:
        """Write ``frame`` as the next frame of the current pose."""
        if self._current is None:
            raise RecordingError("write: call begin_pose(label) first")
        label, i = self._current, self._count
        where = describe_frame(label, i)
        validate_depth(frame.depth, where)
        if frame.depth.shape != (self.intrinsics.height, self.intrinsics.width):
            raise RecordingError(f"{where}: depth is {frame.depth.shape[1]}x{frame.depth.shape[0]}, the "
                                 f"session is {self.intrinsics.width}x{self.intrinsics.height}")
        depth_rel = f"depth/{label}/{i:06d}.png"
        write_depth_png(self.root / depth_rel, frame.depth, where)
        color_rel = None
        if frame.color is not None:
            if frame.color.shape[:2] != frame.depth.shape:
                raise RecordingError(f"{where}: colour {frame.color.shape[:2]} and depth "
                                     f"{frame.depth.shape} differ in size")
            color_rel = f"color/{label}/{i:06d}.png"
            write_color_png(self.root / color_rel, frame.color, where)
        accel = None
        if frame.accel is not None:
            a = np.asarray(frame.accel, dtype=np.float64)
            if a.shape != (3,) or not np.isfinite(a).all():
                raise RecordingError(f"{where}: accelerometer reading {a.tolist()} is not 3 finite numbers")
            accel = tuple(float(x) for x in a)
        c2w = None
        if frame.camera_to_world is not None:
            c2w = tuple(tuple(float(x) for x in r) for r in np.asarray(frame.camera_to_world))
        rec = FrameRecord(label, i, float(frame.timestamp), frame.tilt, accel, depth_rel, color_rel, c2w)
        self._file.write(json.dumps(rec.to_json()) + "\n")
        self._file.flush()
        self._records.append(rec)
        self._count += 1
        return rec

    def finish_pose(self, **extra) -> dict:
        """Mark the current pose complete (fsyncs the frame index first)."""
        if self._current is None:
            raise RecordingError("finish_pose: no pose in progress")
        label = self._current
        if self._count == 0:
            raise RecordingError(f"pose {label!r}: no frames were written")
        self._file.flush()
        os.fsync(self._file.fileno())
        marker = {"pose": label, "frames": self._count, "finished": _now(), **extra}
        write_text(self.root / "poses" / f"{label}.json", json.dumps(marker, indent=2) + "\n")
        self.completed[label] = marker
        self._current = None
        return marker

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --------------------------------------------------------------------------- reading


class Recording:
    """A recorded session, read lazily: metadata on open, images when a frame is loaded.

    ``Recording(root)`` validates session.json, intrinsics.json and frames.jsonl;
    loading a frame validates its images (missing, corrupt, wrong size, all-zero depth).
    """

    def __init__(self, root):
        self.root = Path(root)
        if not self.root.is_dir():
            raise RecordingError(f"{self.root}: no such session folder")
        self.info = _read_json(self.root / "session.json", "session description")
        if self.info.get("format") != FORMAT:
            raise RecordingError(f"{self.root / 'session.json'}: format {self.info.get('format')!r}, "
                                 f"expected {FORMAT}")
        path = self.root / "intrinsics.json"
        self.intrinsics = Intrinsics.from_json(_read_json(path, "intrinsics"), str(path))
        self.records = _read_jsonl(self.root / "frames.jsonl", tolerate_torn_tail=False)
        self._by_pose: dict[str, list[FrameRecord]] = {}
        for r in self.records:
            lst = self._by_pose.setdefault(r.pose, [])
            if r.index != len(lst):
                raise RecordingError(f"{self.root / 'frames.jsonl'}: {r.where} comes after frame "
                                     f"{len(lst) - 1}; frames of a pose must be numbered 0, 1, 2, ...")
            lst.append(r)
        self.done: dict[str, dict] = {}
        for label in self._by_pose:
            marker = self.root / "poses" / f"{label}.json"
            if marker.exists():
                self.done[label] = _read_json(marker, "pose done marker")

    @property
    def poses(self) -> tuple[str, ...]:
        """Labels that have frames, in capture order."""
        return tuple(self._by_pose)

    @property
    def sensor(self) -> dict:
        return dict(self.info.get("sensor", {}))

    def is_complete(self, pose: str) -> bool:
        d = self.done.get(pose)
        return d is not None and d.get("frames") == len(self._by_pose.get(pose, ()))

    def require_poses(self, poses) -> None:
        """Raise naming the first pose that is missing or incomplete."""
        for p in poses:
            if p not in self._by_pose:
                raise RecordingError(f"{self.root}: pose {p!r} has no frames (recorded: "
                                     f"{', '.join(self.poses) or 'none'})")
            if not self.is_complete(p):
                raise RecordingError(f"{self.root}: pose {p!r} is incomplete ({len(self._by_pose[p])} "
                                     f"frames, no done marker); resume the session")

    def frame_records(self, pose: str) -> list[FrameRecord]:
        try:
            return list(self._by_pose[pose])
        except KeyError:
            raise RecordingError(f"{self.root}: pose {pose!r} has no frames (recorded: "
                                 f"{', '.join(self.poses) or 'none'})") from None

    def __len__(self) -> int:
        return len(self.records)

    def load(self, record: FrameRecord, *, color: bool = True) -> Frame:
        where = f"{self.root.name}: {record.where}"
        depth = read_depth_png(self.root / record.depth, where)
        h, w = self.intrinsics.height, self.intrinsics.width
        if depth.shape != (h, w):
            raise RecordingError(f"{where}: depth image is {depth.shape[1]}x{depth.shape[0]}, "
                                 f"intrinsics say {w}x{h}")
        validate_depth(depth, where)
        col = None
        if color and record.color is not None:
            col = read_color_png(self.root / record.color, where)
            if col.shape[:2] != (h, w):
                raise RecordingError(f"{where}: colour image is {col.shape[1]}x{col.shape[0]}, "
                                     f"intrinsics say {w}x{h}")
        accel = None if record.accel is None else np.array(record.accel)
        c2w = None if record.camera_to_world is None else np.array(record.camera_to_world)
        return Frame(depth, col, record.timestamp, record.tilt, accel, record.pose, record.index, c2w)

    def frame(self, pose: str, index: int, *, color: bool = True) -> Frame:
        recs = self.frame_records(pose)
        if not 0 <= index < len(recs):
            raise RecordingError(f"{self.root}: pose {pose!r} has {len(recs)} frames, no frame {index}")
        return self.load(recs[index], color=color)

    def frames(self, pose: str, *, color: bool = True) -> Iterator[Frame]:
        for rec in self.frame_records(pose):
            yield self.load(rec, color=color)


# --------------------------------------------------------------------------- TUM RGB-D


def read_tum_frame(depth_path, color_path=None, *, timestamp: float = 0.0, index: int = 0,
                   pose: str | None = None) -> Frame:
    """One TUM RGB-D frame: 16-bit depth PNG (metres = value / 5000) and an optional
    colour PNG. Intrinsics: :data:`TUM_INTRINSICS`."""
    where = describe_frame(pose, index) + f" ({Path(depth_path).name})"
    depth = read_depth_png(depth_path, where, scale=1.0 / TUM_DEPTH_SCALE)
    validate_depth(depth, where)
    color = None
    if color_path is not None:
        color = read_color_png(color_path, where)
        if color.shape[:2] != depth.shape:
            raise RecordingError(f"{where}: colour {color.shape[1]}x{color.shape[0]} and depth "
                                 f"{depth.shape[1]}x{depth.shape[0]} differ in size")
    return Frame(depth, color, timestamp, None, None, pose, index)


def _tum_list(path: Path) -> list[tuple[float, str]]:
    out = []
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise RecordingError(f"{path}: TUM file list is missing") from None
    for k, line in enumerate(lines, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            out.append((float(parts[0]), parts[1]))
        except (IndexError, ValueError):
            raise RecordingError(f"{path}: line {k} is not 'timestamp filename': {line!r}") from None
    return out


def read_tum_sequence(root, *, max_dt: float = 0.02, pose: str | None = None) -> Iterator[Frame]:
    """Frames of a TUM RGB-D sequence folder (``depth.txt``, ``rgb.txt``): each depth
    image with the colour image nearest in time (within ``max_dt`` s), in time order."""
    root = Path(root)
    depth = _tum_list(root / "depth.txt")
    rgb = _tum_list(root / "rgb.txt")
    if not depth:
        raise RecordingError(f"{root / 'depth.txt'}: lists no frames")
    rgb_t = np.array([t for t, _ in rgb]) if rgb else np.zeros(0)
    for i, (t, name) in enumerate(depth):
        color_path = None
        if len(rgb_t):
            j = int(np.argmin(np.abs(rgb_t - t)))
            if abs(rgb_t[j] - t) <= max_dt:
                color_path = root / rgb[j][1]
        yield read_tum_frame(root / name, color_path, timestamp=t, index=i, pose=pose)
