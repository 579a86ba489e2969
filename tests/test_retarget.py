import json
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from motions import Clip, Skeleton, canonical_skeleton, quat
from motions.ik import two_bone_ik
from motions.kinematics import global_pose
from motions.retarget import RetargetError, RetargetSettings, retarget

LEGS = (("leftUpperLeg", "leftLowerLeg", "leftFoot"), ("rightUpperLeg", "rightLowerLeg", "rightFoot"))
VRM = {n: n for n in canonical_skeleton().names}


# -- target skeletons ------------------------------------------------------------------------------


def _path(sk, top, bottom):
    out, j, t = [], sk.index[bottom], sk.index[top]
    while j != t:
        out.append(j)
        j = int(sk.parents[j])
    return out


def limbs_variant(sk, mapping, legs=1.2, arms=0.85):
    """Legs (upper leg to foot) ``legs`` times longer, arms (upper arm to hand) ``arms``."""
    tr = sk.rest_translation.copy()
    for side in ("left", "right"):
        for j in _path(sk, mapping[side + "UpperLeg"], mapping[side + "Foot"]):
            tr[j] *= legs
        for j in _path(sk, mapping[side + "UpperArm"], mapping[side + "Hand"]):
            tr[j] *= arms
    return Skeleton(sk.names, sk.parents, tr, sk.rest_rotation)


def reframe(sk, joints=None, seed=0, names=None):
    """The same rest pose (joint positions) with random local frames at ``joints``
    (default all): rest rotations and offsets change, geometry does not."""
    rng = np.random.default_rng(seed)
    world, pos = global_pose(sk, sk.rest_rotation, sk.rest_translation[0])
    world = world.copy()
    for j in (range(sk.joint_count) if joints is None else joints):
        world[j] = quat.multiply(world[j], Rotation.random(random_state=rng.integers(1 << 30)).as_quat())
    local, trans = np.empty_like(world), np.empty_like(pos)
    for j, p in enumerate(sk.parents):
        if p < 0:
            local[j], trans[j] = world[j], pos[j]
        else:
            local[j] = quat.multiply(quat.conjugate(world[p]), world[j])
            trans[j] = quat.rotate(quat.conjugate(world[p]), pos[j] - pos[p])
    return Skeleton(names or sk.names, sk.parents, trans, local)


def a_pose_variant(sk, mapping, degrees=45.0):
    """Arms rotated down ``degrees`` in the rest pose through the upper arms' rest
    rotations, then the arm joints' local frames changed at random as well."""
    rot = sk.rest_rotation.copy()
    world, _ = global_pose(sk, sk.rest_rotation, sk.rest_translation[0])
    for side, sign in (("left", -1.0), ("right", 1.0)):
        j = sk.index[mapping[side + "UpperArm"]]
        parent = world[sk.parents[j]]
        down = Rotation.from_euler("z", sign * degrees, degrees=True).as_quat()
        rot[j] = quat.multiply(quat.conjugate(parent), quat.multiply(down, world[j]))
    posed = Skeleton(sk.names, sk.parents, sk.rest_translation, rot)
    arm_joints = [sk.index[mapping[s + p]] for s in ("left", "right") for p in ("LowerArm", "Hand")]
    return reframe(posed, arm_joints, seed=5)


def renamed_variant(sk, mapping, seed=1):
    """Every joint renamed (``bone_07``) and every local frame changed; returns the
    skeleton and its map."""
    names = [f"bone_{i:02d}" for i in range(sk.joint_count)]
    out = reframe(sk, seed=seed, names=names)
    return out, {b: names[sk.index[j]] for b, j in mapping.items()}


def canonical_targets():
    can = canonical_skeleton()
    ren, ren_map = renamed_variant(can, VRM)
    return {
        "canonical": (can, VRM),
        "long-legs-short-arms": (limbs_variant(can, VRM), VRM),
        "a-pose": (a_pose_variant(can, VRM), VRM),
        "renamed-reframed": (ren, ren_map),
    }


# -- a source clip that needs no data --------------------------------------------------------------


