"""Contour-coherence registration (capture/registration.py) on synthetic range scans with
known poses: four key poses of a human-like subject a quarter turn apart (rigid), the
same with arms moved between poses (piecewise rigid), Open3D ICP beside it, and bad input.

Scans are ray-cast (Open3D RaycastingScene, CPU) from a Kinect-like camera (f = 580 px,
480x640 portrait, 2.2 m away) at a subject that turns by about 90 degrees between poses
with a few degrees and centimetres of error, as people do. The real-data case (the
Stanford bunny) is tests/test_registration_bunny.py.
"""

from __future__ import annotations

import functools

import numpy as np
import open3d as o3d
import pytest
from synthetic_subject import body_parts, build_subject, kinect_camera, placement

from capture.registration import (
    BodyParts,
    ContourSettings,
    PiecewiseSettings,
    RegistrationError,
    RegistrationSettings,
    _collect,
    _cross_section,
    _JointTerms,
    _Problem,
    _segment_offsets,
    _view,
    contour_residual,
    estimate_body_parts,
    icp_point_to_plane,
    initial_turn_poses,
    register_piecewise,
    register_rigid,
    registration_error,
)
from capture.scan import Intrinsics, RangeScan, ScanError, raycast_scan, rigid_inverse

SHAPE = (640, 480)
CENTRE = np.array([0.0, 1.0, 0.0])  # the subject's centre: on the turning axis, 1 m up

# The subject's true placement per key pose: (turn degrees, tilt about x and z degrees,
# floor offset x and z metres). Key pose 0 defines the frame.
PERTURBED = [(0.0, (0.0, 0.0), (0.0, 0.0)),
             (-93.5, (0.8, -0.5), (0.025, -0.02)),
             (-177.5, (-0.6, 0.7), (-0.03, 0.015)),
             (-274.0, (0.5, 0.9), (0.01, 0.035))]


def _scans(arms=None):
    """Four scans of the subject (arms posed per key pose by ``arms[k]``; the rest pose's
    are made once per process) and the true camera poses in the key-pose-0 frame."""
    return _make_scans(None) if arms is None else _make_scans(tuple(tuple(a.items()) if a else () for a in arms))


@functools.cache
def _make_scans(arms):
    intr, cam = kinect_camera()
    scans, truth = [], []
    for k, (yaw, tilt, off) in enumerate(PERTURBED):
        subject = build_subject(dict(arms[k]) if arms else None)
        m = placement(np.radians(yaw), tuple(np.radians(tilt)), off)
        t = rigid_inverse(m) @ cam
        truth.append(t)
        scans.append(raycast_scan(subject.vertices, subject.faces, intr, t, SHAPE, name=f"pose{k}"))
    return scans, np.array(truth), cam


def _errors(poses, truth):
    """Per key pose k >= 1: (rotation error degrees, displacement of the subject's centre
    in mm) of the estimated placement, and the same for the turn from pose k - 1 to k."""
    out = []
    for k in range(1, len(poses)):
        a, t = registration_error(poses[k], truth[k], CENTRE)
        # The turn between consecutive key poses: scan k relative to scan k - 1, with the
        # subject's centre expressed in camera k - 1.
        c = rigid_inverse(truth[k - 1])[:3, :3] @ CENTRE + rigid_inverse(truth[k - 1])[:3, 3]
        ta, tt = registration_error(rigid_inverse(poses[k - 1]) @ poses[k], rigid_inverse(truth[k - 1]) @ truth[k], c)
        out.append((np.degrees(a), 1000 * t, np.degrees(ta), 1000 * tt))
    return np.array(out)


@pytest.fixture(scope="module")
def rigid_case():
    scans, truth, cam = _scans()
    init = initial_turn_poses(cam, 4)
    cc = register_rigid(scans, init)
    icp = icp_point_to_plane(scans, init)
    return scans, truth, init, cc, icp


