"""Static obstacles and the crowd's way around them: signed distances against known
geometry, flow fields against the shortest way, agents that never stand in a wall, a
courtyard that traps straight-line goal seeking (the baseline, in the same run), scene
files with clear errors, and obstacles drawn in a rendered crowd."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh

from motions.defaults import default_clips
from runtime.animation import LocomotionClips
from runtime.crowd import Crowd, SteeringSettings
from runtime.locomotion import Locomotion
from runtime.navigation import (
    Navigation,
    NavigationError,
    Obstacles,
    box_mesh,
    cylinder_mesh,
    parse_scene,
    read_scene,
    spread_waypoints,
    straight_line,
)

RADIUS = 0.28


@pytest.fixture(scope="module")
def clips():
    return LocomotionClips(default_clips(progress=False))


# -- geometry --------------------------------------------------------------------------------


def test_signed_distance_of_circles_and_turned_boxes():
    ob = Obstacles(circles=[(0.0, 0.0, 1.0, 2.0)], boxes=[(5.0, 0.0, 0.25, 4.0, 0.0, 3.0)])
    d, n = ob.signed_distance([[2.0, 0.0], [0.0, 0.5], [5.0, 3.0], [6.0, 0.0], [5.0, 5.0], [3.0, 0.0]])
    assert np.allclose(d, [1.0, -0.5, -0.25, 0.75, 1.0, 1.75])
    assert np.allclose(n, [[1, 0], [0, 1], [1, 0], [1, 0], [0, 1], [-1, 0]])
    # Outside a corner: the distance to the corner, the normal along it.
    d, n = ob.signed_distance([[5.25 + 0.3, 4.0 + 0.4]])
    assert np.isclose(d[0], 0.5) and np.allclose(n[0], [0.6, 0.8])
    # A box 2 x 4 m turned 90 degrees spans 4 m along x and 2 m along z.
    turned = Obstacles(boxes=[(0.0, 0.0, 1.0, 2.0, math.pi / 2, 1.0)])
    d, _ = turned.signed_distance([[2.5, 0.0], [0.0, 1.5], [0.0, 0.0]])
    assert np.allclose(d, [0.5, 0.5, -1.0])
    # No obstacles: infinitely far.
    assert np.isinf(Obstacles().signed_distance([[0.0, 0.0]])[0][0])


def test_obstacles_reject_bad_figures():
    with pytest.raises(NavigationError, match="> 0"):
        Obstacles(circles=[(0, 0, -1, 2)])
    with pytest.raises(NavigationError, match="finite"):
        Obstacles(boxes=[(0, 0, 1, 1, float("nan"), 2)])


def test_primitives_are_closed_and_placed_where_the_obstacles_are():
    for mesh, volume in ((box_mesh(), 4.0), (cylinder_mesh(64), math.pi)):
        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
        assert tm.is_watertight and tm.volume > 0                       # outward faces
        assert abs(tm.volume - volume) < 0.01 * volume
    ob = Obstacles(circles=[(3.0, -2.0, 0.5, 2.0)], boxes=[(0.0, 4.0, 1.0, 0.2, 0.3, 2.5)])
    mc, mb = ob.model_matrices()
    for mesh, m in ((cylinder_mesh(64), mc[0]), (box_mesh(), mb[0])):
        v = mesh.vertices @ m[:3, :3].T + m[:3, 3]
        sd, _ = ob.signed_distance(v[:, [0, 2]])
        assert abs(sd.max()) < 1e-5                 # its outline on the obstacle's, nothing outside
        assert abs(v[:, 1].max() - m[1, 1]) < 1e-6 and abs(v[:, 1].min()) < 1e-6


# -- flow fields -----------------------------------------------------------------------------------


def _walk(nav, start, waypoint, step=0.05, limit=4000):
    p = np.array([start], np.float64)
    length, closest = 0.0, np.inf
    for _ in range(limit):
        d, v = nav.sample(p, [waypoint])
        if d[0] < 0.1:
            return p[0], length, closest
        p = p + step * v
        length += step
        closest = min(closest, float(nav.obstacles.signed_distance(p)[0][0]))
    return p[0], length, closest


def test_flow_fields_lead_around_a_wall_by_nearly_the_shortest_way():
    ob = Obstacles(boxes=[(0.0, 0.0, 0.25, 4.0, 0.0, 3.0)])                # a wall along z, 8 m long
    nav = Navigation(ob, (-10, -10, 10, 10), [[-4.0, 0.0], [4.0, 0.0]], cell=0.5, clearance=0.35)
    # The shortest way from (4, 0) to (-4, 0) keeping 0.35 m off the wall passes its
    # ends: two legs to (+-0.6, 4.35) and the 1.2 m across the end.
    shortest = 2 * math.hypot(3.4, 4.35) + 1.2
    end, length, closest = _walk(nav, (4.0, 0.0), 0)
    assert np.linalg.norm(end - [-4.0, 0.0]) < 0.2
    assert closest >= 0.3                                                  # never nearer than the clearance
    assert length <= 1.1 * shortest, (length, shortest)
    d, _ = nav.sample([[4.0, 0.0]], [0])
    assert abs(d[0] - shortest) <= 0.1 * shortest                          # the field's own distance
    # Standing on the ridge behind the wall (either way is as short) does not stall.
    end, _, _ = _walk(nav, (0.9, 0.0), 0)
    assert np.linalg.norm(end - [-4.0, 0.0]) < 0.2


def test_the_crowd_on_the_grid_has_its_density_and_velocity():
    nav = Navigation(Obstacles(), (-10, -10, 10, 10), [[-8.0, 0.0], [8.0, 0.0]], cell=0.5, clearance=0.35)
    # People on a 0.8 m lattice over a 6 x 6 m square: 1.56 a square metre, walking +x
    # at 1.2 m/s; one more standing far off.
    g = np.arange(-3.0, 3.01, 0.8)
    block = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    pos = np.concatenate([block, [[7.0, 7.0]]])
    vel = np.concatenate([np.tile([1.2, 0.0], (len(block), 1)), [[0.0, 0.0]]])
    density, flow = nav.crowd_fields(pos, vel)
    centre = density[18:23, 18:23]                                  # cells within 1 m of (0, 0)
    assert abs(centre.mean() - 1 / 0.64) < 0.1 * (1 / 0.64), centre.mean()
    assert np.allclose(flow[18:23, 18:23], [1.2, 0.0], atol=1e-6)
    assert abs(density.sum() * 0.25 - len(pos)) < 0.5                 # everyone counted once
    assert density[0:4, 0:4].max() < 1e-3                           # nobody far from them
    with pytest.raises(NavigationError, match="density_range"):
        nav.replan(pos, vel, density_range=(2.0, 1.0))
    from runtime.crowd import CrowdError
    with pytest.raises(CrowdError, match="replan_interval"):
        SteeringSettings(replan_interval=-1.0)


def test_replanned_ways_go_round_a_standing_crowd_but_walk_with_a_stream():
    # An open square; the waypoint 8 m to the west. Between, a 4 x 4 m block of people
    # at 2.5 a square metre: standing, the way goes round them; walking west at the
    # free speed, it goes straight through, with the stream.
    nav = Navigation(Obstacles(), (-12, -12, 12, 12), [[-8.0, 0.0], [8.0, 0.0]], cell=0.5, clearance=0.35)
    g = np.arange(-2.0, 2.01, 0.63)
    block = np.stack(np.meshgrid(g - 2.0, g), -1).reshape(-1, 2)    # centred on (-2, 0)
    _, straight, _ = _walk(nav, (4.0, 0.0), 0)
    paths = {}
    for name, v in (("standing", (0.0, 0.0)), ("with", (-1.3, 0.0)), ("against", (1.3, 0.0))):
        nav.replan(block, np.tile(v, (len(block), 1)), [0], free_speed=1.3)
        p = np.array([[4.0, 0.0]])
        furthest = 0.0
        for _ in range(800):
            d, w = nav.sample(p, [0])
            if d[0] < 0.1:
                break
            p = p + 0.05 * w
            furthest = max(furthest, abs(float(p[0, 1])))
        paths[name] = furthest
        assert np.linalg.norm(p[0] - [-8.0, 0.0]) < 0.2, name    # every way still arrives
    assert nav.density.max() > 2.0
    print(f"\nfarthest from the straight line: {paths} (m); straight way {straight:.2f} m")
    assert paths["standing"] >= 2.0 and paths["against"] >= 2.0     # round the block's side (2 m)
    assert paths["with"] <= 0.3
    # An empty crowd plans the shortest ways again.
    nav.replan(np.zeros((0, 2)), np.zeros((0, 2)))
    _, length, _ = _walk(nav, (4.0, 0.0), 0)
    assert length <= 1.02 * 12.0


def test_waypoints_must_be_free_and_inside():
    ob = Obstacles(circles=[(0.0, 0.0, 1.0, 2.0)])
    with pytest.raises(NavigationError, match="waypoint 1 .* of an obstacle"):
        Navigation(ob, (-5, -5, 5, 5), [[3.0, 3.0], [0.5, 0.0]])
    with pytest.raises(NavigationError, match="outside the bounds"):
        Navigation(ob, (-5, -5, 5, 5), [[3.0, 3.0], [9.0, 0.0]])
    wp = spread_waypoints(ob, (-5, -5, 5, 5), 8, seed=2)
    assert len(wp) == 8 and np.all(ob.signed_distance(wp)[0] > 0.8)
    assert min(np.linalg.norm(a - b) for i, a in enumerate(wp) for b in wp[i + 1:]) > 1.5     # spread


# -- crowds ---------------------------------------------------------------------------------------


def _simulate(clips, crowd, seconds, dt=1 / 30):
    n = crowd.count
    loco = Locomotion([clips], np.zeros(n, np.int64), crowd.position,
                      np.random.default_rng(0).uniform(-np.pi, np.pi, n))
    crowd.position = loco.position
    deepest, worst_overlap = 0.0, 0.0
    obstacles = crowd.navigation.obstacles
    for _ in range(int(seconds / dt)):
        loco.update(dt, crowd.desired_velocity(dt, loco.heading, loco.last_displacement / dt))
        crowd.resolve_overlaps()
        sd, _ = obstacles.signed_distance(crowd.position)
        deepest = max(deepest, float((crowd.radius - sd).max()))
        o = crowd.overlaps()
        worst_overlap = max(worst_overlap, float(o.max()) if len(o) else 0.0)
    return deepest, worst_overlap


#: A courtyard open to +z (three walls round (0, 0)) and a waypoint behind its back wall.
COURTYARD = Obstacles(boxes=[(0.0, -3.0, 4.0, 0.2, 0.0, 3.0), (-4.0, 0.0, 0.2, 3.0, 0.0, 3.0),
                             (4.0, 0.0, 0.2, 3.0, 0.0, 3.0)])


def test_agents_walk_out_of_a_courtyard_that_traps_straight_line_seeking(clips):
    # 12 agents inside the courtyard, all heading for the waypoint 6 m behind its back
    # wall: the straight line runs into the wall, which pushes straight back.
    rng = np.random.default_rng(4)
    start = np.stack([rng.uniform(-3.0, 3.0, 12), rng.uniform(-2.0, 2.0, 12)], 1)
    reached = {}
    for name in ("flow", "straight"):
        nav = Navigation(COURTYARD, (-12, -12, 12, 12), [[0.0, -9.0], [0.0, 9.0]], 0.5, RADIUS + 0.05)
        if name == "straight":
            nav = straight_line(nav)
        crowd = Crowd(start.copy(), RADIUS, 1.2, settings=SteeringSettings(bounds=(-12, -12, 12, 12)), seed=3,
                      navigation=nav)
        crowd.waypoint[:] = 0
        crowd.goal = nav.waypoints[crowd.waypoint].copy()
        deepest, _ = _simulate(clips, crowd, 30.0)
        reached[name] = int((crowd.goals_reached > 0).sum())
        assert deepest <= 1e-6, f"{name}: a body {deepest * 1000:.1f} mm inside a wall"
    # Around the courtyard's wall (about 17 m at 1.2 m/s) every agent gets there in 30 s.
    assert reached["flow"] == 12, reached
    assert reached["straight"] <= 2, reached


def test_a_crowd_crosses_walls_and_pillars_without_entering_them(clips):
    # 150 agents between four waypoints on either side of a wall with two 3 m gaps,
    # round three pillars, for 60 s.
    ob = Obstacles(circles=[(-6.0, 6.0, 1.0, 3.0), (6.0, 6.0, 1.0, 3.0), (0.0, -8.0, 1.5, 3.0)],
                   boxes=[(-10.0, 0.0, 5.0, 0.3, 0.0, 2.5), (1.0, 0.0, 3.0, 0.3, 0.0, 2.5),
                          (11.0, 0.0, 4.0, 0.3, 0.0, 2.5)])
    bounds = (-15, -15, 15, 15)
    nav = Navigation(ob, bounds, [[-10, -10], [10, -10], [-10, 10], [10, 10]], 0.5, RADIUS + 0.05)
    rng = np.random.default_rng(0)
    pos = rng.uniform(-14, 14, (150, 2))
    for _ in range(50):
        bad = ob.signed_distance(pos)[0] < 0.4
        pos[bad] = rng.uniform(-14, 14, (int(bad.sum()), 2))
    crowd = Crowd(pos, RADIUS, rng.uniform(1.0, 1.5, 150), settings=SteeringSettings(bounds=bounds), seed=1,
                  navigation=nav)
    deepest, worst_overlap = _simulate(clips, crowd, 60.0)
    print(f"\n150 agents, 60 s: {int(crowd.goals_reached.sum())} waypoints reached, "
          f"{int((crowd.goals_reached == 0).sum())} agents reached none; deepest in an obstacle "
          f"{deepest * 1000:.2f} mm; worst overlap {100 * worst_overlap:.1f} % of a radius")
    assert deepest <= 1e-6
    assert worst_overlap <= 0.10
    assert (crowd.goals_reached == 0).sum() <= 0.05 * crowd.count
    assert crowd.goals_reached.sum() >= 1.5 * crowd.count


# -- scene files -----------------------------------------------------------------------------------


def test_scene_files_read_back_and_name_their_errors(tmp_path):
    scene = {"bounds": [-20, -20, 20, 20],
             "obstacles": [{"circle": [0, 0, 1.5], "height": 3.0}, {"box": [5, 0, 8, 0.4], "yaw": 30}],
             "waypoints": [[-15, -15], [15, 15]]}
    path = tmp_path / "plaza.json"
    path.write_text(json.dumps(scene))
    layout = read_scene(path)
    assert layout.bounds == (-20.0, -20.0, 20.0, 20.0)
    assert layout.obstacles.circles.tolist() == [[0.0, 0.0, 1.5, 3.0]]
    assert np.allclose(layout.obstacles.boxes, [[5.0, 0.0, 4.0, 0.2, math.radians(30), 2.0]])
    assert parse_scene({"obstacles": layout.obstacles.to_json()}).obstacles.boxes.tolist() == \
        layout.obstacles.boxes.tolist()
    bad = {                                  # what each edit breaks, and what the error says
        "nope": (lambda s: s.update(extra=1), "unknown key"),
        "shape": (lambda s: s["obstacles"].append({"circle": [1, 2]}), r"obstacle 2: circle \[x, z, radius\]"),
        "both": (lambda s: s["obstacles"].append({"circle": [1, 2, 3], "box": [1, 2, 3, 4]}), "either"),
        "yaw": (lambda s: s["obstacles"][0].update(yaw=3), "a circle has no yaw"),
        "size": (lambda s: s["obstacles"][1].update(box=[5, 0, -8, 0.4]), "> 0"),
        "bounds": (lambda s: s.update(bounds=[20, -20, -20, 20]), "xmin < xmax"),
        "waypoints": (lambda s: s.update(waypoints=[[0, "a"]]), "waypoint 0"),
    }
    for edit, message in bad.values():
        data = json.loads(json.dumps(scene))
        edit(data)
        path.write_text(json.dumps(data))
        with pytest.raises(NavigationError, match=message):
            read_scene(path)
    path.write_text("{not json")
    with pytest.raises(NavigationError, match="plaza.json.*not readable JSON"):
        read_scene(path)
    with pytest.raises(NavigationError, match="does not exist"):
        read_scene(tmp_path / "missing.json")


def test_a_recorded_crowd_shows_its_obstacles(tmp_path, monkeypatch, capsys):
    """``avatar crowd --scene``: the obstacles stand where the file puts them (their
    pixels differ from the empty scene, in the columns' and the kiosk's colours), the
    characters walk among them, and a bad file is one line."""
    from crowd_pixels import characters_seen, empty_frame, frames_of

    from avatar_cli.main import main
    from runtime.app import crowd

    monkeypatch.setenv("AVATAR_LIBRARY", str(tmp_path / "no-library"))
    scene = {"bounds": [-8, -8, 8, 8],
             "obstacles": [{"circle": [-3, 0, 0.6], "height": 2.5}, {"box": [3, 0, 2, 1.2], "yaw": 20, "height": 2.2}],
             "waypoints": [[-6, -6], [6, 6], [-6, 6], [6, -6]]}
    path = tmp_path / "plaza.json"
    path.write_text(json.dumps(scene))
    out = crowd(count=24, seed=2, record=tmp_path / "frames", frames=3, size=(320, 240), scene=path)
    assert out["obstacles"].count == 2 and out["count"] == 24
    frame = frames_of(tmp_path / "frames")[-1]
    cam = out["camera"]
    empty = empty_frame(cam)
    for centre, colour in (((-3.0, 1.2, 0.0), (150, 156, 166)), ((3.0, 1.1, 0.0), (176, 168, 156))):
        px, depth = cam.project(np.array([centre]))
        x, y = int(px[0, 0]), int(px[0, 1])
        assert depth[0] > 0 and 0 <= x < 320 and 0 <= y < 240
        patch = frame[y - 2:y + 3, x - 2:x + 3].reshape(-1, 3).astype(int)
        assert (np.abs(patch - empty[y - 2:y + 3, x - 2:x + 3].reshape(-1, 3)).max(1) > 24).mean() > 0.5
        # Lit grey: its own hue (the sun and sky scale it), not the ground's or the sky's.
        mean = patch.mean(0)
        assert np.abs(mean / mean.sum() - np.array(colour) / sum(colour)).max() < 0.05, (mean, colour)
    assert characters_seen(frame, empty, cam, out["positions"], 1.7) >= 8
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"obstacles": [{"circle": [0, 0]}]}))
    assert main(["crowd", "--count", "5", "--frames", "1", "--record", str(tmp_path / "b"), "--size", "160x128",
                 "--scene", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert any("bad.json: obstacle 0: circle [x, z, radius]" in line for line in err), err


def test_obstacles_stand_on_a_sloping_ground():
    from runtime import GLContext, Renderer
    from runtime.population import Population, mannequin_avatar
    from runtime.scene import CrowdScene, HeightField, SceneSettings

    pop = Population.from_avatars([mannequin_avatar()], 10, seed=0)
    ground = HeightField.plane(slope_x=0.1)
    layout = parse_scene({"obstacles": [{"box": [3, 0, 2, 2]}, {"circle": [-4, 1, 0.5]}]})
    scene = CrowdScene(pop, SceneSettings(layout=layout), ground=ground)
    with GLContext(160, 120) as gl, Renderer(gl) as r:
        scene.attach(r)
        placed = [m for _, model in scene._gpu["obstacles"] for m in model]
    # The box spans x 2..4, the column x -4.5..-3.5: each stands at the lowest ground
    # under it, so no edge floats.
    assert sorted(round(float(m[1, 3]), 6) for m in placed) == [-0.45, 0.2]


def test_agents_stand_at_a_waypoint_for_its_dwell(clips):
    # Two waypoints 12 m apart, the first with a 4-6 s dwell: agents arriving there stand
    # (the locomotion slows to the idle clip) about that long, then walk on.
    layout = parse_scene({"bounds": [-10, -10, 10, 10],
                          "waypoints": [{"at": [-6, 0], "dwell": [4, 6]}, [6, 0]]})
    assert layout.dwell.tolist() == [[4.0, 6.0], [0.0, 0.0]]
    nav = Navigation(layout.obstacles, layout.bounds, layout.waypoints, 0.5, RADIUS + 0.05, dwell=layout.dwell)
    n = 6
    crowd = Crowd(np.stack([np.full(n, 3.0), np.linspace(-3, 3, n)], 1), RADIUS, 1.2,
                  settings=SteeringSettings(bounds=layout.bounds), seed=2, navigation=nav)
    crowd.waypoint[:] = 0
    crowd.goal = nav.waypoints[crowd.waypoint].copy()
    loco = Locomotion([clips], np.zeros(n, np.int64), crowd.position, np.zeros(n))
    crowd.position = loco.position
    dt = 1 / 30
    stood = np.zeros(n)               # seconds spent standing at the first waypoint
    slow_while_standing = []
    for _ in range(int(30 / dt)):
        loco.update(dt, crowd.desired_velocity(dt, loco.heading, loco.last_displacement / dt))
        crowd.resolve_overlaps()
        standing = crowd.dwell_left > 0
        stood += standing * dt
        if standing.any():
            slow_while_standing.append(float(np.median(loco.speed[standing])))
    print(f"\nstood {stood.round(1)} s, median speed while standing {np.median(slow_while_standing):.3f} m/s, "
          f"waypoints reached {crowd.goals_reached}")
    assert np.all((stood > 3.9) & (stood < 6.1 * 2)), stood      # each stood there once or twice
    assert np.median(slow_while_standing) < 0.2                    # standing, not walking on the spot
    assert np.all(crowd.goals_reached >= 2)                        # and walked on
    with pytest.raises(NavigationError, match=r"waypoint 0: dwell .*0 <= min <= max"):
        parse_scene({"waypoints": [{"at": [0, 0], "dwell": [5, 2]}, [1, 1]]})


def test_passing_on_the_right_and_replanning_round_the_crowd_unjam_the_plaza(clips):
    # 300 agents crossing the demo's plaza (walls with two 3 m gaps, columns, kiosks,
    # waypoints that hold agents a while) for 60 s, the same start each time:
    # 1. along the shortest ways, with no side to pass on, oncoming agents block each
    #    other in the gaps (four other seeds: 275-369 waypoints);
    # 2. passing on the right forms lanes (349-418);
    # 3. replanning round the crowd every 2 s (the default) also sends the streams
    #    through different gaps and round the queues (424-565; agents that reached none
    #    on average 86, 54 and 26.5; SteeringSettings doc).
    from pathlib import Path

    layout = read_scene(Path(__file__).resolve().parents[1] / "examples" / "plaza.json")
    ob = layout.obstacles
    rng = np.random.default_rng(10)
    start = rng.uniform(-15, 15, (300, 2))
    for _ in range(100):
        bad = ob.signed_distance(start)[0] < 0.4
        start[bad] = rng.uniform(-15, 15, (int(bad.sum()), 2))
    reached, stuck = {}, {}
    for name, share, interval in (("no passing", 0.0, 0.0), ("passing", 0.3, 0.0), ("replanned", 0.3, 2.0)):
        nav = Navigation(ob, layout.bounds, layout.waypoints, 0.5, RADIUS + 0.05, dwell=layout.dwell)
        steer = SteeringSettings(bounds=layout.bounds, pass_right=share, replan_interval=interval)
        crowd = Crowd(start.copy(), RADIUS, np.random.default_rng(20).uniform(1.0, 1.5, 300), settings=steer,
                      seed=0, navigation=nav)
        deepest, _ = _simulate(clips, crowd, 60.0)
        reached[name] = int(crowd.goals_reached.sum())
        stuck[name] = int((crowd.goals_reached == 0).sum())
        assert deepest <= 1e-6
    print(f"\nplaza, 300 agents, 60 s: waypoints reached {reached}, agents that reached none {stuck}")
    assert reached["passing"] >= 1.2 * reached["no passing"], reached
    assert stuck["passing"] < stuck["no passing"], stuck
    assert reached["replanned"] >= 1.15 * reached["passing"], reached
    assert stuck["replanned"] < stuck["passing"], stuck


#: A wall across the square with a 1.4 m gap on the straight way and a 6 m gap 13 m aside.
GAPS = Obstacles(boxes=[(-10.35, 0.0, 9.65, 0.2, 0.0, 2.5), (5.35, 0.0, 4.65, 0.2, 0.0, 2.5),
                        (18.0, 0.0, 2.0, 0.2, 0.0, 2.5)])


def test_replanning_sends_a_crowd_from_a_jammed_gap_to_a_wider_one(clips):
    # 120 agents in a block south of the wall, all heading for a waypoint 10 m north of
    # the narrow gap (then back south). Along the shortest ways everyone queues at the
    # narrow gap; replanned round the crowd, the queue's cost sends some the long way,
    # through the wide gap, and the queue itself flows better.
    n, bounds = 120, (-20, -14, 20, 14)
    rng = np.random.default_rng(0)
    start = np.stack([rng.uniform(-5, 5, n), rng.uniform(-12, -3, n)], 1)
    speed = rng.uniform(1.1, 1.4, n)
    reached, wide = {}, {}
    for interval in (0.0, 2.0):
        nav = Navigation(GAPS, bounds, [[0.0, 10.0], [0.0, -13.0]], 0.5, RADIUS + 0.05)
        crowd = Crowd(start.copy(), RADIUS, speed, settings=SteeringSettings(bounds=bounds, replan_interval=interval),
                      seed=1, navigation=nav)
        crowd.waypoint[:] = 0
        crowd.goal = nav.waypoints[crowd.waypoint].copy()
        loco = Locomotion([clips], np.zeros(n, np.int64), crowd.position, np.zeros(n))
        crowd.position = loco.position
        through_wide = np.zeros(n, bool)
        dt = 1 / 30
        for _ in range(int(40 / dt)):
            loco.update(dt, crowd.desired_velocity(dt, loco.heading, loco.last_displacement / dt))
            crowd.resolve_overlaps()
            through_wide |= (np.abs(crowd.position[:, 1]) < 0.5) & (crowd.position[:, 0] > 9.0)
        reached[interval] = int((crowd.goals_reached > 0).sum())
        wide[interval] = int(through_wide.sum())
    print(f"\n120 agents, narrow and wide gap, 40 s: reached the waypoint {reached}, "
          f"through the wide gap {wide}")
    assert wide[0.0] == 0                        # the shortest ways all lead through the narrow gap
    assert wide[2.0] >= 10
    assert reached[2.0] >= 1.5 * reached[0.0], reached


def test_the_grounds_edge_is_a_wall_for_the_plans():
    # a fence from x = 8.5 to the edge but for a slot: 0.5 m (no body fits) or 1.5 m
    def way(end):
        half = 0.5 * (end - 8.5)
        fence = Obstacles(np.zeros((0, 4)), np.array([[8.5 + half, 0.0, half, 0.15, 0.0, 1.0]]))
        nav = Navigation(fence, (-16, -16, 16, 16), np.array([[14.0, -5.0], [14.0, 5.0]]), 0.5, 0.33)
        d, _ = nav.sample(np.array([[14.0, -5.0]]), np.array([1]))
        return float(d[0])
    round_the_end = 2 * np.hypot(14.0 - 8.5, 5.0)
    assert way(15.5) >= round_the_end - 0.5             # the 0.5 m slot at the edge is no way
    assert way(14.5) < 11.0                             # the 1.5 m one is
