import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from motions import Skeleton, canonical_skeleton, quat
from motions.ik import IKError, dls_ik, knee_pole, rotation_between, solve_two_bone, two_bone_ik
from motions.kinematics import global_pose

LEG = ("leftUpperLeg", "leftLowerLeg", "leftFoot")


def interior_angle(a, b, c):
    u, v = a - b, c - b
    cos = np.sum(u * v, -1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def knee_side(a, b, c, pole):
    """Component of the knee's offset from the hip-ankle line along the pole."""
    axis = (c - a) / np.linalg.norm(c - a, axis=-1, keepdims=True)
    off = (b - a) - np.sum((b - a) * axis, -1, keepdims=True) * axis
    return np.sum(off * pole, -1)


def random_legs(n, seed=0):
    sk = canonical_skeleton()
    rng = np.random.default_rng(seed)
    rot = np.tile(quat.IDENTITY, (n, sk.joint_count, 1))
    rot[:, sk.index["leftUpperLeg"]] = Rotation.from_rotvec(rng.normal(size=(n, 3)) * 0.6).as_quat()
    rot[:, sk.index["leftLowerLeg"]] = Rotation.from_euler("x", rng.uniform(0, 1.8, (n, 1))).as_quat()
    rot[:, sk.index["leftFoot"]] = Rotation.from_rotvec(rng.normal(size=(n, 3)) * 0.3).as_quat()
    root = np.column_stack([rng.normal(0, 0.5, n), np.full(n, 0.93), rng.normal(0, 0.5, n)])
    return sk, rot, root


def test_two_bone_reaches_every_reachable_target_with_the_knee_towards_the_pole():
    sk, rot, root = random_legs(4000)
    grot, gpos = global_pose(sk, rot, root)
    hip = gpos[:, sk.index["leftUpperLeg"]]
    rng = np.random.default_rng(1)
    target = hip + rng.normal(size=(4000, 3)) * 0.45
    pole = knee_pole(sk, grot, gpos, LEG)
    out = two_bone_ik(sk, rot, root, LEG, target, pole)
    assert np.all(np.isfinite(out))
    g2, p2 = global_pose(sk, out, root)
    a, b, c = (p2[:, sk.index[j]] for j in LEG)
    leg = np.linalg.norm(b - a, axis=-1) + np.linalg.norm(c - b, axis=-1)
    d = np.linalg.norm(target - a, axis=-1)
    reachable = (d < 0.99 * leg) & (d > 0.3 * leg)
    assert reachable.mean() > 0.4
    assert np.abs(c - target)[reachable].max() < 1e-9
    assert np.all(knee_side(a, b, c, pole) > 0)
    ang = interior_angle(a, b, c)
    assert ang.min() >= 10.0 - 1e-6 and ang.max() <= 175.0 + 1e-6
    # bones keep their lengths, the foot keeps its world orientation, other joints are untouched
    _, p0 = global_pose(sk, rot, root)
    assert np.allclose(np.linalg.norm(b - a, axis=-1), np.linalg.norm(p0[:, 15] - p0[:, 14], axis=-1))
    assert np.allclose(np.abs(np.sum(g2[:, sk.index["leftFoot"]] * grot[:, sk.index["leftFoot"]], -1)), 1.0)
    untouched = [j for j in range(sk.joint_count) if sk.names[j] not in LEG]
    assert np.array_equal(out[:, untouched], rot[:, untouched])


def test_out_of_reach_targets_get_a_leg_stretched_straight_at_them():
    sk, rot, root = random_legs(500, seed=2)
    _, gpos = global_pose(sk, rot, root)
    hip = gpos[:, sk.index["leftUpperLeg"]]
    rng = np.random.default_rng(3)
    direction = rng.normal(size=(500, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    target = hip + direction * rng.uniform(1.0, 5.0, (500, 1))
    out = two_bone_ik(sk, rot, root, LEG, target)
    _, p2 = global_pose(sk, out, root)
    a, b, c = (p2[:, sk.index[j]] for j in LEG)
    got = (c - a) / np.linalg.norm(c - a, axis=-1, keepdims=True)
    assert np.degrees(np.arccos(np.clip(np.sum(got * direction, -1), -1, 1))).max() < 1e-5
    assert np.allclose(interior_angle(a, b, c), 175.0)          # as straight as allowed, never hyper-extended


def test_stretch_factor_for_far_targets():
    a = np.zeros(3)
    b = np.array([0.0, -0.4, 0.0])
    c = np.array([0.0, -0.8, 0.0])
    pole = np.array([0.0, 0.0, 1.0])
    for dist, want in ((0.5, 1.0), (0.81, 0.81 / 0.8), (0.9, 1.03)):
        *_, ankle, scale = solve_two_bone(a, b, c, [0.0, -dist, 0.0], pole, max_knee_angle=np.pi, stretch=1.03)
        assert scale == pytest.approx(want)
        assert ankle[1] == pytest.approx(-min(dist, 0.8 * 1.03))


@pytest.mark.parametrize("case", ["target-at-hip", "target-at-knee", "zero-pole", "pole-along-leg",
                                  "straight-leg", "folded-leg", "backward-knee", "zero-length-target-dir"])
def test_degenerate_inputs_stay_finite_and_never_reverse(case):
    a = np.array([0.0, 1.0, 0.0])
    b = np.array([0.0, 0.55, 0.05])
    c = np.array([0.0, 0.1, 0.0])
    target = np.array([0.0, 0.3, 0.2])
    pole = np.array([0.0, 0.0, 1.0])
    if case == "target-at-hip":
        target = a.copy()
    elif case == "target-at-knee":
        target = b.copy()
    elif case == "zero-pole":
        pole = np.zeros(3)
    elif case == "pole-along-leg":
        pole = target - a
    elif case == "straight-leg":
        b = np.array([0.0, 0.55, 0.0])
    elif case == "folded-leg":
        c = a + np.array([0.0, 0.0, 0.0001])
    elif case == "backward-knee":
        b = np.array([0.0, 0.55, -0.1])
    elif case == "zero-length-target-dir":
        target, c = a.copy(), a.copy()
    upper, lower, knee, ankle, scale = solve_two_bone(a, b, c, target, pole)
    for x in (upper, lower, knee, ankle, scale):
        assert np.all(np.isfinite(x)), case
    assert np.linalg.norm(upper) == pytest.approx(1.0) and np.linalg.norm(lower) == pytest.approx(1.0)
    ang = interior_angle(a, knee, ankle)
    assert 10.0 - 1e-6 <= ang <= 175.0 + 1e-6
    if case in ("straight-leg", "backward-knee"):
        assert knee_side(a, knee, ankle, pole) > 0
        assert np.allclose(ankle, target)


unit = arrays(np.float64, (3,), elements=st.floats(-1, 1))


@settings(max_examples=200, deadline=None)
@given(unit, unit, unit, arrays(np.float64, (3,), elements=st.floats(-2, 2)), unit)
def test_property_two_bone_never_nan_and_respects_limits(a, b_off, c_off, target, pole):
    b = a + b_off
    c = b + c_off
    upper, lower, knee, ankle, _ = solve_two_bone(a, b, c, target, pole)
    assert all(np.all(np.isfinite(x)) for x in (upper, lower, knee, ankle))
    l1, l2 = np.linalg.norm(b_off), np.linalg.norm(c_off)
    if l1 > 1e-3 and l2 > 1e-3:
        assert np.linalg.norm(knee - a) == pytest.approx(l1, rel=1e-6, abs=1e-9)
        assert np.linalg.norm(ankle - knee) == pytest.approx(l2, rel=1e-6, abs=1e-9)
        ang = interior_angle(a, knee, ankle)
        assert 10.0 - 1e-4 <= ang <= 175.0 + 1e-4
        d = target - a
        pd = pole - np.dot(pole, d) / max(np.dot(d, d), 1e-30) * d
        if np.linalg.norm(d) > 1e-3 and np.linalg.norm(pd) > 1e-3:
            assert knee_side(a, knee, ankle, pole) > -1e-9


def test_weight_blends_from_the_input_to_the_solution():
    sk, rot, root = random_legs(50, seed=4)
    _, gpos = global_pose(sk, rot, root)
    target = gpos[:, sk.index["leftFoot"]] + [0.0, 0.1, 0.15]
    full = two_bone_ik(sk, rot, root, LEG, target)
    none = two_bone_ik(sk, rot, root, LEG, target, weight=np.zeros(50))
    assert np.allclose(none, rot)
    half = two_bone_ik(sk, rot, root, LEG, target, weight=np.full(50, 0.5))
    j = sk.index["leftLowerLeg"]
    assert np.allclose(quat.angle_between(rot[:, j], half[:, j]), quat.angle_between(half[:, j], full[:, j]))


def test_batches_of_any_shape():
    sk, rot, root = random_legs(60, seed=5)
    _, gpos = global_pose(sk, rot, root)
    target = gpos[:, sk.index["leftFoot"]] + [0.05, 0.05, 0.05]
    flat = two_bone_ik(sk, rot, root, LEG, target)
    shaped = two_bone_ik(sk, rot.reshape(6, 10, -1, 4), root.reshape(6, 10, 3), LEG, target.reshape(6, 10, 3))
    assert np.allclose(shaped.reshape(flat.shape), flat)


def test_two_bone_with_a_twist_joint_between_upper_and_middle():
    sk = Skeleton.from_positions(["hip", "thigh", "twist", "knee", "ankle"], [-1, 0, 1, 2, 3],
                                 [[0, 1, 0], [0, 0.9, 0], [0, 0.7, 0], [0, 0.5, 0], [0, 0.1, 0]])
    rng = np.random.default_rng(6)
    rot = Rotation.from_rotvec(rng.normal(size=(100, 5, 3)).reshape(-1, 3) * 0.3).as_quat().reshape(100, 5, 4)
    target = np.array([0.1, 0.3, 0.2]) + rng.normal(size=(100, 3)) * 0.05
    out = two_bone_ik(sk, rot, None, ("thigh", "knee", "ankle"), target)
    _, p = global_pose(sk, out, None)
    assert np.abs(p[:, 4] - target).max() < 1e-9
    assert np.array_equal(out[:, 2], rot[:, 2])                     # the twist joint keeps its rotation


def test_chain_errors():
    sk, rot, root = random_legs(2)
    with pytest.raises(IKError, match="each joint must descend from the one before it"):
        two_bone_ik(sk, rot, root, ("leftLowerLeg", "leftUpperLeg", "leftFoot"), np.zeros((2, 3)))
    with pytest.raises(IKError, match="chain: no joint named 'knee'"):
        two_bone_ik(sk, rot, root, ("leftUpperLeg", "knee", "leftFoot"), np.zeros((2, 3)))
    with pytest.raises(IKError, match="knee angle limits"):
        solve_two_bone(np.zeros(3), np.ones(3), 2 * np.ones(3), np.zeros(3), np.ones(3), min_knee_angle=2.0,
                       max_knee_angle=1.0)


def test_rotation_between_handles_opposite_and_zero_vectors():
    u = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 0], [0.3, 0.4, 0.5]])
    v = np.array([[-2.0, 0, 0], [0, -1.0, 0], [1.0, 0, 0], [0.3, 0.4, 0.5]])
    q = rotation_between(u, v)
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0)
    assert np.allclose(quat.rotate(q[:2], u[:2]), -u[:2])
    assert np.allclose(q[2:], quat.IDENTITY)
    q2 = rotation_between(u[:1], v[:1], fallback_axis=np.array([0.0, 0.0, 1.0]))
    assert np.allclose(np.abs(q2), [0, 0, 1, 0])


