import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from motions import Clip, ClipError, Skeleton, canonical_skeleton, kinematics, quat
from motions.humanoid import mirror_name
from motions.kinematics import global_pose
from motions.ops import (
    ClipBank,
    apply_root_motion,
    blend,
    heading,
    interior_jumps,
    loop_cut,
    loop_seam_report,
    make_loop,
    mirror,
    mirror_pairs,
    remove_jumps,
    repeat_loop,
    resample,
    split_root_motion,
    yaw_quaternion,
)


def qdist(a, b):
    """Largest distance between unit quaternions, sign-blind (about the angle in radians / 2)."""
    return float(np.minimum(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1)).max())


def smooth_clip(sk, frames=40, fps=30.0, seed=0, amplitude=0.6, walk=(0.3, 0.0, 1.2), turn=0.0):
    """Smooth random motion: every joint's rotation vector a sum of slow sines; the
    root walks at ``walk`` m/s and turns at ``turn`` rad/s."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / fps
    freq = rng.uniform(0.3, 1.5, size=(sk.joint_count, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(sk.joint_count, 3))
    rv = amplitude * np.sin(2 * np.pi * freq * t[:, None, None] + phase)
    rot = Rotation.from_rotvec(rv.reshape(-1, 3)).as_quat().reshape(frames, sk.joint_count, 4)
    rot = quat.multiply(rot, sk.rest_rotation)
    yaw = yaw_quaternion(turn * t)
    rot[:, 0] = quat.multiply(yaw, rot[:, 0])
    root = sk.rest_translation[0] + np.asarray(walk) * t[:, None]
    root[:, 1] += 0.02 * np.sin(4 * np.pi * t)
    return Clip(sk, fps, rot, root, name="smooth")


def reframed(sk, seed=0, rename=None):
    """The same rest joint positions with random local frames (non-identity rest
    rotations), optionally renamed."""
    rng = np.random.default_rng(seed)
    world = Rotation.random(sk.joint_count, random_state=seed).as_quat()
    world[0] = quat.IDENTITY if rng.random() < 0 else world[0]
    pos = sk.rest_positions
    local = np.empty_like(world)
    trans = np.empty_like(pos)
    for j, p in enumerate(sk.parents):
        if p < 0:
            local[j], trans[j] = world[j], pos[j]
        else:
            local[j] = quat.multiply(quat.conjugate(world[p]), world[j])
            trans[j] = quat.rotate(quat.conjugate(world[p]), pos[j] - pos[p])
    names = [rename(n) for n in sk.names] if rename else sk.names
    return Skeleton(names, sk.parents, trans, local)


# -- sampling -------------------------------------------------------------------------------


@pytest.mark.parametrize("loop", [False, True])
@pytest.mark.parametrize("interpolation", ["slerp", "nlerp"])
def test_sampling_10000_characters_equals_one_by_one_exactly(loop, interpolation):
    clip = smooth_clip(canonical_skeleton(), frames=61, fps=30.0, seed=1)
    rng = np.random.default_rng(2)
    times = rng.uniform(-0.5, 2.5, 10_000)
    rot, root = clip.sample(times, loop=loop, interpolation=interpolation)
    assert rot.shape == (10_000, 22, 4) and root.shape == (10_000, 3)
    for i in range(10_000):
        r1, p1 = clip.sample(times[i:i + 1], loop=loop, interpolation=interpolation)
        assert np.array_equal(r1[0], rot[i]) and np.array_equal(p1[0], root[i]), i


def test_nlerp_and_slerp_sampling_agree_at_frames_and_closely_between():
    clip = smooth_clip(canonical_skeleton(), frames=31, fps=30.0, seed=4)
    at_frames = clip.times
    a, _ = clip.sample(at_frames, interpolation="nlerp")
    assert np.allclose(np.abs(np.sum(a * clip.rotations, -1)), 1.0, atol=1e-12)
    mid = at_frames[:-1] + 0.5 / clip.fps
    s, _ = clip.sample(mid)
    n, _ = clip.sample(mid, interpolation="nlerp")
    assert np.degrees(quat.angle_between(s, n)).max() < 0.01
    with pytest.raises(ClipError, match="interpolation: expected 'slerp' or 'nlerp', got 'cubic'"):
        clip.sample(mid, interpolation="cubic")


# -- resampling -------------------------------------------------------------------------------


def test_resample_keeps_duration_and_poses():
    clip = smooth_clip(canonical_skeleton(), frames=61, fps=30.0, seed=5)
    up = clip.resample(120.0)
    assert up.fps == 120.0 and up.frame_count == 241 and up.duration == pytest.approx(clip.duration)
    # every 4th frame of the upsampled clip is an original frame
    assert np.allclose(np.abs(np.sum(up.rotations[::4] * clip.rotations, -1)), 1.0, atol=1e-12)
    assert np.allclose(up.root_translation[::4], clip.root_translation, atol=1e-12)
    # in between: the slerp of the neighbours
    mid, _ = clip.sample(up.times[1::4])
    assert np.allclose(np.abs(np.sum(up.rotations[1::4] * mid, -1)), 1.0, atol=1e-12)
    down = up.resample(30.0)
    assert down.frame_count == clip.frame_count
    assert qdist(down.rotations, clip.rotations) < 1e-12
    odd = clip.resample(25.0)
    assert odd.frame_count == 51 and odd.duration == pytest.approx(2.0)


def test_resample_carries_contacts_and_refuses_bad_rates():
    clip = smooth_clip(canonical_skeleton(), frames=10, fps=10.0)
    contacts = np.zeros((10, 2), bool)
    contacts[3:6, 0] = True
    clip = clip.replace(contacts=contacts)
    up = resample(clip, 20.0)
    assert up.contacts.shape == (19, 2) and up.contacts[6:11, 0].all() and not up.contacts[:5, 0].any() and not up.contacts[:, 1].any()
    with pytest.raises(ClipError, match="fps: must be a positive number, got -3.0"):
        clip.resample(-3)


# -- blending --------------------------------------------------------------------------------


def test_blend_of_two_poses_is_nlerp_and_ignores_quaternion_sign():
    a = Rotation.from_euler("y", [[0], [10], [20]], degrees=True).as_quat()[None, None]     # (1, 1, 3, 4)
    b = Rotation.from_euler("y", [[60], [70], [80]], degrees=True).as_quat()[None, None]
    rot, root = blend(np.concatenate([a, b]), [1.0, 1.0])
    assert root is None and rot.shape == (1, 3, 4)
    assert np.allclose(Rotation.from_quat(rot[0]).as_euler("yxz", degrees=True)[:, 0], [30, 40, 50])
    rot2, _ = blend(np.concatenate([a, -b]), [3.0, 3.0])                    # same rotations, flipped sign
    assert np.allclose(np.abs(np.sum(rot2 * rot, -1)), 1.0, atol=1e-12)
    one, _ = blend(np.concatenate([a, b]), [1.0, 0.0])
    assert np.allclose(np.abs(np.sum(one[0] * a[0, 0], -1)), 1.0, atol=1e-12)


def test_blend_many_characters_with_per_character_weights_and_roots():
    rng = np.random.default_rng(0)
    k, n, j = 3, 500, 5
    rot = Rotation.random(k * n * j, random_state=1).as_quat().reshape(k, n, j, 4)
    roots = rng.normal(size=(k, n, 3))
    w = rng.uniform(0, 1, size=(k, n))
    out, r = blend(rot, w, roots)
    assert out.shape == (n, j, 4) and r.shape == (n, 3)
    wn = w / w.sum(0)
    assert np.allclose(r, np.einsum("kn,knc->nc", wn, roots))
    # each character equals its own blend computed alone
    for i in (0, 17, 499):
        alone, ra = blend(rot[:, i:i + 1], w[:, i], roots[:, i:i + 1])
        assert np.allclose(alone[0], out[i]) and np.allclose(ra[0], r[i])
    assert np.allclose(np.linalg.norm(out, axis=-1), 1.0)


@pytest.mark.parametrize("weights,match", [
    ([1.0, -0.5], r"weights: negative weight -0.5 at index \(1, 0\)"),
    ([0.0, 0.0], "weights: character 0 has total weight 0; need > 0"),
    ([1.0, 2.0, 3.0], r"weights: expected shape \(2,\) or \(2, 1\), got \(3,\)"),
])
def test_blend_refuses_bad_weights(weights, match):
    rot = np.tile(quat.IDENTITY, (2, 1, 3, 1))
    with pytest.raises(ClipError, match=match):
        blend(rot, weights)


# -- the crowd sampler -------------------------------------------------------------------------


def bank_clips():
    sk = canonical_skeleton()
    return [smooth_clip(sk, frames=f, fps=fps, seed=s) for f, fps, s in ((31, 30.0, 0), (121, 60.0, 1),
                                                                          (1, 30.0, 2), (45, 24.0, 3))]


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("loop", [False, True])
def test_clip_bank_single_layer_equals_clip_sample(backend, loop):
    if backend == "numba" and not kinematics.have_numba():
        pytest.skip("numba is not installed")
    clips = bank_clips()
    bank = ClipBank(clips, backend=backend)
    rng = np.random.default_rng(3)
    n = 400
    idx = rng.integers(0, len(clips), n)
    times = rng.uniform(-1.0, 4.0, n)
    rot, root = bank.sample(idx, times, loop=loop)
    assert rot.dtype == np.float32 and rot.shape == (n, 22, 4) and root.shape == (n, 3)
    for c, clip in enumerate(clips):
        sel = idx == c
        ref_rot, ref_root = clip.sample(times[sel], loop=loop, interpolation="nlerp")
        assert np.abs(np.abs(np.sum(rot[sel] * ref_rot, -1)) - 1).max() < 1e-5
        assert np.abs(root[sel] - ref_root).max() < 1e-5


def test_clip_bank_blends_layers_like_blend_and_backends_agree():
    clips = bank_clips()
    rng = np.random.default_rng(4)
    n, k = 600, 3
    idx = rng.integers(0, len(clips), (n, k))
    times = rng.uniform(0.0, 3.0, (n, k))
    w = rng.uniform(0.0, 1.0, (n, k))
    w[::7, 1] = 0.0
    rot, root = ClipBank(clips, backend="numpy").sample(idx, times, w)
    per_layer = [[c.sample(times[i:i + 1, kk], loop=True, interpolation="nlerp") for kk, c in
                  enumerate(clips[m] for m in idx[i])] for i in range(0, n, 50)]
    for row, i in zip(per_layer, range(0, n, 50)):
        ref, ref_root = blend(np.stack([r for r, _ in row]), w[i], np.stack([p for _, p in row]))
        assert np.abs(np.abs(np.sum(rot[i] * ref[0], -1)) - 1).max() < 1e-5
        assert np.abs(root[i] - ref_root[0]).max() < 1e-5
    if kinematics.have_numba():
        out = (np.empty((n, 22, 4), np.float32), np.empty((n, 3), np.float32))
        rot_nb, root_nb = ClipBank(clips, backend="numba").sample(idx, times, w, out=out)
        assert rot_nb is out[0]
        assert np.abs(rot_nb - rot).max() < 1e-5 and np.abs(root_nb - root).max() < 1e-5


def test_clip_bank_refuses_bad_input():
    clips = bank_clips()
    bank = ClipBank(clips, backend="numpy")
    with pytest.raises(ClipError, match=r"clip_index: 4 at index \(1, 0\) is out of range \(the bank holds 4"):
        bank.sample([0, 4], [0.0, 0.0])
    with pytest.raises(ClipError, match="character 0 has total weight 0"):
        bank.sample([[0, 1]], [[0.0, 0.0]], [[0.0, 0.0]])
    other = Skeleton.from_positions(["a", "b"], [-1, 0], np.zeros((2, 3)))
    with pytest.raises(ClipError, match=r"clips\[1\] 'x': skeleton differs from clips\[0\]'s: joint 0 is 'hips'"):
        ClipBank([clips[0], Clip(other, 30, np.tile(quat.IDENTITY, (2, 2, 1)), np.zeros((2, 3)), name="x")])


# -- root motion -------------------------------------------------------------------------------


@pytest.mark.parametrize("turn", [0.0, 1.3])
def test_root_motion_split_and_recombination_reproduce_the_clip(turn):
    clip = smooth_clip(canonical_skeleton(), frames=90, fps=30.0, seed=6, turn=turn, amplitude=0.3)
    in_place, motion = clip.split_root_motion()
    assert np.allclose(in_place.root_translation[:, [0, 2]], 0.0)
    assert np.allclose(in_place.root_translation[:, 1], clip.root_translation[:, 1])
    assert np.allclose(heading(in_place.rotations[:, 0]), 0.0, atol=1e-9)
    again = apply_root_motion(in_place, motion)
    assert again.name == clip.name
    assert np.abs(again.root_translation - clip.root_translation).max() < 1e-9
    assert qdist(again.rotations, clip.rotations) < 1e-12
    _, p0 = global_pose(clip.skeleton, clip.rotations, clip.root_translation)
    _, p1 = global_pose(again.skeleton, again.rotations, again.root_translation)
    assert np.abs(p0 - p1).max() < 1e-9


def test_smoothed_heading_keeps_the_pelvis_swing_in_place_and_still_recombines():
    sk = canonical_skeleton()
    t = np.arange(120) / 60.0
    swing = np.radians(6.0) * np.sin(2 * np.pi * t)                 # one pelvis swing a second
    rot = np.tile(quat.IDENTITY, (120, sk.joint_count, 1))
    rot[:, 0] = yaw_quaternion(0.5 * t + swing)                     # turning while walking
    root = np.column_stack([np.sin(0.5 * t), np.full(120, 0.9), np.cos(0.5 * t)])
    clip = Clip(sk, 60.0, rot, root)
    in_place, m = clip.split_root_motion(heading_smoothing=1.0)
    assert np.abs(np.diff(m.yaw_rate[5:-5])).max() < 0.01             # the path turns smoothly
    kept = heading(in_place.rotations[:, 0])
    assert np.abs(kept[20:-20] - swing[20:-20]).max() < np.radians(0.5)  # the swing stays in place
    again = apply_root_motion(in_place, m)
    assert qdist(again.rotations, clip.rotations) < 1e-12
    assert np.abs(again.root_translation - clip.root_translation).max() < 1e-9
    with pytest.raises(ClipError, match="heading_smoothing: must be >= 0 seconds, got -1"):
        clip.split_root_motion(heading_smoothing=-1)


def test_root_motion_of_a_straight_walk_and_replay_elsewhere():
    sk = canonical_skeleton()
    t = np.arange(60) / 30.0
    rot = np.tile(quat.IDENTITY, (60, sk.joint_count, 1))
    rot[:, 0] = yaw_quaternion(np.full(60, np.pi / 2))        # facing +X
    root = np.column_stack([1.5 * t, np.full(60, 0.93), np.zeros(60)])
    clip = Clip(sk, 30.0, rot, root)
    in_place, m = split_root_motion(clip)
    assert np.allclose(m.heading, np.pi / 2) and np.allclose(m.yaw_rate, 0.0)
    assert np.allclose(m.velocity, [0.0, 0.0, 1.5])                    # forward in its own frame
    assert np.allclose(m.speed, 1.5)
    moved = apply_root_motion(in_place, m, start=[5.0, 0.0, 5.0], start_heading=np.pi)   # facing -Z
    assert np.allclose(moved.root_translation[-1], [5.0, 0.93, 5.0 - 1.5 * t[-1]])
    assert np.allclose(heading(moved.rotations[:, 0]), np.pi)


# -- mirroring ---------------------------------------------------------------------------------


def test_mirror_pairs_by_naming_convention():
    names = ["Hips", "LHipJoint", "RHipJoint", "LeftUpLeg", "RightUpLeg", "lfemur", "rfemur", "root",
             "upperleg01.L", "upperleg01.R", "leftHand", "rightHand", "mixamorig:LeftArm", "mixamorig:RightArm",
             "lowerback", "Spine", "left_knee", "right_knee"]
    pairs = mirror_pairs(names)
    expect = {"LHipJoint": "RHipJoint", "LeftUpLeg": "RightUpLeg", "lfemur": "rfemur", "upperleg01.L": "upperleg01.R",
              "leftHand": "rightHand", "mixamorig:LeftArm": "mixamorig:RightArm", "left_knee": "right_knee"}
    assert pairs == {**expect, **{v: k for k, v in expect.items()}}


@pytest.mark.parametrize("variant", ["canonical", "reframed"])
def test_mirrored_positions_are_reflections_of_the_twins(variant):
    sk = canonical_skeleton()
    if variant == "reframed":
        sk = reframed(sk, seed=3)
    clip = smooth_clip(sk, frames=30, seed=7, turn=0.7)
    clip = clip.replace(contacts=np.column_stack([np.arange(30) < 10, np.arange(30) > 20]))
    m = mirror(clip)
    _, p = global_pose(sk, clip.rotations, clip.root_translation)
    _, pm = global_pose(sk, m.rotations, m.root_translation)
    twin = [sk.index[mirror_name(n)] for n in sk.names]
    assert np.abs(pm - p[:, twin] * [-1, 1, 1]).max() < 1e-9
    assert np.array_equal(m.contacts, clip.contacts[:, ::-1])
    back = mirror(m)
    assert qdist(back.rotations, clip.rotations) < 1e-12
    assert np.allclose(back.root_translation, clip.root_translation)


def test_mirror_with_explicit_pairs_and_errors():
    sk = Skeleton.from_positions(["pelvis", "a", "b"], [-1, 0, 0], [[0, 1, 0], [0.1, 0.5, 0], [-0.1, 0.5, 0]])
    clip = smooth_clip(sk, frames=5)
    m = mirror(clip, {"a": "b", "b": "a"})
    _, p = global_pose(sk, clip.rotations, clip.root_translation)
    _, pm = global_pose(sk, m.rotations, m.root_translation)
    assert np.allclose(pm, p[:, [0, 2, 1]] * [-1, 1, 1])
    with pytest.raises(ClipError, match="pairs: joint 'c' is not in the skeleton"):
        mirror(clip, {"a": "c", "c": "a"})
    with pytest.raises(ClipError, match="pairs must be symmetric"):
        mirror(clip, {"a": "b", "b": "pelvis"})
    with pytest.raises(ClipError, match="the root joint 'pelvis' must be its own mirror"):
        mirror(clip, {"pelvis": "a", "a": "pelvis"})


def test_mirror_of_cmu_walk_swaps_feet(shared_data):
    from motions import bvh
    from motions.contacts import detect_contacts

    clip = bvh.read(shared_data / "bvh/cmu/cmu_02_walk.bvh", scale=0.056444).slice(1)
    m = clip.mirror()
    feet = ("LeftFoot", "RightFoot")
    c0 = detect_contacts(clip, *feet)
    c1 = detect_contacts(m, *feet)
    assert (c0[:, ::-1] == c1).mean() > 0.97
    _, p = global_pose(clip.skeleton, clip.rotations, clip.root_translation)
    _, pm = global_pose(m.skeleton, m.rotations, m.root_translation)
    sk = clip.skeleton
    # the CMU skeleton is only nearly symmetric: the mirrored feet land within a few cm
    diff = pm[:, sk.index["LeftFoot"]] - p[:, sk.index["RightFoot"]] * [-1, 1, 1]
    assert np.abs(diff).max() < 0.05


def test_slice_and_replace():
    clip = smooth_clip(canonical_skeleton(), frames=10)
    s = clip.slice(1)
    assert s.frame_count == 9 and np.array_equal(s.rotations, clip.rotations[1:])
    assert clip.slice(2, 4).frame_count == 2
    with pytest.raises(ClipError, match="slice: frames 5:5 of a 10-frame clip are empty"):
        clip.slice(5, 5)
    with pytest.raises(ClipError, match=r"replace: unknown field\(s\) \['speed'\]"):
        clip.replace(speed=2)


# -- loops ------------------------------------------------------------------------------------


def cyclic_clip(sk, cycle=36, frames=None, fps=30.0, seed=0, amplitude=0.5, speed=1.2):
    """A seamless loop of ``cycle`` frame intervals (``frames`` defaults to cycle + 1, the
    last frame equal to the first): every joint's rotation vector a sum of sines of the
    cycle's period and its second harmonic; the root walks along +Z at ``speed``, swaying
    3 cm and bobbing 2 cm with the cycle."""
    rng = np.random.default_rng(seed)
    frames = cycle + 1 if frames is None else frames
    phase = 2 * np.pi * np.arange(frames) / cycle
    harmonic = rng.integers(1, 3, size=(sk.joint_count, 3))
    offset = rng.uniform(0, 2 * np.pi, size=(sk.joint_count, 3))
    rv = amplitude * np.sin(harmonic * phase[:, None, None] + offset)
    rot = Rotation.from_rotvec(rv.reshape(-1, 3)).as_quat().reshape(frames, sk.joint_count, 4)
    rot = quat.multiply(rot, sk.rest_rotation)
    root = np.tile(sk.rest_translation[0], (frames, 1))
    root[:, 0] += 0.03 * np.sin(phase)
    root[:, 1] += 0.02 * np.sin(2 * phase)
    root[:, 2] += speed * np.arange(frames) / fps
    return Clip(sk, fps, rot, root, name="cycle")


def drifted(clip, degrees=20.0, power=1.0, height=0.03, seed=1):
    """``clip`` with a seam offset: each joint turned by ``u**power * degrees`` (u = 0 at
    the first frame, 1 at the last) about its own random axis, the root raised by
    ``u**power * height`` metres. Returns the clip and the (J, 3) axes."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(clip.skeleton.joint_count, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    u = (np.arange(clip.frame_count) / (clip.frame_count - 1)) ** power
    turn = Rotation.from_rotvec((u[:, None, None] * np.radians(degrees) * axes).reshape(-1, 3))
    rot = quat.multiply(clip.rotations, turn.as_quat().reshape(clip.rotations.shape))
    root = np.array(clip.root_translation)
    root[:, 1] += u * height
    return clip.replace(rotations=rot, root_translation=root), axes


