"""Groups in a crowd (friends, families): they keep together abreast (their spread and
the angle of a pair to its way, against the same groups without formation in the same
run), walk at their slowest member's pace, share waypoints and stand at them together;
a crowd scene makes groups of mixed avatars who start together, walk, and turn to talk."""

from __future__ import annotations

import numpy as np
import pytest

from motions.defaults import default_clips
from runtime.animation import LocomotionClips
from runtime.crowd import Crowd, CrowdError, SteeringSettings
from runtime.locomotion import Locomotion
from runtime.navigation import Navigation, Obstacles

RADIUS = 0.28


@pytest.fixture(scope="module")
def clips():
    return LocomotionClips(default_clips(progress=False))


def _run(clips, crowd, seconds, each=None, dt=1 / 30):
    n = crowd.count
    loco = Locomotion([clips], np.zeros(n, np.int64), crowd.position,
                      np.random.default_rng(0).uniform(-np.pi, np.pi, n))
    crowd.position = loco.position
    crowd.loco = loco
    worst = 0.0
    for f in range(int(seconds / dt)):
        loco.update(dt, crowd.desired_velocity(dt, loco.heading, loco.last_displacement / dt), crowd.facing())
        crowd.resolve_overlaps()
        o = crowd.overlaps()
        worst = max(worst, float(o.max()) if len(o) else 0.0)
        if each is not None:
            each(f, crowd)
    return worst


def test_groups_keep_together_abreast(clips):
    # 21 groups (12 pairs, 6 threes, 3 fours) and 46 people alone in a 30 m square,
    # random goals, 60 s; the same groups with no formation (group_strength 0: shared
    # goals and pace only) in the same run.
    rng = np.random.default_rng(0)
    sizes = [2] * 12 + [3] * 6 + [4] * 3
    group = np.concatenate([np.full(k, i) for i, k in enumerate(sizes)] + [np.full(46, -1)])
    n = len(group)
    centre = rng.uniform(-12, 12, (len(sizes), 2))
    start = np.where((group >= 0)[:, None], centre[np.maximum(group, 0)] + rng.normal(0, 0.6, (n, 2)),
                     rng.uniform(-14, 14, (n, 2)))
    speed = rng.uniform(1.0, 1.5, n)
    member = group >= 0
    pairs = [np.flatnonzero(group == i) for i in range(12)]
    figures = {}
    for strength in (0.0, 1.0):
        crowd = Crowd(start.copy(), RADIUS, speed, seed=1, group=group,
                      settings=SteeringSettings(bounds=(-15, -15, 15, 15), group_strength=strength))
        spread, across = [], []

        def measure(f, c, spread=spread, across=across):
            if f < 150 or f % 10:
                return
            p, g = c.position[member], group[member]
            size = np.bincount(g)
            cx, cz = np.bincount(g, p[:, 0]) / size, np.bincount(g, p[:, 1]) / size
            spread.append(np.hypot(p[:, 0] - cx[g], p[:, 1] - cz[g]))
            for a, b in pairs:
                d, v = c.position[b] - c.position[a], c.velocity[a] + c.velocity[b]
                if np.hypot(*v) > 0.5:
                    across.append(abs(d @ v) / np.hypot(*d) / np.hypot(*v))
            for i in range(len(sizes)):                       # goals shared all along
                assert len(np.unique(c.goal[group == i], axis=0)) == 1

        worst = _run(clips, crowd, 60.0, measure)
        sp = np.concatenate(spread)
        figures[strength] = (float(np.median(sp)), float(np.percentile(sp, 95)), float(np.median(across)))
        assert worst <= 0.10
        for i in range(len(sizes)):                           # arrivals counted for the group
            assert len(set(crowd.goals_reached[group == i])) == 1
        assert crowd.goals_reached[member].mean() >= 2
    print(f"\nmembers from their group's centre, median / p95 (m), and a pair's |cos| to its way: "
          f"no formation {figures[0.0]}, abreast {figures[1.0]}")
    assert figures[1.0][1] <= 1.6 and figures[1.0][1] <= 0.6 * figures[0.0][1]
    assert figures[1.0][2] <= 0.5 < figures[0.0][2]          # side by side, not in file


