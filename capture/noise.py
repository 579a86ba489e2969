"""The Kinect v1 depth-noise model as pure, vectorised functions.

Every function takes numpy arrays (any shape unless stated) and, where it is random, a
``numpy.random.Generator``; nothing here renders or keeps state. The simulated sensor
(:mod:`capture.kinect_sim`) renders noise-free depth, surface angles and a projector
shadow mask, then calls :func:`kinect_noise`.

Sources (see ../shared/REFERENCES.md, "Kinect v1 (model 1414) as a sensor"):

- Axial noise, Nguyen, Izadi and Lovell, "Modeling Kinect Sensor Noise for Improved 3D
  Reconstruction and Tracking" (3DIMPVT 2012): ``sigma_z = 0.0012 + 0.0019 (z - 0.4)^2``
  metres, plus ``0.0001 / sqrt(z) * theta^2 / (pi/2 - theta)^2`` towards grazing angles
  ``theta`` (the angle between the surface normal and the camera ray). Their figures
  are measured on the sensor's *output*, which is already quantised, so the Gaussian we
  add is reduced by the quantisation variance ``step^2 / 12`` and the total spread after
  quantisation matches their sigma (the tests check that on a flat wall).
- Lateral noise, same paper: ``sigma_L = 0.8 + 0.035 theta / (pi/2 - theta)`` pixels,
  simulated as a random integer shift of the pixel each reading comes from (as the
  simkinect recipe does), so silhouette edges jitter by about 0.8 px.
- Disparity: raw 11-bit value ``d`` gives ``z = 1 / (-0.0030711016 d + 3.3309495161)``;
  one raw step is 1/8 pixel of disparity, a depth step of about ``0.00307 z^2`` m.
- Missing data: beyond the valid range, at grazing angles (a probability that ramps
  from 0 to 1 between two angles), and where the projector cannot see the point (its
  shadow, found by the renderer).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Raw disparity to inverse depth, z = 1 / (DISPARITY_A * d + DISPARITY_B) (libfreenect /
#: ROS calibration of the Kinect v1 depth camera).
DISPARITY_A = -0.0030711016
DISPARITY_B = 3.3309495161
#: The raw value the device reports for "no reading".
DISPARITY_INVALID = 2047


@dataclass(frozen=True)
class NoiseSettings:
    """How the simulated Kinect v1 corrupts a noise-free depth image.

    axial: add depth-dependent Gaussian noise along the ray (Nguyen et al. 2012).
    lateral: shift each reading by a random whole number of pixels, sigma
        ``0.8 + 0.035 theta / (pi/2 - theta)`` px.
    quantize: round to the nearest raw disparity step (1/8 px).
    z_min, z_max: valid range in metres; readings outside it are 0.
    dropout_start, dropout_end: radians; the chance that a reading is missing ramps
        linearly from 0 at ``dropout_start`` to 1 at ``dropout_end`` (default 70 and 82
        degrees between surface normal and camera ray).
    speckle: fraction of valid readings lost at random (IR speckle, dark materials).
    """

    axial: bool = True
    lateral: bool = True
    quantize: bool = True
    z_min: float = 0.5
    z_max: float = 4.0
    dropout_start: float = math.radians(70.0)
    dropout_end: float = math.radians(82.0)
    speckle: float = 0.002

    def __post_init__(self):
        if not (0 < self.z_min < self.z_max):
            raise ValueError(f"NoiseSettings: need 0 < z_min < z_max, got {self.z_min}, {self.z_max}")
        if not (0 <= self.dropout_start <= self.dropout_end <= math.pi / 2):
            raise ValueError(f"NoiseSettings: need 0 <= dropout_start <= dropout_end <= pi/2, got "
                             f"{self.dropout_start:.4f}, {self.dropout_end:.4f} rad")
        if not (0 <= self.speckle < 1):
            raise ValueError(f"NoiseSettings: speckle must lie in [0, 1), got {self.speckle}")

    def to_json(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


NOISE_FREE = NoiseSettings(axial=False, lateral=False, quantize=False, dropout_start=math.pi / 2,
                           dropout_end=math.pi / 2, speckle=0.0)


def _theta(theta):
    return np.clip(np.asarray(theta, dtype=np.float64), 0.0, math.pi / 2 - 1e-3)


def axial_sigma(z, theta=0.0) -> np.ndarray:
    """Axial (along-ray) standard deviation in metres at depth ``z`` m and surface angle
    ``theta`` rad (Nguyen, Izadi, Lovell 2012)."""
    z = np.asarray(z, dtype=np.float64)
    t = _theta(theta)
    grazing = 0.0001 / np.sqrt(np.maximum(z, 1e-6)) * t ** 2 / (math.pi / 2 - t) ** 2
    return 0.0012 + 0.0019 * (z - 0.4) ** 2 + grazing


def lateral_sigma_px(theta=0.0) -> np.ndarray:
    """Lateral standard deviation in pixels at surface angle ``theta`` rad."""
    t = _theta(theta)
    return 0.8 + 0.035 * t / (math.pi / 2 - t)


def depth_to_disparity(z) -> np.ndarray:
    """Raw (fractional) Kinect v1 disparity of depth ``z`` metres."""
    z = np.asarray(z, dtype=np.float64)
    with np.errstate(divide="ignore"):
        return (1.0 / z - DISPARITY_B) / DISPARITY_A


def disparity_to_depth(d) -> np.ndarray:
    """Depth in metres of raw disparity ``d``; 0 where ``d`` is 2047 (no reading) or
    maps to no positive depth."""
    d = np.asarray(d, dtype=np.float64)
    inv = DISPARITY_A * d + DISPARITY_B
    with np.errstate(divide="ignore"):
        z = np.where(inv > 0, 1.0 / np.where(inv > 0, inv, 1.0), 0.0)
    return np.where(d >= DISPARITY_INVALID, 0.0, z)


def quantization_step(z) -> np.ndarray:
    """Depth difference in metres between neighbouring raw disparity values at ``z``:
    about ``0.00307 z^2`` (3 mm at 1 m, 12 mm at 2 m)."""
    z = np.asarray(z, dtype=np.float64)
    return -DISPARITY_A * z ** 2


def quantize_depth(z) -> np.ndarray:
    """Round depth ``z`` metres to the nearest raw disparity step; 0 stays 0."""
    z = np.asarray(z, dtype=np.float64)
    valid = z > 0
    d = np.rint(depth_to_disparity(np.where(valid, z, 1.0)))
    return np.where(valid, disparity_to_depth(d), 0.0)


def dropout_probability(theta, start: float, end: float) -> np.ndarray:
    """Chance that a reading at surface angle ``theta`` is missing: 0 below ``start``,
    1 above ``end``, linear between."""
    t = np.asarray(theta, dtype=np.float64)
    if end <= start:
        return (t >= end).astype(np.float64)
    return np.clip((t - start) / (end - start), 0.0, 1.0)


def lateral_shift(images: tuple[np.ndarray, ...], sigma_px: np.ndarray,
                  rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Resample (H, W) ``images`` so that pixel (v, u) reads from (v + dv, u + du),
    with ``du``, ``dv`` independent Gaussian shifts of standard deviation ``sigma_px``
    (per pixel, broadcastable) rounded to whole pixels and clipped to the image."""
    h, w = images[0].shape
    sig = np.broadcast_to(np.asarray(sigma_px, dtype=np.float64), (h, w))
    du = np.rint(rng.standard_normal((h, w), dtype=np.float32) * sig).astype(np.int64)
    dv = np.rint(rng.standard_normal((h, w), dtype=np.float32) * sig).astype(np.int64)
    rows = np.clip(np.arange(h)[:, None] + dv, 0, h - 1)
    cols = np.clip(np.arange(w)[None, :] + du, 0, w - 1)
    return tuple(img[rows, cols] for img in images)


