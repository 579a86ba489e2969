"""Crowd runtime timings (printed, never asserted).

    python benchmarks/bench_runtime.py [--counts 100,1000,10000] [--near 200] [--frames 40]
                                       [--render-counts 100,1000] [--size 640x480]
                                       [--sweep 100,250,500,1000,2000,4000,8000]

1. CPU update per frame (steering, locomotion, overlap projection, sample + blend, FK,
   bone matrices for the near characters, baked (clip, time) for the others) for each
   N, with foot-plant IK and gaze on the ``--near`` nearest and without (same near set,
   controllers off); the two modes take turns frame by frame, so load from other
   processes hits both alike. Stage medians are printed too.
2. Headless frame time at 640x480 (EGL; llvmpipe on a CPU-only machine) for N
   CesiumMan characters (3,273 vertices; the built-in mannequin of 3,124 when
   ../shared/data is absent): this runtime (levels of detail, the near set CPU-animated
   with IK and gaze, all others baked, one instanced draw per kind, level and animation
   kind) beside the naive baseline in the same run: one draw call per character, CPU
   skinning with numpy, vertices uploaded per character, no levels of detail.
3. A sweep of N for this runtime's full frame (update + draw + glFinish): the most
   characters within 16.7 ms (60 fps) and 33.3 ms (30 fps), best frames.
REFERENCES.md's peer here: Panda3D, CesiumMan, 100 actors, 68 ms/frame with hardware
skinning, 95 ms with CPU skinning (about 20 characters fit 60 fps).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import machine  # noqa: E402  (benchmarks/machine.py, beside this script)

from runtime import GLContext, Renderer, cpu_skin, instance_matrices  # noqa: E402
from runtime.population import Population, load_gltf_kind, make_kind, mannequin_avatar  # noqa: E402
from runtime.scene import CrowdScene, SceneSettings  # noqa: E402

CESIUM = Path(__file__).resolve().parents[2] / "shared" / "data" / "gltf" / "CesiumMan.glb"


def character():
    if CESIUM.is_file():
        return load_gltf_kind(CESIUM), "CesiumMan"
    return make_kind(mannequin_avatar(), "mannequin"), "mannequin (CesiumMan absent)"


def population(kind, n):
    return Population([kind], np.zeros(n, np.int64), np.ones(n), None)


def cpu_updates(kind, counts, near, frames):
    print("\n1. CPU update, ms per frame (median of interleaved frames; 60 fps time step)")
    print(f"{'N':>7} {'mode':<22} {'median':>8} {'best':>7}   stages (median ms)")
    out = {}
    for n in counts:
        on = SceneSettings(near_count=near)
        off = SceneSettings(near_count=near, ik=False, gaze=False)
        scenes = {"IK + gaze on nearest": CrowdScene(population(kind, n), on, seed=1),
                  "no IK / gaze": CrowdScene(population(kind, n), off, seed=1)}
        res = {m: [] for m in scenes}
        stages = {m: {} for m in scenes}
        f_n = frames if n <= 1000 else max(10, frames // 3)
        for f in range(f_n + 5):
            for m, sc in scenes.items():
                sc.update(1 / 60, eye=sc.default_camera().eye)
                if f >= 5:
                    res[m].append(sc.timings["total"])
                    for k, v in sc.timings.items():
                        stages[m].setdefault(k, []).append(v)
        for m in scenes:
            med = statistics.median(res[m])
            st = ", ".join(f"{k} {statistics.median(v):.2f}" for k, v in stages[m].items() if k != "total")
            label = f"{m} {min(near, n)}" if m.startswith("IK") else m
            print(f"{n:>7} {label:<22} {med:>8.2f} {min(res[m]):>7.2f}   {st}", flush=True)
            out[(n, m)] = med
    return out


def naive_frame(r, mesh, avatar, scene, cam):
    """One draw per character, CPU skinning with numpy (every character CPU-animated)."""
    loco = scene.loco
    n = scene.count
    kind = scene.population.kinds[0]
    clips = kind.clips
    w = loco.weights()
    rot, root = clips.sample(loco.phase, loco.idle_time, np.maximum(loco.jump_time, 0), w)
    g = scene.fks[0](rot, root)
    bones = np.matmul(g, avatar.mesh.inverse_bind)
    model = instance_matrices(scene.origin, loco.heading)
    ident = np.broadcast_to(np.eye(4, dtype=np.float32), (1, avatar.mesh.joint_count, 4, 4))
    lvl = np.zeros(1, np.int64)
    r.begin_frame(cam)
    for k in range(n):                        # the baseline: one character at a time
        p, nrm = cpu_skin(avatar.mesh, bones[k])
        mesh.set_vertices(0, p, nrm)
        r.draw(mesh, model[k:k + 1], bones=ident, levels=lvl)
    r.text(f"naive {n}")
    r.end_frame()


def frame_times(kind, counts, near, frames, size):
    print(f"\n2. headless frame time at {size[0]}x{size[1]} (update + draw + glFinish), ms")
    with GLContext(*size) as gl, Renderer(gl) as r:
        print(f"   GL renderer: {gl.renderer_name}")
        single = r.add_mesh(kind.avatar.mesh)
        print(f"{'N':>7} {'mode':<34} {'best':>8} {'median':>8} {'draws':>6} {'vertices':>11}")
        for n in counts:
            scene = CrowdScene(population(kind, n), SceneSettings(near_count=near), seed=2)
            scene.attach(r)
            t_ours, t_naive, st = [], [], None
            naive_frames = max(2, min(frames, 6 if n <= 100 else 3))
            for f in range(frames + 2):
                cam = scene.default_camera(size)
                t0 = time.perf_counter()
                scene.update(1 / 60, eye=cam.eye)
                scene.render(r, cam, text=f"{n} characters")
                gl.finish()
                t1 = time.perf_counter()
                if f >= 2:
                    t_ours.append(1000 * (t1 - t0))
                    st = r.stats
                if f < naive_frames + 1:
                    t0 = time.perf_counter()
                    naive_frame(r, single, kind.avatar, scene, cam)
                    gl.finish()
                    if f >= 1:
                        t_naive.append(1000 * (time.perf_counter() - t0))
                        st_naive = r.stats
            print(f"{n:>7} {'naive (1 draw/char, CPU skinning)':<34} {min(t_naive):>8.1f} "
                  f"{statistics.median(t_naive):>8.1f} {st_naive.draw_calls:>6} {st_naive.vertices:>11,}")
            print(f"{n:>7} {'this runtime (LOD, baked, IK/gaze)':<34} {min(t_ours):>8.1f} "
                  f"{statistics.median(t_ours):>8.1f} {st.draw_calls:>6} {st.vertices:>11,}  "
                  f"per level {dict(sorted(st.per_level.items()))}", flush=True)


def sweep(kind, counts, near, frames, size):
    print("\n3. sweep: this runtime's full frame (update + draw + glFinish), best / median ms")
    pts = []
    with GLContext(*size) as gl, Renderer(gl) as r:
        for n in counts:
            scene = CrowdScene(population(kind, n), SceneSettings(near_count=near), seed=3)
            scene.attach(r)
            ts = []
            for f in range(frames + 2):
                cam = scene.default_camera(size)
                t0 = time.perf_counter()
                scene.update(1 / 60, eye=cam.eye)
                scene.render(r, cam)
                gl.finish()
                if f >= 2:
                    ts.append(1000 * (time.perf_counter() - t0))
            best, med = min(ts), statistics.median(ts)
            pts.append((n, best))
            print(f"{n:>7} best {best:>7.1f} ms ({1000 / best:>5.0f} fps)  median {med:>7.1f} ms  "
                  f"update {scene.timings['total']:.1f} ms", flush=True)
    for budget, label in ((1000 / 60, "60 fps"), (1000 / 30, "30 fps")):
        ok = [n for n, ms in pts if ms <= budget]
        print(f"characters within {budget:.1f} ms ({label}, best frames): "
              f"{max(ok) if ok else '< ' + str(pts[0][0])} (largest N of the sweep that fits)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--counts", default="100,1000,10000")
    ap.add_argument("--render-counts", default="100,1000")
    ap.add_argument("--sweep", default="100,250,500,1000,2000,4000,8000")
    ap.add_argument("--near", type=int, default=200)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--size", default="640x480")
    a = ap.parse_args(argv)
    size = tuple(int(x) for x in a.size.lower().split("x"))
    kind, name = character()
    print(f"machine: {machine.describe()} (other processes share these cores: compare rows of one run)")
    print(f"character: {name}, {kind.avatar.mesh.vertex_count:,} vertices, {kind.clips.skeleton.joint_count} "
          f"joints; walk {kind.clips.speeds[0]:.2f} m/s, run {kind.clips.speeds[1]:.2f} m/s")
    cpu_updates(kind, [int(x) for x in a.counts.split(",")], a.near, a.frames)
    frame_times(kind, [int(x) for x in a.render_counts.split(",")], a.near, max(4, a.frames // 4), size)
    if a.sweep:
        sweep(kind, [int(x) for x in a.sweep.split(",")], a.near, max(4, a.frames // 6), size)


if __name__ == "__main__":
    main()