def test_a_group_walks_at_its_slowest_members_pace(clips):
    # A pair wanting 1.0 and 1.6 m/s, and the same two alone, 30 m from their goal.
    start = np.array([[0.0, -15.0], [0.8, -15.0]])
    goal = np.array([[0.4, 40.0], [0.4, 40.0]])
    travelled = {}
    for name, group in (("pair", [0, 0]), ("alone", [-1, -1])):
        crowd = Crowd(start.copy(), RADIUS, [1.0, 1.6], goal=goal.copy(), seed=0, group=np.array(group),
                      settings=SteeringSettings(bounds=None, wander_strength=0.0))
        _run(clips, crowd, 10.0)
        travelled[name] = crowd.position[:, 1] - start[:, 1]
        if name == "pair":
            assert np.hypot(*(crowd.position[1] - crowd.position[0])) < 1.2
    print(f"\nmetres walked in 10 s (wanting 1.0 and 1.6 m/s): {travelled}")
    assert np.all(np.abs(travelled["pair"] - travelled["alone"][0]) < 0.15 * travelled["alone"][0])
    assert travelled["alone"][1] > 1.3 * travelled["alone"][0]


def test_a_group_stands_at_a_waypoint_together_and_walks_on_together(clips):
    # Four groups of three between three waypoints that hold them 3-6 s, 45 s; standing,
    # they gather round their centre and turn to it (the same crowd without being told
    # whom to face, in the same run: they stand as they arrived).
    ob = Obstacles(circles=[(0.0, 0.0, 1.0, 2.0)])
    group = np.repeat(np.arange(4), 3)
    start = np.random.default_rng(2).uniform(-6, 6, (12, 2))
    start[np.linalg.norm(start, axis=1) < 1.6] += 2.0
    figures = {}
    for turn in (True, False):
        nav = Navigation(ob, (-12, -12, 12, 12), [[-8.0, -8.0], [8.0, 8.0], [8.0, -8.0]], 0.5, RADIUS + 0.05,
                         dwell=[[3, 6], [3, 6], [3, 6]])
        crowd = Crowd(start.copy(), RADIUS, 1.3, seed=4, navigation=nav, group=group,
                      settings=SteeringSettings(bounds=(-12, -12, 12, 12)))
        if not turn:
            crowd.facing = lambda n=crowd.count: np.full(n, np.nan)
        stood = np.zeros(12)
        facing, ring = [], []

        def check(f, c, stood=stood, facing=facing, ring=ring):
            for i in range(4):
                k = group == i
                assert len(set(c.waypoint[k])) == 1 and len(set(np.round(c.dwell_left[k], 9))) == 1
                if c.dwell_left[k][0] > 0 and stood[k][0] > 2.0:        # two seconds into standing
                    p = c.position[k]
                    to = p.mean(0) - p
                    want = np.arctan2(to[:, 0], to[:, 1])
                    facing.extend(np.degrees(np.abs((c.loco.heading[k] - want + np.pi) % (2 * np.pi) - np.pi)))
                    ring.extend(np.hypot(to[:, 0], to[:, 1]))
            stood[:] += (c.dwell_left > 0) / 30

        _run(clips, crowd, 45.0, check)
        figures[turn] = np.percentile(facing, [50, 75]), float(np.median(ring))
        assert np.all(crowd.goals_reached >= 2) and np.all(stood >= 3.0)
    print(f"\nstanding: heading off the group's centre, median and p75 (deg), and distance from it (m): "
          f"turning to it {figures[True]}, not {figures[False]}")
    (med, p75), ring = figures[True]
    (med0, p75_0), _ = figures[False]
    assert med < 15.0 and med < 0.4 * med0
    assert p75 < 0.7 * p75_0
    assert 0.35 < ring < 0.8                      # three 0.8 m apart round a circle: 0.46 m


