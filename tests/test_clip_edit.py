"""Clip editing on import (motions.editing): trim, mirror, loop, in place, measured on
real motion capture (CMU's walk) and on the default set."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from motions import ClipError, bvh, canonical_skeleton
from motions.contacts import detect_contacts
from motions.editing import ClipEdit, edit_clip, parse_trim
from motions.kinematics import global_pose
from motions.mapping import humanoid_map
from motions.ops import loop_seam_report
from motions.retarget import RetargetSettings

CMU_SCALE = 0.056444


@pytest.fixture(scope="module")
def walk(shared_data):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return bvh.read(shared_data / "bvh" / "cmu" / "cmu_02_walk.bvh", scale=CMU_SCALE)


def _positions(clip):
    return global_pose(clip.skeleton, clip.rotations, clip.root_translation)[1]


def _planted_slide(clip) -> np.ndarray:
    """Metres each foot moves from frame to frame while planted in both frames."""
    bones = humanoid_map(clip.skeleton)
    feet = [clip.skeleton.index[bones[k]] for k in ("leftFoot", "rightFoot")]
    plants = detect_contacts(clip, *feet, settings=RetargetSettings().contacts)
    step = np.linalg.norm(np.diff(_positions(clip)[:, feet], axis=0), axis=-1)
    return step[plants[1:] & plants[:-1]]


def test_trim_keeps_the_frames_asked_for(walk):
    out, rep = edit_clip(walk, ClipEdit(trim=(0.5, 2.0)))
    assert (rep.frames_in, rep.frames_out) == (344, 181) and out.frame_count == 181
    assert (rep.start_s, rep.end_s) == (0.5, 2.0)
    np.testing.assert_array_equal(out.rotations, walk.rotations[60:241])
    np.testing.assert_array_equal(out.root_translation, walk.root_translation[60:241])
    assert edit_clip(walk, ClipEdit(trim=(None, 1.0)))[0].frame_count == 121
    assert edit_clip(walk, ClipEdit(trim=(2.0, None)))[0].frame_count == 344 - 240
    with pytest.raises(ClipError, match=r"end \(3 s\) is beyond the clip's last frame at 2.858 s"):
        edit_clip(walk, ClipEdit(trim=(0.5, 3.0)))
    with pytest.raises(ClipError, match="start"):
        edit_clip(walk, ClipEdit(trim=(5.0, None)))
    with pytest.raises(ClipError, match="fewer than 2 frames"):
        edit_clip(walk, ClipEdit(trim=(1.0, 1.001)))


@pytest.mark.parametrize("text,expected", [("1.5:4", (1.5, 4.0)), (":4", (None, 4.0)),
                                           ("2:", (2.0, None)), (" 0 : 1 ", (0.0, 1.0))])
def test_parse_trim(text, expected):
    assert parse_trim(text) == expected


@pytest.mark.parametrize("text,problem", [("4:1", "must come after"), ("a:2", "not a number"),
                                          ("2", "START:END"), ("-1:2", ">= 0"), ("1:2:3", "START:END"),
                                          ("nan:2", ">= 0")])
def test_bad_trim(text, problem):
    with pytest.raises(ClipError, match=problem):
        parse_trim(text)


def test_a_loop_of_real_walking_is_seamless_and_keeps_its_plants(walk):
    # Two seconds of CMU's walk, cut anywhere: the wrap jumps 39 degrees (a shoulder)
    # until the loop moves the cut to matching frames and closes the residual where no
    # planted foot moves.
    piece, _ = edit_clip(walk, ClipEdit(trim=(0.5, 2.5)))
    out, rep = edit_clip(walk, ClipEdit(trim=(0.5, 2.5), loop=True))
    assert rep.seam_before_deg > 30 and rep.seam_after_deg < 1e-6 and rep.feet_planted
    assert rep.turn_kept_deg == 0.0
    seam = loop_seam_report(out)
    assert seam.pop.max() < 1e-6
    assert (seam.seam_step <= 1.5 * seam.step_p95 + 0.5).all()      # the wrap plays like any frame
    assert 0.5 <= rep.start_s and rep.end_s <= 2.5 and out.frame_count >= 0.7 * piece.frame_count
    # Planted feet slide no more than in the take itself, over the same frames (the
    # residual went where no planted foot moves): 1.4 vs 1.2 mm a frame on average.
    first = int(round(rep.start_s * walk.fps))
    original = walk.slice(first, first + out.frame_count)
    ours, theirs = _planted_slide(out), _planted_slide(original)
    assert ours.mean() <= theirs.mean() + 0.5e-3, (ours.mean(), theirs.mean())
    assert np.percentile(ours, 95) <= np.percentile(theirs, 95) + 1e-3
    # Without the search the loop still closes, on the frames given.
    exact, rep0 = edit_clip(walk, ClipEdit(trim=(0.5, 2.5), loop=True, loop_search=0.0))
    assert exact.frame_count == piece.frame_count and rep0.seam_after_deg < 1e-6


def test_in_place_removes_only_the_travel(walk):
    out, rep = edit_clip(walk, ClipEdit(in_place=True))
    root = walk.root_translation
    assert rep.travel_removed_m == pytest.approx(np.linalg.norm(root[-1, [0, 2]] - root[0, [0, 2]]))
    assert rep.travel_removed_m > 2.0                                  # CMU 02: about 2.3 m
    assert np.ptp(out.root_translation[:, [0, 2]], axis=0).max() == 0.0
    np.testing.assert_array_equal(out.root_translation[:, 1], root[:, 1])
    np.testing.assert_array_equal(out.rotations, walk.rotations)
    # Every joint moves as before, less the root's ground travel.
    shift = (root - root[0]) * [1.0, 0.0, 1.0]
    np.testing.assert_allclose(_positions(out), _positions(walk) - shift[:, None], atol=1e-9)


def test_mirror_then_loop_in_place_composes_in_order(walk):
    out, rep = edit_clip(walk, ClipEdit(trim=(0.5, 2.5), mirror=True, loop=True, in_place=True,
                                        name="walk-left"))
    assert out.name == "walk-left" and rep.mirrored and rep.seam_after_deg < 1e-6
    assert np.ptp(out.root_translation[:, [0, 2]], axis=0).max() == 0.0
    mirrored_piece, _ = edit_clip(walk, ClipEdit(trim=(0.5, 2.5), mirror=True))
    left = walk.skeleton.index[humanoid_map(walk.skeleton)["leftFoot"]]
    right = walk.skeleton.index[humanoid_map(walk.skeleton)["rightFoot"]]
    # mirrored: the left foot goes where the right went, reflected in x (within the
    # asymmetry of CMU's own skeleton, whose legs differ by millimetres)
    rest = walk.skeleton.rest_positions
    asymmetry = np.linalg.norm(rest[left] * [-1, 1, 1] - rest[right])
    p, q = _positions(mirrored_piece), _positions(walk.slice(60, 301))
    off = np.linalg.norm(p[:, left] * [-1, 1, 1] - q[:, right], axis=-1)
    assert off.max() < 2 * asymmetry + 1e-3, (off.max(), asymmetry)
    assert np.linalg.norm(p[:, left] - q[:, left], axis=-1).max() > 0.1  # and it did change
    assert "mirrored" in rep.summary() and "looped" in rep.summary() and "in place" in rep.summary()


def test_a_turning_loop_keeps_its_turn():
    # The default set's turn bends a walk onto a 90 degree arc: looping it must not
    # straighten it.
    pytest.importorskip("pybullet_data")
    from motions.defaults import default_clips

    turn = default_clips()["turn"]
    out, rep = edit_clip(turn, ClipEdit(loop=True))
    assert rep.turn_kept_deg == pytest.approx(90.0, abs=5.0)
    assert loop_seam_report(out, keep_turn=True).pop.max() < 1e-6


def test_a_skeleton_without_feet_loops_evenly():
    from motions import Clip, Skeleton, quat

    sk = Skeleton(["a", "b"], [-1, 0], [[0, 1, 0], [0, 0.5, 0]], np.tile(quat.IDENTITY, (2, 1)))
    angles = np.linspace(0, 1.0, 20)
    rot = np.tile(quat.IDENTITY, (20, 2, 1))
    rot[:, 1] = np.stack([np.sin(angles / 2), 0 * angles, 0 * angles, np.cos(angles / 2)], axis=-1)
    clip = Clip(sk, 30.0, rot, np.zeros((20, 3)), name="swing")
    out, rep = edit_clip(clip, ClipEdit(loop=True, loop_search=0.0))
    assert rep.feet_planted is False and rep.seam_after_deg < 1e-6
    assert "feet not found" in rep.summary()
    with pytest.raises(ClipError, match="at least 4 frames"):
        edit_clip(clip.slice(0, 3), ClipEdit(loop=True))
    assert canonical_skeleton().joint_count > 2