def synthetic_walk(seconds=3.0, fps=60.0, cycle=1.0, stance=0.6, speed=1.0, sway=0.02):
    """A walk on the canonical skeleton: ankles on prescribed paths (planted during
    ``stance`` of each cycle, swinging on an arc between), solved with leg IK, then a
    hips sway of ``sway`` metres the feet do not compensate: the source itself slides
    a few mm per frame, as captured motion does. Arms swing, the spine twists."""
    sk = canonical_skeleton()
    t = np.arange(int(seconds * fps)) / fps
    n = len(t)
    ankle_h = sk.rest_positions[sk.index["leftFoot"], 1]
    targets = np.zeros((n, 2, 3))
    stride = speed * cycle
    for f, (offset, x) in enumerate(((0.0, 0.1), (0.5, -0.1))):
        phase = (t / cycle + offset) % 1.0
        k = np.floor(t / cycle + offset)
        in_stance = phase < stance
        z_plant = (k + 0.5 * stance - offset) * stride
        s = np.clip((phase - stance) / (1 - stance), 0, 1)
        z = np.where(in_stance, z_plant, z_plant + (0.5 - 0.5 * np.cos(np.pi * s)) * stride)
        y = ankle_h + np.where(in_stance, 0.0, 0.12 * np.sin(np.pi * s))
        targets[:, f] = np.column_stack([np.full(n, x), y, z])
    rot = np.tile(quat.IDENTITY, (n, sk.joint_count, 1))
    w = 2 * np.pi / cycle
    for side, sign in (("left", -1), ("right", 1)):
        down = Rotation.from_euler("z", sign * 70, degrees=True)
        swing = Rotation.from_euler("x", 25 * np.sin(w * t + (0 if side == "left" else np.pi))[:, None],
                                    degrees=True)
        rot[:, sk.index[side + "UpperArm"]] = (swing * down).as_quat()
        rot[:, sk.index[side + "LowerArm"]] = Rotation.from_euler("y", [[-sign * 20]], degrees=True).as_quat()
    rot[:, sk.index["spine"]] = Rotation.from_euler("y", 8 * np.sin(w * t)[:, None], degrees=True).as_quat()
    rot[:, sk.index["neck"]] = Rotation.from_euler("x", [[5]], degrees=True).as_quat()
    root = np.column_stack([np.zeros(n), np.full(n, sk.rest_positions[0, 1] - 0.1), speed * t])
    for f, leg in enumerate(LEGS):
        rot = two_bone_ik(sk, rot, root, leg, targets[:, f], pole=np.array([0.0, 0.0, 1.0]))
    root[:, 0] += sway * np.sin(1.7 * w * t)
    return Clip(sk, fps, rot, root, name="synthetic-walk")


# -- measurements done here, independently of the report ----------------------------------------------


def knee_bend_forward(sk, mapping, rot, root):
    """Per frame and leg, the knee's offset (m) from the hip-ankle line along the thigh's
    forward axis: >= 0 means bent forward (the human way), < 0 backwards."""
    g, p = global_pose(sk, rot, root)
    rest_g, _ = global_pose(sk, sk.rest_rotation, sk.rest_translation[0])
    out = []
    for leg in LEGS:
        a, b, c = (sk.index[mapping[x]] for x in leg)
        fwd = quat.rotate(quat.multiply(g[:, a], quat.conjugate(rest_g[a])), np.array([0.0, 0.0, 1.0]))
        axis = (p[:, c] - p[:, a]) / np.linalg.norm(p[:, c] - p[:, a], axis=-1, keepdims=True)
        off = p[:, b] - p[:, a]
        off = off - np.sum(off * axis, -1, keepdims=True) * axis
        out.append(np.sum(off * fwd, -1))
    return np.stack(out, axis=1)


def check_result(src, out, report, target, target_map, source_map):
    assert np.all(np.isfinite(out.rotations)) and np.all(np.isfinite(out.root_translation))
    assert out.skeleton is target and out.frame_count == src.frame_count and out.fps == src.fps
    assert report.direction_error_mean_deg <= 2.0, report
    assert max(report.sliding_after_mm) <= 5.0, report
    assert max(report.sliding_max_after_mm) <= 5.0, report
    for before, after in zip(report.sliding_before_mm, report.sliding_after_mm):
        assert after <= before + 1e-9
    assert sum(report.sliding_after_mm) < sum(report.sliding_before_mm), "IK must reduce sliding"
    assert sum(report.plants) >= 2
    # bone directions measured here, on bones outside the leg chains
    bones = [("leftUpperArm", "leftLowerArm"), ("leftLowerArm", "leftHand"), ("rightUpperArm", "rightLowerArm"),
             ("rightLowerArm", "rightHand"), ("neck", "head"), ("leftShoulder", "leftUpperArm")]
    bones = [b for b in bones if all(x in source_map and x in target_map for x in b)]
    _, ps = global_pose(src.skeleton, src.rotations, src.root_translation)
    _, pt = global_pose(target, out.rotations, out.root_translation)
    angles = []
    for a, b in bones:
        ds = ps[:, src.skeleton.index[source_map[b]]] - ps[:, src.skeleton.index[source_map[a]]]
        dt = pt[:, target.index[target_map[b]]] - pt[:, target.index[target_map[a]]]
        cos = np.sum(ds * dt, -1) / (np.linalg.norm(ds, axis=-1) * np.linalg.norm(dt, axis=-1))
        angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    assert len(bones) >= 4 and np.mean(angles) <= 2.0
    # knees: the source's sign kept, never bent backwards by more than the source itself
    ks = knee_bend_forward(src.skeleton, source_map, src.rotations, src.root_translation)
    kt = knee_bend_forward(target, target_map, out.rotations, out.root_translation)
    assert kt.min() >= min(ks.min(), 0.0) - 1e-3, (kt.min(), ks.min())
    assert np.all(kt[out.contacts] > -1e-9)


