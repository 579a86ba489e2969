"""The Kinect v1 noise model (capture.noise) against the formulas it implements."""

from __future__ import annotations

import math

import numpy as np
import pytest

from capture import noise as kn


def _wall(z: float, shape=(240, 320)) -> np.ndarray:
    return np.full(shape, z, np.float64)


@pytest.mark.parametrize("z", [0.8, 1.2, 2.0, 3.0, 3.6])
def test_axial_sigma_on_a_flat_wall_matches_nguyen(z):
    """A fronto-parallel wall: the spread of the output (Gaussian + quantisation) is
    Nguyen et al.'s sigma_z(z) within sampling error (they measured quantised output)."""
    rng = np.random.default_rng(1)
    settings = kn.NoiseSettings(lateral=False, speckle=0.0)
    shape = (480, 640)
    out = kn.kinect_noise(_wall(z, shape), np.ones(shape), np.zeros(shape, bool), rng, settings)
    vals = out[out > 0].astype(np.float64)
    assert len(vals) > 0.99 * out.size
    expected = float(kn.axial_sigma(z))
    measured = vals.std()
    # 300K samples: the std itself is known to 0.2 %; the quantised spread follows
    # Sheppard's correction only approximately when sigma ~ one step (z ~ 1 m): 6 %.
    assert measured == pytest.approx(expected, rel=0.06), (z, measured, expected)
    assert abs(vals.mean() - z) < 0.1 * expected + 0.5 * float(kn.quantization_step(z))


def test_sigma_formula_values():
    assert kn.axial_sigma(0.4) == pytest.approx(0.0012)
    assert kn.axial_sigma(1.0) == pytest.approx(0.0012 + 0.0019 * 0.36)
    # grazing term: 0.0001 / sqrt(z) * theta^2 / (pi/2 - theta)^2
    theta = math.radians(70)
    extra = 0.0001 / math.sqrt(2.0) * theta ** 2 / (math.pi / 2 - theta) ** 2
    assert kn.axial_sigma(2.0, theta) == pytest.approx(0.0012 + 0.0019 * 1.6 ** 2 + extra)
    assert kn.lateral_sigma_px(0.0) == pytest.approx(0.8)
    assert kn.lateral_sigma_px(math.radians(45)) == pytest.approx(0.8 + 0.035)


@pytest.mark.parametrize("z", [0.7, 1.0, 1.5, 2.5, 3.5])
def test_quantisation_steps_are_0_00307_z_squared(z):
    rng = np.random.default_rng(2)
    settings = kn.NoiseSettings(lateral=False, speckle=0.0)
    out = kn.kinect_noise(_wall(z), np.ones((240, 320)), np.zeros((240, 320), bool), rng, settings)
    levels = np.unique(out[out > 0].astype(np.float64))
    gaps = np.diff(levels)
    mid = 0.5 * (levels[1:] + levels[:-1])
    assert len(gaps) >= 3
    assert np.median(gaps / mid ** 2) == pytest.approx(0.0030711016, rel=0.01)
    # one raw disparity step is 3 mm at 1 m, 12 mm at 2 m
    assert kn.quantization_step(1.0) == pytest.approx(0.00307, rel=1e-3)
    assert kn.quantization_step(2.0) == pytest.approx(0.0123, rel=1e-2)


def test_disparity_round_trip_and_invalid_value():
    z = np.linspace(0.5, 4.0, 50)
    assert np.allclose(kn.disparity_to_depth(kn.depth_to_disparity(z)), z)
    d = np.rint(kn.depth_to_disparity(z))
    assert np.all((d > 400) & (d < 1100))  # the working part of the 11-bit range
    assert kn.disparity_to_depth(2047) == 0.0
    q = kn.quantize_depth(z)
    assert np.all(np.abs(q - z) <= 0.5 * kn.quantization_step(z) * 1.01)
    assert kn.quantize_depth(0.0) == 0.0


