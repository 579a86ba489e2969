"""Crowd steering: goal seeking, avoidance, and no interpenetration in a dense crowd."""

from __future__ import annotations

import numpy as np
import pytest

from motions.defaults import default_clips
from runtime.animation import LocomotionClips
from runtime.crowd import Crowd, CrowdError, SteeringSettings
from runtime.locomotion import Locomotion


@pytest.fixture(scope="module")
def clips():
    return LocomotionClips(default_clips())


def simulate(clips, crowd, seconds, dt=1 / 30, project=True):
    n = crowd.count
    loco = Locomotion([clips], np.zeros(n, np.int64), crowd.position,
                      np.random.default_rng(0).uniform(-np.pi, np.pi, n))
    crowd.position = loco.position
    worst = []
    for _ in range(int(seconds / dt)):
        vd = crowd.desired_velocity(dt, loco.heading, loco.last_displacement / dt)
        loco.update(dt, vd)
        if project:
            crowd.resolve_overlaps()
        o = crowd.overlaps()
        worst.append(o.max() if len(o) else 0.0)
    return loco, np.array(worst)


def test_dense_crowd_has_no_overlaps_after_a_second(clips):
    """200 agents on 12 m x 12 m (1.4 per square metre, bodies covering 35 % of the
    floor), starting at random (overlapping) places and crossing to random goals."""
    rng = np.random.default_rng(0)
    half = 6.0
    n = 200
    crowd = Crowd(rng.uniform(-half, half, (n, 2)), 0.28, rng.uniform(0.9, 1.6, n),
                  settings=SteeringSettings(bounds=(-half, -half, half, half)), seed=1)
    first = crowd.overlaps()
    assert len(first) and first.max() > 0.5          # the start really overlaps
    loco, worst = simulate(clips, crowd, 6.0)
    after = worst[30:]                                 # after the first second (30 fps)
    print(f"\ndense crowd (200 agents): worst overlap after 1 s {100 * after.max():.2f} % of a radius; "
          f"mean speed {loco.speed.mean():.2f} m/s; goals reached {crowd.goals_reached.sum()}")
    assert after.max() <= 0.10
    assert crowd.goals_reached.sum() > 0               # they do get somewhere
    b = crowd.settings.bounds
    assert (crowd.position[:, 0] >= b[0]).all() and (crowd.position[:, 1] <= b[3]).all()


def test_agents_reach_their_goals(clips):
    crowd = Crowd(np.array([[0.0, 0.0], [3.0, 0.0]]), 0.3, 1.2, goal=np.array([[0.0, 8.0], [3.0, -8.0]]),
                  settings=SteeringSettings(bounds=None, goal_radius=0.5, wander_strength=0.0))
    simulate(clips, crowd, 12.0)
    assert crowd.goals_reached.tolist() == [1, 1]


def test_head_on_agents_avoid_each_other_without_projection(clips):
    """Predictive avoidance alone (no overlap projection) keeps two agents walking at
    each other from colliding."""
    crowd = Crowd(np.array([[0.0, -6.0], [0.05, 6.0]]), 0.3, 1.1, goal=np.array([[0.0, 12.0], [0.0, -12.0]]),
                  settings=SteeringSettings(bounds=None, wander_strength=0.0))
    _, worst = simulate(clips, crowd, 10.0, project=False)
    assert worst.max() == 0.0
    assert crowd.position[0, 1] > 3 and crowd.position[1, 1] < -3       # they passed each other


def test_without_avoidance_they_would_collide(clips):
    crowd = Crowd(np.array([[0.0, -6.0], [0.05, 6.0]]), 0.3, 1.1, goal=np.array([[0.0, 12.0], [0.0, -12.0]]),
                  settings=SteeringSettings(bounds=None, wander_strength=0.0, avoid_strength=0.0,
                                            separation_strength=0.0))
    _, worst = simulate(clips, crowd, 10.0, project=False)
    assert worst.max() > 0.5


def test_bad_settings():
    with pytest.raises(CrowdError, match="bounds"):
        SteeringSettings(bounds=(1, 1, 0, 0))
    with pytest.raises(CrowdError, match=r"\(N, 2\)"):
        Crowd(np.zeros((3, 3)))


def test_grid_neighbours_equal_the_kdtree():
    rng = np.random.default_rng(5)
    p = rng.uniform(-30, 30, (3000, 2))
    p[:80] = p[0] + rng.normal(size=(80, 2)) * 0.4          # a cluster with more than k neighbours
    crowd = Crowd(p, 0.3, 1.0, settings=SteeringSettings(bounds=(-30, -30, 30, 30)))
    _, ja, va = crowd._neighbours("numba")
    _, jb, vb = crowd._neighbours("kdtree")
    assert (va == vb).all()
    da = np.linalg.norm(p[ja] - p[:, None], axis=-1)[va]
    db = np.linalg.norm(p[jb] - p[:, None], axis=-1)[vb]
    assert np.abs(da - db).max() < 1e-12


def test_a_one_way_crowd_slows_with_density_as_weidmanns_fundamental_diagram():
    # A corridor whose ends join at 1 and 2 persons a square metre (benchmarks/
    # bench_fundamental.py, 30 s each): with the headway speed (the default) within
    # 0.15 m/s of Weidmann's curve; without it, walking on at nearly full speed.
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_fundamental import corridor_speed, weidmann

    got = {(rho, h): corridor_speed(rho, h, seconds=30.0) for rho in (1.0, 2.0) for h in (0.4, 0.0)}
    print(f"\nspeed (m/s) at 1 and 2 /m2: headway {got[1.0, 0.4]:.2f}, {got[2.0, 0.4]:.2f}; none "
          f"{got[1.0, 0.0]:.2f}, {got[2.0, 0.0]:.2f}; Weidmann {weidmann(1.0):.2f}, {weidmann(2.0):.2f}")
    for rho in (1.0, 2.0):
        assert abs(got[rho, 0.4] - weidmann(rho)) < 0.15
    assert got[2.0, 0.0] > weidmann(2.0) + 0.3
