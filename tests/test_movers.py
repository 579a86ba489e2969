"""Moving obstacles (carts, a cleaning robot): they follow their paths at their speeds,
scene files name their errors, the time to collision is the geometry's, a crowd steps
aside from them (against being only pushed out of them, in the same run) and nobody is
ever left inside one, and a recorded crowd shows them where they are."""

from __future__ import annotations

import json

import numpy as np
import pytest

from motions.defaults import default_clips
from runtime.animation import LocomotionClips
from runtime.crowd import Crowd, CrowdError, SteeringSettings
from runtime.locomotion import Locomotion
from runtime.movers import Movers, parse_movers
from runtime.navigation import NavigationError, parse_scene

SQUARE = [[-10, -9], [10, -9], [10, 9], [-10, 9]]


@pytest.fixture(scope="module")
def clips():
    return LocomotionClips(default_clips(progress=False))


def test_movers_follow_their_paths_at_their_speeds():
    m = Movers(["box", "circle"], [[1.4, 2.6], [0.5, 0.0]], [SQUARE, [[0, 0], [0, 5]]], [2.0, 1.0],
               loop=[True, False], start=[0.0, 1.0])
    assert m.length.tolist() == [76.0, 5.0]
    st = m.at(2.5)                                  # 5 m along the first side, going +X
    assert np.allclose(st.position, [[-5, -9], [0, 3.5]])
    assert np.allclose(np.degrees(st.heading), [90, 0]) and np.allclose(st.velocity, [[2, 0], [0, 1]])
    st = m.at(12.0)                                 # 24 m: round the corner, 4 m up the side
    assert np.allclose(st.position[0], [10, -5]) and np.allclose(st.velocity[0], [0, 2])
    st = m.at(5.5)                                  # the robot: 6.5 m there and back = 3.5 m back
    assert np.allclose(st.position[1], [0, 3.5]) and np.allclose(st.velocity[1], [0, -1])
    assert np.allclose(m.at(38.0).position[0], SQUARE[0])        # once round: back at the start
    # on every straight stretch, the step between two frames is the speed's
    t = np.arange(0, 40, 1 / 30)
    p = np.array([m.at(x).position for x in t])
    step = np.hypot(*np.diff(p, axis=0).transpose(2, 0, 1)) * 30
    assert np.median(step[:, 0]) == pytest.approx(2.0) and np.median(step[:, 1]) == pytest.approx(1.0)
    assert step.max() <= np.array([2.0, 1.0]).max() + 1e-9
    # the reach: the radius, half a box's diagonal
    assert m.reach == pytest.approx([0.5 * np.hypot(1.4, 2.6), 0.5])


def test_time_to_collision_is_the_geometrys():
    m = Movers(["box", "circle"], [[1.4, 2.6], [1.0, 0.0]], [[[0, 0], [20, 0]], [[0, 10], [20, 10]]], [2.0, 1.0])
    pts = np.array([[5.0, 0.0], [4.0, 3.0], [30.0, 30.0], [6.0, 10.0]])
    vel = np.array([[0.0, 0.0], [0.0, -1.0], [0.0, 0.0], [-1.0, 0.0]])
    tau, sep = m.time_to_collision(0.0, pts, vel, np.full(4, 0.3), horizon=5.0)
    # standing 5 m ahead of the box's centre: its front (1.3 m) plus 0.3 m arrive in 1.7 s
    assert tau[0, 0] == pytest.approx(1.7) and np.allclose(sep[0, 0], [1.6, 0.0])
    # walking across its way: 3 m - 0.7 - 0.3 = 2 m at 1 m/s; the box 4 m on by then
    assert tau[1, 0] == pytest.approx(2.0) and np.allclose(sep[1, 0], [0.0, 1.0])
    assert np.isinf(tau[2]).all()
    # meeting the circle head on: 6 m closing at 2 m/s less 1.3 m of radii
    assert tau[3, 1] == pytest.approx((6.0 - 1.3) / 2.0)
    assert np.isinf(tau[0, 1]) and np.isinf(tau[3, 0])


