"""Library and glTF I/O timings (printed, never asserted).

    python benchmarks/bench_library.py [--out DIR] [--captures 1000] [--subjects 50]

1. A 300K-vertex avatar (``tube_avatar(rings=600, segments=500)``): ``gltf.write`` and
   ``gltf.read`` alone, then ``Library.add_capture`` (measurements, GLB encoding, sha256,
   fsyncs, rename) and ``Library.load`` (size + sha256 check, parse). Goals: write <= 1 s,
   read <= 0.5 s.
2. A library of ``--captures`` small captures over ``--subjects`` subjects: listing it
   (``subjects()`` + ``captures()`` of every subject) and every subject's ``timeline``.
   Goal: <= 1 s each.

Each figure is the best of 3 runs (time.perf_counter). The libraries are built in
``--out`` (kept) or in a temporary folder (removed).
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from avatars import gltf  # noqa: E402
from avatars.library import Library  # noqa: E402
from avatars.measurements import measure  # noqa: E402
from avatars.synthetic import tube_avatar  # noqa: E402

REPEATS = 3
T0 = datetime(2026, 1, 1, 8, 0, 0, tzinfo=UTC)


def best_of(fn, repeats: int = REPEATS) -> float:
    """Smallest wall time of ``repeats`` calls of ``fn()``, in seconds."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def bench_large(root: Path, rows: list) -> None:
    """Rows for the 300K-vertex avatar: gltf alone, then through the library."""
    avatar = tube_avatar(rings=600, segments=500)
    v = f"{avatar.mesh.vertex_count:,} vertices"
    rows.append((f"measure  ({v})", best_of(lambda: measure(avatar)), None))
    path = root / "big.glb"
    rows.append((f"gltf.write  ({v})", best_of(lambda: gltf.write(path, avatar)), 1.0))
    size = path.stat().st_size
    rows.append((f"gltf.read  ({size / 2**20:.1f} MiB)", best_of(lambda: gltf.read(path)), 0.5))

    lib = Library.open(root / "big-library", create=True)
    lib.add_subject("big")
    counter = iter(range(REPEATS))
    captures = []

    def add():
        when = T0 + timedelta(days=next(counter))
        captures.append(lib.add_capture("big", avatar, when))

    rows.append(("Library.add_capture  (300K)", best_of(add), 1.0))
    rows.append(("Library.load  (300K)", best_of(lambda: lib.load(captures[-1])), 0.5))


def build_many(root: Path, n_captures: int, n_subjects: int) -> tuple[Library, float]:
    """A library of ``n_captures`` small captures spread over ``n_subjects`` subjects;
    returns it and the build time in seconds."""
    lib = Library.open(root, create=True)
    small = tube_avatar(rings=4, segments=8)
    start = time.perf_counter()
    subjects = [lib.add_subject(f"subject-{i:03d}").id for i in range(n_subjects)]
    for k in range(n_captures):
        lib.add_capture(subjects[k % n_subjects], small, T0 + timedelta(hours=k))
    return lib, time.perf_counter() - start


def bench_listing(root: Path, n_captures: int, n_subjects: int, rows: list) -> None:
    if (root / "library.json").exists():
        shutil.rmtree(root)
    lib, build_s = build_many(root, n_captures, n_subjects)
    per = build_s / n_captures * 1e3
    rows.append((f"build: {n_captures} small add_capture ({per:.1f} ms each)", build_s, None))

    def listing():
        found = sum(len(lib.captures(s.id)) for s in lib.subjects())
        assert found == n_captures, found

    def timelines():
        rows_ = sum(len(lib.timeline(s.id)) for s in lib.subjects())
        assert rows_ == n_captures, rows_

    rows.append((f"subjects() + captures()  ({n_captures} captures)", best_of(listing), 1.0))
    rows.append((f"timeline() of every subject  ({n_captures})", best_of(timelines), 1.0))


def print_table(rows: list) -> None:
    print(f"machine: {platform.platform()}, {platform.machine()}, {os.cpu_count()} CPUs, "
          f"Python {platform.python_version()}")
    print(f"{'operation':<58} {'best of 3':>10} {'goal':>8}")
    for name, seconds, goal in rows:
        mark = "" if goal is None else (" ok" if seconds <= goal else " SLOW")
        goal_s = "" if goal is None else f"<= {goal:g} s"
        print(f"{name:<58} {seconds:>8.3f} s {goal_s:>8}{mark}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="build the libraries here and keep them")
    parser.add_argument("--captures", type=int, default=1000)
    parser.add_argument("--subjects", type=int, default=50)
    args = parser.parse_args(argv)
    rows: list = []
    with tempfile.TemporaryDirectory(prefix="bench-library-") as tmp:
        out = args.out or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        bench_large(out, rows)
        bench_listing(out / "many-library", args.captures, args.subjects, rows)
    print_table(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
