"""Capture sessions: the four-key-pose protocol, recorded as it happens, resumable.

``capture_session(sensor, out_dir, settings, prompt)`` asks the person to stand in each
key pose in turn (front, left profile, back, right profile), and while they hold it
records ``frames_per_pose`` depth + colour frames spread over ``pose_seconds`` as the
motor sweeps up and down between its limits. Every frame is written the moment it
arrives (:class:`capture.recording.RecordingWriter`); a pose is complete when its last
frame and its done marker are on disk. Running the same call again on the same folder
skips the complete poses and restarts an interrupted one from its first frame.

Any sensor works that implements :class:`Sensor`: :class:`capture.kinect_sim.
SimulatedKinect`, :class:`capture.motor.KinectV1Sensor`, :class:`capture.open3d_sensors.
RealSenseSensor` / ``AzureKinectSensor``.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from .recording import Frame, Intrinsics, RecordingError, RecordingWriter, describe_frame
from .subjects import KEY_POSES


@runtime_checkable
class Sensor(Protocol):
    """What a capture session needs from a depth sensor.

    kind: short machine name ("simulated-kinect-v1", "kinect-v1", "realsense", ...).
    intrinsics: of the depth image (colour is registered to it).
    has_motor: whether ``set_tilt`` moves the camera.
    frames(interval): an endless iterator of frames at least ``interval`` seconds
        apart (None: every frame the device delivers); each carries timestamp, tilt and
        accelerometer reading (None where the device has none).
    tilt, accel, motor_status: the latest motor angle (radians), gravity in the camera
        frame (m/s^2) and 'moving' / 'stopped' / 'limit' / 'none'.
    set_tilt(angle): command the motor (radians, clamped to its range).
    begin_pose(label): a hint that the person now takes key pose ``label`` (real
        sensors may ignore it; the simulated one turns its virtual subject).
    ground_truth(label): JSON-ready truth about the pose (simulated sensors), or None.
    describe(): JSON-ready description written into session.json.
    """

    kind: str
    intrinsics: Intrinsics
    has_motor: bool

    def frames(self, interval: float | None = None) -> Iterator[Frame]: ...

    @property
    def tilt(self) -> float | None: ...

    @property
    def accel(self) -> np.ndarray | None: ...

    @property
    def motor_status(self) -> str: ...

    def set_tilt(self, angle: float) -> float: ...

    def begin_pose(self, label: str) -> None: ...

    def ground_truth(self, label: str) -> dict | None: ...

    def describe(self) -> dict: ...


#: What the operator says to the person before each key pose.
POSE_INSTRUCTIONS: dict[str, str] = {
    "front": "Face the sensor, feet shoulder-width apart, arms a little away from the body. Hold still.",
    "left": "Turn a quarter to your right so your left side faces the sensor. Same stance. Hold still.",
    "back": "Turn another quarter so your back faces the sensor. Hold still.",
    "right": "Turn another quarter so your right side faces the sensor. Hold still.",
}


@dataclass(frozen=True)
class Prompt:
    """An event the session reports to its prompt callback.

    kind: 'instruction' (before a pose), 'progress' (after each frame), 'done' (a
        pose finished), 'skip' (a pose already complete on disk), 'finished'.
    pose: the key pose, or None for 'finished'; frame / total: frames written so far
        in this pose and its target count.
    """

    kind: str
    pose: str | None
    message: str
    frame: int = 0
    total: int = 0


def print_prompt(p: Prompt) -> None:
    """Default callback: print instructions and pose changes (not per-frame progress)."""
    if p.kind != "progress":
        print(p.message, flush=True)


@dataclass(frozen=True)
class SessionSettings:
    """The capture protocol.

    poses: key poses in capture order.
    frames_per_pose: frames recorded per pose (200).
    pose_seconds: how long each pose is held while recording (10 s): frames are spaced
        ``pose_seconds / frames_per_pose`` apart (the sensor delivers the nearest).
    sweep: sweep the motor between ``sweep_low`` and ``sweep_high`` (radians, default
        -27 and +27 degrees) while recording; sensors without a motor never sweep.
    settle_frames: frames dropped after each instruction (the person settling, the
        sensor's auto-exposure); 0 for simulated sensors.
    progress: show a progress bar (tqdm) per pose on stderr.
    """

    poses: tuple[str, ...] = KEY_POSES
    frames_per_pose: int = 200
    pose_seconds: float = 10.0
    sweep: bool = True
    sweep_low: float = math.radians(-27.0)
    sweep_high: float = math.radians(27.0)
    settle_frames: int = 0
    progress: bool = True

    def __post_init__(self):
        if self.frames_per_pose < 1:
            raise ValueError(f"SessionSettings: frames_per_pose must be >= 1, got {self.frames_per_pose}")
        if not self.pose_seconds > 0:
            raise ValueError(f"SessionSettings: pose_seconds must be > 0, got {self.pose_seconds}")
        if len(set(self.poses)) != len(self.poses) or not self.poses:
            raise ValueError(f"SessionSettings: poses must be distinct and non-empty, got {self.poses}")
        if not self.sweep_low < self.sweep_high:
            raise ValueError("SessionSettings: sweep_low must be below sweep_high")

    @classmethod
    def fast(cls, **kw) -> SessionSettings:
        """A reduced protocol for tests: 8 frames per pose, still spread over the 10 s
        sweep (1.25 s apart: head to feet), no progress bar."""
        return cls(**({"frames_per_pose": 8, "progress": False} | kw))

    @property
    def frame_interval(self) -> float:
        return self.pose_seconds / self.frames_per_pose

    def to_json(self) -> dict:
        out = {k: getattr(self, k) for k in self.__dataclass_fields__}
        out["poses"] = list(self.poses)
        return out


@dataclass(frozen=True)
class SessionResult:
    """What a (possibly resumed) session did."""

    root: Path
    poses: tuple[str, ...]
    captured: tuple[str, ...]
    skipped: tuple[str, ...]
    frames: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)


class _Sweeper:
    """Keeps the motor sweeping between two limits: whenever it reports it is not
    moving (checked once per recorded frame), it is sent to the limit farther from where
    it stands (first: ``low``). One command per half sweep (3.6 s at 15 degrees/s), well
    within the Kinect's advice of at most 15 tilt changes in 20 s."""

    def __init__(self, sensor: Sensor, low: float, high: float):
        self.sensor, self.low, self.high = sensor, low, high
        self.commands = 0

    def step(self) -> None:
        s = self.sensor
        if s.motor_status == "moving":
            return
        tilt = s.tilt
        if tilt is None:
            return
        # the farther limit; from the middle, down first
        target = self.low if abs(tilt - self.low) >= abs(tilt - self.high) - 1e-9 else self.high
        s.set_tilt(target)
        self.commands += 1


class Pacer:
    """Picks frames from a stream so that they are ``interval`` seconds apart on
    average: a frame is taken when its timestamp reaches the next due time."""

    def __init__(self, interval: float | None):
        self.interval = interval
        self.due: float | None = None

    def take(self, timestamp: float) -> bool:
        if self.interval is None:
            return True
        if self.due is None or timestamp - self.due > self.interval:  # first, or fell behind
            self.due = timestamp
        if timestamp + 1e-9 < self.due:
            return False
        self.due += self.interval
        return True


def capture_session(sensor: Sensor, out_dir, settings: SessionSettings = SessionSettings(),
                    prompt: Callable[[Prompt], None] = print_prompt, recorded_at=None) -> SessionResult:
    """Run (or resume) the key-pose protocol with ``sensor`` into ``out_dir``.

    recorded_at: the time recorded as the session's (session.json ``created``; an aware
    datetime or ISO-8601 string), default now; a build dates its capture by it.

    Raises RecordingError (a ValueError) when a frame is unusable (NaN, all-zero,
    wrong size), naming the frame and pose, and whatever the sensor or ``prompt``
    raise; whatever was complete stays on disk for the next run.
    """
    root = Path(out_dir)
    created = None
    if recorded_at is not None:
        from avatars.library import parse_time

        created = parse_time(recorded_at, "recorded_at").strftime("%Y-%m-%dT%H:%M:%SZ")
    writer = RecordingWriter(root, sensor.intrinsics, sensor.describe(), settings.to_json(), settings.poses,
                             created=created)
    captured, skipped, frames, seconds = [], [], {}, {}
    try:
        recorded = writer.info.get("poses") or list(settings.poses)
        if writer.resumed and list(recorded) != list(settings.poses):
            raise RecordingError(f"{root}: the session was started with poses {recorded}, not "
                                 f"{list(settings.poses)}; use a new folder")
        for label in settings.poses:
            if label in writer.completed:
                n = writer.completed[label].get("frames", 0)
                frames[label] = n
                skipped.append(label)
                prompt(Prompt("skip", label, f"pose '{label}': already captured ({n} frames), skipping",
                              n, n))
                continue
            t0 = time.perf_counter()
            frames[label] = _capture_pose(sensor, writer, label, settings, prompt)
            seconds[label] = round(time.perf_counter() - t0, 3)
            captured.append(label)
        prompt(Prompt("finished", None, f"session complete: {len(settings.poses)} poses in {root}"))
    finally:
        writer.close()
    return SessionResult(root, tuple(settings.poses), tuple(captured), tuple(skipped), frames, seconds)


def _capture_pose(sensor: Sensor, writer: RecordingWriter, label: str, settings: SessionSettings,
                  prompt: Callable[[Prompt], None]) -> int:
    n = settings.frames_per_pose
    instruction = POSE_INSTRUCTIONS.get(label, f"Take pose '{label}' and hold still.")
    prompt(Prompt("instruction", label, f"pose '{label}' ({settings.poses.index(label) + 1}/"
                                        f"{len(settings.poses)}): {instruction}", 0, n))
    sensor.begin_pose(label)
    writer.begin_pose(label)
    sweeper = _Sweeper(sensor, settings.sweep_low, settings.sweep_high) \
        if settings.sweep and sensor.has_motor else None
    if sweeper is not None:
        sweeper.step()
    bar = None
    if settings.progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc=f"pose {label}", unit="frame", file=sys.stderr, leave=False)
    t0 = time.perf_counter()
    try:
        stream = sensor.frames(settings.frame_interval)
        skipped = 0
        written = 0
        for frame in stream:
            if skipped < settings.settle_frames:
                skipped += 1
                continue
            if frame.depth.shape != (sensor.intrinsics.height, sensor.intrinsics.width):
                raise RecordingError(f"{describe_frame(label, written)}: the sensor delivered "
                                     f"{frame.depth.shape[1]}x{frame.depth.shape[0]} depth, expected "
                                     f"{sensor.intrinsics.width}x{sensor.intrinsics.height}")
            writer.write(frame)
            written += 1
            if bar is not None:
                bar.update(1)
            if sweeper is not None:
                sweeper.step()
            prompt(Prompt("progress", label, f"pose '{label}': frame {written}/{n}", written, n))
            if written >= n:
                break
        close = getattr(stream, "close", None)
        if close is not None:
            close()
    finally:
        if bar is not None:
            bar.close()
    writer.finish_pose(ground_truth=sensor.ground_truth(label),
                       wall_seconds=round(time.perf_counter() - t0, 3))
    prompt(Prompt("done", label, f"pose '{label}' done: {n} frames", n, n))
    return n


