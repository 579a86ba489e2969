"""Another viewer draws our files as we do: three.js (GLTFLoader in headless Chromium)
against the runtime renderer, pixel by pixel, unlit (the base colour), in the same
camera. Skinning, animation, vertex colours, baked textures, the VRM T-pose, a VRM
loaded and posed by pixiv's three-vrm, and a third-party file read and written again
by us are each compared."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import threejs
from gl_fixture import front_camera, iou
from scipy import ndimage
from threejs import compare, ours

from avatars import Avatar, gltf
from avatars.animation import motion_set_onto
from avatars.texture import bake_avatar
from avatars.vrm import LICENSE_URL, REQUIRED_BONES, VRM0_REQUIRED_BONES, VrmMeta, write_vrm
from capture.rigging import rig_mesh
from capture.subjects import HumanShape, MeshingSettings, parametric_human
from motions.quat import conjugate, from_matrix, multiply

pytestmark = pytest.mark.xdist_group("threejs")     # one worker builds the fixtures once

SIZE = (320, 240)
CAMERA = front_camera(center=(0.0, 0.95, 0.0), distance=2.6, size=SIZE)


@pytest.fixture(scope="module", autouse=True)
def viewer():
    why = threejs.missing()
    if why:
        pytest.fail(f"{why}: run make test")


@pytest.fixture(scope="module")
def person():
    """The parametric human rigged, with its vertex colours and the default motion set."""
    human = parametric_human(HumanShape(), MeshingSettings(voxel=0.014))
    avatar, _ = rig_mesh(human.vertices, human.faces)
    avatar = Avatar(replace(avatar.mesh, colors=human.colors), avatar.skeleton, avatar.meta)
    clips, _ = motion_set_onto(avatar)
    return avatar, {c.name: c for c in clips}


def test_three_js_poses_and_colours_our_glb_as_we_do(person, tmp_path):
    avatar, clips = person
    path = gltf.write(tmp_path / "ana.glb", avatar, list(clips.values()))
    for name, frame in (("walk", 12), ("jump", None)):
        clip = clips[name]
        frame = clip.frame_count // 2 if frame is None else frame
        t = frame / clip.fps                         # on a key: no interpolation to differ in
        rot, root = clip.sample([t])
        colour, body = ours(avatar, CAMERA, rotations=rot[0], root=root[0])
        theirs = threejs.render(path, CAMERA, clip=name, time=t)
        overlap, diff = compare(colour, body, theirs, theirs[..., 3] > 0)
        # Measured (walk frame 12): IoU 0.998, 0.18 levels mean, 3 at the 99th percentile.
        assert body.mean() > 0.05 and overlap > 0.99, (name, overlap)
        assert diff.mean() < 1.0 and np.percentile(diff, 99) <= 6, (name, diff.mean(), np.percentile(diff, 99))


LIGHT = (0.45, 0.8, 0.4)


@pytest.mark.parametrize("kind", ["glb", "vrm-1.0", "vrm-0.0"])
def test_three_js_lights_our_normals_as_we_do(person, tmp_path, kind):
    """Lit by one white light (Lambert), three.js shades our files as the runtime does:
    the normals we write (skinned while walking; re-posed into the VRM T-pose; turned
    round for VRM 0.x) are the ones we draw with."""
    avatar, clips = person
    if kind == "glb":
        path = gltf.write(tmp_path / "ana.glb", avatar, [clips["walk"]])
        t = 12 / clips["walk"].fps
        rot, root = clips["walk"].sample([t])
        colour, body = ours(avatar, CAMERA, rotations=rot[0], root=root[0], light=LIGHT)
        theirs = threejs.render(path, CAMERA, clip="walk", time=t, light=LIGHT)
    else:
        path, _ = write_vrm(tmp_path / "ana.vrm", avatar, version=kind[4:])
        colour, body = ours(gltf.read(path)[0], CAMERA, light=LIGHT)
        theirs = threejs.render(path, CAMERA, light=LIGHT, anisotropy=16)
    overlap, diff = compare(colour, body, theirs, theirs[..., 3] > 0)
    # Measured: 0.26 levels mean (GLB), 1.0-1.1 (VRMs: their textures' filtering); with
    # the normals mirrored in X and Z, 69.
    assert overlap > 0.99 and diff.mean() < 2.0, (overlap, diff.mean())


def test_three_js_draws_the_baked_texture_as_we_do(person, tmp_path):
    avatar, clips = person
    baked, _ = bake_avatar(avatar)
    path = gltf.write(tmp_path / "ana-textured.glb", baked, [clips["walk"]])
    clip = clips["walk"]
    t = 12 / clip.fps
    rot, root = clip.sample([t])
    colour, body = ours(baked, CAMERA, rotations=rot[0], root=root[0])
    theirs = threejs.render(path, CAMERA, clip="walk", time=t, anisotropy=16)
    overlap, diff = compare(colour, body, theirs, theirs[..., 3] > 0)
    # Both filter the texture with mipmaps and 16x anisotropy, on different rasterisers
    # (llvmpipe, SwiftShader) whose level choices differ on the striped shirt: measured
    # 1.1 levels mean, 10 at the 99th percentile.
    assert overlap > 0.99 and diff.mean() < 2.0 and np.percentile(diff, 99) <= 20, \
        (overlap, diff.mean(), np.percentile(diff, 99))


def test_three_js_shows_our_vrm_in_its_t_pose(person, tmp_path):
    avatar, _ = person
    path, report = write_vrm(tmp_path / "ana.vrm", avatar)
    assert report.texture is not None
    back, _ = gltf.read(path)
    colour, body = ours(back, CAMERA)
    theirs = threejs.render(path, CAMERA, anisotropy=16)
    drawn = theirs[..., 3] > 0
    overlap, diff = compare(colour, body, theirs, drawn)
    assert overlap > 0.99 and diff.mean() < 2.0, (overlap, diff.mean())
    # In the T-pose the arms stretch out sideways: the picture is at least as wide as the
    # person is tall (the A-pose of the rig: about 45 % of it).
    rows, cols = np.nonzero(drawn)
    assert np.ptp(cols) > 0.9 * np.ptp(rows), (np.ptp(cols), np.ptp(rows))


def test_a_file_we_read_and_write_again_draws_as_the_original(shared_data, tmp_path):
    """CesiumMan (textured, 19 joints, its own walk): three.js draws our copy of it as it
    draws the original, in its rest pose and posed by the animation we carried over."""
    original = shared_data / "gltf" / "CesiumMan.glb"
    if not original.exists():
        pytest.skip(f"{original} is absent")
    with pytest.warns(gltf.GltfWarning):
        avatar, clips = gltf.read(original)
    copy = gltf.write(tmp_path / "cesium.glb", avatar, clips)
    camera = front_camera(center=(0.0, 0.75, 0.0), distance=2.2, size=SIZE, side=True)
    for t in (None, 0.0, 1.25):
        pose = {} if t is None else dict(clip=0, time=t)
        # Sampled alike: the original asks for NEAREST_MIPMAP_LINEAR, and we write every
        # texture's sampler as trilinear.
        a = threejs.render(original, camera, trilinear=True, **pose)
        b = threejs.render(copy, camera, trilinear=True, **pose)
        overlap, diff = compare(a, a[..., 3] > 0, b, b[..., 3] > 0)
        assert (a[..., 3] > 0).mean() > 0.02, t
        if t is None:
            # Measured: the same pixels, 0.001 levels mean.
            assert overlap > 0.999 and diff.mean() < 0.1, (overlap, diff.mean())
        else:
            # Our clips keep only the root's translation, and CesiumMan's animation holds
            # one joint 3 mm off its rest offset: outlines move by a fraction of a pixel
            # (measured IoU 0.978-0.984, 1.4-2.0 levels mean two pixels in).
            core = ndimage.binary_erosion((a[..., 3] > 0) & (b[..., 3] > 0), iterations=2)
            diff = np.abs(a[..., :3].astype(int) - b[..., :3].astype(int)).max(axis=2)[core]
            assert overlap > 0.97 and diff.mean() < 3.0, (t, overlap, diff.mean())


def _axis_angle(axis, degrees) -> np.ndarray:
    half = np.radians(degrees) / 2
    return np.array([*(np.sin(half) * np.asarray(axis, np.float64)), np.cos(half)])


def _world_turns(skeleton, turns: dict) -> np.ndarray:
    """Local rotations (J, 4) of ``skeleton`` turned from its rest pose by ``turns``
    ({joint: (x, y, z, w)}, each a rotation in world axes about the joint; none of the
    joints an ancestor of another): what a VRM's normalised bone rotation means."""
    rot = np.array(skeleton.rest_rotation)
    world = skeleton.rest_global
    for name, q in turns.items():
        j = skeleton.index[name]
        p = skeleton.parents[j]
        wp = from_matrix(world[p][:3, :3]) if p >= 0 else np.array([0.0, 0.0, 0.0, 1.0])
        rot[j] = multiply(multiply(conjugate(wp), multiply(q, wp)), rot[j])
    return rot