def angles(a, b):
    """Degrees between unit quaternions (..., 4) (atan2, exact near 0 unlike arccos)."""
    d = quat.multiply(quat.conjugate(a), b)
    return np.degrees(2 * np.arctan2(np.linalg.norm(d[..., :3], axis=-1), np.abs(d[..., 3])))


def test_seam_report_of_a_seamless_loop_and_of_one_with_a_known_offset():
    clean = cyclic_clip(canonical_skeleton())
    r = loop_seam_report(clean)
    assert r.pop.max() < 1e-6 and abs(r.root_height_jump) < 1e-12
    assert np.all(r.seam_step <= 1.5 * r.step_p95 + 1e-9)   # the wrap changes as the inside does
    assert np.linalg.norm(r.root_velocity_jump) <= 1.5 * r.root_velocity_change_p95
    bad, _ = drifted(clean, degrees=20.0, height=0.03)
    r = loop_seam_report(bad)
    np.testing.assert_allclose(r.pop, 20.0, atol=1e-6)       # every joint pops by the offset
    assert r.root_height_jump == pytest.approx(0.03, abs=1e-12)
    joint, step, p95 = r.worst()
    assert step > 1.5 * p95 and r.ratio().max() > 1.5 and joint in r.joints
    assert "pop 20.0 deg" in r.summary()


