"""A simulated Kinect v1 on its tilt motor, rendered headless with moderngl.

The sensor stands on the +Z side of the turning axis looking towards -Z, at
``sensor_distance`` from the axis and ``sensor_height`` above the floor (defaults 1.2 m
and 1.0 m: a 1.75 m subject's front is then about 1 m away and the +-27 degree sweep
on top of the 45 degree vertical field of view covers head to feet). Each frame is two
render passes: the projector's depth map (the IR projector sits ``baseline`` = 7.5 cm
along the camera's +x axis), then the camera's depth, surface angle, projector
visibility and lit colour; :func:`capture.noise.kinect_noise` turns the clean depth
into Kinect v1 output (axial and lateral noise, 1/8-pixel disparity quantisation,
missing data at grazing angles, in the projector's shadow and outside 0.5-4 m).

The scene: the subject, a floor (y = 0, tiled), a back wall and a box standing off to
the side, both outside the capture cylinder but inside the sensor's range.

The tilt motor moves at ``tilt_speed`` (default 15 degrees/s: an assumption within the
15-20 degrees/s people report for the model 1414; a full -27..+27 sweep takes 3.6 s)
towards the commanded angle, clamped to +-27 degrees (requests beyond +-31 degrees are
an error, as in libfreenect). The angle is held relative to gravity, so camera pitch =
tilt. The head pivots ``pivot_height`` below the optical centre, so tilting also moves
the camera a little. The accelerometer reports gravity in the camera frame with
``accel_noise`` (1 degree) of directional noise; the reported tilt is quantised to half
degrees like the device's. Time is virtual: frames are 1/fps apart, nothing sleeps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from . import noise as kn
from .motor import TiltRangeError
from .recording import Frame, Intrinsics
from .subjects import KEY_POSES, PerturbationSettings, Subject, SubjectPose, key_poses, vertex_normals

#: Kinect v1 depth camera at 640x480 (fx = fy = 580 px: 57.8 x 44.9 degrees).
KINECT_V1_INTRINSICS = Intrinsics(640, 480, 580.0, 580.0, 319.5, 239.5)
TILT_LIMIT = math.radians(27.0)
TILT_HARD_LIMIT = math.radians(31.0)


def check_tilt(angle: float, limit: float = TILT_LIMIT) -> tuple[float, bool]:
    """``angle`` clamped to +-``limit`` radians and whether it was clamped; raises
    TiltRangeError beyond +-31 degrees (the device's hard limit) or when not finite."""
    if not math.isfinite(angle):
        raise TiltRangeError(f"tilt {angle!r}: not a number")
    if abs(angle) > TILT_HARD_LIMIT + 1e-9:
        raise TiltRangeError(f"tilt {math.degrees(angle):.1f} degrees is beyond the motor's +-31 degree "
                             f"range (it moves within +-{math.degrees(limit):.0f})")
    clamped = max(-limit, min(limit, angle))
    return clamped, clamped != angle


@dataclass(frozen=True)
class SceneSettings:
    """The room around the subject (metres, world frame).

    floor: a tiled floor at y = 0 (extent ``floor_size`` square around the axis).
    wall_z: a back wall at this z (behind the subject; None for none), ``wall_height`` tall.
    box: (x, z, width, height, depth) of a box on the floor, or None.
    ceiling: a ceiling at this height, or None.
    """

    floor: bool = True
    floor_size: float = 7.0
    wall_z: float | None = -1.9
    wall_height: float = 2.6
    box: tuple[float, float, float, float, float] | None = (0.95, -0.9, 0.5, 0.75, 0.45)
    ceiling: float | None = None

    def to_json(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class KinectSimSettings:
    """The simulated sensor, its placement and its motor (radians, metres, seconds).

    width, height: image size; the focal length scales from 580 px at 640 wide.
    fps: frame rate of the stream (30).
    baseline: projector offset along camera +x (7.5 cm).
    sensor_distance, sensor_height: optical centre at tilt 0 (z and y of the world).
    pivot_height: the tilt axis lies this far below the optical centre.
    tilt_speed: motor speed, rad/s (15 degrees/s); tilt_limit: +-27 degrees.
    start_tilt: motor angle when the sensor is created.
    accel_noise: accelerometer direction noise, rad (1 degree).
    turn_time: seconds a subject takes to turn into the next key pose.
    noise: the depth noise model; scene: the room.
    color_noise: Gaussian noise on colour, in 8-bit levels.
    projector_scale: resolution of the projector's depth map relative to the camera's.
    shadow_bias: (metres, fraction of depth) tolerance of the projector visibility test.
    seed: random seed of noise, motor readings and the subject's per-pose changes.
    perturbations: how the subject changes between key poses.
    """

    width: int = 640
    height: int = 480
    fps: float = 30.0
    baseline: float = 0.075
    sensor_distance: float = 1.2
    sensor_height: float = 1.0
    pivot_height: float = 0.035
    tilt_speed: float = math.radians(15.0)
    tilt_limit: float = TILT_LIMIT
    start_tilt: float = 0.0
    accel_noise: float = math.radians(1.0)
    turn_time: float = 2.0
    noise: kn.NoiseSettings = field(default_factory=kn.NoiseSettings)
    scene: SceneSettings = field(default_factory=SceneSettings)
    color_noise: float = 2.0
    projector_scale: float = 1.5
    shadow_bias: tuple[float, float] = (0.004, 0.004)
    seed: int = 0
    perturbations: PerturbationSettings = field(default_factory=PerturbationSettings)

    def __post_init__(self):
        if self.width < 16 or self.height < 16:
            raise ValueError(f"KinectSimSettings: image {self.width}x{self.height} is too small")
        if self.fps <= 0 or self.tilt_speed <= 0:
            raise ValueError(f"KinectSimSettings: fps ({self.fps}) and tilt_speed ({self.tilt_speed}) "
                             f"must be positive")
        if not (0 < self.tilt_limit <= TILT_HARD_LIMIT):
            raise ValueError(f"KinectSimSettings: tilt_limit {math.degrees(self.tilt_limit):.1f} degrees "
                             f"must lie in (0, 31]")

    @classmethod
    def reduced(cls, **kw) -> KinectSimSettings:
        """320x240: a quarter of the pixels, for fast tests."""
        return cls(**({"width": 320, "height": 240} | kw))

    @property
    def intrinsics(self) -> Intrinsics:
        return KINECT_V1_INTRINSICS.scaled(self.width, self.height)

    def to_json(self) -> dict:
        out = {}
        for k in self.__dataclass_fields__:
            v = getattr(self, k)
            out[k] = v.to_json() if hasattr(v, "to_json") else (list(v) if isinstance(v, tuple) else v)
        return out


# --------------------------------------------------------------------------- motor


class SimulatedTiltMotor:
    """Constant-speed tilt motor on a virtual clock (radians, seconds)."""

    def __init__(self, speed: float, limit: float = TILT_LIMIT, angle: float = 0.0, time: float = 0.0):
        self.speed, self.limit = speed, limit
        self._angle0, self._t0 = check_tilt(angle, limit)[0], time
        self._target = self._angle0
        self._clamped = False

    def command(self, angle: float, time: float) -> float:
        """Start moving towards ``angle`` at ``time``; returns the clamped target."""
        target, clamped = check_tilt(angle, self.limit)
        self._angle0, self._t0 = self.angle(time), time
        self._target, self._clamped = target, clamped
        return target

    @property
    def target(self) -> float:
        return self._target

    def angle(self, time: float) -> float:
        dt = max(0.0, time - self._t0)
        gap = self._target - self._angle0
        step = min(abs(gap), self.speed * dt)
        return self._angle0 + math.copysign(step, gap)

    def status(self, time: float) -> str:
        """'moving', 'limit' (stopped at a clamped request) or 'stopped'."""
        if abs(self.angle(time) - self._target) > 1e-12:
            return "moving"
        return "limit" if self._clamped else "stopped"

    def arrival(self) -> float:
        """Virtual time at which the current move ends."""
        return self._t0 + abs(self._target - self._angle0) / self.speed


def camera_to_world(tilt: float, settings: KinectSimSettings = KinectSimSettings()) -> np.ndarray:
    """(4, 4) ground-truth camera pose (OpenCV camera frame to world) at motor ``tilt``."""
    c, s = math.cos(tilt), math.sin(tilt)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    m = np.eye(4)
    m[:3, :3] = rx @ np.diag([1.0, -1.0, -1.0])
    p = settings.pivot_height
    pivot = np.array([0.0, settings.sensor_height - p, settings.sensor_distance])
    m[:3, 3] = pivot + rx @ np.array([0.0, p, 0.0])
    return m


# --------------------------------------------------------------------------- scene meshes


@dataclass(frozen=True, eq=False)
class _Mesh:
    vertices: np.ndarray  # (V, 3)
    normals: np.ndarray   # (V, 3)
    colors: np.ndarray    # (V, 4) uint8
    faces: np.ndarray     # (F, 3)


def _quads(corners: np.ndarray, colors: np.ndarray) -> _Mesh:
    """Flat quads (Q, 4, 3) with one colour each (Q, 3|4)."""
    q = len(corners)
    v = corners.reshape(-1, 3)
    n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 3] - corners[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    normals = np.repeat(n, 4, axis=0)
    col = np.asarray(colors, np.uint8)
    if col.shape[1] == 3:
        col = np.concatenate([col, np.full((q, 1), 255, np.uint8)], 1)
    base = 4 * np.arange(q)[:, None]
    faces = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
    return _Mesh(v, normals, np.repeat(col, 4, axis=0), faces)


def _tiles(origin, du, dv, nu: int, nv: int, rng, palette) -> _Mesh:
    o, du, dv = (np.asarray(x, np.float64) for x in (origin, du, dv))
    iu, iv = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    iu, iv = iu.ravel(), iv.ravel()
    c0 = o + iu[:, None] * du + iv[:, None] * dv
    corners = np.stack([c0, c0 + du, c0 + du + dv, c0 + dv], axis=1)
    pal = np.asarray(palette, np.float64)
    col = pal[(iu + iv) % len(pal)] + rng.uniform(-12, 12, (len(iu), 1))
    return _quads(corners, np.clip(col, 0, 255))


def _merge(meshes: list[_Mesh]) -> _Mesh:
    offs = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return _Mesh(np.concatenate([m.vertices for m in meshes]), np.concatenate([m.normals for m in meshes]),
                 np.concatenate([m.colors for m in meshes]),
                 np.concatenate([m.faces + o for m, o in zip(meshes, offs)]))


def scene_mesh(scene: SceneSettings, seed: int = 0) -> _Mesh | None:
    """The static room: floor, back wall, box (and ceiling)."""
    rng = np.random.default_rng(seed + 7919)
    parts = []
    if scene.floor:
        n = max(1, int(round(scene.floor_size / 0.5)))
        t = scene.floor_size / n
        h = scene.floor_size / 2
        parts.append(_tiles((-h, 0.0, h), (t, 0, 0), (0, 0, -t), n, n, rng,
                            [(150, 140, 128), (110, 104, 96)]))
    if scene.wall_z is not None:
        h = scene.floor_size / 2
        nu, nv = max(1, int(scene.floor_size / 0.6)), max(1, int(scene.wall_height / 0.6))
        parts.append(_tiles((-h, 0.0, scene.wall_z), (scene.floor_size / nu, 0, 0),
                            (0, scene.wall_height / nv, 0), nu, nv, rng,
                            [(210, 200, 180), (190, 185, 170), (170, 120, 90), (200, 205, 190)]))
    if scene.box is not None:
        x, z, w, hgt, d = scene.box
        lo = np.array([x - w / 2, 0.0, z - d / 2])
        hi = np.array([x + w / 2, hgt, z + d / 2])
        bits = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                         [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]])
        c = np.where(bits == 1, hi, lo)
        faces = np.array([[4, 5, 6, 7], [1, 0, 3, 2], [5, 1, 2, 6], [0, 4, 7, 3], [7, 6, 2, 3], [0, 1, 5, 4]])
        parts.append(_quads(c[faces], rng.uniform(60, 200, (6, 3))))
    if scene.ceiling is not None:
        h = scene.floor_size / 2
        t = scene.floor_size / 6
        parts.append(_tiles((-h, scene.ceiling, -h), (0, 0, t), (t, 0, 0), 6, 6, rng,
                            [(235, 235, 230), (220, 220, 215)]))
    return _merge(parts) if parts else None


