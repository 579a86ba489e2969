"""The glTF / library round trip, end to end, printing what it does.

Imports the Khronos sample characters (from ../shared/data when present) and a
synthetic subject captured on two dates into a fresh library, lists it, loads every
capture back, re-exports each as GLB, runs the Khronos validator on the exports and
prints the synthetic subject's timeline.

    python examples/roundtrip_demo.py --out demo-output
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from avatars import gltf, validation
from avatars.importing import import_gltf
from avatars.inspect import describe
from avatars.library import Library
from avatars.synthetic import tube_avatar

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT.parent / "shared" / "data" / "gltf"
MARKER = ".rapid-avatar-demo"


def fresh_folder(out: Path) -> None:
    if out.exists():
        if not (out / MARKER).exists():
            sys.exit(f"roundtrip_demo: {out} exists and was not made by this demo; "
                     f"choose another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True)
    (out / MARKER).write_text("made by examples/roundtrip_demo.py\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="demo-output", type=Path)
    out = ap.parse_args().out.resolve()
    fresh_folder(out)
    t0 = time.perf_counter()
    lib = Library.open(out / "library", create=True)
    print(f"library: {lib.root}")

    if SAMPLES.is_dir():
        for i, name in enumerate(("RiggedSimple", "RiggedFigure", "CesiumMan")):
            src = SAMPLES / f"{name}.glb"
            info = describe(src)
            capture, notes = import_gltf(lib, src, name.lower(), f"2026-12-0{i + 1}T09:00:00Z",
                                         display_name=name)
            print(f"imported {src.name}: {info['vertices']} vertices, {len(info['joints'])} "
                  f"joints, {len(info['animations'])} animation(s) -> "
                  f"{capture.subject_id}/{capture.id}")
            for n in notes:
                print(f"    note: {n}")
    else:
        print(f"(Khronos samples not found at {SAMPLES}; using synthetic subjects only)")

    lib.add_subject("tube", display_name="Synthetic tube person")
    for day, height in (("2026-12-10T10:15:00Z", 1.70), ("2026-12-11T10:20:00Z", 1.72)):
        c = lib.add_capture("tube", tube_avatar(height=height, radius=0.14 + (height - 1.7)),
                            day, meta={"sensor": "synthetic"})
        print(f"captured synthetic subject 'tube' at {height:.2f} m -> tube/{c.id}")

    print("\nlibrary contents:")
    exports = []
    (out / "exports").mkdir()
    for s in lib.subjects():
        for c in lib.captures(s.id):
            avatar = lib.load(c)
            path = gltf.write(out / "exports" / f"{s.id}-{c.id}.glb", avatar)
            back, _ = gltf.read(path)
            same = back.mesh.vertex_count == avatar.mesh.vertex_count and \
                back.skeleton.topology_difference(avatar.skeleton) is None
            exports.append(path)
            print(f"  {s.id}/{c.id}: {avatar.mesh.vertex_count} vertices, "
                  f"{avatar.skeleton.joint_count} joints, height "
                  f"{c.measurements['height_m']:.3f} m; re-exported to {path.name} "
                  f"({'reads back identical' if same else 'MISMATCH'})")

    if validation.available():
        reports = validation.validate(*exports)
        bad = [r for r in reports if not r.ok]
        print(f"\nKhronos glTF validator: {len(reports) - len(bad)} of {len(reports)} exports "
              f"with 0 errors and 0 warnings")
        for r in bad:
            print(r.summary())
    else:
        print("\n(Khronos validator not installed: run make test once to install it)")

    print("\ntimeline of 'tube':")
    for row in lib.timeline("tube"):
        print(f"  {row['capture']}: height {row['height_m']:.3f} m, "
              f"volume {row['volume_m3'] * 1000:.1f} L, area {row['surface_area_m2']:.3f} m2")
    print(f"\ndone in {time.perf_counter() - t0:.1f} s; everything is under {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