def test_scene_files_with_movers_read_back_and_name_their_errors():
    layout = parse_scene({"movers": [{"box": [1.4, 2.6], "path": SQUARE, "speed": 1.8, "start": 38},
                                     {"circle": 0.45, "path": [[-13, 3], [13, 3]], "speed": 0.7,
                                      "loop": False, "height": 0.4}]})
    mv = layout.movers
    assert mv.count == 2 and mv.shapes == ["box", "circle"] and mv.loop.tolist() == [True, False]
    assert np.allclose(mv.at(0.0).position, [[10, 9], [-13, 3]])
    bad = {
        "mover 0: needs a \"path\"": [{"circle": 1.0, "speed": 1.0}],
        "mover 0: expected an object with either": [{"circle": 1.0, "box": [1, 1], "path": SQUARE, "speed": 1}],
        "mover 1: path must be a list of two or more": [{"circle": 1.0, "path": SQUARE, "speed": 1},
                                                        {"circle": 1.0, "path": [[0, 0]], "speed": 1}],
        "mover 0: speeds and heights must be > 0": [{"circle": 1.0, "path": SQUARE, "speed": 0}],
        "mover 0: its path has no length": [{"circle": 1.0, "path": [[1, 1], [1, 1]], "speed": 1}],
        "mover 0: loop must be true or false": [{"circle": 1.0, "path": SQUARE, "speed": 1, "loop": "yes"}],
        "mover 0: unknown key(s) ['yaw']": [{"box": [1, 2], "path": SQUARE, "speed": 1, "yaw": 3}],
        "mover 0: box [size_x, size_z]": [{"box": [1, 2, 3], "path": SQUARE, "speed": 1}],
        "mover 0: path point 1": [{"circle": 1.0, "path": [[0, 0], [1, "a"]], "speed": 1}],
    }
    for message, movers in bad.items():
        with pytest.raises(NavigationError) as info:
            parse_scene({"movers": movers}, "scene file carts.json")
        assert f"scene file carts.json: {message}" in str(info.value)
    assert parse_movers([], "x") is None
    with pytest.raises(CrowdError):
        SteeringSettings(mover_strength=-1.0)


def _simulate(clips, strength, seconds=30.0, dt=1 / 30, seed=0):
    """~200 agents with random goals in a 24 m square, two carts (1.4 x 2.6 m, 1.8 m/s)
    round a 20 x 18 m loop and a robot (0.45 m) back and forth across it. Returns the
    metres of push the movers made (bodies' depth in a mover after each step, before
    the projection), the agents pushed more than 5 cm in a step, the deepest any body
    was left after the projection and the worst overlap between bodies."""
    rng = np.random.default_rng(seed)
    mv = Movers(["box", "box", "circle"], [[1.4, 2.6], [1.4, 2.6], [0.45, 0.0]],
                [SQUARE, SQUARE, [[-11, 2], [11, 2]]], [1.8, 1.8, 0.7], loop=[True, True, False],
                start=[0.0, 38.0, 0.0])
    pos = rng.uniform(-11, 11, (220, 2))
    pos = pos[mv.obstacles(0.0).signed_distance(pos)[0] > 0.6]
    n = len(pos)
    crowd = Crowd(pos, 0.25, rng.uniform(1.0, 1.4, n), seed=seed, movers=mv,
                  settings=SteeringSettings(bounds=(-12, -12, 12, 12), mover_strength=strength))
    loco = Locomotion([clips], np.zeros(n, np.int64), crowd.position, rng.uniform(-np.pi, np.pi, n))
    crowd.position = loco.position
    pushed, hit, deepest, worst = 0.0, set(), 0.0, 0.0
    for _ in range(int(seconds / dt)):
        loco.update(dt, crowd.desired_velocity(dt, loco.heading, loco.last_displacement / dt))
        depth = crowd.mover_depth()
        pushed += float(depth.sum())
        hit.update(np.flatnonzero(depth > 0.05).tolist())
        crowd.resolve_overlaps()
        deepest = max(deepest, float(crowd.mover_depth().max()))
        o = crowd.overlaps()
        worst = max(worst, float(o.max()) if len(o) else 0.0)
    return pushed, len(hit), deepest, worst, n


