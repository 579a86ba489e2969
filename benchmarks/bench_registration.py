"""Registration timings and accuracy (printed, never asserted).

    python benchmarks/bench_registration.py [--starts 5] [--repeats 1]

1. Four key-pose scans at 640x480 (Kinect-like, f = 580 px, 2.8 m away) of the synthetic
   human-like subject (tests/synthetic_subject.py), a quarter turn apart with a few
   degrees / centimetres of error: contour-coherence rigid registration, then the same
   scans with the arms moved between poses: rigid + piecewise rigid; Open3D
   point-to-plane ICP from the same starts beside each.
2. The Stanford bunny pair bun000/bun090 (../shared/data/bunny, skipped when absent) from
   ``--starts`` starts 15 degrees / 2 cm off: contour coherence and ICP per start.

Times are wall seconds per registration (best of ``--repeats``); errors are the worst key
pose's rotation (degrees) and the displacement of the subject's centre (mm).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from scipy.spatial.transform import Rotation  # noqa: E402
from synthetic_subject import build_subject, placement  # noqa: E402

from capture.registration import (  # noqa: E402
    IcpSettings,
    icp_point_to_plane,
    initial_turn_poses,
    register_piecewise,
    register_rigid,
    registration_error,
)
from capture.scan import (  # noqa: E402
    Intrinsics,
    RangeScan,
    look_at,
    point_normals,
    raycast_scan,
    rigid_inverse,
    scanner_side,
    synthesise_camera,
)

PERTURBED = [(0.0, (0.0, 0.0), (0.0, 0.0)), (-93.5, (0.8, -0.5), (0.025, -0.02)),
             (-177.5, (-0.6, 0.7), (-0.03, 0.015)), (-274.0, (0.5, 0.9), (0.01, 0.035))]
CENTRE = np.array([0.0, 1.0, 0.0])


def timed(fn, repeats: int):
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def worst_error(poses, truth, centre=CENTRE):
    e = np.array([registration_error(poses[k], truth[k], centre) for k in range(1, len(poses))])
    return float(np.degrees(e[:, 0].max())), 1000 * float(e[:, 1].max())


def human_scans(arms):
    intr = Intrinsics(580.0, 580.0, 319.5, 239.5)
    cam = look_at((0.0, 1.0, 2.8), (0.0, 0.95, 0.0))
    scans, truth = [], []
    for k, (yaw, tilt, off) in enumerate(PERTURBED):
        subject = build_subject(arms[k] if arms else None)
        t = rigid_inverse(placement(np.radians(yaw), tuple(np.radians(tilt)), off)) @ cam
        truth.append(t)
        scans.append(raycast_scan(subject.vertices, subject.faces, intr, t, (480, 640), name=f"pose{k}"))
    return scans, np.array(truth), initial_turn_poses(cam, 4)


def bench_human(rows, repeats):
    scans, truth, init = human_scans(None)
    n = sum(s.valid_count for s in scans)
    t, res = timed(lambda: register_rigid(scans, init), repeats)
    rows.append(("4 scans 640x480, rigid subject", "contour coherence, rigid", t, len(res.history),
                 worst_error(res.poses, truth), f"{n:,} points"))
    t, res = timed(lambda: icp_point_to_plane(scans, init), repeats)
    rows.append(("", "Open3D ICP point-to-plane", t, None, worst_error(res.poses, truth), ""))

    z, x, d = (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), np.radians
    arms = [None, {1: (z, d(5.0)), 2: (x, d(-6.0)), 3: (z, d(-4.0)), 4: (x, d(7.0))},
            {1: (z, d(-4.0)), 2: (x, d(6.0)), 3: (z, d(5.0)), 4: (x, d(-5.0))},
            {1: (z, d(4.0)), 2: (x, d(-7.0)), 3: (z, d(-5.0)), 4: (x, d(6.0))}]
    scans, truth, init = human_scans(arms)
    from synthetic_subject import body_parts

    t, rigid = timed(lambda: register_rigid(scans, init), repeats)
    rows.append(("4 scans 640x480, arms moved", "contour coherence, rigid", t, len(rigid.history),
                 worst_error(rigid.poses, truth), f"residual {1000 * rigid.residual:.2f} mm"))
    parts = body_parts()
    t, pw = timed(lambda: register_piecewise(scans, rigid, parts), repeats)
    rows.append(("", "  + piecewise rigid (9 parts)", t, len(pw.history), None,
                 f"part residual {1000 * pw.rigid_residual:.2f} -> {1000 * pw.residual:.2f} mm"))
    t, res = timed(lambda: icp_point_to_plane(scans, init), repeats)
    rows.append(("", "Open3D ICP point-to-plane", t, None, worst_error(res.poses, truth), ""))


def bench_bunny(rows, starts, repeats):
    folder = ROOT.parent / "shared" / "data" / "bunny"
    if not folder.is_dir():
        rows.append(("bunny pair", f"skipped: {folder} not found", None, None, None, ""))
        return
    import open3d as o3d

    conf = {}
    for line in (folder / "bun.conf").read_text().splitlines():
        f = line.split()
        if f and f[0] == "bmesh":
            m = np.eye(4)
            m[:3, :3] = Rotation.from_quat(list(map(float, f[5:9]))).inv().as_matrix()
            m[:3, 3] = list(map(float, f[2:5]))
            conf[f[1]] = m
    scans, truth = [], []
    for name in ("bun000.ply", "bun090.ply"):
        p = np.asarray(o3d.io.read_point_cloud(str(folder / name)).points)
        intr, cam, shape = synthesise_camera(p, (0.0, 0.0, -scanner_side(p)), 0.00075, 1.0)
        scans.append(RangeScan.from_points(p, intr, cam, shape, fill_px=2,
                                           normals_world=point_normals(p, cam[:3, 3]), name=name))
        truth.append(conf[name] @ cam)
        centroid = (conf[name] @ np.c_[p, np.ones(len(p))].T)[:3].T.mean(axis=0)
    truth = np.array(truth)
    rng = np.random.default_rng(2014)
    icp_s = IcpSettings(max_correspondence_distance=0.01, voxel=0.001, normal_radius=0.005)
    t_cc, t_icp, e_cc, e_icp, its = [], [], [], [], []
    for _ in range(starts):
        axis = rng.normal(size=3)
        r = Rotation.from_rotvec(np.radians(15.0) * axis / np.linalg.norm(axis)).as_matrix()
        shift = rng.normal(size=3)
        kick = np.eye(4)
        kick[:3, :3] = r
        kick[:3, 3] = centroid - r @ centroid + 0.02 * shift / np.linalg.norm(shift)
        start = np.array([truth[0], kick @ truth[1]])
        t, res = timed(lambda start=start: register_rigid(scans, start), repeats)
        t_cc.append(t)
        its.append(len(res.history))
        e_cc.append(worst_error(res.poses, truth, centroid))
        t, res = timed(lambda start=start: icp_point_to_plane(scans, start, icp_s), repeats)
        t_icp.append(t)
        e_icp.append(worst_error(res.poses, truth, centroid))
    e_cc, e_icp = np.array(e_cc), np.array(e_icp)
    n = sum(s.valid_count for s in scans)
    rows.append((f"bunny pair, {starts} starts 15 deg/2 cm off", "contour coherence, rigid",
                 float(np.mean(t_cc)), int(np.mean(its)), tuple(e_cc.max(axis=0)),
                 f"{n:,} points; median {np.median(e_cc[:, 0]):.2f} deg"))
    rows.append(("", "Open3D ICP point-to-plane", float(np.mean(t_icp)), None, tuple(e_icp.max(axis=0)),
                 f"median {np.median(e_icp[:, 0]):.2f} deg"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--starts", type=int, default=5, help="bunny starts (default 5)")
    ap.add_argument("--repeats", type=int, default=1, help="runs per figure, best kept (default 1)")
    args = ap.parse_args(argv)
    print(f"registration benchmark: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"Python {platform.python_version()}")
    rows = []
    bench_human(rows, args.repeats)
    bench_bunny(rows, args.starts, args.repeats)
    print(f"{'case':40s} {'method':32s} {'s/reg':>7s} {'iter':>5s} {'worst deg':>10s} {'mm':>7s}  notes")
    for case, method, t, it, err, note in rows:
        ts = f"{t:7.2f}" if t is not None else " " * 7
        its = f"{it:5d}" if it is not None else " " * 5
        es = f"{err[0]:10.3f} {err[1]:7.2f}" if err is not None else " " * 18
        print(f"{case:40s} {method:32s} {ts} {its} {es}  {note}")


if __name__ == "__main__":
    main()
