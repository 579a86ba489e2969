"""Arm space: the default walk retargeted onto a heavy-set body swings the upper arms
into the chest's sides (measured in mm against the body's own bind-pose torso); arm
space raises them just enough, only where and when needed, and keeps the swing."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from avatars.animation import motion_set_onto, retarget_onto
from avatars.armspace import ArmSpaceError, _Torso, arm_space
from capture.people import CAST
from motions import forward_kinematics
from motions.defaults import default_clips


@pytest.fixture(scope="module")
def ben():
    """The cast's heavy-set man (exact rig) and the default clips retargeted onto him
    without arm space, and with it."""
    avatar = CAST["ben"].subject(0).to_avatar()
    clips = default_clips(progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = retarget_onto(list(clips.values()), avatar, arm_space=False)
        spaced = retarget_onto(list(clips.values()), avatar)
    return avatar, {c.name: c for c in plain.clips}, {c.name: c for c in spaced.clips}, spaced


def _names(clips):
    return {k.split(" ")[0]: v for k, v in clips.items()}


def test_arms_are_kept_out_of_a_heavy_torso(ben):
    avatar, plain, spaced, result = ben
    plain, spaced = _names(plain), _names(spaced)
    fine = _Torso(avatar, cell=0.008, shoulder_zone=0.08, samples=None)       # every arm vertex, 8 mm grid
    for name in ("walk", "jump"):
        before, _ = fine.depths(plain[name])
        after, _ = fine.depths(spaced[name])
        print(f"\n{name}: arms into the torso (left, right) {np.round(1000 * before.max(0), 1)} mm deep, "
              f"after arm space {np.round(1000 * after.max(0), 1)} mm")
        assert before.max() > 0.010                    # a real problem to solve: over a centimetre
        assert after.max() < 0.002
    added = [a.added_deg for a in result.arm_space]
    assert max(max(a) for a in added) < 15.0            # a few degrees, not a new pose
    # The run keeps its arms bent and clear: nothing changes.
    assert np.allclose(spaced["run"].rotations, plain["run"].rotations)


def test_the_swing_is_kept(ben):
    avatar, plain, spaced, _ = ben
    walk0, walk1 = _names(plain)["walk"], _names(spaced)["walk"]
    names = avatar.skeleton.names
    hand = names.index("leftHand")

    def hand_path(clip):
        g = forward_kinematics(clip.skeleton, clip.rotations, clip.root_translation)
        return g[:, hand, :3, 3] - g[:, 0, :3, 3]                  # from the hips

    p0, p1 = hand_path(walk0), hand_path(walk1)
    swing0, swing1 = np.ptp(p0[:, 2]), np.ptp(p1[:, 2])
    print(f"\nleft hand's swing forward and back: {swing0 * 1000:.0f} -> {swing1 * 1000:.0f} mm; "
          f"out from the side by up to {1000 * (p1[:, 0] - p0[:, 0]).max():.0f} mm")
    assert abs(swing1 - swing0) < 0.01
    assert np.all(p1[:, 0] - p0[:, 0] > -0.002)                   # only ever out, never in
    # Only the upper arms turn.
    changed = np.flatnonzero(np.abs(walk1.rotations - walk0.rotations).max(axis=(0, 2)) > 1e-9)
    assert set(np.array(names)[changed]) <= {"leftUpperArm", "rightUpperArm"}


def test_a_slim_body_needs_less_and_bad_input_is_named():
    ada = CAST["ada"].subject(0).to_avatar()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        clips, figures = motion_set_onto(ada)
    walk = figures["clips"]["walk"]["arm_space"]
    assert max(walk["after_mm"]) < 1.0 and max(walk["added_deg"]) < 10.0
    from avatars.synthetic import tube_avatar

    tube = tube_avatar()
    with pytest.raises(ArmSpaceError, match="humanoid"):
        arm_space(tube, [])
    from motions import Clip

    bent = Clip(tube.skeleton, 30.0, np.broadcast_to(tube.skeleton.rest_rotation, (4,) + tube.skeleton.rest_rotation.shape),
                np.zeros((4, 3)))
    with pytest.raises(ArmSpaceError, match="not on this avatar's skeleton"):
        arm_space(ada, [bent])
