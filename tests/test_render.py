"""Instanced GPU skinning renders what the CPU reference says, headless (EGL)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path

import moderngl
import numpy as np
import pytest
from gl_fixture import (
    SIZE,
    front_camera,
    iou,
    render_frame,
    silhouette,
)
from scipy import ndimage

from avatars import SkinnedMesh
from avatars.synthetic import bend_clip_rotations, tube_avatar
from motions import Clip, quat
from runtime import (
    Camera,
    GLContext,
    GLError,
    LodSettings,
    NoDisplayError,
    Renderer,
    RenderError,
    RenderSettings,
    bake_clips,
    build_lods,
    check_error,
    cpu_skin,
    instance_matrices,
    pose_bones,
)

ROOT = Path(__file__).resolve().parents[1]

#: the GL fixtures (gl, renderer) and the autouse GL error check
pytest_plugins = ["conftest_gl"]


@pytest.fixture(scope="module")
def cesium(shared_data):
    from avatars import gltf

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gltf.read(shared_data / "gltf" / "CesiumMan.glb")


def _tube_pose():
    av = tube_avatar(rings=24, segments=16, joints=4)
    rot = bend_clip_rotations(av.skeleton, frames=8, amplitude=0.45)[2]
    return av, pose_bones(av.skeleton, av.mesh.inverse_bind, rot[None])[0]


def _cesium_pose(cesium):
    av, clips = cesium
    rot, root = clips[0].sample([0.6])
    return av, pose_bones(av.skeleton, av.mesh.inverse_bind, rot, root)[0]


def _identity_bones(n, j):
    return np.broadcast_to(np.eye(4, dtype=np.float32), (n, j, 4, 4))


# -- the GL fixture ---------------------------------------------------------------------


def test_gl_errors_are_detected(gl):
    gl.ctx.blend_func = 0x1234, moderngl.ONE          # an invalid enum -> GL_INVALID_ENUM
    with pytest.raises(GLError, match="GL_INVALID_ENUM"):
        check_error(gl.ctx, "a deliberately bad blend function")
    gl.ctx.blend_func = moderngl.SRC_ALPHA, moderngl.ONE_MINUS_SRC_ALPHA
    assert gl.ctx.error == "GL_NO_ERROR"


def test_shaders_are_package_data():
    from importlib import resources

    names = {p.name for p in (resources.files("runtime") / "shaders").iterdir()}
    assert {"skinned.vert.glsl", "lit.frag.glsl", "common.glsl"} <= names


# -- GPU skinning equals CPU skinning ----------------------------------------------------


@pytest.mark.parametrize("which", ["tube", "cesium"])
def test_gpu_skinning_equals_cpu_skinning(renderer, request, which):
    if which == "tube":
        av, bones = _tube_pose()
        cam = front_camera(center=(0.0, 0.9, 0.0), distance=3.2)
    else:
        av, bones = _cesium_pose(request.getfixturevalue("cesium"))
        cam = front_camera(center=(0.0, 0.75, 0.0), distance=2.6, side=True)
    mesh = av.mesh
    pos, nrm = cpu_skin(mesh, bones)
    cpu_mesh = SkinnedMesh(pos, mesh.faces, mesh.joints, mesh.weights, mesh.inverse_bind, normals=nrm,
                           colors=mesh.colors, uv=mesh.uv, texture=mesh.texture, base_color=mesh.base_color)
    gpu = renderer.add_mesh(mesh)
    cpu = renderer.add_mesh(cpu_mesh)
    model = instance_matrices([[0.0, 0.0, 0.0]])
    col_g, dep_g = render_frame(renderer, cam, [dict(mesh=gpu, model=model, bones=bones[None])])
    col_c, dep_c = render_frame(renderer, cam, [dict(mesh=cpu, model=model,
                                                     bones=_identity_bones(1, mesh.joint_count))])
    sil_g, sil_c = silhouette(dep_g), silhouette(dep_c)
    assert sil_g.sum() > 2000, "the character should cover a good part of the frame"
    assert iou(sil_g, sil_c) >= 0.99
    both = sil_g & sil_c
    lin_g, lin_c = cam.linear_depth(dep_g)[both], cam.linear_depth(dep_c)[both]
    dd = np.abs(lin_g - lin_c)
    assert np.median(dd) < 1e-4, f"median depth difference {np.median(dd) * 1000:.3f} mm"
    assert np.percentile(dd, 99) < 5e-3, f"99th percentile {np.percentile(dd, 99) * 1000:.2f} mm"
    dc = np.abs(col_g.astype(int) - col_c.astype(int))[both].max(axis=1)
    assert np.median(dc) <= 1, "shading of the same surface should agree"


# -- a rotated joint moves exactly its limb ------------------------------------------------


def _limb_test(renderer, av, joint, angle, cam, axis=(1.0, 0.0, 0.0)):
    sk, mesh = av.skeleton, av.mesh
    rest = np.array(sk.rest_rotation)
    bent = rest.copy()
    ax = np.asarray(axis, np.float64)
    bent[joint] = quat.multiply(rest[joint], np.r_[np.sin(angle / 2) * ax, np.cos(angle / 2)])
    b0 = pose_bones(sk, mesh.inverse_bind, rest[None])
    b1 = pose_bones(sk, mesh.inverse_bind, bent[None])
    h = renderer.add_mesh(mesh)
    model = instance_matrices([[0.0, 0.0, 0.0]])
    col0, dep0 = render_frame(renderer, cam, [dict(mesh=h, model=model, bones=b0)])
    col1, dep1 = render_frame(renderer, cam, [dict(mesh=h, model=model, bones=b1)])
    changed = (np.abs(col0.astype(int) - col1.astype(int)).max(axis=2) > 0) | (dep0 != dep1)

    # The limb: vertices influenced by the joint or its descendants, in both poses.
    subtree = np.zeros(sk.joint_count, bool)
    subtree[joint] = True
    for j in range(joint + 1, sk.joint_count):
        subtree[j] |= subtree[sk.parents[j]]
    moved_v = (subtree[mesh.joints] & (mesh.weights > 0)).any(axis=1)
    moved_f = moved_v[mesh.faces].any(axis=1)
    limb = np.zeros(dep0.shape, bool)
    reach = 0.0
    for bones in (b0[0], b1[0]):
        p, _ = cpu_skin(mesh, bones)
        px, _ = cam.project(p)
        tri = px[mesh.faces[moved_f]]
        reach = max(reach, float(np.linalg.norm(tri - tri[:, [1, 2, 0]], axis=2).max()))
        ij = np.floor(px[np.unique(mesh.faces[moved_f])]).astype(int)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < limb.shape[1]) & (ij[:, 1] >= 0) & (ij[:, 1] < limb.shape[0])
        limb[ij[ok, 1], ij[ok, 0]] = True
    near_limb = ndimage.binary_dilation(limb, iterations=int(np.ceil(reach)) + 2)
    assert changed.sum() > 300, f"only {changed.sum()} pixels changed"
    assert not (changed & ~near_limb).any(), \
        f"{int((changed & ~near_limb).sum())} pixels changed away from the limb"
    # and the rest of the body is still drawn, untouched
    body = silhouette(dep0) & ~near_limb
    assert body.sum() > 1000
    np.testing.assert_array_equal(col0[body], col1[body])


def test_rotating_one_joint_moves_only_its_limb_tube(renderer):
    av = tube_avatar(rings=30, segments=16, joints=3, height=1.8)
    _limb_test(renderer, av, 2, 0.8, front_camera(center=(0, 0.9, 0), distance=3.0, side=True))


def test_rotating_one_joint_moves_only_its_limb_cesium(renderer, cesium):
    av, _ = cesium
    sk, mesh = av.skeleton, av.mesh
    # the joint whose subtree drives 3-12 % of the vertices and hangs lowest: a lower leg
    share = []
    for j in range(sk.joint_count):
        sub = np.zeros(sk.joint_count, bool)
        sub[j] = True
        for k in range(j + 1, sk.joint_count):
            sub[k] |= sub[sk.parents[k]]
        share.append(((sub[mesh.joints]) & (mesh.weights > 0)).any(axis=1).mean())
    share = np.array(share)
    cands = np.flatnonzero((share > 0.03) & (share < 0.12))
    joint = int(cands[np.argmin(sk.rest_positions[cands, 1])])
    _limb_test(renderer, av, joint, 0.9,
               front_camera(center=(0, 0.75, 0), distance=2.6, side=True), axis=(0.0, 0.0, 1.0))


# -- instancing ---------------------------------------------------------------------------


def test_100_instances_appear_where_projected(renderer):
    av = tube_avatar(rings=12, segments=12, joints=3, height=1.0, radius=0.2)
    m = av.mesh     # white, untextured: the colour seen is the instance's tint
    h = renderer.add_mesh(SkinnedMesh(m.vertices, m.faces, m.joints, m.weights, m.inverse_bind, normals=m.normals))
    gx, gz = np.meshgrid(np.arange(10) - 4.5, np.arange(10) - 4.5)
    pos = np.stack([gx.ravel() * 0.8, np.zeros(100), gz.ravel() * 0.8], axis=1)
    palette = np.array([[1, 0.1, 0.1, 1], [0.1, 1, 0.1, 1], [0.1, 0.1, 1, 1], [1, 1, 0.1, 1]], np.float32)
    cls = (np.arange(100) * 7 + np.arange(100) // 10) % 4
    tint = palette[cls]
    cam = Camera(eye=(0.0, 40.0, 6.0), target=(0.0, 0.0, 0.0), fov_y=np.radians(16.0), size=SIZE,
                 near=1.0, far=100.0)
    white = _identity_bones(100, av.mesh.joint_count)
    model = instance_matrices(pos, np.linspace(0, 3, 100))
    renderer.begin_frame(cam)
    drawn = renderer.draw(h, model, bones=white, tint=tint, levels=np.zeros(100, np.int64))
    renderer.end_frame()
    assert drawn == 100 and renderer.stats.draw_calls == 1, "100 instances must be one instanced draw"
    color, depth = renderer.gl.read_color().astype(float), renderer.gl.read_depth()
    px, _ = cam.project(pos + [0.0, 1.0, 0.0])        # the top cap of each tube
    covered = silhouette(depth)
    assert covered.sum() < 0.5 * covered.size
    for k in range(100):
        x, y = int(px[k, 0]), int(px[k, 1])
        win = (slice(y - 1, y + 2), slice(x - 1, x + 2))
        assert covered[win].all(), f"instance {k} missing at pixel {(x, y)}"
        c = color[win][covered[win]].mean(axis=0)
        c /= c.max()
        want = palette[:, :3] / palette[:, :3].max(axis=1, keepdims=True)
        assert int(np.argmin(np.linalg.norm(want - c, axis=1))) == cls[k], f"instance {k} has the wrong tint"
    # and nothing is drawn halfway between neighbours
    mid, _ = cam.project(pos[:-1] + np.diff(pos, axis=0) / 2 + [0.0, 1.0, 0.0])
    row_mid = mid[np.diff(pos[:, 0]) > 0].astype(int)
    assert not covered[row_mid[:, 1], row_mid[:, 0]].any()


def test_levels_partition_into_one_draw_per_level(renderer):
    av = tube_avatar(rings=20, segments=12, joints=3)
    levels = build_lods(av.mesh, LodSettings(ratios=(1.0, 0.25, 0.06, 0.015),
                                             switch_pixels=(300.0, 100.0, 30.0)))
    h = renderer.add_mesh(levels)
    n = 60
    pos = np.stack([np.linspace(-0.5, 0.5, n), np.zeros(n), np.linspace(1.6, -60, n)], axis=1)
    model = instance_matrices(pos)
    cam = front_camera(center=(0, 0.9, -5), distance=8.0)
    renderer.begin_frame(cam)
    expect = renderer.instance_levels(h, model)
    renderer.draw(h, model, bones=_identity_bones(n, av.mesh.joint_count))
    renderer.end_frame()
    used = set(np.unique(expect[expect >= 0]).tolist())
    assert len(used) >= 3, f"the scene should use at least three levels, used {used}"
    assert renderer.stats.draw_calls == len(used)
    assert renderer.stats.per_level == {lv: int((expect == lv).sum()) for lv in used}


def test_frustum_culling_skips_instances_behind_the_camera(renderer):
    av = tube_avatar(rings=6, segments=6, joints=2)
    h = renderer.add_mesh(av.mesh)
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 20.0], [40.0, 0.0, 0.0]])
    cam = front_camera(center=(0, 0.9, 0), distance=4.0)
    renderer.begin_frame(cam)
    drawn = renderer.draw(h, instance_matrices(pos), bones=_identity_bones(3, 2))
    renderer.end_frame()
    assert drawn == 1 and renderer.stats.culled == 2


def test_draw_rejects_bad_arrays(renderer):
    av = tube_avatar(rings=4, segments=4, joints=2)
    h = renderer.add_mesh(av.mesh)
    renderer.begin_frame(front_camera())
    with pytest.raises(RenderError, match=r"bones must be \(1, 2, 4, 4\)"):
        renderer.draw(h, instance_matrices([[0, 0, 0]]), bones=np.zeros((1, 3, 4, 4)))
    with pytest.raises(RenderError, match="either bones or baked"):
        renderer.draw(h, instance_matrices([[0, 0, 0]]))
    with pytest.raises(RenderError, match="model must be"):
        renderer.draw(h, np.zeros((2, 3, 4)), bones=np.zeros((2, 2, 4, 4)))
    renderer.end_frame()


# -- the full look: ground, shadows, colours, text ------------------------------------------


def test_crowd_png_has_ground_shadows_colour_and_text(gl, tmp_path):
    av = tube_avatar(rings=24, segments=16, joints=4, height=1.7, radius=0.16)
    rot = bend_clip_rotations(av.skeleton, frames=16, amplitude=0.35)
    baked = bake_clips(av.skeleton, av.mesh.inverse_bind,
                       [Clip(av.skeleton, 8.0, rot, np.zeros((16, 3)), "bend")])
    with Renderer(gl) as r:
        h = r.add_mesh(build_lods(av.mesh))
        b = r.add_baked(baked)
        gx, gz = np.meshgrid(np.arange(6) - 2.5, np.arange(4))
        pos = np.stack([gx.ravel() * 1.2, np.zeros(24), -gz.ravel() * 1.6], axis=1)
        rng = np.random.default_rng(3)
        tint = np.c_[rng.uniform(0.4, 1.0, (24, 3)), np.ones(24)]
        cam = Camera(eye=(0.0, 2.4, 6.5), target=(0.0, 0.7, -1.5), size=gl.size)
        r.begin_frame(cam)
        r.draw(h, instance_matrices(pos[:6]), bones=pose_bones(av.skeleton, av.mesh.inverse_bind,
                                                               rot[[0, 2, 4, 6, 8, 10]]), tint=tint[:6])
        r.draw(h, instance_matrices(pos[6:]), baked=b, clip=np.zeros(18, int),
               time=np.linspace(0, 1.8, 18), tint=tint[6:])
        r.text(f"42.0 fps  {r.stats.instances} characters")
        r.end_frame()
        img = gl.read_color()
        depth = gl.read_depth()
    from PIL import Image

    out = tmp_path / "crowd.png"
    Image.fromarray(img).save(out)
    if os.environ.get("RAPID_AVATAR_KEEP_PNG"):
        shutil.copy(out, os.environ["RAPID_AVATAR_KEEP_PNG"])
    sky = np.array([int(round(c * 255)) for c in RenderSettings().sky_color])
    assert np.abs(img[2, -2].astype(int) - sky).max() <= 2, "top-right corner shows the sky"
    assert (depth < 1).mean() > 0.4, "the ground covers the lower part of the frame"
    # text: bright pixels in the top-left corner where the sky has none
    corner = img[4:24, 6:200].astype(int)
    assert (corner.min(axis=2) > 240).sum() > 40, "the text line is missing"
    # shadow: the ground right behind the front-left character's feet is darker than open ground
    feet, _ = cam.project(pos[:1] + [0.0, 0.0, -0.12])
    open_ground, _ = cam.project([[pos[0, 0] + 0.6, 0.0, 1.6]])
    fy, fx = int(feet[0, 1]), int(feet[0, 0])
    oy, ox = int(open_ground[0, 1]), int(open_ground[0, 0])
    assert img[fy, fx].astype(int).sum() < 0.8 * img[oy, ox].astype(int).sum(), "no contact shadow"
    # colour: the tinted characters make the image far from grey
    sat = img.max(axis=2).astype(int) - img.min(axis=2)
    assert (sat > 60).mean() > 0.02


# -- windows ----------------------------------------------------------------------------------


def test_window_without_display_says_so(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(NoDisplayError, match="no display") as exc:
        GLContext(64, 64, window=True)
    assert "headless" in str(exc.value)
    assert isinstance(exc.value, ValueError)


_WINDOW_SCRIPT = r"""
import numpy as np
from avatars.synthetic import tube_avatar
from runtime import Camera, GLContext, Renderer, instance_matrices
av = tube_avatar(rings=8, segments=8, joints=2)
with GLContext(160, 120, window=True) as g, Renderer(g) as r:
    h = r.add_mesh(av.mesh)
    for _ in range(3):
        g.poll()
        r.begin_frame(Camera(eye=(0, 1, 4), target=(0, 0.9, 0), size=g.size))
        r.draw(h, instance_matrices([[0, 0, 0]]), bones=np.broadcast_to(np.eye(4, dtype=np.float32), (1, 2, 4, 4)))
        r.end_frame()
    print("drawn", int((g.read_depth() < 1).sum()), g.renderer_name)
