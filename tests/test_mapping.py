"""Mapping skeletons onto the VRM humanoid (and the MakeHuman rig loader it maps)."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from motions import Skeleton, bvh, canonical_skeleton, deepmimic, forward_kinematics, makehuman, quat
from motions.humanoid import CANONICAL_BONES, REQUIRED_BONES
from motions.mapping import MappingError, humanoid_map, mapping_report, parse_name, validate_map

CMU_SCALE = 0.0254 / 0.45


def _bvh(shared_data, name):
    path = shared_data / "bvh" / name
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return bvh.read(path, scale=CMU_SCALE, up="z" if "fair1" in name else "y")


def _gltf(shared_data, name):
    from avatars import gltf  # tests may use avatars; motions never does

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the samples' weights are renormalised on import
        return gltf.read(shared_data / "gltf" / name)


def _skeleton(shared_data, source):
    if source.endswith(".bvh"):
        return _bvh(shared_data, source).skeleton
    if source == "makehuman":
        return makehuman.load_rig(shared_data / "makehuman" / "rig.default.json")
    if source == "deepmimic":
        return deepmimic.skeleton()
    if source == "canonical":
        return canonical_skeleton()
    if source.endswith(".glb"):
        return _gltf(shared_data, source)[0].skeleton
    raise AssertionError(source)


SPOT = {
    "cmu/cmu_02_walk.bvh": {"hips": "Hips", "leftShoulder": "LeftShoulder", "leftUpperArm": "LeftArm",
                            "leftLowerArm": "LeftForeArm", "leftHand": "LeftHand",
                            "leftUpperLeg": "LeftUpLeg", "leftLowerLeg": "LeftLeg", "leftFoot": "LeftFoot",
                            "leftToes": "LeftToeBase", "spine": "LowerBack", "upperChest": "Spine1",
                            "neck": "Neck", "head": "Head", "rightUpperArm": "RightArm"},
    "cmu/cmu_131_01_start_walk_stop.bvh": {"leftShoulder": "LeftCollar", "leftUpperArm": "LeftShoulder",
                                           "leftLowerArm": "LeftElbow", "leftHand": "LeftWrist",
                                           "leftUpperLeg": "LeftHip", "leftLowerLeg": "LeftKnee",
                                           "leftFoot": "LeftAnkle", "leftToes": "LeftToe",
                                           "rightUpperArm": "RightShoulder", "upperChest": "Chest2"},
    "cmu/cmu_14_14_jumping_jacks_30fps.bvh": {"leftUpperArm": "LeftShoulder", "rightUpperLeg": "RightHip"},
    "cmu/cmu_02_03_run_asfnames.bvh": {"hips": "hip", "leftShoulder": "lclavicle", "leftUpperArm": "lhumerus",
                                       "leftLowerArm": "lradius", "leftHand": "lwrist",
                                       "leftUpperLeg": "lfemur", "leftLowerLeg": "ltibia", "leftFoot": "lfoot",
                                       "leftToes": "ltoes", "spine": "lowerback", "chest": "upperback",
                                       "upperChest": "thorax", "neck": "lowerneck", "head": "head"},
    "other/fair1_jumping.bvh": {"spine": "Spine", "upperChest": "Spine3", "leftShoulder": "LeftShoulder",
                                "leftUpperArm": "LeftArm", "leftHand": "LeftHand", "rightFoot": "RightFoot",
                                "rightToes": "RightToeBase"},
    "makehuman": {"hips": "root", "spine": "spine05", "upperChest": "spine01", "neck": "neck01",
                  "head": "head", "leftShoulder": "clavicle.L", "leftUpperArm": "upperarm01.L",
                  "leftLowerArm": "lowerarm01.L", "leftHand": "wrist.L", "leftUpperLeg": "upperleg01.L",
                  "leftLowerLeg": "lowerleg01.L", "leftFoot": "foot.L", "rightHand": "wrist.R",
                  "leftEye": "eye.L", "jaw": "jaw"},
    "deepmimic": {"hips": "root", "spine": "chest", "neck": "neck", "head": "head",
                  "rightUpperArm": "right_shoulder", "rightLowerArm": "right_elbow", "rightHand": "right_wrist",
                  "rightUpperLeg": "right_hip", "rightLowerLeg": "right_knee", "rightFoot": "right_ankle",
                  "rightToes": "right_toe", "leftUpperLeg": "left_hip"},
    "canonical": {b: b for b, _ in CANONICAL_BONES},
    "CesiumMan.glb": {"hips": "node2", "leftUpperLeg": "node7", "rightUpperLeg": "node3",
                      "leftUpperArm": "node16", "head": "node20"},
    "RiggedFigure.glb": {"leftUpperLeg": "node7", "leftUpperArm": "node16"},
}


@pytest.mark.parametrize("source", sorted(SPOT))
def test_maps_every_required_bone(shared_data, source):
    skel = _skeleton(shared_data, source)
    m = humanoid_map(skel)
    assert REQUIRED_BONES <= set(m), sorted(REQUIRED_BONES - set(m))
    validate_map(skel, m)
    for bone, joint in SPOT[source].items():
        assert m.get(bone) == joint, (source, bone, m.get(bone), joint)
    assert len(set(m.values())) == len(m)
    # mapped left limbs are on the character's left (names and geometry agree)
    rest = skel.rest_positions
    if source != "CesiumMan.glb":  # CesiumMan faces +X: see the test below
        assert rest[skel.index[m["leftUpperLeg"]], 0] > rest[skel.index[m["rightUpperLeg"]], 0]
        assert rest[skel.index[m["leftHand"]], 0] > rest[skel.index[m["rightHand"]], 0]


def test_all_cmu_files_are_covered(shared_data):
    names = {f"{p.parent.name}/{p.name}" for p in (shared_data / "bvh").rglob("*.bvh")}
    assert names <= set(SPOT), sorted(names - set(SPOT))


def test_cesiumman_left_leg_found_from_the_rest_pose(shared_data):
    """CesiumMan's joints are unnamed and it faces +X, not +Z. Ground truth from its own
    walk animation: a planted foot slides backwards under an in-place walk, so the
    direction of travel is minus the planted feet's velocity; the character's left is
    up x forward."""
    avatar, clips = _gltf(shared_data, "CesiumMan.glb")
    skel, clip = avatar.skeleton, clips[0]
    m = humanoid_map(skel)
    p = forward_kinematics(skel, clip.rotations, clip.root_translation)[..., :3, 3]
    vel = []
    for leg in ("node9", "node5"):  # the two ankles
        y = p[:, skel.index[leg], 1]
        v = np.diff(p[:, skel.index[leg]], axis=0)
        low = y[:-1] < y.min() + 0.03
        vel.append(v[low].mean(axis=0))
    forward = -np.mean(vel, axis=0)
    forward[1] = 0
    forward /= np.linalg.norm(forward)
    assert forward[0] > 0.9  # it walks towards +X
    left = np.cross([0.0, 1.0, 0.0], forward)
    rest = skel.rest_positions
    hips = rest[skel.index[m["hips"]]]
    for bone in ("leftUpperLeg", "leftFoot", "leftUpperArm", "leftHand"):
        assert (rest[skel.index[m[bone]]] - hips) @ left > 0.03, bone
    for bone in ("rightUpperLeg", "rightFoot", "rightUpperArm", "rightHand"):
        assert (rest[skel.index[m[bone]]] - hips) @ left < -0.03, bone


MIXAMO = {"hips": "Hips", "spine": "Spine", "chest": "Spine1", "upperChest": "Spine2", "neck": "Neck",
          "head": "Head", "leftShoulder": "LeftShoulder", "leftUpperArm": "LeftArm",
          "leftLowerArm": "LeftForeArm", "leftHand": "LeftHand", "rightShoulder": "RightShoulder",
          "rightUpperArm": "RightArm", "rightLowerArm": "RightForeArm", "rightHand": "RightHand",
          "leftUpperLeg": "LeftUpLeg", "leftLowerLeg": "LeftLeg", "leftFoot": "LeftFoot",
          "leftToes": "LeftToeBase", "rightUpperLeg": "RightUpLeg", "rightLowerLeg": "RightLeg",
          "rightFoot": "RightFoot", "rightToes": "RightToeBase"}


def _renamed(names: dict[str, str], extra: bool = True, prefix: str = "") -> Skeleton:
    """The canonical skeleton under other names, with end, twist and finger joints added."""
    base = canonical_skeleton()
    pos = list(base.rest_positions)
    out = [prefix + names[b] for b in base.names]
    parents = list(base.parents)
    if extra:
        idx = {b: i for i, b in enumerate(base.names)}
        for child, parent, offset in (("HeadTop_End", "head", (0, 0.18, 0)),
                                      ("LeftHandIndex1", "leftHand", (0.08, 0, 0.02)),
                                      ("LeftHandThumb1", "leftHand", (0.03, 0, 0.04)),
                                      ("RightHandIndex1", "rightHand", (-0.08, 0, 0.02)),
                                      ("RightHandThumb1", "rightHand", (-0.03, 0, 0.04)),
                                      ("LeftToe_End", "leftToes", (0, 0, 0.05)),
                                      ("RightToe_End", "rightToes", (0, 0, 0.05))):
            out.append(prefix + child)
            parents.append(idx[parent])
            pos.append(pos[idx[parent]] + np.array(offset))
    return Skeleton.from_positions(out, parents, np.array(pos))


@pytest.mark.parametrize("prefix", ["", "mixamorig:", "mixamorig_", "Armature|mixamorig:"])
def test_mixamo_names_with_and_without_a_prefix(prefix):
    m = humanoid_map(_renamed(MIXAMO, prefix=prefix))
    assert m == {b: prefix + j for b, j in MIXAMO.items()}


OTHER_NAMINGS = {
    "unreal": {"hips": "pelvis", "spine": "spine_01", "chest": "spine_02", "upperChest": "spine_03",
               "neck": "neck_01", "head": "head", "leftShoulder": "clavicle_l", "leftUpperArm": "upperarm_l",
               "leftLowerArm": "lowerarm_l", "leftHand": "hand_l", "rightShoulder": "clavicle_r",
               "rightUpperArm": "upperarm_r", "rightLowerArm": "lowerarm_r", "rightHand": "hand_r",
               "leftUpperLeg": "thigh_l", "leftLowerLeg": "calf_l", "leftFoot": "foot_l", "leftToes": "ball_l",
               "rightUpperLeg": "thigh_r", "rightLowerLeg": "calf_r", "rightFoot": "foot_r",
               "rightToes": "ball_r"},
    "3ds max biped": {"hips": "Bip01 Pelvis", "spine": "Bip01 Spine", "chest": "Bip01 Spine1",
                      "upperChest": "Bip01 Spine2", "neck": "Bip01 Neck", "head": "Bip01 Head",
                      "leftShoulder": "Bip01 L Clavicle", "leftUpperArm": "Bip01 L UpperArm",
                      "leftLowerArm": "Bip01 L Forearm", "leftHand": "Bip01 L Hand",
                      "rightShoulder": "Bip01 R Clavicle", "rightUpperArm": "Bip01 R UpperArm",
                      "rightLowerArm": "Bip01 R Forearm", "rightHand": "Bip01 R Hand",
                      "leftUpperLeg": "Bip01 L Thigh", "leftLowerLeg": "Bip01 L Calf", "leftFoot": "Bip01 L Foot",
                      "leftToes": "Bip01 L Toe0", "rightUpperLeg": "Bip01 R Thigh",
                      "rightLowerLeg": "Bip01 R Calf", "rightFoot": "Bip01 R Foot", "rightToes": "Bip01 R Toe0"},
    "kinect": {"hips": "SpineBase", "spine": "SpineMid", "chest": "SpineChest", "upperChest": "SpineShoulder",
               "neck": "Neck", "head": "Head", "leftShoulder": "ClavicleLeft", "leftUpperArm": "ShoulderLeft",
               "leftLowerArm": "ElbowLeft", "leftHand": "WristLeft", "rightShoulder": "ClavicleRight",
               "rightUpperArm": "ShoulderRight", "rightLowerArm": "ElbowRight", "rightHand": "WristRight",
               "leftUpperLeg": "HipLeft", "leftLowerLeg": "KneeLeft", "leftFoot": "AnkleLeft",
               "leftToes": "FootLeft", "rightUpperLeg": "HipRight", "rightLowerLeg": "KneeRight",
               "rightFoot": "AnkleRight", "rightToes": "FootRight"},
}


@pytest.mark.parametrize("naming", sorted(OTHER_NAMINGS))
def test_other_common_namings(naming):
    names = OTHER_NAMINGS[naming]
    assert humanoid_map(_renamed(names, extra=False)) == names


def test_nameless_skeleton_facing_plus_x_maps_by_structure():
    base = canonical_skeleton()
    turn = np.array([0.0, np.sin(np.pi / 4), 0.0, np.cos(np.pi / 4)])  # +90 deg about Y: +Z -> +X
    pos = quat.rotate(turn, base.rest_positions)
    names = [f"j{i:02d}" for i in range(len(base))]
    order = np.random.default_rng(3).permutation(len(base) - 1) + 1  # shuffled names, same tree
    names = ["j00"] + [names[k] for k in order]
    skel = Skeleton.from_positions(names, base.parents, pos)
    m = humanoid_map(skel)
    assert m == {b: names[i] for i, b in enumerate(base.names)}


def test_parse_name_sides_and_parts():
    assert parse_name("LeftUpLeg") == ("left", "upleg", "upperleg")
    assert parse_name("mixamorig:RightForeArm") == ("right", "forearm", "lowerarm")
    assert parse_name("LHipJoint") == ("left", "hipjoint", "hiphelper")
    assert parse_name("lfemur") == ("left", "femur", "upperleg")
    assert parse_name("lowerback")[0] is None and parse_name("LowerBack")[0] is None
    assert parse_name("upperarm02.L") == ("left", "upperarm", "upperarm")
    assert parse_name("toe1-1.R")[:1] == ("right",)
    assert parse_name("Bip01 L Thigh") == ("left", "thigh", "upperleg")
    assert parse_name("HandLeft") == ("left", "hand", "hand")
    assert parse_name("right_knee") == ("right", "knee", "lowerleg")
    assert parse_name("node11")[2] is None


# ----------------------------------------------------------------------------- overrides


def test_override_dict_and_file(shared_data, tmp_path):
    skel = _skeleton(shared_data, "cmu/cmu_02_walk.bvh")
    m = humanoid_map(skel, {"leftHand": "LeftFingerBase", "leftToes": None})
    assert m["leftHand"] == "LeftFingerBase" and "leftToes" not in m
    path = tmp_path / "map.json"
    path.write_text(json.dumps({"neck": "Neck1", "head": "Head"}))
    m = humanoid_map(skel, path)
    assert m["neck"] == "Neck1" and m["head"] == "Head"
    assert mapping_report(skel, m).splitlines()[0].startswith("VRM bone")


def test_bad_overrides_raise(shared_data, tmp_path):
    skel = _skeleton(shared_data, "cmu/cmu_02_walk.bvh")
    with pytest.raises(MappingError, match=r"not in the skeleton .*'LeftHnad' \(did you mean 'LeftHand'\?\)"):
        humanoid_map(skel, {"leftHand": "LeftHnad"})
    with pytest.raises(MappingError, match=r"unknown VRM bone names: 'leftHnad' \(did you mean 'leftHand'\?\)"):
        humanoid_map(skel, {"leftHnad": "LeftHand"})
    with pytest.raises(MappingError, match="does not follow the hierarchy"):
        humanoid_map(skel, {"leftLowerArm": "RHipJoint"})
    with pytest.raises(MappingError, match="required VRM bones are not mapped: rightHand"):
        humanoid_map(skel, {"leftHand": "RightHand"})  # steals the right hand's joint
    bad = tmp_path / "bad.json"
    bad.write_text("{oops")
    with pytest.raises(MappingError, match=r"bad\.json: not JSON"):
        humanoid_map(skel, bad)


def test_missing_required_bones_are_listed():
    base = canonical_skeleton()
    keep = [i for i, n in enumerate(base.names) if "Arm" not in n and "Hand" not in n and "Shoulder" not in n]
    remap = {old: new for new, old in enumerate(keep)}
    parents = [-1 if base.parents[i] < 0 else remap[int(base.parents[i])] for i in keep]
    names = [f"bone{i}" for i in range(len(keep))]
    skel = Skeleton.from_positions(names, parents, base.rest_positions[keep])
    with pytest.raises(MappingError) as info:
        humanoid_map(skel)
    msg = str(info.value)
    for bone in ("leftUpperArm", "leftLowerArm", "leftHand", "rightUpperArm", "rightLowerArm", "rightHand"):
        assert bone in msg
    assert "arm-like side branches" in msg


# ----------------------------------------------------------------------------- MakeHuman rig


def test_makehuman_rig_loads_on_the_base_mesh(shared_data):
    folder = shared_data / "makehuman"
    rig = makehuman.read_rig(folder / "rig.default.json")
    s = rig.skeleton
    assert len(s) == 163 and s.names[0] == "root"
    assert np.all(s.parents[1:] < np.arange(1, len(s)))
    assert rig.tails.shape == (163, 3)
    # independent check: the left knee cube's centre in base.obj, decimetres -> metres, floor at 0
    verts, groups, current = [], {}, None
    for line in (folder / "base.obj").read_text().splitlines():
        if line.startswith("v "):
            verts.append([float(v) for v in line.split()[1:4]])
        elif line.startswith("g "):
            current = line.split()[1]
        elif line.startswith("f ") and current in ("joint-l-knee", "joint-ground"):
            groups.setdefault(current, set()).update(int(t.split("/")[0]) - 1 for t in line.split()[1:])
    verts = np.array(verts)
    knee = verts[sorted(groups["joint-l-knee"])].mean(axis=0)
    ground = verts[sorted(groups["joint-ground"])].mean(axis=0)
    np.testing.assert_allclose(s.rest_positions[s.index["lowerleg01.L"]], (knee - [0, ground[1], 0]) * 0.1,
                               atol=1e-9)
    np.testing.assert_allclose(rig.offset, [0, -ground[1] * 0.1, 0])
    p = s.rest_positions
    assert 1.45 < p[s.index["head"], 1] < 1.6 and abs(p[:, 1].min()) < 0.03  # ~1.67 m tall body
    assert p[s.index["upperleg01.L"], 0] > 0.05 > -0.05 > p[s.index["upperleg01.R"], 0]  # left is +X
    assert p[s.index["toe1-1.L"], 2] > p[s.index["foot.L"], 2] + 0.1  # faces +Z
    unfloored = makehuman.load_rig(folder / "rig.default.json", floor=False)
    np.testing.assert_allclose(unfloored.rest_positions + rig.offset, p, atol=1e-12)


def test_makehuman_rig_follows_given_vertices(shared_data):
    folder = shared_data / "makehuman"
    verts, _ = makehuman.read_obj(folder / "base.obj")
    rig = makehuman.read_rig(folder / "rig.default.json", vertices=verts * 1.1, floor=False)
    base = makehuman.read_rig(folder / "rig.default.json", floor=False)
    np.testing.assert_allclose(rig.skeleton.rest_positions, base.skeleton.rest_positions * 1.1, atol=1e-9)
    with pytest.raises(makehuman.MakeHumanError, match="expected \\(19158, 3\\)"):
        makehuman.read_rig(folder / "rig.default.json", vertices=verts[:10])
