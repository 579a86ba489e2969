"""The compiled crowd kernels (runtime._crowd_kernels, runtime._kernels.bind_multiply)
give what their numpy references give: the locomotion step, the steering's neighbour
terms and group places, the overlap projection and its pair search, the skinning
palette and the far characters' baked clip. Each frame of a dense crowd with groups,
jumps, standing agents turning to face each other and bounds is stepped by both from
the same state, for 90 frames."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from scipy.spatial import cKDTree

from motions.defaults import default_clips
from runtime._fast import crowd_kernels
from runtime.animation import LocomotionClips, far_clip
from runtime.crowd import Crowd, SteeringSettings
from runtime.locomotion import Locomotion
from runtime.navigation import read_scene
from runtime.skinning import skinning_matrices


@pytest.fixture(scope="module")
def clips():
    return LocomotionClips(default_clips(progress=False))


def _crowd(n=400, seed=0, **settings):
    rng = np.random.default_rng(seed)
    group = np.where(rng.random(n) < 0.5, rng.integers(0, n // 5, n), -1)
    pos = rng.uniform(-8, 8, (n, 2))                         # ~1.6 persons a m^2: dense
    s = SteeringSettings(bounds=(-9, -9, 9, 9), **settings)
    crowd = Crowd(pos, rng.uniform(0.22, 0.3, n), rng.uniform(0.8, 1.6, n), seed=seed, group=group, settings=s)
    crowd.dwell_left[rng.random(n) < 0.2] = 1.0              # some stand (groups gather in a circle)
    return crowd


def _pair(clips, crowd):
    """The crowd twice: compiled kernels and the numpy / scipy reference, each with its
    own locomotion (sharing its crowd's position array, as CrowdScene's do)."""
    out = []
    for backend in ("numba", "kdtree"):
        c = copy.deepcopy(crowd)
        c.backend = backend
        loco = Locomotion([clips], np.zeros(c.count, np.int64), c.position,
                          np.random.default_rng(1).uniform(-np.pi, np.pi, c.count), seed=2)
        loco.backend = "numba" if backend == "numba" else "numpy"
        c.position = loco.position
        out.append((c, loco))
    return out


def _sync(src, dst):
    """Copy the state of one (crowd, locomotion) into the other, so that each frame is
    compared from the same start (a dense crowd is chaotic: rounding differences of
    1e-16 grow over tens of frames)."""
    (a, la), (b, lb) = src, dst
    b.position[:] = a.position
    for k in ("wander", "goal", "dwell_left"):
        getattr(b, k)[:] = getattr(a, k)
    for k in ("heading", "yaw_rate", "speed", "phase", "idle_time", "jump_time", "last_displacement"):
        getattr(lb, k)[:] = getattr(la, k)


def _close(a, b, what, tol=1e-12):
    err = float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)), initial=0.0))
    assert err <= tol, f"{what}: compiled and numpy differ by {err:.3g}"


@pytest.mark.parametrize("settings", [{}, {"pass_right": 0.0, "headway_time": 0.0}])
def test_crowd_frames_match_the_numpy_reference(clips, settings):
    pair = _pair(clips, _crowd(**settings))
    (a, la), (b, lb) = pair
    dt = 1 / 30
    jumps = np.random.default_rng(3)
    firsts = []
    for f in range(90):
        va = a.desired_velocity(dt, la.heading, la.last_displacement / dt)
        vb = b.desired_velocity(dt, lb.heading, lb.last_displacement / dt)
        _close(va, vb, f"desired velocity, frame {f}")
        if f % 15 == 0:
            who = jumps.random(a.count) < 0.1
            la.trigger_jump(who)
            lb.trigger_jump(who)
        da = la.update(dt, va, a.facing())
        db = lb.update(dt, vb, b.facing())
        _close(da, db, f"displacement, frame {f}")
        fa, fb = a.resolve_overlaps(), b.resolve_overlaps()
        assert fa == fb
        firsts.append(fa)
        _close(a.position, b.position, f"positions after the projection, frame {f}")
        _close(la.heading, lb.heading, f"headings, frame {f}")
        _close(la.phase, lb.phase, f"gait phases, frame {f}")
        _sync(*pair)
    assert max(firsts) > 20                                   # the projection had work to do
    assert (la.jump_time >= 0).any() and (a.dwell_left > 0).any()


def test_group_places_match_the_reference():
    a = _crowd(seed=5)
    way = np.random.default_rng(6).normal(size=(a.count, 2))
    way /= np.linalg.norm(way, axis=1, keepdims=True)
    b = copy.deepcopy(a)
    b.backend = "kdtree"
    pa, pb = a._keep_together(way), b._keep_together(way)
    _close(pa, pb, "group pull")
    assert np.abs(pa).max() > 0.1


def test_near_pairs_equal_the_kdtree_pairs():
    rng = np.random.default_rng(0)
    for n, cut in ((2, 5.0), (300, 0.7), (3000, 1.2)):
        p = rng.uniform(-20, 20, (n, 2))
        p[1] = p[0]                                          # a coincident pair
        got = crowd_kernels().near_pairs(p[:, 0].copy(), p[:, 1].copy(), cut)
        ref = cKDTree(p).query_pairs(cut, output_type="ndarray")
        ref = ref[np.lexsort((ref[:, 1], ref[:, 0]))]
        assert np.array_equal(got, ref.reshape(-1, 2))


def test_coincident_bodies_are_separated_by_either_backend():
    for backend in ("numba", "kdtree"):
        c = Crowd(np.zeros((3, 2)), 0.25, 1.0, seed=0)
        c.backend = backend
        assert c.resolve_overlaps() == 3
        assert len(c.overlaps()) == 0 or c.overlaps().max() < 0.1


def test_skinning_palette_matches_numpy():
    rng = np.random.default_rng(0)
    g = rng.normal(size=(7, 19, 4, 4)).astype(np.float32)
    ib = rng.normal(size=(19, 4, 4))
    got = skinning_matrices(g, ib)
    assert got.dtype == np.float32 and got.shape == g.shape
    _close(got, skinning_matrices(g, ib, backend="numpy"), "bone matrices", tol=1e-5)
    _close(skinning_matrices(g[0], ib), skinning_matrices(g[0], ib, backend="numpy"), "one pose", tol=1e-5)


def test_far_clip_is_the_nearest_band(clips):
    rng = np.random.default_rng(0)
    w = rng.dirichlet(np.ones(3), 500)
    w = np.concatenate([w, np.zeros((500, 1))], 1)
    bw = clips.band_weights
    nearest = 1 + np.argmin(((w[:, None, :3] - bw[None, :, :3]) ** 2).sum(2), 1)
    got = far_clip(w, bw)
    fine = w[:, 1] + w[:, 2] >= 0.2
    assert np.array_equal(got[fine], nearest[fine]) and (got[~fine] == 0).all()


def test_obstacle_distances_match_the_reference():
    from pathlib import Path

    ob = read_scene(Path(__file__).resolve().parents[1] / "examples" / "plaza.json").obstacles
    rng = np.random.default_rng(0)
    p = rng.uniform(-17, 17, (20000, 2))
    p[:len(ob.circles)] = ob.circles[:, :2]                 # at the centres: the +X / face fallbacks
    p[len(ob.circles):len(ob.circles) + len(ob.boxes)] = ob.boxes[:, :2]
    (da, na), (db, nb) = ob.signed_distance(p), ob.signed_distance(p, backend="numpy")
    _close(da, db, "signed distance")
    _close(na, nb, "normals")
    assert (da < 0).sum() > 100


def test_mover_collisions_match_the_reference():
    from mover_crowd import carts_and_robot, tram

    rng = np.random.default_rng(0)
    hits = touching = 0
    for make in (carts_and_robot, tram):
        mv = make()
        for t in (0.0, 3.3, 17.2, 40.0):
            p = rng.uniform(-14, 14, (3000, 2))
            v = rng.normal(0.0, 1.2, (3000, 2))
            r = rng.uniform(0.2, 0.35, 3000)
            # a hundred bodies on a mover's surface, as the overlap projection leaves them
            sd, nrm = mv.obstacles(t).signed_distance(p[:100])
            p[:100] += (r[:100] - sd)[:, None] * nrm
            for step in (0.0, 0.25, 0.1):
                mv.backend = "numpy"
                want = mv._collisions(t, p, v, r, 2.5, step)
                mv.backend = "numba"
                got = mv._collisions(t, p, v, r, 2.5, step)
                for name, a, b in zip(("tau", "separation", "offset", "relative velocity"), got, want):
                    assert np.array_equal(np.isinf(a), np.isinf(b)), name
                    _close(np.where(np.isinf(a), 0.0, a), np.where(np.isinf(b), 0.0, b), name)
                hits += int(np.isfinite(want[0]).sum())
                touching += int((want[0] == 0).sum())
    assert hits > 1000 and touching > 100                  # both kinds of answer were compared
