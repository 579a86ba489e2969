"""Super-resolution fusion of one key pose (capture/fusion.py): the motor / accelerometer
prior, frame-to-model ICP, the TSDF scan against a single frame (noise on a flat region,
coverage of the subject), and bad frames. A reduced simulated session (320x240, 12
frames over the 10 s sweep) keeps it fast."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy import ndimage

from capture.fusion import (
    FusionError,
    FusionSettings,
    SensorRig,
    fuse_pose,
    fuse_recording,
    prior_pitch_roll,
    remove_speckles,
)
from capture.kinect_sim import KinectSimSettings, SimulatedKinect, camera_to_world
from capture.noise import gravity_in_camera
from capture.recording import Recording, RecordingError
from capture.scan import Intrinsics as ScanIntrinsics
from capture.scan import raycast_scan
from capture.session import SessionSettings, capture_session, ground_truth
from capture.subjects import HumanShape, MeshingSettings, parametric_human

FRAMES = 12


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("fusion") / "session"
    subject = parametric_human(HumanShape(), MeshingSettings(voxel=0.015))
    with SimulatedKinect(subject, KinectSimSettings.reduced(seed=3)) as sensor:
        capture_session(sensor, root, SessionSettings(poses=("front",), frames_per_pose=FRAMES, progress=False),
                        prompt=lambda p: None)
    return Recording(root)


@pytest.fixture(scope="module")
def fused(session):
    return fuse_recording(session, "front", FusionSettings.fast())


def test_rig_matches_the_simulated_pivot():
    sim = KinectSimSettings()
    rig = SensorRig.from_sensor({"settings": sim.to_json()})
    assert rig.measured and rig.distance == sim.sensor_distance and rig.pivot_height == sim.pivot_height
    tilts = np.radians([-27.0, -8.5, 0.0, 13.0, 27.0])
    truth = np.array([np.linalg.inv(rig.mount_to_world) @ camera_to_world(t, sim) for t in tilts])
    assert np.allclose(rig.camera_to_mount(tilts), truth, atol=1e-12)
    # Without a recorded placement: the documented defaults, not measured.
    assert not SensorRig.from_sensor({"kind": "kinect-v1"}).measured


def test_prior_pitch_and_roll_from_tilt_and_accelerometer():
    s = FusionSettings()
    tilts = np.radians([-20.0, 0.0, 25.0])
    g = gravity_in_camera(tilts, roll=0.0)
    # The base rolled by 2 degrees: gravity seen in the camera, Rz(roll) Rx(pitch) (module doc).
    roll = math.radians(2.0)
    rig = SensorRig()
    rot = rig.camera_to_mount(tilts, roll)[:, :3, :3]
    g_rolled = np.einsum("nji,j->ni", rot, [0.0, 9.80665, 0.0])
    pitch, r = prior_pitch_roll(list(tilts), list(g_rolled), s)
    assert np.allclose(pitch, tilts, atol=1e-9) and r == pytest.approx(roll, abs=1e-9)
    # Accelerometer only, tilt only, neither.
    p_a, _ = prior_pitch_roll([None] * 3, list(g), s)
    p_t, r_t = prior_pitch_roll(list(tilts), [None] * 3, s)
    p_0, _ = prior_pitch_roll([None], [None], s)
    assert np.allclose(p_a, tilts) and np.allclose(p_t, tilts) and r_t == 0 and p_0[0] == 0
    # Both disagree: the tilt (sigma 0.14 degrees) outweighs the accelerometer (1 degree).
    p_b, _ = prior_pitch_roll([0.0], [gravity_in_camera(math.radians(1.0))], s)
    assert 0 < math.degrees(p_b[0]) < 0.05
    with pytest.raises(FusionError, match=r"frame 1 of pose 'front': accelerometer reads \|g\| = 0.50"):
        prior_pitch_roll([0.0, 0.0], [g[0], np.array([0.5, 0.0, 0.0])], s, "front")


def test_fused_scan_is_a_super_resolution_range_scan(fused, session):
    scan = fused.scan
    k = session.intrinsics
    assert scan.name == "front" and fused.frames_used == FRAMES
    assert scan.shape[1] == 2 * k.width and scan.intrinsics.fx == pytest.approx(2 * k.fx)
    assert np.allclose(scan.pose, SensorRig.from_sensor(session.sensor).mount_to_world)
    assert scan.colour is not None and scan.normals is not None and scan.mask is not None
    n = scan.camera_normals()
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-4)
    # The sweep covers the person from head to feet in one image taller than a frame.
    p = scan.points("world")
    subject = p[np.hypot(p[:, 0], p[:, 2]) < 0.35]
    assert subject[:, 1].min() < 0.08 and subject[:, 1].max() > 1.70
    assert scan.shape[0] > 2 * k.height
    # Skin, shirt and trousers are coloured (not the fill value): mostly seen by a frame.
    assert np.mean(fused.color_weight[scan.valid] > 0) > 0.9
    assert fused.summary()["frames_used"] == FRAMES


def test_icp_keeps_good_poses_and_repairs_bad_priors(fused, session):
    rot, pos = fused.pose_errors("refined")
    assert np.degrees(rot).mean() < 0.15 and pos.mean() < 0.002
    # Withhold the motor's tilt: the prior is the accelerometer's pitch (1 degree noise).
    frames = [replace(f, tilt=None) for f in session.frames("front")]
    rig = SensorRig.from_sensor(session.sensor)
    s = FusionSettings.fast()
    blind = fuse_pose(frames, session.intrinsics, rig, s, "front")
    prior_rot, _ = blind.pose_errors("prior")
    icp_rot, _ = blind.pose_errors("refined")
    print(f"\naccelerometer-only prior {np.degrees(prior_rot).mean():.3f} deg -> ICP "
          f"{np.degrees(icp_rot).mean():.3f} deg (mean over {len(frames)} frames)")
    assert np.degrees(prior_rot).mean() > 0.3
    assert icp_rot.mean() < 0.5 * prior_rot.mean()
    assert np.all(blind.icp_correspondences[1:] >= s.icp_min_correspondences)


def _floor_sigma(points_world: np.ndarray) -> float:
    """Standard deviation (m) of floor points 0.3-0.55 m from the axis about their plane."""
    r = np.hypot(points_world[:, 0], points_world[:, 2])
    f = points_world[(np.abs(points_world[:, 1]) < 0.03) & (r > 0.3) & (r < 0.55)]
    assert len(f) > 500
    a = np.c_[f[:, 0], f[:, 2], np.ones(len(f))]
    coef, *_ = np.linalg.lstsq(a, f[:, 1], rcond=None)
    return float(np.std(f[:, 1] - a @ coef))


def test_fusion_beats_a_single_frame(fused, session):
    k = session.intrinsics
    intr = ScanIntrinsics(k.fx, k.fy, k.cx, k.cy)
    subject, poses = ground_truth(session)
    verts = subject.posed_vertices(poses["front"])
    tilts = np.array([r.tilt for r in session.frame_records("front")])
    # Noise on a flat region (the floor) in the frame looking down most: single frame vs
    # fused scan, both with their true poses.
    down = session.frame("front", int(np.argmin(tilts)))
    z = down.depth
    v, u = np.nonzero(z > 0)
    pc = np.stack([(u - k.cx) / k.fx * z[v, u], (v - k.cy) / k.fy * z[v, u], z[v, u]], axis=1)
    single_sigma = _floor_sigma(pc @ down.camera_to_world[:3, :3].T + down.camera_to_world[:3, 3])
    fused_sigma = _floor_sigma(fused.scan.points("world"))
    frame = session.frame("front", int(np.argmin(np.abs(tilts))))   # the most level frame
    cam = frame.camera_to_world
    z = frame.depth
    # Coverage of the subject, seen from the frame's own camera: the frame's readings on
    # its true silhouette against the fused surface ray-cast into the same pixels.
    truth = raycast_scan(verts, subject.faces, intr, cam, z.shape)
    fv, ff = fused.surface
    m2w = fused.rig.mount_to_world
    fused_view = raycast_scan(fv @ m2w[:3, :3].T + m2w[:3, 3], ff, intr, cam, z.shape)
    # Inside the true silhouette (3 px in from its rim): holes (projector shadow, dropouts,
    # speckle) of the frame against the fused surface.
    on_subject = ndimage.binary_erosion(truth.valid, iterations=3)
    near = lambda d: (d > 0) & (np.abs(d - truth.depth) < 0.02)  # noqa: E731
    single_holes = np.mean(~near(z)[on_subject])
    fused_holes = np.mean(~near(fused_view.depth)[on_subject])
    # Valid pixels on the subject: the frame sees part of the body, the scan all of it at 2x.
    scan_pts = fused.scan.points("world")
    on_body = np.count_nonzero(np.hypot(scan_pts[:, 0], scan_pts[:, 2]) < 0.35)
    print(f"\nfloor sigma: single frame {1000 * single_sigma:.2f} mm, fused {1000 * fused_sigma:.2f} mm; "
          f"holes inside the silhouette: single frame {100 * single_holes:.2f} %, fused {100 * fused_holes:.2f} %; "
          f"valid subject pixels: single frame {np.count_nonzero(near(z))}, fused scan {on_body}")
    assert fused_sigma < 0.6 * single_sigma
    assert fused_holes < 0.5 * single_holes
    assert on_body > 4 * np.count_nonzero(near(z))


def test_speckles_go_and_surfaces_stay():
    d = np.zeros((60, 80), np.float32)
    d[10:50, 20:60] = 1.2
    rng = np.random.default_rng(0)
    d[rng.integers(0, 60, 40), rng.integers(0, 8, 40)] = 1.0   # isolated readings in the left strip
    out = remove_speckles(d, FusionSettings())
    assert not out[:, :8].any()
    assert np.count_nonzero(out[12:48, 22:58]) == 36 * 36


def test_bad_frames_are_named(session):
    rig = SensorRig.from_sensor(session.sensor)
    s = FusionSettings.fast(progress=False)
    good = list(session.frames("front", color=False))[:4]

    def with_depth(i, depth):
        return [f if f.index != i else replace(f, depth=depth) for f in good]

    nan = good[2].depth.copy()
    nan[5:7, 9] = np.nan
    with pytest.raises(RecordingError, match=r"frame 2 of pose 'front': 2 depth pixels are NaN"):
        fuse_pose(with_depth(2, nan), session.intrinsics, rig, s, "front")
    with pytest.raises(RecordingError, match=r"frame 1 of pose 'front': 0 valid depth pixels"):
        fuse_pose(with_depth(1, np.zeros_like(nan)), session.intrinsics, rig, s, "front")
    with pytest.raises(RecordingError, match=r"frame 3 of pose 'front': depth is 160x120"):
        fuse_pose(with_depth(3, np.ones((120, 160), np.float32)), session.intrinsics, rig, s, "front")
    # The subject 3 m away: no reading inside the capture range in any frame.
    far = [replace(f, depth=np.where(f.depth > 0, 3.2, 0).astype(np.float32)) for f in good]
    with pytest.raises(FusionError, match=r"pose 'front': none of its 4 frames has a depth reading inside "
                                          r"the capture range"):
        fuse_pose(far, session.intrinsics, rig, s, "front")
    with pytest.raises(FusionError, match="depth_min 2.5 must be below depth_max 2.2"):
        FusionSettings(depth_min=2.5)
