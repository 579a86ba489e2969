"""The crowd scene on a GPU through EGL: frames per second for large crowds.

    python benchmarks/gpu_crowd.py [--counts 1000,10000,50000,100000] [--size 1920x1080]
                                   [--frames 60] [--near 200] [--skinning linear,dual_quaternion]
                                   [--allow-cpu] [--json OUT.json]

The same scene as ``avatar crowd`` (runtime.scene.CrowdScene: steering, locomotion, the
``--near`` nearest characters CPU-animated with foot-plant IK and gaze, everyone else
baked animation, levels of detail, one instanced draw per kind, level and animation
kind), CesiumMan characters (the built-in mannequin when ../shared/data is absent),
headless through EGL. For each count it prints:

- render fps: draw + glFinish of a frame with the CPU update done beforehand (what the
  GPU path sustains; the CPU update can run on another core alongside);
- full fps: CPU update + draw + glFinish, one after the other on one thread;
- the CPU update alone, the draw calls, vertices drawn and instances per level;

once per skinning method (``RenderSettings.skinning``: linear blending and dual
quaternions, in the same run on the same GPU).

It prints the GL renderer first and stops with an error when that is Mesa's software
renderer (llvmpipe, softpipe, swrast) unless ``--allow-cpu`` is given (a smoke test:
``--allow-cpu --counts 100,1000 --size 640x480``). Goal (issue 4): >= 50,000 characters
at >= 60 fps.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from runtime import GLContext, Renderer, RenderError, RenderSettings  # noqa: E402
from runtime.population import Population, load_gltf_kind, make_kind, mannequin_avatar  # noqa: E402
from runtime.scene import CrowdScene, SceneSettings  # noqa: E402

CESIUM = Path(__file__).resolve().parents[2] / "shared" / "data" / "gltf" / "CesiumMan.glb"
SOFTWARE = ("llvmpipe", "softpipe", "swrast", "software")


def _run(r, gl, kind, n: int, near: int, frames: int, size) -> dict:
    """Frames of an ``n``-character crowd on renderer ``r``: prints a row, returns it."""
    pop = Population([kind], np.zeros(n, np.int64), np.ones(n), None)
    scene = CrowdScene(pop, SceneSettings(near_count=near), seed=7)
    scene.attach(r)
    rend, full, upd = [], [], []
    warm = 3
    for f in range(frames + warm):
        cam = scene.default_camera(size)
        t0 = time.perf_counter()
        scene.update(1 / 60, eye=cam.eye)
        t1 = time.perf_counter()
        scene.render(r, cam, text=f"{n} characters")
        gl.finish()
        t2 = time.perf_counter()
        if f >= warm:
            upd.append(1000 * (t1 - t0))
            rend.append(1000 * (t2 - t1))
            full.append(1000 * (t2 - t0))
    st = r.stats
    rm, fm, um = statistics.median(rend), statistics.median(full), statistics.median(upd)
    print(f"{n:>8} {1000 / rm:>11.1f} {rm:>10.2f} {1000 / fm:>9.1f} {um:>10.2f} {st.draw_calls:>6} "
          f"{st.vertices:>13,}  {dict(sorted(st.per_level.items()))} culled {st.culled}", flush=True)
    return {"render_fps": 1000 / rm, "render_ms": rm, "full_fps": 1000 / fm, "update_ms": um,
            "draw_calls": st.draw_calls, "vertices": st.vertices}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--counts", default="1000,10000,50000,100000")
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--near", type=int, default=200)
    ap.add_argument("--allow-cpu", action="store_true", help="run on a software renderer too (smoke test)")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    ap.add_argument("--skinning", default="linear,dual_quaternion",
                    help="skinning methods to measure, comma-separated (RenderSettings.skinning)")
    a = ap.parse_args(argv)
    methods = [m.strip() for m in a.skinning.split(",") if m.strip()]
    size = tuple(int(x) for x in a.size.lower().split("x"))
    counts = [int(x) for x in a.counts.split(",")]
    try:
        gl = GLContext(*size)
    except RenderError as exc:
        print(f"gpu_crowd: {exc}", file=sys.stderr)
        return 2
    results = {"counts": {}, "size": list(size)}
    with gl:
        name = gl.renderer_name
        info = gl.ctx.info
        print(f"GL renderer: {name}  ({info['GL_VERSION']}, vendor {info['GL_VENDOR']})", flush=True)
        results["renderer"] = name
        if any(s in name.lower() for s in SOFTWARE) and not a.allow_cpu:
            print(f"gpu_crowd: the GL renderer is {name!r}, a software renderer, not a GPU: run on a "
                  f"machine with an NVIDIA GPU and its EGL driver (or pass --allow-cpu for a smoke test)",
                  file=sys.stderr)
            return 2
        if CESIUM.is_file():
            kind, label = load_gltf_kind(CESIUM), "CesiumMan"
        else:
            kind, label = make_kind(mannequin_avatar(), "mannequin"), "mannequin"
        results["character"] = label
        print(f"character: {label}, {kind.avatar.mesh.vertex_count:,} vertices; frame {size[0]}x{size[1]}; "
              f"{a.near} near characters with IK and gaze")
        for method in methods:
            with Renderer(gl, RenderSettings(skinning=method)) as r:
                print(f"\n{method} skinning")
                print(f"{'N':>8} {'render fps':>11} {'render ms':>10} {'full fps':>9} {'update ms':>10} "
                      f"{'draws':>6} {'vertices':>13}  instances per level")
                for n in counts:
                    row = _run(r, gl, kind, n, a.near, a.frames, size)
                    results.setdefault("by_skinning", {}).setdefault(method, {})[n] = row
                    if method == methods[0]:
                        results["counts"][n] = row
    ok = [n for n, v in results["counts"].items() if v["render_fps"] >= 60]
    print(f"({methods[0]} skinning)")
    print(f"most characters at >= 60 fps (render): {max(ok) if ok else 'none of ' + a.counts}")
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