def test_rigid_recovers_the_turns_where_icp_does_not(rigid_case):
    scans, truth, init, cc, icp = rigid_case
    e_init, e_cc, e_icp = _errors(init, truth), _errors(cc.poses, truth), _errors(icp.poses, truth)
    print("\nkey pose   start (deg, mm)    contour coherence (deg, mm; turn deg, mm)    Open3D ICP point-to-plane")
    for k in range(3):
        print(f"  {k + 1}      {e_init[k, 0]:5.2f} {e_init[k, 1]:6.1f}     "
              f"{e_cc[k, 0]:5.3f} {e_cc[k, 1]:5.2f} ; {e_cc[k, 2]:5.3f} {e_cc[k, 3]:5.2f}          "
              f"{e_icp[k, 0]:6.2f} {e_icp[k, 1]:6.1f} ; {e_icp[k, 2]:6.2f} {e_icp[k, 3]:6.1f}")
    print(f"contour coherence: {len(cc.history)} iterations, {cc.wall_s:.1f} s, residual "
          f"{1000 * cc.history[0].rms_before:.1f} -> {1000 * cc.residual:.2f} mm; ICP {icp.wall_s:.2f} s")
    # Every key pose and every turn between key poses within 0.5 degrees and 5 mm.
    assert e_cc[:, [0, 2]].max() <= 0.5
    assert e_cc[:, [1, 3]].max() <= 5.0
    # ICP from the same start is far worse (wide baseline: little overlap to hold on to).
    assert np.median(e_icp[:, 0]) > 3 * e_cc[:, 0].max()
    assert np.median(e_icp[:, 1]) > 3 * e_cc[:, 1].max()


def test_rigid_records_residuals_and_converges(rigid_case):
    _, _, _, cc, _ = rigid_case
    h = cc.history
    assert cc.converged and len(h) >= 2
    assert [r.iteration for r in h] == list(range(len(h)))
    assert h[-1].rms_before < 0.5 * h[0].rms_before
    assert h[-1].max_distance_px < h[0].max_distance_px
    assert all(r.correspondences > 1000 for r in h)
    assert np.allclose(cc.poses[0], rigid_case[2][0])  # scan 0 stays fixed