def test_make_loop_removes_a_known_seam_offset():
    clean = cyclic_clip(canonical_skeleton())
    bad, _ = drifted(clean, degrees=20.0, height=0.03)
    fixed = make_loop(bad, keep_facing=False)
    assert fixed.frame_count == clean.frame_count
    # a linear drift is exactly what loop closure takes out: the clean loop comes back
    assert angles(fixed.rotations, clean.rotations).max() < 1e-6
    np.testing.assert_allclose(fixed.root_translation, clean.root_translation, atol=1e-12)
    r, ref = loop_seam_report(fixed), loop_seam_report(clean)
    assert r.pop.max() < 1e-6 and abs(r.root_height_jump) < 1e-12
    np.testing.assert_allclose(r.seam_step, ref.seam_step, atol=1e-6)   # as the clean loop's wrap
    assert np.all(r.seam_step <= 1.5 * r.step_p95)
    # keep_facing (the default) turns the whole cycle about +Y back to the input's mean facing
    facing = make_loop(bad)
    sk = clean.skeleton

    def mean_heading(clip):
        return np.angle(np.mean(np.exp(1j * heading(clip.rotations[:-1, 0], sk.rest_rotation[0]))))

    assert mean_heading(facing) == pytest.approx(mean_heading(bad), abs=1e-9)
    assert abs(mean_heading(fixed) - mean_heading(bad)) > np.radians(1)
    assert angles(facing.rotations[:, 1:], fixed.rotations[:, 1:]).max() < 1e-6
    turn = quat.multiply(facing.rotations[:, 0], quat.conjugate(fixed.rotations[:, 0]))   # world-frame
    assert np.abs(turn[:, [0, 2]]).max() < 1e-9 and np.ptp(turn[:, 1] * np.sign(turn[:, 3])) < 1e-9
    assert loop_seam_report(facing).pop.max() < 1e-6