# -- damped least squares -------------------------------------------------------------------------


ARM = ["leftShoulder", "leftUpperArm", "leftLowerArm"]


def test_dls_reaches_reachable_targets_for_a_batch():
    sk = canonical_skeleton()
    rng = np.random.default_rng(7)
    n = 300
    rot = np.tile(quat.IDENTITY, (n, sk.joint_count, 1))
    # targets from random poses of the same chain, so every one is reachable
    truth = rot.copy()
    for j in ARM:
        truth[:, sk.index[j]] = Rotation.from_rotvec(rng.normal(size=(n, 3)) * 0.7).as_quat()
    _, p = global_pose(sk, truth, None)
    target = p[:, sk.index["leftHand"]]
    out, err = dls_ik(sk, rot, None, ARM, "leftHand", target, iterations=100, tolerance=1e-5)
    assert np.all(np.isfinite(out))
    _, p2 = global_pose(sk, out, None)
    miss = np.linalg.norm(p2[:, sk.index["leftHand"]] - target, axis=-1)
    assert np.allclose(miss, err)
    assert np.percentile(miss, 95) < 1e-4 and miss.max() < 5e-3
    untouched = [j for j in range(sk.joint_count) if sk.names[j] not in ARM]
    assert np.array_equal(out[:, untouched], rot[:, untouched])


