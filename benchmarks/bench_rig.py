"""Auto-rigging timings and memory (printed, never asserted).

    python benchmarks/bench_rig.py [--vertices 120000,334000] [--repeats 1]

Rigs the MakeHuman body (13,380 vertices) and subdivided copies of it (about 120K and
334K vertices, ``trimesh.remesh.subdivide_to_size``), with both weight methods, each case in
a fresh subprocess so that its peak resident memory (``ru_maxrss``) is its own. Per
stage: wall time (orient, voxelize, skeleton, weights, assemble), the peak memory above the
process's baseline after imports and mesh loading, and the joint error against the
MakeHuman joint cubes. Goals: <= 1 s at 13K, <= 10 s and <= 1 GB at 334K, on 2 cores.
Pinocchio's figures on this kind of machine (the issue: 1.9 s at 13K, 22.6 s at 120K,
106 s and 1.65 GB at 334K) are printed beside them.

Then the joint accuracy of the skeleton fit (mean / max distance to the true joints,
cm, and the fit's wall time) on every MakeHuman body of ``bodies.json``, the body with
its helper groups, and the project's parametric humans (``capture.subjects``) of
several heights, shoulder widths and girths; on those the head joint is reported apart
(their head joint is placed by a proportion of the height at the skull base, where
MakeHuman's is, not measured on a mesh).

Needs ``../shared/data/makehuman`` (skips with a message when it is absent).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PINOCCHIO = {"13k": "1.9 s, 53 MB", "120k": "22.6 s",
             "334k": "106 s, 1.65 GB (95 s in the weight solve's ordering)", "joint error": "3.2 cm mean"}


def _subdivided(vertices, faces, target: int):
    import trimesh

    # Edge length for about ``target`` vertices: vertex count ~ 1 / edge^2.
    edge = 0.004 * (343968 / target) ** 0.5
    return trimesh.remesh.subdivide_to_size(vertices, faces, max_edge=edge, max_iter=20)


def run_case(target: int, method: str) -> dict:
    """One case, in this process (the child): rig and report."""
    import numpy as np

    from capture.rigging import RigSettings, WeightSettings, rig_mesh
    from capture.rigging import makehuman_truth as mt

    body = mt.truth_body()
    v, f = body.vertices, body.faces
    if target:
        v, f = _subdivided(v, f, target)
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    settings = RigSettings(weights=WeightSettings(method=method))
    t = time.perf_counter()
    avatar, report = rig_mesh(v, f, settings=settings)
    wall = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    pos = dict(zip(avatar.skeleton.names, avatar.skeleton.rest_positions))
    err = np.array([np.linalg.norm(pos[k] - p) for k, p in body.joints.items()])
    return {"vertices": int(len(v)), "method": method, "wall_s": wall, "timings": report.timings,
            "peak_rss_mb": peak, "baseline_rss_mb": base_rss, "voxel_mm": report.voxel_size * 1000,
            "voxels": report.voxel_count, "mean_err_cm": float(err.mean() * 100),
            "max_err_cm": float(err.max() * 100), "confidence": report.confidence}


def traced_stages(target: int, method: str) -> dict:
    """Per-stage peak traced (numpy/Python) allocation, in a second child."""
    from capture.rigging import RigSettings, WeightSettings, rig_mesh
    from capture.rigging import makehuman_truth as mt

    body = mt.truth_body()
    v, f = body.vertices, body.faces
    if target:
        v, f = _subdivided(v, f, target)
    _, report = rig_mesh(v, f, settings=RigSettings(weights=WeightSettings(method=method),
                                                    trace_memory=True))
    return report.stage_peak_mb


#: Parametric humans for the accuracy table (``capture.subjects.HumanShape`` fields).
PARAMETRIC = {
    "default": {}, "short 1.55 m": {"height": 1.55}, "tall 1.92 m": {"height": 1.92, "chest_girth": 1.06},
    "broad shoulders": {"shoulder_width": 0.42}, "narrow shoulders": {"height": 1.68, "shoulder_width": 0.32},
    "slim": {"height": 1.70, "chest_girth": 0.88, "waist_girth": 0.72, "hip_girth": 0.90, "thigh_girth": 0.50,
             "upper_arm_girth": 0.26},
    "heavy": {"height": 1.80, "chest_girth": 1.10, "waist_girth": 1.00, "hip_girth": 1.06,
              "upper_arm_girth": 0.35},
    "arms 45 degrees": {"arm_angle": 0.7853981633974483},
}


def accuracy() -> list[tuple]:
    """(body, vertices, mean cm, max cm, worst joint, head cm or None, fit s) per body."""
    import numpy as np

    from capture.rigging import fit_skeleton, voxelize
    from capture.rigging import makehuman_truth as mt
    from capture.subjects import HumanShape, MeshingSettings, parametric_human

    def row(name, v, f, truth, head_apart):
        grid = voxelize(v, f)
        t = time.perf_counter()
        fit = fit_skeleton(grid)
        dt = time.perf_counter() - t
        pos = dict(zip(fit.names, fit.positions))
        err = {j: float(np.linalg.norm(pos[j] - truth[j])) * 100 for j in mt.TRUTH_CUBES}
        head = err.pop("head") if head_apart else None
        worst = max(err, key=err.get)
        return name, len(v), float(np.mean(list(err.values()))), err[worst], worst, head, dt

    rows = []
    for name in [None, *mt.body_recipes()]:
        body = mt.truth_body(name)
        rows.append(row(f"MakeHuman {body.name}", body.vertices, body.faces, body.joints, False))
    body = mt.truth_body(groups=("body",) + mt.EXTRA_GROUPS)
    rows.append(row("MakeHuman + helper groups", body.vertices, body.faces, body.joints, False))
    for name, fields in PARAMETRIC.items():
        s = parametric_human(HumanShape(**fields), MeshingSettings(voxel=0.012))
        rows.append(row(f"parametric {name}", s.vertices, s.faces,
                        dict(zip(s.skeleton.names, s.skeleton.rest_positions)), True))
    return rows


def child(args) -> None:
    out = run_case(args.size, args.method) if args.what == "run" else traced_stages(args.size, args.method)
    print(json.dumps(out))


def spawn(what: str, target: int, method: str) -> dict:
    cmd = [sys.executable, __file__, "--child", what, "--size", str(target), "--method", method]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT,
                          env={**os.environ, "PYTHONWARNINGS": "ignore"})
    if proc.returncode != 0:
        raise RuntimeError(f"case {target or 'native'}/{method} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vertices", default="120000,334000",
                    help="sizes of the subdivided bodies, comma-separated")
    ap.add_argument("--repeats", type=int, default=1, help="runs per case (best wall time kept)")
    ap.add_argument("--child", choices=["run", "trace"], help=argparse.SUPPRESS)
    ap.add_argument("--size", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--method", default="heat", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        args.what = args.child
        child(args)
        return
    from capture.rigging import makehuman_truth as mt

    try:
        mt.load_base()
    except mt.MakeHumanDataError as exc:
        print(f"skipped: {exc}")
        return
    print(f"bench_rig: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}")
    rows = []
    sizes = [0] + [int(n) for n in str(args.vertices).split(",") if n.strip()]
    for target in sizes:
        for method in ("heat", "geodesic"):
            runs = [spawn("run", target, method) for _ in range(max(1, args.repeats))]
            best = min(runs, key=lambda r: r["wall_s"])
            best["stage_peak_mb"] = spawn("trace", target, method)
            rows.append(best)
    print()
    head = (f"{'vertices':>9} {'weights':>8} {'total s':>8} {'orient s':>8} {'voxel s':>8} {'skel s':>7} "
            f"{'wts s':>7} "
            f"{'peak MB':>8} {'+base MB':>8} {'voxel':>7} {'err mean/max cm':>16}")
    print(head)
    print("-" * len(head))
    for r in rows:
        t = r["timings"]
        print(f"{r['vertices']:>9,} {r['method']:>8} {t['total']:>8.2f} {t.get('orient', 0.0):>8.2f} "
              f"{t['voxelize']:>8.2f} "
              f"{t['skeleton']:>7.2f} {t['weights']:>7.2f} {r['peak_rss_mb']:>8.0f} "
              f"{r['peak_rss_mb'] - r['baseline_rss_mb']:>8.0f} {r['voxel_mm']:>5.1f}mm "
              f"{r['mean_err_cm']:>7.2f} / {r['max_err_cm']:.2f}")
    print()
    print("traced peak allocation per stage (numpy/Python, MiB; SuperLU's own buffers are not traced):")
    for r in rows:
        print(f"  {r['vertices']:>9,} {r['method']:>8}: "
              + ", ".join(f"{k} {v:.0f}" for k, v in r["stage_peak_mb"].items()))
    print()
    print("goals: <= 1 s at 13K; <= 10 s and <= 1 GB at 334K (2 cores)")
    print(f"Pinocchio here: 13K {PINOCCHIO['13k']}; 120K {PINOCCHIO['120k']}; 334K {PINOCCHIO['334k']}; "
          f"joints {PINOCCHIO['joint error']} from the MakeHuman truth")
    print()
    print("joint accuracy of the skeleton fit (cm; bound: mean <= 1.5, max <= 4; parametric humans: "
          "head apart, see the docstring):")
    head = f"{'body':>34} {'vertices':>9} {'mean':>6} {'max':>6} {'worst':>14} {'head':>6} {'fit s':>6}"
    print(head)
    print("-" * len(head))
    for name, nv, mean, worst_cm, worst, head_cm, dt in accuracy():
        hd = "" if head_cm is None else f"{head_cm:.2f}"
        print(f"{name:>34} {nv:>9,} {mean:>6.2f} {worst_cm:>6.2f} {worst:>14} {hd:>6} {dt:>6.2f}")


if __name__ == "__main__":
    main()