def test_analytic_jacobian_matches_finite_differences():
    scans, _, cam = _scans()
    init = initial_turn_poses(cam, 4)
    cs = ContourSettings()
    views = [_view(s, k, cs) for k, s in enumerate(scans)]
    pairs = _collect(views, init, None, 30.0, 30.0, cs, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    sel = rng.choice(len(pairs), 200, replace=False)
    sub = type(pairs)(*(getattr(pairs, f)[sel] for f in ("src_block", "dst_block", "world", "dst_rot",
                                                          "dst_trans", "ray", "plane", "scale")))
    pivots = rng.normal(0, 0.3, (3, 3)) + [0, 1, 0]
    x = rng.normal(0, 0.05, 18)
    for residual in ("ray", "plane"):
        prob = _Problem(sub, rng.uniform(0.5, 1, len(sub)), pivots, residual)
        j = prob.jac_dense(x)
        num = np.zeros_like(j)
        for c in range(18):
            dx = np.zeros(18)
            dx[c] = 1e-6
            num[:, c] = (prob.fun(x + dx) - prob.fun(x - dx)) / 2e-6
        assert np.abs(j - num).max() < 1e-6 * max(1.0, np.abs(num).max())
    # The piecewise joint and prior terms.
    parts = body_parts()
    g = np.tile(np.eye(4), (3, len(parts), 1, 1))
    g[1:, :, :3, 3] = rng.normal(0, 0.01, (2, len(parts), 3))
    piv = rng.normal(0, 0.3, (2 * len(parts), 3))
    terms = _JointTerms(parts, g, piv, len(parts), 20.0, 1.0, 0.3)
    x = rng.normal(0, 0.05, 12 * len(parts))
    j = terms.jac(x).toarray()
    num = np.stack([(terms.fun(x + dx) - terms.fun(x - dx)) / 2e-6 for dx in np.eye(len(x)) * 1e-6], axis=1)
    assert np.abs(j - num).max() < 1e-5 * max(1.0, np.abs(num).max())


def test_prior_weight_per_part():
    """The root part's prior may differ from the limbs' (``root_prior_weight``): its prior
    residual scales with it, the limbs' do not, and the Jacobian stays exact."""
    parts = body_parts()
    n = len(parts)
    assert PiecewiseSettings(prior_weight=2.0).part_priors(n).tolist() == [2.0] * n
    w = PiecewiseSettings(prior_weight=1.0, root_prior_weight=3.0).part_priors(n)
    assert w[0] == 3.0 and np.all(w[1:] == 1.0)
    rng = np.random.default_rng(2)
    g = np.tile(np.eye(4), (3, n, 1, 1))
    piv = rng.normal(0, 0.3, (2 * n, 3))
    x = rng.normal(0, 0.05, 12 * n)
    uniform = _JointTerms(parts, g, piv, n, 20.0, 1.0, 0.3)
    per_part = _JointTerms(parts, g, piv, n, 20.0, np.tile(w, 2), 0.3)
    joints = 3 * 2 * (n - 1)                       # the joint residuals come first
    prior_u = uniform.fun(x)[joints:].reshape(2 * n, 6)
    prior_p = per_part.fun(x)[joints:].reshape(2 * n, 6)
    root = np.arange(2 * n) % n == 0
    assert np.allclose(prior_p[root], 3.0 * prior_u[root]) and np.allclose(prior_p[~root], prior_u[~root])
    j = per_part.jac(x).toarray()
    num = np.stack([(per_part.fun(x + dx) - per_part.fun(x - dx)) / 2e-6 for dx in np.eye(len(x)) * 1e-6], axis=1)
    assert np.abs(j - num).max() < 1e-5 * max(1.0, np.abs(num).max())


# Between key poses the subject moves its arms a few degrees (shoulders about z, elbows
# about x), as people holding a pose do.
_Z, _X = (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)
MOVED_ARMS = [None,
              {1: (_Z, np.radians(5.0)), 2: (_X, np.radians(-6.0)), 3: (_Z, np.radians(-4.0)), 4: (_X, np.radians(7.0))},
              {1: (_Z, np.radians(-4.0)), 2: (_X, np.radians(6.0)), 3: (_Z, np.radians(5.0)), 4: (_X, np.radians(-5.0))},
              {1: (_Z, np.radians(4.0)), 2: (_X, np.radians(-7.0)), 3: (_Z, np.radians(-5.0)), 4: (_X, np.radians(6.0))}]


@pytest.fixture(scope="module")
def moved_arms_case():
    scans, truth, cam = _scans(MOVED_ARMS)
    rigid = register_rigid(scans, initial_turn_poses(cam, 4))
    parts = body_parts()
    return scans, truth, rigid, parts, register_piecewise(scans, rigid, parts)


def test_piecewise_reduces_residual_and_surface_error_when_arms_move(moved_arms_case):
    scans, truth, rigid, parts, pw = moved_arms_case

    front = build_subject()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(front.vertices.astype(np.float32)),
                        o3d.core.Tensor(front.faces.astype(np.uint32)))

    def surface_error(points):
        return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()

    e_rigid = np.concatenate([surface_error((rigid.poses[k] @ np.c_[s.points("camera"), np.ones(s.valid_count)].T)
                                            [:3].T) for k, s in enumerate(scans) if k > 0])
    e_pw = np.concatenate([surface_error(pw.world_points(k, s)) for k, s in enumerate(scans) if k > 0])
    gate = 8.0
    res_rigid, n_rigid = contour_residual(scans, rigid.poses, gate, part_transforms=np.tile(
        np.eye(4), pw.part_transforms.shape[:2] + (1, 1)), labels=pw.labels)
    res_pw, n_pw = contour_residual(scans, pw.poses, gate, part_transforms=pw.part_transforms, labels=pw.labels)
    print(f"\nsurface error vs the front pose, mean / 95th percentile: rigid {1000 * e_rigid.mean():.2f} / "
          f"{1000 * np.quantile(e_rigid, 0.95):.2f} mm, piecewise {1000 * e_pw.mean():.2f} / "
          f"{1000 * np.quantile(e_pw, 0.95):.2f} mm")
    print(f"part contour residual within {gate:.0f} px: rigid {1000 * res_rigid:.2f} mm ({n_rigid} pairs), "
          f"piecewise {1000 * res_pw:.2f} mm ({n_pw} pairs); piecewise loop {1000 * pw.rigid_residual:.2f} -> "
          f"{1000 * pw.residual:.2f} mm in {len(pw.history)} iterations, {pw.wall_s:.1f} s")
    assert res_pw < 0.75 * res_rigid and n_pw > 0.9 * n_rigid
    assert pw.residual < 0.6 * pw.rigid_residual
    assert e_pw.mean() < 0.6 * e_rigid.mean()
    assert np.quantile(e_pw, 0.95) < 0.5 * np.quantile(e_rigid, 0.95)
    # In millimetres: 0.47 / 1.30 mm; 1.08 / 4.68 mm when the chest's side and back took the
    # arm's correction (labels by the nearest bone axis instead of the nearest part surface).
    assert e_pw.mean() < 0.0008 and np.quantile(e_pw, 0.95) < 0.0025
    # Joints stay connected: each child part's joint where its parent puts it, within 1 cm.
    g = pw.part_transforms
    for p in range(1, len(parts)):
        q = parts.parents[p]
        jp = g[:, p, :3, :3] @ parts.joints[p] + g[:, p, :3, 3]
        jq = g[:, q, :3, :3] @ parts.joints[p] + g[:, q, :3, 3]
        assert np.linalg.norm(jp - jq, axis=1).max() < 0.01
    assert np.allclose(g[0], np.eye(4))  # the front scan is the reference