@pytest.mark.parametrize("version", ["1.0", "0.0"])
def test_three_vrm_reads_our_vrm_and_poses_its_humanoid_as_we_do(person, tmp_path, version):
    """pixiv's three-vrm (what VRM web apps load files with) finds the meta and every
    human bone, and its normalised humanoid, turned bone by bone, deforms the mesh as the
    runtime does with the same turns; in VRM 1.0 and in VRM 0.x (the model facing -Z)."""
    avatar, _ = person
    thumbnail = np.zeros((64, 64, 3), np.uint8)
    path, _ = write_vrm(tmp_path / "ana.vrm", avatar, VrmMeta(name="Ana", authors=("Ana B.", "rapid-avatar")),
                        version=version, thumbnail=thumbnail)
    back, _ = gltf.read(path)
    turns = {"leftUpperArm": _axis_angle([0, 0, 1], -60), "rightUpperLeg": _axis_angle([1, 0, 0], -40),
             "head": _axis_angle([0, 1, 0], 40), "rightLowerArm": _axis_angle([0, 1, 0], 70)}
    theirs, read = threejs.render_vrm(path, CAMERA, turns, anisotropy=16)
    if version == "1.0":
        assert read["metaVersion"] == "1" and read["name"] == "Ana"
        assert read["authors"] == ["Ana B.", "rapid-avatar"] and read["licenseUrl"] == LICENSE_URL
        assert set(REQUIRED_BONES) <= set(read["bones"])
    else:
        assert read["metaVersion"] == "0" and read["title"] == "Ana" and read["author"] == "Ana B., rapid-avatar"
        assert read["licenseName"] == "Redistribution_Prohibited" and read["allowedUserName"] == "OnlyAuthor"
        assert set(VRM0_REQUIRED_BONES) <= set(read["bones"])
        # Facing -Z: the character's left hand is on the -X side.
        hands = {s: back.skeleton.rest_positions[back.skeleton.index[f"{s}Hand"]] for s in ("left", "right")}
        assert hands["left"][0] < -0.5 < 0.5 < hands["right"][0]
    assert set(read["bones"]) <= set(back.skeleton.names) and read["thumbnail"] == [64, 64]
    colour, body = ours(back, CAMERA, rotations=_world_turns(back.skeleton, turns))
    _, rest = ours(back, CAMERA)
    overlap, diff = compare(colour, body, theirs, theirs[..., 3] > 0)
    # Measured: IoU 0.999, 1.4 levels mean (the texture's filtering, as above).
    assert overlap > 0.99 and diff.mean() < 2.0, (overlap, diff.mean())
    # The turns moved the picture: the T-pose is far from it (measured IoU 0.79).
    assert iou(rest, theirs[..., 3] > 0) < 0.9


