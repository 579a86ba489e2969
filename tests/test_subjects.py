"""Virtual subjects: the parametric human, the MakeHuman body, mesh files, key poses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from capture.subjects import (
    KEY_POSES,
    NOMINAL_YAW,
    STILL,
    HumanShape,
    MeshingSettings,
    PerturbationSettings,
    Subject,
    SubjectError,
    SubjectPose,
    axes_rotation,
    closed_manifold_problem,
    human_implicit,
    key_poses,
    makehuman_subject,
    marching_tetrahedra,
    mesh_subject,
    parametric_human,
)
from motions.humanoid import CANONICAL_BONES

FAST = MeshingSettings(voxel=0.012)


def _signed_distance(subject: Subject, points: np.ndarray) -> np.ndarray:
    """Open3D signed distance to the subject's rest mesh (negative inside)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(subject.vertices.astype(np.float32)),
                        o3d.core.Tensor(subject.faces.astype(np.uint32)))
    return scene.compute_signed_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()


@pytest.fixture(scope="module")
def human() -> Subject:
    return parametric_human(HumanShape(), FAST)


# --------------------------------------------------------------------------- marching tetrahedra


def test_marching_tetrahedra_sphere_is_closed_and_accurate():
    h = 0.02
    ax = np.arange(-0.3, 0.3 + 1e-9, h)
    x, y, z = np.meshgrid(ax, ax, ax, indexing="ij")
    f = np.sqrt(x ** 2 + y ** 2 + z ** 2) - 0.2
    v, faces = marching_tetrahedra(f, (ax[0],) * 3, h)
    assert closed_manifold_problem(faces) is None
    tm = trimesh.Trimesh(v, faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    r = np.linalg.norm(v, axis=1)
    assert np.abs(r - 0.2).max() < 0.002  # linear interpolation error ~ h^2 / 8r
    assert tm.volume == pytest.approx(4 / 3 * math.pi * 0.2 ** 3, rel=0.02)


def test_closed_manifold_problem_reports_holes_and_flips():
    tet = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    assert closed_manifold_problem(tet) is None
    assert "holes" in closed_manifold_problem(tet[:3])
    flipped = tet.copy()
    flipped[0] = flipped[0, ::-1]
    assert "orientation" in closed_manifold_problem(flipped)


# --------------------------------------------------------------------------- parametric human


def test_parametric_human_is_one_watertight_outward_surface(human):
    tm = trimesh.Trimesh(human.vertices, human.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent
    assert len(tm.split(only_watertight=False)) == 1
    assert human.closed and human.volume > 0
    # a 1.75 m adult of average build: 60-90 litres
    assert 0.06 < human.volume < 0.09
    assert human.vertices[:, 1].min() == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("height", [1.55, 1.75, 1.92])
def test_parametric_human_has_the_requested_height(height):
    s = parametric_human(HumanShape(height=height), MeshingSettings(voxel=0.015))
    assert s.height == pytest.approx(height, abs=0.01)
    assert s.vertices[:, 1].min() == pytest.approx(0.0, abs=1e-9)
    # its skeleton scales with it: head joint at the skull base, 0.917 of the height
    head = s.skeleton.rest_positions[s.skeleton.index["head"]]
    assert head[1] == pytest.approx(0.917 * height, abs=0.01)


def test_skeleton_is_the_canonical_one_and_lies_inside_the_surface(human):
    names = [b for b, _ in CANONICAL_BONES]
    assert list(human.skeleton.names) == names
    sd = _signed_distance(human, human.skeleton.rest_positions)
    assert np.all(sd < -0.005), dict(zip(names, np.round(sd * 1000)))
    # left is +x, the body faces +z: the toes are in front of the ankles
    idx = human.skeleton.index
    p = human.skeleton.rest_positions
    assert p[idx["leftHand"], 0] > 0.2 and p[idx["rightHand"], 0] < -0.2
    assert p[idx["leftToes"], 2] > p[idx["leftFoot"], 2] + 0.08
    # the nose points +z
    assert human.vertices[human.vertices[:, 1] > 1.5][:, 2].max() > 0.1


def test_measurements_are_respected():
    shape = HumanShape(height=1.80, shoulder_width=0.40, arm_length=0.60, leg_length=0.86,
                       waist_girth=0.90)
    s = parametric_human(shape, MeshingSettings(voxel=0.01))
    p, idx = s.skeleton.rest_positions, s.skeleton.index
    assert np.linalg.norm(p[idx["leftUpperArm"]] - p[idx["rightUpperArm"]]) == pytest.approx(0.40, abs=1e-6)
    arm = np.linalg.norm(p[idx["leftHand"]] - p[idx["leftLowerArm"]]) + \
        np.linalg.norm(p[idx["leftLowerArm"]] - p[idx["leftUpperArm"]])
    assert arm == pytest.approx(0.60, abs=1e-6)
    assert p[idx["leftUpperLeg"], 1] == pytest.approx(0.86, abs=1e-6)
    # waist girth: the torso's cross-section at the narrowest level between hips and chest
    # (the arms hang more than 0.25 m from the axis there)
    girths = [_section_length(s, y, max_abs_x=0.25)
              for y in np.linspace(p[idx["hips"], 1] + 0.03, p[idx["chest"], 1], 12)]
    assert min(girths) == pytest.approx(0.90, rel=0.04)


def _section_length(s: Subject, y: float, max_abs_x: float) -> float:
    """Length of the mesh's cross-section with the plane at height ``y``, counting the
    segments within ``max_abs_x`` of the axis."""
    t = s.vertices[s.faces]
    d = t[:, :, 1] - y
    above = d > 0
    cut = above.any(axis=1) & ~above.all(axis=1)
    t, d, above = t[cut], d[cut], above[cut]
    pts = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        e = above[:, i] != above[:, j]
        w = d[:, i] / np.where(e, d[:, i] - d[:, j], 1)
        pts.append(np.where(e[:, None], t[:, i] + w[:, None] * (t[:, j] - t[:, i]), np.nan))
    p = np.stack(pts, axis=1)  # two of the three are valid per triangle
    ok = ~np.isnan(p[:, :, 0])
    seg = p[ok].reshape(-1, 2, 3)
    mid = seg.mean(axis=1)
    keep = np.abs(mid[:, 0]) < max_abs_x
    return float(np.linalg.norm(seg[keep, 1] - seg[keep, 0], axis=1).sum())


def test_colours_mark_skin_shirt_trousers_shoes_and_hair(human):
    c = human.colors[:, :3].astype(int)
    v = human.vertices
    shape = HumanShape()

    def frac(mask, rgb, tol=40):
        return np.mean(np.abs(c[mask] - np.array(rgb)).sum(axis=1) < tol)

    assert frac(v[:, 1] < 0.02, shape.shoes) > 0.9
    assert frac((v[:, 1] > 0.3) & (v[:, 1] < 0.6), shape.trousers) > 0.95
    top = v[:, 1] > v[:, 1].max() - 0.02
    assert frac(top, shape.hair) > 0.9
    chest = (v[:, 1] > 1.2) & (v[:, 1] < 1.35) & (np.abs(v[:, 0]) < 0.1) & (v[:, 2] > 0)
    blueish = c[chest][:, 2] > c[chest][:, 0] + 40
    assert blueish.mean() > 0.95
    assert human.colors[:, 3].min() == 255


def test_skinning_weights_and_posing(human):
    w = human.weights.astype(np.float64)
    assert np.allclose(w.sum(axis=1), 1.0, atol=1e-6) and w.min() >= 0
    idx = human.skeleton.index
    # a vertex near the left hand is driven by the left hand / forearm
    hand = human.skeleton.rest_positions[idx["leftHand"]]
    near = np.linalg.norm(human.vertices - hand, axis=1).argmin()
    assert human.joints[near, 0] in (idx["leftHand"], idx["leftLowerArm"])
    # raise the left arm 30 degrees (rotation about +z lifts +x): the left hand rises,
    # the right foot does not move
    rot = np.tile([0.0, 0.0, 0.0, 1.0], (human.skeleton.joint_count, 1))
    a = math.radians(30)
    rot[idx["leftUpperArm"]] = [0, 0, math.sin(a / 2), math.cos(a / 2)]
    pose = SubjectPose("test", rotations=rot)
    posed = human.posed_vertices(pose)
    joints = human.joint_positions(pose)
    # hanging 65 degrees below horizontal, 0.555 m from the shoulder: up by ~0.185 m
    assert joints[idx["leftHand"], 1] == pytest.approx(hand[1] + 0.185, abs=0.01)
    hand_verts = np.linalg.norm(human.vertices - hand, axis=1) < 0.05
    assert posed[hand_verts, 1].mean() > human.vertices[hand_verts, 1].mean() + 0.15
    foot = np.linalg.norm(human.vertices - human.skeleton.rest_positions[idx["rightFoot"]], axis=1) < 0.1
    assert np.abs(posed[foot] - human.vertices[foot]).max() < 1e-6
    # rest pose reproduces the mesh exactly; a turn and shift are rigid
    assert np.allclose(human.posed_vertices(SubjectPose("rest")), human.vertices)
    turned = human.posed_vertices(SubjectPose("t", yaw=math.pi / 2, translation=(0.1, 0, 0)))
    assert np.allclose(turned[:, 0], human.vertices[:, 2] + 0.1)
    assert np.allclose(turned[:, 2], -human.vertices[:, 0])


def test_implicit_function_matches_the_mesh():
    f = human_implicit(HumanShape(), FAST)
    s = parametric_human(HumanShape(), FAST)
    # the mesh was shifted onto the floor by the smooth union's few-mm dip at the soles
    v = s.vertices.copy()
    err = np.abs(f(v))
    assert np.median(err) < 0.001 + 0.005  # within a voxel's interpolation + floor shift


# --------------------------------------------------------------------------- key poses


def test_key_poses_ground_truth(human):
    poses = key_poses(human, seed=3)
    assert tuple(poses) == KEY_POSES
    front = poses["front"]
    assert front.yaw == 0 and np.all(front.translation == 0) and front.rotations is None
    s = PerturbationSettings()
    for label in KEY_POSES[1:]:
        p = poses[label]
        err = (p.yaw - NOMINAL_YAW[label] + math.pi) % (2 * math.pi) - math.pi
        assert abs(err) <= s.turn_jitter + 1e-12
        assert np.all(np.abs(p.translation[[0, 2]]) <= s.position_jitter) and p.translation[1] == 0
        angles = 2 * np.arccos(np.clip(np.abs(p.rotations[:, 3]), 0, 1))
        assert angles.max() <= math.sqrt(3) * max(s.arm, s.head) + 1e-9
        assert angles.max() > math.radians(0.5)  # something moved
        assert abs(p.breathing) <= s.breathing
    # same seed, same truth; another seed, another one
    again = key_poses(human, seed=3)
    assert all(np.allclose(poses[k].world_from_subject, again[k].world_from_subject) for k in KEY_POSES)
    other = key_poses(human, seed=4)
    assert not np.isclose(poses["back"].yaw, other["back"].yaw)
    # the left profile shows the subject's left side (+x at rest) to the sensor (+z)
    left = poses["left"].world_from_subject[:3, :3] @ [1, 0, 0]
    assert left[2] > 0.99
    still = key_poses(human, seed=3, settings=STILL)
    assert still["back"].yaw == pytest.approx(math.pi)
    # JSON round trip
    back = SubjectPose.from_json(poses["back"].to_json(human.skeleton.names))
    assert np.allclose(back.world_from_subject, poses["back"].world_from_subject)
    assert np.allclose(back.rotations, poses["back"].rotations)


def test_perturbed_pose_moves_arms_a_little(human):
    p = key_poses(human, seed=1)["left"]
    rest = human.joint_positions(SubjectPose("rest"))
    moved = human.joint_positions(SubjectPose("x", rotations=p.rotations))
    d = np.linalg.norm(moved - rest, axis=1)
    idx = human.skeleton.index
    assert 0.005 < d[idx["leftHand"]] < 0.15  # a few degrees at a 0.5 m lever
    assert d[idx["leftFoot"]] < 1e-9


# --------------------------------------------------------------------------- MakeHuman


def test_makehuman_base_body(shared_data):
    s = makehuman_subject(shared_data / "makehuman")
    assert s.height == pytest.approx(1.666, abs=0.005)
    assert len(s.vertices) == 13380
    assert closed_manifold_problem(s.faces) is None and s.closed
    assert s.vertices[:, 1].min() == pytest.approx(0.0, abs=1e-9)
    assert list(s.skeleton.names) == [b for b, _ in CANONICAL_BONES]
    sd = _signed_distance(s, s.skeleton.rest_positions)
    assert np.all(sd < 0), dict(zip(s.skeleton.names, np.round(sd * 1000)))
    # facing +z: the toes are ahead of the ankles; left is +x
    idx, p = s.skeleton.index, s.skeleton.rest_positions
    assert p[idx["leftToes"], 2] > p[idx["leftFoot"], 2] + 0.05
    assert p[idx["leftUpperArm"], 0] > 0.1
    assert np.allclose(s.weights.sum(axis=1), 1, atol=1e-6)


@pytest.mark.parametrize("body,height", [("average_male", 1.75), ("average_female", 1.61),
                                         ("tall_muscular_male", 1.97), ("short_thin_female", 1.43)])
def test_makehuman_recipes_have_their_heights(shared_data, body, height):
    s = makehuman_subject(shared_data / "makehuman", body=body)
    assert s.height == pytest.approx(height, abs=0.015)
    # the joint cubes moved with the body: the head joint stays inside the head
    sd = _signed_distance(s, s.skeleton.rest_positions)
    assert np.all(sd < 0)


def test_makehuman_unknown_body(shared_data):
    with pytest.raises(SubjectError, match="average_male"):
        makehuman_subject(shared_data / "makehuman", body="giant")


def test_makehuman_poses_with_its_own_weights(shared_data):
    s = makehuman_subject(shared_data / "makehuman")
    poses = key_poses(s, seed=0)
    v = s.posed_vertices(poses["back"])
    assert np.isfinite(v).all()
    # back pose: turned ~180 degrees, so the nose (max z at rest) is now at the back
    nose = np.argmax(np.where(s.vertices[:, 1] > 1.4, s.vertices[:, 2], -np.inf))
    assert v[nose, 2] < -0.05


# --------------------------------------------------------------------------- mesh files


def test_obj_in_centimetres_z_up(tmp_path):
    box = trimesh.creation.box(extents=(40, 20, 170))  # cm, z up
    box.apply_translation((100, 50, 85 - 3))
    path = tmp_path / "box.obj"
    box.export(path)
    with pytest.raises(SubjectError, match="scale=0.01"):
        mesh_subject(path, up="+z")
    s = mesh_subject(path, scale=0.01, up="+z")
    assert s.height == pytest.approx(1.70)
    assert s.vertices[:, 1].min() == pytest.approx(0)
    ext = np.ptp(s.vertices, axis=0)
    assert ext[0] == pytest.approx(0.40) and ext[2] == pytest.approx(0.20)  # file -y is the front
    assert np.allclose(0.5 * (s.vertices.min(0) + s.vertices.max(0))[[0, 2]], 0)
    assert not s.rigged


def test_ply_with_vertex_colours(tmp_path):
    m = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    m.apply_translation((0, 0.5, 0))
    m.visual.vertex_colors = np.tile([200, 10, 10, 255], (len(m.vertices), 1))
    path = tmp_path / "ball.ply"
    m.export(path)
    s = mesh_subject(path)
    assert s.height == pytest.approx(1.0, abs=1e-3)
    assert np.all(s.colors[:, 0] == 200)
    assert s.closed


@pytest.mark.filterwarnings("ignore::avatars.gltf.GltfWarning")
def test_rigged_glb_subject(tmp_path, shared_data):
    s = mesh_subject(shared_data / "gltf" / "CesiumMan.glb")
    assert s.rigged and s.skeleton.joint_count == 19
    assert 1.0 < s.height < 2.0
    assert s.vertices[:, 1].min() == pytest.approx(0, abs=1e-9)
    # rest pose in the new frame: skinning with identity deltas reproduces the vertices
    rot = np.tile([0.0, 0, 0, 1], (19, 1))
    assert np.abs(s.posed_vertices(SubjectPose("r", rotations=rot)) - s.vertices).max() < 1e-4
    # a rotation of one joint moves some vertices, not all
    rot[5] = [math.sin(0.2), 0, 0, math.cos(0.2)]
    d = np.linalg.norm(s.posed_vertices(SubjectPose("r", rotations=rot)) - s.vertices, axis=1)
    assert 0 < np.mean(d > 1e-3) < 0.9


def test_mesh_subject_errors(tmp_path):
    with pytest.raises(SubjectError, match="no such mesh"):
        mesh_subject(tmp_path / "missing.obj")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    with pytest.raises(SubjectError, match="bad.ply"):
        mesh_subject(bad)
    with pytest.raises(SubjectError, match="perpendicular"):
        axes_rotation("+z", "+z")
    assert np.allclose(axes_rotation("+z") @ [0, 0, 1], [0, 1, 0])
    assert np.allclose(axes_rotation("+z") @ [0, -1, 0], [0, 0, 1])


def test_parametric_human_validates_measurements():
    with pytest.raises(SubjectError, match="height"):
        HumanShape(height=4.0).resolved()
    with pytest.raises(SubjectError, match="leg_length"):
        HumanShape(leg_length=0.2).resolved()
    with pytest.raises(SubjectError, match="chest_girth"):
        HumanShape(chest_girth=-1).resolved()


def test_subjects_rebuild_from_their_description(shared_data, tmp_path):
    from capture.subjects import subject_from_description, subject_from_name

    mh = makehuman_subject(shared_data / "makehuman", body="average_female")
    again = subject_from_description(json_round_trip(mh.describe()))
    assert np.array_equal(again.vertices, mh.vertices) and again.name == mh.name
    hu = parametric_human(HumanShape(height=1.6, shirt=(200, 30, 30)), MeshingSettings(voxel=0.02))
    assert np.array_equal(subject_from_description(json_round_trip(hu.describe())).vertices, hu.vertices)
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.4)
    m.export(tmp_path / "ball.obj")
    ball = mesh_subject(tmp_path / "ball.obj", scale=2.0)
    assert np.allclose(subject_from_description(json_round_trip(ball.describe())).vertices, ball.vertices)
    with pytest.raises(SubjectError, match="not a built-in"):
        subject_from_name("nobody")
    with pytest.raises(SubjectError, match="unknown kind"):
        subject_from_description({"kind": "clay"})


def json_round_trip(d):
    import json

    return json.loads(json.dumps(d))
