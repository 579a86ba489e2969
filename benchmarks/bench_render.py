"""Headless crowd rendering timings (printed, never asserted).

    python benchmarks/bench_render.py [--size 640x480] [--counts 100,1000] [--frames 12]

A crowd of CesiumMan (3,273 vertices; a synthetic tube of the same size when
../shared/data is absent) stands on a grid 1.6 m apart, walking in place, seen from
a raised camera at 640x480. For each N, in one run on one context:

* naive: one draw call per character, CPU skinning with numpy, the vertices uploaded
  every frame (the baseline: what a renderer without GPU skinning does);
* instanced: GPU skinning, one instanced draw, full mesh, CPU FK for everyone;
* +lod: levels of detail by screen size and frustum culling;
* +lod+baked: the nearest ``--near`` characters get CPU FK and dynamic bones, all
  others play the baked clip (the CPU only writes their instance attributes); the
  baked animation is resolved into a bone palette by a GPU pass (the default);
* +lod+baked-vs: the same, with the vertex shader interpolating the baked texture per
  influence instead (``RenderSettings(baked_palette=False)``), for comparison;
* instanced-dq, +lod+baked-dq: instanced and +lod+baked with dual-quaternion skinning
  (``RenderSettings(skinning="dual_quaternion")``: each influence's matrix becomes a
  dual quaternion in the vertex shader), against their linear-blend rows.

Frame time = CPU animation update + draw calls + glFinish, of ``--frames`` frames
after two warm-up frames, the modes taking turns frame by frame (other processes on
the machine then slow them alike); best and median are printed. Then a sweep of N
for the last configuration gives how many characters fit in 16.7 ms (60 fps) and
33.3 ms (30 fps). REFERENCES.md's peer
on this kind of machine: Panda3D, CesiumMan, 100 actors, 68 ms hardware skinning,
95 ms CPU skinning.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import machine  # noqa: E402  (benchmarks/machine.py, beside this script)

from avatars.synthetic import bend_clip_rotations, tube_avatar  # noqa: E402
from motions import Clip, forward_kinematics  # noqa: E402
from runtime import (  # noqa: E402
    Camera,
    GLContext,
    Renderer,
    RenderSettings,
    bake_clips,
    build_lods,
    cpu_skin,
    instance_matrices,
    skinning_matrices,
)

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "gltf" / "CesiumMan.glb"


def load_character():
    if SHARED.is_file():
        from avatars import gltf

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            av, clips = gltf.read(SHARED)
        return "CesiumMan", av, clips[0]
    av = tube_avatar(rings=128, segments=25, joints=19)
    rot = bend_clip_rotations(av.skeleton, frames=48, amplitude=0.3)
    return "tube (CesiumMan absent)", av, Clip(av.skeleton, 24.0, rot, np.zeros((48, 3)), "bend")


def crowd(n: int, spacing: float = 1.6):
    side = int(np.ceil(np.sqrt(n)))
    i = np.arange(n)
    x = (i % side - (side - 1) / 2) * spacing
    z = -(i // side) * spacing
    pos = np.stack([x, np.zeros(n), z], axis=1)
    rng = np.random.default_rng(n)
    heading = rng.uniform(-np.pi, np.pi, n)
    phase = rng.uniform(0, 2, n)
    tint = np.c_[rng.uniform(0.55, 1.0, (n, 3)), np.ones(n)].astype(np.float32)
    depth = side * spacing
    cam = Camera(eye=(0.0, 4.0 + 0.12 * depth, 6.0), target=(0.0, 0.0, -0.35 * depth), size=(640, 480),
                 far=1000.0)
    return pos, heading, phase, tint, cam


class Scene:
    def __init__(self, r: Renderer, av, clip, variants: dict | None = None):
        """variants: {mode suffix: Renderer}: "lod+baked-vs" draws "lod+baked" with
        the renderer of suffix "-vs"."""
        self.r, self.av, self.clip = r, av, clip
        self.variants = {k: Scene(v, av, clip) for k, v in (variants or {}).items()}
        self.full = r.add_mesh(av.mesh)
        self.lod = r.add_mesh(build_lods(av.mesh, cache=Path(tempfile.gettempdir()) / "rapid-avatar-bench"))
        self.single = r.add_mesh(av.mesh)       # vertices rewritten per character (naive)
        self.bake = r.add_baked(bake_clips(av.skeleton, av.mesh.inverse_bind, [clip], in_place=True))
        self.ib = av.mesh.inverse_bind

    def bones(self, times):
        rot, root = self.clip.sample(times, loop=True)
        root[:, [0, 2]] = self.clip.root_translation[0, [0, 2]]
        return skinning_matrices(forward_kinematics(self.av.skeleton, rot, root), self.ib)

    def _variant(self, mode):
        """(scene, base mode) that draws ``mode``: "lod+baked-vs" is "lod+baked" drawn
        by the "-vs" variant's scene; a mode without a variant suffix is this scene's."""
        base, _, suffix = mode.rpartition("-")
        if base and "-" + suffix in self.variants:
            return self.variants["-" + suffix], base
        return self, mode

    def renderer(self, mode) -> Renderer:
        return self._variant(mode)[0].r

    def frame(self, mode, t, pos, heading, phase, tint, cam, near):
        scene, base = self._variant(mode)
        if scene is not self:
            return scene.frame(base, t, pos, heading, phase, tint, cam, near)
        r = self.r
        if mode == "empty":
            r.begin_frame(cam)
            r.text("empty")
            r.end_frame()
            r.gl.finish()
            return 0.0
        n = len(pos)
        model = instance_matrices(pos, heading)
        times = t + phase
        r.begin_frame(cam)
        t0 = time.perf_counter()
        update = 0.0
        if mode == "naive":
            bones = self.bones(times)
            update = time.perf_counter() - t0
            lvl = np.zeros(1, np.int64)
            ident = np.broadcast_to(np.eye(4, dtype=np.float32), (1, self.av.mesh.joint_count, 4, 4))
            for k in range(n):                 # the baseline: one character at a time
                p, nrm = cpu_skin(self.av.mesh, bones[k])
                self.single.set_vertices(0, p, nrm)
                r.draw(self.single, model[k:k + 1], bones=ident, tint=tint[k], levels=lvl)
        elif mode == "instanced":
            bones = self.bones(times)
            update = time.perf_counter() - t0
            r.draw(self.full, model, bones=bones, tint=tint, levels=np.zeros(n, np.int64))
        elif mode == "lod":
            bones = self.bones(times)
            update = time.perf_counter() - t0
            r.draw(self.lod, model, bones=bones, tint=tint)
        else:                                   # lod + baked for all but the nearest
            d = np.linalg.norm(pos - np.asarray(cam.eye), axis=1)
            k = min(near, n)
            near_idx = np.argpartition(d, k - 1)[:k] if k else np.zeros(0, np.int64)
            far = np.ones(n, bool)
            far[near_idx] = False
            bones = self.bones(times[near_idx])
            update = time.perf_counter() - t0
            if k:
                r.draw(self.lod, model[near_idx], bones=bones, tint=tint[near_idx])
            r.draw(self.lod, model[far], baked=self.bake, clip=np.zeros(int(far.sum()), np.int64),
                   time=times[far], tint=tint[far])
        r.text(f"{mode}  {n} characters")
        r.end_frame()
        r.gl.finish()
        return update


MODES = ("naive", "instanced", "lod", "lod+baked", "lod+baked-vs", "instanced-dq", "lod+baked-dq")


def run_interleaved(scene, modes, n, frames, near, naive_frames):
    """Frame times of several modes, one frame of each in turn (so load from other
    processes hits them alike): {mode: (best ms, median ms, median update ms,
    median process CPU ms (all threads, llvmpipe's included), stats)}."""
    pos, heading, phase, tint, cam = crowd(n)
    times = {m: [] for m in modes}
    updates = {m: [] for m in modes}
    cpu = {m: [] for m in modes}
    stats = {}
    for f in range(frames + 2):
        for mode in modes:
            if mode == "naive" and f >= naive_frames + 2:
                continue
            c0 = time.process_time()
            t0 = time.perf_counter()
            u = scene.frame(mode, f / 30.0, pos, heading, phase, tint, cam, near)
            dt = time.perf_counter() - t0
            dc = time.process_time() - c0
            if f >= 2:
                times[mode].append(dt)
                updates[mode].append(u)
                cpu[mode].append(dc)
                stats[mode] = scene.renderer(mode).stats
    return {m: (min(times[m]) * 1000, statistics.median(times[m]) * 1000,
                statistics.median(updates[m]) * 1000, statistics.median(cpu[m]) * 1000, stats[m])
            for m in modes}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--counts", default="100,1000")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--near", type=int, default=50, help="characters with CPU FK in +lod+baked")
    ap.add_argument("--sweep", default="50,100,250,500,1000,2000,4000,8000")
    ap.add_argument("--png", default=None, help="save the last +lod+baked frame here")
    a = ap.parse_args(argv)
    w, h = (int(x) for x in a.size.lower().split("x"))
    name, av, clip = load_character()
    with GLContext(w, h) as g, Renderer(g) as r, Renderer(g, RenderSettings(baked_palette=False)) as r_vs, \
            Renderer(g, RenderSettings(skinning="dual_quaternion")) as r_dq:
        print(f"GL renderer: {g.renderer_name}  ({g.ctx.info['GL_VERSION']})")
        print(f"machine: {machine.describe()} (other processes share these cores: compare rows of one run)")
        print(f"character: {name}, {av.mesh.vertex_count:,} vertices, {av.mesh.face_count:,} triangles, "
              f"{av.skeleton.joint_count} joints; frame {w}x{h}")
        scene = Scene(r, av, clip, {"-vs": r_vs, "-dq": r_dq})
        levels = ", ".join(f"L{i} {m.vertex_count} v / {m.max_influences} infl"
                           for i, m in enumerate(scene.lod.meshes))
        switch = ", ".join(f"{p:.0f}" for p in scene.lod.switch_pixels)
        print(f"levels of detail: {levels}; switch below {switch} px")
        empty = run_interleaved(scene, ("empty",), 0, a.frames, a.near, 0)["empty"]
        print(f"empty frame (ground, text): best {empty[0]:.1f} ms, median {empty[1]:.1f} ms")
        print("\nbest/median: wall ms per frame; anim: CPU animation update ms (sample + FK + bones);"
              "\nproc CPU: this process's CPU ms per frame, all threads (llvmpipe's included)")
        print(f"\n{'N':>6} {'mode':<13} {'best':>7} {'median':>7} {'anim':>6} {'proc CPU':>8} {'draws':>6} "
              f"{'vertices':>10}  per level")
        for n in (int(x) for x in a.counts.split(",")):
            res = run_interleaved(scene, MODES, n, a.frames, a.near, max(3, a.frames // 4))
            for mode in MODES:
                best, med, upd, pcpu, st = res[mode]
                levels = dict(sorted(st.per_level.items()))
                print(f"{n:>6} {mode:<13} {best:>7.1f} {med:>7.1f} {upd:>6.2f} {pcpu:>8.1f} "
                      f"{st.draw_calls:>6} {st.vertices:>10,}  {levels} culled {st.culled}", flush=True)
        print("\nsweep (lod+baked; the crowd grid grows with N, the camera backs off to frame it):")
        pts = []
        for n in (int(x) for x in a.sweep.split(",")):
            best, med, upd, _, st = run_interleaved(scene, ("lod+baked",), n, max(4, a.frames // 2),
                                                    a.near, 0)["lod+baked"]
            pts.append((n, best))
            print(f"{n:>6} best {best:>6.1f} ms ({1000 / best:.0f} fps), median {med:.1f} ms  "
                  f"vertices {st.vertices:,}  per level {dict(sorted(st.per_level.items()))}", flush=True)
        for budget, label in ((1000 / 60, "60 fps"), (1000 / 30, "30 fps")):
            ok = [n for n, ms in pts if ms <= budget]
            print(f"characters within {budget:.1f} ms ({label}, best frames): "
                  f"{max(ok) if ok else '< ' + str(pts[0][0])} (largest N of the sweep that fits)")
        if a.png:
            from PIL import Image

            pos, heading, phase, tint, cam = crowd(1000)
            scene.frame("lod+baked", 0.5, pos, heading, phase, tint, cam, a.near)
            Image.fromarray(g.read_color()).save(a.png)
            print(f"saved {a.png}")


if __name__ == "__main__":
    main()