@pytest.mark.parametrize("source", ["default walk", "CMU walk"])
def test_three_vrm_animation_plays_our_vrma_as_the_spec_says(person, tmp_path, shared_data, source):
    """A .vrma we write, played on our VRM by pixiv's three-vrm-animation (what VRM web
    apps play motions with), puts every human bone where the VRM Animation spec says:
    the file's rotations applied to the T-posed normalised humanoid, the hips'
    translation scaled by the two hips heights."""
    from avatars.vrma import on_canonical, write_vrma
    from motions import Skeleton, bvh, forward_kinematics
    from motions.defaults import default_clips
    from motions.editing import ClipEdit, edit_clip

    avatar, _ = person
    path, _ = write_vrm(tmp_path / "ana.vrm", avatar)
    back, _ = gltf.read(path)
    if source == "default walk":
        clip = default_clips()["walk"]
    else:
        take = bvh.read(shared_data / "bvh" / "cmu" / "cmu_02_walk.bvh", scale=0.056444)
        clip, _ = edit_clip(take, ClipEdit(trim=(0.5, 2.5), loop=True))
    motion = write_vrma(tmp_path / "walk.vrma", clip)
    canon = on_canonical(clip)                               # what the file holds
    t = 12 / canon.fps                                       # on a key
    _, read = threejs.render_vrm(path, CAMERA, vrma=motion, vrma_time=t)
    theirs = read["positions"]
    # The spec's pose: the VRM's T-pose with every rest rotation taken out (the
    # normalised humanoid), the file's local rotations on it, the hips where the file
    # puts them times the ratio of the hips heights.
    sk = back.skeleton
    rest = sk.rest_positions
    offsets = np.array([rest[j] - (rest[p] if p >= 0 else 0.0) for j, p in enumerate(sk.parents)])
    normalised = Skeleton(sk.names, sk.parents, offsets, np.tile([0.0, 0.0, 0.0, 1.0], (sk.joint_count, 1)))
    rot, root = canon.sample([t])
    order = [canon.skeleton.index[n] for n in sk.names]
    hips = canon.skeleton.index["hips"]
    scale = rest[sk.index["hips"], 1] / canon.skeleton.rest_positions[hips, 1]
    expected = forward_kinematics(normalised, rot[0][order], root[0] * scale)[..., :3, 3]
    got = np.array([theirs[n] for n in sk.names])
    err = np.linalg.norm(got - expected, axis=1)
    # Measured: under 0.0001 mm for every bone (float32 in the file and in three.js).
    assert err.max() < 1e-3, dict(zip(sk.names, np.round(err * 1000, 2)))
    # The motion moved the bones: the T-pose is far from it.
    assert np.linalg.norm(got - rest, axis=1).max() > 0.1