def test_dls_stretches_towards_unreachable_targets_without_nan():
    sk = canonical_skeleton()
    rot = np.tile(quat.IDENTITY, (3, sk.joint_count, 1))        # the arm is straight: a singular start
    _, p = global_pose(sk, rot, None)
    shoulder = p[0, sk.index["leftUpperArm"]]
    target = np.array([shoulder + [3.0, 0.0, 0.0], shoulder + [0.0, 0.0, 2.0], shoulder + [0.0, -3.0, 0.5]])
    out, err = dls_ik(sk, rot, None, ["leftUpperArm", "leftLowerArm"], "leftHand", target, iterations=60)
    assert np.all(np.isfinite(out))
    _, p2 = global_pose(sk, out, None)
    hand = p2[:, sk.index["leftHand"]]
    reach = np.linalg.norm(p[0, sk.index["leftHand"]] - shoulder)
    d = (target - shoulder) / np.linalg.norm(target - shoulder, axis=-1, keepdims=True)
    got = (hand - shoulder) / np.linalg.norm(hand - shoulder, axis=-1, keepdims=True)
    assert np.all(np.sum(got * d, -1) > np.cos(np.radians(3.0)))
    assert np.all(np.linalg.norm(hand - shoulder, axis=-1) > 0.95 * reach)   # nearly straight
    assert np.allclose(err, np.linalg.norm(target - shoulder, axis=-1) - reach, atol=0.03)