# -- tests ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(canonical_targets()))
def test_synthetic_walk_onto_each_target(name):
    target, tmap = canonical_targets()[name]
    src = synthetic_walk()
    out, report = retarget(src, target, VRM, tmap)
    check_result(src, out, report, target, tmap, VRM)
    assert report.sliding_before_mm[0] > 0.5                    # the source slides; IK removes it
    assert set(report.bones_compared) >= {"spine", "neck", "leftUpperArm", "leftLowerArm", "rightShoulder"}
    assert report.reach_shortfall_mm < 1e-6
    json.dumps(report.to_json())


def test_same_skeleton_without_ik_reproduces_the_clip():
    src = synthetic_walk(seconds=1.5)
    out, report = retarget(src, canonical_skeleton(), VRM, VRM, ik=False)
    assert report.scale == pytest.approx(1.0)
    _, p0 = global_pose(src.skeleton, src.rotations, src.root_translation)
    _, p1 = global_pose(out.skeleton, out.rotations, out.root_translation)
    assert np.abs(p1 - p0).max() < 1e-9
    assert report.sliding_after_mm == report.sliding_before_mm


def test_reframed_target_reproduces_the_motion_in_its_own_frames():
    """Same geometry, different local frames and names: world joint positions equal the
    source's, although every local rotation differs."""
    src = synthetic_walk(seconds=1.5)
    target, tmap = renamed_variant(canonical_skeleton(), VRM, seed=3)
    out, _ = retarget(src, target, VRM, tmap, ik=False)
    _, p0 = global_pose(src.skeleton, src.rotations, src.root_translation)
    _, p1 = global_pose(target, out.rotations, out.root_translation)
    assert np.abs(p1 - p0).max() < 1e-9
    assert quat.angle_between(out.rotations, src.rotations).max() > 0.5


def test_a_pose_target_matches_t_pose_source_arm_directions():
    can = canonical_skeleton()
    target = a_pose_variant(can, VRM)
    _, rest = global_pose(target, target.rest_rotation, target.rest_translation[0])
    arm = rest[target.index["leftLowerArm"]] - rest[target.index["leftUpperArm"]]
    assert np.degrees(np.arctan2(-arm[1], arm[0])) == pytest.approx(45.0)       # an A-pose
    # a T-pose source standing still: the A-pose target must hold its arms out level
    still = Clip(can, 30.0, np.tile(quat.IDENTITY, (3, can.joint_count, 1)),
                 np.tile(can.rest_translation[0], (3, 1)))
    out, report = retarget(still, target, VRM, VRM, ik=False)
    _, p = global_pose(target, out.rotations, out.root_translation)
    arm = p[:, target.index["leftHand"]] - p[:, target.index["leftUpperArm"]]
    assert np.allclose(arm[:, 1:], 0.0, atol=1e-9) and np.all(arm[:, 0] > 0)
    assert report.direction_error_max_deg < 1e-6


def test_hips_keep_the_source_orientation_whatever_joint_follows_them():
    """A target whose spine joint sits in front of its hips (as MakeHuman's root ->
    spine05): the hips must not be re-aimed along that "bone", which would swing the
    hip joints up and the legs out of place."""
    can = canonical_skeleton()
    pos = can.rest_positions.copy()
    pos[can.index["hips"]] += [0.0, 0.0, -0.08]               # the hips joint behind the pelvis
    target = Skeleton.from_positions(can.names, can.parents, pos)
    src = synthetic_walk(seconds=1.0)
    out, report = retarget(src, target, VRM, VRM, ik=False)
    g_src, _ = global_pose(src.skeleton, src.rotations, src.root_translation)
    g, p = global_pose(target, out.rotations, out.root_translation)
    h = can.index["hips"]
    assert np.allclose(np.abs(np.sum(g[:, h] * g_src[:, h], -1)), 1.0)
    for leg in ("leftUpperLeg", "rightUpperLeg"):
        j = can.index[leg]
        local = quat.rotate(quat.conjugate(g[:, h]), p[:, j] - p[:, h])
        assert np.allclose(local, pos[j] - pos[h], atol=1e-9)
    assert "hips" not in report.bones_compared


