"""The recorded-session folder format, its errors, and TUM RGB-D frames."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from capture.recording import (
    TUM_INTRINSICS,
    Frame,
    Intrinsics,
    Recording,
    RecordingError,
    RecordingWriter,
    read_depth_png,
    read_tum_frame,
    read_tum_sequence,
    write_depth_png,
)

K = Intrinsics(64, 48, 58.0, 58.0, 31.5, 23.5)


def _frame(rng, i=0, zeros=0.1) -> Frame:
    depth = rng.uniform(0.5, 4.0, (K.height, K.width)).astype(np.float32)
    depth[rng.random(depth.shape) < zeros] = 0
    color = rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)
    c2w = np.eye(4)
    c2w[:3, 3] = (0.0, 1.0, 1.2 + i)
    return Frame(depth, color, timestamp=0.05 * i, tilt=math.radians(-27 + i), accel=np.array([0.1, 9.8, -0.2]),
                 camera_to_world=c2w)


def _session(root, rng, poses=("front", "left"), n=3, finish=True):
    w = RecordingWriter(root, K, {"kind": "test"}, {"frames": n}, poses)
    written = {}
    for label in poses:
        w.begin_pose(label)
        written[label] = [_frame(rng, i) for i in range(n)]
        for f in written[label]:
            w.write(f)
        if finish:
            w.finish_pose(ground_truth={"yaw": 1.0})
    w.close()
    return written


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    written = _session(tmp_path / "s", rng)
    rec = Recording(tmp_path / "s")
    assert rec.intrinsics == K
    assert rec.poses == ("front", "left") and len(rec) == 6
    assert rec.is_complete("front") and rec.is_complete("left")
    rec.require_poses(["front", "left"])
    assert rec.done["left"]["ground_truth"] == {"yaw": 1.0} and rec.done["left"]["frames"] == 3
    assert rec.sensor == {"kind": "test"}
    for label in rec.poses:
        for f, orig in zip(rec.frames(label), written[label]):
            # millimetres on disk
            assert np.abs(f.depth - orig.depth).max() <= 0.0005 + 1e-6
            assert np.array_equal(f.depth > 0, orig.depth > 0)
            assert np.array_equal(f.color, orig.color)
            assert f.tilt == pytest.approx(orig.tilt)
            assert np.allclose(f.accel, orig.accel) and np.allclose(f.camera_to_world, orig.camera_to_world)
            assert f.timestamp == pytest.approx(orig.timestamp) and f.pose == label
    f = rec.frame("left", 2)
    assert f.index == 2 and f.depth.dtype == np.float32
    # the documented layout
    root = tmp_path / "s"
    assert (root / "depth" / "left" / "000002.png").exists() and (root / "color" / "front" / "000000.png").exists()
    with Image.open(root / "depth" / "left" / "000002.png") as im:
        assert im.mode in ("I;16", "I")
    line = json.loads((root / "frames.jsonl").read_text().splitlines()[0])
    assert set(line) >= {"pose", "frame", "timestamp", "tilt_deg", "accel", "depth", "color"}
    assert line["tilt_deg"] == pytest.approx(-27.0)
    assert json.loads((root / "intrinsics.json").read_text())["fx"] == 58.0
    assert json.loads((root / "session.json").read_text())["format"] == 1


def test_corrupted_png_names_frame_and_pose(tmp_path):
    rng = np.random.default_rng(1)
    _session(tmp_path / "s", rng)
    path = tmp_path / "s" / "depth" / "left" / "000001.png"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # truncated
    rec = Recording(tmp_path / "s")
    with pytest.raises(RecordingError, match=r"frame 1 of pose 'left'.*corrupt or truncated"):
        rec.frame("left", 1)
    rec.frame("left", 0)  # the others still load
    (tmp_path / "s" / "color" / "front" / "000002.png").write_bytes(b"not a png at all")
    with pytest.raises(RecordingError, match=r"frame 2 of pose 'front'.*colour image.*corrupt"):
        rec.frame("front", 2)
    (tmp_path / "s" / "depth" / "front" / "000000.png").unlink()
    with pytest.raises(RecordingError, match=r"frame 0 of pose 'front'.*missing"):
        rec.frame("front", 0)


def test_all_zero_and_nan_depth(tmp_path):
    rng = np.random.default_rng(2)
    w = RecordingWriter(tmp_path / "s", K)
    w.begin_pose("back")
    w.write(_frame(rng))
    zero = Frame(np.zeros((K.height, K.width), np.float32))
    with pytest.raises(RecordingError, match=r"frame 1 of pose 'back': 0 valid depth pixels"):
        w.write(zero)
    nan = _frame(rng).depth.copy()
    nan[3, 4] = np.nan
    nan[5, 6] = np.inf
    with pytest.raises(RecordingError, match=r"frame 1 of pose 'back': 2 depth pixels are NaN"):
        w.write(Frame(nan))
    with pytest.raises(RecordingError, match=r"frame 1 of pose 'back'.*64x48"):
        w.write(Frame(np.ones((10, 10), np.float32)))
    w.write(_frame(rng))
    w.finish_pose()
    w.close()
    # an all-zero image on disk (another writer, a broken sensor) fails on reading
    write_depth_png(tmp_path / "s" / "depth" / "back" / "000001.png", np.zeros((K.height, K.width)))
    rec = Recording(tmp_path / "s")
    with pytest.raises(RecordingError, match=r"frame 1 of pose 'back': 0 valid depth pixels"):
        rec.frame("back", 1)
    # wrong size on disk
    write_depth_png(tmp_path / "s" / "depth" / "back" / "000000.png", np.ones((10, 12)))
    with pytest.raises(RecordingError, match=r"frame 0 of pose 'back'.*12x10"):
        rec.frame("back", 0)


def test_resume_discards_the_interrupted_pose(tmp_path):
    rng = np.random.default_rng(3)
    root = tmp_path / "s"
    w = RecordingWriter(root, K, {"kind": "test"})
    w.begin_pose("front")
    for i in range(3):
        w.write(_frame(rng, i))
    w.finish_pose()
    w.begin_pose("left")
    for i in range(2):
        w.write(_frame(rng, i))
    w._file.write('{"pose": "left", "frame": 2, "timest')  # crash while appending
    w._file.flush()
    w.close()
    with pytest.raises(RecordingError, match="incomplete"):
        Recording(root)
    w2 = RecordingWriter(root, K, {"kind": "test"})
    assert w2.resumed and set(w2.completed) == {"front"} and w2.discarded_poses == ["left"]
    assert not (root / "depth" / "left").exists()
    w2.close()
    rec = Recording(root)
    assert rec.poses == ("front",) and len(rec) == 3
    with pytest.raises(RecordingError, match="pose 'left' has no frames"):
        rec.require_poses(["front", "left"])
    # a session folder belongs to one camera
    with pytest.raises(RecordingError, match="use a new folder"):
        RecordingWriter(root, Intrinsics(640, 480, 580, 580, 319.5, 239.5))
    with pytest.raises(RecordingError, match="sensor 'test'"):
        RecordingWriter(root, K, {"kind": "other"})
    with pytest.raises(RecordingError, match="already complete"):
        w3 = RecordingWriter(root, K)
        try:
            w3.begin_pose("front")
        finally:
            w3.close()


def test_incomplete_pose_is_reported(tmp_path):
    rng = np.random.default_rng(4)
    _session(tmp_path / "s", rng, poses=("front",), finish=False)
    rec = Recording(tmp_path / "s")
    assert not rec.is_complete("front")
    with pytest.raises(RecordingError, match="pose 'front' is incomplete"):
        rec.require_poses(["front"])


def test_missing_and_malformed_metadata(tmp_path):
    with pytest.raises(RecordingError, match="no such session folder"):
        Recording(tmp_path / "nope")
    root = tmp_path / "s"
    _session(root, np.random.default_rng(5), poses=("front",))
    (root / "frames.jsonl").write_text('{"pose": "front", "frame": 0}\n')
    with pytest.raises(RecordingError, match="line 1: malformed frame record"):
        Recording(root)
    (root / "frames.jsonl").write_text("[1, 2]\n")
    with pytest.raises(RecordingError, match="not a JSON object"):
        Recording(root)
    (root / "intrinsics.json").write_text("{}")
    with pytest.raises(RecordingError, match="intrinsics"):
        Recording(root)


def test_depth_png_precision(tmp_path):
    d = np.array([[0.0, 0.5004, 1.2346, 65.535]], np.float32)
    write_depth_png(tmp_path / "d.png", d)
    back = read_depth_png(tmp_path / "d.png")
    assert np.allclose(back, [[0.0, 0.500, 1.235, 65.535]], atol=1e-6)
    with pytest.raises(RecordingError, match="does not fit"):
        write_depth_png(tmp_path / "e.png", np.array([[70.0]]))


def test_tum_frame(shared_data):
    f = read_tum_frame(shared_data / "rgbd" / "TUM_depth.png", shared_data / "rgbd" / "TUM_color.png")
    raw = np.array(Image.open(shared_data / "rgbd" / "TUM_depth.png"))
    assert f.depth.shape == (480, 640) and f.color.shape == (480, 640, 3)
    assert np.allclose(f.depth, raw / 5000.0, atol=1e-6)
    assert f.valid_fraction == pytest.approx(0.808, abs=0.005)
    assert 1.4 < f.depth[f.depth > 0].min() and f.depth.max() < 9.4
    assert TUM_INTRINSICS.fx == 525.0 and TUM_INTRINSICS.cx == 319.5


def test_tum_sequence(tmp_path):
    rng = np.random.default_rng(6)
    (tmp_path / "depth").mkdir()
    (tmp_path / "rgb").mkdir()
    dl, rl = ["# depth maps"], ["# color images"]
    for i in range(3):
        t = 100.0 + i / 30
        d = (rng.uniform(0.5, 3.0, (48, 64)) * 5000).astype(np.uint16)
        Image.fromarray(d).save(tmp_path / "depth" / f"{t:.6f}.png")
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(tmp_path / "rgb" / f"{t:.6f}.png")
        dl.append(f"{t:.6f} depth/{t:.6f}.png")
        rl.append(f"{t + 0.004:.6f} rgb/{t:.6f}.png")
    (tmp_path / "depth.txt").write_text("\n".join(dl) + "\n")
    (tmp_path / "rgb.txt").write_text("\n".join(rl) + "\n")
    frames = list(read_tum_sequence(tmp_path))
    assert len(frames) == 3 and all(f.color is not None for f in frames)
    assert frames[1].timestamp == pytest.approx(100 + 1 / 30) and frames[2].index == 2
    (tmp_path / "depth" / f"{100 + 2 / 30:.6f}.png").write_bytes(b"\x89PNG broken")
    with pytest.raises(RecordingError, match="frame 2.*corrupt"):
        list(read_tum_sequence(tmp_path))


def test_intrinsics():
    k = Intrinsics(640, 480, 580.0, 580.0, 319.5, 239.5)
    assert Intrinsics.from_json(k.to_json()) == k
    half = k.scaled(320, 240)
    assert (half.fx, half.cx, half.cy) == (290.0, 159.5, 119.5)
    assert math.degrees(k.fov[0]) == pytest.approx(57.8, abs=0.1)
    with pytest.raises(ValueError, match="focal"):
        Intrinsics(640, 480, 0.0, 580, 0, 0)
