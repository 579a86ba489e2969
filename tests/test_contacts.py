import numpy as np
import pytest

from motions import Clip, canonical_skeleton, quat
from motions.contacts import (
    ContactError,
    ContactSettings,
    contact_runs,
    detect_contacts,
    gait_statistics,
    schmitt,
)
from motions.ik import two_bone_ik

LEGS = (("leftUpperLeg", "leftLowerLeg", "leftFoot"), ("rightUpperLeg", "rightLowerLeg", "rightFoot"))


def planted_walk(seconds=4.0, fps=60.0, cycle=1.0, stance=0.6, speed=1.0, lift=0.12):
    """A walk on the canonical skeleton whose ankles follow prescribed paths (solved
    with leg IK): each foot is fixed during ``stance`` of each gait cycle and swings on
    a smooth arc to its next plant. Returns the clip and the true (T, 2) contacts."""
    sk = canonical_skeleton()
    t = np.arange(int(seconds * fps)) / fps
    n = len(t)
    ankle_h = sk.rest_positions[sk.index["leftFoot"], 1]
    truth = np.zeros((n, 2), bool)
    targets = np.zeros((n, 2, 3))
    stride = speed * cycle
    for f, (offset, x) in enumerate(((0.0, 0.1), (0.5, -0.1))):
        phase = (t / cycle + offset) % 1.0
        k = np.floor(t / cycle + offset)                 # cycle index
        in_stance = phase < stance
        truth[:, f] = in_stance
        z_plant = (k + 0.5 * stance) * stride - offset * stride      # mid-stance under the hips
        s = np.clip((phase - stance) / (1 - stance), 0, 1)
        ease = 0.5 - 0.5 * np.cos(np.pi * s)
        z = np.where(in_stance, z_plant, z_plant + ease * stride)
        y = ankle_h + np.where(in_stance, 0.0, lift * np.sin(np.pi * s))
        targets[:, f] = np.column_stack([np.full(n, x), y, z])
    rot = np.tile(quat.IDENTITY, (n, sk.joint_count, 1))
    root = np.column_stack([np.zeros(n), np.full(n, sk.rest_positions[0, 1] - 0.1), speed * t])
    for f, leg in enumerate(LEGS):
        rot = two_bone_ik(sk, rot, root, leg, targets[:, f], pole=np.array([0.0, 0.0, 1.0]))
    return Clip(sk, fps, rot, root, name="planted-walk"), truth


def test_contacts_of_a_prescribed_walk_match_the_truth():
    clip, truth = planted_walk()
    c = detect_contacts(clip, "leftFoot", "rightFoot", toes=("leftToes", "rightToes"))
    assert c.shape == truth.shape and c.dtype == bool
    assert (c == truth).mean() > 0.95
    runs, true_runs = contact_runs(c), contact_runs(truth)
    assert [len(r) for r in runs] == [len(r) for r in true_runs]
    for got, want in zip(runs, true_runs):
        for (a, b), (a0, b0) in zip(got, want):
            assert abs(a - a0) <= 3 and abs(b - b0) <= 4          # frames at 60 fps
    g = gait_statistics(c, clip.fps)
    assert g.cadence == pytest.approx(120.0, abs=3.0)
    assert np.allclose(g.stance_ratio, 0.6, atol=0.05)
    assert np.allclose(g.cycle, 1.0, atol=0.02)


def test_contacts_do_not_depend_on_the_floor_height():
    clip, _ = planted_walk(seconds=2.0)
    lifted = clip.replace(root_translation=clip.root_translation + [0.0, 1.7, 0.0])
    a = detect_contacts(clip, "leftFoot", "rightFoot")
    b = detect_contacts(lifted, "leftFoot", "rightFoot")
    assert np.array_equal(a, b)


def test_hysteresis_stops_flicker_on_noisy_capture():
    clip, truth = planted_walk()
    rng = np.random.default_rng(0)
    noisy = clip.replace(root_translation=clip.root_translation + rng.normal(0, 0.004, clip.root_translation.shape))
    jumpy = detect_contacts(noisy, "leftFoot", "rightFoot", hysteresis=0.0, min_duration=0.0)
    steady = detect_contacts(noisy, "leftFoot", "rightFoot")
    n_true = [len(r) for r in contact_runs(truth)]
    assert [len(r) for r in contact_runs(steady)] == n_true
    assert sum(len(r) for r in contact_runs(jumpy)) > sum(n_true)
    assert (steady == truth).mean() > 0.93


def test_schmitt_trigger():
    enter = np.array([0, 1, 0, 0, 0, 0, 1, 1, 0, 0], bool)
    leave = np.array([1, 0, 0, 0, 1, 0, 0, 1, 0, 1], bool)
    assert schmitt(enter, leave).astype(int).tolist() == [0, 1, 1, 1, 0, 0, 1, 0, 0, 0]


def test_cmu_walk_has_human_cadence_and_stance(shared_data):
    from motions import bvh

    clip = bvh.read(shared_data / "bvh/cmu/cmu_02_walk.bvh", scale=0.056444).slice(1)  # frame 0: T-pose
    c = detect_contacts(clip, "LeftFoot", "RightFoot", toes=("LeftToeBase", "RightToeBase"))
    g = gait_statistics(c, clip.fps)
    # human walking: cadence about 100-120 steps/min, stance about 60 % of the cycle
    assert 95 <= g.cadence <= 125, g
    assert np.all((g.stance_ratio > 0.55) & (g.stance_ratio < 0.67)), g
    assert np.all((g.cycle > 0.9) & (g.cycle < 1.3)), g
    # ankles alone: heel strike to heel off, a shorter plant
    ankles = detect_contacts(clip, "LeftFoot", "RightFoot")
    assert ankles.sum() < c.sum() and np.all(c[ankles])


def test_contact_settings_and_joint_errors():
    clip, _ = planted_walk(seconds=1.0)
    with pytest.raises(ContactError, match="left_foot: no joint named 'LeftFoot' in the skeleton"):
        detect_contacts(clip, "LeftFoot", "rightFoot")
    with pytest.raises(ContactError, match=r"right_foot: joint index 99 out of range \(0..21\)"):
        detect_contacts(clip, 0, 99)
    with pytest.raises(ContactError, match="speed_threshold: must be a positive number, got -1"):
        detect_contacts(clip, "leftFoot", "rightFoot", speed_threshold=-1)
    with pytest.raises(ContactError, match="toes: expected"):
        detect_contacts(clip, "leftFoot", "rightFoot", toes=("leftToes",))
    with pytest.raises(ContactError, match="floor_percentile"):
        ContactSettings(floor_percentile=80)