def test_make_loop_leaves_the_inside_almost_unchanged():
    clean = cyclic_clip(canonical_skeleton(), seed=3)
    bad, _ = drifted(clean, degrees=20.0, power=2.0, seed=4)     # a drift bunched at the end
    fixed = make_loop(bad, keep_facing=False)
    n = fixed.frame_count - 1
    r = loop_seam_report(fixed)
    assert r.pop.max() < 1e-6
    assert np.all(r.seam_step <= 1.5 * r.step_p95)
    # bound stated by make_loop: frame i turns by u[i] * pop (here <= 20 degrees), and each
    # per-frame change alters by at most pop / n
    u = np.arange(n + 1) / n
    moved = angles(fixed.rotations, bad.rotations)
    assert np.all(moved <= 20.0 * u[:, None] + 1e-6)
    step_bad = angles(bad.rotations[:-1], bad.rotations[1:])
    step_fixed = angles(fixed.rotations[:-1], fixed.rotations[1:])
    assert np.abs(step_fixed - step_bad).max() <= 20.0 / n + 1e-6
    # and the result is within (u - u^2) * 20 <= 5 degrees of the clean loop
    assert angles(fixed.rotations, clean.rotations).max() <= 5.0 + 1e-6


def test_make_loop_can_match_the_velocity_across_the_wrap():
    clean = cyclic_clip(canonical_skeleton(), seed=5)
    n = clean.frame_count - 1
    u = np.arange(n + 1) / n
    root = np.array(clean.root_translation)
    root[:, 0] += 0.5 * (u * u - u)                              # sideways: 0.5 m/s kink at the wrap
    kinked = clean.replace(root_translation=root)
    before = loop_seam_report(kinked)
    assert before.pop.max() < 1e-6 and np.linalg.norm(before.root_velocity_jump) > 0.4
    plain = make_loop(kinked)
    assert np.linalg.norm(loop_seam_report(plain).root_velocity_jump) > 0.4   # closure alone keeps it
    fixed = make_loop(kinked, match_velocity=True)
    after = loop_seam_report(fixed)
    assert np.linalg.norm(after.root_velocity_jump) < 1e-6
    np.testing.assert_allclose(fixed.root_translation[-1] - fixed.root_translation[0],
                               kinked.root_translation[-1] - kinked.root_translation[0], atol=1e-12)
    np.testing.assert_allclose(fixed.root_translation, clean.root_translation, atol=1e-9)
    assert after.pop.max() < 1e-6 and np.all(after.seam_accel <= 1.5 * after.accel_p95 + 1e-6)


