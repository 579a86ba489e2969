"""Applications the command line calls: ``play`` (one character), ``crowd`` (a crowd
from the library) and ``bench_runtime`` (CPU update and headless frame times).

Each runs in a glfw window (``window=True``; :class:`runtime.gl.NoDisplayError` with one
line suggesting ``--record`` when there is no display) or headless through EGL, where
``record`` writes the frames to an MP4 (H.264 via imageio-ffmpeg; width and height
must be even, and are not resized: ``macro_block_size=1``) or, for a folder or a
``.png`` pattern, a PNG sequence. Progress and wall time go to stderr via tqdm.
"""

from __future__ import annotations

import json as _json
import math
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from .camera import Camera, OrbitControls
from .gl import GLContext, NoDisplayError, RenderError
from .population import Population, load_gltf_kind, make_kind, mannequin_avatar, motion_set
from .renderer import FrameTimer, Renderer, RenderSettings
from .scene import CrowdScene, SceneError, SceneSettings
from .skinning import instance_matrices

VIDEO_SUFFIXES = {".mp4", ".mkv", ".mov", ".avi"}


class AppError(ValueError):
    """An application was asked something it cannot do (bad size, no frames...)."""


def parse_size(size) -> tuple[int, int]:
    """(width, height) from a tuple or a ``"WxH"`` string."""
    if isinstance(size, str):
        try:
            w, h = (int(x) for x in size.lower().split("x"))
        except ValueError:
            raise AppError(f"size {size!r}: expected WIDTHxHEIGHT, e.g. 640x480") from None
    else:
        w, h = (int(x) for x in size)
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise AppError(f"size {w}x{h}: each side must be 16..8192 pixels")
    return w, h


class Recorder:
    """Writes frames (H, W, 3) uint8 to an MP4 (by suffix) or a PNG sequence (a folder,
    or a path whose name holds ``%``-style or ``{}`` frame numbering)."""

    def __init__(self, path, fps: float = 30.0, size=None):
        self.path = Path(path)
        self.fps = float(fps)
        self.count = 0
        self._writer = None
        self.video = self.path.suffix.lower() in VIDEO_SUFFIXES
        if self.video:
            if size is not None and (size[0] % 2 or size[1] % 2):
                raise AppError(f"recording {self.path.name}: H.264 needs an even width and height, got "
                               f"{size[0]}x{size[1]} (use e.g. {size[0] // 2 * 2}x{size[1] // 2 * 2})")
            import imageio.v2 as imageio

            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = imageio.get_writer(str(self.path), fps=self.fps, codec="libx264", quality=7,
                                              macro_block_size=1, pixelformat="yuv420p")
        else:
            if self.path.suffix.lower() == ".png":
                self.folder = self.path.parent
                self.pattern = self.path.name if ("%" in self.path.name or "{" in self.path.name) \
                    else self.path.stem + "-%05d.png"
            else:
                self.folder = self.path
                self.pattern = "frame-%05d.png"
            self.folder.mkdir(parents=True, exist_ok=True)

    def write(self, frame: np.ndarray) -> None:
        if self.video:
            self._writer.append_data(np.ascontiguousarray(frame))
        else:
            from PIL import Image

            name = self.pattern % self.count if "%" in self.pattern else self.pattern.format(self.count)
            Image.fromarray(np.ascontiguousarray(frame)).save(self.folder / name)
        self.count += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _context(size, window: bool, title: str) -> GLContext:
    try:
        return GLContext(*size, window=window, title=title)
    except NoDisplayError:
        raise NoDisplayError("no display to open a window on; record headless instead, e.g. "
                             "--record out.mp4 --frames 300") from None


def _loop(gl: GLContext, frames, record, fps, step) -> dict:
    """Run ``step(frame_index, dt, input) -> None`` (which renders) for ``frames``
    frames (None: until the window closes); record the frames when asked."""
    from tqdm import tqdm

    if frames is None and gl.headless:
        raise AppError("headless rendering needs a frame count (--frames N)")
    rec = Recorder(record, fps, gl.size) if record is not None else None
    timer = FrameTimer()
    times = []
    t0 = time.perf_counter()
    bar = tqdm(total=frames, desc="rendering", unit="frame", disable=frames is None or frames < 30,
               file=sys.stderr, leave=False)
    try:
        i = 0
        while frames is None or i < frames:
            if gl.should_close():
                break
            inp = gl.poll()
            ts = time.perf_counter()
            step(i, 1.0 / fps, inp, timer.tick())
            if rec is not None:
                rec.write(gl.read_color())
            inp.reset_frame()
            times.append(time.perf_counter() - ts)
            bar.update()
            i += 1
    finally:
        bar.close()
        if rec is not None:
            rec.close()
    wall = time.perf_counter() - t0
    out = {"frames": len(times), "seconds": wall,
           "frame_ms": 1000 * statistics.median(times) if times else 0.0}
    if rec is not None:
        out["record"] = str(rec.path)
        out["recorded"] = rec.count
    print(f"{len(times)} frames in {wall:.1f} s" + (f", written to {rec.path}" if rec else ""),
          file=sys.stderr)
    return out


