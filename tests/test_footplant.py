"""Online foot-plant IK: planted feet stay put (flat ground and a slope), unlock
without a pop, and the compiled solver equals the numpy reference."""

from __future__ import annotations

import numpy as np
import pytest

from motions.defaults import default_clips
from motions.kinematics import global_pose
from runtime.animation import LocomotionClips
from runtime.footplant import FootPlanter, yaw_rotate
from runtime.locomotion import Locomotion
from runtime.scene import HeightField

FPS = 60.0
SECONDS = 4.0


@pytest.fixture(scope="module")
def clips():
    return LocomotionClips(default_clips())


def simulate(clips, speeds, ground=None, ik=True, heading=0.0, seed=0):
    """Characters walking straight at ``speeds`` (n,); per frame the world ankle
    positions (T, n, 2, 3), the locked flags (T, n, 2) and the IK targets."""
    n = len(speeds)
    loco = Locomotion([clips], np.zeros(n, np.int64), np.zeros((n, 2)), np.full(n, heading), seed=seed)
    loco.speed[:] = speeds
    feet = FootPlanter(n)
    idx = np.arange(n)
    height = None if ground is None else ground.height
    want = np.stack([np.sin(heading) * np.asarray(speeds), np.cos(heading) * np.asarray(speeds)], 1)
    ank, locked, targets = [], [], []
    dt = 1.0 / FPS
    for _ in range(int(SECONDS * FPS)):
        feet.step()
        loco.update(dt, want)
        w = loco.weights()
        rot, root = clips.sample(loco.phase, loco.idle_time, np.maximum(loco.jump_time, 0), w)
        rot, root = rot.astype(np.float64), root.astype(np.float64)
        pos = loco.position
        gy = np.zeros(n) if ground is None else ground.height(pos[:, 0], pos[:, 1])
        origin = np.stack([pos[:, 0], gy, pos[:, 1]], 1)
        contact = clips.contacts(loco.phase, np.zeros(n), w)
        if ik:
            rot, root = feet.solve(clips, idx, rot, root, origin, loco.heading, contact, height, dt)
            targets.append(feet.last_targets.copy())
            locked.append(feet.locked[idx].copy())
        else:
            locked.append(contact > 0.5)
        _, gp = global_pose(clips.skeleton, rot, root, joints=clips.feet)
        ank.append(origin[:, None] + yaw_rotate(loco.heading[:, None], gp[:, clips.feet]))
    return np.array(ank), np.array(locked), (np.array(targets) if ik else None)


def stance_slide(ank, locked, skip=0.5):
    """Largest 3D distance (metres) an ankle moves from where its stance began, over
    every complete stance (locked run) starting after ``skip`` seconds."""
    worst = 0.0
    t, n, _ = locked.shape
    first = int(skip * FPS)
    for i in range(n):
        for f in range(2):
            col = locked[:, i, f]
            starts = np.flatnonzero(col[1:] & ~col[:-1]) + 1
            ends = np.flatnonzero(~col[1:] & col[:-1]) + 1
            for s in starts[starts >= first]:
                e = ends[ends > s]
                if not len(e):
                    continue
                seg = ank[s:e[0], i, f]
                worst = max(worst, float(np.linalg.norm(seg - seg[0], axis=1).max()))
    return worst


SPEEDS = np.array([0.6, 1.0, 1.4])


def test_planted_feet_stay_on_flat_ground(clips):
    ank, locked, _ = simulate(clips, SPEEDS)
    ank0, locked0, _ = simulate(clips, SPEEDS, ik=False)
    with_ik = [stance_slide(ank[:, [i]], locked[:, [i]]) for i in range(3)]
    without = [stance_slide(ank0[:, [i]], locked0[:, [i]]) for i in range(3)]
    print("\nflat ground, planted ankle travel during stance (mm), speeds", SPEEDS.tolist(), "m/s")
    print("  with IK:   ", [round(1000 * x, 2) for x in with_ik])
    print("  without IK:", [round(1000 * x, 2) for x in without])
    assert max(with_ik) <= 0.005
    assert locked.any(axis=0).all(), "every foot of every character should get planted"