# --------------------------------------------------------------------------- renderer


def _shader(name: str) -> str:
    return resources.files("capture").joinpath("shaders", name).read_text(encoding="utf-8")


def _clip_matrix(k: Intrinsics | tuple, near: float = 0.05, far: float = 30.0) -> np.ndarray:
    """OpenCV camera coordinates -> GL clip space such that window pixel row v holds
    image row v (no flip on read-back) and pixel centres match OpenCV's."""
    if isinstance(k, Intrinsics):
        w, h, fx, fy, cx, cy = k.width, k.height, k.fx, k.fy, k.cx, k.cy
    else:
        w, h, fx, fy, cx, cy = k
    m = np.zeros((4, 4))
    m[0, 0], m[0, 2] = 2 * fx / w, 2 * (cx + 0.5) / w - 1
    m[1, 1], m[1, 2] = 2 * fy / h, 2 * (cy + 0.5) / h - 1
    m[2, 2], m[2, 3] = (far + near) / (far - near), -2 * far * near / (far - near)
    m[3, 2] = 1.0
    return m


@dataclass(frozen=True, eq=False)
class CleanRender:
    """One noise-free render: depth (H, W) metres (0 = nothing hit), cos_theta (H, W),
    shadow (H, W) bool (projector cannot see the point), color (H, W, 3) uint8."""

    depth: np.ndarray
    cos_theta: np.ndarray
    shadow: np.ndarray
    color: np.ndarray