# -- play -------------------------------------------------------------------------------------


def play(avatar_path, clip=None, record=None, frames: int | None = None, window: bool = False,
         size=(640, 480), fps: float = 30.0, motion=None, skinning: str = "linear") -> dict:
    """Play one character: a clip of its own file (by name; default its first), or one
    of the default motion set (idle, walk, run, jump, turn) retargeted onto it, or
    ``motion`` (a motions.Clip on any humanoid skeleton: an imported take) retargeted
    onto it. The clip loops with its root motion carried over, the camera following.
    skinning: :attr:`RenderSettings.skinning` ("linear" or "dual_quaternion").
    Returns a summary dict (frames, seconds, frame_ms, clip, record)."""
    from avatars import gltf
    from motions.defaults import CLIP_NAMES

    size = parse_size(size)
    render_settings = RenderSettings(skinning=skinning)
    path = Path(avatar_path)
    if not path.is_file():
        raise FileNotFoundError(f"avatar {str(path)!r} does not exist")
    if not window and record is None and frames is None:
        frames = 90
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        avatar, own = gltf.read(path)
    if motion is not None:
        if clip is not None:
            raise AppError("play: give a clip name or a motion, not both")
        from avatars.animation import retarget_onto

        from .population import face_forward

        avatar = face_forward(avatar)
        chosen = retarget_onto([motion], avatar).clips[0]
    elif clip is None and own:
        chosen = own[0]
    elif clip is not None and any(c.name == clip for c in own):
        chosen = next(c for c in own if c.name == clip)
    else:
        name = clip or "walk"
        if name not in CLIP_NAMES:
            raise AppError(f"clip {name!r}: not in {path.name} (has {[c.name for c in own] or 'none'}) "
                           f"and not a default clip ({', '.join(CLIP_NAMES)})")
        kind = make_kind(avatar, path.stem, source=path)
        avatar, chosen = kind.avatar, kind.retargeted[name]
    from motions.kinematics import FastFK

    fk = FastFK(avatar.skeleton)
    root = chosen.root_translation
    travel = (root[-1] - root[0]) * [1.0, 0.0, 1.0]
    lo, hi = avatar.mesh.bounds
    height = float(hi[1] - lo[1])
    orbit = OrbitControls(target=np.array([0.0, 0.55 * height, 0.0]), distance=2.6 * height, yaw=0.6,
                          pitch=0.15)
    with _context(size, window, f"rapid-avatar: {path.name}") as gl, Renderer(gl, render_settings) as r:
        from .lod import build_lods

        mesh = r.add_mesh(build_lods(avatar.mesh))
        state = {"offset": np.zeros(3)}

        def step(i, dt, inp, fps_now):
            t = i * dt
            loops = math.floor(t / chosen.duration) if chosen.duration > 0 else 0
            rot, rt = chosen.sample([t], loop=True)
            rt = rt + loops * travel
            bones = np.matmul(fk(rot, rt), avatar.mesh.inverse_bind)
            if not gl.headless:
                orbit.update(inp, dt)
            orbit.target = np.array([rt[0, 0], 0.55 * height, rt[0, 2]])
            cam = orbit.camera(size)
            state["camera"], state["position"] = cam, np.array([rt[0, 0], 0.0, rt[0, 2]])
            r.begin_frame(cam)
            r.draw(mesh, instance_matrices(np.zeros((1, 3))), bones=bones)
            r.text(f"{chosen.name}  t {t:5.2f} s  {fps_now:4.0f} fps")
            r.end_frame()

        out = _loop(gl, frames, record, fps, step)
    out["clip"] = chosen.name
    out["camera"] = state.get("camera")
    out["positions"] = state.get("position", np.zeros(3))[None]
    out["height"] = height
    return out


# -- crowd ------------------------------------------------------------------------------------


