"""The simulated Kinect v1: rendering geometry, projector shadow, noise through the full
sensor, motor and accelerometer, ground-truth poses, and a comparison with a real
Kinect v1 frame (TUM RGB-D)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from capture import noise as kn
from capture.kinect_sim import (
    KINECT_V1_INTRINSICS,
    KinectRenderer,
    KinectSimSettings,
    SceneSettings,
    SimulatedKinect,
    SimulatedTiltMotor,
    camera_to_world,
    check_tilt,
)
from capture.motor import TiltRangeError
from capture.recording import read_tum_frame
from capture.subjects import STILL, HumanShape, MeshingSettings, SubjectPose, parametric_human

K = KINECT_V1_INTRINSICS.scaled(320, 240)
#: A camera at the origin looking down -z (world), OpenCV axes.
LOOK_MINUS_Z = np.diag([1.0, -1.0, -1.0, 1.0])
NO_ROOM = SceneSettings(floor=False, wall_z=None, box=None)


@pytest.fixture(scope="module")
def renderer():
    with KinectRenderer(K) as r:
        yield r
        assert r.ctx.error == "GL_NO_ERROR"


@pytest.fixture(scope="module")
def human():
    return parametric_human(HumanShape(), MeshingSettings(voxel=0.015))


def _quad(corners, color=(200, 200, 200)):
    c = np.asarray(corners, np.float64)
    n = np.cross(c[1] - c[0], c[3] - c[0])
    n /= np.linalg.norm(n)
    return c, np.tile(n, (4, 1)), np.tile([*color, 255], (4, 1)).astype(np.uint8), np.array([[0, 1, 2], [0, 2, 3]])


def _rays(k):
    u, v = np.meshgrid(np.arange(k.width), np.arange(k.height))
    return np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, dtype=float)], -1)


def _only(renderer, key, mesh):
    for other in list(renderer._objects):
        renderer.remove(other)
    renderer.set_mesh(key, *mesh)


def test_fronto_parallel_plane_depth_is_exact(renderer):
    _only(renderer, "plane", _quad([(-5, -5, -1.5), (5, -5, -1.5), (5, 5, -1.5), (-5, 5, -1.5)]))
    r = renderer.render(LOOK_MINUS_Z)
    assert np.all(r.depth > 0)
    assert np.abs(r.depth - 1.5).max() < 1e-5  # well under a millimetre
    assert np.allclose(r.cos_theta[K.height // 2, K.width // 2], 1.0, atol=1e-4)
    assert not r.shadow.any()


def test_slanted_plane_depth_matches_ray_intersection(renderer):
    # a plane 2 m away, turned 40 degrees about the vertical axis
    a = math.radians(40)
    n = np.array([math.sin(a), 0.0, math.cos(a)])
    centre = np.array([0.0, 0.0, -2.0])
    e1 = np.array([math.cos(a), 0.0, -math.sin(a)]) * 6
    e2 = np.array([0.0, 6.0, 0.0])
    _only(renderer, "plane", _quad([centre - e1 - e2, centre + e1 - e2, centre + e1 + e2, centre - e1 + e2]))
    r = renderer.render(LOOK_MINUS_Z)
    # in camera coordinates (x, -y, -z): plane n_c . p = n_c . c_c
    flip = np.array([1.0, -1.0, -1.0])
    nc, cc = n * flip, centre * flip
    rays = _rays(K)
    z_true = (nc @ cc) / (rays @ nc)
    hit = r.depth > 0
    assert hit.mean() > 0.99
    assert np.abs(r.depth[hit] - z_true[hit]).max() < 0.001  # mm before noise
    assert np.median(r.cos_theta[hit]) == pytest.approx(math.cos(a), abs=0.05)


def test_sphere_depth_and_grazing_dropout(renderer):
    radius, dist = 0.25, 1.2
    m = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    v = m.vertices + [0, 0, -dist]
    _only(renderer, "sphere", (v, m.vertices / radius, np.full((len(v), 4), 200, np.uint8), m.faces))
    r = renderer.render(LOOK_MINUS_Z)
    rays = _rays(K)
    c = np.array([0.0, 0.0, dist])
    b = rays @ c
    a = np.einsum("ijk,ijk->ij", rays, rays)
    disc = b ** 2 - a * (c @ c - radius ** 2)
    z_true = np.where(disc > 0, (b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    both = (r.depth > 0) & (z_true > 0) & (r.cos_theta > 0.3)
    assert both.sum() > 3000
    assert np.abs(r.depth[both] - z_true[both]).max() < 0.001
    # silhouette area matches the analytic disc within a pixel ring
    assert abs(int((r.depth > 0).sum()) - int((z_true > 0).sum())) < 2 * math.pi * 90
    # with the Kinect's noise: the rim (theta > 82 degrees) reads nothing, the face-on
    # part (theta < 60 degrees) nearly always reads
    rng = np.random.default_rng(0)
    noisy = kn.kinect_noise(r.depth, r.cos_theta, r.shadow, rng, kn.NoiseSettings(lateral=False))
    rim = (r.depth > 0) & (r.cos_theta < math.cos(math.radians(82)))
    face = (r.depth > 0) & (r.cos_theta > math.cos(math.radians(60)))
    assert rim.sum() > 50 and np.all(noisy[rim] == 0)
    assert np.mean(noisy[face] > 0) > 0.99


def test_projector_shadow_lies_left_of_an_occluder(renderer):
    """Board 1 m away in front of a wall 2 m away: the projector (7.5 cm along +x) leaves
    a band of fx * b * (1/1 - 1/2) px of wall unlit just left of the board, none right."""
    wall = _quad([(-5, -5, -2), (5, -5, -2), (5, 5, -2), (-5, 5, -2)])
    board = _quad([(-0.2, -0.2, -1), (0.2, -0.2, -1), (0.2, 0.2, -1), (-0.2, 0.2, -1)], (90, 90, 90))
    for other in list(renderer._objects):
        renderer.remove(other)
    renderer.set_mesh("wall", *wall)
    renderer.set_mesh("board", *board)
    r = renderer.render(LOOK_MINUS_Z)
    rows = slice(K.height // 2 - 20, K.height // 2 + 20)
    board_mask = np.abs(r.depth - 1.0) < 1e-3
    assert not r.shadow[board_mask].any()
    expected = K.fx * 0.075 * (1.0 / 1.0 - 1.0 / 2.0)  # 10.9 px at 320x240
    left_edge = int(round(K.cx - 0.2 * K.fx))
    right_edge = int(round(K.cx + 0.2 * K.fx))
    widths = r.shadow[rows, : left_edge + 1].sum(axis=1)
    assert np.median(widths) == pytest.approx(expected, abs=1.5)
    assert r.shadow[rows, left_edge - int(expected) + 2: left_edge].all()
    assert not r.shadow[rows, right_edge:].any()
    noisy = kn.kinect_noise(r.depth, r.cos_theta, r.shadow, np.random.default_rng(1),
                            kn.NoiseSettings(lateral=False, speckle=0.0))
    assert np.all(noisy[r.shadow] == 0)


def test_flat_wall_through_the_full_sensor():
    """A wall facing the sensor 2 m away: the sensor's depth spread is Nguyen's sigma and
    its distinct values are one disparity step (0.00307 z^2) apart."""
    settings = KinectSimSettings.reduced(scene=SceneSettings(floor=False, box=None, wall_z=-0.8, wall_height=6.0),
                                         sensor_height=1.5, noise=kn.NoiseSettings(speckle=0.0), seed=5)
    tiny = parametric_human(HumanShape(height=0.6), MeshingSettings(voxel=0.03))
    with SimulatedKinect(tiny, settings, poses={"front": SubjectPose("front", translation=(5, 0, 5))}) as sim:
        frames = [sim.capture() for _ in range(4)]
    z = 1.2 + 0.8
    d = np.stack([f.depth for f in frames])[:, 40:-40, 40:-40].astype(np.float64)
    vals = d[d > 0]
    assert len(vals) > 0.99 * d.size
    assert vals.std() == pytest.approx(float(kn.axial_sigma(z)), rel=0.06)
    levels = np.unique(vals)
    assert np.median(np.diff(levels) / levels[1:] ** 2) == pytest.approx(0.00307, rel=0.02)
    assert abs(vals.mean() - z) < 0.003


def test_tilt_motor_timing_and_limits():
    speed = math.radians(15)
    m = SimulatedTiltMotor(speed, angle=math.radians(-27))
    m.command(math.radians(27), 0.0)
    assert m.arrival() == pytest.approx(54 / 15)  # 3.6 s for the whole sweep
    assert m.angle(1.8) == pytest.approx(0.0, abs=1e-12)
    assert m.status(1.0) == "moving" and m.status(3.7) == "stopped"
    assert m.angle(10.0) == pytest.approx(math.radians(27))
    m.command(math.radians(30), 10.0)  # beyond +-27: clamped, reported at the limit
    assert m.target == pytest.approx(math.radians(27))
    assert m.status(10.1) == "limit"
    with pytest.raises(TiltRangeError, match="31"):
        m.command(math.radians(32), 11.0)
    assert check_tilt(math.radians(-29)) == (math.radians(-27), True)


def test_sensor_motor_accelerometer_and_camera_pose(human):
    with SimulatedKinect(human, KinectSimSettings.reduced(seed=2)) as sim:
        sim.set_tilt(math.radians(-27))
        frames = [f for _, f in zip(range(30), sim.frames())]
        # 30 frames at 30 fps = 1 s: the motor went 15 degrees down
        assert frames[-1].timestamp == pytest.approx(1.0)
        assert math.degrees(frames[-1].tilt) == pytest.approx(-15, abs=0.5)
        for f in frames:
            assert f.depth.shape == (240, 320) and f.depth.dtype == np.float32
            assert f.color.shape == (240, 320, 3) and f.color.dtype == np.uint8
            # reported tilt is in half degrees; the ground-truth camera pitches with the motor
            assert (2 * math.degrees(f.tilt)) == pytest.approx(round(2 * math.degrees(f.tilt)))
            true = math.atan2(f.camera_to_world[1, 2], -f.camera_to_world[2, 2])
            assert abs(math.degrees(true - f.tilt)) <= 0.25 + 1e-9
        # the accelerometer: gravity at ~1 degree of noise around the true pitch
        sim.time = 100.0  # the motor has long stopped at -27
        readings = np.array([sim.accel for _ in range(3000)])
        pitch = np.degrees(kn.tilt_from_gravity(readings))
        assert pitch.mean() == pytest.approx(-27, abs=0.1)
        assert pitch.std() == pytest.approx(1.0, rel=0.1)
        assert np.linalg.norm(readings, axis=1).mean() == pytest.approx(9.81, rel=0.01)
        assert sim.motor_status == "stopped"
        assert math.degrees(sim.tilt) == pytest.approx(-27)
        with pytest.raises(TiltRangeError):
            sim.set_tilt(math.radians(40))


def test_camera_pose_model():
    s = KinectSimSettings()
    level = camera_to_world(0.0, s)
    assert np.allclose(level[:3, 3], [0, 1.0, 1.2])
    assert np.allclose(level[:3, 2], [0, 0, -1])  # looks towards the subject
    up = camera_to_world(math.radians(27), s)
    assert up[1, 2] == pytest.approx(math.sin(math.radians(27)))  # optical axis tilts up
    # the head pivots 3.5 cm below the optical centre
    assert np.linalg.norm(up[:3, 3] - (level[:3, 3] - [0, s.pivot_height, 0])) == pytest.approx(s.pivot_height)


def test_ground_truth_pose_projects_the_subject_where_it_is_rendered(human):
    """Visible subject vertices, projected with the frame's ground-truth camera pose and
    the intrinsics, land on pixels whose noise-free depth is their camera z."""
    with SimulatedKinect(human, KinectSimSettings.reduced(scene=NO_ROOM)) as sim:
        for tilt in (-20.0, 0.0, 20.0):
            c2w = camera_to_world(math.radians(tilt), sim.settings)
            r = sim.render_clean(c2w)
            w2c = np.linalg.inv(c2w)
            v = human.vertices @ w2c[:3, :3].T + w2c[:3, 3]
            n = human.normals @ w2c[:3, :3].T
            facing = np.einsum("ij,ij->i", n, -v / np.linalg.norm(v, axis=1, keepdims=True)) > 0.7
            u = np.rint(K.fx * v[:, 0] / v[:, 2] + K.cx).astype(int)
            vv = np.rint(K.fy * v[:, 1] / v[:, 2] + K.cy).astype(int)
            inside = facing & (u >= 0) & (u < K.width) & (vv >= 0) & (vv < K.height)
            assert inside.sum() > 200
            err = np.abs(r.depth[vv[inside], u[inside]] - v[inside, 2])
            assert np.mean(err < 0.01) > 0.9, tilt


def test_subject_turns_between_poses(human):
    """The silhouette of the profile is narrower than the front's, and in the left
    profile the subject's left hand is nearer the sensor than its right."""
    with SimulatedKinect(human, KinectSimSettings.reduced(scene=NO_ROOM, perturbations=STILL)) as sim:
        front = sim.render_clean().depth > 0
        sim.begin_pose("left")
        left = sim.render_clean().depth > 0
        idx = human.skeleton.index
        j = human.joint_positions(sim.poses["left"])
    cols = lambda m: np.flatnonzero(m.any(axis=0))  # noqa: E731
    assert np.ptp(cols(left)) < 0.7 * np.ptp(cols(front))
    cam = camera_to_world(0.0, sim.settings)[:3, 3]
    assert np.linalg.norm(j[idx["leftHand"]] - cam) < np.linalg.norm(j[idx["rightHand"]] - cam) - 0.2


