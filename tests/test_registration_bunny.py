"""Contour coherence on real range scans: the Stanford bunny's bun000 and bun090, a quarter
turn apart (../shared/data/bunny; PROVENANCE.md gives bun.conf's convention,
``p_world = R^-1 p + t`` with ``R = Rotation.from_quat([qx, qy, qz, qw])``).

The scans are point lists (Cyberware 3030MS); each gets a synthetic pinhole camera in its
own frame: the scanner's side is read off the data (:func:`capture.scan.scanner_side`:
the scanned surface bulges toward the scanner; both scans say +z, so the camera looks
along -z), 1 m from the points' centroid, 1 mm pixels at that distance; the points
are z-buffered into it (holes up to ~4 px closed) with PCA normals. (The range grid shows
the scanner itself was orthographic in x and perspective in y from about 1.3 m.)

From 20 random starts, each 15 degrees (random axis, about the bunny's centroid) and 2 cm
(random direction) off the true pose, contour coherence must end within 2 degrees and
3 mm of it; Open3D point-to-plane ICP from the same starts is reported beside it.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from capture.registration import (
    IcpSettings,
    icp_point_to_plane,
    register_rigid,
    registration_error,
    rotation_angle,
)
from capture.scan import RangeScan, point_normals, rigid_inverse, scanner_side, synthesise_camera

PIXEL = 0.001
DISTANCE = 1.0


def _conf(path):
    out = {}
    for line in path.read_text().splitlines():
        f = line.split()
        if f and f[0] == "bmesh":
            tx, ty, tz, qx, qy, qz, qw = map(float, f[2:9])
            m = np.eye(4)
            m[:3, :3] = Rotation.from_quat([qx, qy, qz, qw]).inv().as_matrix()
            m[:3, 3] = (tx, ty, tz)
            out[f[1]] = m
    return out


def _scan(folder, name, conf):
    import open3d as o3d

    p = np.asarray(o3d.io.read_point_cloud(str(folder / name)).points)
    side = scanner_side(p)
    intr, cam, shape = synthesise_camera(p, (0.0, 0.0, -side), PIXEL, DISTANCE)
    scan = RangeScan.from_points(p, intr, cam, shape, fill_px=2, normals_world=point_normals(p, cam[:3, 3]),
                                 name=name)
    # scan.pose: camera -> scan frame; conf: scan frame -> world.
    return scan, conf[name] @ cam, side, p


@pytest.fixture(scope="module")
def bunny(shared_data):
    folder = shared_data / "bunny"
    conf = _conf(folder / "bun.conf")
    s0, t0, side0, _ = _scan(folder, "bun000.ply", conf)
    s1, t1, side1, p1 = _scan(folder, "bun090.ply", conf)
    centroid = (conf["bun090.ply"] @ np.c_[p1, np.ones(len(p1))].T)[:3].T.mean(axis=0)
    return s0, s1, np.array([t0, t1]), conf["bun090.ply"], centroid, (side0, side1)


def _error(poses, scan1, m_true, centroid):
    """(degrees, mm at the scan frame's origin, mm at the bunny's centroid) of bun090's
    estimated scan-to-world transform against bun.conf's."""
    m = poses[1] @ rigid_inverse(scan1.pose)
    angle, at_centroid = registration_error(m, m_true, centroid)
    return np.degrees(angle), 1000 * np.linalg.norm(m[:3, 3] - m_true[:3, 3]), 1000 * at_centroid


def test_bunny_scanner_side_and_truth(bunny):
    s0, s1, truth, m_true, centroid, sides = bunny
    assert sides == (1, 1)  # both scanned from +z
    assert s0.valid_count > 10000 and s1.valid_count > 8000
    # bun.conf's poses put the two scans a quarter turn apart about y.
    assert abs(np.degrees(rotation_angle(rigid_inverse(truth[0]) @ truth[1])) - 90) < 1.0


def test_bunny_contour_coherence_from_20_starts(bunny):
    s0, s1, truth, m_true, centroid, _ = bunny
    rng = np.random.default_rng(2014)
    icp_settings = IcpSettings(max_correspondence_distance=0.01, voxel=0.001, normal_radius=0.005)
    cc, icp, its, wall = [], [], [], 0.0
    for _ in range(20):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        r = Rotation.from_rotvec(np.radians(15.0) * axis).as_matrix()
        shift = rng.normal(size=3)
        shift *= 0.02 / np.linalg.norm(shift)
        kick = np.eye(4)
        kick[:3, :3] = r
        kick[:3, 3] = centroid - r @ centroid + shift
        start = np.array([truth[0], kick @ truth[1]])
        res = register_rigid([s0, s1], start)
        cc.append(_error(res.poses, s1, m_true, centroid))
        its.append(len(res.history))
        wall += res.wall_s
        icp.append(_error(icp_point_to_plane([s0, s1], start, icp_settings).poses, s1, m_true, centroid))
    cc, icp = np.array(cc), np.array(icp)
    print("\nstart  contour coherence (deg, mm origin, mm centroid)   Open3D ICP point-to-plane")
    for i in range(20):
        print(f" {i:2d}    {cc[i, 0]:5.2f} {cc[i, 1]:5.2f} {cc[i, 2]:5.2f}  ({its[i]} iterations)"
              f"          {icp[i, 0]:6.2f} {icp[i, 1]:7.2f} {icp[i, 2]:7.2f}")
    print(f"contour coherence: worst {cc[:, 0].max():.2f} deg / {cc[:, 1:].max():.2f} mm, median "
          f"{np.median(cc[:, 0]):.2f} deg; {wall / 20:.2f} s per registration")
    print(f"ICP: worst {icp[:, 0].max():.2f} deg / {icp[:, 1:].max():.1f} mm, median {np.median(icp[:, 0]):.2f} deg")
    assert cc[:, 0].max() <= 2.0
    assert cc[:, 1:].max() <= 3.0
    # ICP's worst start ends far off; contour coherence's worst is far better.
    assert icp[:, 0].max() > 5 * cc[:, 0].max()
