"""The whole system, from simulated capture to a running crowd (``make demo``).

Three virtual people of the cast (``capture.people``: a woman, a heavy-set man, a
child; different builds, skin and clothes) are captured on three dates a month apart by
the simulated Kinect v1, each session built into one library (reconstruct, rig,
retarget, preview), each person's timeline written (table, plot, HTML page) with a
picture of where the body changed since the visit before, and then a crowd of everyone
captured walks, runs and jumps, looking at a moving target: recorded headless to an MP4,
and shown in a window as well when a display exists; then, shorter, the same crowd
crossing a plaza of walls and columns (``examples/plaza.json``) by its gaps, and a square
where two service carts and a robot drive through the crowd (``examples/carts.json``), and
across a street where a tram stops and people wait for it to pass (``examples/tram.json``).

Every step is an ``avatar`` command, printed before it runs, so this is also a worked
example of the command line. Needs no sensor and no ../shared data.

    python examples/product_demo.py [--out demo-output] [--frames-per-pose 16] [--count 240]
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import sys
import time
from pathlib import Path

from avatar_cli.main import main as avatar
from capture.people import CAST

MARKER = ".rapid-avatar-demo"
PEOPLE = ("ada", "ben", "cleo")
DATES = ("2026-10-14T10:00:00Z", "2026-11-14T10:00:00Z", "2026-12-14T10:00:00Z")


def fresh_folder(out: Path) -> None:
    if out.exists():
        if not (out / MARKER).exists():
            sys.exit(f"product_demo: {out} exists and was not made by this demo; choose another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True)
    (out / MARKER).write_text("made by examples/product_demo.py\n")


def run(*argv) -> None:
    """Print and run one ``avatar`` command; stop the demo if it fails."""
    args = [str(a) for a in argv]
    print(f"\n$ avatar {shlex.join(args)}", flush=True)
    rc = avatar(args)
    if rc != 0:
        sys.exit(f"product_demo: 'avatar {shlex.join(args)}' exited with {rc}")


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="demo-output", type=Path)
    ap.add_argument("--frames-per-pose", type=int, default=16,
                    help="frames per key pose (the protocol has 200; 16 keeps the demo quick)")
    ap.add_argument("--count", type=int, default=240, help="characters in the crowd")
    ap.add_argument("--crowd-frames", type=int, default=180, help="frames of the crowd recording (30 fps)")
    ap.add_argument("--visits", type=int, default=3, choices=(2, 3))
    ap.add_argument("--no-window", action="store_true", help="do not open the live window")
    args = ap.parse_args()
    out = args.out.resolve()
    fresh_folder(out)
    library = out / "library"
    t0 = time.perf_counter()

    print("== capture and build: each person on each date "
          f"({len(PEOPLE)} people x {args.visits} visits, simulated Kinect v1 at 320x240, "
          f"{args.frames_per_pose} frames per key pose)")
    for person in PEOPLE:
        for visit in range(args.visits):
            session = out / "sessions" / f"{person}@{visit}"
            run("capture", "--simulate", f"{person}@{visit}", "--session", session, "--reduced",
                "--frames-per-pose", args.frames_per_pose, "--seed", visit, "--date", DATES[visit],
                "--build", "--subject", person, "--fast", "--library", library)
    t_build = time.perf_counter() - t0

    print("\n== the library and each person's timeline")
    run("library", "list", "--library", library)
    for person in PEOPLE:
        # cleo is a growing child: her earlier body is given the later bone lengths first,
        # so that her growth reads as bone lengths and the picture as girth
        growing = ("--proportions",) if CAST[person].growth else ()
        run("library", "timeline", person, "--library", library, "--plot", out / f"timeline-{person}.png",
            "--html", out / f"timeline-{person}.html", "--changes", *growing)
        run("library", "compare", person, "--library", library, "--png", out / f"change-{person}.png",
            *growing)

    print("\n== the crowd: everyone captured, every date, walking, running, jumping, looking at "
          "the moving target")
    t1 = time.perf_counter()
    run("crowd", "--library", library, "--count", args.count, "--captures", "all",
        "--record", out / "crowd.mp4", "--frames", args.crowd_frames, "--size", "960x540")
    run("crowd", "--library", library, "--count", min(args.count, 150), "--captures", "all",
        "--scene", Path(__file__).with_name("plaza.json"), "--record", out / "crowd-plaza.mp4",
        "--frames", 120, "--size", "960x540")
    run("crowd", "--library", library, "--count", min(args.count, 120), "--captures", "all",
        "--scene", Path(__file__).with_name("carts.json"), "--record", out / "crowd-carts.mp4",
        "--frames", 90, "--size", "960x540")
    run("crowd", "--library", library, "--count", min(args.count, 120), "--captures", "all",
        "--scene", Path(__file__).with_name("tram.json"), "--record", out / "crowd-tram.mp4",
        "--frames", 120, "--size", "960x540")
    t_crowd = time.perf_counter() - t1
    if has_display() and not args.no_window:
        run("crowd", "--library", library, "--count", args.count, "--captures", "all", "--window",
            "--frames", 900)

    print(f"\n== done in {time.perf_counter() - t0:.0f} s (captures and builds {t_build:.0f} s, "
          f"crowd recording {t_crowd:.0f} s)")
    print(f"library:    {library}")
    print(f"sessions:   {out / 'sessions'}")
    for person in PEOPLE:
        print(f"timeline:   {out / f'timeline-{person}.html'} (plot {out / f'timeline-{person}.png'}, "
              f"change {out / f'change-{person}.png'})")
    print(f"crowd:      {out / 'crowd.mp4'}, among obstacles {out / 'crowd-plaza.mp4'}, among carts "
          f"{out / 'crowd-carts.mp4'}, across a tram line {out / 'crowd-tram.mp4'}")
    if not has_display():
        print("window:     no display here; run 'avatar crowd --library "
              f"{library} --window' on a machine with one")
    return 0


if __name__ == "__main__":
    sys.exit(main())
