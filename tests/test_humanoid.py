import numpy as np
import pytest

from motions.humanoid import (
    CANONICAL_BONES,
    REQUIRED_BONES,
    VRM_BONES,
    canonical_skeleton,
    mirror_name,
)


def test_canonical_skeleton_follows_vrm_t_pose():
    s = canonical_skeleton(1.75)
    assert s.names == tuple(b for b, _ in CANONICAL_BONES)
    assert REQUIRED_BONES <= set(s.names) and set(s.names) <= set(VRM_BONES)
    p = dict(zip(s.names, s.rest_positions))
    # faces +Z, left is +X, X-symmetric, arms along X parallel to the ground
    for n in s.names:
        assert np.allclose(p[mirror_name(n)] * [-1, 1, 1], p[n])
    assert p["leftHand"][0] > p["leftUpperArm"][0] > 0
    assert p["leftHand"][1] == pytest.approx(p["leftUpperArm"][1])
    assert p["leftToes"][2] > p["leftFoot"][2]
    # arm span (hand joints plus hands) about the height; feet near the floor
    assert 2 * p["leftHand"][0] == pytest.approx(0.844 * 1.75, abs=1e-9)
    assert 0 < p["leftFoot"][1] < 0.1
    assert np.allclose(s.rest_rotation, [0, 0, 0, 1])


def test_canonical_skeleton_scales_and_is_cached():
    a, b = canonical_skeleton(1.5), canonical_skeleton(2.0)
    assert np.allclose(a.rest_positions / 1.5, b.rest_positions / 2.0)
    assert canonical_skeleton(1.5) is a
    with pytest.raises(ValueError, match="height must be a positive"):
        canonical_skeleton(-1.0)