def _population(library, count, seed, captures, gltf=(), guests: float = 0.0, clips=None):
    """The library's population (or mannequins when there is no library), plus glTF
    guests: ``gltf`` paths each joining with ``guests`` of the count (default 10 %).
    clips: the motion set (None: the default set)."""
    from avatars.library import Library, LibraryError

    try:
        lib = Library.open(library)
        pop = Population.from_library(lib, count, seed=seed, captures=captures, clips=clips, progress=True)
        source = f"library {lib.root}"
    except LibraryError:
        if library is not None:
            raise
        pop = Population.from_avatars([mannequin_avatar(h) for h in (1.62, 1.75, 1.86)], count, seed=seed,
                                      clips=clips, names=["mannequin-162", "mannequin-175", "mannequin-186"])
        source = "built-in mannequins (no avatar library found; pass --library)"
    for g in gltf:
        k = load_gltf_kind(g, clips)
        pop = pop.add(k, max(1, int(round((guests or 0.1) * count))))
        source += f" + {Path(g).name}"
    return pop, source


def _with_layout(settings: SceneSettings, scene) -> SceneSettings:
    """``settings`` with the layout of ``scene`` (a scene file, a SceneLayout or None)."""
    if scene is None:
        return settings
    from dataclasses import replace

    from .navigation import SceneLayout, read_scene

    return replace(settings, layout=scene if isinstance(scene, SceneLayout) else read_scene(scene))


def crowd(library=None, count: int = 100, seed: int = 0, window: bool = False, record=None,
          frames: int | None = None, size=(640, 480), captures: str = "latest", gltf=(),
          fps: float = 30.0, settings: SceneSettings | None = None, ground=None, motions=None,
          skinning: str = "linear", scene=None, groups: float | None = None, trajectories=None) -> dict:
    """A crowd walking, running and jumping and looking at a moving target (see
    :class:`runtime.scene.CrowdScene`). library: a library folder (None: the default
    library; without one, built-in mannequins). gltf: rigged glTF files whose
    characters join the crowd. motions: {slot: Clip} replacing clips of the default
    set (:func:`runtime.population.motion_set`). skinning: :attr:`RenderSettings.skinning`.
    scene: a scene file (obstacles, waypoints, bounds: :func:`runtime.navigation.read_scene`)
    or a :class:`runtime.navigation.SceneLayout`. groups: share of the people walking in
    groups (:attr:`SceneSettings.group_fraction`; None: the settings'). trajectories: a
    .csv path to write every character's position, heading, speed, group and waypoint
    at every frame to (:mod:`runtime.trajectories`). Returns a summary dict."""
    size = parse_size(size)
    render_settings = RenderSettings(skinning=skinning)
    if count < 1:
        raise AppError(f"count {count}: need at least one character")
    if not window and record is None and frames is None:
        frames = 90
    settings = _with_layout(settings or SceneSettings(), scene)
    if groups is not None:
        from dataclasses import replace

        try:
            settings = replace(settings, group_fraction=float(groups))
        except SceneError as exc:
            raise AppError(f"--groups {groups}: {exc}") from None
    orbit = None
    recorder = None
    if trajectories is not None:
        from .trajectories import TrajectoryError, TrajectoryRecorder

        try:
            recorder = TrajectoryRecorder(trajectories)
        except TrajectoryError as exc:
            raise AppError(str(exc)) from None
    # The context first: without a display this fails before anything is loaded.
    with _context(size, window, "rapid-avatar crowd") as gl, Renderer(gl, render_settings) as r:
        clips = motion_set(motions) if motions else None
        pop, source = _population(library, count, seed, captures, gltf, clips=clips)
        world = CrowdScene(pop, settings, seed=seed, ground=ground)
        layout = settings.layout
        where = "" if layout is None else \
            f" among {layout.obstacles.count} obstacles, {len(world.navigation.waypoints)} waypoints" + \
            (f", {layout.movers.count} movers" if layout.movers is not None else "")
        together = f", {world.crowd.group_count} groups" if world.crowd.group_count else ""
        print(f"crowd: {pop.count} characters of {len(pop.kinds)} avatars from {source}{where}{together}",
              file=sys.stderr)
        world.attach(r)
        upd = []
        last = {}

        def step(i, dt, inp, fps_now):
            nonlocal orbit
            if not gl.headless:
                if orbit is None:
                    cam0 = world.default_camera(size, 0.0)
                    eye, tgt = np.array(cam0.eye), np.array(cam0.target)
                    off = eye - tgt
                    orbit = OrbitControls(target=tgt, distance=float(np.linalg.norm(off)),
                                          yaw=math.atan2(off[0], off[2]),
                                          pitch=math.asin(off[1] / np.linalg.norm(off)))
                orbit.update(inp, dt)
                cam = orbit.camera(size)
            else:
                cam = world.default_camera(size)
            world.update(dt, eye=cam.eye)
            if recorder is not None:
                recorder.record(world, world.time, dt)
            last["camera"] = cam
            upd.append(world.timings["total"])
            world.render(r, cam, text=f"{fps_now:4.0f} fps  {world.count} characters  "
                                     f"update {world.timings['total']:.1f} ms")

        out = _loop(gl, frames, record, fps, step)
    if recorder is not None:
        out["trajectories"] = recorder.write()
    obstacles = world.navigation.obstacles if world.navigation is not None else None
    out.update(count=pop.count, kinds=len(pop.kinds), source=source, obstacles=obstacles,
               goals_reached=int(world.crowd.goals_reached.sum()), groups=world.crowd.group_count,
               update_ms=statistics.median(upd) if upd else 0.0, camera=last.get("camera"),
               positions=world.origin.copy() if hasattr(world, "origin") else None,
               movers=world.movers.at(world.time) if world.movers is not None else None)
    return out


