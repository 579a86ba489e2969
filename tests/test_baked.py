"""Baked animation textures reproduce the CPU pose."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest
from gl_fixture import (
    PLAIN,
    boundary_band,
    front_camera,
    iou,
    render_frame,
    silhouette,
)

from avatars.synthetic import bend_clip_rotations, tube_avatar
from motions import Clip
from runtime import BakeError, Camera, Renderer, bake_clips, instance_matrices, pose_bones

#: the GL fixtures (gl, renderer) and the autouse GL error check
pytest_plugins = ["conftest_gl"]


def _tube_clip(frames=36, fps=30.0):
    av = tube_avatar(rings=30, segments=16, joints=4)
    rot = bend_clip_rotations(av.skeleton, frames=frames, amplitude=0.6)
    root = np.zeros((frames, 3))
    root[:, 0] = np.linspace(0.0, 0.3, frames)
    return av, Clip(av.skeleton, fps, rot, root, "bend")


@pytest.fixture(scope="module")
def cesium(shared_data):
    from avatars import gltf

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        av, clips = gltf.read(shared_data / "gltf" / "CesiumMan.glb")
    return av, clips[0]


def test_cpu_mirror_matches_forward_kinematics_at_frames():
    av, clip = _tube_clip()
    baked = bake_clips(av.skeleton, av.mesh.inverse_bind, [clip], loop=False)
    t = clip.times
    want = pose_bones(av.skeleton, av.mesh.inverse_bind, clip.rotations, clip.root_translation)
    got = baked.sample(np.zeros(len(t), int), t)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_loop_wraps_and_clamp_holds():
    av, clip = _tube_clip()
    loop = bake_clips(av.skeleton, av.mesh.inverse_bind, [clip], loop=True)
    once = bake_clips(av.skeleton, av.mesh.inverse_bind, [clip], loop=False)
    d = clip.duration
    np.testing.assert_allclose(loop.sample([0], [d + 0.25]), loop.sample([0], [0.25]), atol=1e-5)
    np.testing.assert_allclose(once.sample([0], [d + 5.0]), once.sample([0], [d]), atol=1e-6)
    np.testing.assert_allclose(once.sample([0], [-1.0]), once.sample([0], [0.0]), atol=1e-6)


def test_several_clips_and_names():
    av, clip = _tube_clip()
    other = Clip(av.skeleton, 5.0, clip.rotations[::-1], clip.root_translation, "back")
    baked = bake_clips(av.skeleton, av.mesh.inverse_bind, [clip, other], in_place=True)
    assert baked.names == ("bend", "back")
    assert baked.first_frame.tolist() == [0, clip.frame_count]
    a = baked.instance_anim(["back", "bend"], [0.1, 0.2])
    assert a[:, 0].tolist() == [clip.frame_count, 0]
    # in place: the root's x translation was removed
    assert np.abs(baked.matrices[:, 0, 0, 3] - baked.matrices[0, 0, 0, 3]).max() < 1e-6
    with pytest.raises(BakeError, match="'walk' is not baked"):
        baked.instance_anim(["walk"], [0.0])


def test_bake_rejects_clip_of_another_skeleton():
    av, clip = _tube_clip()
    other = tube_avatar(joints=3)
    with pytest.raises(BakeError, match="another skeleton"):
        bake_clips(other.skeleton, other.mesh.inverse_bind, [clip])


def _compare(renderer, av, clip, times, cam, loop=True):
    baked = bake_clips(av.skeleton, av.mesh.inverse_bind, [clip], loop=loop)
    h = renderer.add_mesh(av.mesh)
    gb = renderer.add_baked(baked)
    assert renderer.add_baked(baked) is gb, "the same clip set shares one texture"
    model = instance_matrices([[0.0, 0.0, 0.0]])
    worst = 1.0
    for t in times:
        rot, root = clip.sample([t], loop=loop)
        bones = pose_bones(av.skeleton, av.mesh.inverse_bind, rot, root)
        _, d_cpu = render_frame(renderer, cam, [dict(mesh=h, model=model, bones=bones)])
        _, d_gpu = render_frame(renderer, cam, [dict(mesh=h, model=model, baked=gb, clip=[0], time=[t])])
        a, b = silhouette(d_cpu), silhouette(d_gpu)
        assert a.sum() > 1500
        xor = a ^ b
        assert not (xor & ~boundary_band(a, 1)).any(), \
            f"t = {t}: {int((xor & ~boundary_band(a, 1)).sum())} pixels differ more than 1 px from the CPU pose"
        worst = min(worst, iou(a, b))
    assert worst >= 0.98


@pytest.fixture(scope="module", params=["palette", "vertex"])
def baked_renderer(request, gl, renderer):
    """Both ways of playing baked animation: resolved into a bone palette by a GPU pass
    (the default renderer) or interpolated per influence in the vertex shader."""
    if request.param == "palette":
        yield renderer
    else:
        with Renderer(gl, replace(PLAIN, baked_palette=False)) as r:
            yield r


def test_baked_render_matches_cpu_pose_tube(baked_renderer):
    av, clip = _tube_clip()
    # frame times and times between frames (where the shader interpolates)
    times = [0.0, 0.3, 0.55 / 3, 0.87 / 3, 0.61, 1.0 / 60 + 0.5, clip.duration + 0.33]
    _compare(baked_renderer, av, clip, times, front_camera(center=(0.1, 0.9, 0), distance=3.2))


def test_baked_render_matches_cpu_pose_cesium(baked_renderer, cesium):
    av, clip = cesium
    times = [0.0, 1.0 / clip.fps * 7, 0.61, 1.23, 1.9]
    _compare(baked_renderer, av, clip, times, front_camera(center=(0.0, 0.75, 0), distance=2.6, side=True))


def test_palette_and_vertex_paths_render_alike(gl, renderer):
    """Many instances at once (several palette rows): the two baked paths agree."""
    av, clip = _tube_clip()
    baked = bake_clips(av.skeleton, av.mesh.inverse_bind, [clip])
    n = 400                      # 400 x 4 joints x 3 texels > one 4095-texel row
    pos = np.stack([(np.arange(n) % 20 - 9.5) * 0.5, np.zeros(n), -(np.arange(n) // 20) * 0.6], axis=1)
    cam = Camera(eye=(0.0, 6.0, 5.0), target=(0.0, 0.0, -5.0), size=gl.size)
    times = np.linspace(0, 3, n)
    out = []
    with Renderer(gl, replace(PLAIN, baked_palette=False)) as vr:
        for r in (renderer, vr):
            h, b = r.add_mesh(av.mesh), r.add_baked(baked)
            col, dep = render_frame(r, cam, [dict(mesh=h, model=instance_matrices(pos), baked=b,
                                                  clip=np.zeros(n, int), time=times, levels=np.zeros(n, int))])
            out.append(silhouette(dep))
    assert out[0].sum() > 3000
    assert iou(out[0], out[1]) > 0.995


def test_far_characters_upload_no_bone_matrices(renderer):
    av, clip = _tube_clip()
    h = renderer.add_mesh(av.mesh)
    gb = renderer.add_baked(bake_clips(av.skeleton, av.mesh.inverse_bind, [clip]))
    n = 500
    pos = np.stack([np.linspace(-3, 3, n), np.zeros(n), np.linspace(-2, -30, n)], axis=1)
    renderer.begin_frame(front_camera(distance=4.0))
    drawn = renderer.draw(h, instance_matrices(pos), baked=gb, clip=0, time=np.linspace(0, 1, n))
    renderer.end_frame()
    assert drawn > 0
    assert h.bone_texture is None, "baked instances must not touch the per-frame bone texture"


def test_interpolated_frames_stay_close_to_forward_kinematics():
    av, clip = _tube_clip()
    baked = bake_clips(av.skeleton, av.mesh.inverse_bind, [clip])
    t = (np.arange(clip.frame_count - 1) + 0.5) / clip.fps
    rot, root = clip.sample(t)
    want = pose_bones(av.skeleton, av.mesh.inverse_bind, rot, root)
    got = baked.sample(np.zeros(len(t), int), t)
    # joint positions of the interpolated bones: the chord of a 30 fps arc, a few mm
    centers = np.c_[baked.centers, np.ones(av.skeleton.joint_count)]
    err = np.linalg.norm(np.einsum("njab,jb->nja", got - want, centers)[..., :3], axis=-1)
    assert err.max() < 0.01, f"{err.max() * 1000:.1f} mm"


def test_bake_rejects_sheared_bones():
    av, clip = _tube_clip()
    ib = np.array(av.mesh.inverse_bind, np.float64)
    ib[1, 0, 1] = 0.4
    with pytest.raises(BakeError, match="shear"):
        bake_clips(av.skeleton, ib, [clip])