def test_range_limits():
    rng = np.random.default_rng(3)
    d = np.array([[0.3, 0.45, 0.6, 3.9, 4.2, 6.0]])
    out = kn.kinect_noise(d, np.ones_like(d), np.zeros(d.shape, bool), rng,
                          kn.NoiseSettings(axial=False, lateral=False, speckle=0.0))
    assert out[0, 0] == 0 and out[0, 1] == 0 and out[0, 4] == 0 and out[0, 5] == 0
    assert out[0, 2] > 0 and out[0, 3] > 0


def test_grazing_angle_dropout_follows_the_ramp():
    rng = np.random.default_rng(4)
    s = kn.NoiseSettings(axial=False, lateral=False, speckle=0.0)
    n = 200_000
    for deg, expected in ((40, 0.0), (69, 0.0), (76, 0.5), (79, 0.75), (83, 1.0), (88, 1.0)):
        theta = math.radians(deg)
        d = np.full((1, n), 1.5)
        out = kn.kinect_noise(d, np.full((1, n), math.cos(theta)), np.zeros((1, n), bool), rng, s)
        lost = float(np.mean(out == 0))
        p = float(kn.dropout_probability(theta, s.dropout_start, s.dropout_end))
        assert p == pytest.approx(expected, abs=0.01)
        assert lost == pytest.approx(p, abs=4 * math.sqrt(max(p * (1 - p), 1e-6) / n) + 1e-4), deg


def test_shadow_pixels_are_missing():
    rng = np.random.default_rng(5)
    d = np.full((10, 10), 1.0)
    shadow = np.zeros((10, 10), bool)
    shadow[:, :3] = True
    out = kn.kinect_noise(d, np.ones_like(d), shadow, rng, kn.NoiseSettings(lateral=False, speckle=0.0))
    assert np.all(out[:, :3] == 0) and np.all(out[:, 3:] > 0)


def test_lateral_noise_jitters_edges_by_about_0_8_px():
    """A vertical depth edge: each reading comes from a pixel shifted by a rounded
    N(0, 0.8 px): the pixel k columns left of the edge reads the near side with
    probability P(N(0, 0.8) >= k - 0.5)."""
    from scipy.stats import norm

    rng = np.random.default_rng(6)
    h, w, edge = 20000, 64, 32
    d = np.full((h, w), 2.0)
    d[:, edge:] = 1.0
    out = kn.kinect_noise(d, np.ones_like(d), np.zeros(d.shape, bool), rng,
                          kn.NoiseSettings(axial=False, quantize=False, speckle=0.0))
    near = out < 1.5
    for k in (1, 2, 3):
        p = norm.sf((k - 0.5) / 0.8)
        measured = near[:, edge - k].mean()
        assert measured == pytest.approx(p, abs=4 * math.sqrt(p * (1 - p) / h) + 1e-4), k
        assert (1 - near[:, edge + k - 1].mean()) == pytest.approx(p, abs=4 * math.sqrt(p * (1 - p) / h) + 1e-4)
    assert not near[:, : edge - 6].any()


def test_tilt_from_gravity_and_accelerometer_noise():
    for deg in (-27, -10, 0, 5, 27):
        g = kn.gravity_in_camera(math.radians(deg))
        assert np.linalg.norm(g) == pytest.approx(9.80665)
        assert math.degrees(kn.tilt_from_gravity(g)) == pytest.approx(deg)
    assert np.allclose(kn.gravity_in_camera(0.0), [0, 9.80665, 0])
    rng = np.random.default_rng(7)
    g = np.tile(kn.gravity_in_camera(math.radians(12)), (20000, 1))
    meas = kn.accelerometer_noise(g, math.radians(1.0), rng)
    pitch = np.degrees(kn.tilt_from_gravity(meas))
    assert pitch.mean() == pytest.approx(12, abs=0.05)
    assert pitch.std() == pytest.approx(1.0, rel=0.05)


def test_settings_validate():
    with pytest.raises(ValueError, match="z_min < z_max"):
        kn.NoiseSettings(z_min=3, z_max=2)
    with pytest.raises(ValueError, match="dropout"):
        kn.NoiseSettings(dropout_start=1.5, dropout_end=1.0)
    with pytest.raises(ValueError, match="same"):
        kn.kinect_noise(np.ones((3, 3)), np.ones((2, 3)), np.zeros((3, 3), bool), np.random.default_rng())
