"""Super-resolution range scan per key pose (issue 5 item 5; the seed method's section 3.1).

While the person holds a key pose the sensor sweeps up and down on its tilt motor and
records ~200 depth + colour frames. :func:`fuse_pose` turns them into one 2.5D range
scan (:class:`capture.scan.RangeScan`) seen from the pose's *reference camera* at a higher
resolution than the input:

1. **Initial camera pose per frame** from the motor and the accelerometer
   (:func:`prior_poses`). The camera pivots about a horizontal axis ``pivot_height``
   below its optical centre (:class:`SensorRig`); its pitch is the inverse-variance
   mean of the reported tilt (half-degree steps: sigma 0.5/sqrt(12) degrees) and the
   pitch of the measured gravity (1 degree); the base's roll is the mean roll of gravity
   over the pose. Poses are camera-to-*mount*: the mount frame is the level camera at
   tilt 0 (OpenCV axes, y along gravity), which is also the reference camera.
2. **Frame-to-model ICP** (point-to-plane, Gauss-Newton on a 6-DOF twist with the prior
   pose as a Gaussian prior: the motor only pitches, so roll, yaw and position are held
   to 0.05 degrees and 1 mm, the pitch to its readings' sigma) with projective data
   association against a running model: a surfel map in a wide-angle version of the
   reference camera (weighted mean point and normal per pixel of the frames so far).
   The camera barely moves (a few centimetres about the pivot), so every frame sees the
   model from almost the reference viewpoint: projective association is exact enough
   and needs no k-d tree (about 1 ms an iteration). The model's frame is the first
   frame's prior; at the end everything moves by the information-weighted mean of the
   ICP corrections, so the scan rests on all frames' priors (with the accelerometer
   alone, 1 degree of noise per frame: 0.85 degrees mean prior error, 0.37 after ICP
   on 12 frames; with the motor's tilt the prior is already within 0.02 degrees and ICP
   keeps it there).
3. **TSDF integration** (Open3D tensor ``VoxelBlockGrid``, 4 mm voxels, truncation 3
   voxels, block resolution 8) of each frame's depth after cropping it to the capture
   range (0.5-2.2 m along the ray, 0.6 m around the turning axis) and dropping flying
   pixels (:func:`remove_speckles`). Measured here (benchmarks/bench_capture.py
   ``--tsdf``): the legacy ``pipelines.integration.ScalableTSDFVolume`` of the
   open3d-cpu 0.20 wheel integrates *nothing* (3-4 ms per frame, but its point cloud and
   mesh are empty, even for a flat synthetic frame, while the legacy
   ``UniformTSDFVolume`` works on the same image), so the REFERENCES figure of ~5 ms is
   a no-op; the tensor grid takes 13-25 ms per cropped 640x480 frame on this shared
   2-core machine (54-120 ms with block resolution 16 and no crop, 118 ms as measured
   in REFERENCES). Its own ``ray_cast`` is slow on the CPU (19 ms at 160x120, 90 ms at
   640x480), so step 4 ray-casts the extracted mesh instead.
4. **The super-resolution scan**: the TSDF's zero level set (marching cubes) is
   ray-cast with Open3D's Embree ``RaycastingScene`` from the reference camera with
   intrinsics scaled by ``upsample`` (2: 1160 px focal length for a 640x480 Kinect) over
   all the rows the fused surface covers (the sweep covers about 100 degrees
   vertically, so the image is taller than the input: about 1280 x 2200): depth along
   the optical axis, normals interpolated from the TSDF's vertex normals, mask.
5. **Colour**: the fused surface's vertices are projected into ``color_frames`` frames
   spread over the sweep; a frame contributes where it sees the vertex (its own depth
   agrees within ``visibility_tolerance``), weighted by the cosine of the viewing angle
   squared and by the distance from the frame's depth edges (colour at silhouettes is
   unreliable); vertices no frame saw take the nearest seen vertex's colour; the scan's
   pixels interpolate the vertex colours.

The fused scan is better than one frame (tests/test_fusion.py, reduced 320x240 sensor,
12 frames): the floor's noise drops from 4.8 to 2.1 mm sigma, holes inside the
silhouette (shadow, dropouts) from 0.28 % to 0.04 %, and it has 7x the frame's valid
pixels on the subject (the whole body at twice the resolution).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from avatars.mesh import vertex_normals

from .recording import Frame, Intrinsics, Recording, RecordingError, describe_frame, validate_depth
from .scan import Intrinsics as ScanIntrinsics
from .scan import RangeScan, depth_normals

GRAVITY = 9.80665


class FusionError(ValueError):
    """A key pose cannot be fused (no frames, nothing in the capture range, ...)."""


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class FusionSettings:
    """How the frames of one key pose become a super-resolution scan (metres, radians).

    voxel: TSDF voxel size (4 mm; the issue asks for 4 mm or finer).
    trunc_voxels: TSDF truncation in voxels (3: +-12 mm, about 4 sigma of the Kinect's
        axial noise at 1.2 m; the integration's cost grows with it: 4 voxels cost a third
        more).
    block_resolution: voxels per side of a TSDF block (8: twice as fast as 16 here).
    block_count: initial capacity of the block hash map (it grows when needed).
    min_weight: marching cubes keeps voxels observed by at least this many frames
        (a frame adds weight 1): drops outliers seen once.
    depth_min, depth_max: the capture range along the optical axis; readings outside
        it are not used (0.5 m: the Kinect's near limit; 2.2 m: the far side of a 0.7 m
        cylinder around an axis 1.2 m away, with room).
    capture_radius: readings farther than this from the turning axis (a vertical line
        ``SensorRig.distance`` in front of the sensor) are not used (0.6 m, the ground
        removal's capture cylinder; the floor inside it is most of what is integrated
        besides the person).
    upsample: resolution of the output scan relative to the input (2: 2x2 pixels per
        input pixel).
    frame_step: use every ``frame_step``-th frame (1 = all).
    speckle_window, speckle_support: after the crop to the capture range, a reading is
        dropped as a flying pixel when fewer than ``speckle_support`` of the pixels in the
        ``speckle_window`` square around it have a reading (:func:`remove_speckles`).
    icp: refine each frame's pose by frame-to-model ICP (else the prior is used).
    icp_stride: ICP uses every ``icp_stride``-th pixel in each direction.
    icp_iterations: Gauss-Newton iterations at most per frame.
    icp_max_distance: (first, last) correspondence gate in metres, shrinking linearly.
    icp_sigma: standard deviation of a point-to-plane residual (3 mm), which weighs
        the data against the prior; icp_huber: Huber threshold in sigmas.
    icp_min_correspondences: fewer than this and the frame keeps its prior pose.
    icp_tolerance_rad, icp_tolerance_m: a frame's ICP stops when a step moves it less
        than these (0.001 degrees, 0.02 mm).
    model_scale: resolution of the ICP model map relative to the input (0.5).
    model_max_weight: the model map's running mean forgets with this horizon (frames).
    model_tolerance: a frame point updates a model pixel when their depths agree within
        this (metres); else the model keeps what it had.
    tilt_sigma: standard deviation of the reported motor tilt (half-degree steps:
        0.5/sqrt(12) degrees); accel_sigma: of the accelerometer's direction (1 degree).
    prior_sigma_rotation: of the prior's roll and yaw (0.3 degrees) ...
    prior_sigma_translation: ... and of its position (3 mm).
    color_frames: frames sampled for colour, spread evenly over the pose (12).
    visibility_tolerance: a frame sees a scan point when its depth there agrees within
        this plus 1 % of the depth (metres).
    color_edge_px: colour weight ramps up over this many pixels from a frame's depth
        edges (silhouettes, jumps over ``edge_jump`` metres) (6 px).
    edge_jump: a depth step larger than this between neighbouring pixels is an edge.
    threads: threads that decode images while the previous frame is fused.
    progress: show a progress bar (tqdm) per pose on stderr.
    """

    voxel: float = 0.004
    trunc_voxels: float = 3.0
    block_resolution: int = 8
    block_count: int = 20000
    min_weight: float = 2.0
    depth_min: float = 0.5
    depth_max: float = 2.2
    capture_radius: float = 0.6
    upsample: float = 2.0
    frame_step: int = 1
    speckle_window: int = 5
    speckle_support: float = 0.35
    icp: bool = True
    icp_stride: int = 8
    icp_iterations: int = 5
    icp_max_distance: tuple[float, float] = (0.03, 0.01)
    icp_sigma: float = 0.01
    icp_huber: float = 2.0
    icp_min_correspondences: int = 200
    icp_tolerance_rad: float = 2e-5
    icp_tolerance_m: float = 2e-5
    model_scale: float = 0.5
    model_max_weight: float = 30.0
    model_tolerance: float = 0.02
    tilt_sigma: float = math.radians(0.5) / math.sqrt(12.0)
    accel_sigma: float = math.radians(1.0)
    prior_sigma_rotation: float = math.radians(0.05)
    prior_sigma_translation: float = 0.001
    color_frames: int = 12
    visibility_tolerance: float = 0.015
    color_edge_px: float = 6.0
    edge_jump: float = 0.03
    threads: int = 2
    progress: bool = True

    def __post_init__(self):
        positive = ("voxel", "trunc_voxels", "depth_min", "depth_max", "capture_radius", "upsample",
                    "icp_sigma", "icp_huber", "model_scale", "model_max_weight", "model_tolerance",
                    "tilt_sigma", "accel_sigma", "prior_sigma_rotation", "prior_sigma_translation",
                    "visibility_tolerance", "edge_jump")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise FusionError(f"fusion settings: {name} must be a positive number, got {v!r}")
        if not self.depth_min < self.depth_max:
            raise FusionError(f"fusion settings: depth_min {self.depth_min} must be below depth_max "
                              f"{self.depth_max}")
        for name in ("frame_step", "icp_stride", "icp_iterations", "block_resolution", "color_frames",
                     "threads"):
            if int(getattr(self, name)) < 1:
                raise FusionError(f"fusion settings: {name} must be >= 1, got {getattr(self, name)}")
        a, b = self.icp_max_distance
        if not (a >= b > 0):
            raise FusionError(f"fusion settings: icp_max_distance needs first >= last > 0, got ({a}, {b})")

    @property
    def sdf_trunc(self) -> float:
        return self.voxel * self.trunc_voxels

    @classmethod
    def fast(cls, **kw) -> FusionSettings:
        """A reduced configuration for tests (8-16 frames of a 320x240 sensor): ICP on every
        2nd pixel, voxels seen once kept (few frames), truncation 4 voxels (the reduced
        sensor's noise is twice as wide in metres: with 3, the reduced CI reconstruction's
        error grows from 4.8 to 6.1 mm mean), 8 colour frames, no progress bar."""
        return cls(**({"min_weight": 1.0, "icp_stride": 2, "trunc_voxels": 4.0, "color_frames": 8,
                       "progress": False} | kw))

    def to_json(self) -> dict:
        out = {k: getattr(self, k) for k in self.__dataclass_fields__}
        out["icp_max_distance"] = list(self.icp_max_distance)
        return out


@dataclass(frozen=True)
class SensorRig:
    """Where the sensor stands in the capture's world frame and how it pivots.

    height: optical centre above the floor at tilt 0 (metres).
    distance: horizontal distance from the optical centre to the turning axis; the
        sensor looks along world -z from z = ``distance`` at tilt 0, so the axis is the
        world y axis.
    pivot_height: the tilt axis lies this far below the optical centre (Kinect v1:
        about 3.5 cm).
    measured: whether the session recorded this placement (a simulated sensor) rather
        than the defaults standing in for an unknown one (ground removal then levels the
        floor; the turning axis is assumed ``distance`` in front of the sensor).
    """

    height: float = 1.0
    distance: float = 1.2
    pivot_height: float = 0.035
    measured: bool = False

    def __post_init__(self):
        for name in ("height", "distance"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise FusionError(f"sensor rig: {name} must be > 0, got {v}")
        if not (math.isfinite(self.pivot_height) and abs(self.pivot_height) < 0.5):
            raise FusionError(f"sensor rig: pivot_height {self.pivot_height} m is not plausible")

    @classmethod
    def from_sensor(cls, sensor: dict | None, **overrides) -> SensorRig:
        """The rig of a session's sensor description (``session.json``'s ``sensor``): a
        simulated Kinect records ``settings.sensor_height``, ``sensor_distance`` and
        ``pivot_height``; others get the defaults. ``overrides`` (not None) win."""
        s = (sensor or {}).get("settings") or {}
        kw = {}
        measured = False
        for key, name in (("sensor_height", "height"), ("sensor_distance", "distance"),
                          ("pivot_height", "pivot_height")):
            if isinstance(s.get(key), (int, float)):
                kw[name] = float(s[key])
                measured = True
        given = {k: v for k, v in overrides.items() if v is not None}
        kw.update(given)
        return cls(**kw, measured=measured and not given)

    @property
    def mount_to_world(self) -> np.ndarray:
        """(4, 4) the reference (level, tilt 0) camera's pose in the world."""
        m = np.eye(4)
        m[:3, :3] = np.diag([1.0, -1.0, -1.0])
        m[:3, 3] = (0.0, self.height, self.distance)
        return m

    def camera_to_mount(self, pitch, roll=0.0) -> np.ndarray:
        """(N, 4, 4) camera-to-mount poses for pitches (radians, positive up) and a base
        roll: ``Rz(roll) T(pivot) Rx(pitch) T(-pivot)`` in OpenCV axes (the pivot is
        ``pivot_height`` below the optical centre, i.e. at +y)."""
        t = np.atleast_1d(np.asarray(pitch, np.float64))
        c, s = np.cos(t), np.sin(t)
        n = len(t)
        rx = np.zeros((n, 3, 3))
        rx[:, 0, 0] = 1.0
        rx[:, 1, 1], rx[:, 1, 2], rx[:, 2, 1], rx[:, 2, 2] = c, -s, s, c
        p = np.array([0.0, self.pivot_height, 0.0])
        cr, sr = math.cos(roll), math.sin(roll)
        rz = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
        out = np.tile(np.eye(4), (n, 1, 1))
        out[:, :3, :3] = rz @ rx
        out[:, :3, 3] = (rz @ (p - rx @ p).T).T
        return out

    def axis_in_mount(self) -> tuple[float, float]:
        """(x, z) of the (vertical) turning axis in the mount frame."""
        return 0.0, self.distance

    def to_json(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


# --------------------------------------------------------------------------- results


@dataclass(frozen=True, eq=False)
class FusionResult:
    """One fused key pose.

    scan: the super-resolution RangeScan (name = the pose label; pose = the reference
        camera's camera-to-world, :attr:`SensorRig.mount_to_world`; depth, colour,
        normals, mask).
    frame_indices: (N,) the frames fused (indices within the pose).
    prior_poses, camera_poses: (N, 4, 4) camera-to-mount poses before and after ICP.
    true_poses: (N, 4, 4) ground-truth camera-to-mount poses (simulated sessions), or None.
    icp_correspondences, icp_rms: (N,) per frame (0 / NaN for frames without ICP).
    color_weight: (H, W) float32 total colour weight per scan pixel (0: colour filled in
        from the nearest pixel that was seen).
    mesh_vertices: vertices of the TSDF's zero level set.
    timings: seconds per step (load, icp, integrate, extract, raycast, colour).
    settings, rig: what was used.
    """

    scan: RangeScan
    frame_indices: np.ndarray
    prior_poses: np.ndarray
    camera_poses: np.ndarray
    true_poses: np.ndarray | None
    icp_correspondences: np.ndarray
    icp_rms: np.ndarray
    color_weight: np.ndarray
    mesh_vertices: int
    timings: dict
    settings: FusionSettings
    rig: SensorRig
    surface: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    @property
    def frames_used(self) -> int:
        return int(len(self.frame_indices))

    @property
    def wall_s(self) -> float:
        return float(sum(self.timings.values()))

    def pose_errors(self, which: str = "refined") -> tuple[np.ndarray, np.ndarray]:
        """Per-frame (rotation error in radians, position error in metres) of the
        ``"refined"`` or ``"prior"`` poses against the ground truth (simulated sessions)."""
        if self.true_poses is None:
            raise FusionError(f"pose {self.scan.name!r}: the frames carry no ground-truth poses")
        est = self.camera_poses if which == "refined" else self.prior_poses
        d = np.linalg.inv(self.true_poses) @ est
        ang = np.arccos(np.clip((np.trace(d[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1))
        return ang, np.linalg.norm(est[:, :3, 3] - self.true_poses[:, :3, 3], axis=1)

    def summary(self) -> dict:
        """JSON-ready figures for a report."""
        h, w = self.scan.shape
        out = {"frames_used": self.frames_used, "scan_size": [int(w), int(h)],
               "valid_pixels": self.scan.valid_count, "tsdf_mesh_vertices": self.mesh_vertices,
               "icp_mean_correspondences": float(np.mean(self.icp_correspondences)),
               "icp_median_rms_mm": _nan_median(self.icp_rms) * 1000,
               "icp_mean_correction_deg": float(np.degrees(np.mean(_angles(
                   np.linalg.inv(self.prior_poses) @ self.camera_poses)))),
               "timings_s": {k: round(v, 3) for k, v in self.timings.items()}}
        if self.true_poses is not None:
            for which in ("prior", "refined"):
                a, t = self.pose_errors(which)
                out[f"{which}_pose_error_deg"] = float(np.degrees(a.mean()))
                out[f"{which}_pose_error_mm"] = float(t.mean() * 1000)
        return out


def _nan_median(x) -> float:
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if len(x) else float("nan")


def _angles(m: np.ndarray) -> np.ndarray:
    return np.arccos(np.clip((np.trace(m[..., :3, :3], axis1=-2, axis2=-1) - 1) / 2, -1, 1))


# --------------------------------------------------------------------------- prior poses


def prior_pitch_roll(tilts: Sequence[float | None], accels: Sequence, settings: FusionSettings,
                     label: str = "pose") -> tuple[np.ndarray, float]:
    """Per-frame pitch (radians, positive up) and the base roll (radians) from the motor's
    reported tilt and the accelerometer's gravity (camera frame, pointing at the floor).

    Pitch: the inverse-variance mean of the tilt (``tilt_sigma``) and of the gravity's
    pitch ``atan2(-g_z, g_y)`` (``accel_sigma``) where both exist, else whichever exists,
    else 0 (a sensor without a motor or accelerometer: ICP does all the work). Roll: the
    mean over the frames of ``asin(g_x / |g|)`` (the base does not roll while tilting)."""
    n = len(tilts)
    pitch = np.zeros(n)
    have_t = np.array([t is not None for t in tilts])
    t_val = np.array([t if t is not None else 0.0 for t in tilts], np.float64)
    have_a = np.array([a is not None for a in accels])
    g = np.array([np.asarray(a, np.float64) if a is not None else (0.0, GRAVITY, 0.0) for a in accels])
    if g.ndim != 2 or g.shape[1] != 3:
        raise FusionError(f"pose {label!r}: accelerometer readings must be 3-vectors")
    norm = np.linalg.norm(g, axis=1)
    bad = have_a & ~(np.isfinite(norm) & (norm > 0.5 * GRAVITY) & (norm < 2.0 * GRAVITY))
    if np.any(bad):
        k = int(np.flatnonzero(bad)[0])
        raise FusionError(f"{describe_frame(label, k)}: accelerometer reads |g| = {norm[k]:.2f} m/s^2 "
                          f"(expected about {GRAVITY:.2f}): the sensor is moving or the reading is corrupt")
    a_pitch = np.arctan2(-g[:, 2], g[:, 1])   # exact for the rig model Rz(roll) Rx(pitch)
    wt, wa = 1.0 / settings.tilt_sigma ** 2, 1.0 / settings.accel_sigma ** 2
    both = have_t & have_a
    pitch[both] = (wt * t_val[both] + wa * a_pitch[both]) / (wt + wa)
    only_t = have_t & ~have_a
    pitch[only_t] = t_val[only_t]
    only_a = have_a & ~have_t
    pitch[only_a] = a_pitch[only_a]
    roll = float(np.mean(np.arcsin(np.clip(g[have_a, 0] / norm[have_a], -1, 1)))) if have_a.any() else 0.0
    return pitch, roll


def prior_information(tilts: Sequence, accels: Sequence, s: FusionSettings) -> np.ndarray:
    """(N, 6, 6) information of each frame's prior pose, for a left twist (rotation about
    the mount's x (pitch), y, z axes; translation): the pitch's from whichever of tilt and
    accelerometer the frame has (a 10-degree sigma when neither), roll / yaw / position
    from ``prior_sigma_rotation`` / ``prior_sigma_translation`` (the motor only pitches)."""
    sr, st = s.prior_sigma_rotation, s.prior_sigma_translation
    out = np.zeros((len(tilts), 6, 6))
    base = np.array([0.0, 1 / sr ** 2, 1 / sr ** 2, 1 / st ** 2, 1 / st ** 2, 1 / st ** 2])
    for c in range(6):
        out[:, c, c] = base[c]
    has_t = np.array([t is not None for t in tilts], np.float64)
    has_a = np.array([a is not None for a in accels], np.float64)
    pitch = has_t / s.tilt_sigma ** 2 + has_a / s.accel_sigma ** 2
    out[:, 0, 0] = np.where(pitch > 0, pitch, 1.0 / math.radians(10.0) ** 2)
    return out


def _twist(m: np.ndarray) -> np.ndarray:
    """(N, 6) rotation vectors and translations of rigid (N, 4, 4) matrices."""
    from scipy.spatial.transform import Rotation

    return np.concatenate([Rotation.from_matrix(m[:, :3, :3]).as_rotvec(), m[:, :3, 3]], axis=1)


def _anchor(priors: np.ndarray, refined: np.ndarray, infos: np.ndarray) -> np.ndarray:
    """The rigid G with ``refined ~ G @ true`` where ``priors ~ true`` (noisy): the
    information-weighted mean of the corrections ``refined @ inv(prior)`` (small angles)."""
    e = _twist(refined @ np.linalg.inv(priors))
    lam = infos.sum(axis=0)
    mean = np.linalg.solve(lam, np.einsum("nij,nj->i", infos, e))
    g = np.eye(4)
    g[:3, :3] = _rotvec_matrix(mean[:3])
    g[:3, 3] = mean[3:]
    return g


def prior_poses(frames: Sequence[Frame], rig: SensorRig, settings: FusionSettings,
                label: str = "pose") -> np.ndarray:
    """(N, 4, 4) camera-to-mount poses of ``frames`` from their tilt and accelerometer."""
    pitch, roll = prior_pitch_roll([f.tilt for f in frames], [f.accel for f in frames], settings, label)
    return rig.camera_to_mount(pitch, roll)


# --------------------------------------------------------------------------- ICP model


class _ModelMap:
    """A surfel map in a wide-angle pinhole view of the mount frame: per pixel the
    weighted mean point and normal of the frame points that landed there."""

    def __init__(self, fx: float, fy: float, cx: float, cy: float, w: int, h: int, max_weight: float,
                 tolerance: float):
        self.fx, self.fy, self.cx, self.cy, self.w, self.h = fx, fy, cx, cy, w, h
        self.weight = np.zeros(h * w, np.float64)
        self.point = np.zeros((h * w, 3), np.float64)   # weighted mean point
        self.normal = np.zeros((h * w, 3), np.float64)  # unit mean normal
        self._nsum = np.zeros((h * w, 3), np.float64)
        self.max_weight = max_weight
        self.tol = tolerance
        self.empty = True

    def pixel(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        z = x[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.rint(self.fx * x[:, 0] / z + self.cx)
            v = np.rint(self.fy * x[:, 1] / z + self.cy)
        ok = (z > 0.05) & (u >= 0) & (u < self.w) & (v >= 0) & (v < self.h)
        idx = np.where(ok, v * self.w + u, 0).astype(np.int64)
        return idx, ok

    def add(self, x: np.ndarray, n: np.ndarray) -> None:
        """Fold points ``x`` with normals ``n`` (mount frame) into the map: a point
        updates its pixel's running mean when the depths agree within ``tolerance`` (or
        the pixel is empty); the weight saturates at ``max_weight``."""
        idx, ok = self.pixel(x)
        idx, x, n = idx[ok], x[ok], n[ok]
        w = self.weight[idx]
        agree = (w <= 0) | (np.abs(x[:, 2] - self.point[idx, 2]) < self.tol)
        idx, x, n = idx[agree], x[agree], n[agree]
        if len(idx) == 0:
            return
        u, inv = np.unique(idx, return_inverse=True)
        cnt = np.bincount(inv, minlength=len(u)).astype(np.float64)
        sx = np.stack([np.bincount(inv, weights=x[:, c], minlength=len(u)) for c in range(3)], axis=1)
        sn = np.stack([np.bincount(inv, weights=n[:, c], minlength=len(u)) for c in range(3)], axis=1)
        w0 = self.weight[u]
        w1 = w0 + cnt
        self.point[u] = (self.point[u] * w0[:, None] + sx) / w1[:, None]
        keep = np.minimum(w1, self.max_weight) / w1
        self._nsum[u] = (self._nsum[u] + sn) * keep[:, None]
        self.weight[u] = w1 * keep
        nn = self._nsum[u]
        self.normal[u] = nn / np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-12)
        self.empty = False


def _rotvec_matrix(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + k
    return np.eye(3) + math.sin(th) / th * k + (1 - math.cos(th)) / th ** 2 * (k @ k)


def _matrix_rotvec(r: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(r).as_rotvec()


def _icp(points: np.ndarray, normals: np.ndarray, prior: np.ndarray, model: _ModelMap,
         s: FusionSettings, info: np.ndarray) -> tuple[np.ndarray, int, float]:
    """Refine camera-to-mount ``prior`` so the frame's ``points`` / ``normals`` (camera
    frame) fit the model: point-to-plane Gauss-Newton on a left twist (rotation about the
    mount origin, translation) with the prior as a Gaussian (information ``info``, 6x6).
    Returns (pose, correspondences, RMS point-to-plane residual in metres)."""
    t_pose = prior.copy()
    n_corr, rms = 0, float("nan")
    iters = s.icp_iterations
    d0, d1 = s.icp_max_distance
    inv_var = 1.0 / s.icp_sigma ** 2
    for it in range(iters):
        r_m, t_v = t_pose[:3, :3], t_pose[:3, 3]
        x = points @ r_m.T + t_v
        ns = normals @ r_m.T
        idx, ok = model.pixel(x)
        q, nq, wq = model.point[idx], model.normal[idx], model.weight[idx]
        d = x - q
        res = np.einsum("ni,ni->n", d, nq)
        dist = np.linalg.norm(d, axis=1)
        gate = d0 + (d1 - d0) * (it / max(iters - 1, 1))
        ok &= (wq > 0) & (dist < gate) & (np.einsum("ni,ni->n", ns, nq) > 0.6)
        n_corr = int(ok.sum())
        if n_corr < s.icp_min_correspondences:
            return (prior.copy(), 0, float("nan")) if it == 0 else (t_pose, n_corr, rms)
        x, nq, res = x[ok], nq[ok], res[ok]
        a = np.abs(res)
        k = s.icp_huber * s.icp_sigma
        wh = np.where(a <= k, 1.0, k / np.maximum(a, 1e-12))
        jac = np.concatenate([np.cross(x, nq), nq], axis=1)
        h = (jac * (wh * inv_var)[:, None]).T @ jac
        g = jac.T @ (wh * inv_var * res)
        # Deviation from the prior as a left twist: T = exp(e) T0.
        dr = t_pose[:3, :3] @ prior[:3, :3].T
        e = np.concatenate([_matrix_rotvec(dr), t_pose[:3, 3] - dr @ prior[:3, 3]])
        delta = -np.linalg.solve(h + info, g + info @ e)
        rd = _rotvec_matrix(delta[:3])
        upd = np.eye(4)
        upd[:3, :3], upd[:3, 3] = rd, delta[3:]
        t_pose = upd @ t_pose
        rms = float(np.sqrt(np.mean(res ** 2)))
        if np.linalg.norm(delta[:3]) < s.icp_tolerance_rad and np.linalg.norm(delta[3:]) < s.icp_tolerance_m:
            break
    return t_pose, n_corr, rms


# --------------------------------------------------------------------------- helpers


def _scan_intrinsics(k: Intrinsics) -> ScanIntrinsics:
    return ScanIntrinsics(k.fx, k.fy, k.cx, k.cy)


def _subsample(depth: np.ndarray, k: Intrinsics, stride: int) -> tuple[np.ndarray, ScanIntrinsics]:
    """Every ``stride``-th pixel (rows and columns from 0) and its exact intrinsics."""
    d = depth[::stride, ::stride]
    return d, ScanIntrinsics(k.fx / stride, k.fy / stride, k.cx / stride, k.cy / stride)


def _backproject(depth: np.ndarray, k: ScanIntrinsics, valid: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(valid)
    z = depth[v, u].astype(np.float64)
    return np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], axis=1)


def remove_speckles(depth: np.ndarray, s: FusionSettings) -> np.ndarray:
    """``depth`` without its flying pixels: a reading goes when fewer than
    ``speckle_support`` of the ``speckle_window`` square around it have readings (one box
    filter of the valid mask). Kinect frames scatter silhouette readings into empty
    background; integrated over 200 frames they would build a halo around the head."""
    if s.speckle_window <= 1 or s.speckle_support <= 0:
        return depth
    valid = depth > 0
    share = ndimage.uniform_filter(valid.astype(np.float32), s.speckle_window, mode="constant")
    return np.where(valid & (share >= s.speckle_support), depth, np.float32(0)).astype(np.float32)


class _Crop:
    """Zeroes depth outside the capture range and the capture cylinder (vectorised over
    the image with per-pixel ray coefficients)."""

    def __init__(self, k: Intrinsics, s: FusionSettings, rig: SensorRig):
        u = (np.arange(k.width, dtype=np.float32) - k.cx) / k.fx
        v = (np.arange(k.height, dtype=np.float32) - k.cy) / k.fy
        self.rx, self.ry = np.meshgrid(u, v)
        self.s = s
        self.axis = rig.axis_in_mount()

    def __call__(self, depth: np.ndarray, pose: np.ndarray) -> np.ndarray:
        s = self.s
        r, t = pose[:3, :3].astype(np.float32), pose[:3, 3].astype(np.float32)
        z = depth
        xm = z * (r[0, 0] * self.rx + r[0, 1] * self.ry + r[0, 2]) + (t[0] - self.axis[0])
        zm = z * (r[2, 0] * self.rx + r[2, 1] * self.ry + r[2, 2]) + (t[2] - self.axis[1])
        keep = (z >= s.depth_min) & (z <= s.depth_max) & (xm * xm + zm * zm <= s.capture_radius ** 2)
        return np.where(keep, z, np.float32(0)).astype(np.float32)


def _edge_weight(depth: np.ndarray, s: FusionSettings) -> np.ndarray:
    """(H, W) in [0, 1]: 0 on and next to depth edges (silhouettes, holes, jumps over
    ``edge_jump``), ramping to 1 over ``color_edge_px`` pixels (city-block distance)."""
    valid = depth > 0
    edge = ~valid
    jv = np.abs(np.diff(depth, axis=0)) > s.edge_jump
    jh = np.abs(np.diff(depth, axis=1)) > s.edge_jump
    edge[1:] |= jv
    edge[:-1] |= jv
    edge[:, 1:] |= jh
    edge[:, :-1] |= jh
    dist = ndimage.distance_transform_cdt(~edge, metric="taxicab").astype(np.float32)
    return np.clip((dist - 1.0) / s.color_edge_px, 0.0, 1.0)


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    u = np.clip(u, 0, w - 1.001)
    v = np.clip(v, 0, h - 1.001)
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = (u - u0)[:, None], (v - v0)[:, None]
    a = img[v0, u0].astype(np.float32)
    b = img[v0, u0 + 1].astype(np.float32)
    c = img[v0 + 1, u0].astype(np.float32)
    d = img[v0 + 1, u0 + 1].astype(np.float32)
    return (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv


# --------------------------------------------------------------------------- fusion


class _Timer:
    def __init__(self):
        self.t: dict[str, float] = {}

    def add(self, key: str, dt: float) -> None:
        self.t[key] = self.t.get(key, 0.0) + dt


def fuse_pose(frames: Iterable[Frame], intrinsics: Intrinsics, rig: SensorRig = SensorRig(),
              settings: FusionSettings = FusionSettings(), label: str = "pose", *,
              readings: tuple[Sequence, Sequence] | None = None,
              color_indices: Sequence[int] | None = None) -> FusionResult:
    """Fuse the frames of one key pose into a super-resolution range scan (module doc).

    frames: the pose's frames in capture order. A sequence, or any iterable together with
        ``readings`` = (tilts, accelerometer readings) of all its frames in order (the
        base roll comes from all of them before the first frame is fused), so a lazy
        reader can overlap decoding with fusion. Each frame needs depth; colour where
        available, used for the frames whose ``index`` is in ``color_indices`` (default:
        ``color_frames`` indices spread over the pose).
    intrinsics: of the depth images (capture.recording.Intrinsics).
    rig: the sensor's placement and pivot (:class:`SensorRig`).

    Raises RecordingError naming the frame for NaN, negative, all-zero or wrongly sized
    depth, FusionError naming the pose when nothing is left to fuse."""
    s = settings
    timer = _Timer()
    k = intrinsics
    if readings is None:
        frames = list(frames)
        readings = ([f.tilt for f in frames], [f.accel for f in frames])
    tilts, accels = list(readings[0]), list(readings[1])
    n_total = len(tilts)
    if n_total == 0 or len(accels) != n_total:
        raise FusionError(f"pose {label!r}: no frames to fuse" if n_total == 0 else
                          f"pose {label!r}: {n_total} tilt readings but {len(accels)} accelerometer readings")
    pitch_all, roll = prior_pitch_roll(tilts, accels, s, label)
    priors_all = rig.camera_to_mount(pitch_all, roll)
    if color_indices is None:
        color_indices = default_color_indices(n_total, s)
    color_set = set(int(i) for i in color_indices)
    import open3d as o3d

    crop = _Crop(k, s, rig)
    vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight"), attr_dtypes=(o3d.core.float32,) * 2,
                                        attr_channels=((1), (1)), voxel_size=s.voxel,
                                        block_resolution=s.block_resolution, block_count=s.block_count,
                                        device=o3d.core.Device("CPU:0"))
    k_t = o3d.core.Tensor(k.matrix, o3d.core.float64)
    model = _model_map(k, s)
    infos = prior_information(tilts, accels, s)
    bar = None
    if s.progress:
        from tqdm import tqdm

        bar = tqdm(total=n_total, desc=f"fuse {label}", unit="frame", file=sys.stderr, leave=False)
    indices, poses, truths, corr, rmss = [], [], [], [], []
    color_data = []
    in_range_total = 0
    nearest_reading = math.inf
    t_load = time.perf_counter()
    try:
        for j, frame in enumerate(frames):
            timer.add("load", time.perf_counter() - t_load)
            if j >= n_total:
                raise FusionError(f"pose {label!r}: more frames than the {n_total} readings given")
            i = frame.index
            where = describe_frame(label, i)
            depth = validate_depth(frame.depth, where)
            if depth.shape != (k.height, k.width):
                raise RecordingError(f"{where}: depth is {depth.shape[1]}x{depth.shape[0]}, the intrinsics "
                                     f"say {k.width}x{k.height}")
            prior = priors_all[j]
            t0 = time.perf_counter()
            pose = prior
            n_c, rms = 0, float("nan")
            pts, nrm = _icp_points(depth, k, s)
            if s.icp and not model.empty and len(pts) >= s.icp_min_correspondences:
                pose, n_c, rms = _icp(pts, nrm, prior, model, s, infos[j])
            if s.icp and len(pts):
                model.add(pts @ pose[:3, :3].T + pose[:3, 3], nrm @ pose[:3, :3].T)
            t1 = time.perf_counter()
            timer.add("icp", t1 - t0)
            d = remove_speckles(crop(depth, pose), s)
            n_in = int(np.count_nonzero(d))
            in_range_total += n_in
            if n_in == 0:
                pos = depth[depth > 0]
                nearest_reading = min(nearest_reading, float(pos.min()) if len(pos) else math.inf)
            else:
                d_img = o3d.t.geometry.Image(o3d.core.Tensor(d))
                ext = o3d.core.Tensor(np.linalg.inv(pose))
                blocks = vbg.compute_unique_block_coordinates(d_img, k_t, ext, 1.0, s.depth_max,
                                                              s.trunc_voxels)
                vbg.integrate(blocks, d_img, k_t, ext, 1.0, s.depth_max, s.trunc_voxels)
            timer.add("integrate", time.perf_counter() - t1)
            if i in color_set and frame.color is not None:
                if frame.color.shape[:2] != depth.shape:
                    raise RecordingError(f"{where}: colour {frame.color.shape[1]}x{frame.color.shape[0]} "
                                         f"and depth {depth.shape[1]}x{depth.shape[0]} differ in size")
                color_data.append((frame.color, depth, pose))
            indices.append(i)
            poses.append(pose)
            truths.append(frame.camera_to_world)
            corr.append(n_c)
            rmss.append(rms)
            if bar is not None:
                bar.update(1)
            t_load = time.perf_counter()
    finally:
        if bar is not None:
            bar.close()
    if not indices:
        raise FusionError(f"pose {label!r}: no frames to fuse")
    if len(indices) != n_total:
        raise FusionError(f"pose {label!r}: {len(indices)} frames arrived, {n_total} readings were given")
    if in_range_total == 0:
        raise FusionError(f"pose {label!r}: none of its {len(indices)} frames has a depth reading inside "
                          f"the capture range ({s.depth_min:.2f}-{s.depth_max:.2f} m from the sensor, within "
                          f"{s.capture_radius:.2f} m of the turning axis {rig.distance:.2f} m away); nearest "
                          f"reading {nearest_reading:.2f} m: is the subject standing in the capture area?")
    poses_arr = np.array(poses)
    # Frame-to-model ICP keeps the frames consistent with the model, whose frame is the
    # first frame's prior: move everything by the information-weighted mean of the
    # ICP corrections, so the scan rests on all frames' priors, not the first one's.
    anchor = np.linalg.inv(_anchor(priors_all, poses_arr, infos)) if s.icp else np.eye(4)
    poses_arr = anchor @ poses_arr
    color_data = [(c, d, anchor @ p) for c, d, p in color_data]

    t0 = time.perf_counter()
    mesh = vbg.extract_triangle_mesh(s.min_weight)
    verts = mesh.vertex.positions.numpy().astype(np.float64) @ anchor[:3, :3].T + anchor[:3, 3]
    faces = mesh.triangle.indices.numpy().astype(np.int64)
    vnorm = (mesh.vertex.normals.numpy().astype(np.float64) @ anchor[:3, :3].T
             if "normals" in mesh.vertex else None)
    del vbg, mesh
    timer.add("extract", time.perf_counter() - t0)
    if len(faces) == 0:
        raise FusionError(f"pose {label!r}: the fused volume has no surface (readings in range: "
                          f"{in_range_total} over {len(indices)} frames; min_weight {s.min_weight})")
    if vnorm is None or len(vnorm) != len(verts):
        vnorm = vertex_normals(verts, faces)
    t0 = time.perf_counter()
    vcol, vw = _vertex_colours(verts, vnorm, color_data, k, s)
    timer.add("colour", time.perf_counter() - t0)
    t0 = time.perf_counter()
    scan_k, shape = reference_camera(k, s, verts)
    depth, normals, colour, cweight, valid = _raycast(verts, faces, vnorm, vcol, vw, scan_k, shape)
    timer.add("raycast", time.perf_counter() - t0)
    if not valid.any():
        raise FusionError(f"pose {label!r}: the fused surface is not visible from the reference camera")
    scan = RangeScan(depth=depth, intrinsics=scan_k, pose=rig.mount_to_world, colour=colour, normals=normals,
                     mask=valid, name=label)
    true = None
    if all(t is not None for t in truths):
        true = np.linalg.inv(rig.mount_to_world) @ np.array(truths)
    return FusionResult(scan=scan, frame_indices=np.array(indices), prior_poses=priors_all,
                        camera_poses=poses_arr, true_poses=true, icp_correspondences=np.array(corr),
                        icp_rms=np.array(rmss, np.float64), color_weight=cweight, mesh_vertices=len(verts),
                        timings=timer.t, settings=s, rig=rig, surface=(verts, faces))


def default_color_indices(n: int, s: FusionSettings) -> list[int]:
    """``color_frames`` frame indices spread evenly over ``n`` frames."""
    m = min(n, s.color_frames)
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, m)})


def _icp_points(depth: np.ndarray, k: Intrinsics, s: FusionSettings) -> tuple[np.ndarray, np.ndarray]:
    d, ks = _subsample(depth, k, s.icp_stride)
    valid = (d >= s.depth_min) & (d <= s.depth_max)
    n = depth_normals(np.where(valid, d, 0), ks, valid, jump_px=8.0 * s.icp_stride)
    good = valid & (np.linalg.norm(n, axis=-1) > 0.5)
    return _backproject(d, ks, good), n[good].astype(np.float64)


def _model_map(k: Intrinsics, s: FusionSettings) -> _ModelMap:
    """The ICP model's wide view: the input camera scaled by ``model_scale``, tall enough
    for the motor's +-31 degrees plus the field of view (capped at +-75 degrees)."""
    m = s.model_scale
    fx, fy = k.fx * m, k.fy * m
    half = min(math.radians(31.0) + math.atan(k.height / (2 * k.fy)) + math.radians(3), math.radians(75))
    w = max(8, int(round(k.width * m)))
    h = max(8, int(2 * math.ceil(fy * math.tan(half))))
    cx = (k.cx + 0.5) * m - 0.5
    return _ModelMap(fx, fy, cx, h / 2.0 - 0.5, w, h, s.model_max_weight, s.model_tolerance)


def reference_camera(k: Intrinsics, s: FusionSettings, points: np.ndarray,
                     margin: float = 0.04) -> tuple[ScanIntrinsics, tuple[int, int]]:
    """Intrinsics and (H, W) of the super-resolution scan: the input camera at tilt 0
    scaled by ``upsample``, with the rows extended (or cut) to the projection of
    ``points`` (mount frame) plus ``margin`` of their extent."""
    u = s.upsample
    fx, fy = k.fx * u, k.fy * u
    cx = (k.cx + 0.5) * u - 0.5
    cy = (k.cy + 0.5) * u - 0.5
    w = int(round(k.width * u))
    p = points[points[:, 2] > 0.05]
    if len(p) == 0:
        return ScanIntrinsics(fx, fy, cx, cy), (int(round(k.height * u)), w)
    v = fy * p[:, 1] / p[:, 2] + cy
    lo, hi = float(v.min()), float(v.max())
    pad = margin * (hi - lo) + 8
    r0 = int(math.floor(lo - pad))
    r1 = int(math.ceil(hi + pad))
    cap = int(6 * k.height * u)
    if r1 - r0 > cap:
        raise FusionError(f"the fused surface spans {r1 - r0} rows of the reference camera (at most {cap})")
    return ScanIntrinsics(fx, fy, cx, cy - r0), (r1 - r0, w)


def _vertex_colours(v: np.ndarray, n: np.ndarray, color_data: list, k: Intrinsics,
                    s: FusionSettings) -> tuple[np.ndarray, np.ndarray]:
    """Colour (V, 3) float and total weight (V,) of the fused surface's vertices (mount
    frame) from the colour frames (module doc, step 5)."""
    acc = np.zeros((len(v), 3), np.float64)
    wsum = np.zeros(len(v), np.float64)
    for color, depth, pose in color_data:
        inv = np.linalg.inv(pose)
        p = v @ inv[:3, :3].T + inv[:3, 3]
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = k.fx * p[:, 0] / z + k.cx
            vv = k.fy * p[:, 1] / z + k.cy
        sel = np.flatnonzero((z > 0.05) & (u >= 0) & (u <= k.width - 1) & (vv >= 0) & (vv <= k.height - 1))
        ui, vi = np.rint(u[sel]).astype(np.int64), np.rint(vv[sel]).astype(np.int64)
        dz = depth[vi, ui]
        vis = (dz > 0) & (np.abs(dz - z[sel]) < s.visibility_tolerance + 0.01 * z[sel])
        sel, ui, vi = sel[vis], ui[vis], vi[vis]
        if len(sel) == 0:
            continue
        ray = p[sel] / np.linalg.norm(p[sel], axis=1, keepdims=True)
        cos = -np.einsum("ni,ni->n", n[sel] @ inv[:3, :3].T, ray)
        wgt = np.clip(cos, 0, 1) ** 2 * _edge_weight(depth, s)[vi, ui]
        good = wgt > 0
        sel, wgt = sel[good], wgt[good]
        acc[sel] += wgt[:, None] * _bilinear(color, u[sel], vv[sel])
        wsum[sel] += wgt
    col = acc / np.maximum(wsum, 1e-12)[:, None]
    seen = wsum > 0
    if seen.any() and not seen.all():
        from scipy.spatial import cKDTree

        _, j = cKDTree(v[seen]).query(v[~seen], workers=-1)
        col[~seen] = col[seen][j]
    return col, wsum


def _raycast(verts: np.ndarray, faces: np.ndarray, vnorm: np.ndarray, vcol: np.ndarray, vw: np.ndarray,
             k: ScanIntrinsics, shape: tuple[int, int]):
    """Ray-cast a mesh given in the camera frame through ``k`` (Embree): depth along the
    optical axis, camera-facing unit normals and colours interpolated from the vertices
    (barycentric), colour weight and mask."""
    import open3d as o3d

    h, w = shape
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    rx = (np.arange(w, dtype=np.float32) - np.float32(k.cx)) / np.float32(k.fx)
    ry = (np.arange(h, dtype=np.float32) - np.float32(k.cy)) / np.float32(k.fy)
    rays = np.zeros((h, w, 6), np.float32)
    rays[..., 3] = rx[None, :]
    rays[..., 4] = ry[:, None]
    rays[..., 5] = 1.0
    ans = scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)
    del rays
    t = ans["t_hit"].numpy()
    hit = np.isfinite(t)
    depth = np.where(hit, t, 0).astype(np.float32)
    flat = np.flatnonzero(hit.ravel())
    ids = ans["primitive_ids"].numpy().ravel()[flat].astype(np.int64)
    uv = ans["primitive_uvs"].numpy().reshape(-1, 2)[flat]
    tri = faces[ids]
    b1, b2 = uv[:, :1].astype(np.float64), uv[:, 1:].astype(np.float64)
    b0 = 1.0 - b1 - b2
    n = vnorm[tri[:, 0]] * b0 + vnorm[tri[:, 1]] * b1 + vnorm[tri[:, 2]] * b2
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    r, c = np.divmod(flat, w)
    ray = np.stack([rx[c], ry[r], np.ones(len(flat), np.float32)], axis=1)
    n[np.einsum("ni,ni->n", n, ray) > 0] *= -1
    normals = np.zeros((h * w, 3), np.float32)
    normals[flat] = n
    bw = np.concatenate([b0, b1, b2], axis=1)
    col = np.einsum("nk,nkc->nc", bw, vcol[tri])
    colour = np.zeros((h * w, 3), np.float32)
    colour[flat] = col
    cweight = np.zeros(h * w, np.float32)
    cweight[flat] = (bw * vw[tri]).sum(axis=1)
    colour = np.clip(np.rint(colour), 0, 255).astype(np.uint8).reshape(h, w, 3)
    return depth, normals.reshape(h, w, 3), colour, cweight.reshape(h, w), hit


# --------------------------------------------------------------------------- recordings


def fuse_recording(rec: Recording | str, label: str, settings: FusionSettings = FusionSettings(),
                   rig: SensorRig | None = None) -> FusionResult:
    """Fuse key pose ``label`` of a recorded session: its frames are read (depth always,
    colour only for the colour frames) by ``settings.threads`` threads ahead of the fusion.
    ``rig`` defaults to :meth:`SensorRig.from_sensor` of the session's sensor."""
    rec = rec if isinstance(rec, Recording) else Recording(rec)
    records = rec.frame_records(label)[::settings.frame_step]
    if not records:
        raise FusionError(f"{rec.root}: pose {label!r} has no frames")
    rig = rig or SensorRig.from_sensor(rec.sensor)
    n = len(records)
    color_pos = set(default_color_indices(n, settings))
    color_idx = [records[j].index for j in sorted(color_pos)]

    def load(j: int) -> Frame:
        return rec.load(records[j], color=j in color_pos)

    readings = ([r.tilt for r in records], [None if r.accel is None else np.array(r.accel) for r in records])
    return fuse_pose(_prefetch(load, n, settings.threads), rec.intrinsics, rig, settings, label,
                     readings=readings, color_indices=color_idx)


def _prefetch(load: Callable[[int], Frame], n: int, threads: int, ahead: int = 6):
    """Frames ``load(0..n-1)`` in order, decoded by a thread pool up to ``ahead`` early."""
    if threads <= 1:
        for j in range(n):
            yield load(j)
        return
    with ThreadPoolExecutor(threads) as pool:
        futures = {}
        for j in range(min(ahead, n)):
            futures[j] = pool.submit(load, j)
        try:
            for j in range(n):
                nxt = j + ahead
                if nxt < n:
                    futures[nxt] = pool.submit(load, nxt)
                yield futures.pop(j).result()
        finally:
            for f in futures.values():
                f.cancel()


__all__ = ["FusionError", "FusionResult", "FusionSettings", "SensorRig", "default_color_indices", "fuse_pose",
           "fuse_recording", "prior_pitch_roll", "prior_poses", "reference_camera", "remove_speckles"]
