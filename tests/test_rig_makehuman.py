"""The rigger against real ground truth: the MakeHuman body (true joints from its
joint cubes, its own skinning weights), its shape variants, holes, extra components,
a subdivided copy, and the Khronos rigged samples re-rigged from their meshes."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import trimesh
from rig_checks import flank_motion, shoulder_stretch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from avatars import gltf
from capture.rigging import RigSettings, WeightSettings, rig_mesh
from capture.rigging import makehuman_truth as mt
from motions import forward_kinematics, quat
from motions.humanoid import CANONICAL_BONES

MEAN_BOUND = 0.015          # metres, mean over the 15 true joints
MAX_BOUND = 0.04


@pytest.fixture(scope="module")
def mh_root(shared_data):
    root = shared_data / "makehuman"
    if not (root / "base.obj").is_file():
        pytest.skip(f"MakeHuman data not found in {root}")
    return root


def joint_errors(avatar, truth: dict) -> dict:
    pos = dict(zip(avatar.skeleton.names, avatar.skeleton.rest_positions))
    return {k: float(np.linalg.norm(pos[k] - p)) for k, p in truth.items()}


def assert_within_bounds(err: dict, what: str, mean_bound: float = MEAN_BOUND):
    e = np.array(list(err.values()))
    worst = max(err, key=err.get)
    assert e.mean() <= mean_bound and e.max() <= MAX_BOUND, (
        f"{what}: mean {e.mean() * 100:.2f} cm, max {e.max() * 100:.2f} cm ({worst})")


@pytest.fixture(scope="module")
def base_rig(mh_root):
    body = mt.truth_body(root=mh_root)
    avatar, report = rig_mesh(body.vertices, body.faces)
    return body, avatar, report


def test_truth_loader(mh_root):
    base = mt.load_base(mh_root)
    assert base.vertices.shape == (19158, 3)
    body = mt.truth_body(root=mh_root)
    assert len(body.vertices) == 13380
    assert 1.6 < body.height < 1.72                              # decimetres -> metres
    j = body.joints
    assert j["leftUpperArm"][0] > 0 > j["rightUpperArm"][0]      # MakeHuman's l is +x
    assert j["head"][1] > j["neck"][1] > j["hips"][1] > j["leftLowerLeg"][1] > j["leftFoot"][1]
    tall = mt.truth_body("tall_muscular_male", root=mh_root)
    assert tall.height > 1.9 and tall.joints["head"][1] > j["head"][1]
    W = mt.canonical_weights(root=mh_root)
    assert np.allclose(W[:13380].sum(1), 1.0)


@pytest.mark.parametrize("name", [None, "average_male", "average_female", "tall_muscular_male",
                                  "short_thin_female"])
def test_joints_of_makehuman_bodies(mh_root, name):
    body = mt.truth_body(name, root=mh_root)
    avatar, report = rig_mesh(body.vertices, body.faces)
    assert report.confidence >= 0.75
    assert_within_bounds(joint_errors(avatar, body.joints), body.name)


def test_body_with_eyes_teeth_hair_and_other_components(mh_root):
    body = mt.truth_body(groups=("body",) + mt.EXTRA_GROUPS, root=mh_root)
    edges = np.concatenate([body.faces[:, [0, 1]], body.faces[:, [1, 2]]])
    graph = coo_matrix((np.ones(len(edges)), edges.T), shape=(len(body.vertices),) * 2)
    assert connected_components(graph, directed=False)[0] >= 8        # several pieces
    avatar, _ = rig_mesh(body.vertices, body.faces)
    assert_within_bounds(joint_errors(avatar, body.joints), "body + helpers")
    assert np.allclose(avatar.mesh.weights.sum(1), 1.0, atol=1e-6)    # every piece weighted


def _bend_knees(body, weights, degrees: float):
    """The body standing with bent knees, skinned with MakeHuman's own weights
    (``weights`` (V, J), canonical columns): each thigh swung forward about its hip
    joint and each shank back about its knee by ``degrees``, the feet level. Returns
    the vertices and the moved true joints."""
    names = [b for b, _ in CANONICAL_BONES]
    t = np.radians(degrees)

    def rx(a):
        return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])

    v = body.vertices.astype(np.float64)
    truth = dict(body.joints)
    posed = v * weights.sum(1, keepdims=True)
    for side in ("left", "right"):
        hip, knee, ankle = (body.joints[f"{side}{n}"] for n in ("UpperLeg", "LowerLeg", "Foot"))
        knee2 = hip + rx(-t) @ (knee - hip)
        ankle2 = knee2 + rx(t) @ (ankle - knee)
        truth[f"{side}LowerLeg"], truth[f"{side}Foot"] = knee2, ankle2
        for joint, moved in ((f"{side}UpperLeg", hip + (v - hip) @ rx(-t).T),
                             (f"{side}LowerLeg", knee2 + (v - knee) @ rx(t).T),
                             (f"{side}Foot", ankle2 + (v - ankle)), (f"{side}Toes", ankle2 + (v - ankle))):
            w = weights[:, names.index(joint), None]
            posed += w * (moved - v)
    return posed, truth


@pytest.mark.parametrize("name", [None, "average_male"])
def test_body_standing_with_bent_knees(mh_root, name):
    # Knees bent by 24 degrees: the fit keeps to the proportions (on a real leg the bend
    # of the sections' centre line lies well off the knee, pulled by calf and thigh:
    # taking the knee there and the hip a shank's length above it misses by 4-5 cm).
    body = mt.truth_body(name, root=mh_root)
    v, truth = _bend_knees(body, mt.canonical_weights(root=mh_root)[body.source_index], 12.0)
    assert np.linalg.norm(truth["leftLowerLeg"] - body.joints["leftLowerLeg"]) > 0.05
    avatar, _ = rig_mesh(v, body.faces)
    assert_within_bounds(joint_errors(avatar, truth), f"{body.name}, bent knees")


def _arm_drop(joints: dict, side: str) -> float:
    """Degrees below horizontal of the line from the shoulder to the wrist joint, seen
    from the front (the frontal plane)."""
    d = joints[f"{side}Hand"] - joints[f"{side}UpperArm"]
    return float(np.degrees(np.arctan2(-d[1], abs(d[0]))))


def _pose_arms(body, weights, drops: dict):
    """The body with its arms swung up or down about the shoulder joints in the frontal
    plane, skinned with MakeHuman's own weights (``weights`` (V, J), canonical columns)
    like :func:`_bend_knees`: the upper arm, forearm and hand of each side in ``drops``
    turn rigidly (the elbow's bend kept) until the shoulder-to-wrist line lies
    ``drops[side]`` degrees below horizontal; the shoulders (clavicles) and the torso
    stay. Returns the vertices and the moved true joints."""
    names = [b for b, _ in CANONICAL_BONES]
    v = body.vertices.astype(np.float64)
    truth = dict(body.joints)
    posed = v.copy()
    for side, drop in drops.items():
        t = np.radians((_arm_drop(body.joints, side) - drop) * (1.0 if side == "left" else -1.0))
        R = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
        sh = body.joints[f"{side}UpperArm"]
        for j in ("LowerArm", "Hand"):
            truth[f"{side}{j}"] = sh + R @ (body.joints[f"{side}{j}"] - sh)
        w = sum(weights[:, names.index(f"{side}{j}")] for j in ("UpperArm", "LowerArm", "Hand"))
        posed += w[:, None] * ((sh + (v - sh) @ R.T) - v)
    return posed, truth


#: Arm poses (degrees below horizontal, shoulder to wrist): MakeHuman's own arms hang
#: at 46-48 degrees (test_makehumans_arms_hang_in_an_a_pose).
ARM_POSES = {
    "T": {"left": 0.0, "right": 0.0},
    "close": {"left": 78.0, "right": 78.0},         # 12 degrees from vertical
    "T_and_A": {"left": 0.0},                      # the right arm stays in the A-pose
}


def test_makehumans_arms_hang_in_an_a_pose(mh_root):
    for name in (None, "average_female"):
        body = mt.truth_body(name, root=mh_root)
        for side in ("left", "right"):
            assert 40.0 < _arm_drop(body.joints, side) < 50.0, (body.name, side)


def _clearance(body, weights, v, side: str) -> float:
    """Smallest distance (metres) from the forearm and hand of ``side`` to the torso
    and thighs (vertices whose weights are mostly theirs)."""
    from scipy.spatial import cKDTree

    names = [b for b, _ in CANONICAL_BONES]
    cols = lambda js: sum(weights[:, names.index(j)] for j in js)             # noqa: E731
    arm = cols([f"{side}LowerArm", f"{side}Hand"]) > 0.5
    rest = cols(["hips", "spine", "chest", "leftUpperLeg", "rightUpperLeg"]) > 0.5
    return float(cKDTree(v[rest]).query(v[arm])[0].min())


@pytest.mark.parametrize("pose", list(ARM_POSES))
@pytest.mark.parametrize("name", [None, "average_female"])
def test_body_with_arms_in_other_poses(mh_root, name, pose):
    # T-pose, the arms held close to the body (the hands beside the hips, 5 cm clear of
    # them) and one arm in T, one in A: the joint bound, full confidence.
    body = mt.truth_body(name, root=mh_root)
    weights = mt.canonical_weights(root=mh_root)[body.source_index]
    v, truth = _pose_arms(body, weights, ARM_POSES[pose])
    for side in ARM_POSES[pose]:
        assert np.linalg.norm(truth[f"{side}Hand"] - body.joints[f"{side}Hand"]) > 0.15
        assert _clearance(body, weights, v, side) > 0.04, side
    avatar, report = rig_mesh(v, body.faces)
    assert report.confidence >= 0.75, report.checks
    assert_within_bounds(joint_errors(avatar, truth), f"{body.name}, arms {pose}")


def _cut_holes(vertices, faces, count, radius, seed):
    rng = np.random.default_rng(seed)
    centres = vertices[rng.choice(len(vertices), count, replace=False)]
    tri_c = vertices[faces].mean(axis=1)
    keep = np.ones(len(faces), bool)
    for c in centres:
        keep &= np.linalg.norm(tri_c - c, axis=1) > radius
    return faces[keep]


@pytest.mark.parametrize("holes", [1, 5])
def test_body_with_holes(mh_root, holes):
    body = mt.truth_body(root=mh_root)
    faces = _cut_holes(body.vertices, body.faces, holes, 0.03, seed=holes)
    assert len(faces) < len(body.faces)
    avatar, _ = rig_mesh(body.vertices, faces)
    assert_within_bounds(joint_errors(avatar, body.joints), f"{holes} hole(s)")


def test_subdivided_body(mh_root, base_rig):
    # CI size: one subdivision (53K vertices); the benchmark rigs the 334K copy.
    body = mt.truth_body(root=mh_root)
    v, f = trimesh.remesh.subdivide(body.vertices, body.faces)
    avatar, report = rig_mesh(v, f)
    assert len(v) > 50_000
    assert_within_bounds(joint_errors(avatar, body.joints), "subdivided")
    # The coarse heat solve gives the original vertices the weights of the direct solve.
    _, base_avatar, _ = base_rig
    n = len(body.vertices)
    a = _dense(base_avatar.mesh.joints, base_avatar.mesh.weights)
    b = _dense(avatar.mesh.joints[:n], avatar.mesh.weights[:n])
    assert np.abs(a - b).mean() < 0.01


@pytest.mark.slow
def test_subdivided_body_at_334k_vertices(mh_root):
    # The benchmark's size: about 7 s here (3 s of it subdividing), under 0.6 GB.
    body = mt.truth_body(root=mh_root)
    v, f = trimesh.remesh.subdivide_to_size(body.vertices, body.faces, max_edge=0.004, max_iter=20)
    assert len(v) > 330_000
    avatar, report = rig_mesh(v, f)
    assert_within_bounds(joint_errors(avatar, body.joints), f"{len(v)} vertices")
    assert np.allclose(avatar.mesh.weights.sum(1), 1.0, atol=1e-6)


def _dense(joints, weights, j=22):
    W = np.zeros((len(joints), j))
    np.add.at(W, (np.repeat(np.arange(len(joints)), 4), joints.astype(np.int64).ravel()),
              weights.astype(np.float64).ravel())
    return W


def influence_scores(ours: np.ndarray, truth: np.ndarray, threshold: float = 0.1):
    """Precision and recall of each vertex's set of influences (weight > threshold),
    averaged over vertices, and pooled over all (vertex, joint) pairs."""
    A, T = ours > threshold, truth > threshold
    both = (A & T).sum(1)
    per_vertex = (float((both / np.maximum(A.sum(1), 1)).mean()),
                  float((both / np.maximum(T.sum(1), 1)).mean()))
    pooled = (float(both.sum() / A.sum()), float(both.sum() / T.sum()))
    return per_vertex, pooled


def test_weights_against_makehumans_own(mh_root, base_rig):
    body, avatar, _ = base_rig
    truth = mt.canonical_weights(root=mh_root)[body.source_index]
    ours = _dense(avatar.mesh.joints, avatar.mesh.weights)
    (p, r), (pp, pr) = influence_scores(ours, truth)
    assert p >= 0.85 and r >= 0.85, (p, r)
    assert pp >= 0.85 and pr >= 0.85, (pp, pr)
    # Geodesic binding is selectable and holds the same bound.
    geo, _ = rig_mesh(body.vertices, body.faces, settings=RigSettings(weights=WeightSettings(method="geodesic")))
    (gp, gr), (gpp, gpr) = influence_scores(_dense(geo.mesh.joints, geo.mesh.weights), truth)
    assert gp >= 0.85 and gr >= 0.85, (gp, gr)
    assert gpp >= 0.85 and gpr >= 0.85, (gpp, gpr)


def test_export_validates(base_rig, tmp_path, gltf_validator):
    _, avatar, report = base_rig
    path = gltf.write(tmp_path / "makehuman.glb", avatar)
    gltf_validator(path)
    back, _ = gltf.read(path)
    # (The reader lists joints breadth-first, so compare the topology by name.)
    def edges(s):
        return {(n, s.names[p] if p >= 0 else None) for n, p in zip(s.names, s.parents)}
    assert edges(back.skeleton) == edges(avatar.skeleton)
    assert back.bind_error() < 1e-5 and avatar.bind_error() < 1e-5
    assert back.meta["rig"]["confidence"] == pytest.approx(report.confidence)


def _rotation(axis, degrees):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    t = np.radians(degrees) / 2
    return np.concatenate([np.sin(t) * axis, [np.cos(t)]])


def _skin(avatar, rotations):
    world = forward_kinematics(avatar.skeleton, rotations)
    skin = world @ avatar.mesh.inverse_bind.astype(np.float64)
    jt = avatar.mesh.joints.astype(np.int64)
    w = avatar.mesh.weights.astype(np.float64)
    blend = np.einsum("vk,vkij->vij", w, skin[jt])
    v = avatar.mesh.vertices.astype(np.float64)
    return np.einsum("vij,vj->vi", blend[:, :3, :3], v) + blend[:, :3, 3], world[:, :3, 3]


def _volume(v, f):
    t = v[f]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6)


def _segment_distance(p, a, b):
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=-1)


@pytest.mark.parametrize("method", ["heat", "geodesic"])
def test_deforms_well_under_large_joint_rotations(base_rig, method):
    body, avatar, _ = base_rig
    if method != "heat":
        avatar, _ = rig_mesh(body.vertices, body.faces,
                             settings=RigSettings(weights=WeightSettings(method=method)))
    skel = avatar.skeleton
    idx = skel.index
    P = skel.rest_positions
    rot = np.tile(quat.IDENTITY, (skel.joint_count, 1))
    rot[idx["leftUpperLeg"]] = _rotation([1, 0, 0], -60)          # hip flexion
    rot[idx["rightUpperLeg"]] = _rotation([1, 0, 0], 60)          # hip extension
    rot[idx["leftLowerLeg"]] = _rotation([1, 0, 0], 90)           # knee
    for side in ("left", "right"):
        forearm = P[idx[f"{side}Hand"]] - P[idx[f"{side}LowerArm"]]
        rot[idx[f"{side}LowerArm"]] = _rotation(np.cross(forearm, [0, 0, 1]), 90)   # elbow
    rot[idx["leftUpperArm"]] = _rotation([0, 0, 1], 40)           # arm raised
    posed, joints = _skin(avatar, rot)
    rest_v = avatar.mesh.vertices.astype(np.float64)
    f = avatar.mesh.faces.astype(np.int64)
    change = abs(_volume(posed, f) / _volume(rest_v, f) - 1)
    assert change < 0.10, f"{method}: volume changed by {change:.1%}"
    # Every vertex stays with its dominant joint's bone: within a limb length of it, and
    # not much farther from it than in the rest pose.
    dom = avatar.mesh.joints[np.arange(len(rest_v)), np.argmax(avatar.mesh.weights, 1)].astype(np.int64)
    child = np.full(skel.joint_count, -1)
    for j, p in enumerate(skel.parents):
        if p >= 0 and child[p] < 0:
            child[p] = j
    end = np.where(child[dom, None] >= 0, joints[np.maximum(child[dom], 0)], joints[dom])
    end_rest = np.where(child[dom, None] >= 0, P[np.maximum(child[dom], 0)], P[dom])
    d_posed = _segment_distance(posed, joints[dom], end)
    d_rest = _segment_distance(rest_v, P[dom], end_rest)
    limb = float(np.linalg.norm(P[idx["leftLowerLeg"]] - P[idx["leftUpperLeg"]]))
    assert d_posed.max() < limb
    assert (d_posed - d_rest).max() < 0.25 * limb, f"{method}: {(d_posed - d_rest).max():.3f} m"


def _gltf_map(skel, pos) -> dict[str, int]:
    """Their generated joint names -> VRM, derived from the hierarchy: the root is the
    hips; its two children with a 3-joint chain below are the legs (left = +x of the
    positions ``pos``, given in the avatar frame); the remaining child leads up the
    spine to the joint where the two 3-joint arm chains branch off (the upperChest);
    above it the neck, and the neck's one child the head. (The spine joint between the
    hips and the branch is left out: they have one there, we have spine and chest.)"""
    kids = skel.children

    def chain(j):
        out = [j]
        while len(kids[out[-1]]) == 1:
            out.append(kids[out[-1]][0])
        return out

    root = skel.roots[0]
    legs = [c for c in kids[root] if len(chain(c)) == 4]
    spine = [c for c in kids[root] if c not in legs][0]
    m = {"hips": root}
    for c in legs:
        side = "left" if pos[c][0] > pos[root][0] else "right"
        for name, j in zip(("UpperLeg", "LowerLeg", "Foot", "Toes"), chain(c)):
            m[side + name] = j
    j = spine
    while len(kids[j]) == 1:
        j = kids[j][0]
    branch = j
    arms = [c for c in kids[branch] if len(chain(c)) == 3]
    for c in arms:
        side = "left" if pos[c][0] > pos[branch][0] else "right"
        for name, k in zip(("UpperArm", "LowerArm", "Hand"), chain(c)):
            m[side + name] = k
    m["upperChest"] = branch
    up = [c for c in kids[branch] if c not in arms][0]
    m["neck"] = up
    if len(kids[up]) == 1:
        m["head"] = kids[up][0]
    return m


#: Bounded: every mapped joint but these two pairs, whose joints have another meaning
#: than ours (the test checks that on their data):
#: - Their thigh joints are no hip joints: they sit at the top of the leg tubes, 1.7 %
#:   of the height *below* the crotch, under a pelvis without shape (its section's area
#:   varies by 5 % from the crotch to 4 % above it). A femoral head lies above the
#:   crotch: 3.6-4.9 % of the height on MakeHuman's five bodies, where our fit puts it
#:   (within 2.4 cm, and 1.8 cm with the knees bent); a fit that took their place would
#:   miss MakeHuman's by 5-7 % of the height. Bounded here: the horizontal offset.
#: - Their toe joint is no ball of the foot: a hinge 3 cm in front of the ankle (17 %
#:   of the way from the ankle to the toe tip, 41 % of the foot from the heel) that
#:   moves the whole forefoot; MakeHuman's toe joints, the balls of the feet, lie at
#:   69-70 % (75-77 %), where ours are (test_toes_at_the_ball_of_the_foot).
OTHER_MEANING = {"leftUpperLeg", "rightUpperLeg", "leftToes", "rightToes"}


@pytest.mark.parametrize("name,front", [("CesiumMan", "x"), ("RiggedFigure", "z")])
def test_khronos_samples_rerigged_from_their_meshes(shared_data, tmp_path, gltf_validator, name, front):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gltf.GltfWarning)
        theirs, _ = gltf.read(shared_data / "gltf" / f"{name}.glb")
    # The imported mesh's orientation: +y up; CesiumMan's toes point along +x.
    avatar, report = rig_mesh(theirs, settings=RigSettings(front=front))
    path = gltf.write(tmp_path / f"{name}.glb", avatar)
    gltf_validator(path)
    R = np.asarray(report.rotation)
    their_pos = theirs.skeleton.rest_positions @ R.T
    mapping = _gltf_map(theirs.skeleton, their_pos)
    assert len(mapping) == 18 and set(mapping) <= set(avatar.skeleton.names)
    ours = dict(zip(avatar.skeleton.names, avatar.skeleton.rest_positions))
    height = float(np.ptp(avatar.mesh.vertices[:, 1]))
    rel = {j: float(np.linalg.norm(ours[j] - their_pos[mapping[j]])) / height for j in mapping}
    bad = {j: round(rel[j], 3) for j in mapping if j not in OTHER_MEANING and rel[j] > 0.05}
    assert not bad, f"{name}: joints beyond 5 % of the height: {bad}"
    crotch = report.landmarks["crotch"]
    for side in ("left", "right"):
        thigh = their_pos[mapping[f"{side}UpperLeg"]]
        assert thigh[1] < crotch, (side, thigh[1], crotch)
        assert np.linalg.norm((ours[f"{side}UpperLeg"] - thigh)[[0, 2]]) < 0.05 * height, side
    # Their head joint is the bone that moves the head (the neck's child), at its bottom
    # (our chin); their toe joint is a hinge near the ankle.
    v = theirs.mesh.vertices.astype(np.float64) @ R.T
    head = mapping["head"]
    chin, top = report.landmarks["chin"][1], report.landmarks["top"]
    upper_head = v[:, 1] > 0.5 * (chin + top)
    share = np.where(theirs.mesh.joints[upper_head] == head, theirs.mesh.weights[upper_head], 0).sum(1)
    assert share.mean() > 0.5 and abs(their_pos[head][1] - chin) < 0.02 * height
    for side in ("left", "right"):
        foot, toe = their_pos[mapping[f"{side}Foot"]], their_pos[mapping[f"{side}Toes"]]
        tip = np.asarray(report.landmarks[f"{side}_toe_tip"])
        assert (toe[2] - foot[2]) / (tip[2] - foot[2]) < 0.35, side


def test_toes_at_the_ball_of_the_foot(mh_root, base_rig):
    # MakeHuman's toe joints (the first joint of each toe, the ball of the foot) are
    # the canonical toes' truth: their mean, within the joint bound.
    body, avatar, _ = base_rig
    cubes = mt.cube_centres(mt.load_base(mh_root), mt.body_vertices(root=mh_root))
    pos = dict(zip(avatar.skeleton.names, avatar.skeleton.rest_positions))
    for side, s in (("left", "l"), ("right", "r")):
        truth = np.mean([cubes[f"joint-{s}-toe-{t}-1"] for t in range(1, 6)], axis=0)
        assert np.linalg.norm(pos[f"{side}Toes"] - truth) <= MAX_BOUND, side


def test_raising_the_arms_leaves_the_flank_as_makehumans_own_weights_do(mh_root, base_rig):
    # MakeHuman's artist weights on the same mesh and skeleton are the reference. By the
    # distance to the bones' axes alone (radius_share 0, Pinocchio's rule) the flank
    # followed the arm: 0.75 cm mean, 3.35 cm p95, against MakeHuman's 0.30 / 1.42.
    from dataclasses import replace

    from avatars import Avatar
    from capture.rigging.weights import top_influences

    body, avatar, _ = base_rig
    truth = mt.canonical_weights(root=mh_root)[body.source_index]
    joints, weights = top_influences(truth)
    own = Avatar(replace(avatar.mesh, joints=joints, weights=weights), avatar.skeleton)
    ours, theirs = flank_motion(avatar), flank_motion(own)
    assert len(ours) >= 100
    assert ours.mean() <= 1.25 * theirs.mean(), (ours.mean(), theirs.mean())
    assert np.percentile(ours, 95) <= 1.25 * np.percentile(theirs, 95), \
        (np.percentile(ours, 95), np.percentile(theirs, 95))
    # The flank stays still, and the armpit stretches about as much as with the
    # artist's weights (edges near the shoulders, 99th percentile: 1.99 vs 1.76 times
    # their length; 1.78 without the arms' envelope, whose flank moved 0.21 cm).
    stretch, reference = (np.percentile(shoulder_stretch(a), 99) for a in (avatar, own))
    assert stretch <= 1.2 * reference, (stretch, reference)