def ground_truth(recording) -> tuple[object, dict]:
    """The truth of a simulated session: the subject (rebuilt from session.json) and its
    :class:`capture.subjects.SubjectPose` per complete key pose (from the done markers).
    Raises RecordingError for a session without ground truth (a real sensor's)."""
    from .recording import Recording
    from .subjects import SubjectPose, subject_from_description

    rec = recording if isinstance(recording, Recording) else Recording(recording)
    desc = rec.sensor.get("subject")
    if not desc:
        raise RecordingError(f"{rec.root}: sensor {rec.sensor.get('kind')!r} recorded no ground truth")
    poses = {}
    for label in rec.poses:
        gt = (rec.done.get(label) or {}).get("ground_truth")
        if rec.is_complete(label) and gt:
            poses[label] = SubjectPose.from_json(gt["subject_pose"])
    return subject_from_description(desc), poses


DEVICES = ("kinect", "realsense", "azure")


def open_device(name: str, **kw) -> Sensor:
    """A live sensor by name: 'kinect' (Kinect v1: motor over pyusb, images through
    libfreenect), 'realsense' or 'azure' (through Open3D). Raises OSError subclasses
    with one clear message when the device or its software is missing."""
    if name == "kinect":
        from .motor import KinectV1Sensor

        return KinectV1Sensor(**kw)
    if name == "realsense":
        from .open3d_sensors import RealSenseSensor

        return RealSenseSensor(**kw)
    if name == "azure":
        from .open3d_sensors import AzureKinectSensor

        return AzureKinectSensor(**kw)
    raise ValueError(f"device {name!r}: expected one of {', '.join(DEVICES)}")