def test_make_loop_keeps_planted_feet_where_they_were():
    sk = canonical_skeleton()
    bad, _ = drifted(cyclic_clip(sk, seed=6), degrees=15.0)
    contacts = np.zeros((bad.frame_count, 2), bool)
    contacts[10:17, 0] = True                                    # left planted over frames 10..16
    contacts[22:29, 1] = True                                    # right over 22..28
    feet = [sk.index["leftFoot"], sk.index["rightFoot"]]

    def feet_at(clip):
        return kinematics.forward_kinematics(sk, clip.rotations, clip.root_translation)[:, feet][..., :3, 3]

    aware = make_loop(bad, contacts=contacts, feet=("leftFoot", "rightFoot"), keep_facing=False)
    blind = make_loop(bad, keep_facing=False)
    assert loop_seam_report(aware).pop.max() < 1e-6
    p, pa, pb = feet_at(bad), feet_at(aware), feet_at(blind)
    for k, frames in ((0, slice(10, 17)), (1, slice(22, 29))):
        assert np.abs(pa[frames, k] - p[frames, k]).max() < 1e-9  # the plants are untouched
        assert np.abs(pb[frames, k] - p[frames, k]).max() > 0.01  # which a plain ramp is not
    assert aware.contacts is None
    withc = make_loop(bad.replace(contacts=contacts), contacts=True, feet=feet)
    assert withc.contacts.shape == contacts.shape and np.array_equal(withc.contacts[-1], contacts[0])
    with pytest.raises(ClipError, match="feet: contacts need"):
        make_loop(bad, contacts=contacts)


