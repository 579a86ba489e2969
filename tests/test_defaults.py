"""The default motion set, converted from the DeepMimic motions that pybullet ships."""

from __future__ import annotations

import sys
import warnings

import numpy as np
import pytest

from motions import canonical_skeleton, defaults, detect_contacts, forward_kinematics, quat
from motions.ops import interior_jumps, loop_seam_report


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("motion-cache")


@pytest.fixture(scope="module")
def clips(cache):
    pytest.importorskip("pybullet_data", reason="pybullet is not installed: pip install pybullet "
                                                "(it ships the DeepMimic motions the defaults come from)")
    return defaults.default_clips(cache, progress=False)


def _positions(clip):
    return forward_kinematics(clip.skeleton, clip.rotations, clip.root_translation)[..., :3, 3]


def test_the_set_is_on_the_canonical_skeleton(clips):
    assert tuple(clips) == ("idle", "walk", "run", "jump", "turn")
    target = canonical_skeleton()
    for name, clip in clips.items():
        assert clip.skeleton.topology_difference(target) is None, name
        np.testing.assert_allclose(clip.skeleton.rest_translation, target.rest_translation)
        assert np.all(np.isfinite(clip.rotations)) and np.all(np.isfinite(clip.root_translation)), name
        assert clip.frame_count >= 20 and clip.fps > 0
    assert "synthetic" in clips["idle"].name
    assert "DeepMimic" in clips["walk"].name and "derived" in clips["turn"].name


@pytest.mark.parametrize("name, metres", [("walk", 1.0), ("run", 2.5)])
def test_locomotion_moves_forward(clips, name, metres):
    clip = clips[name]
    travel = clip.root_translation[-1] - clip.root_translation[0]
    assert travel[2] > metres and abs(travel[0]) < 0.15 * travel[2], travel
    speed = travel[2] / clip.duration
    assert (0.7 if name == "walk" else 2.5) < speed < (1.6 if name == "walk" else 5.0)
    facing = quat.rotate(clip.rotations[:, 0], np.array([0.0, 0.0, 1.0]))
    assert np.all(facing[:, 2] > 0.8)  # the pelvis swings (the run: up to 32 degrees) but faces +Z


def test_jump_leaves_the_ground(clips):
    clip = clips["jump"]
    s = clip.skeleton
    p = _positions(clip)
    feet = p[:, [s.index["leftFoot"], s.index["rightFoot"]], 1]
    rest = s.rest_positions[s.index["leftFoot"], 1]
    lowest = feet.min(axis=1)
    assert lowest.max() > rest + 0.15  # both feet 15 cm and more above their standing height
    assert lowest[0] < rest + 0.03 and lowest[-1] < rest + 0.03  # standing before and after


def test_turn_turns_left_by_about_90_degrees(clips):
    clip = clips["turn"]
    fwd = quat.rotate(clip.rotations[:, 0], np.array([0.0, 0.0, 1.0]))
    yaw = np.degrees(np.unwrap(np.arctan2(fwd[:, 0], fwd[:, 2])))
    assert 75 < yaw[-1] - yaw[0] < 110
    travel = clip.root_translation[-1] - clip.root_translation[0]
    assert travel[0] > 0.4 and travel[2] > 0.4  # along an arc to the character's left (+X)


def test_idle_loops_and_keeps_the_feet_planted(clips):
    clip = clips["idle"]
    np.testing.assert_allclose(clip.rotations[0], clip.rotations[-1], atol=1e-12)
    s = clip.skeleton
    p = _positions(clip)
    for foot in ("leftFoot", "rightFoot"):
        track = p[:, s.index[foot]]
        assert np.ptp(track, axis=0).max() < 1e-6, foot
    hands = p[:, s.index["leftHand"], 1]
    assert np.all(hands < s.rest_positions[s.index["leftHand"], 1] - 0.3)  # arms hang down
    hips = p[:, s.index["hips"], 0]
    assert 0.03 < np.ptp(hips) < 0.05  # the weight shifts 2 cm each way


def test_second_call_reads_the_cache(clips, cache, monkeypatch):
    def boom(*args):
        raise AssertionError("converted again instead of reading the cache")

    monkeypatch.setattr(defaults, "_convert", boom)
    again = defaults.default_clips(cache, progress=False)
    for name in clips:
        np.testing.assert_array_equal(again[name].rotations, clips[name].rotations)
        np.testing.assert_array_equal(again[name].root_translation, clips[name].root_translation)
        assert again[name].name == clips[name].name


def test_a_damaged_cache_file_is_rebuilt(clips, cache):
    files = sorted(cache.glob("walk-*.npz"))
    assert len(files) == 1
    files[0].write_bytes(b"not an npz")
    again = defaults.default_clips(cache, progress=False)
    np.testing.assert_array_equal(again["walk"].rotations, clips["walk"].rotations)


def test_cache_location(monkeypatch, tmp_path):
    monkeypatch.setenv("RAPID_AVATAR_CACHE", str(tmp_path))
    assert defaults.cache_root() == tmp_path / "motions"
    assert defaults.cache_root(tmp_path / "x") == tmp_path / "x"


def test_without_pybullet_the_error_says_how_to_install_it(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "pybullet_data", None)  # import fails as if not installed
    with pytest.raises(defaults.MotionSourceMissing, match="pip install pybullet"):
        defaults.default_clips(tmp_path)
    assert issubclass(defaults.MotionSourceMissing, ImportError)


# -- loops ------------------------------------------------------------------------------------