def test_dls_caps_each_step_and_damping_slows_it():
    sk = canonical_skeleton()
    rot = np.tile(quat.IDENTITY, (1, sk.joint_count, 1))
    _, p = global_pose(sk, rot, None)
    target = p[:, sk.index["leftHand"]] + [-0.3, 0.4, 0.3]
    chain = ["leftUpperArm", "leftLowerArm"]
    one, _ = dls_ik(sk, rot, None, chain, "leftHand", target, iterations=1, max_step=np.radians(2.0))
    for j in chain:
        assert np.degrees(quat.angle_between(one[0, sk.index[j]], rot[0, sk.index[j]])) <= 2.0 + 1e-9
    _, light = dls_ik(sk, rot, None, chain, "leftHand", target, iterations=3, damping=0.01)
    _, heavy = dls_ik(sk, rot, None, chain, "leftHand", target, iterations=3, damping=1.0)
    assert light[0] < heavy[0]


def test_dls_errors():
    sk = canonical_skeleton()
    rot = np.tile(quat.IDENTITY, (1, sk.joint_count, 1))
    with pytest.raises(IKError, match="joint 'rightUpperArm' is not an ancestor of the effector 'leftHand'"):
        dls_ik(sk, rot, None, ["rightUpperArm"], "leftHand", np.zeros((1, 3)))
    with pytest.raises(IKError, match="damping: must be a non-negative number"):
        dls_ik(sk, rot, None, ["leftUpperArm"], "leftHand", np.zeros((1, 3)), damping=-1.0)