def _mapped_strips(tmp_path):
    """Four strips with materials of their own, each with a tilted-block normal map
    (scales 1, 0.5, 1.5, -1), two glowing (a map times 0.6, a plain colour), mapped
    alike in u and v; the file and what we read from it (one mesh, one atlas per map)."""
    import warnings

    from test_gltf_maps import _blocks, _file, _normal_blocks
    from test_gltf_parts import _strip

    rng = np.random.default_rng(5)
    parts = []
    for k, (scale, glow, emissive) in enumerate(((1.0, (0, 0, 0), None), (0.5, (0.6, 0.6, 0.6), _blocks(120, 40)),
                                                 (1.5, (0.3, 0.1, 0.0), None), (-1.0, (0, 0, 0), None))):
        factor = (*rng.uniform(0.4, 1.0, 3), 1.0)
        parts.append(dict(factor=factor, normal=_normal_blocks(120, 50 + k), scale=scale, emissive=emissive,
                          glow=glow))
    v = _strip()[0]
    uv = np.c_[(v[:, 0] + 0.1) / 1.2, 1.0 - v[:, 1] / 1.2]     # 0.2 x 1.2 m: u to 1/6, v to 1
    original, _ = _file(tmp_path / "original.glb", [(kw, uv) for kw in parts])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gltf.GltfWarning)
        avatar, _ = gltf.read(original)
    assert avatar.mesh.maps.normal is not None and avatar.mesh.maps.emissive is not None
    return original, avatar


