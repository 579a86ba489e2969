"""Dual-quaternion skinning: the numpy reference against known geometry (a twisted and
a bent tube, in mm), and the renderer's shaders against the reference on every path
bones reach the GPU by (CPU matrices, baked animation in the vertex shader, the baked
palette)."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest
from gl_fixture import PLAIN, front_camera, iou, render_frame, silhouette

from avatars import SkinnedMesh
from avatars.measurements import area_and_volume
from avatars.skinning import SkinningError
from avatars.synthetic import tube_avatar
from motions import Clip, quat
from runtime import (
    SKINNING_METHODS,
    Renderer,
    RenderError,
    RenderSettings,
    bake_clips,
    cpu_skin,
    dual_quaternions,
    instance_matrices,
    pose_bones,
)

pytest_plugins = ["conftest_gl"]

RADIUS = 0.15


def _rigid(rng, k, scale=1.0):
    m = np.zeros((k, 4, 4))
    m[:, :3, :3] = quat.to_matrix(quat.normalize(rng.normal(size=(k, 4)))) * np.reshape(scale, (-1, 1, 1))
    m[:, :3, 3] = rng.normal(size=(k, 3))
    m[:, 3, 3] = 1.0
    return m


def _axis_rotation(axis, degrees):
    a = np.radians(degrees) / 2
    return np.array([*(np.sin(a) * np.asarray(axis, float)), np.cos(a)])


def _two_bone_tube():
    """A 1.8 m tube on two joints (the second at 0.9 m), weighted linearly between them."""
    return tube_avatar(rings=61, segments=32, joints=2, radius=RADIUS)


def _pose(av, local_rotation_of_joint1):
    rot = np.repeat(av.skeleton.rest_rotation[None], 1, 0).copy()
    rot[0, 1] = quat.multiply(rot[0, 1], local_rotation_of_joint1)
    return pose_bones(av.skeleton, av.mesh.inverse_bind, rot)[0]


# -- the reference -------------------------------------------------------------------------


def test_dual_quaternions_hold_rotation_scale_and_translation():
    rng = np.random.default_rng(3)
    scales = rng.uniform(0.5, 2.0, 50)
    m = _rigid(rng, 50, scales)
    real, dual, scale = dual_quaternions(m)
    assert np.allclose(np.linalg.norm(real, axis=1), 1.0)
    assert np.allclose(scale, scales)
    assert np.allclose(quat.to_matrix(real) * scale[:, None, None], m[:, :3, :3], atol=1e-12)
    assert np.allclose(2 * quat.multiply(dual, quat.conjugate(real))[:, :3], m[:, :3, 3], atol=1e-12)
    mirrored = m[:1].copy()
    mirrored[0, :3, 0] *= -1
    with pytest.raises(SkinningError, match="positive determinant"):
        dual_quaternions(mirrored)


def test_one_bone_moves_its_vertices_rigidly_and_rest_bones_change_nothing():
    av = _two_bone_tube()
    mesh = av.mesh
    rest, _ = cpu_skin(mesh, np.broadcast_to(np.eye(4, dtype=np.float32), (2, 4, 4)), "dual_quaternion")
    assert np.abs(rest - mesh.vertices).max() < 1e-6
    # Every vertex on the first joint alone, that joint moved by a rigid motion with a
    # uniform scale: each vertex goes exactly where the matrix takes it.
    one = replace(mesh, weights=np.tile(np.float32([1, 0, 0, 0]), (len(mesh.vertices), 1)),
                  joints=np.zeros_like(mesh.joints))
    bones = _rigid(np.random.default_rng(0), 2, 1.3).astype(np.float32)
    p, n = cpu_skin(one, bones, "dual_quaternion")
    want = mesh.vertices @ bones[0, :3, :3].T + bones[0, :3, 3]
    assert np.abs(p - want).max() < 1e-5
    nw = mesh.vertex_normals @ bones[0, :3, :3].T
    assert np.abs(n - nw / np.linalg.norm(nw, axis=1, keepdims=True)).max() < 1e-5
    with pytest.raises(SkinningError, match="dual_quaternion"):
        cpu_skin(mesh, bones, "dq")


def _ring_radius(p, at_y):
    ring = np.abs(p[:, 1] - at_y) < 1e-4
    ring &= np.linalg.norm(p[:, [0, 2]], axis=1) > 1e-6
    assert ring.sum() >= 16
    return np.linalg.norm(p[ring][:, [0, 2]], axis=1)


def test_a_twisted_joint_keeps_its_girth():
    # The candy wrapper: the second joint turned 120 degrees about the tube's own axis.
    # Half-way up the blend (weights 0.5 / 0.5) linear blending averages two matrices
    # 120 degrees apart, and the tube's radius shrinks to cos(60 degrees) of itself,
    # 75 mm; blended as rigid motions it stays 150 mm.
    av = _two_bone_tube()
    bones = _pose(av, _axis_rotation([0, 1, 0], 120.0))
    w = av.mesh.weights
    mid = np.flatnonzero(np.isclose(w[:, 0], 0.5, atol=0.02) & (w[:, 1] > 0.4))
    assert len(mid) >= 16
    at_y = float(np.median(av.mesh.vertices[mid, 1]))
    radius = {m: _ring_radius(cpu_skin(av.mesh, bones, m)[0], at_y) for m in SKINNING_METHODS}
    assert abs(radius["linear"].mean() - RADIUS * np.cos(np.radians(60))) < 0.005, radius["linear"].mean()
    assert np.abs(radius["dual_quaternion"] - RADIUS).max() < 2e-4            # 0.2 mm
    # Away from the blend both agree with the rigid bones.
    for m in SKINNING_METHODS:
        p, _ = cpu_skin(av.mesh, bones, m)
        assert np.abs(_ring_radius(p, 1.8) - RADIUS).max() < 1e-5


def test_a_bent_joint_keeps_its_volume():
    # The second joint bent 90 degrees: linear blending collapses the inside of the
    # bend and loses volume; dual quaternions keep most of it (figures in mm^3 of the
    # tube's own volume, both measured here).
    av = _two_bone_tube()
    v0 = area_and_volume(av.mesh.vertices, av.mesh.faces)[1]
    change = {}
    for m in SKINNING_METHODS:
        p, _ = cpu_skin(av.mesh, _pose(av, _axis_rotation([1, 0, 0], 90.0)), m)
        change[m] = area_and_volume(p, av.mesh.faces)[1] / v0 - 1
    assert change["linear"] < -0.04, change
    assert abs(change["dual_quaternion"]) < 0.25 * abs(change["linear"]), change


# -- the shaders -----------------------------------------------------------------------------


def test_render_settings_name_the_skinning_methods():
    assert RenderSettings(skinning="dual_quaternion").skinning == "dual_quaternion"
    with pytest.raises(RenderError, match="linear, dual_quaternion"):
        RenderSettings(skinning="dqs")


@pytest.fixture(scope="module")
def dq_renderers(gl):
    """Dual-quaternion renderers: the baked palette (default) and the vertex-shader path."""
    with Renderer(gl, replace(PLAIN, skinning="dual_quaternion")) as a, \
            Renderer(gl, replace(PLAIN, skinning="dual_quaternion", baked_palette=False)) as b:
        yield {"palette": a, "vertex": b}


@pytest.fixture(scope="module")
def cesium(shared_data):
    from avatars import gltf

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gltf.read(shared_data / "gltf" / "CesiumMan.glb")


def _depth_agrees(renderer, cam, gpu_draw, cpu_mesh):
    """Render ``gpu_draw`` (GPU skinning) and ``cpu_mesh`` (already skinned, identity
    bones); their silhouettes and depths must agree."""
    cpu = renderer.add_mesh(cpu_mesh)
    ident = np.broadcast_to(np.eye(4, dtype=np.float32), (1, cpu_mesh.joint_count, 4, 4))
    _, dep_g = render_frame(renderer, cam, [gpu_draw])
    _, dep_c = render_frame(renderer, cam, [dict(mesh=cpu, model=gpu_draw["model"], bones=ident)])
    sil_g, sil_c = silhouette(dep_g), silhouette(dep_c)
    assert sil_g.sum() > 2000
    assert iou(sil_g, sil_c) >= 0.99
    both = sil_g & sil_c
    dd = np.abs(cam.linear_depth(dep_g)[both] - cam.linear_depth(dep_c)[both])
    assert np.median(dd) < 1e-4, f"median depth difference {np.median(dd) * 1000:.3f} mm"
    assert np.percentile(dd, 99) < 5e-3, f"99th percentile {np.percentile(dd, 99) * 1000:.2f} mm"
    return sil_g


def _skinned_copy(mesh, bones, method):
    pos, nrm = cpu_skin(mesh, bones, method)
    return SkinnedMesh(pos, mesh.faces, mesh.joints, mesh.weights, mesh.inverse_bind, normals=nrm,
                       colors=mesh.colors, uv=mesh.uv, texture=mesh.texture, base_color=mesh.base_color)


@pytest.mark.parametrize("which", ["twist", "cesium"])
def test_gpu_dual_quaternion_skinning_equals_the_reference(dq_renderers, renderer, request, which):
    if which == "twist":
        av = _two_bone_tube()
        bones = _pose(av, quat.multiply(_axis_rotation([0, 1, 0], 120.0), _axis_rotation([1, 0, 0], 40.0)))
        cam = front_camera(center=(0.0, 0.9, 0.0), distance=3.2)
    else:
        av, clips = request.getfixturevalue("cesium")
        rot, root = clips[0].sample([0.6])
        bones = pose_bones(av.skeleton, av.mesh.inverse_bind, rot, root)[0]
        cam = front_camera(center=(0.0, 0.75, 0.0), distance=2.6, side=True)
    r = dq_renderers["palette"]
    model = instance_matrices([[0.0, 0.0, 0.0]])
    draw = dict(mesh=r.add_mesh(av.mesh), model=model, bones=bones[None])
    sil_dq = _depth_agrees(r, cam, draw, _skinned_copy(av.mesh, bones, "dual_quaternion"))
    if which == "twist":
        # The setting reaches the shader: the linear renderer draws the wrapper.
        _, dep = render_frame(renderer, cam, [dict(draw, mesh=renderer.add_mesh(av.mesh))])
        assert iou(silhouette(dep), sil_dq) < 0.95


@pytest.mark.parametrize("path", ["palette", "vertex"])
def test_baked_animation_is_dual_quaternion_skinned_too(dq_renderers, path):
    av = _two_bone_tube()
    frames = 5
    rot = np.repeat(av.skeleton.rest_rotation[None], frames, 0).copy()
    for f in range(frames):
        rot[f, 1] = quat.multiply(rot[f, 1], _axis_rotation([0, 1, 0], 30.0 * f))
    clip = Clip(av.skeleton, 10.0, rot, np.zeros((frames, 3)) + av.skeleton.rest_translation[0], name="twist")
    r = dq_renderers[path]
    baked = r.add_baked(bake_clips(av.skeleton, av.mesh.inverse_bind, [clip], loop=False))
    cam = front_camera(center=(0.0, 0.9, 0.0), distance=3.2)
    mesh = r.add_mesh(av.mesh)
    for f in (2, 4):                                  # frame times: nothing interpolated
        bones = pose_bones(av.skeleton, av.mesh.inverse_bind, rot[f][None], clip.root_translation[f][None])[0]
        draw = dict(mesh=mesh, model=instance_matrices([[0.0, 0.0, 0.0]]), baked=baked, clip=[0],
                    time=[f / clip.fps])
        _depth_agrees(r, cam, draw, _skinned_copy(av.mesh, bones, "dual_quaternion"))