def test_a_crowd_steps_aside_from_carts_and_is_never_left_inside_one(clips):
    base = _simulate(clips, 0.0)
    ours = _simulate(clips, SteeringSettings().mover_strength)
    print(f"\n{ours[4]} agents, 30 s among two carts and a robot: the movers pushed bodies {ours[0]:.1f} m "
          f"({ours[1]} agents more than 5 cm in a step); only pushed out by the projection: "
          f"{base[0]:.1f} m ({base[1]} agents); deepest left in a mover {max(base[2], ours[2]) * 1000:.3f} mm")
    assert ours[0] <= 0.15 * base[0]
    assert ours[1] <= 0.3 * base[1]
    assert base[2] <= 1e-6 and ours[2] <= 1e-6
    assert ours[3] <= 0.10


def test_a_recorded_crowd_shows_its_carts_where_they_are(tmp_path, monkeypatch):
    from crowd_pixels import empty_frame, frames_of

    from runtime.app import crowd

    monkeypatch.setenv("AVATAR_LIBRARY", str(tmp_path / "no-library"))
    scene = {"bounds": [-8, -8, 8, 8], "waypoints": [[-6, -6], [6, 6], [-6, 6], [6, -6]],
             "movers": [{"box": [1.6, 3.0], "path": [[-5, 0], [5, 0]], "speed": 4.0, "loop": False,
                         "height": 1.8}]}
    path = tmp_path / "carts.json"
    path.write_text(json.dumps(scene))
    out = crowd(count=12, seed=1, record=tmp_path / "frames", frames=30, size=(320, 240), scene=path,
                trajectories=tmp_path / "tracks.csv")
    st = out["movers"]
    assert st.position[0, 0] > -5 + 3.0                   # it has moved on along its path
    # the trajectories hold the cart too: id 12 (after the characters), avatar -1, at 4 m/s
    table = np.loadtxt(tmp_path / "tracks.csv", delimiter=",", skiprows=1)
    cart = table[table[:, 2] == 12]
    assert len(cart) == 30 and (cart[:, 10] == -1).all() and (table[table[:, 2] < 12][:, 10] >= 0).all()
    assert np.allclose(cart[-1, [3, 5]], st.position[0], atol=1e-3) and np.allclose(cart[:, 7], 4.0)
    assert np.allclose(np.diff(cart[:, 3]), 4.0 * np.diff(cart[:, 1]), atol=2e-3)
    frame = frames_of(tmp_path / "frames")[-1]
    cam = out["camera"]
    empty = empty_frame(cam)
    px, depth = cam.project(np.array([[st.position[0, 0], 1.0, st.position[0, 1]]]))
    x, y = int(px[0, 0]), int(px[0, 1])
    assert depth[0] > 0 and 2 <= x < 318 and 2 <= y < 238
    patch = frame[y - 2:y + 3, x - 2:x + 3].reshape(-1, 3).astype(int)
    assert (np.abs(patch - empty[y - 2:y + 3, x - 2:x + 3].reshape(-1, 3)).max(1) > 24).mean() > 0.5
    mean = patch.mean(0)             # lit yellow (222, 170, 40 under the sun and a blue sky)
    assert mean[0] - mean[2] > 80 and mean[1] - mean[2] > 50, mean
    # where it started (5 m back) the grey ground shows again
    px0, _ = cam.project(np.array([[-5.0, 1.0, 0.0]]))
    x0, y0 = int(px0[0, 0]), int(px0[0, 1])
    p0 = frame[y0 - 1:y0 + 2, x0 - 1:x0 + 2].reshape(-1, 3).astype(float).mean(0)
    assert abs(p0[0] - p0[2]) < 40, p0