def test_loop_cut_finds_the_cycle_in_a_longer_clip():
    sk = canonical_skeleton()
    long = cyclic_clip(sk, cycle=30, frames=35, seed=7)           # a cycle and 4 frames more
    s, e = loop_cut(long, max_trim=0.2)
    assert e - s == 30
    assert angles(long.rotations[s], long.rotations[e]).max() < 1e-6
    fixed = make_loop(long, max_trim=0.2)
    assert fixed.frame_count == 31 and loop_seam_report(fixed).pop.max() < 1e-6
    assert angles(fixed.rotations, long.rotations[s:e + 1]).max() < 1e-6
    assert loop_cut(long, max_trim=0.0) == (0, 34)
    with pytest.raises(ClipError, match="max_trim"):
        loop_cut(long, max_trim=0.7)
    with pytest.raises(ClipError, match="at least 4 frames"):
        make_loop(long.slice(0, 3))


@pytest.mark.parametrize("turn", [0.0, 0.6])
def test_repeat_loop_carries_each_cycle_on(turn):
    sk = canonical_skeleton()
    clip = cyclic_clip(sk, cycle=20, seed=8)
    n = clip.frame_count - 1
    rot = np.array(clip.rotations)
    rot[:, 0] = quat.multiply(yaw_quaternion(turn * np.arange(n + 1) / n), rot[:, 0])
    clip = clip.replace(rotations=rot)
    if turn:
        assert loop_seam_report(clip).pop[0] > 30 and loop_seam_report(clip, keep_turn=True).pop[0] < 1e-6
    long = repeat_loop(clip, 3, keep_turn=bool(turn))
    assert long.frame_count == 3 * n + 1
    h = np.unwrap(heading(long.rotations[:, 0], sk.rest_rotation[0]))
    h0 = np.unwrap(heading(clip.rotations[:, 0], sk.rest_rotation[0]))
    np.testing.assert_allclose(h[n:2 * n + 1] - h0, turn, atol=1e-9)
    mid = long.slice(n, 2 * n + 1)
    stride = (clip.root_translation[-1] - clip.root_translation[0]) * [1, 0, 1]
    np.testing.assert_allclose(mid.root_translation[0], clip.root_translation[0] + stride, atol=1e-12)
    np.testing.assert_allclose(mid.root_translation[:, 1], clip.root_translation[:, 1], atol=1e-12)
    assert angles(mid.rotations[:, 1:], clip.rotations[:, 1:]).max() < 1e-9
    with pytest.raises(ClipError, match="count"):
        repeat_loop(clip, 0)