_VERTEX = np.dtype([("p", "<f4", 3), ("n", "<f4", 3), ("c", "u1", 4)])


class KinectRenderer:
    """Headless (EGL) renderer of the Kinect's two views: projector depth map, then the
    camera's depth / surface angle / projector visibility / colour."""

    def __init__(self, intrinsics: Intrinsics, baseline: float = 0.075, projector_scale: float = 1.5,
                 z_min: float = 0.5, shadow_bias=(0.004, 0.004), ctx=None):
        import moderngl

        self.k = intrinsics
        self.baseline = baseline
        self.shadow_bias = tuple(float(b) for b in shadow_bias)
        try:
            self.ctx = ctx or moderngl.create_standalone_context(require=330, backend="egl")
        except Exception as exc:  # moderngl raises plain Exception when EGL is missing
            raise OSError(f"simulated Kinect: cannot create a headless OpenGL (EGL) context ({exc}); "
                          f"install libegl1 and libgl1-mesa-dri (make system-packages)") from None
        self._own_ctx = ctx is None
        ctx = self.ctx
        self.cam_prog = ctx.program(vertex_shader=_shader("kinect_camera.vert.glsl"),
                                    fragment_shader=_shader("kinect_camera.frag.glsl"))
        self.proj_prog = ctx.program(vertex_shader=_shader("kinect_projector.vert.glsl"),
                                     fragment_shader=_shader("kinect_projector.frag.glsl"))
        w, h = intrinsics.width, intrinsics.height
        self.color_tex = ctx.texture((w, h), 4, dtype="f1")
        self.geom_tex = ctx.texture((w, h), 4, dtype="f4")
        self.cam_fbo = ctx.framebuffer([self.color_tex, self.geom_tex], ctx.depth_renderbuffer((w, h)))
        # Projector map: same orientation, offset by the baseline; wide enough that every
        # camera ray at >= z_min lands inside it.
        s = projector_scale
        pad = int(math.ceil(intrinsics.fx * baseline / z_min)) + 4
        pw, ph = int(round((w + 2 * pad) * s)), int(round((h + 8) * s))
        self.proj_k = (pw, ph, intrinsics.fx * s, intrinsics.fy * s, (intrinsics.cx + pad + 0.5) * s - 0.5,
                       (intrinsics.cy + 4 + 0.5) * s - 0.5)
        self.proj_tex = ctx.texture((pw, ph), 1, dtype="f4")
        self.proj_tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self.proj_fbo = ctx.framebuffer([self.proj_tex], ctx.depth_renderbuffer((pw, ph)))
        self.cam_prog["u_clip"].write(_clip_matrix(intrinsics).T.astype("f4").tobytes())
        self.proj_prog["u_clip"].write(_clip_matrix(self.proj_k).T.astype("f4").tobytes())
        self.cam_prog["u_projector"].value = (baseline, 0.0, 0.0)
        self.cam_prog["u_projector_k"].value = self.proj_k[2:]
        self.cam_prog["u_bias"].value = self.shadow_bias
        self.cam_prog["u_light"].value = (0.35, 0.45, 0.35)
        self.cam_prog["u_projector_depth"].value = 0
        self._objects: dict[str, tuple] = {}

    def set_mesh(self, key: str, vertices, normals, colors, faces, closed: bool = False) -> None:
        """Upload (or replace) a mesh. ``closed``: a closed surface whose faces are
        counter-clockwise seen from outside, drawn with back faces culled."""
        ctx = self.ctx
        data = np.empty(len(vertices), _VERTEX)
        data["p"], data["n"], data["c"] = vertices, normals, colors
        faces = np.ascontiguousarray(faces, dtype=np.uint32)
        old = self._objects.get(key)
        if old is not None and old[0].size == data.nbytes and old[1].size == faces.nbytes:
            old[0].write(data.tobytes())
            old[1].write(faces.tobytes())
            self._objects[key] = old[:5] + (closed,)
            return
        self.remove(key)
        vbo = ctx.buffer(data.tobytes())
        ibo = ctx.buffer(faces.tobytes())
        cam = ctx.vertex_array(self.cam_prog, [(vbo, "3f 3f 4f1", "in_position", "in_normal", "in_color")],
                               index_buffer=ibo, index_element_size=4)
        proj = ctx.vertex_array(self.proj_prog, [(vbo, "3f 16x", "in_position")], index_buffer=ibo,
                                index_element_size=4)
        self._objects[key] = (vbo, ibo, cam, proj, len(faces) * 3, closed)

    def remove(self, key: str) -> None:
        old = self._objects.pop(key, None)
        if old is not None:
            for o in old[:4]:
                o.release()

    def render(self, camera_to_world: np.ndarray) -> CleanRender:
        world_to_cam = np.linalg.inv(np.asarray(camera_to_world, np.float64))
        world_to_proj = world_to_cam.copy()
        world_to_proj[0, 3] -= self.baseline
        key = world_to_cam[:3, :3] @ np.array([0.25, 1.0, 0.6]) / np.linalg.norm([0.25, 1.0, 0.6])
        ctx = self.ctx
        ctx.enable(ctx.DEPTH_TEST)
        # The clip matrix maps image rows downwards, which mirrors the winding on screen:
        # outward (counter-clockwise) faces appear clockwise.
        ctx.front_face = "cw"
        self.proj_fbo.use()
        self.proj_fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.proj_prog["u_world_to_view"].write(world_to_proj.T.astype("f4").tobytes())
        self._draw(3)
        self.cam_fbo.use()
        self.cam_fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.cam_prog["u_world_to_view"].write(world_to_cam.T.astype("f4").tobytes())
        self.cam_prog["u_key_light"].value = tuple(float(x) for x in key)
        self.proj_tex.use(0)
        self._draw(2)
        w, h = self.k.width, self.k.height
        geom = np.frombuffer(self.geom_tex.read(), np.float32).reshape(h, w, 4)
        color = np.frombuffer(self.color_tex.read(), np.uint8).reshape(h, w, 4)[..., :3].copy()
        hit = geom[..., 3] > 0.5
        depth = np.where(hit, geom[..., 0], 0.0).astype(np.float32)
        bg = ~hit
        color[bg] = (12, 12, 14)
        return CleanRender(depth, np.where(hit, geom[..., 1], 0.0), hit & (geom[..., 2] > 0.5), color)

    def _draw(self, which: int) -> None:
        ctx = self.ctx
        for obj in self._objects.values():
            if obj[5]:
                ctx.enable(ctx.CULL_FACE)
            else:
                ctx.disable(ctx.CULL_FACE)
            obj[which].render(vertices=obj[4])
        ctx.disable(ctx.CULL_FACE)

    def close(self) -> None:
        for key in list(self._objects):
            self.remove(key)
        if self._own_ctx and self.ctx is not None:
            self.ctx.release()
        self.ctx = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --------------------------------------------------------------------------- the sensor