def test_group_ids_are_checked_and_a_group_of_one_walks_alone():
    with pytest.raises(CrowdError, match=r"group: expected \(3,\) integer"):
        Crowd(np.zeros((3, 2)), group=np.array([0, 1]))
    with pytest.raises(CrowdError, match="group"):
        Crowd(np.zeros((3, 2)), group=np.array([0.0, 1.0, 1.0]))
    crowd = Crowd(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]), group=np.array([7, 3, 7, -5]))
    assert crowd.group.tolist() == [0, -1, 0, -1] and crowd.group_count == 1
    with pytest.raises(CrowdError, match="group_spacing"):
        SteeringSettings(group_spacing=0.0)


def test_a_crowd_scene_makes_groups_of_friends_who_talk():
    from runtime.population import Population, mannequin_avatar
    from runtime.scene import CrowdScene, SceneError, SceneSettings

    pop = Population.from_avatars([mannequin_avatar(h) for h in (1.6, 1.7, 1.8, 1.9)], 400, seed=0)
    scene = CrowdScene(pop, SceneSettings(near_count=400, target=None, run_fraction=0.3), seed=3)
    g = scene.crowd.group
    sizes = np.bincount(g[g >= 0])
    print(f"\n{int((g >= 0).sum())} of 400 in groups; sizes {np.bincount(sizes).tolist()}")
    assert abs(int((g >= 0).sum()) - 200) <= 4 and set(sizes) <= {2, 3, 4}
    assert (sizes == 2).sum() > (sizes == 3).sum() > (sizes == 4).sum()
    kinds = scene.kind_of
    mixed = np.mean([len(set(kinds[g == i])) > 1 for i in range(len(sizes))])
    assert mixed > 0.5                                      # not twins: avatars drawn at random
    assert not scene.runner[g >= 0].any() and scene.runner[g < 0].mean() > 0.2
    p = scene.crowd.position
    for i in range(len(sizes)):
        k = np.flatnonzero(g == i)
        assert np.ptp(p[k], axis=0).max() < 4.0            # they start together
    talked, watched = np.zeros(400, bool), np.zeros(400, bool)
    face = np.array([0.0, 1.55, 0.0])
    for _ in range(90):
        scene.update(1 / 30)
        on = np.flatnonzero(scene.look_weight > 0)
        # No target: each looks at a partner's face, or at someone coming towards them.
        at_partner = np.zeros(len(on), bool)
        mine = scene.partner[on] >= 0
        at_partner[mine] = np.all(np.abs(scene.look_at[on[mine]] - scene.origin[scene.partner[on[mine]]] - face)
                                  < 1e-9, axis=1)
        coming = scene.crowd.oncoming(which=np.flatnonzero(scene.near))[on]
        at_coming = (coming >= 0) & np.all(np.abs(scene.look_at[on] - scene.origin[np.maximum(coming, 0)] - face)
                                           < 1e-9, axis=1)
        assert np.all(at_partner | at_coming)
        talked[on[at_partner]] = True
        watched[on[at_coming]] = True
    print(f"turned to talk: {talked[g >= 0].mean():.2f} of the members; watched someone coming: "
          f"{watched.mean():.2f} of everyone")
    assert talked[g >= 0].mean() > 0.5 and not talked[g < 0].any()
    assert watched[g < 0].any()
    with pytest.raises(SceneError, match="group_fraction"):
        SceneSettings(group_fraction=1.5)
    with pytest.raises(SceneError, match="group_sizes"):
        SceneSettings(group_sizes=(1.0, -1.0, 0.0))


def test_the_crowd_command_takes_the_share_in_groups(tmp_path, monkeypatch, capsys):
    from avatar_cli.main import main
    from runtime.app import crowd

    monkeypatch.setenv("AVATAR_LIBRARY", str(tmp_path / "no-library"))
    for share, expected in ((0.0, 0), (None, 6), (1.0, 10)):
        out = crowd(count=40, frames=1, record=tmp_path / f"f{share}", size=(160, 128), groups=share)
        print(share, out["groups"])
        assert (out["groups"] == 0) if expected == 0 else (out["groups"] >= expected)
    assert main(["crowd", "--count", "5", "--frames", "1", "--record", str(tmp_path / "b"), "--size", "160x128",
                 "--groups", "2"]) == 2
    assert "--groups 2.0: group_fraction 2.0: expected a share in [0, 1]" in capsys.readouterr().err