def test_root_motion_scales_with_leg_length():
    src = synthetic_walk(seconds=2.0)
    target = limbs_variant(canonical_skeleton(), VRM, legs=1.2, arms=1.0)
    out, report = retarget(src, target, VRM, VRM)
    hips = canonical_skeleton().index["hips"]
    _, p0 = global_pose(src.skeleton, src.rotations, src.root_translation)
    _, p1 = global_pose(target, out.rotations, out.root_translation)
    travel0 = p0[-1, hips, 2] - p0[0, hips, 2]
    travel1 = p1[-1, hips, 2] - p1[0, hips, 2]
    assert travel1 / travel0 == pytest.approx(report.scale, rel=1e-6)
    assert report.scale == pytest.approx(1.2, abs=0.01)
    # planted ankles stand at the target's ankle height over the ground
    ankle = target.index["leftFoot"]
    assert np.allclose(p1[out.contacts[:, 0], ankle, 1], report.ankle_height, atol=1e-6)


def test_ground_height_moves_everything():
    src = synthetic_walk(seconds=1.0)
    a, _ = retarget(src, canonical_skeleton(), VRM, VRM)
    b, _ = retarget(src, canonical_skeleton(), VRM, VRM, ground=0.5)
    assert np.allclose(b.root_translation - a.root_translation, [0.0, 0.5, 0.0])


def test_ik_blends_in_and_out_without_a_pop():
    src = synthetic_walk(seconds=3.0, fps=60.0, sway=0.04)
    target = limbs_variant(canonical_skeleton(), VRM)
    raw, _ = retarget(src, target, VRM, VRM, ik=False)
    fixed, report = retarget(src, target, VRM, VRM)
    _, p_raw = global_pose(target, raw.rotations, raw.root_translation)
    _, p_fix = global_pose(target, fixed.rotations, fixed.root_translation)
    limit = 1.5 * RetargetSettings().max_correction_speed / src.fps        # smoothstep's steepest slope
    for f, leg in enumerate(LEGS):
        free = ~fixed.contacts[1:, f] & ~fixed.contacts[:-1, f]
        for joint in leg[1:]:
            j = target.index[joint]
            corr = p_fix[:, j] - p_raw[:, j]
            step = np.linalg.norm(np.diff(corr, axis=0), axis=-1)[free]
            assert step.max() < limit + 0.001, (joint, step.max())          # ~8 mm per frame at 60 fps
    # with no blend time the correction switches on in one frame: the pop the blend removes
    hard, _ = retarget(src, target, VRM, VRM, settings=RetargetSettings(blend_time=0.0, max_correction_speed=1e6))
    _, p_hard = global_pose(target, hard.rotations, hard.root_translation)
    j = target.index["leftLowerLeg"]
    assert np.linalg.norm(np.diff(p_hard[:, j] - p_raw[:, j], axis=0), axis=-1).max() > \
        np.linalg.norm(np.diff(p_fix[:, j] - p_raw[:, j], axis=0), axis=-1).max()


def test_out_of_reach_plants_lower_the_hips():
    src = synthetic_walk(seconds=2.0)
    # a target whose root would stand too high for its legs: the hips must come down
    out, report = retarget(src, canonical_skeleton(), VRM, VRM, settings=RetargetSettings(scale=1.1))
    assert report.reach_shortfall_mm < 1.0 and max(report.sliding_after_mm) < 0.5
    plain, _ = retarget(src, canonical_skeleton(), VRM, VRM, settings=RetargetSettings(scale=1.1,
                                                                                         adjust_hips=False))
    assert np.all(np.isfinite(plain.rotations))
    assert out.root_translation[:, 1].mean() < plain.root_translation[:, 1].mean()


def test_mapping_errors():
    src = synthetic_walk(seconds=0.5)
    can = canonical_skeleton()
    with pytest.raises(RetargetError, match="'hips' must be mapped on both skeletons"):
        retarget(src, can, {"spine": "spine"}, VRM)
    with pytest.raises(RetargetError, match="target_map: bone 'hips' maps to 'pelvis', which is not a joint"):
        retarget(src, can, VRM, {**VRM, "hips": "pelvis"})
    with pytest.raises(RetargetError, match="source_map: joint 'spine' is mapped twice"):
        retarget(src, can, {**VRM, "chest": "spine"}, VRM)
    with pytest.raises(RetargetError, match="ground: must be a finite height"):
        RetargetSettings(ground=float("nan"))