def test_full_frame_statistics_are_plausible_against_a_real_kinect(shared_data, human):
    """The simulated 640x480 frame and the TUM RGB-D Kinect v1 frame: both quantise
    depth in disparity steps of ~0.003 z^2 m, and both miss a plausible fraction of
    pixels (shadows, grazing surfaces, range)."""
    tum = read_tum_frame(shared_data / "rgbd" / "TUM_depth.png", shared_data / "rgbd" / "TUM_color.png")
    with SimulatedKinect(human, KinectSimSettings(seed=1)) as sim:
        sim_frame = sim.capture()
        assert sim_frame.depth.shape == (480, 640)
        assert sim.intrinsics.fov[0] == pytest.approx(math.radians(57.8), abs=math.radians(0.5))
        assert sim.intrinsics.fov[1] == pytest.approx(math.radians(44.9), abs=math.radians(0.5))

    def step_constant(depth):
        levels = np.unique(np.rint(depth[depth > 0] * 1000.0)) / 1000.0  # both in whole mm
        gaps, mid = np.diff(levels), 0.5 * (levels[1:] + levels[:-1])
        sel = (mid > 1.4) & (mid < 3.8) & (gaps > 0.0015)  # beyond ~1.4 m a step exceeds 1 mm
        return np.median(gaps[sel] / mid[sel] ** 2)

    c_tum, c_sim = step_constant(tum.depth), step_constant(sim_frame.depth)
    assert c_tum == pytest.approx(0.00292, rel=0.05)  # OpenNI's conversion in the TUM data
    assert c_sim == pytest.approx(0.00307, rel=0.05)
    assert c_sim == pytest.approx(c_tum, rel=0.1)
    miss_tum = 1 - tum.valid_fraction
    miss_sim = 1 - sim_frame.valid_fraction
    assert 0.1 < miss_tum < 0.3  # 19 %
    assert 0.02 < miss_sim < 0.4
    # shadows make up part of it: depth edges have a band of missing pixels on their left
    assert np.all(sim_frame.depth[sim_frame.depth > 0] >= 0.5)
    assert np.all(sim_frame.depth <= 4.0)


def test_render_time_is_reported(human, record_property):
    import time

    with SimulatedKinect(human, KinectSimSettings()) as sim:
        sim.capture()
        t = time.perf_counter()
        for _ in range(3):
            sim.capture()
        per_frame = (time.perf_counter() - t) / 3
    record_property("seconds_per_640x480_frame", per_frame)
    assert per_frame < 5.0  # a sanity bound, not a benchmark