def _true_parts(scan, camera_to_world, subject) -> np.ndarray:
    """(N,) the part of the subject's triangle nearest each valid point of ``scan`` placed
    by its true camera pose: the part each point really lies on."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(subject.vertices.astype(np.float32)),
                        o3d.core.Tensor(subject.faces.astype(np.uint32)))
    p = scan.points("camera") @ camera_to_world[:3, :3].T + camera_to_world[:3, 3]
    hit = scene.compute_closest_points(o3d.core.Tensor(p.astype(np.float32)))
    return subject.face_part[hit["primitive_ids"].numpy()]


def test_piecewise_labels_follow_the_part_surfaces(moved_arms_case):
    """Each scan's points carry the part they lie on. Labels by the nearest bone *axis*
    gave the arms the side and back of the chest (it is nearer the upper arm's axis than
    the spine's): 2-14 % of the torso's points per view, 80 % right in the back view, and
    those points moved with the arm's correction. By the nearest part *surface* (distance
    less the part's fitted cross-section) it is under 0.1 %."""
    scans, truth, _, parts, pw = moved_arms_case
    arm = [1, 2, 3, 4]
    for k, scan in enumerate(scans):
        true = _true_parts(scan, truth[k], build_subject(MOVED_ARMS[k]))
        lab = pw.labels[k]
        torso_as_arm = np.mean((true == 0) & np.isin(lab, arm))
        print(f"scan {k}: {100 * np.mean(lab == true):.1f} % right, torso labelled arm "
              f"{100 * torso_as_arm:.2f} %, arm labelled torso {100 * np.mean(np.isin(true, arm) & (lab == 0)):.2f} %")
        assert np.mean(lab == true) > 0.9
        assert torso_as_arm < 0.005
    # The front scan by the nearest axis, for comparison (the old rule).
    p = scans[0].points("world")
    axis = parts.bone_part[np.argmin(np.linalg.norm(_segment_offsets(p, parts.bones), axis=2), axis=1)]
    true0 = _true_parts(scans[0], truth[0], build_subject())
    assert np.mean((true0 == 0) & np.isin(axis, arm)) > 4 * np.mean((true0 == 0) & np.isin(pw.labels[0], arm))


def test_part_cross_sections_fit_the_surface():
    """A part's cross-section is the ellipsoid through its points' offsets from its bones:
    a 16 x 8 cm elliptic torso round a vertical bone reads 16 and 8 cm; too few points give
    radius 0; a fit that is not an ellipsoid falls back to a circle of the median radius."""
    t = np.linspace(0, np.pi, 400)                       # the front half, as the front scan sees it
    y = np.tile(np.linspace(0.9, 1.4, 20), 20)
    tt = np.repeat(t[::20], 20)
    pts = np.stack([0.16 * np.cos(tt), y, 0.08 * np.sin(tt)], axis=1)
    body = BodyParts(names=("torso", "arm"), parents=np.array([-1, 0]), joints=np.zeros((2, 3)),
                     bones=np.array([[[0, 0.8, 0], [0, 1.5, 0]], [[0.5, 0.8, 0], [0.5, 1.5, 0]]]),
                     bone_part=np.array([0, 1]))
    m = body.shapes(pts)
    lab, m2 = body.label_and_shapes(pts)
    assert np.array_equal(m2, m) and np.array_equal(lab, body.label(pts, m)) and np.all(lab == 0)
    median = np.median(np.linalg.norm(pts[:, [0, 2]], axis=1))
    assert np.diag(m[0]) ** -0.5 == pytest.approx([0.16, median, 0.08], abs=0.0015)  # along the bone: the median
    assert np.all(m[1] == 0)                                      # no arm points: radius 0
    ring = np.stack([0.05 * np.cos(t), np.full_like(t, 1.0), 0.05 * np.sin(t)], axis=1) + [0.5, 0, 0]
    assert np.allclose(_cross_section(ring - [0.5, 1.0, 0], 20), np.eye(3) / 0.05 ** 2)  # flat ring: a circle
    assert np.array_equal(body.label(np.array([[0.15, 1.2, 0.0], [0.45, 1.2, 0.0]]), m), [0, 1])


@pytest.mark.parametrize("forearm_deg", [0.0, -50.0, -70.0])
def test_estimated_arms_follow_a_forearm_held_forward(forearm_deg):
    """The guessed arm bones follow each segment: with the forearms turned forward at the
    elbow (MakeHuman's A-pose holds them so), one axis through the whole arm put the
    upper arm 33-47 degrees off and the elbow 20-27 cm in front of the arm (the bone then
    left its points, and their labels went with it); now each segment has its own axis
    through its joint."""
    intr, cam = kinect_camera()
    x = (1.0, 0.0, 0.0)
    subject = build_subject({2: (x, np.radians(forearm_deg)), 4: (x, np.radians(forearm_deg))})
    scan = raycast_scan(subject.vertices, subject.faces, intr, cam, SHAPE, name="front")
    est = estimate_body_parts(scan.points("world"))
    j = subject.joints

    def angle(a, b):
        return np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0)))

    for side, base, bone in (("l", 1, 7), ("r", 3, 10)):
        upper = angle(est.joints[base + 1] - est.joints[base], j[f"{side}_elbow"] - j[f"{side}_shoulder"])
        fore = angle(est.bones[bone][1] - est.bones[bone][0], j[f"{side}_wrist"] - j[f"{side}_elbow"])
        elbow = np.linalg.norm(est.joints[base + 1] - j[f"{side}_elbow"])
        # The elbow sits an anthropometric upper-arm length down the arm (the subject's
        # is 3.5 cm shorter), so its distance is mostly along the arm.
        assert upper < 6.0 and fore < 10.0 and elbow < 0.06, (side, upper, fore, elbow)