# -- interior jumps ---------------------------------------------------------------------------


def stitched(clip, joint, frame, degrees=15.0):
    """``clip`` (a loop) with a jump of ``degrees`` in ``joint`` from ``frame`` to
    ``frame + 1``, as where two mocap halves were stitched: from ``frame + 1`` on the
    joint is turned by ``degrees`` about the axis it moves about there (a jump along its
    motion), easing back to 0 at the last frame (so the loop's own seam stays closed).
    Returns the clip and the offsets (T,) degrees."""
    n = clip.frame_count - 1
    t = np.arange(n + 1)
    w = np.where(t > frame, (n - t) / (n - frame - 1), 0.0) * degrees
    j = clip.skeleton.index[joint]
    rot = np.array(clip.rotations)
    step = Rotation.from_quat(quat.multiply(quat.conjugate(rot[frame, j]), rot[frame + 1, j])).as_rotvec()
    axis = step / np.linalg.norm(step)
    turn = Rotation.from_rotvec(np.radians(w)[:, None] * axis).as_quat()
    rot[:, j] = quat.multiply(rot[:, j], turn)
    return clip.replace(rotations=rot), w


def steps_deg(clip):
    """(T - 1, J) degrees from each frame to the next."""
    return angles(clip.rotations[:-1], clip.rotations[1:])


def test_interior_jumps_finds_an_injected_step_and_nothing_in_smooth_motion():
    sk = canonical_skeleton()
    for seed in range(4):                                        # smooth loops, slow to fast
        for amplitude in (0.3, 0.8, 1.2):
            clean = cyclic_clip(sk, seed=seed, amplitude=amplitude)
            assert interior_jumps(clean) == [] and interior_jumps(clean, loop=False) == []
    clean = cyclic_clip(sk, seed=2)
    bad, _ = stitched(clean, "leftUpperLeg", 17)
    for loop in (True, False):
        found = interior_jumps(bad, loop=loop)
        assert [(j.frame, j.joint) for j in found] == [(17, "leftUpperLeg")]
        jump = found[0]
        assert jump.degrees == pytest.approx(steps_deg(bad)[17, sk.index["leftUpperLeg"]])
        assert jump.degrees > jump.typical and jump.score > 8
        assert jump.excess == pytest.approx(15.0, abs=1.5)          # the step less its neighbours' mean
    # a jump in a slow joint is still found; a smaller one scores less
    small, _ = stitched(clean, "rightLowerArm", 9, degrees=8.0)
    assert [(j.frame, j.joint) for j in interior_jumps(small)] == [(9, "rightLowerArm")]
    with pytest.raises(ClipError, match="at least 4 frames"):
        interior_jumps(clean.slice(0, 3))
    with pytest.raises(ClipError, match="factor"):
        interior_jumps(clean, factor=0)


