import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from motions import quat

quats = arrays(np.float64, (8, 4), elements=st.floats(-1, 1)).filter(
    lambda q: np.all(np.linalg.norm(q, axis=1) > 0.1)).map(quat.normalize)


@settings(max_examples=50, deadline=None)
@given(quats, quats)
def test_multiply_and_rotate_match_scipy(a, b):
    ref = (Rotation.from_quat(a) * Rotation.from_quat(b)).as_quat()
    got = quat.multiply(a, b)
    assert np.allclose(np.abs(np.sum(ref * got, axis=1)), 1.0, atol=1e-9)
    v = np.arange(24, dtype=float).reshape(8, 3)
    assert np.allclose(quat.rotate(a, v), Rotation.from_quat(a).apply(v), atol=1e-9)
    assert np.allclose(quat.to_matrix(a), Rotation.from_quat(a).as_matrix(), atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(quats)
def test_matrix_round_trip(q):
    back = quat.from_matrix(quat.to_matrix(q))
    assert np.allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-9)
    assert np.all(back[:, 3] >= 0)


def test_slerp_endpoints_midpoint_and_short_arc():
    a = Rotation.from_euler("y", 0).as_quat()
    b = Rotation.from_euler("y", 90, degrees=True).as_quat()
    assert np.allclose(quat.slerp(a, b, 0.0), a)
    assert np.allclose(quat.slerp(a, b, 1.0), b)
    mid = quat.slerp(a, b, 0.5)
    assert np.degrees(quat.angle_between(a, mid)) == pytest.approx(45.0, abs=1e-9)
    # -b is the same rotation: slerp must take the short arc, not 270 degrees round.
    mid2 = quat.slerp(a, -b, 0.5)
    assert np.degrees(quat.angle_between(a, mid2)) == pytest.approx(45.0, abs=1e-9)


def test_trs_round_trip():
    t = np.array([[1.0, 2.0, 3.0]])
    r = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_quat()[None]
    s = np.array([[2.0, 2.0, 2.0]])
    t2, r2, s2 = quat.decompose_trs(quat.compose_trs(t, r, s))
    assert np.allclose(t2, t) and np.allclose(s2, s)
    assert np.allclose(np.abs(np.sum(r2 * r, axis=1)), 1.0)


def test_normalize_rejects_zero_quaternion():
    with pytest.raises(ValueError, match="norm"):
        quat.normalize(np.zeros((2, 4)))
