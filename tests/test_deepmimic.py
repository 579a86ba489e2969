"""DeepMimic reference motions: reading, frame conventions, feet on the floor."""

from __future__ import annotations

import json

import numpy as np
import pytest

from motions import deepmimic, forward_kinematics, quat
from motions.deepmimic import DeepMimicError, DeepMimicWarning

EXPECTED = {"walk": (39, 30.0), "run": (25, 30.0), "jump": (107, 60.0)}


def _read(shared_data, name):
    return deepmimic.read(shared_data / "deepmimic" / f"humanoid3d_{name}.txt")


def _world(clip):
    return forward_kinematics(clip.skeleton, clip.rotations, clip.root_translation)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_reads_every_file(shared_data, name):
    clip = _read(shared_data, name)
    frames, fps = EXPECTED[name]
    assert clip.frame_count == frames and clip.fps == fps
    assert clip.skeleton.names == deepmimic.JOINTS
    assert np.all(np.isfinite(clip.rotations)) and np.all(np.isfinite(clip.root_translation))
    assert clip.name == f"humanoid3d_{name}"


def test_walk_moves_forward_along_plus_z_facing_plus_z(shared_data):
    clip = _read(shared_data, "walk")
    travel = clip.root_translation[-1] - clip.root_translation[0]
    assert travel[2] > 1.0 and abs(travel[0]) < 0.1  # ~1.24 m in 1.27 s, straight ahead
    facing = quat.rotate(clip.rotations[:, 0], np.array([0.0, 0.0, 1.0]))
    assert np.all(facing[:, 2] > 0.95)  # the pelvis faces +Z all the way
    p = _world(clip)[..., :3, 3]
    idx = clip.skeleton.index
    assert np.all(p[:, idx["left_hip"], 0] > p[:, idx["right_hip"], 0])  # its left is +X
    assert np.all(p[:, idx["head"], 1] > 1.4)  # upright, +Y up


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_feet_touch_the_floor_in_stance(shared_data, name):
    clip = _read(shared_data, name)
    w = _world(clip)
    idx = clip.skeleton.index
    # the sole of the foot box: its four bottom corners in the ankle's frame (project axes)
    corners = np.array([[x, -deepmimic.SOLE_BELOW_ANKLE, z, 1.0] for x in (-0.045, 0.045)
                        for z in (-0.0435, 0.1335)])
    for side in ("left", "right"):
        ankle = w[:, idx[f"{side}_ankle"]]
        sole = np.einsum("tij,kj->tki", ankle, corners)[..., 1].min(axis=1)
        speed = np.r_[np.inf, np.linalg.norm(np.diff(ankle[:, :3, 3], axis=0), axis=1) * clip.fps]
        stance = speed < 0.25
        assert stance.sum() >= 3, f"{name} {side}: no stance frames"
        # on the floor: typically within 1.5 cm, at worst 4 cm (the jump's crouch lifts the heels)
        assert np.median(np.abs(sole[stance])) < 0.015, (name, side, sole[stance])
        assert np.all(np.abs(sole[stance]) < 0.04), (name, side, sole[stance])


def test_knee_flexion_swings_the_shin_backwards(tmp_path):
    frame = [1 / 30, 0, 0.85, 0, 1, 0, 0, 0] + [1, 0, 0, 0] * 3 + [-1.0] + [1, 0, 0, 0] * 2 + [0.0] + \
            [1, 0, 0, 0] + [0.0] + [1, 0, 0, 0] * 2 + [0.0]
    assert len(frame) == deepmimic.FRAME_VALUES == 44
    turn = list(frame)
    turn[4:8] = [np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0]  # w, x, y, z: 90 degrees about +Y
    path = tmp_path / "m.txt"
    path.write_text(json.dumps({"Loop": "none", "Frames": [frame, turn]}))
    clip = deepmimic.read(path)
    p = _world(clip)[..., :3, 3]
    idx = clip.skeleton.index
    shin = p[0, idx["right_ankle"]] - p[0, idx["right_knee"]]
    assert shin[2] < -0.3 and shin[1] < 0  # the ankle goes behind the knee (-Z)
    np.testing.assert_allclose(quat.angle_between(clip.rotations[1, 0], [0, np.sin(np.pi / 4), 0,
                                                                         np.cos(np.pi / 4)]), 0, atol=1e-12)


def test_offsets_are_those_of_pybullets_humanoid():
    pytest.importorskip("pybullet_data", reason="pybullet is not installed (pip install pybullet)")
    urdf = deepmimic.urdf_offsets()
    sim = deepmimic._sim_skeleton()
    for name in deepmimic.JOINTS[1:]:
        if name in urdf:
            np.testing.assert_allclose(sim.rest_translation[sim.index[name]], urdf[name], atol=1e-9,
                                       err_msg=name)
    assert sum(n in urdf for n in deepmimic.JOINTS) == 15  # all but the four added tips (wrists are in it)


def test_malformed_files(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text('{"Frames": [[0.1, 1, 2]]}')
    with pytest.raises(DeepMimicError, match=r"bad\.txt: frame 0 has 3 values, expected 44"):
        deepmimic.read(bad)
    bad.write_text("{not json")
    with pytest.raises(DeepMimicError, match="not JSON"):
        deepmimic.read(bad)
    bad.write_text('{"Loop": "wrap"}')
    with pytest.raises(DeepMimicError, match="'Frames'"):
        deepmimic.read(bad)
    frame = [1 / 30, 0, 0.85, 0] + [0, 0, 0, 0] + [1, 0, 0, 0] * 3 + [0.0] + [1, 0, 0, 0] * 2 + [0.0] + \
            [1, 0, 0, 0] + [0.0] + [1, 0, 0, 0] * 2 + [0.0]
    bad.write_text(json.dumps({"Frames": [frame]}))
    with pytest.raises(DeepMimicError, match="root quaternion is zero"):
        deepmimic.read(bad)


def test_sloppy_quaternions_and_uneven_frames_are_repaired(tmp_path):
    good = [1 / 30, 0, 0.85, 0, 1, 0, 0, 0] + [1, 0, 0, 0] * 3 + [0.0] + [1, 0, 0, 0] * 2 + [0.0] + \
           [1, 0, 0, 0] + [0.0] + [1, 0, 0, 0] * 2 + [0.0]
    sloppy = list(good)
    sloppy[8:12] = [0.6, 0, 0, 0]  # chest at 0.6 of unit length, as in pybullet's kick
    slow = list(good)
    slow[0] = 2 / 30
    path = tmp_path / "m.txt"
    path.write_text(json.dumps({"Frames": [good, sloppy, slow, good]}))
    with pytest.warns(DeepMimicWarning) as record:
        clip = deepmimic.read(path)
    messages = " ".join(str(w.message) for w in record)
    assert "chest quaternions of 1 frames" in messages and "resampled to a uniform 30 fps" in messages
    assert clip.frame_count == 5  # 4/30 s at 30 fps
    np.testing.assert_allclose(np.linalg.norm(clip.rotations, axis=-1), 1.0, atol=1e-12)