@pytest.mark.parametrize("before", [0.5, 1.0, 0.0])
def test_remove_jumps_takes_out_an_injected_step(before):
    sk = canonical_skeleton()
    clean = cyclic_clip(sk, seed=2)
    n, k, degrees = clean.frame_count - 1, 17, 15.0
    bad, _ = stitched(clean, "leftUpperLeg", k, degrees)
    j = sk.index["leftUpperLeg"]
    excess = interior_jumps(bad)[0].excess          # the step less its neighbours' mean, ~ degrees
    fixed = remove_jumps(bad, before=before)
    assert interior_jumps(fixed) == []
    assert fixed.frame_count == bad.frame_count and fixed.name == bad.name
    s_clean, s_bad, s_fixed = steps_deg(clean), steps_deg(bad), steps_deg(fixed)
    assert s_bad[k, j] > s_clean[k, j] + 5                       # the jump
    # bound: the stitch added degrees / (n - k - 1) to every later step, the closure adds
    # its excess / n to every step: each step of the joint is within the sum of the clean loop's
    assert np.abs(s_fixed[:, j] - s_clean[:, j]).max() <= degrees / (n - k - 1) + 1.05 * excess / n
    others = np.arange(sk.joint_count) != j
    assert angles(fixed.rotations[:, others], bad.rotations[:, others]).max() < 1e-9   # untouched
    np.testing.assert_array_equal(fixed.root_translation, bad.root_translation)
    # the frames either side of the jump move by their share of the excess
    moved = angles(fixed.rotations[[k, k + 1], j], bad.rotations[[k, k + 1], j])
    np.testing.assert_allclose(moved, [before * excess, (1 - before) * excess], atol=0.05 * excess + 1e-9)
    # the loop stays closed and its wrap changes by the joint's share of the excess at most
    r0, r1 = loop_seam_report(bad), loop_seam_report(fixed)
    assert r1.pop.max() < 1e-6
    np.testing.assert_allclose(r1.seam_step[others], r0.seam_step[others], atol=1e-9)
    assert abs(r1.seam_step[j] - r0.seam_step[j]) <= 1.05 * excess / n
    assert angles(remove_jumps(clean).rotations, clean.rotations).max() < 1e-9   # nothing to take out
    with pytest.raises(ClipError, match="before"):
        remove_jumps(bad, before=1.5)


def test_remove_jumps_smooths_a_root_step_and_keeps_the_stride():
    sk = canonical_skeleton()
    clean = cyclic_clip(sk, seed=3)
    n, k = clean.frame_count - 1, 11
    t = np.arange(n + 1)
    root = np.array(clean.root_translation)
    root[:, 0] += np.where(t > k, (n - t) / (n - k - 1), 0.0) * 0.02     # a 2 cm sideways step
    bad = clean.replace(root_translation=root)
    fixed = remove_jumps(bad)
    np.testing.assert_allclose(fixed.root_translation[-1] - fixed.root_translation[0],
                               bad.root_translation[-1] - bad.root_translation[0], atol=1e-12)
    step = np.diff(fixed.root_translation, axis=0)
    ref = np.diff(clean.root_translation, axis=0)
    # the 2 cm step is gone; the rest moved by the stitch's 2 cm / (n - k - 1) per step and
    # the closure's (about 2 cm) / n
    assert np.abs(np.diff(bad.root_translation, axis=0) - ref).max() > 0.019
    assert np.abs(step - ref).max() <= 0.02 / (n - k - 1) + 0.02 / n + 1e-9
    assert angles(fixed.rotations, bad.rotations).max() < 1e-9
    r = loop_seam_report(fixed)
    assert r.pop.max() < 1e-6 and np.linalg.norm(r.root_velocity_jump) <= 1.5 * r.root_velocity_change_p95


def test_remove_jumps_keeps_planted_feet_where_they_were():
    sk = canonical_skeleton()
    bad, _ = stitched(cyclic_clip(sk, seed=6), "leftUpperLeg", 17, 12.0)
    contacts = np.zeros((bad.frame_count, 2), bool)
    contacts[22:29, 0] = True                                    # left planted after the jump
    contacts[3:9, 1] = True
    feet = [sk.index["leftFoot"], sk.index["rightFoot"]]

    def feet_at(clip):
        return kinematics.forward_kinematics(sk, clip.rotations, clip.root_translation)[:, feet][..., :3, 3]

    aware = remove_jumps(bad, contacts=contacts, feet=("leftFoot", "rightFoot"))
    blind = remove_jumps(bad)
    assert interior_jumps(aware) == [] and interior_jumps(blind) == []
    p, pa, pb = feet_at(bad), feet_at(aware), feet_at(blind)
    assert np.abs(pa[22:29, 0] - p[22:29, 0]).max() < 1e-9       # the plant is untouched
    assert np.abs(pb[22:29, 0] - p[22:29, 0]).max() > 0.005      # which a plain ramp is not
    assert loop_seam_report(aware).pop.max() < 1e-6
    with pytest.raises(ClipError, match="feet: contacts need"):
        remove_jumps(bad, contacts=contacts)