class SimulatedKinect:
    """A Kinect v1 looking at a virtual subject: implements the capture session's
    sensor protocol (:class:`capture.session.Sensor`).

    subject: what stands on the turning axis.
    poses: ground-truth :class:`SubjectPose` per key pose (default
        :func:`capture.subjects.key_poses` drawn from ``settings.seed``).
    """

    kind = "simulated-kinect-v1"
    has_motor = True

    def __init__(self, subject: Subject, settings: KinectSimSettings = KinectSimSettings(),
                 poses: dict[str, SubjectPose] | None = None):
        self.subject = subject
        self.settings = settings
        self.intrinsics = settings.intrinsics
        self.poses = dict(poses) if poses is not None else key_poses(subject, settings.seed,
                                                                      settings.perturbations, KEY_POSES)
        self.rng = np.random.default_rng(settings.seed)
        self.time = 0.0
        self.motor = SimulatedTiltMotor(settings.tilt_speed, settings.tilt_limit, settings.start_tilt)
        self.renderer = KinectRenderer(self.intrinsics, settings.baseline, settings.projector_scale,
                                       settings.noise.z_min, settings.shadow_bias)
        room = scene_mesh(settings.scene, settings.seed)
        if room is not None:
            self.renderer.set_mesh("scene", room.vertices, room.normals, room.colors, room.faces)
        self.pose_label: str | None = None
        self._frame_index = 0
        self.set_subject_pose(self.poses.get(KEY_POSES[0], SubjectPose("front")))

    # -- protocol ---------------------------------------------------------------

    @property
    def name(self) -> str:
        return f"simulated Kinect v1 ({self.intrinsics.width}x{self.intrinsics.height})"

    def describe(self) -> dict:
        return {"kind": self.kind, "name": self.name, "settings": self.settings.to_json(),
                "subject": self.subject.describe(), "intrinsics": self.intrinsics.to_json()}

    def begin_pose(self, label: str) -> None:
        """The subject turns into key pose ``label`` (taking ``turn_time`` seconds)."""
        if label not in self.poses:
            raise ValueError(f"simulated Kinect: no ground truth for pose {label!r} "
                             f"(have {', '.join(self.poses)})")
        if self.pose_label is not None:
            self.time += self.settings.turn_time
        self.pose_label = label
        self.set_subject_pose(self.poses[label])

    def ground_truth(self, label: str) -> dict:
        return {"subject_pose": self.poses[label].to_json(self.subject.skeleton.names
                                                          if self.subject.rigged else None),
                "subject": self.subject.name}

    def set_tilt(self, angle: float) -> float:
        """Command the motor (radians, positive up); returns the clamped target."""
        return self.motor.command(angle, self.time)

    @property
    def tilt(self) -> float:
        """Reported tilt (radians), quantised to half degrees like the device."""
        return _half_degrees(self.motor.angle(self.time))

    @property
    def true_tilt(self) -> float:
        return self.motor.angle(self.time)

    @property
    def accel(self) -> np.ndarray:
        """Measured gravity in the camera frame (m/s^2), with noise."""
        g = kn.gravity_in_camera(self.motor.angle(self.time))
        return kn.accelerometer_noise(g, self.settings.accel_noise, self.rng)

    @property
    def motor_status(self) -> str:
        return self.motor.status(self.time)

    def frames(self, interval: float | None = None):
        """Frames on the virtual clock, for ever: every ``1/fps`` seconds, or, with
        ``interval``, the first frame of the 30 Hz stream at or after each due time
        ``k * interval`` (so 20 frames/s on average for 0.05 s)."""
        period = 1.0 / self.settings.fps
        start = self.time
        k = 0
        while True:
            k += 1
            if interval is None or interval <= period:
                self.time = start + k * period
            else:
                due = start + k * interval
                self.time = max(self.time + period, math.ceil(due / period - 1e-9) * period)
            yield self.capture()

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- simulation ---------------------------------------------------------------

    def set_subject_pose(self, pose: SubjectPose) -> None:
        v = self.subject.posed_vertices(pose)
        n = vertex_normals(v, self.subject.faces)
        self.renderer.set_mesh("subject", v, n, self.subject.colors, self.subject.faces,
                               closed=self.subject.closed)
        self.subject_pose = pose

    def camera_to_world(self, tilt: float | None = None) -> np.ndarray:
        return camera_to_world(self.motor.angle(self.time) if tilt is None else tilt, self.settings)

    def render_clean(self, camera_to_world: np.ndarray | None = None) -> CleanRender:
        """Noise-free render from ``camera_to_world`` (default: the current motor pose)."""
        return self.renderer.render(self.camera_to_world() if camera_to_world is None else camera_to_world)

    def capture(self) -> Frame:
        """One noisy frame at the current virtual time."""
        tilt = self.motor.angle(self.time)
        c2w = camera_to_world(tilt, self.settings)
        clean = self.renderer.render(c2w)
        depth = kn.kinect_noise(clean.depth, clean.cos_theta, clean.shadow, self.rng, self.settings.noise)
        color = clean.color
        if self.settings.color_noise > 0:
            sigma = np.float32(self.settings.color_noise)
            n = self.rng.standard_normal(color.shape, dtype=np.float32) * sigma
            color = np.clip(np.rint(color + n), 0, 255).astype(np.uint8)
        accel = kn.accelerometer_noise(kn.gravity_in_camera(tilt), self.settings.accel_noise, self.rng)
        frame = Frame(depth, color, self.time, _half_degrees(tilt), accel, self.pose_label,
                      self._frame_index, c2w)
        self._frame_index += 1
        return frame


def _half_degrees(angle: float) -> float:
    return math.radians(round(math.degrees(angle) * 2) / 2)