def test_unmapped_target_joints_keep_their_rest_rotation():
    src = synthetic_walk(seconds=0.5)
    can = canonical_skeleton()
    tmap = {b: j for b, j in VRM.items() if b not in ("leftHand", "upperChest")}
    out, report = retarget(src, can, VRM, tmap)
    assert {"leftHand", "upperChest"} <= set(report.unmapped_target)
    for name in ("leftHand", "upperChest"):
        assert np.allclose(np.abs(np.sum(out.rotations[:, can.index[name]] * can.rest_rotation[can.index[name]], -1)),
                           1.0)


# -- real data --------------------------------------------------------------------------------------


def _source_clips(shared_data):
    from motions import bvh, deepmimic

    clips = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for path in sorted((shared_data / "bvh").glob("*/*.bvh")):
            up = "z" if "fair1" in path.name else "y"
            clip = bvh.read(path, scale=0.056444 if "cmu" in path.name else 0.01, up=up)
            if path.name == "cmu_02_walk.bvh":
                clip = clip.slice(1)  # frame 0 is a T-pose reference
            if path.name == "cmu_02_03_run_asfnames.bvh":
                clip = clip.replace(fps=120.0)  # the header's frame time is wrong (PROVENANCE.md)
            clips.append(clip)
        for path in sorted((shared_data / "deepmimic").glob("*.txt")):
            clips.append(deepmimic.read(path))
    return clips


def _real_targets(shared_data):
    from motions import makehuman
    from motions.mapping import humanoid_map

    mh = makehuman.load_rig(shared_data / "makehuman/rig.default.json")
    mh_map = humanoid_map(mh)
    can = canonical_skeleton()
    can_renamed, can_renamed_map = renamed_variant(can, VRM, seed=4)
    mh_renamed, mh_renamed_map = renamed_variant(mh, mh_map, seed=5)
    return {
        "canonical": (can, VRM),
        "canonical-long-legs-short-arms": (limbs_variant(can, VRM), VRM),
        "canonical-a-pose": (a_pose_variant(can, VRM), VRM),
        "canonical-renamed-reframed": (can_renamed, can_renamed_map),
        "makehuman": (mh, mh_map),
        "makehuman-long-legs-short-arms": (limbs_variant(mh, mh_map), mh_map),
        "makehuman-a-pose-reframed": (a_pose_variant(mh, mh_map, degrees=15.0), mh_map),  # already an A-pose
        "makehuman-renamed-reframed": (mh_renamed, mh_renamed_map),
    }


def test_every_shared_clip_onto_every_target(shared_data):
    from motions.mapping import humanoid_map

    clips = _source_clips(shared_data)
    targets = _real_targets(shared_data)
    assert len(clips) >= 8
    figures = []
    for clip in clips:
        smap = humanoid_map(clip.skeleton)
        for tname, (target, tmap) in targets.items():
            out, report = retarget(clip, target, smap, tmap)
            check_result(clip, out, report, target, tmap, smap)
            figures.append((clip.name, tname, report.sliding_before_mm, report.sliding_after_mm,
                            report.direction_error_mean_deg))
    # the raw retarget slides visibly on real capture; IK takes it to (almost) nothing
    before = np.mean([max(f[2]) for f in figures])
    after = np.mean([max(f[3]) for f in figures])
    assert before > 1.0 and after < 0.1, (before, after)


def test_cmu_walk_onto_makehuman_with_default_maps(shared_data):
    from motions import bvh, makehuman

    clip = bvh.read(shared_data / "bvh/cmu/cmu_02_walk.bvh", scale=0.056444).slice(1)
    mh = makehuman.load_rig(shared_data / "makehuman/rig.default.json")
    out, report = retarget(clip, mh)                       # maps from motions.mapping
    assert report.plants == (3, 3) or min(report.plants) >= 2
    assert report.direction_error_mean_deg < 0.5
    assert max(report.sliding_after_mm) < 0.5 < min(report.sliding_before_mm)
    assert "upperleg02.L" in report.unmapped_target                    # twist bone keeps its rest pose
    assert np.allclose(out.rotations[:, mh.index["upperleg02.L"]], mh.rest_rotation[mh.index["upperleg02.L"]])
