"""Drawing glTF files with another viewer: three.js (GLTFLoader, WebGL through
SwiftShader) in headless Chromium, VRM files with pixiv's three-vrm, and VRM Animation
files with its three-vrm-animation.

``make test`` installs Chromium (Debian's ``chromium``), three.js, three-vrm and
three-vrm-animation (npm,
in ``tools/threejs-viewer``). :func:`ours` draws the same with the runtime renderer,
unlit, and :func:`compare` sets the two pictures side by side. The page ``tools/threejs-viewer/render.html`` loads a file,
poses it, draws one frame and POSTs the PNG back to the small HTTP server here, which
also serves the page, three.js and the file; Chromium is stopped once the picture has
come (about 1.5 s a picture here).
"""

from __future__ import annotations

import base64
import functools
import http.server
import io
import json
import math
import os
import shutil
import signal
import subprocess
import tempfile
import threading
import urllib.parse
from dataclasses import replace
from pathlib import Path

import imageio.v3 as iio
import numpy as np
from gl_fixture import iou, render_frame, silhouette
from scipy import ndimage

from runtime import GLContext, Renderer, RenderSettings, instance_matrices, pose_bones

ROOT = Path(__file__).resolve().parent.parent / "tools" / "threejs-viewer"
FLAGS = ["--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         "--no-first-run", "--disable-extensions", "--mute-audio", "--disable-dev-shm-usage"]


def chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def missing() -> str | None:
    """Why three.js pictures cannot be made here, or None."""
    if chromium() is None:
        return "Chromium is not installed (make test installs Debian's chromium)"
    for module in ("three/build/three.module.js", "@pixiv/three-vrm/lib/three-vrm.module.js",
                   "@pixiv/three-vrm-animation/lib/three-vrm-animation.module.js"):
        if not (ROOT / "node_modules" / module).exists():
            return f"{module.split('/build')[0].split('/lib')[0]} is not installed (make test runs npm ci in {ROOT})"
    return None


#: The base colour alone: no sun, white sky and ground light, no fog.
UNLIT = RenderSettings(ground=False, shadows=False, anisotropy=16.0, sun_color=(0.0, 0.0, 0.0),
                       sky_light=(1.0, 1.0, 1.0), ground_light=(1.0, 1.0, 1.0), fog_density=0.0)


def lit(direction) -> RenderSettings:
    """One white sun towards ``direction``, nothing else (Lambert: base colour x cos)."""
    d = np.asarray(direction, np.float64)
    return replace(UNLIT, sun_direction=tuple(d / np.linalg.norm(d)), sun_color=(1.0, 1.0, 1.0),
                   sky_light=(0.0, 0.0, 0.0), ground_light=(0.0, 0.0, 0.0))


def ours(avatar, camera, rotations=None, root=None, light=None):
    """Colour (H, W, 3) and silhouette (H, W) of ``avatar`` drawn by the runtime renderer
    in a pose (local rotations (J, 4), root translation (3,); None: the rest pose),
    unlit or, with ``light`` (a direction), lit by one white sun (:func:`lit`)."""
    sk = avatar.skeleton
    rot = np.asarray(sk.rest_rotation if rotations is None else rotations)[None]
    with GLContext(*camera.size) as g, Renderer(g, UNLIT if light is None else lit(light)) as r:
        gpu = r.add_mesh(avatar.mesh)
        bones = pose_bones(sk, avatar.mesh.inverse_bind, rot, None if root is None else np.asarray(root)[None])
        colour, depth = render_frame(r, camera, [dict(mesh=gpu, model=instance_matrices([[0.0, 0.0, 0.0]]),
                                                      bones=bones)])
        assert g.ctx.error == "GL_NO_ERROR"
    return colour, silhouette(depth)


def compare(a, mask_a, b, mask_b):
    """Silhouette IoU, and the colour differences (8-bit levels, largest channel) over
    the pixels both drew, one pixel in from the silhouettes' borders."""
    core = ndimage.binary_erosion(mask_a & mask_b, iterations=1)
    diff = np.abs(a[..., :3].astype(int) - b[..., :3].astype(int)).max(axis=2)[core]
    return iou(mask_a, mask_b), diff


class ViewerError(RuntimeError):
    """The page reported an error, or no picture came in time."""


class _Handler(http.server.SimpleHTTPRequestHandler):
    files: dict = {}
    result: dict = {}

    def log_message(self, *args):
        pass

    def do_GET(self):
        path = urllib.parse.urlparse(self.path).path
        if path.startswith("/files/") and path[7:] in self.files:
            data = Path(self.files[path[7:]]).read_bytes()
            self.send_response(200)
            self.send_header("Content-Type", "model/gltf-binary")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)
            return
        super().do_GET()

    def do_POST(self):
        body = self.rfile.read(int(self.headers["Content-Length"])).decode()
        self.send_response(204)
        self.end_headers()
        self.result["body"] = body
        self.result["event"].set()