def kinect_noise(depth: np.ndarray, cos_theta: np.ndarray, shadow: np.ndarray,
                 rng: np.random.Generator, settings: NoiseSettings = NoiseSettings()) -> np.ndarray:
    """A noisy Kinect v1 depth image from a noise-free one.

    depth: (H, W) metres, 0 where nothing was hit.
    cos_theta: (H, W) cosine of the angle between surface normal and camera ray.
    shadow: (H, W) bool, True where the projector cannot see the surface.
    Returns (H, W) float32 metres, 0 = no reading.
    """
    depth = np.asarray(depth, dtype=np.float64)
    theta = np.arccos(np.clip(np.asarray(cos_theta, dtype=np.float64), 0.0, 1.0))
    shadow = np.asarray(shadow, dtype=bool)
    if depth.shape != theta.shape or depth.shape != shadow.shape or depth.ndim != 2:
        raise ValueError(f"kinect_noise: depth {depth.shape}, cos_theta {theta.shape} and "
                         f"shadow {shadow.shape} must be the same (H, W) shape")
    valid = (depth > 0) & ~shadow
    if settings.lateral:
        depth, theta, valid = lateral_shift((depth, theta, valid), lateral_sigma_px(theta), rng)
    z = np.where(valid, depth, 0.0)
    if settings.axial:
        sigma = axial_sigma(np.where(valid, z, 1.0), theta)
        if settings.quantize:
            # Nguyen et al. measured quantised output: leave room for the rounding spread.
            q = quantization_step(np.where(valid, z, 1.0))
            sigma = np.sqrt(np.maximum(sigma ** 2 - q ** 2 / 12.0, 0.0))
        z = np.where(valid, z + sigma * rng.standard_normal(z.shape, dtype=np.float32), 0.0)
    if settings.quantize:
        z = quantize_depth(np.where(z > 0, z, 0.0))
    keep = valid & (z >= settings.z_min) & (z <= settings.z_max)
    drop = dropout_probability(theta, settings.dropout_start, settings.dropout_end)
    if settings.speckle > 0:
        drop = np.maximum(drop, settings.speckle)
    if np.any(drop > 0):
        keep &= rng.random(z.shape, dtype=np.float32) >= drop
    return np.where(keep, z, 0.0).astype(np.float32)


