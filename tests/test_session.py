"""Capture sessions: the four-pose protocol with a simulated Kinect, recording as frames
arrive, resuming after an interruption, sensors without a motor, bad frames, and the
Open3D camera wrappers' error paths (no devices here)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from capture.kinect_sim import KinectSimSettings, SimulatedKinect
from capture.open3d_sensors import (
    AzureKinectSensor,
    RealSenseSensor,
    SensorUnavailableError,
    _frame_from_rgbd,
)
from capture.recording import Frame, Intrinsics, Recording, RecordingError
from capture.session import Pacer, Prompt, Sensor, SessionSettings, capture_session, ground_truth, open_device
from capture.subjects import KEY_POSES, HumanShape, MeshingSettings, SubjectPose, parametric_human

FAST = SessionSettings.fast()


@pytest.fixture(scope="module")
def human():
    return parametric_human(HumanShape(), MeshingSettings(voxel=0.015))


def _sim(human, seed=0):
    return SimulatedKinect(human, KinectSimSettings.reduced(seed=seed))


class Interrupt(Exception):
    pass


def test_four_pose_session_is_recorded(tmp_path, human):
    events: list[Prompt] = []
    with _sim(human) as sensor:
        assert isinstance(sensor, Sensor)
        result = capture_session(sensor, tmp_path / "s", FAST, events.append)
    assert result.captured == KEY_POSES and result.skipped == ()
    assert result.frames == {p: 8 for p in KEY_POSES}
    kinds = [e.kind for e in events]
    assert kinds.count("instruction") == 4 and kinds.count("done") == 4 and kinds[-1] == "finished"
    assert kinds.count("progress") == 32
    assert [e.pose for e in events if e.kind == "instruction"] == list(KEY_POSES)
    assert "left side faces the sensor" in next(e.message for e in events if e.pose == "left")

    rec = Recording(tmp_path / "s")
    rec.require_poses(KEY_POSES)
    assert rec.intrinsics.width == 320 and rec.intrinsics.fx == pytest.approx(290)
    assert rec.sensor["kind"] == "simulated-kinect-v1"
    info = json.loads((tmp_path / "s" / "session.json").read_text())
    assert info["settings"]["frames_per_pose"] == 8 and info["poses"] == list(KEY_POSES)
    for label in KEY_POSES:
        truth = SubjectPose.from_json(rec.done[label]["ground_truth"]["subject_pose"])
        assert truth.label == label
        recs = rec.frame_records(label)
        t = np.array([r.timestamp for r in recs])
        # 8 frames spread over the 10 s the pose is held, on the 30 Hz stream's clock
        assert np.all(np.abs(np.diff(t) - 1.25) <= 1 / 30 + 1e-9)
        assert np.allclose(np.rint(t * 30), t * 30)
        frames = list(rec.frames(label))
        assert all(f.depth.shape == (240, 320) and f.valid_fraction > 0.3 for f in frames)
        # the motor sweeps: the ground-truth camera pitch follows the reported tilt
        for f in frames:
            pitch = math.atan2(f.camera_to_world[1, 2], -f.camera_to_world[2, 2])
            assert abs(math.degrees(pitch - f.tilt)) <= 0.25 + 1e-9
    # the truth can be rebuilt from the recording alone
    subject, poses = ground_truth(rec)
    assert np.array_equal(subject.vertices, human.vertices) and set(poses) == set(KEY_POSES)
    assert np.allclose(poses["left"].world_from_subject, sensor.poses["left"].world_from_subject)
    tilts = np.degrees([r.tilt for r in rec.frame_records("front")])
    assert tilts[0] < -15 and tilts[1] == -27  # heading for -27 first (15 degrees/s)
    assert tilts.max() > 20  # and sweeping up again: head to feet
    assert rec.done["back"]["ground_truth"]["subject_pose"]["yaw_deg"] == pytest.approx(180, abs=3.01)


def test_interrupted_session_resumes_without_recapturing(tmp_path, human):
    root = tmp_path / "s"

    def stop_mid_back(p: Prompt):
        if p.kind == "progress" and p.pose == "back" and p.frame == 3:
            raise Interrupt("operator pressed stop")

    with _sim(human) as sensor, pytest.raises(Interrupt):
        capture_session(sensor, root, FAST, stop_mid_back)
    rec = Recording(root)
    assert rec.is_complete("front") and rec.is_complete("left") and not rec.is_complete("back")
    assert len(rec.frame_records("back")) == 3
    kept = {p: (root / "depth" / p / "000000.png").stat().st_mtime_ns for p in ("front", "left")}
    front_lines = [ln for ln in (root / "frames.jsonl").read_text().splitlines() if '"front"' in ln]

    events: list[Prompt] = []
    with _sim(human) as sensor:  # a new process: fresh sensor, same seed
        result = capture_session(sensor, root, FAST, events.append)
    assert result.skipped == ("front", "left") and result.captured == ("back", "right")
    assert [e.pose for e in events if e.kind == "skip"] == ["front", "left"]
    assert [e.pose for e in events if e.kind == "instruction"] == ["back", "right"]
    rec = Recording(root)
    rec.require_poses(KEY_POSES)
    assert len(rec) == 32
    assert [r.index for r in rec.frame_records("back")] == list(range(8))
    assert {p: (root / "depth" / p / "000000.png").stat().st_mtime_ns for p in ("front", "left")} == kept
    assert [ln for ln in (root / "frames.jsonl").read_text().splitlines() if '"front"' in ln] == front_lines
    # a third run has nothing left to do
    with _sim(human) as sensor:
        again = capture_session(sensor, root, FAST, lambda p: None)
    assert again.captured == () and again.skipped == KEY_POSES
    # and a different protocol in the same folder is refused
    with _sim(human) as sensor, pytest.raises(RecordingError, match="started with poses"):
        capture_session(sensor, root, SessionSettings.fast(poses=("front", "back")), lambda p: None)


class StillCamera:
    """A sensor without a motor that delivers a flat wall (protocol conformance)."""

    kind = "still-camera"
    has_motor = False

    def __init__(self, bad_frame: int | None = None):
        self.intrinsics = Intrinsics(32, 24, 29.0, 29.0, 15.5, 11.5)
        self.bad_frame = bad_frame
        self.tilt_commands = []
        self.count = 0

    def frames(self, interval=None):
        t = 0.0
        while True:
            t += interval or 1 / 30
            depth = np.full((24, 32), 2.0, np.float32)
            if self.count == self.bad_frame:
                depth[:] = 0
            self.count += 1
            yield Frame(depth, np.zeros((24, 32, 3), np.uint8), t)

    tilt = None
    accel = None
    motor_status = "none"

    def set_tilt(self, angle):
        self.tilt_commands.append(angle)

    def begin_pose(self, label):
        pass

    def ground_truth(self, label):
        return None

    def describe(self):
        return {"kind": self.kind}


def test_sensor_without_motor_and_a_bad_frame(tmp_path):
    cam = StillCamera()
    assert isinstance(cam, Sensor)
    capture_session(cam, tmp_path / "a", FAST, lambda p: None)
    assert cam.tilt_commands == []
    rec = Recording(tmp_path / "a")
    rec.require_poses(KEY_POSES)
    with pytest.raises(RecordingError, match="no ground truth"):
        ground_truth(rec)
    assert rec.frame("right", 7).tilt is None and rec.frame("right", 7).accel is None

    bad = StillCamera(bad_frame=8 + 5)  # frame 5 of the second pose
    with pytest.raises(RecordingError, match=r"frame 5 of pose 'left': 0 valid depth pixels"):
        capture_session(bad, tmp_path / "b", FAST, lambda p: None)
    rec = Recording(tmp_path / "b")
    assert rec.is_complete("front") and not rec.is_complete("left")


def test_pacer_picks_frames_at_the_requested_rate():
    with pytest.raises(ValueError, match="expected one of"):
        open_device("webcam")
    p = Pacer(0.05)
    t = np.arange(300) / 30.0
    taken = [x for x in t if p.take(x)]
    assert len(taken) == pytest.approx(200, abs=1)
    assert Pacer(None).take(0.0)


def test_settings_validate():
    with pytest.raises(ValueError, match="frames_per_pose"):
        SessionSettings(frames_per_pose=0)
    with pytest.raises(ValueError, match="distinct"):
        SessionSettings(poses=("front", "front"))
    assert SessionSettings().frame_interval == pytest.approx(0.05)


# --------------------------------------------------------------------------- Open3D sensors


def test_realsense_without_a_camera():
    """The real Open3D wheel, no camera attached: one clear message."""
    import open3d as o3d

    if o3d.t.io.RealSenseSensor.list_devices():
        pytest.skip("a RealSense camera is attached")
    with pytest.raises(SensorUnavailableError, match="no RealSense camera found"):
        RealSenseSensor()


def test_azure_kinect_without_the_sdk():
    # Open3D would abort the process without libk4a.so: we look for it first
    with pytest.raises(SensorUnavailableError, match="libk4a.so was not found"):
        AzureKinectSensor(find_library=lambda: None)


def test_open3d_builds_without_sensor_classes():
    class Bare:
        class t:
            class io:
                pass

        class io:
            pass

    with pytest.raises(SensorUnavailableError, match="no RealSense support"):
        RealSenseSensor(o3d=Bare)
    with pytest.raises(SensorUnavailableError, match="no Azure Kinect support"):
        AzureKinectSensor(o3d=Bare)


def test_azure_kinect_not_connected():
    class FakeSensor:
        def __init__(self, cfg):
            pass

        def connect(self, index):
            return False

    class FakeO3d:
        class io:
            AzureKinectSensor = FakeSensor

            @staticmethod
            def AzureKinectSensorConfig(*a):
                return object()

    with pytest.raises(SensorUnavailableError, match="no Azure Kinect found at index 0"):
        AzureKinectSensor(o3d=FakeO3d, find_library=lambda: "libk4a.so")


def test_rgbd_conversion():
    class Img:
        def __init__(self, a):
            self.a = a

        def __array__(self, dtype=None, copy=None):
            return self.a

    class RGBD:
        depth = Img(np.full((4, 6), 1234, np.uint16))
        color = Img(np.full((4, 6, 3), 9, np.uint8))

    f = _frame_from_rgbd(RGBD, 1000.0, 1.5, "cam")
    assert f.depth.dtype == np.float32 and np.allclose(f.depth, 1.234) and f.color[0, 0, 0] == 9
    assert f.timestamp == 1.5

    class Misaligned(RGBD):
        color = Img(np.zeros((8, 6, 3), np.uint8))

    with pytest.raises(SensorUnavailableError, match="not aligned"):
        _frame_from_rgbd(Misaligned, 1000.0, 0.0, "cam")


def test_ensure_simulated_session_reuses_resumes_and_replaces(tmp_path):
    from capture.session import ensure_simulated_session, session_complete

    root = tmp_path / "s"
    assert not session_complete(root, 2)
    assert ensure_simulated_session("cleo", root, 2, reduced=True, progress=False) > 0
    assert session_complete(root, 2) and not session_complete(root, 3)
    stamp = (root / "frames.jsonl").stat().st_mtime_ns
    assert ensure_simulated_session("cleo", root, 2, reduced=True, progress=False) is None
    assert (root / "frames.jsonl").stat().st_mtime_ns == stamp           # reused untouched
    assert ensure_simulated_session("cleo", root, 3, reduced=True, progress=False) > 0
    assert session_complete(root, 3)                                     # another protocol: replaced