STRIPS = front_camera(center=(0.45, 0.6, 0.0), distance=1.9, size=SIZE)


def test_three_js_shades_our_combined_normal_and_emissive_maps_as_the_original(tmp_path):
    """Our copy of the four strips (the scales and factors baked into the atlases'
    texels, tangents written for the normal map) lit with its normal and emissive maps
    by three.js as the original is: the tangent frame, its handedness, the baked scales
    and the atlas places all agree."""
    original, avatar = _mapped_strips(tmp_path)
    copy = gltf.write(tmp_path / "copy.glb", avatar)
    a = threejs.render(original, STRIPS, light=LIGHT, maps=True)
    b = threejs.render(copy, STRIPS, light=LIGHT, maps=True)
    flat = threejs.render(copy, STRIPS, light=LIGHT)
    overlap, diff = compare(a, a[..., 3] > 0, b, b[..., 3] > 0)
    _, unmapped = compare(a, a[..., 3] > 0, flat, flat[..., 3] > 0)
    # Measured: IoU 1.0, 0.35 levels mean, 1 at the 99th percentile; without the maps
    # 64 levels mean, and 76 with the tangents' handedness flipped. The strips are mapped
    # alike in u and v: where they are not, three.js's tangents from screen-space
    # derivatives (the original has no tangents) are not unit length, and it shades
    # the original's bumps flatter than the glTF tangent frame says.
    assert (a[..., 3] > 0).mean() > 0.1 and overlap > 0.99, overlap
    assert diff.mean() < 1.5 and np.percentile(diff, 99) <= 8, (diff.mean(), np.percentile(diff, 99))
    assert unmapped.mean() > 10 * max(diff.mean(), 0.5), unmapped.mean()


def test_the_runtime_shades_normal_and_emissive_maps_as_three_js_does(tmp_path):
    """The runtime renderer draws the strips' normal and emissive maps as three.js draws
    our file, at rest and with the strips bent 35 degrees at their middle joint (the
    tangents are skinned with the normals)."""
    from avatars import MaterialMaps
    from motions import Clip

    _, avatar = _mapped_strips(tmp_path)
    sk = avatar.skeleton
    bend = np.array(sk.rest_rotation, np.float64)
    half = np.radians(35.0) / 2
    bend[1] = multiply(np.array([0.0, 0.0, np.sin(half), np.cos(half)]), bend[1])    # about +Z: the tangents turn
    clip = Clip(sk, 30.0, np.stack([sk.rest_rotation, bend]), np.zeros((2, 3)), name="bend")
    copy = gltf.write(tmp_path / "copy.glb", avatar, [clip])
    plain = Avatar(replace(avatar.mesh, maps=MaterialMaps(metallic=1.0, roughness=1.0)), sk)
    for frame, rotations in ((None, None), (1, bend)):
        colour, drawn = ours(avatar, STRIPS, rotations=rotations, light=LIGHT)
        unmapped, _ = ours(plain, STRIPS, rotations=rotations, light=LIGHT)
        pose = {} if frame is None else dict(clip="bend", time=frame / clip.fps)
        theirs = threejs.render(copy, STRIPS, light=LIGHT, maps=True, anisotropy=16, **pose)
        overlap, diff = compare(colour, drawn, theirs, theirs[..., 3] > 0)
        _, off = compare(unmapped, drawn, theirs, theirs[..., 3] > 0)
        # Measured: IoU 0.995, 1.0 / 0.95 levels mean (rest / bent), 17 / 14 at the 99th
        # percentile (the blocks' edges, sampled half a texel apart); without the maps
        # 64 levels mean, and 19 bent with the tangents left unskinned.
        assert drawn.mean() > 0.05 and overlap > 0.99, (frame, overlap)
        assert diff.mean() < 2.0 and np.percentile(diff, 99) <= 24, (frame, diff.mean(), np.percentile(diff, 99))
        assert off.mean() > 10 * max(diff.mean(), 0.5), (frame, off.mean())