def tilt_from_gravity(gravity) -> np.ndarray:
    """Sensor pitch in radians (positive = looking up) from the gravity vector measured
    in the camera's OpenCV frame (x right, y down, z forward; level = (0, +g, 0))."""
    g = np.asarray(gravity, dtype=np.float64)
    return np.arctan2(-g[..., 2], np.hypot(g[..., 1], g[..., 0]))


def gravity_in_camera(tilt, roll=0.0, g: float = 9.80665) -> np.ndarray:
    """The gravity vector (pointing at the floor) in the camera's OpenCV frame for a
    sensor pitched up by ``tilt`` rad (and rolled by ``roll`` rad about its optical
    axis), in m/s^2: level is (0, g, 0)."""
    t = np.asarray(tilt, dtype=np.float64)
    r = np.asarray(roll, dtype=np.float64)
    y = g * np.cos(t)
    return np.stack(np.broadcast_arrays(-y * np.sin(r), y * np.cos(r), -g * np.sin(t)), axis=-1)


def accelerometer_noise(gravity, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """A measured gravity vector: ``gravity`` plus isotropic Gaussian noise whose
    standard deviation is ``|g| sin(sigma)``, so its direction scatters by about
    ``sigma`` radians about each perpendicular axis."""
    g = np.asarray(gravity, dtype=np.float64)
    mag = np.linalg.norm(g, axis=-1, keepdims=True)
    return g + mag * math.sin(sigma) * rng.standard_normal(g.shape)