def test_the_crowd_writes_its_trajectories(tmp_path, monkeypatch, capsys):
    from avatar_cli.main import main
    from runtime.app import crowd
    from runtime.trajectories import COLUMNS

    monkeypatch.setenv("AVATAR_LIBRARY", str(tmp_path / "no-library"))
    path = tmp_path / "crowd.csv"
    out = crowd(count=20, frames=12, record=tmp_path / "f", size=(160, 128), trajectories=path, fps=30.0)
    assert out["trajectories"] == path
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(COLUMNS)
    table = np.loadtxt(path, delimiter=",", skiprows=1)
    assert table.shape == (12 * 20, len(COLUMNS))
    frame, time_s, ids, x, y, z, heading, speed, group = (table[:, k] for k in range(9))
    assert np.array_equal(frame, np.repeat(np.arange(12), 20)) and np.array_equal(ids, np.tile(np.arange(20), 12))
    assert np.allclose(np.diff(np.unique(time_s)), 1 / 30, atol=1e-4)
    last = table[frame == 11]
    assert np.allclose(last[:, 3:6], out["positions"], atol=1e-3)          # where the scene left them
    # A speed is the step just taken over the frame's time.
    xs, zs = x.reshape(12, 20), z.reshape(12, 20)
    step = np.hypot(np.diff(xs, axis=0), np.diff(zs, axis=0)) * 30
    assert np.abs(step - speed.reshape(12, 20)[1:]).max() < 0.05           # overlaps move a body a little too
    assert set(np.unique(group)) <= set(range(-1, 20)) and (group >= 0).any()
    # Refused up front, by name: a folder that is not there, a table not named .csv.
    assert main(["crowd", "--count", "5", "--frames", "1", "--record", str(tmp_path / "b"), "--size", "160x128",
                 "--trajectories", str(tmp_path / "nowhere" / "t.csv")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["crowd", "--count", "5", "--frames", "1", "--record", str(tmp_path / "b"), "--size", "160x128",
                 "--trajectories", str(tmp_path / "t.json")]) == 2
    assert ".csv table" in capsys.readouterr().err


def test_walkers_watch_the_person_coming_towards_them_until_they_pass(clips):
    # Two walking towards each other 6 m apart, a third beside the first walking the
    # same way: each of the two watches the other, the third watches the one coming,
    # nobody watches someone walking their way, and once past nobody looks back.
    start = np.array([[0.0, 0.0], [0.3, 6.0], [1.2, 0.0]])
    crowd = Crowd(start, RADIUS, 1.3, goal=np.array([[0.0, 20.0], [0.3, -20.0], [1.2, 20.0]]), seed=0,
                  settings=SteeringSettings(bounds=None, wander_strength=0.0))
    loco = Locomotion([clips], np.zeros(3, np.int64), crowd.position, np.array([0.0, np.pi, 0.0]))
    crowd.position = loco.position
    seen = []
    dt = 1 / 30
    for _ in range(150):
        loco.update(dt, crowd.desired_velocity(dt, loco.heading, loco.last_displacement / dt))
        crowd.resolve_overlaps()
        gap = crowd.position[1, 1] - crowd.position[0, 1]
        seen.append((gap, *crowd.oncoming()))
    seen = np.array(seen)
    walking = np.arange(len(seen)) >= 30                      # a second to get going
    approaching = walking & (seen[:, 0] > 1.0) & (seen[:, 0] < 3.5)      # within the 4 m they sense
    assert approaching.sum() > 10
    assert np.all(seen[approaching, 1] == 1) and np.all(seen[approaching, 2] == 0)
    assert np.all(seen[approaching, 3] == 1)                 # the third watches the one coming
    assert not np.any(seen[:, 1:] == 2)                      # nobody watches one walking their way
    assert np.all(seen[seen[:, 0] < -1.0, 1:] == -1)         # passed: nobody looks back