def test_planted_feet_stay_on_a_slope(clips):
    slope = HeightField.plane(slope_z=0.12)          # 6.8 degrees uphill along +Z
    side = HeightField.plane(slope_x=0.12)           # and across the walking direction
    for ground, name in ((slope, "uphill"), (side, "sideways")):
        ank, locked, targets = simulate(clips, SPEEDS, ground)
        ank0, locked0, _ = simulate(clips, SPEEDS, ground, ik=False)
        w = stance_slide(ank, locked)
        wo = stance_slide(ank0, locked0)
        # the planted ankle sits at the terrain's height under it (plus the clip's own
        # ankle height over the floor), not at the height under the character
        lk = locked[int(FPS):]
        err = np.linalg.norm(ank[int(FPS):] - targets[int(FPS):], axis=-1)[lk]
        print(f"\n{name} slope 0.12: planted ankle travel {1000 * w:.2f} mm with IK, {1000 * wo:.1f} mm "
              f"without; IK target error max {1000 * err.max():.3f} mm")
        assert w <= 0.005
        assert wo > 3 * w
        assert err.max() < 1e-3


def test_unlock_is_smooth(clips):
    """Releasing a plant never makes the ankle jump: its per-frame step stays within
    what the animation itself moves per frame, plus a few millimetres."""
    ground = HeightField.plane(slope_z=0.12)
    ank, locked, _ = simulate(clips, SPEEDS, ground)
    ank0, _, _ = simulate(clips, SPEEDS, ground, ik=False)
    step = np.linalg.norm(np.diff(ank, axis=0), axis=-1)[int(FPS):]
    step0 = np.linalg.norm(np.diff(ank0, axis=0), axis=-1)[int(FPS):]
    assert step.max() <= step0.max() + 0.01


def test_pelvis_drops_for_a_step_down(clips):
    """On a 15 cm step down the hips are lowered so the downhill foot still reaches."""
    h = np.zeros((2, 200))
    h[:, 100:] = -0.15
    step = HeightField(np.repeat(h, 200, axis=0)[:200], origin=(-1.0, -1.0), cell=0.02)
    ank, locked, targets = simulate(clips, np.array([1.0]), step)
    lk = locked[int(FPS):]
    err = np.linalg.norm(ank[int(FPS):] - targets[int(FPS):], axis=-1)[lk]
    assert err.max() < 2e-3


def test_compiled_equals_reference(clips):
    # 40 characters walking on a slope for a second and a half: feet land, lock, lift
    # and fade out; characters leave the near set and come back (a restart); both
    # backends from the same start, compared every frame, poses and state.
    rng = np.random.default_rng(3)
    n = 40
    ph = rng.random(n)
    w = np.zeros((n, 4))
    w[:, 1] = 1.0
    a, b = FootPlanter(n), FootPlanter(n)
    origin = np.c_[rng.normal(size=n), np.zeros(n), rng.normal(size=n)]
    heading = rng.uniform(-np.pi, np.pi, n)
    ground = HeightField.plane(0.1, -0.05)
    released = 0
    for f in range(45):
        idx = np.arange(n) if f % 15 else np.arange(0, n, 2)      # odd ones leave and come back
        rot, root = clips.sample(ph[idx], np.zeros(len(idx)), np.zeros(len(idx)), w[idx])
        rot, root = rot.astype(np.float64), root.astype(np.float64)
        contact = clips.contacts(ph[idx], np.zeros(len(idx)), w[idx])
        a.step()
        b.step()
        was = a.locked.copy()
        ra, qa = a.solve(clips, idx, rot, root, origin[idx], heading[idx], contact, ground.height,
                         backend="numpy")
        rb, qb = b.solve(clips, idx, rot, root, origin[idx], heading[idx], contact, ground.height,
                         backend="numba")
        assert np.abs(ra - rb).max() < 1e-9 and np.abs(qa - qb).max() < 1e-12
        assert np.abs(a.last_targets - b.last_targets).max() < 1e-12
        for k in ("locked", "lock", "offset", "release", "pelvis", "weight", "last_frame"):
            assert np.abs(getattr(a, k).astype(float) - getattr(b, k).astype(float)).max() < 1e-12, k
        released += int((was & ~a.locked).sum())
        ph = (ph + 1.2 / 30) % 1.0
        origin[:, 2] += 0.04
    assert released > 20 and a.locked.any() and (a.release > 0).any()