def test_estimated_body_parts_match_the_skeleton_segmentation():
    scans, _, _ = _scans()
    p = scans[0].points("world")
    truth = body_parts().label(p)
    est = estimate_body_parts(p)
    assert isinstance(est, BodyParts) and len(est) == 9
    assert np.mean(est.label(p) == truth) > 0.9


# --------------------------------------------------------------------------- bad input


def _blob(name="blob", depth=1.5):
    d = np.zeros((60, 80), np.float32)
    d[20:40, 30:50] = depth
    return RangeScan(d, Intrinsics(80.0, 80.0, 39.5, 29.5), name=name)


def test_bad_input_gives_clear_errors():
    good = _blob()
    with pytest.raises(RegistrationError, match="at least 2 scans"):
        register_rigid([good])
    empty = RangeScan(np.zeros((60, 80), np.float32), Intrinsics(80.0, 80.0, 39.5, 29.5), name="back")
    with pytest.raises(RegistrationError, match=r"scan 1 \('back'\): 0 valid depth pixels"):
        register_rigid([good, empty])
    bad = np.ones((60, 80), np.float32)
    bad[3, 7] = np.nan
    with pytest.raises(ScanError, match=r"1 non-finite pixels \(first at row 3, column 7"):
        RangeScan(bad, Intrinsics(80.0, 80.0, 39.5, 29.5), name="front")
    wall = RangeScan(np.full((60, 80), 2.0, np.float32), Intrinsics(80.0, 80.0, 39.5, 29.5), name="wall")
    with pytest.raises(RegistrationError, match=r"scan 1 \('wall'\): 0 occluding-contour pixels"):
        register_rigid([good, wall])
    with pytest.raises(RegistrationError, match=r"initial poses: expected \(2, 4, 4\)"):
        register_rigid([good, _blob()], np.eye(4)[None])
    with pytest.raises(ScanError, match="not a rigid transform"):
        RangeScan(good.depth, good.intrinsics, pose=np.diag([2.0, 1, 1, 1]))
    # Poses that put the other scan nowhere near: no correspondences at all.
    far = np.eye(4)
    far[:3, 3] = (5.0, 0.0, 0.0)
    with pytest.raises(RegistrationError, match="no contour correspondences"):
        register_rigid([good, _blob()], np.stack([np.eye(4), far]))
    with pytest.raises(RegistrationError, match="parents"):
        BodyParts(names=("a", "b"), parents=np.array([0, 0]), joints=np.zeros((2, 3)),
                  bones=np.zeros((1, 2, 3)), bone_part=np.array([0]))
    with pytest.raises(RegistrationError, match="max_distance_px"):
        RegistrationSettings(max_distance_px=(2.0, 5.0))
    assert issubclass(RegistrationError, ValueError) and issubclass(ScanError, ValueError)


