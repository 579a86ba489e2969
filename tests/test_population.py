"""A crowd population from the avatar library: subjects and captures sampled, each
distinct capture loaded and retargeted once (cached in memory and on disk); glTF
characters (CesiumMan) join; avatars facing another way are turned to face +Z."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from avatars.library import Library
from capture.subjects import HumanShape, MeshingSettings, parametric_human
from runtime.population import (
    Population,
    PopulationError,
    RetargetCache,
    face_forward,
    load_gltf_kind,
    mannequin_avatar,
    rest_facing,
)
from runtime.scene import CrowdScene, SceneSettings

MESH = MeshingSettings(voxel=0.03)


def human(height, shirt=(46, 94, 164)):
    return parametric_human(HumanShape(height=height, shirt=shirt), MESH).to_avatar()


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    root = tmp_path_factory.mktemp("lib")
    lib = Library.open(root, create=True)
    lib.add_subject("ana")
    lib.add_subject("ben")
    lib.add_subject("cleo")
    lib.add_capture("ana", human(1.62, (200, 60, 60)), "2026-01-01T10:00:00+00:00")
    lib.add_capture("ana", human(1.64, (200, 60, 60)), "2026-02-01T10:00:00+00:00")
    lib.add_capture("ben", human(1.85), "2026-01-05T10:00:00+00:00")
    lib.add_capture("cleo", human(1.70, (60, 160, 60)), "2026-01-07T10:00:00+00:00")
    return lib


def test_from_library_latest(library):
    cache = RetargetCache()
    pop = Population.from_library(library, count=30, seed=4, cache=cache)
    assert pop.count == 30
    names = {k.name.split("/")[0] for k in pop.kinds}
    assert names <= {"ana", "ben", "cleo"} and len(names) >= 2
    # latest only: ana's kind is her February capture
    for k in pop.kinds:
        if k.name.startswith("ana/"):
            assert k.name.endswith(library.latest("ana").id)
    assert cache.computed == len(pop.kinds)                  # one retarget per distinct capture
    assert np.all(np.diff(pop.kind_of) >= 0)                  # ordered by kind
    assert sum(b - a for a, b in pop.ranges()) == 30
    for k in pop.kinds:                                       # clips on the avatar's own skeleton
        assert k.clips.skeleton is k.avatar.skeleton or \
            k.clips.skeleton.topology_difference(k.avatar.skeleton) is None
        assert 0.6 < k.clips.speeds[0] < 1.3


def test_retarget_cache_is_reused(library):
    cache = RetargetCache()
    a = Population.from_library(library, count=20, seed=1, cache=cache)
    computed = cache.computed
    b = Population.from_library(library, count=40, seed=2, cache=cache)
    assert cache.computed == computed + len({k.name for k in b.kinds} - {k.name for k in a.kinds})
    assert cache.memory_hits >= len({k.name for k in b.kinds} & {k.name for k in a.kinds})
    # a new process (a fresh cache) reads the files written next to the captures
    fresh = RetargetCache()
    c = Population.from_library(library, count=20, seed=1, cache=fresh)
    assert fresh.computed == 0 and fresh.disk_hits == len(c.kinds)
    capture = library.latest("ben")
    assert list((capture.path / "retarget").glob("*.npz"))
    library.verify(capture)                                   # the cache does not damage the capture


def test_all_captures(library):
    pop = Population.from_library(library, count=60, seed=0, captures="all")
    ana = {k.name for k in pop.kinds if k.name.startswith("ana/")}
    assert len(ana) == 2


def test_gltf_guests_join(library, shared_data):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cesium = load_gltf_kind(shared_data / "gltf" / "CesiumMan.glb")
    assert abs(rest_facing(cesium.avatar)) < np.radians(5)    # CesiumMan faces +X in its file
    assert cesium.avatar.bind_error() < 1e-4
    pop = Population.from_library(library, count=10, seed=0).add(cesium, 5)
    assert pop.count == 15 and pop.kinds[-1] is cesium
    scene = CrowdScene(pop, SceneSettings(near_count=8))
    for _ in range(10):
        scene.update(1 / 30)
    assert np.isfinite(scene.crowd.position).all()
    assert sum(len(d["near"]) for d in scene.draw_data) == 8


def test_files_outside_a_library_are_cached_in_the_user_cache(shared_data, tmp_path, monkeypatch):
    # A GLB's folder may be read-only or someone else's (the test data): the retargeted
    # clips go to the user's cache, never beside the file, and a second process reads them.
    monkeypatch.setenv("RAPID_AVATAR_CACHE", str(tmp_path / "cache"))
    folder = tmp_path / "downloads"
    folder.mkdir()
    glb = folder / "CesiumMan.glb"
    glb.write_bytes((shared_data / "gltf" / "CesiumMan.glb").read_bytes())
    first = RetargetCache()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        load_gltf_kind(glb, cache=first)
        assert first.computed == 1
        assert sorted(p.name for p in folder.iterdir()) == ["CesiumMan.glb"]
        assert len(list((tmp_path / "cache" / "retarget").glob("*.npz"))) == 1
        second = RetargetCache()
        load_gltf_kind(glb, cache=second)
    assert second.computed == 0 and second.disk_hits == 1


def test_face_forward_turns_an_avatar():
    av = mannequin_avatar()
    from motions import quat
    from runtime.skinning import pose_bones

    # turn the mannequin to face +X by rotating everything, then back
    q = np.array([0.0, np.sin(np.pi / 4), 0.0, np.cos(np.pi / 4)])
    r = quat.to_matrix(q)
    from avatars import Avatar, SkinnedMesh
    from motions import Skeleton

    sk = av.skeleton
    rt = np.array(sk.rest_translation)
    rr = np.array(sk.rest_rotation)
    rt[0] = r @ rt[0]
    rr[0] = quat.multiply(q, rr[0])
    m = av.mesh
    rot4 = np.eye(4)
    rot4[:3, :3] = r
    turned = Avatar(SkinnedMesh((m.vertices @ r.T).astype(np.float32), m.faces, m.joints, m.weights,
                                (m.inverse_bind @ np.linalg.inv(rot4)).astype(np.float32), colors=m.colors),
                    Skeleton(sk.names, sk.parents, rt, rr))
    assert rest_facing(turned) == pytest.approx(np.pi / 2, abs=1e-6)
    back = face_forward(turned)
    assert rest_facing(back) == pytest.approx(0.0, abs=1e-6)
    assert np.abs(back.mesh.vertices - m.vertices).max() < 1e-5
    b = pose_bones(back.skeleton, back.mesh.inverse_bind, back.skeleton.rest_rotation[None])
    assert np.abs(b - np.eye(4)).max() < 1e-5


def test_errors(tmp_path):
    lib = Library.open(tmp_path / "empty", create=True)
    with pytest.raises(PopulationError, match="no subject with a readable capture"):
        Population.from_library(lib, count=3)
    with pytest.raises(PopulationError, match="captures"):
        Population.from_library(lib, count=3, captures="some")


def test_non_humanoid_captures_are_left_out_with_a_note(tmp_path):
    from avatars.synthetic import tube_avatar
    from runtime.population import PopulationWarning

    lib = Library.open(tmp_path / "lib", create=True)
    lib.add_subject("ana")
    lib.add_subject("pipe")
    lib.add_capture("ana", human(1.7), "2026-01-01T10:00:00+00:00")
    lib.add_capture("pipe", tube_avatar(), "2026-01-01T10:00:00+00:00")
    with pytest.warns(PopulationWarning, match=r"left out of the crowd \(1 of 2 captures\): pipe/"):
        pop = Population.from_library(lib, count=20, seed=1, cache=RetargetCache(disk=False))
    assert pop.count == 20 and [k.name.split("/")[0] for k in pop.kinds] == ["ana"]
    only_pipe = Library.open(tmp_path / "lib2", create=True)
    only_pipe.add_subject("pipe")
    only_pipe.add_capture("pipe", tube_avatar(), "2026-01-01T10:00:00+00:00")
    with pytest.raises(PopulationError, match="no sampled capture could be used"):
        Population.from_library(only_pipe, count=3, cache=RetargetCache(disk=False))


# --------------------------------------------------------------------------- the crowd's motion set


@pytest.fixture(scope="module")
def cmu_walk(shared_data):
    from motions import bvh

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return bvh.read(shared_data / "bvh" / "cmu" / "cmu_02_walk.bvh", scale=0.056444)


def test_a_crowd_walks_with_imported_motion_capture(cmu_walk):
    # CMU's walk, cut to a cycle and looped on import, replaces the default walk: it is
    # retargeted onto the canonical skeleton as the default set is, and the locomotion
    # reads its own speed from it.
    from motions.defaults import default_clips
    from motions.editing import ClipEdit, edit_clip
    from motions.ops import loop_seam_report
    from runtime.animation import LocomotionClips
    from runtime.population import motion_set

    cycle, report = edit_clip(cmu_walk, ClipEdit(trim=(0.5, 2.5), loop=True, name="cmu walk"))
    clips = motion_set({"walk": cycle})
    defaults = default_clips()
    assert set(clips) == set(defaults) and clips["walk"].name == "walk (cmu walk)"
    for name in ("idle", "run", "jump", "turn"):
        assert clips[name].name == defaults[name].name
        np.testing.assert_array_equal(clips[name].rotations, defaults[name].rotations)
    walk = clips["walk"]
    assert walk.skeleton.topology_difference(defaults["walk"].skeleton) is None
    assert loop_seam_report(walk).pop.max() < 0.5
    root = cycle.root_translation
    speed = np.linalg.norm(root[-1, [0, 2]] - root[0, [0, 2]]) / cycle.duration    # CMU: 1.2 m/s
    loco = LocomotionClips(clips)
    assert loco.speeds[0] == pytest.approx(speed, rel=0.15), (loco.speeds[0], speed)
    pop = Population.from_avatars([mannequin_avatar(1.7)], 6, clips=clips)
    assert pop.kinds[0].clips.speeds[0] == pytest.approx(loco.speeds[0], rel=0.15)


def test_the_motion_set_refuses_what_it_cannot_loop_or_place(cmu_walk):
    from motions import ClipError
    from runtime.animation import AnimationError
    from runtime.population import motion_set

    piece = cmu_walk.slice(60, 301)                                   # 2 s, not one cycle
    with pytest.raises(ClipError, match="not one cycle.*--loop"):
        motion_set({"walk": piece})
    with pytest.raises(PopulationError, match="slot 'dance'"):
        motion_set({"dance": piece})
    from motions.defaults import default_clips

    with pytest.raises(AnimationError, match="slower than run"):
        motion_set({"walk": default_clips()["run"]})                 # walk as fast as the run