"""


def _free_display() -> int:
    for n in range(91, 140):
        if not Path(f"/tmp/.X11-unix/X{n}").exists() and not Path(f"/tmp/.X{n}-lock").exists():
            return n
    pytest.skip("no free X display number")


def test_window_renders_under_xvfb():
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        pytest.skip("Xvfb is not installed (apt-get install xvfb) - the window path is untested here")
    n = _free_display()
    server = subprocess.Popen([xvfb, f":{n}", "-screen", "0", "320x240x24", "-nolisten", "tcp"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(100):
            if Path(f"/tmp/.X11-unix/X{n}").exists():
                break
            time.sleep(0.05)
        env = dict(os.environ, DISPLAY=f":{n}")
        env.pop("WAYLAND_DISPLAY", None)
        res = subprocess.run([sys.executable, "-c", _WINDOW_SCRIPT], cwd=ROOT, env=env,
                             capture_output=True, text=True, timeout=60)
    finally:
        server.terminate()
        server.wait(timeout=10)
    assert res.returncode == 0, res.stderr[-2000:]
    drawn = int(res.stdout.split()[1])
    assert drawn > 200, res.stdout


# -- resources and controls ---------------------------------------------------------------


def test_renderer_releases_everything_it_created(gl):
    av = tube_avatar(rings=8, segments=8, joints=2)
    clip = Clip(av.skeleton, 10.0, bend_clip_rotations(av.skeleton, frames=4), np.zeros((4, 3)), "b")
    r = Renderer(gl)
    h = r.add_mesh(build_lods(av.mesh))
    b = r.add_baked(bake_clips(av.skeleton, av.mesh.inverse_bind, [clip]))
    r.begin_frame(front_camera())
    r.draw(h, instance_matrices([[0, 0, 0], [1, 0, -3]]), bones=_identity_bones(2, 2))
    r.draw(h, instance_matrices([[0, 0, -9]]), baked=b, clip=[0], time=[0.3])
    r.text("x")
    r.end_frame()
    assert r.live_objects > 20
    scopes = [r.scope, h.scope, b.scope]
    r.release()
    assert [s.live for s in scopes] == [0, 0, 0]
    assert all(s.created == s.freed for s in scopes)
    assert h.released and r.released
    r.release()                                   # idempotent


def test_context_manager_releases_the_context():
    with GLContext(32, 32) as g:
        assert g.headless and "GLContext(32x32" in repr(g)
        scope = g.scope
    assert g.ctx is None and scope.live == 0
    with pytest.raises(RenderError, match="already released"):
        Renderer(g)


def test_orbit_and_fly_controls_move_the_camera():
    from runtime import FlyControls, InputState, OrbitControls

    orbit = OrbitControls(target=(0.0, 1.0, 0.0), distance=5.0, yaw=0.0, pitch=0.0)
    cam = orbit.camera()
    np.testing.assert_allclose(cam.eye, (0.0, 1.0, 5.0), atol=1e-12)
    inp = InputState()
    inp.mouse_delta[0] = (-100.0, 0.0)            # drag left: orbit about +Y
    inp.scroll = 2.0
    orbit.update(inp)
    cam = orbit.camera()
    assert np.isclose(np.linalg.norm(np.subtract(cam.eye, cam.target)), 5.0 * 0.9 ** 2)
    assert cam.eye[0] > 0.5                       # moved round towards +X
    inp.reset_frame()
    assert inp.scroll == 0 and not inp.mouse_delta.any()

    fly = FlyControls(position=(0.0, 1.7, 0.0))   # looking down -Z
    inp.keys = {"w"}
    fly.update(inp, dt=0.5)
    np.testing.assert_allclose(fly.position, (0.0, 1.7, -1.5), atol=1e-9)
    inp.keys = {"d", "shift"}
    fly.update(inp, dt=0.5)
    assert fly.position[0] > 4.0                  # strafed right (+X) at run speed


def test_camera_projects_like_the_renderer(renderer):
    """A point projected by Camera.project lands on the pixel the GPU draws it at."""
    av = tube_avatar(rings=4, segments=8, joints=1, height=0.1, radius=0.05)
    h = renderer.add_mesh(av.mesh)
    cam = Camera(eye=(0.3, 2.0, 4.0), target=(0.0, 0.5, 0.0), size=SIZE)
    p = np.array([[0.7, 0.0, -0.4]])
    _, depth = render_frame(renderer, cam, [dict(mesh=h, model=instance_matrices(p), bones=_identity_bones(1, 1))])
    ys, xs = np.nonzero(silhouette(depth))
    px, _ = cam.project(p + [0.0, 0.05, 0.0])
    assert abs(xs.mean() + 0.5 - px[0, 0]) < 1.0 and abs(ys.mean() + 0.5 - px[0, 1]) < 1.0


def test_releasing_the_context_first_is_safe():
    g = GLContext(32, 32)
    r = Renderer(g)
    r.add_mesh(tube_avatar(rings=4, segments=4, joints=2).mesh)
    g.release()
    r.release()
    assert r.released and r.live_objects == 0


def test_textures_are_filtered_anisotropically_where_it_is_cheap(gl):
    """On a software rasteriser (llvmpipe here) textures get no anisotropic filtering
    unless asked (it doubles as a slow sampling path there: bench_render.py), on a GPU
    16x; asked for, they get what was asked, within the driver's maximum."""
    from runtime.renderer import SOFTWARE_RASTERISERS, texture_anisotropy

    a = tube_avatar(joints=3)
    mesh = SkinnedMesh(a.mesh.vertices, a.mesh.faces, a.mesh.joints, a.mesh.weights, a.mesh.inverse_bind,
                       uv=np.zeros((a.mesh.vertex_count, 2)), texture=np.full((4, 4, 3), 200, np.uint8))
    software = any(s in gl.renderer_name.lower() for s in SOFTWARE_RASTERISERS)
    top = float(gl.ctx.max_anisotropy)
    with Renderer(gl, RenderSettings(ground=False)) as r:
        assert r.add_mesh(mesh).texture.anisotropy == (1.0 if software else min(16.0, top))
    with Renderer(gl, RenderSettings(ground=False, anisotropy=8.0)) as r:
        assert r.add_mesh(mesh).texture.anisotropy == min(8.0, top)
    for bad in (0.5, float("nan"), "16"):
        with pytest.raises(RenderError, match="RenderSettings.anisotropy: expected None or a number >= 1"):
            texture_anisotropy(gl.ctx, RenderSettings(anisotropy=bad))