def simulated_session(subject, out_dir, *, frames_per_pose: int = 200, seed: int = 0, reduced: bool = False,
                      prompt: Callable[[Prompt], None] = print_prompt, sim_settings=None,
                      session_settings: SessionSettings | None = None, recorded_at=None) -> SessionResult:
    """Convenience: a simulated Kinect v1 (640x480, or 320x240 when ``reduced``) looking at
    ``subject`` (a :class:`capture.subjects.Subject` or a built-in name / mesh path),
    run through :func:`capture_session`."""
    from .kinect_sim import KinectSimSettings, SimulatedKinect
    from .subjects import Subject, subject_from_name

    if not isinstance(subject, Subject):
        subject = subject_from_name(str(subject))
    sim = sim_settings or (KinectSimSettings.reduced(seed=seed) if reduced else KinectSimSettings(seed=seed))
    settings = session_settings or SessionSettings(frames_per_pose=frames_per_pose)
    with SimulatedKinect(subject, sim) as sensor:
        return capture_session(sensor, out_dir, settings, prompt, recorded_at=recorded_at)


def session_complete(root, frames_per_pose: int, poses=KEY_POSES) -> bool:
    """True when ``root`` holds a recorded session with every pose of ``poses`` done
    with exactly ``frames_per_pose`` frames."""
    from .recording import Recording

    try:
        rec = Recording(root)
        rec.require_poses(poses)
        return all(len(rec.frame_records(p)) == frames_per_pose for p in poses)
    except RecordingError:
        return False


def ensure_simulated_session(subject, root, frames_per_pose: int, *, reduced: bool = False,
                             progress: bool = True) -> float | None:
    """Simulate a session of ``subject`` into ``root`` unless a complete one with that
    many frames is there (benchmarks reuse theirs). Returns the simulation's seconds, or
    None when the session was reused. An interrupted session of the same protocol is
    resumed; one recorded with another frame count is replaced."""
    import json
    import shutil

    root = Path(root)
    if session_complete(root, frames_per_pose):
        return None
    try:
        info = json.loads((root / "session.json").read_text(encoding="utf-8"))
        recorded = info["settings"]["frames_per_pose"]
    except (OSError, ValueError, KeyError, TypeError):
        recorded = None
    if recorded != frames_per_pose:
        shutil.rmtree(root, ignore_errors=True)
    t0 = time.perf_counter()
    simulated_session(subject, root, reduced=reduced, prompt=lambda p: None,
                      session_settings=SessionSettings(frames_per_pose=frames_per_pose, progress=progress))
    return time.perf_counter() - t0