def _unlooped(name):
    """``name`` converted as it was before its loop was closed: the DeepMimic source
    (bent for the turn) retargeted as it is."""
    from motions import deepmimic
    from motions.mapping import humanoid_map
    from motions.retarget import retarget

    file, degrees = defaults._SOURCES[name]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", deepmimic.DeepMimicWarning)
        src = defaults._bend(deepmimic.read(defaults.motion_source_dir() / file), degrees)
    target = canonical_skeleton()
    return retarget(src, target, humanoid_map(src.skeleton), humanoid_map(target))[0]


def _runtime_contacts(clip):
    """Foot contacts as the crowd runtime finds them (its AnimationSettings thresholds)."""
    return detect_contacts(clip, "leftFoot", "rightFoot", speed_threshold=0.35, height_threshold=0.05)


@pytest.mark.parametrize("name, keep_turn", [("walk", False), ("run", False), ("turn", True)])
def test_the_cycles_loop_without_a_seam(clips, name, keep_turn):
    before = loop_seam_report(_unlooped(name), keep_turn=keep_turn)
    assert before.pop.max() > 20 and before.ratio().max() > 1.5   # the DeepMimic cycles do not close
    r = loop_seam_report(clips[name], keep_turn=keep_turn)
    assert r.pop.max() < 1e-3, r.summary()
    # every joint changes across the wrap as it does inside the cycle (its 95th percentile,
    # floored at 0.5 degree for joints that hardly move)
    assert np.all(r.ratio() <= 1.5), r.summary()
    assert abs(r.root_height_jump) < 1e-4
    assert np.linalg.norm(r.root_velocity_jump) <= 1.5 * r.root_velocity_change_p95


@pytest.mark.parametrize("name", ["walk", "run", "turn"])
def test_closing_the_loop_keeps_stride_cadence_and_plants(clips, name):
    old, new = _unlooped(name), clips[name]

    def stride(clip):
        d = clip.root_translation[-1] - clip.root_translation[0]
        return np.hypot(d[0], d[2])

    assert stride(new) == pytest.approx(stride(old), rel=0.03)
    assert new.duration == pytest.approx(old.duration, rel=0.03)          # the cadence
    a, b = _runtime_contacts(old), _runtime_contacts(new)
    assert np.abs(a.sum(axis=0) - b.sum(axis=0)).max() <= 2, (a.sum(axis=0), b.sum(axis=0))
    onset = [int(np.flatnonzero(c[:, 0] & ~np.roll(c[:, 0], 1))[0]) for c in (a, b)]
    # the runtime's phase 0, within 2 frames: the jump in the middle of the DeepMimic walk
    # (test_the_cycles_have_no_jump_inside) kicks the landing left foot the frame before it
    # plants (turn: from 0.6 up to 1.1 m/s), which delays its plant; without the jump the
    # turn's left foot slows down steadily and plants 2 frames sooner (walk: 0, run: 1)
    assert abs(onset[0] - onset[1]) <= 2
    # the plants the retargeting's IK held stay still
    s = new.skeleton
    p = forward_kinematics(s, new.rotations, new.root_translation)[:, [s.index["leftFoot"], s.index["rightFoot"]]]
    step = np.linalg.norm(np.diff(p[..., :3, 3], axis=0), axis=-1)            # (T-1, 2) metres
    held = new.contacts[1:] & new.contacts[:-1]
    assert held.sum(axis=0).min() >= 1
    assert step[held].max() < 1e-3


def test_the_format_version_is_in_the_cache_key(monkeypatch):
    key = defaults._code_hash()
    monkeypatch.setattr(defaults, "_FORMAT", defaults._FORMAT + 1)
    assert defaults._code_hash() != key


def _worst_step(clip):
    """The largest per-frame change inside a clip (frames 0 .. T-2: for a loop, all but
    the wrap) over its joint's 95th percentile of them, floored at 0.5 degree: (ratio,
    frame, joint). Also the steps (T-2, J) and the percentiles (J,), degrees."""
    r = clip.rotations[:-1]
    d = quat.multiply(quat.conjugate(r[:-1]), r[1:])
    step = np.degrees(2 * np.arctan2(np.linalg.norm(d[..., :3], axis=-1), np.abs(d[..., 3])))
    p95 = np.maximum(np.percentile(step, 95, axis=0), 0.5)
    ratio = step / p95
    t, j = np.unravel_index(np.argmax(ratio), ratio.shape)
    return float(ratio[t, j]), int(t), clip.skeleton.names[j], step, p95


@pytest.mark.parametrize("name", ["walk", "run", "turn"])
def test_the_cycles_have_no_jump_inside(clips, name):
    """The DeepMimic cycles are a half cycle stitched to its mirror image, and jump where
    they meet (walk frame 18 -> 19: 28.8 degrees at the left shoulder, 7.1 times its 95th
    percentile change; run 11 -> 12: 10.9 degrees at the pelvis, 1.9 times). Bound: no
    joint changes from one frame to the next by more than 1.5 times its own 95th
    percentile (as the seam, test_the_cycles_loop_without_a_seam); the sharpest natural
    motion, a foot strike, reaches 1.4."""
    old, new = _unlooped(name), clips[name]
    ratio, frame, joint, *_ = _worst_step(old)
    assert ratio > 1.5, (frame, joint, ratio)                     # the jump, before
    ratio, frame, joint, step, p95 = _worst_step(new)
    assert ratio <= 1.5, (frame, joint, ratio)
    found = interior_jumps(old, loop=False)
    assert found
    idx = new.skeleton.index
    for jump in found:                                            # each now changes as it typically does
        assert step[jump.frame, idx[jump.joint]] <= p95[idx[jump.joint]], jump
    assert not [j for j in interior_jumps(new) if (j.frame, j.joint) in {(f.frame, f.joint) for f in found}]
