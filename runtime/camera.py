"""A perspective camera and window controls (orbit, fly) that move it.

The camera is plain data plus matrices; the controls turn an :class:`runtime.gl.InputState`
into a new camera, so input handling never touches rendering.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np


class CameraError(ValueError):
    """A camera's parameters are unusable (eye on the target, bad field of view...)."""


@dataclass(frozen=True)
class Camera:
    """A right-handed perspective camera looking from ``eye`` at ``target``.

    eye, target, up: world positions/direction in metres (+Y up).
    fov_y: vertical field of view, radians. near, far: clip distances, metres.
    size: (width, height) of the image in pixels (gives the aspect ratio).
    """

    eye: tuple = (0.0, 1.6, 6.0)
    target: tuple = (0.0, 0.9, 0.0)
    up: tuple = (0.0, 1.0, 0.0)
    fov_y: float = math.radians(45.0)
    near: float = 0.1
    far: float = 500.0
    size: tuple = (640, 480)

    def __post_init__(self):
        eye = np.asarray(self.eye, np.float64)
        target = np.asarray(self.target, np.float64)
        if eye.shape != (3,) or target.shape != (3,) or not np.all(np.isfinite(eye)) \
                or not np.all(np.isfinite(target)):
            raise CameraError(f"eye {self.eye} and target {self.target}: expected finite 3-vectors")
        if np.linalg.norm(eye - target) < 1e-9:
            raise CameraError(f"eye and target coincide at {eye.tolist()}")
        if not 0.0 < self.fov_y < math.pi:
            raise CameraError(f"fov_y = {self.fov_y!r} rad: must lie in (0, pi)")
        if not 0.0 < self.near < self.far:
            raise CameraError(f"near = {self.near!r}, far = {self.far!r}: need 0 < near < far")
        w, h = self.size
        if w < 1 or h < 1:
            raise CameraError(f"size {self.size}: need a positive width and height")
        object.__setattr__(self, "eye", tuple(float(x) for x in eye))
        object.__setattr__(self, "target", tuple(float(x) for x in target))
        object.__setattr__(self, "size", (int(w), int(h)))

    @property
    def aspect(self) -> float:
        return self.size[0] / self.size[1]

    @property
    def focal_px(self) -> float:
        """Focal length in pixels (vertical): a sphere of radius r at distance d spans
        about ``2 r focal_px / d`` pixels."""
        return 0.5 * self.size[1] / math.tan(0.5 * self.fov_y)

    @property
    def forward(self) -> np.ndarray:
        f = np.asarray(self.target) - np.asarray(self.eye)
        return f / np.linalg.norm(f)

    @property
    def view(self) -> np.ndarray:
        """(4, 4) float64 world -> camera (camera looks down -Z, +Y up)."""
        f = self.forward
        s = np.cross(f, np.asarray(self.up, np.float64))
        if np.linalg.norm(s) < 1e-9:           # looking straight along up: pick another up
            s = np.cross(f, [0.0, 0.0, 1.0])
        s /= np.linalg.norm(s)
        u = np.cross(s, f)
        m = np.eye(4)
        m[0, :3], m[1, :3], m[2, :3] = s, u, -f
        m[:3, 3] = -m[:3, :3] @ np.asarray(self.eye)
        return m

    @property
    def projection(self) -> np.ndarray:
        """(4, 4) float64 OpenGL perspective projection (clip z in [-w, w])."""
        t = 1.0 / math.tan(0.5 * self.fov_y)
        n, f = self.near, self.far
        m = np.zeros((4, 4))
        m[0, 0] = t / self.aspect
        m[1, 1] = t
        m[2, 2] = (f + n) / (n - f)
        m[2, 3] = 2 * f * n / (n - f)
        m[3, 2] = -1.0
        return m

    @property
    def view_proj(self) -> np.ndarray:
        return self.projection @ self.view

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) (x right, y down, origin at the top-left corner of
        the top-left pixel) and view depth (N,) metres (> 0 in front) of world points."""
        p = np.asarray(points, np.float64).reshape(-1, 3)
        clip = np.c_[p, np.ones(len(p))] @ self.view_proj.T
        w = clip[:, 3]
        ndc = clip[:, :2] / np.where(np.abs(w) < 1e-12, 1e-12, w)[:, None]
        px = np.stack([(ndc[:, 0] + 1) * 0.5 * self.size[0], (1 - ndc[:, 1]) * 0.5 * self.size[1]], 1)
        return px, w

    def linear_depth(self, window_depth: np.ndarray) -> np.ndarray:
        """View-space depth in metres of a depth buffer in [0, 1]; 0 where nothing was
        drawn (depth 1), like a depth sensor's 'no reading'."""
        d = np.asarray(window_depth, np.float64)
        n, f = self.near, self.far
        z_ndc = 2.0 * d - 1.0
        lin = 2.0 * n * f / (f + n - z_ndc * (f - n))
        return np.where(d >= 1.0, 0.0, lin).astype(np.float32)

    def with_size(self, size) -> Camera:
        return replace(self, size=tuple(size))