def render(path, camera, clip: str | int | None = None, time: float = 0.0, anisotropy: float | None = None,
           trilinear: bool = False, light=None, maps: bool = False, timeout: float = 90.0) -> np.ndarray:
    """(H, W, 4) uint8 RGBA picture of the glTF file at ``path`` drawn by three.js
    (each material's base colour, unlit) with ``camera`` (a :class:`runtime.Camera`),
    posed by animation ``clip`` (its name or index) at ``time`` seconds (None: the rest
    pose), with the textures' ``anisotropy`` (None: three.js's default, 1), sampled as
    the file says or, with ``trilinear``, trilinearly; alpha 0 where nothing was drawn.
    light: (3,) direction towards one white directional light: Lambert shading instead
    of the bare base colour (what :func:`ours` draws with the same ``light``).
    maps: with ``light``, shade with the file's normal maps and add its emissive light."""
    query = {}
    if light is not None:
        query["light"] = ",".join(str(float(x)) for x in light)
        if maps:
            query["maps"] = 1
    if trilinear:
        query["trilinear"] = 1
    if anisotropy is not None:
        query["anisotropy"] = anisotropy
    if clip is not None:
        query.update({"clipIndex" if isinstance(clip, int) else "clip": clip, "time": repr(float(time))})
    image, _ = _draw(path, camera, query, timeout)
    return image


def render_vrm(path, camera, pose: dict | None = None, anisotropy: float | None = None,
               timeout: float = 90.0, vrma=None, vrma_time: float = 0.0) -> tuple[np.ndarray, dict]:
    """The VRM file at ``path`` loaded by pixiv's three-vrm (``VRMLoaderPlugin``, what VRM
    web apps use), its normalised humanoid posed by ``pose`` ({VRM bone: (x, y, z, w)},
    rotations relative to the T-pose in world axes) or by the VRM Animation file ``vrma``
    at ``vrma_time`` seconds (three-vrm-animation), drawn as :func:`render` draws.
    Returns the picture and what three-vrm read: ``metaVersion``, ``name``, ``authors``,
    ``licenseUrl``, ``bones`` (the human bones it found) and, with ``vrma``,
    ``positions`` ({bone: world position})."""
    query = {"vrm": 1, "vrmPose": json.dumps({k: [float(x) for x in q] for k, q in (pose or {}).items()})}
    if anisotropy is not None:
        query["anisotropy"] = anisotropy
    files = {}
    if vrma is not None:
        files["motion.vrma"] = str(vrma)
        query.update({"vrma": "/files/motion.vrma", "vrmaTime": repr(float(vrma_time))})
    image, vrm = _draw(path, camera, query, timeout, files)
    return image, vrm


def _draw(path, camera, query: dict, timeout: float, files: dict | None = None) -> tuple[np.ndarray, dict | None]:
    why = missing()
    if why:
        raise ViewerError(why)
    result = {"event": threading.Event()}
    handler = type("Handler", (_Handler,), {"files": {"model.glb": str(path), **(files or {})},
                                            "result": result})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(handler, directory=str(ROOT)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    w, h = camera.size
    query = {"file": "/files/model.glb", "size": f"{w},{h}", "fov": math.degrees(camera.fov_y),
             "near": camera.near, "far": camera.far,
             "eye": ",".join(map(str, camera.eye)), "target": ",".join(map(str, camera.target)), **query}
    url = f"http://127.0.0.1:{server.server_address[1]}/render.html?{urllib.parse.urlencode(query)}"
    with tempfile.TemporaryDirectory() as profile:
        # Chromium keeps its singleton socket in a folder of its own under TMPDIR, which
        # it cannot remove once killed: that folder goes inside the profile, removed here.
        proc = subprocess.Popen([chromium(), *FLAGS, f"--user-data-dir={profile}", url],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
                                env={**os.environ, "TMPDIR": profile})
        try:
            came = result["event"].wait(timeout)
        finally:
            os.killpg(proc.pid, signal.SIGKILL)
            _, err = proc.communicate()
            server.shutdown()
            server.server_close()
    if not came:
        raise ViewerError(f"no picture from Chromium in {timeout:.0f} s; it said: {err.decode()[-2000:]}")
    body = result["body"]
    if body.startswith("ERROR"):
        raise ViewerError(f"three.js: {body[:2000]}")
    answer = json.loads(body)
    png = answer["image"].split(",", 1)[1]
    image = iio.imread(io.BytesIO(base64.b64decode(png)), extension=".png")
    assert image.shape == (h, w, 4), image.shape
    return image, answer["vrm"]
