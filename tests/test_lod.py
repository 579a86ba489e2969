"""Levels of detail: decimation with skinning transfer, the disk cache, selection."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gl_fixture import (
    boundary_band,
    front_camera,
    iou,
    render_frame,
    silhouette,
)

from avatars.mesh import WEIGHT_SUM_TOLERANCE
from avatars.synthetic import tube_avatar
from runtime import Camera, LodError, LodSettings, build_lods, instance_matrices, lod, pose_bones

#: the GL fixtures (gl, renderer) and the autouse GL error check
pytest_plugins = ["conftest_gl"]


@pytest.fixture(scope="module")
def cesium(shared_data):
    from avatars import gltf

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gltf.read(shared_data / "gltf" / "CesiumMan.glb")


@pytest.fixture(scope="module")
def cesium_levels(cesium):
    return build_lods(cesium[0].mesh)


def test_levels_have_far_fewer_vertices_and_valid_skinning(cesium, cesium_levels):
    mesh = cesium[0].mesh
    counts = [m.vertex_count for m in cesium_levels]
    assert counts[0] == mesh.vertex_count
    ratios = LodSettings().ratios_for(mesh.face_count)
    assert len(cesium_levels) == len(ratios) >= 3
    for m, r in zip(cesium_levels[1:], ratios[1:]):
        assert m.vertex_count < 0.5 * mesh.vertex_count
        assert m.face_count <= 1.1 * r * mesh.face_count
        sums = m.weights.astype(np.float64).sum(axis=1)
        assert np.abs(sums - 1).max() <= WEIGHT_SUM_TOLERANCE
        assert m.weights.min() >= 0 and m.joints.max() < mesh.joint_count
        assert m.uv is not None and m.texture.shape == mesh.texture.shape
        np.testing.assert_array_equal(m.inverse_bind, mesh.inverse_bind)
    assert counts[-1] < 0.1 * counts[0]
    # far levels keep fewer skinning influences (cheaper vertex shaders): 2 for levels
    # first shown at <= 100 px, 1 at <= 40 px
    want = LodSettings().influences_for(cesium_levels.switch_pixels)
    assert [m.max_influences <= k for m, k in zip(cesium_levels, want)] == [True] * len(cesium_levels)
    assert want[-1] == 1 and cesium_levels[-1].max_influences == 1
    # errors grow level by level and set strictly decreasing switch sizes
    assert cesium_levels.errors[0] == 0 and np.all(np.diff(cesium_levels.errors) > 0)
    assert np.all(np.diff(cesium_levels.switch_pixels) < 0)


def test_transferred_influences_come_from_the_nearest_original_vertex():
    av = tube_avatar(rings=40, segments=24, joints=4)
    low = lod.decimate(av.mesh, 0.1)
    # each decimated vertex's dominant joint is that of the closest original vertex
    d = np.linalg.norm(low.vertices[:, None] - av.mesh.vertices[None], axis=2)
    near = np.argmin(d, axis=1)
    dominant = av.mesh.joints[near, 0]
    assert (low.joints[:, 0] == dominant).mean() > 0.97
    assert low.colors is not None and low.uv is not None
    # the surface stays where it was: every decimated vertex lies near the tube
    r = np.linalg.norm(low.vertices[:, [0, 2]], axis=1)
    side = (low.vertices[:, 1] > 0.05) & (low.vertices[:, 1] < 1.75)
    assert np.abs(r[side] - 0.15).max() < 0.02


def _distance(levels, pixels):
    """Distance at which the level-0 bounding sphere spans ``pixels`` in a 240-px frame."""
    _, radius = lod.bounding_sphere(levels[0])
    return 2 * radius * front_camera().focal_px / pixels


@pytest.mark.parametrize("which", ["tube", "cesium"])
def test_decimated_silhouette_close_to_full_at_its_distance(renderer, request, which):
    if which == "tube":
        av = tube_avatar(rings=40, segments=24, joints=4)
        levels = build_lods(av.mesh)
        side = False
        rot = np.array(av.skeleton.rest_rotation)
    else:
        av, clips = request.getfixturevalue("cesium")
        levels = request.getfixturevalue("cesium_levels")
        side = True
        rot = clips[0].sample([0.5])[0][0]
    bones = pose_bones(av.skeleton, av.mesh.inverse_bind, rot[None])
    handles = [renderer.add_mesh(m) for m in levels]
    center, _ = lod.bounding_sphere(levels[0])
    model = instance_matrices([[0.0, 0.0, 0.0]])

    def pair(k, dist):
        cam = front_camera(center=center, distance=dist, side=side)
        _, full = render_frame(renderer, cam, [dict(mesh=handles[0], model=model, bones=bones)])
        _, low = render_frame(renderer, cam, [dict(mesh=handles[k], model=model, bones=bones)])
        return silhouette(full), silhouette(low)

    for k, px in enumerate(levels.switch_pixels, start=1):
        # where level k is first used its error projects to pixel_error (0.5 px): the
        # silhouettes differ only along the boundary (within one pixel of it)
        a, b = pair(k, _distance(levels, px))
        assert a.sum() > 20
        off = (a ^ b) & ~boundary_band(a, 1)
        assert off.sum() <= max(3, 0.005 * a.sum()), f"level {k}: {int(off.sum())} pixels off the boundary"
        # a little farther, inside the level's range, the silhouette is close to the full one
        if k < len(levels) - 1:
            a, b = pair(k, _distance(levels, 0.7 * px))
            assert iou(a, b) >= 0.95, f"level {k} at {0.7 * px:.0f} px: IoU {iou(a, b):.3f}"


def test_cache_is_written_once_and_reused(tmp_path):
    av = tube_avatar(rings=30, segments=16, joints=3)
    glb = tmp_path / "capture" / "avatar.glb"          # a library capture: cached beside it
    glb.parent.mkdir()
    glb.write_bytes(b"stand-in")
    (glb.parent / "capture.json").write_text("{}")
    before = lod.STATS.decimations
    first = build_lods(av.mesh, cache=glb)
    n = len(LodSettings().ratios_for(av.mesh.face_count)) - 1
    assert lod.STATS.decimations == before + n
    files = sorted((tmp_path / "capture" / "lod").glob("*.npz"))
    assert len(files) == n
    mtimes = [f.stat().st_mtime_ns for f in files]
    again = build_lods(av.mesh, cache=glb)
    assert lod.STATS.decimations == before + n, "the second call must read the cache"
    assert again.errors == first.errors and again.switch_pixels == first.switch_pixels
    assert [f.stat().st_mtime_ns for f in files] == mtimes
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)
        np.testing.assert_array_equal(a.weights, b.weights)
    # another mesh gets its own entries (keyed by the mesh's hash)
    other = tube_avatar(rings=31, segments=16, joints=3)
    build_lods(other.mesh, cache=glb.parent)
    assert len(list((tmp_path / "capture" / "lod").glob("*.npz"))) == 2 * n
    assert lod.STATS.decimations == before + 2 * n


def test_other_files_are_cached_in_the_user_cache(tmp_path, monkeypatch):
    # Not a library capture (no capture.json beside it): nothing is written next to it.
    monkeypatch.setenv("RAPID_AVATAR_CACHE", str(tmp_path / "cache"))
    av = tube_avatar(rings=24, segments=12, joints=2)
    glb = tmp_path / "downloads" / "guest.glb"
    glb.parent.mkdir()
    glb.write_bytes(b"stand-in")
    before = lod.STATS.decimations
    build_lods(av.mesh, cache=glb)
    n = lod.STATS.decimations - before
    assert n >= 1
    assert [p.name for p in glb.parent.iterdir()] == ["guest.glb"]
    assert len(list((tmp_path / "cache" / "lod").glob("*.npz"))) == n
    build_lods(av.mesh, cache=glb)
    assert lod.STATS.decimations == before + n, "the second call must read the user cache"


def test_corrupt_cache_file_is_named(tmp_path):
    av = tube_avatar(rings=20, segments=12, joints=2)
    build_lods(av.mesh, cache=tmp_path)
    victim = sorted((tmp_path / "lod").glob("*.npz"))[0]
    victim.write_bytes(b"not an npz")
    with pytest.raises(LodError, match=victim.name):
        build_lods(av.mesh, cache=tmp_path)


def test_settings_are_validated():
    with pytest.raises(LodError, match="ratios"):
        LodSettings(ratios=(1.0, 0.5, 0.6))
    with pytest.raises(LodError, match="switch_pixels"):
        LodSettings(ratios=(1.0, 0.5), switch_pixels=(100.0, 50.0))
    with pytest.raises(LodError, match="pixel_error"):
        LodSettings(pixel_error=0.0)
    with pytest.raises(LodError, match="influences"):
        LodSettings(influences=(4, 3))


def test_geometric_series_of_levels():
    s = LodSettings()
    assert s.ratios_for(4672) == (1.0, 0.25, 0.0625, 0.015625)
    assert len(s.ratios_for(600_000)) == 7 and s.ratios_for(100) == (1.0,)


def test_explicit_switch_pixels_are_used():
    av = tube_avatar(rings=10, segments=8, joints=2)
    levels = build_lods(av.mesh, LodSettings(ratios=(1.0, 0.3), switch_pixels=(123.0,)))
    assert levels.switch_pixels == (123.0,)


def test_select_levels_by_projected_size_and_frustum():
    cam = Camera(eye=(0.0, 1.0, 0.0), target=(0.0, 1.0, -1.0), size=(640, 480))
    f = cam.focal_px
    r = 1.0
    thr = (300.0, 100.0)
    # distances giving 400, 200 and 50 px diameters, straight ahead; one behind the camera
    d = np.array([2 * r * f / 400, 2 * r * f / 200, 2 * r * f / 50, 5.0])
    centers = np.stack([np.zeros(4), np.ones(4), -d], axis=1)
    centers[3, 2] = 5.0
    levels = lod.select_levels(cam, centers, np.full(4, r), thr)
    assert levels.tolist() == [0, 1, 2, -1]
    np.testing.assert_allclose(lod.projected_diameter(cam, centers[:3], r), [400, 200, 50], rtol=1e-9)
    # a sphere just outside the left plane is culled, one touching it is kept
    half_w = np.arctan(np.tan(cam.fov_y / 2) * cam.aspect)
    side = np.array([[-10 * np.tan(half_w) - 1.2, 1.0, -10.0], [-10 * np.tan(half_w) - 0.8, 1.0, -10.0]])
    vis = lod.frustum_cull(cam.view_proj, side, 1.0)
    assert vis.tolist() == [False, True]
