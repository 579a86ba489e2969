"""Ground removal (capture/ground.py) on a synthetic scan: the human-like subject standing
on a floor, boxes and a pole beyond the capture cylinder, depth noise of a fused scan
(sigma 1.5 mm), and a camera pose off by the accelerometer's error (1 degree, 1 cm).
Ray-cast with Open3D, so every pixel knows whether it shows the subject, floor or clutter."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from synthetic_subject import build_subject, floor_and_clutter

from capture.ground import GroundError, GroundSettings, level_pose, remove_ground
from capture.registration import rotation_angle
from capture.scan import Intrinsics, RangeScan, look_at, raycast_scan

INTR = Intrinsics(580.0, 580.0, 319.5, 239.5)
SHAPE = (480, 640)


@pytest.fixture(scope="module")
def scene():
    subject = build_subject()
    fv, ff, kind = floor_and_clutter()
    v = np.concatenate([subject.vertices, fv])
    f = np.concatenate([subject.faces, ff + len(subject.vertices)])
    kinds = np.concatenate([np.zeros(len(subject.faces), int), kind])  # 0 subject, 1 floor, 2 clutter
    cam = look_at((0.25, 1.1, 2.7), (0.0, 0.8, 0.0))
    scan, ids = raycast_scan(v, f, INTR, cam, SHAPE, name="front", with_ids=True)
    label = np.where(ids >= 0, kinds[np.maximum(ids, 0)], -1)
    height = np.full(SHAPE, np.nan)
    height.ravel()[scan.pixel_index] = scan.points("world")[:, 1]
    rng = np.random.default_rng(5)
    noisy = np.where(scan.depth > 0, scan.depth + rng.normal(0, 0.0015, SHAPE), 0).astype(np.float32)
    # The pose the sensor reports: off by about 1 degree of tilt and 1 cm of height.
    err = np.eye(4)
    err[:3, :3] = Rotation.from_rotvec(np.radians([1.0, 0.0, 0.6])).as_matrix()
    err[1, 3] = 0.01
    given = RangeScan(noisy, INTR, pose=err @ cam, name="front")
    return given, cam, label, height


def test_floor_removed_feet_kept_clutter_gone(scene):
    scan, cam, label, height = scene
    subject, floor, clutter = label == 0, label == 1, label == 2
    assert floor.sum() > 20000 and clutter.sum() > 5000 and subject.sum() > 20000
    # The feet are in view (the shoes reach the floor).
    assert np.nanmin(np.where(subject, height, np.nan)) < 0.002
    r = remove_ground(scan)
    kept = r.scan.valid
    lost = subject & ~kept
    print(f"\nfloor {r.floor_inliers} inliers, rms {1000 * r.floor_rms:.2f} mm, tilt {np.degrees(r.tilt):.2f} deg; "
          f"removed {r.removed_floor} at/below the floor, {r.removed_outside} outside the cylinder, "
          f"{r.removed_components} in small components; kept {r.kept} of {subject.sum()} subject pixels; "
          f"highest lost subject point {1000 * np.nanmax(np.where(lost, height, np.nan)):.1f} mm; {r.wall_s:.2f} s")
    assert not np.any(kept & floor)                         # no floor left
    assert not np.any(kept & clutter)                       # clutter beyond the cylinder gone
    assert not np.any(kept & ~subject)
    # No feet cut: at most 1 cm of the shoes lost (every subject pixel above 1.2 cm kept,
    # the 2 mm allowing for the depth noise), and the kept shoes reach below 1 cm.
    assert not np.any(lost & (height > 0.012))
    assert np.nanmin(np.where(kept, height, np.nan)) < 0.010
    # The fitted floor matches the true one (y = 0 in the true frame) despite the pose
    # error: levelling the given pose recovers the true pose.
    assert np.degrees(rotation_angle(np.linalg.inv(cam) @ r.levelled_pose)) < 0.15
    assert abs(r.levelled_pose[1, 3] - cam[1, 3]) < 0.002


def test_accelerometer_up_instead_of_the_pose(scene):
    scan, cam, label, _ = scene
    # A pose that is wrong by 12 degrees of tilt, and the accelerometer's up (true up in
    # the camera frame, 1 degree off) instead.
    bad = np.eye(4)
    bad[:3, :3] = Rotation.from_rotvec(np.radians([12.0, 0.0, 0.0])).as_matrix()
    tilted = RangeScan(scan.depth, scan.intrinsics, pose=bad @ cam, name="front")
    up_cam = Rotation.from_rotvec(np.radians([0.0, 0.0, 1.0])).apply(cam[:3, :3].T @ [0.0, 1.0, 0.0])
    with pytest.raises(GroundError, match="no floor"):
        remove_ground(tilted, GroundSettings(max_tilt=np.radians(8.0)))
    r = remove_ground(tilted, GroundSettings(max_tilt=np.radians(8.0)), up_camera=up_cam)
    kept = r.scan.valid
    assert not np.any(kept & (label != 0))
    assert np.degrees(rotation_angle(np.linalg.inv(cam) @ r.levelled_pose)) < 0.15


def test_level_pose_exact():
    cam = look_at((0.3, 1.2, 2.0), (0.0, 0.9, 0.0))
    tilt = np.eye(4)
    tilt[:3, :3] = Rotation.from_rotvec([0.05, 0.2, -0.03]).as_matrix()
    tilt[:3, 3] = (0.1, 0.02, -0.05)
    n = tilt[:3, :3] @ [0.0, 1.0, 0.0]
    d = -float(n @ tilt[:3, 3])  # the floor y = 0 moved by `tilt`
    levelled = level_pose(tilt @ cam, np.r_[n, d])
    # Levelling undoes the tilt up to a turn about y and a shift along the floor.
    delta = levelled @ np.linalg.inv(cam)
    assert np.allclose(delta[:3, :3] @ [0.0, 1.0, 0.0], [0.0, 1.0, 0.0], atol=1e-9)
    assert abs(levelled[1, 3] - cam[1, 3]) < 1e-9


def test_ground_bad_input():
    empty = RangeScan(np.zeros((40, 50), np.float32), INTR, name="left")
    with pytest.raises(GroundError, match="scan 'left': 0 valid depth pixels"):
        remove_ground(empty)
    # A subject with no floor in view: the ground plane cannot be found.
    subject = build_subject()
    cam = look_at((0.0, 1.3, 2.0), (0.0, 1.3, 0.0))
    upper = raycast_scan(subject.vertices, subject.faces, INTR, cam, SHAPE, name="upper")
    with pytest.raises(GroundError, match=r"scan 'upper': no floor: none of the \d+ largest planes"):
        remove_ground(upper)
    with pytest.raises(GroundError, match="up_camera"):
        remove_ground(upper, up_camera=(0.0, 0.0, 0.0))
    with pytest.raises(GroundError, match="radius"):
        GroundSettings(radius=0.0)
    assert issubclass(GroundError, ValueError)