# --------------------------------------------------------------------------- helpers


def test_turn_protocol_and_scan_helpers():
    _, cam = kinect_camera()
    poses = initial_turn_poses(cam, 4)
    # Key pose 1 is the left profile: the camera sits on the subject's left (+x) side.
    assert poses[1][0, 3] > 2.0 and abs(poses[1][2, 3]) < 1e-9
    assert np.allclose(poses[2][:3, 3], [0.0, cam[1, 3], -cam[2, 3]])
    # Project / back-project round trip and the z-buffer keeping the nearest point.
    intr = Intrinsics(100.0, 110.0, 31.5, 23.5)
    depth = np.zeros((48, 64), np.float32)
    depth[10:30, 20:40] = np.linspace(1.0, 2.0, 20, dtype=np.float32)[None, :]
    scan = RangeScan(depth, intr, pose=cam)
    p_world = scan.points("world")
    uv, z = scan.project_world(p_world)
    rows, cols = np.divmod(scan.pixel_index, 64)
    assert np.allclose(uv, np.c_[cols, rows], atol=1e-6) and np.allclose(z, depth[rows, cols], atol=1e-6)
    from capture.scan import scanner_side, splat
    pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 1.5], [0.001, 0.0, 3.0]])
    d, idx = splat(pts, Intrinsics(100.0, 110.0, 32.0, 24.0), (48, 64))
    assert idx[24, 32] == 1 and np.isclose(d[24, 32], 1.5) and np.count_nonzero(d) == 1
    with pytest.raises(ScanError, match="flat"):
        scanner_side(np.c_[np.random.default_rng(0).uniform(size=(100, 2)), np.zeros(100)])
    # A bar of progress works as well as a callback.
    scans, _, _ = _scans()
    seen = []
    few = RegistrationSettings(max_iterations=2, min_iterations=0, anneal_iterations=1)
    register_rigid(scans[:2], poses[:2], few, progress=lambda rec, p: seen.append(rec.iteration))
    assert seen == [0, 1]
    assert len(register_rigid(scans[:2], poses[:2], few, progress=True).history) == 2
