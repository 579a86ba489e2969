"""One subject from four key poses x 200 frames to a rigged, animated avatar in the
library, stage by stage (printed, never asserted).

    python benchmarks/bench_build.py [--session DIR] [--subject ada] [--frames-per-pose 200]
                                     [--reduced] [--library DIR] [--threaded]

Simulating the session is the capture itself (40 s of a person turning in front of the
sensor), not the build: it is done once into ``--session`` (default
``bench-output/build-<subject>-<frames>``, reused when complete; about 3.5 minutes for
4 x 200 frames at 640x480 here) and timed separately. The build is what ``avatar build``
runs: reconstruct (fusion, ground, registration, surface), rig, retarget the default
motion set, render the preview, add to the library. Goal: <= 60 s on 2 cores (the seed
method needed about 4 minutes for the reconstruction plus 90 s for rigging).

``--threaded`` also builds with Open3D's multi-threaded Poisson (``deterministic=False``)
in the same run, the baseline for what the deterministic default costs.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import machine  # noqa: E402  (benchmarks/machine.py, beside this script)

from capture.build import BuildSettings, build  # noqa: E402
from capture.reconstruct import ReconstructSettings  # noqa: E402
from capture.session import ensure_simulated_session  # noqa: E402

GOAL_S = 60.0


def run(session: Path, library: Path, settings: BuildSettings, label: str) -> dict:
    from runtime.preview import render_preview

    shutil.rmtree(library, ignore_errors=True)
    t0 = time.perf_counter()
    result = build(session, "bench", library, settings=settings, preview=render_preview,
                   progress=lambda stage, msg: None)
    wall = time.perf_counter() - t0
    rec = result.quality.get("reconstruction", {})
    print(f"\n{label}: {wall:.1f} s wall (goal <= {GOAL_S:.0f} s)")
    for stage, seconds in result.stages.items():
        print(f"  {stage:<12} {seconds:7.2f} s")
    for stage, seconds in rec.get("stages_s", {}).items():
        print(f"    reconstruct.{stage:<13} {seconds:7.2f} s")
    for stage, seconds in result.quality["rig"]["stages_s"].items():
        print(f"    rig.{stage:<22} {seconds:7.2f} s")
    m = result.measurements
    print(f"  mesh {m['vertex_count']} vertices, watertight {m['watertight']}, height {m['height_m']:.4f} m, "
          f"rig confidence {result.quality['rig']['confidence']:.2f}, "
          f"rigid residual {1000 * (rec.get('rigid_residual_m') or float('nan')):.2f} mm")
    return {"wall_s": wall, "stages": result.stages, "height": m["height_m"], "measurements": m}


#: The tape-measure figures compared with the simulated body's.
TAPE = ("height_m", "arm_span_m", "inseam_m", "chest_girth_m", "waist_girth_m", "hip_girth_m")


def tape_accuracy(subject: str, measured: dict) -> None:
    """The built capture's measurements against the same measurements of the simulated
    body (its mesh rigged by the same rigger), in mm."""
    import warnings

    from avatars.measurements import measure
    from capture.rigging import rig_mesh
    from capture.subjects import subject_from_name

    try:
        body = subject_from_name(subject)
    except ValueError:
        print(f"\n(no simulated body for {subject!r}: no tape-measure comparison)")
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        truth = measure(rig_mesh(body.vertices, body.faces)[0])
    print("\ntape measure, built capture vs the simulated body (same rigger, same measurement):")
    for k in TAPE:
        a, t = measured.get(k), truth.get(k)
        if a is None or t is None:
            print(f"  {k:<15} measured {a}, body {t}")
            continue
        print(f"  {k:<15} {a:.4f} m vs {t:.4f} m: {1000 * (a - t):+6.1f} mm")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--session", type=Path)
    ap.add_argument("--subject", default="ada", help="a built-in subject or person of the cast")
    ap.add_argument("--frames-per-pose", type=int, default=200)
    ap.add_argument("--reduced", action="store_true", help="320x240 and the fast reconstruction")
    ap.add_argument("--library", type=Path, default=Path("bench-output/build-library"))
    ap.add_argument("--threaded", action="store_true", help="also build with multi-threaded Poisson")
    args = ap.parse_args(argv)
    session = args.session or Path(f"bench-output/build-{args.subject}-{args.frames_per_pose}"
                                    f"{'-reduced' if args.reduced else ''}")
    print(f"machine: {machine.describe()}")
    sim = ensure_simulated_session(args.subject, session, args.frames_per_pose, reduced=args.reduced)
    print(f"session {session} ({args.subject}, 4 x {args.frames_per_pose} frames"
          f"{', 320x240' if args.reduced else ', 640x480'}): "
          f"{'reused' if sim is None else f'simulated in {sim:.1f} s (capture, not timed below)'}")
    base = BuildSettings(reconstruct=ReconstructSettings.fast() if args.reduced else ReconstructSettings(),
                         progress=False)
    base = replace(base, reconstruct=replace(base.reconstruct, progress=False))
    det = run(session, args.library, base, "build (deterministic: single-thread Poisson)")
    tape_accuracy(args.subject, det["measurements"])
    if args.threaded:
        thr = run(session, args.library, replace(base, deterministic=False),
                  "build (multi-threaded Poisson, baseline)")
        print(f"\ndeterministic build costs {det['wall_s'] - thr['wall_s']:+.1f} s; heights differ by "
              f"{1000 * abs(det['height'] - thr['height']):.3f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
