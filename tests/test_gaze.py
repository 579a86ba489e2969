"""Gaze in the manner of SmartBody: targets all around the character (a sphere sweep)
are reached within 2 degrees where the limits allow, no joint ever exceeds its limits
or its angular speed, targets behind are followed as far as the limits allow."""

from __future__ import annotations

import numpy as np
import pytest

from motions import Skeleton, canonical_skeleton
from motions.defaults import default_clips
from motions.kinematics import global_pose
from runtime.animation import LocomotionClips
from runtime.gaze import GazeController, GazeError, GazeRig

DT = 1 / 60


def sphere(n, seed=0):
    """n directions spread evenly on the unit sphere (Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    y = 1 - 2 * i / n
    r = np.sqrt(1 - y * y)
    a = np.pi * (1 + 5 ** 0.5) * i
    return np.stack([r * np.sin(a), y, r * np.cos(a)], 1)


def run(rig, rot, root, targets, frames=240, backend="numba"):
    n = len(targets)
    gc = GazeController(n)
    idx = np.arange(n)
    worst = np.zeros((rig.count, 3))
    fastest = np.zeros((rig.count, 2))
    prev = None
    for _ in range(frames):
        out = gc.solve(rig, idx, rot, root, targets, DT, backend=backend)
        off = rig.offsets(rot, out)
        worst = np.maximum(worst, np.abs(off).max(0))
        if prev is not None:
            fastest = np.maximum(fastest, (np.abs(off[..., :2] - prev[..., :2]) / DT).max(0))
        prev = off
    return out, worst, fastest


def gaze_error(rig, rot, root, targets):
    g, p = global_pose(rig.skeleton, rot, root)
    e = rig.eye_point(g, p)
    f = rig.gaze_direction(g)
    u = targets - e
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip((u * f).sum(1), -1, 1)))


def rest_pose(sk, n):
    rot = np.broadcast_to(sk.rest_rotation, (n,) + sk.rest_rotation.shape).copy()
    return rot, np.broadcast_to(sk.rest_translation[0], (n, 3)).copy()


def reachable(heading_deg, pitch_deg):
    """The part of the sphere this chain reaches (SmartBody limits, pitch about each
    joint's own lateral axis): within 135 degrees of heading up to 40 degrees of pitch,
    and within 90 degrees of heading up to 50."""
    h, p = np.abs(heading_deg), np.abs(pitch_deg)
    return ((h <= 135) & (p <= 40)) | ((h <= 90) & (p <= 50))


@pytest.fixture(scope="module")
def canonical():
    sk = canonical_skeleton()
    return sk, GazeRig(sk)


def test_limits_are_smartbody_defaults(canonical):
    _, rig = canonical
    assert rig.parts == ("lumbar", "thorax", "thorax", "cervical", "cranial")
    assert np.degrees(rig.limits[:, 0]).tolist() == pytest.approx([30, 7.5, 7.5, 60, 45])
    assert np.degrees(rig.heading_reach) == pytest.approx(150.0)


def test_sphere_sweep(canonical):
    sk, rig = canonical
    n = 600
    d = sphere(n)
    rot, root = rest_pose(sk, n)
    g0, p0 = global_pose(sk, rot, root)
    targets = rig.eye_point(g0, p0) + 2.0 * d
    out, worst, fastest = run(rig, rot, root, targets)
    err = gaze_error(rig, out, root, targets)
    h = np.degrees(np.arctan2(d[:, 0], d[:, 2]))
    p = np.degrees(np.arcsin(d[:, 1]))
    ok = reachable(h, p)
    lim = np.degrees(rig.limits)
    print(f"\ngaze sphere sweep ({n} targets at 2 m): reachable {ok.sum()}, max error {err[ok].max():.3f} deg, "
          f"median {np.median(err[ok]):.4f} deg; unreachable: median error {np.median(err[~ok]):.1f} deg")
    print("  largest |heading|, |pitch|, |roll| per joint (deg):", np.degrees(worst).round(2).tolist())
    assert err[ok].max() <= 2.0
    # never beyond a limit (heading, pitch up/down, roll: none introduced)
    tol = 1e-6
    assert (np.degrees(worst[:, 0]) <= lim[:, 0] + tol).all()
    assert (np.degrees(worst[:, 1]) <= np.maximum(lim[:, 1], lim[:, 2]) + tol).all()
    assert (np.degrees(worst[:, 2]) <= np.array([10, 5, 5, 20, 15]) + tol).all()
    # never faster than the joint's angular speed
    assert (fastest <= rig.speeds[:, None] * (1 + 1e-6)).all()


def test_pitch_limits_by_direction(canonical):
    sk, rig = canonical
    rot, root = rest_pose(sk, 2)
    g0, p0 = global_pose(sk, rot, root)
    eye = rig.eye_point(g0, p0)
    targets = eye + np.array([[0.0, 10.0, 1.0], [0.0, -10.0, 1.0]])       # nearly straight up / down
    out, _, _ = run(rig, rot, root, targets)
    off = np.degrees(rig.offsets(rot, out))
    up, down = np.degrees(rig.limits[:, 1]), np.degrees(rig.limits[:, 2])
    assert off[0, :, 1] == pytest.approx(up, abs=1e-6)                   # all at the pitch-up limit
    assert off[1, :, 1] == pytest.approx(-down, abs=1e-6)


def test_target_behind_is_followed_to_the_limit_never_beyond(canonical):
    sk, rig = canonical
    n = 3
    rot, root = rest_pose(sk, n)
    g0, p0 = global_pose(sk, rot, root)
    eye = rig.eye_point(g0, p0)
    # behind, slightly left; behind, slightly right; then one that crosses straight behind
    targets = eye + np.array([[0.3, 0.0, -3.0], [-0.3, 0.0, -3.0], [0.05, 0.0, -3.0]])
    gc = GazeController(n)
    idx = np.arange(n)
    for f in range(300):
        if f == 150:
            targets[2, 0] = -0.05                     # the target passes behind the character
        out = gc.solve(rig, idx, rot, root, targets, DT)
        total = np.degrees(rig.offsets(rot, out)[:, :, 0].sum(1))
        assert np.all(np.abs(total) <= 150.0 + 1e-6)
    assert total[0] == pytest.approx(150.0, abs=1e-6)
    assert total[1] == pytest.approx(-150.0, abs=1e-6)
    assert total[2] == pytest.approx(150.0, abs=1e-6)      # stays on its side: no flip at 180


def test_walking_pose_and_moving_target():
    lc = LocomotionClips(default_clips())
    sk = lc.skeleton
    rig = GazeRig(sk)
    n = 200
    rng = np.random.default_rng(1)
    ph = rng.random(n)
    w = np.zeros((n, 4))
    w[:, 1] = 1
    rot, root = lc.sample(ph, np.zeros(n), np.zeros(n), w)
    rot, root = rot.astype(float), root.astype(float)
    d = sphere(n, 1)
    h = np.degrees(np.arctan2(d[:, 0], d[:, 2]))
    p = np.degrees(np.arcsin(d[:, 1]))
    keep = reachable(h, p) & (np.abs(h) <= 120) & (np.abs(p) <= 35)     # margin for the animated spine
    g0, p0 = global_pose(sk, rot, root)
    targets = rig.eye_point(g0, p0) + 3.0 * d
    out, worst, _ = run(rig, rot, root, targets, frames=200)
    err = gaze_error(rig, out, root, targets)
    assert err[keep].max() <= 2.0
    assert (worst[:, 0] <= rig.limits[:, 0] + 1e-9).all()


def test_compiled_equals_reference(canonical):
    sk, rig = canonical
    n = 50
    rot, root = rest_pose(sk, n)
    targets = np.random.default_rng(2).normal(size=(n, 3)) * 3
    a, b = GazeController(n), GazeController(n)
    idx = np.arange(n)
    for _ in range(40):
        ra = a.solve(rig, idx, rot, root, targets, DT, backend="numpy")
        rb = b.solve(rig, idx, rot, root, targets, DT, backend="numba")
    assert np.abs(ra - rb).max() < 1e-9
    assert np.abs(a.angles - b.angles).max() < 1e-9


def test_eyes_take_part_when_present():
    base = canonical_skeleton()
    names = list(base.names) + ["leftEye", "rightEye"]
    head = base.index["head"]
    parents = list(base.parents) + [head, head]
    pos = np.vstack([base.rest_positions, base.rest_positions[head] + [[0.03, 0.09, 0.09], [-0.03, 0.09, 0.09]]])
    sk = Skeleton.from_positions(names, parents, pos)
    rig = GazeRig(sk)
    assert rig.parts[-1] == "eyes" and len(rig.eyes) == 2
    assert np.degrees(rig.heading_reach) == pytest.approx(190.0)
    n = 200
    d = sphere(n)
    rot, root = rest_pose(sk, n)
    g0, p0 = global_pose(sk, rot, root)
    targets = rig.eye_point(g0, p0) + 2.0 * d
    out, worst, _ = run(rig, rot, root, targets)
    err = gaze_error(rig, out, root, targets)
    h = np.degrees(np.arctan2(d[:, 0], d[:, 2]))
    p = np.degrees(np.arcsin(d[:, 1]))
    assert err[reachable(h, p)].max() <= 2.0
    assert (worst[:, 0] <= rig.limits[:, 0] + 1e-9).all()


def test_no_gaze_bones():
    sk = Skeleton.from_positions(["a", "b"], [-1, 0], [[0, 0, 0], [0, 1, 0]])
    with pytest.raises((GazeError, ValueError)):
        GazeRig(sk)
