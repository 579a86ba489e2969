"""Full-configuration surface accuracy of the reconstruction (issue 5: <= 3 mm mean and
<= 10 mm at the 95th percentile, after a rigid best fit), printed, never asserted.

    python benchmarks/accuracy_full.py [--human DIR] [--makehuman DIR] [--subjects human,makehuman]
                                       [--frames-per-pose 200] [--out DIR] [--regions]

For each subject (the parametric human, whose arms, head and spine move a few degrees
between key poses, and the MakeHuman body from ../shared/data/makehuman), a simulated
four-pose Kinect v1 session at 640x480 with ``--frames-per-pose`` frames per key pose is
reconstructed with :class:`capture.reconstruct.ReconstructSettings` defaults and
measured exactly as tests/test_reconstruct.py measures it: points sampled on the
reconstruction (60,000), rigidly best-fitted onto the front key pose's true surface,
their distances to it (:func:`capture.surface.surface_distance`).

A session folder given with ``--human`` / ``--makehuman`` is reused when it is complete
(else simulated into it: about 2-4 minutes per subject on 2 cores); without one, the
session is simulated into ``--out``/session-<subject>-<frames>. ``--regions`` also prints
the error per body region (the truth's triangle nearest each sample, by its vertices'
dominant skinning joint): hands, forearms, upper arms, head, feet, legs, torso.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from capture.reconstruct import ReconstructSettings, reconstruct  # noqa: E402
from capture.recording import Recording  # noqa: E402
from capture.session import ensure_simulated_session, ground_truth  # noqa: E402
from capture.surface import open3d_mesh, surface_distance  # noqa: E402

GOAL_MEAN_MM, GOAL_P95_MM = 3.0, 10.0
SAMPLES = 60000

#: Body regions by the VRM joint that dominates a truth vertex's skinning (others: torso).
REGIONS = {"hands": ("Hand", "Thumb", "Index", "Middle", "Ring", "Little"), "forearms": ("LowerArm",),
           "upper arms": ("UpperArm", "Shoulder"), "head": ("head", "neck", "Eye", "jaw"),
           "feet": ("Foot", "Toes"), "legs": ("UpperLeg", "LowerLeg")}


def vertex_regions(subject) -> np.ndarray:
    """(V,) region name of each vertex of a rigged subject (:data:`REGIONS`)."""
    names = np.array(subject.skeleton.names)
    rows = np.arange(len(subject.vertices))
    dom = subject.joints[rows, np.argmax(subject.weights, axis=1)].astype(np.int64)
    out = np.full(len(dom), "torso", dtype=object)
    for region, keys in REGIONS.items():
        hit = np.array([any(k in n for k in keys) for n in names])
        out[hit[dom]] = region
    return out


def region_errors(vertices, faces, true_vertices, true_faces, regions, alignment, seed: int = 0) -> dict:
    """Per region of the truth: (% of samples, mean mm, p95 mm) of the same samples
    :func:`surface_distance` draws (same seed and count), after its ``alignment``."""
    import open3d as o3d

    rec, tru = open3d_mesh(vertices, faces), open3d_mesh(true_vertices, true_faces)
    o3d.utility.random.seed(seed)
    m = np.asarray(alignment)
    p = np.asarray(rec.sample_points_uniformly(SAMPLES).points) @ m[:3, :3].T + m[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(tru))
    ans = scene.compute_closest_points(o3d.core.Tensor(p.astype(np.float32)))
    d = np.linalg.norm(p - ans["points"].numpy(), axis=1) * 1000
    reg = regions[np.asarray(true_faces)[ans["primitive_ids"].numpy(), 0]]
    out = {}
    for r in sorted(set(reg)):
        k = reg == r
        out[r] = (100 * float(k.mean()), float(d[k].mean()), float(np.quantile(d[k], 0.95)))
    return out


def measure(session: Path, out: Path, regions: bool) -> dict:
    """Reconstruct ``session`` into ``out`` with the default settings and measure it."""
    import trimesh

    t0 = time.perf_counter()
    report = reconstruct(session, out / "mesh.ply", ReconstructSettings(progress=False), out / "report.json")
    wall = time.perf_counter() - t0
    subject, poses = ground_truth(Recording(session))
    m = trimesh.load(out / "mesh.ply", process=False)
    truth = subject.posed_vertices(poses["front"])
    d = surface_distance(m.vertices, m.faces, truth, subject.faces, align=True, samples=SAMPLES)
    res = {"mean": 1000 * d["mean"], "p95": 1000 * d["p95"], "median": 1000 * d["median"], "wall_s": wall,
           "vertices": report.vertex_count, "watertight": report.watertight,
           "carved": report.surface.get("carved_vertices"), "hull_points": report.surface.get("hull_points"),
           "euler": report.surface.get("euler")}
    if regions and subject.rigged:
        res["regions"] = region_errors(m.vertices, m.faces, truth, subject.faces, vertex_regions(subject),
                                       d["alignment"])
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--human", type=Path, help="the parametric human's session folder (reused or simulated)")
    ap.add_argument("--makehuman", type=Path, help="the MakeHuman session folder (reused or simulated)")
    ap.add_argument("--subjects", default="human,makehuman")
    ap.add_argument("--frames-per-pose", type=int, default=200)
    ap.add_argument("--out", type=Path, default=Path("bench-output/accuracy"))
    ap.add_argument("--regions", action="store_true", help="also print the error per body region")
    a = ap.parse_args(argv)
    for subject in [s.strip() for s in a.subjects.split(",") if s.strip()]:
        default = a.out / f"session-{subject}-{a.frames_per_pose}"
        session = getattr(a, subject.replace("-", "_"), None) or default
        sim = ensure_simulated_session(subject, Path(session), a.frames_per_pose)
        if sim is not None:
            print(f"{subject}: simulated {session} in {sim:.0f} s", flush=True)
        r = measure(Path(session), a.out / f"recon-{subject}", a.regions)
        ok = r["mean"] <= GOAL_MEAN_MM and r["p95"] <= GOAL_P95_MM
        print(f"{subject:10s} mean {r['mean']:.2f} mm  p95 {r['p95']:.2f} mm  median {r['median']:.2f} mm  "
              f"({r['vertices']} vertices, watertight {r['watertight']}, Euler characteristic {r['euler']}, "
              f"{r['carved']} carved, "
              f"{r['hull_points']} hull points; reconstruction {r['wall_s']:.1f} s)  "
              f"goal {GOAL_MEAN_MM:g}/{GOAL_P95_MM:g} mm: {'met' if ok else 'NOT met'}", flush=True)
        for region, (share, mean, p95) in r.get("regions", {}).items():
            print(f"    {region:11s} {share:5.1f} % of the surface  mean {mean:6.2f} mm  p95 {p95:6.2f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
