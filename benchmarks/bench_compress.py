"""Compressed glTF: sizes and timings (printed, never asserted).

    python benchmarks/bench_compress.py [--voxel 0.006]

A scanned person's content: the parametric human meshed at ``--voxel`` (0.006 m:
about 222K vertices, a full capture's size), rigged, with its vertex colours. Written
plain and meshopt-compressed by ``gltf.write`` (ours: lossless), then read back; and,
when ``tools/gltf-transform`` is installed (``make test`` installs it), the plain file
compressed by glTF-Transform with Draco (quantised: 14-bit positions, 10-bit normals,
12-bit texture coordinates and weights) and by gltfpack ``-cc`` (quantised, filtered
meshopt), each read by ``gltf.read``. Each time is the best of 3 runs.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avatars import Avatar, gltf  # noqa: E402
from capture.rigging import rig_mesh  # noqa: E402
from capture.subjects import HumanShape, MeshingSettings, parametric_human  # noqa: E402

TOOL = ROOT / "tools" / "gltf-transform"


def best_of(fn, repeats: int = 3):
    """(smallest wall time in seconds, last result) of ``repeats`` calls of ``fn()``."""
    best, out = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def read_quietly(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gltf.GltfWarning)
        return gltf.read(path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--voxel", type=float, default=0.006)
    args = ap.parse_args()
    from machine import describe

    print(describe())
    human = parametric_human(HumanShape(), MeshingSettings(voxel=args.voxel))
    avatar, _ = rig_mesh(human.vertices, human.faces)
    avatar = Avatar(replace(avatar.mesh, colors=human.colors), avatar.skeleton, avatar.meta)
    print(f"{avatar.mesh.vertex_count:,} vertices, {avatar.mesh.face_count:,} triangles, vertex colours")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        plain, packed = tmp / "plain.glb", tmp / "meshopt.glb"
        t_plain, _ = best_of(lambda: gltf.write(plain, avatar))
        t_packed, _ = best_of(lambda: gltf.write(packed, avatar, compress="meshopt"))
        rows.append(("plain (ours)", plain, t_plain))
        rows.append(("meshopt, lossless (ours)", packed, t_packed))
        node = shutil.which("node")
        if node and (TOOL / "node_modules" / "@gltf-transform" / "core").exists():
            draco, pack = tmp / "draco.glb", tmp / "gltfpack.glb"
            subprocess.run([node, str(TOOL / "compress.mjs"), str(plain), str(draco), "draco"], check=True)
            subprocess.run([node, str(TOOL / "node_modules" / "gltfpack" / "cli.js"), "-i", str(plain),
                            "-o", str(pack), "-cc"], check=True, capture_output=True)
            rows.append(("Draco, quantised (glTF-Transform)", draco, None))
            rows.append(("meshopt, quantised + filters (gltfpack -cc)", pack, None))
        else:
            print("(tools/gltf-transform is not installed: Draco and gltfpack rows left out)")
        size0 = plain.stat().st_size
        print(f"{'file':46s} {'MB':>7s} {'of plain':>9s} {'write s':>8s} {'read s':>7s}")
        for name, path, write_s in rows:
            read_s, _ = best_of(lambda p=path: read_quietly(p))
            size = path.stat().st_size
            w = f"{write_s:8.2f}" if write_s is not None else f"{'-':>8s}"
            print(f"{name:46s} {size / 1e6:7.2f} {size / size0:9.2f} {w} {read_s:7.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
