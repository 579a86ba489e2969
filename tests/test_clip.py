import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from motions import Clip, ClipError, Skeleton, quat


@pytest.fixture()
def skeleton():
    return Skeleton.from_positions(["hips", "spine"], [-1, 0], [[0, 1, 0], [0, 1.5, 0]])


def yaw_clip(skeleton, degrees, fps=10.0):
    t = len(degrees)
    rot = np.tile(quat.IDENTITY, (t, 2, 1))
    rot[:, 1] = Rotation.from_euler("y", np.asarray(degrees, float)[:, None], degrees=True).as_quat()
    root = np.stack([np.arange(t) * 0.1, np.ones(t), np.zeros(t)], 1)
    return Clip(skeleton, fps, rot, root, name="yaw")


def test_sample_interpolates_vectorised(skeleton):
    clip = yaw_clip(skeleton, [0, 90, 180])
    assert clip.duration == pytest.approx(0.2)
    rot, root = clip.sample(np.array([0.0, 0.05, 0.1, 0.15, 0.2, 5.0, -1.0]))
    assert rot.shape == (7, 2, 4) and root.shape == (7, 3)
    angles = np.degrees(Rotation.from_quat(rot[:, 1]).magnitude())
    assert np.allclose(angles, [0, 45, 90, 135, 180, 180, 0], atol=1e-9)
    assert np.allclose(root[:, 0], [0, 0.05, 0.1, 0.15, 0.2, 0.2, 0.0])


def test_sample_loops(skeleton):
    clip = yaw_clip(skeleton, [0, 90, 0])
    rot, _ = clip.sample(np.array([0.25]), loop=True)   # 0.25 s wraps to 0.05 s
    assert np.degrees(Rotation.from_quat(rot[0, 1]).magnitude()) == pytest.approx(45, abs=1e-9)


def test_single_frame_clip(skeleton):
    clip = yaw_clip(skeleton, [30])
    rot, root = clip.sample(np.zeros(4))
    assert rot.shape == (4, 2, 4) and clip.duration == 0.0


@pytest.mark.parametrize("change,match", [
    ({"fps": 0}, "fps: must be a positive number"),
    ({"fps": float("nan")}, "fps: must be a positive"),
    ({"rotations": np.zeros((0, 2, 4))}, "at least one frame"),
    ({"rotations": np.tile(quat.IDENTITY, (3, 3, 1))}, r"rotations: expected shape \(N, 2, 4\)"),
    ({"root_translation": np.zeros((2, 3))}, r"root_translation: expected shape \(3, 3\)"),
    ({"contacts": np.zeros((3, 3), bool)}, r"contacts: expected shape \(3, 2\)"),
])
def test_bad_clips_are_refused(skeleton, change, match):
    args = dict(skeleton=skeleton, fps=30.0, rotations=np.tile(quat.IDENTITY, (3, 2, 1)),
                root_translation=np.zeros((3, 3)))
    args.update(change)
    with pytest.raises(ClipError, match=match):
        Clip(**args)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 20), st.integers(0, 19), st.integers(0, 1), st.integers(0, 3),
       st.sampled_from([np.nan, np.inf]))
def test_property_nan_rotation_refused_with_index(t, f, j, c, value):
    rot = np.tile(quat.IDENTITY, (t, 2, 1))
    rot[f % t, j, c] = value
    with pytest.raises(ClipError, match=rf"rotations: non-finite value .* index \({f % t}, {j}, {c}\)"):
        Clip(Skeleton.from_positions(["a", "b"], [-1, 0], np.zeros((2, 3))), 30, rot,
             np.zeros((t, 3)))