# -- benchmark ---------------------------------------------------------------------------------


def bench_runtime(count: int = 1000, json: bool = False, frames: int = 60, near: int = 200,
                  size=(640, 480), library=None, ik: bool = True, gaze: bool = True,
                  render: bool = True, seed: int = 0, skinning: str = "linear", scene=None) -> dict:
    """CPU update time per frame (steering, locomotion, sample + blend, IK, gaze, FK,
    bones) and headless frame time (update + upload + draw + glFinish) for ``count``
    characters, the ``near`` nearest with CPU animation and IK/gaze, the rest baked.
    The characters are CesiumMan-sized (CesiumMan itself from ../shared/data when
    present, else the built-in mannequin) unless ``library`` is given.
    skinning: :attr:`RenderSettings.skinning`. scene: a scene file or layout (obstacles
    and waypoints, as :func:`crowd` takes).
    Returns at least count, update_ms, frame_ms, renderer; prints a line (or the JSON
    object when ``json``)."""
    size = parse_size(size)
    render_settings = RenderSettings(skinning=skinning)
    if library is not None:
        pop, source = _population(library, count, seed, "latest")
    else:
        cesium = Path(__file__).resolve().parents[2] / "shared" / "data" / "gltf" / "CesiumMan.glb"
        if cesium.is_file():
            kind, source = load_gltf_kind(cesium), "CesiumMan"
        else:
            kind, source = make_kind(mannequin_avatar(), "mannequin"), "mannequin"
        pop = Population([kind], np.zeros(count, np.int64), np.ones(count), None)
    settings = _with_layout(SceneSettings(near_count=near, ik=ik, gaze=gaze), scene)
    scene = CrowdScene(pop, settings, seed=seed)
    dt = 1 / 60
    result = {"count": int(count), "near": int(min(near, count)), "ik": ik, "gaze": gaze,
              "character": source, "vertices": int(pop.kinds[0].avatar.mesh.vertex_count),
              "skinning": skinning, "obstacles": settings.layout.obstacles.count if settings.layout else 0,
              "movers": scene.movers.count if scene.movers is not None else 0}
    warm = 10
    stages: dict = {}
    updates, frame_times = [], []
    if render:
        with GLContext(*size) as gl, Renderer(gl, render_settings) as r:
            scene.attach(r)
            result["renderer"] = gl.renderer_name
            for f in range(frames + warm):
                cam = scene.default_camera(size)
                t0 = time.perf_counter()
                scene.update(dt, eye=cam.eye)
                scene.render(r, cam, text=f"{count} characters")
                gl.finish()
                t1 = time.perf_counter()
                if f >= warm:
                    updates.append(scene.timings["total"])
                    frame_times.append(1000 * (t1 - t0))
                    for k, v in scene.timings.items():
                        stages.setdefault(k, []).append(v)
    else:
        result["renderer"] = None
        for f in range(frames + warm):
            scene.update(dt, eye=scene.default_camera(size).eye)
            if f >= warm:
                updates.append(scene.timings["total"])
                for k, v in scene.timings.items():
                    stages.setdefault(k, []).append(v)
    result["update_ms"] = statistics.median(updates)
    result["frame_ms"] = statistics.median(frame_times) if frame_times else None
    result["stages_ms"] = {k: round(statistics.median(v), 4) for k, v in stages.items()}
    if json:
        print(_json.dumps(result))
    else:
        fm = f"{result['frame_ms']:.1f} ms" if result["frame_ms"] is not None else "n/a"
        print(f"{count} characters ({result['near']} near, IK {'on' if ik else 'off'}, gaze "
              f"{'on' if gaze else 'off'}, {skinning} skinning): update {result['update_ms']:.2f} ms/frame, "
              f"headless frame {fm} "
              f"({result['renderer']})")
        print("  stages (ms): " + ", ".join(f"{k} {v:.3f}" for k, v in result["stages_ms"].items()))
    return result


__all__ = ["AppError", "NoDisplayError", "Recorder", "RenderError", "bench_runtime", "crowd", "parse_size",
           "play", "Camera"]
