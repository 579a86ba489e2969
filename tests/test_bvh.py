"""BVH read/write: exact round trips on the CMU and fair1 files, forward kinematics
against an independent scipy reference, malformed files, format variants."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from motions import bvh, forward_kinematics, quat
from motions.bvh import BvhError, BvhWarning

CMU_SCALE = 0.0254 / 0.45  # metres per CMU ASF unit (1/0.45 inch)


def _files(shared_data):
    files = sorted((shared_data / "bvh").rglob("*.bvh"))
    assert len(files) >= 5, f"expected the CMU and fair1 BVH files under {shared_data / 'bvh'}"
    return files


def _up(path) -> str:
    return "z" if "fair1" in path.name else "y"


def _positions(clip):
    return forward_kinematics(clip.skeleton, clip.rotations, clip.root_translation)[..., :3, 3]


# ----------------------------------------------------------------------------- round trips


def test_raw_round_trip_is_exact_for_every_file(shared_data, tmp_path):
    for path in _files(shared_data):
        with warnings.catch_warnings():
            warnings.simplefilter("error", BvhWarning)  # the shipped files are consistent
            raw = bvh.read_raw(path)
        out = bvh.write(tmp_path / path.name, raw)
        back = bvh.read_raw(out)
        assert back.names == raw.names, path.name
        assert [j.parent for j in back.joints] == [j.parent for j in raw.joints]
        assert [j.channels for j in back.joints] == [j.channels for j in raw.joints]
        for a, b in zip(raw.joints, back.joints):
            np.testing.assert_allclose(b.offset, a.offset, atol=1e-5, rtol=0, err_msg=f"{path.name} {a.name}")
            assert len(a.end_sites) == len(b.end_sites)
            for ea, eb in zip(a.end_sites, b.end_sites):
                np.testing.assert_allclose(eb, ea, atol=1e-5, rtol=0)
        assert back.motion.shape == raw.motion.shape
        np.testing.assert_allclose(back.motion, raw.motion, atol=1e-5, rtol=0, err_msg=path.name)
        assert back.frame_time == pytest.approx(raw.frame_time, rel=1e-9)


def test_clip_round_trip_reproduces_the_motion(shared_data, tmp_path):
    """read -> Clip -> write (the file's channel layout) -> read: same channel values
    (Euler angles re-derived from quaternions) and the same joint positions."""
    for path in _files(shared_data):
        up = _up(path)
        raw = bvh.read_raw(path)
        clip = raw.to_clip(scale=CMU_SCALE, up=up)
        out = bvh.write(tmp_path / path.name, clip, template=raw, scale=CMU_SCALE, up=up)
        back_raw = bvh.read_raw(out)
        diff = back_raw.motion - raw.motion
        rot = np.concatenate([[c.endswith("rotation") for c in j.channels] for j in raw.joints])
        diff[:, rot] = (diff[:, rot] + 180.0) % 360.0 - 180.0  # the same angle, maybe unwrapped differently
        np.testing.assert_allclose(diff, 0.0, atol=1e-5, err_msg=path.name)
        back = bvh.read(out, scale=CMU_SCALE, up=up)
        np.testing.assert_allclose(_positions(back), _positions(clip), atol=1e-6, rtol=0)
        assert back.fps == clip.fps


def test_clip_written_in_another_rotation_order_keeps_the_pose(shared_data, tmp_path):
    path = shared_data / "bvh" / "cmu" / "cmu_02_walk.bvh"
    clip = bvh.read(path, scale=CMU_SCALE)
    for order in ("XYZ", "YXZ", "ZXY"):
        out = bvh.write(tmp_path / f"walk_{order}.bvh", clip, order=order, scale=CMU_SCALE)
        raw = bvh.read_raw(out)
        assert raw.joints[1].channels == tuple(f"{a}rotation" for a in order)
        back = bvh.read(out, scale=CMU_SCALE)
        np.testing.assert_allclose(_positions(back), _positions(clip), atol=1e-6, rtol=0)
        # quaternions agree up to sign
        d = np.abs(np.sum(back.rotations * clip.rotations, axis=-1))
        assert np.all(d > 1 - 1e-9)


def test_gltf_clip_written_as_bvh_plays_the_same(shared_data):
    """A glTF skeleton (not depth-first, rest rotations not identity) survives BVH."""
    from avatars import gltf  # tests may use avatars; motions never does

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        clip = gltf.read(shared_data / "gltf" / "CesiumMan.glb")[1][0]
    back = bvh.read(bvh.dumps(clip, precision=9))
    assert back.skeleton.names != clip.skeleton.names  # written depth-first
    order = [back.skeleton.index[n] for n in clip.skeleton.names]
    np.testing.assert_allclose(_positions(back)[:, order], _positions(clip), atol=1e-7, rtol=0)
    assert back.fps == clip.fps


# ----------------------------------------------------------------------------- FK reference


def _reference_positions(raw, scale):
    """World joint positions by straight 4x4 products, rotations from scipy's
    intrinsic Euler angles in each joint's channel order."""
    t = raw.frame_count
    world = []
    for k, joint in enumerate(raw.joints):
        values = raw.channel_values(k)
        order = "".join(c[0] for c in joint.channels if c.endswith("rotation"))
        angles = values[:, [i for i, c in enumerate(joint.channels) if c.endswith("rotation")]]
        local = np.tile(np.eye(4), (t, 1, 1))
        if order:
            local[:, :3, :3] = Rotation.from_euler(order, angles, degrees=True).as_matrix()
        trans = np.tile(joint.offset * scale, (t, 1))
        if joint.parent < 0:
            for i, c in enumerate(joint.channels):
                if c.endswith("position"):
                    trans[:, "XYZ".index(c[0])] = values[:, i] * scale
        local[:, :3, 3] = trans
        world.append(local if joint.parent < 0 else world[joint.parent] @ local)
    return np.stack(world, axis=1)[..., :3, 3]


@pytest.mark.parametrize("name", ["cmu/cmu_02_walk.bvh", "cmu/cmu_131_01_start_walk_stop.bvh",
                                  "other/fair1_jumping.bvh"])
def test_fk_matches_an_independent_reference(shared_data, name):
    raw = bvh.read_raw(shared_data / "bvh" / name)
    clip = raw.to_clip(scale=CMU_SCALE)
    expected = _reference_positions(raw, CMU_SCALE)
    np.testing.assert_allclose(_positions(clip), expected, atol=1e-6, rtol=0)


def test_z_up_file_stands_along_plus_y(shared_data):
    path = shared_data / "bvh" / "other" / "fair1_jumping.bvh"
    clip = bvh.read(path, scale=0.05, up="z")
    s = clip.skeleton
    rest = s.rest_positions
    hips, head = s.index["Hips"], s.index["Head"]
    assert rest[head, 1] - rest[hips, 1] > 0.4  # head ~0.7 m above the hips in the rest pose
    p = _positions(clip)
    assert np.all(p[:, head, 1] > p[:, hips, 1] + 0.2)  # and in every frame of the jump
    toe, foot = s.index["LeftToeBase"], s.index["LeftFoot"]
    assert rest[toe, 2] - rest[foot, 2] > 0.1  # Z-up file faces -Y: after conversion toes point +Z
    assert rest[s.index["LeftUpLeg"], 0] > 0  # its left is +X
    lying = bvh.read(path, scale=0.05, up="y")
    assert abs(lying.skeleton.rest_positions[head, 1]) < 0.1  # read as Y-up it lies flat


def test_frame_rate_and_override(shared_data):
    path = shared_data / "bvh" / "cmu" / "cmu_02_03_run_asfnames.bvh"
    assert bvh.read(path).fps == pytest.approx(30.0, rel=1e-4)  # the header's (wrong) rate
    clip = bvh.read(path, fps=120)
    assert clip.fps == 120 and clip.duration == pytest.approx(172 / 120)
    assert bvh.read(shared_data / "bvh" / "cmu" / "cmu_02_walk.bvh").fps == 120.0  # .0083333 s
    assert clip.name == "cmu_02_03_run_asfnames"


# ----------------------------------------------------------------------------- small texts

TINY = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Leg
  {
    OFFSET 1 -2 0.5
    CHANNELS 3 Yrotation Xrotation Zrotation
    End Site
    {
      OFFSET 0 -3 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.04
0 10 0 10 20 30 5 -15 25
1 10 0 20 40 60 10 -30 50
2 10 0 30 60 90 15 -45 75
"""


def test_tiny_file_values_and_rotation_order():
    raw = bvh.loads(TINY)
    assert raw.names == ("Hips", "Leg") and raw.frame_count == 3 and raw.channel_count == 9
    assert raw.joints[1].rotation_order == "YXZ"
    np.testing.assert_allclose(raw.joints[1].end_sites[0], [0, -3, 0])
    clip = raw.to_clip(scale=0.5)
    assert clip.fps == 25.0
    np.testing.assert_allclose(clip.root_translation[1], [0.5, 5, 0])
    np.testing.assert_allclose(clip.skeleton.rest_translation[1], [0.5, -1, 0.25])
    ref = Rotation.from_euler("YXZ", [10, -30, 50], degrees=True).as_quat()
    assert quat.angle_between(clip.rotations[1, 1], ref) < 1e-9
    ref_root = Rotation.from_euler("ZXY", [20, 40, 60], degrees=True).as_quat()
    assert quat.angle_between(clip.rotations[1, 0], ref_root) < 1e-9


def _variants():
    crlf = TINY.replace("\n", "\r\n")
    tabs = TINY.replace("  ", "\t")
    padded = "\n".join("   " + line + "   " for line in TINY.splitlines()) + "\n\n\n"
    braces = TINY.replace("ROOT Hips\n{", "ROOT Hips {").replace("JOINT Leg\n  {", "JOINT Leg {")
    header = TINY.replace("Frames: 3", "Frames:\t  3").replace("Frame Time: 0.04", "Frame Time:0.04")
    mixed = crlf.replace("MOTION\r\n", "MOTION\n").replace("\r\n2 10", "\r2 10")
    return {"crlf": crlf, "tabs": tabs, "padded": padded, "braces": braces, "header": header, "mixed": mixed}


@pytest.mark.parametrize("variant", sorted(_variants()))
def test_format_variants_parse_identically(variant):
    ref = bvh.loads(TINY)
    got = bvh.loads(_variants()[variant])
    assert got.names == ref.names
    assert [j.channels for j in got.joints] == [j.channels for j in ref.joints]
    np.testing.assert_array_equal(got.motion, ref.motion)
    for a, b in zip(ref.joints, got.joints):
        np.testing.assert_array_equal(a.offset, b.offset)
    assert got.frame_time == ref.frame_time


def test_frame_count_mismatch_warns_and_uses_the_data():
    text = TINY.replace("Frames: 3", "Frames: 5")
    with pytest.warns(BvhWarning, match=r"'Frames: 5' but the file holds 3 rows"):
        raw = bvh.loads(text)
    assert raw.frame_count == 3
    text = TINY.replace("Frames: 3", "Frames: 2")
    with pytest.warns(BvhWarning, match="using the 3 rows"):
        assert bvh.loads(text).frame_count == 3


def _lines(text: str, old: str, new: str) -> str:
    assert old in text
    return text.replace(old, new, 1)


MALFORMED = {
    # name: (text, line number in the message, a phrase of the message)
    "missing open brace": (_lines(TINY, "  JOINT Leg\n  {\n", "  JOINT Leg\n"), 7, "expected '{'"),
    "missing close brace": (_lines(TINY, "  }\n}\nMOTION", "  }\nMOTION"), 14, "missing '}' for joint 'Hips'"),
    "missing end site brace": (_lines(TINY, "      OFFSET 0 -3 0\n    }\n", "      OFFSET 0 -3 0\n"), 14,
                               "missing '}'"),
    "non-numeric value": (_lines(TINY, "1 10 0 20 40", "1 10 zero 20 40"), 20, "'zero', is not a number"),
    "non-numeric offset": (_lines(TINY, "OFFSET 1 -2 0.5", "OFFSET 1 -2 x"), 8, "'x' is not a number"),
    "truncated motion": (TINY[:TINY.rindex(" -45 75")], 21, "truncated motion"),
    "row with extra values": (_lines(TINY, "1 10 0 20 40 60 10 -30 50", "1 10 0 20 40 60 10 -30 50 7"), 20,
                              "has 10 values, but the hierarchy declares 9"),
    "row with too few values": (_lines(TINY, "1 10 0 20 40 60 10 -30 50", "1 10 0 20 40 60"), 20,
                                "has 6 values"),
    "channel count disagrees": (_lines(TINY, "CHANNELS 3 Yrotation", "CHANNELS 4 Yrotation"), 9,
                                "declares 4 channels but lists 3"),
    "unknown channel": (_lines(TINY, "Xrotation Zrotation\n", "Wrotation Zrotation\n"), 9, "unknown channel"),
    "bad frame time": (_lines(TINY, "Frame Time: 0.04", "Frame Time: fast"), 18, "frame time 'fast'"),
    "negative frame time": (_lines(TINY, "Frame Time: 0.04", "Frame Time: -1"), 18, "positive"),
    "bad frame count": (_lines(TINY, "Frames: 3", "Frames: three"), 17, "frame count 'three'"),
    "no frames line": (_lines(TINY, "Frames: 3\n", ""), 17, "expected 'Frames: N'"),
    "no motion section": (TINY[:TINY.index("MOTION")], 15, "without a 'MOTION' section"),
    "no motion rows": (TINY[:TINY.index("0 10 0 10")], 18, "no motion data"),
    "no hierarchy keyword": (TINY.replace("HIERARCHY\n", ""), 1, "expected 'HIERARCHY'"),
    "joint without offset": (_lines(TINY, "    OFFSET 1 -2 0.5\n", ""), 6, "has no OFFSET"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_bvh_names_the_line(case):
    text, line, phrase = MALFORMED[case]
    with pytest.raises(BvhError) as info:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", BvhWarning)
            bvh.loads(text, "bad.bvh")
    msg = str(info.value)
    assert msg.startswith(f"bad.bvh: line {line}:"), msg
    assert phrase in msg, msg
    assert isinstance(info.value, ValueError)


def test_malformed_file_error_names_the_file(tmp_path):
    path = tmp_path / "broken.bvh"
    path.write_text(MALFORMED["truncated motion"][0])
    with pytest.raises(BvhError, match=r"broken\.bvh: line 21: truncated motion"):
        bvh.read(path)


def test_bad_arguments():
    with pytest.raises(BvhError, match="up must be 'y' or 'z'"):
        bvh.read(TINY, up="x")
    with pytest.raises(BvhError, match="scale must be a positive number"):
        bvh.read(TINY, scale=0)
    with pytest.raises(BvhError, match="order must be a permutation"):
        bvh.dumps(bvh.read(TINY), order="XXY")


def test_partial_rotation_channels_round_trip():
    text = TINY.replace("CHANNELS 3 Yrotation Xrotation Zrotation", "CHANNELS 1 Xrotation")
    text = "\n".join(line if not line[:1].isdigit() else " ".join(line.split()[:7]) for line in text.splitlines())
    raw = bvh.loads(text + "\n")
    clip = raw.to_clip()
    back = bvh.loads(bvh.dumps(clip, template=raw))
    np.testing.assert_allclose(back.motion, raw.motion, atol=1e-5)
    twisted = bvh.read(TINY)  # its leg turns about three axes: one channel cannot hold that
    with pytest.raises(BvhError, match="cannot express"):
        bvh.dumps(twisted, template=bvh.BvhData(raw.joints, raw.frame_time,
                                                np.zeros((twisted.frame_count, 7)), "t"))


def test_non_root_position_channels_stay_in_the_raw_data():
    text = TINY.replace("CHANNELS 3 Yrotation Xrotation Zrotation",
                        "CHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation")
    rows = ["0 10 0 10 20 30 1 -2 0.5 5 -15 25", "1 10 0 20 40 60 1.5 -2 0.5 10 -30 50",
            "2 10 0 30 60 90 1 -2 0.5 15 -45 75"]
    head = text[:text.index("0 10 0 10")]
    raw = bvh.loads(head + "\n".join(rows) + "\n")
    assert raw.channel_count == 12
    back = bvh.loads(bvh.dumps(raw))
    np.testing.assert_allclose(back.motion, raw.motion, atol=1e-6)
    clip = raw.to_clip()
    np.testing.assert_allclose(clip.skeleton.rest_translation[1], [1, -2, 0.5])  # the OFFSET, not the channel
