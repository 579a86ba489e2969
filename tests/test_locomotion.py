"""Crowd locomotion: blending by speed with phase matching, root motion consistent
with the ground speed, one-shot jumps, turning within limits."""

from __future__ import annotations

import numpy as np
import pytest

from motions.defaults import default_clips
from motions.kinematics import global_pose
from runtime.animation import IDLE, JUMP, RUN, WALK, LocomotionClips, far_clip, locomotion_weights
from runtime.locomotion import Locomotion, LocomotionError, LocomotionSettings


@pytest.fixture(scope="module")
def clips():
    return LocomotionClips(default_clips())


def test_weights_are_a_partition_and_continuous(clips):
    vw, vr = clips.speeds
    v = np.linspace(0, 1.3 * vr, 2001)
    w = locomotion_weights(v, vw, vr)
    assert np.allclose(w.sum(1), 1.0) and (w >= 0).all()
    assert np.abs(np.diff(w, axis=0)).max() < 0.05          # no jump anywhere along the speed axis
    assert w[0, 0] == 1.0 and w[-1, 2] == 1.0
    i = np.searchsorted(v, vw)
    assert w[i, 1] == pytest.approx(1.0, abs=0.01)


def test_walk_and_run_are_phase_matched(clips):
    """Phase 0 is the left foot's touch-down in both cycles: their contact tables agree
    on which foot is down at the start of each half cycle."""
    c = clips.contact                                          # (2, M + 1, 2)
    assert c[0, 0, 0] == 1 and c[1, 0, 0] == 1                 # left down at phase 0 in both
    half = clips.settings.table_samples // 2
    assert c[0, half + 2, 1] == 1 and c[1, half + 2, 1] == 1   # right down half a cycle later


@pytest.mark.parametrize("speed", [0.5, 0.95, 1.5, 2.5, 3.4])
def test_ground_speed_matches_the_animation(clips, speed):
    """Constant desired speed: the character moves at that speed on average, and the
    distance equals the blended strides times the cycles played (no skating budget)."""
    loco = Locomotion([clips], [0], np.zeros((1, 2)), [0.0])
    loco.speed[:] = speed
    dt = 1 / 60
    start_phase = loco.phase.copy()
    cycles = 0.0
    for _ in range(600):
        cycles += loco.cadence_rate()[0] * dt
        loco.update(dt, np.array([[0.0, speed]]))
    dist = loco.position[0, 1]
    assert dist / 10.0 == pytest.approx(speed, rel=0.02)
    assert abs(loco.position[0, 0]) < 0.015 * dist                # straight (sway, clip drift only)
    w = loco.weights()[0]
    stride = w[WALK] * clips.stride[0, 2] + w[RUN] * clips.stride[1, 2]
    assert dist == pytest.approx(cycles * stride, rel=0.02)
    assert np.mod(start_phase + cycles, 1.0)[0] == pytest.approx(loco.phase[0], abs=1e-6)


def test_blend_pose_follows_weights(clips):
    n = 3
    w = np.zeros((n, 4))
    w[0, IDLE] = w[1, WALK] = w[2, RUN] = 1.0
    rot, root = clips.sample(np.full(n, 0.3), np.full(n, 1.0), np.zeros(n), w)
    walk_t = clips.layer_times([0.3], [1.0], [0.0])[0, WALK]
    ref, _ = clips.in_place[WALK].sample([walk_t], loop=True)
    assert np.abs(np.abs((rot[1] * ref[0]).sum(-1)) - 1).max() < 1e-4
    assert np.all(root[:, [0, 2]] == 0) or np.abs(root[1:, [0, 2]]).max() < 1e-6


def test_jump_is_a_one_shot(clips):
    loco = Locomotion([clips], np.zeros(2, np.int64), np.zeros((2, 2)))
    loco.speed[:] = 1.0
    started = loco.trigger_jump(np.array([True, False]))
    assert started.tolist() == [True, False]
    assert not loco.trigger_jump(np.array([True, False])).any()       # no re-trigger mid-jump
    dt = 1 / 60
    wj = []
    for _ in range(int(clips.jump_duration / dt) + 30):
        loco.update(dt, np.array([[0.0, 1.0], [0.0, 1.0]]))
        wj.append(loco.weights()[:, JUMP])
    wj = np.array(wj)
    assert wj[:, 1].max() == 0
    assert wj[:, 0].max() == pytest.approx(1.0)
    assert np.abs(np.diff(wj[:, 0])).max() < 0.2                     # crossfaded, not popped
    assert loco.jump_time[0] == -1.0 and wj[-1, 0] == 0.0             # over, back to locomotion
    far = far_clip(loco.weights(), clips.band_weights, loco.jump_time >= 0)
    assert far.max() <= len(clips.band_weights)


def test_turning_respects_the_rate_limit(clips):
    s = LocomotionSettings()
    loco = Locomotion([clips], [0], np.zeros((1, 2)), [0.0], s)
    loco.speed[:] = clips.speeds[0]
    dt = 1 / 60
    heads = []
    for _ in range(240):
        loco.update(dt, np.array([[clips.speeds[0], 0.0]]))          # want to go +X: 90 degrees right
        heads.append(loco.heading[0])
    rate = np.abs(np.diff(heads)) / dt
    assert rate.max() <= max(clips.turn_rate, s.turn_rate_idle) + 1e-6
    assert heads[-1] == pytest.approx(np.pi / 2, abs=0.02)


def test_far_bands_match_the_near_blend(clips):
    """A baked band reproduces the CPU blend at its weights (far = near pose)."""
    baked = clips.baked_clips()
    k = 3
    w = clips.band_weights[k]
    ph = np.array([0.1, 0.45, 0.8])
    rot, root = clips.sample(ph, np.zeros(3), np.zeros(3), np.tile(w, (3, 1)))
    band = baked[1 + k]
    rb, _ = band.sample(ph, loop=True)
    _, p1 = global_pose(clips.skeleton, rot.astype(float), root.astype(float))
    _, p2 = global_pose(clips.skeleton, rb, root.astype(float))
    # within 6 cm: the bands are resampled at 48 frames per cycle, and the DeepMimic
    # cycles' one-frame jump (see runtime.animation) is smoothed there
    assert np.abs(p1 - p2).max() < 0.06


def test_bad_input(clips):
    loco = Locomotion([clips], [0], np.zeros((1, 2)))
    with pytest.raises(LocomotionError, match=r"\(1, 2\)"):
        loco.update(0.01, np.zeros((2, 2)))
    with pytest.raises(LocomotionError):
        Locomotion([clips], [3], np.zeros((1, 2)))