# -- controls ------------------------------------------------------------------------


@dataclass
class OrbitControls:
    """Orbit around a target: left drag turns, right drag pans, wheel zooms.

    yaw: radians about +Y (0 looks from +Z towards the target); pitch: radians above
    the horizon; distance: metres from the target.
    """

    target: np.ndarray
    distance: float = 6.0
    yaw: float = 0.0
    pitch: float = 0.25
    turn_speed: float = 0.005      # radians per pixel dragged
    zoom_step: float = 0.9         # distance factor per wheel step

    def __post_init__(self):
        self.target = np.asarray(self.target, np.float64).copy()

    def update(self, inp, dt: float = 0.0) -> None:
        """Apply one frame of input (an :class:`runtime.gl.InputState`)."""
        dx, dy = inp.mouse_delta[0]
        self.yaw -= dx * self.turn_speed
        self.pitch = float(np.clip(self.pitch + dy * self.turn_speed, -1.5, 1.5))
        if inp.scroll:
            self.distance = float(np.clip(self.distance * self.zoom_step ** inp.scroll, 0.3, 1000.0))
        px, py = inp.mouse_delta[1]
        if px or py:
            cam = self.camera()
            right = np.cross(cam.forward, [0.0, 1.0, 0.0])
            right /= max(np.linalg.norm(right), 1e-9)
            scale = self.distance * 0.0015
            self.target = self.target - right * px * scale + np.array([0.0, 1.0, 0.0]) * py * scale

    def camera(self, size=(640, 480), fov_y: float = math.radians(45.0)) -> Camera:
        cp = math.cos(self.pitch)
        offset = self.distance * np.array([cp * math.sin(self.yaw), math.sin(self.pitch),
                                           cp * math.cos(self.yaw)])
        return Camera(eye=tuple(self.target + offset), target=tuple(self.target), fov_y=fov_y,
                      size=size, near=max(0.05, self.distance * 0.01))


@dataclass
class FlyControls:
    """First-person flight: WASD moves, Q/E down/up, shift runs, left drag looks."""

    position: np.ndarray
    yaw: float = math.pi          # looking towards -Z
    pitch: float = 0.0
    speed: float = 3.0            # metres per second
    turn_speed: float = 0.004

    def __post_init__(self):
        self.position = np.asarray(self.position, np.float64).copy()

    def _forward(self) -> np.ndarray:
        cp = math.cos(self.pitch)
        return np.array([cp * math.sin(self.yaw), math.sin(self.pitch), cp * math.cos(self.yaw)])

    def update(self, inp, dt: float) -> None:
        dx, dy = inp.mouse_delta[0]
        self.yaw -= dx * self.turn_speed
        self.pitch = float(np.clip(self.pitch - dy * self.turn_speed, -1.5, 1.5))
        f = self._forward()
        right = np.cross(f, [0.0, 1.0, 0.0])
        right /= max(np.linalg.norm(right), 1e-9)
        move = np.zeros(3)
        keys = inp.keys
        move += f * (("w" in keys) - ("s" in keys))
        move += right * (("d" in keys) - ("a" in keys))
        move[1] += ("e" in keys) - ("q" in keys)
        speed = self.speed * (3.0 if "shift" in keys else 1.0)
        self.position = self.position + move * speed * dt

    def camera(self, size=(640, 480), fov_y: float = math.radians(45.0)) -> Camera:
        return Camera(eye=tuple(self.position), target=tuple(self.position + self._forward()),
                      fov_y=fov_y, size=size)
