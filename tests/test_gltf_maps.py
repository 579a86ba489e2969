"""Normal, metallic-roughness, occlusion and emissive maps: read, combined over a
character's parts into atlases on the base colour's texture coordinates, written, and
drawn by another viewer as the original file draws."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pygltflib as gl
import pytest
from test_gltf_parts import REST_R, _chain, _Doc, _skin, _strip, _world

from avatars import MaterialMaps, MeshError, SkinnedMesh, gltf
from avatars.srgb import linear_to_srgb
from avatars.texture import TextureError, bake_vertex_colors

BLOCKS = 8          # the test images are 8 x 8 blocks of one value each


def _blocks(size: int, seed: int, low=0, high=256) -> np.ndarray:
    """(size, size, 3) uint8: 8 x 8 blocks of random values (size a multiple of 8)."""
    rng = np.random.default_rng(seed)
    cells = rng.integers(low, high, (BLOCKS, BLOCKS, 3), dtype=np.uint8)
    return np.repeat(np.repeat(cells, size // BLOCKS, 0), size // BLOCKS, 1)


def _normal_blocks(size: int, seed: int) -> np.ndarray:
    """A normal map of 8 x 8 blocks, each tilted up to 40 degrees, encoded as glTF does."""
    rng = np.random.default_rng(seed)
    tilt = np.radians(rng.uniform(0, 40, (BLOCKS, BLOCKS)))
    turn = rng.uniform(0, 2 * np.pi, (BLOCKS, BLOCKS))
    n = np.stack([np.sin(tilt) * np.cos(turn), np.sin(tilt) * np.sin(turn), np.cos(tilt)], -1)
    cells = np.round((n + 1) / 2 * 255).astype(np.uint8)
    return np.repeat(np.repeat(cells, size // BLOCKS, 0), size // BLOCKS, 1)


def _block_uv(n: int, seed: int) -> np.ndarray:
    """(n, 2) texture coordinates at block centres (what every resolution agrees on)."""
    rng = np.random.default_rng(seed)
    return (rng.integers(0, BLOCKS, (n, 2)) + 0.5) / BLOCKS


def _at(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """The texels (nearest) at glTF texture coordinates ``uv`` (origin top-left)."""
    h, w = image.shape[:2]
    return image[np.clip((uv[:, 1] * h).astype(int), 0, h - 1), np.clip((uv[:, 0] * w).astype(int), 0, w - 1)]


def _material(d: _Doc, *, base=None, factor=(1, 1, 1, 1), normal=None, scale=1.0, mr=None, metallic=1.0,
              roughness=1.0, occlusion=None, strength=1.0, emissive=None, glow=(0, 0, 0), normal_coord=None):
    """A glTF material; ``occlusion="packed"`` reads occlusion from the red channel of
    the metallic-roughness image (an ORM texture)."""
    pbr = gl.PbrMetallicRoughness(baseColorFactor=list(factor), metallicFactor=metallic, roughnessFactor=roughness)
    mat = gl.Material(pbrMetallicRoughness=pbr, emissiveFactor=list(glow))
    if base is not None:
        pbr.baseColorTexture = gl.TextureInfo(index=d.image(base))
    if normal is not None:
        mat.normalTexture = gl.NormalMaterialTexture(index=d.image(normal), scale=scale, texCoord=normal_coord)
    if mr is not None:
        pbr.metallicRoughnessTexture = gl.TextureInfo(index=d.image(mr))
    if occlusion is not None:
        index = pbr.metallicRoughnessTexture.index if isinstance(occlusion, str) else d.image(occlusion)
        mat.occlusionTexture = gl.OcclusionTextureInfo(index=index, strength=strength)
    if emissive is not None:
        mat.emissiveTexture = gl.TextureInfo(index=d.image(emissive))
    d.doc.materials.append(mat)
    return len(d.doc.materials) - 1


def _file(path, parts, extra_uv=False):
    """A skinned file of strips side by side (facing +Z, normals given), one per
    ``(material kwargs, uv or None)``."""
    d = _Doc()
    skin = _skin(d, _chain(d), _world(REST_R))
    v, f, j, w = _strip()
    prims = []
    for k, (kwargs, uv) in enumerate(parts):
        prim = d.primitive(v + [0.3 * k, 0, 0], j, w, f, _material(d, **kwargs), uv)
        prim.attributes.NORMAL = d.accessor(np.tile(np.float32([0, 0, 1]), (len(v), 1)), 5126, "VEC3")
        if extra_uv and uv is not None:
            prim.attributes.TEXCOORD_1 = d.accessor(np.asarray(uv[::-1], np.float32), 5126, "VEC2")
        prims.append(prim)
    d.doc.meshes.append(gl.Mesh(primitives=prims))
    d.doc.nodes.append(gl.Node(mesh=0, skin=skin))
    d.doc.scenes[0].nodes.append(len(d.doc.nodes) - 1)
    return d.save(path), len(v)


# ------------------------------------------------------------------ expected values


def _scaled_normal(texels: np.ndarray, scale: float) -> np.ndarray:
    n = texels / 255.0 * 2 - 1
    n[:, :2] *= scale
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return np.round((n + 1) / 2 * 255)


def _srgb8(linear) -> np.ndarray:
    return np.round(linear_to_srgb(np.asarray(linear, np.float64)) * 255)


def test_every_map_and_factor_survives_a_round_trip(tmp_path, gltf_validator):
    n_uv = _block_uv(12, 1)
    orm = _blocks(32, 2)
    path, _ = _file(tmp_path / "one.glb", [(dict(base=_blocks(16, 3), normal=_normal_blocks(32, 4), scale=0.7,
                                                 mr=orm, metallic=0.3, roughness=0.9, occlusion="packed",
                                                 strength=0.8, emissive=_blocks(8, 5), glow=(0.1, 0.2, 0.3)),
                                            n_uv)])
    avatar, _ = gltf.read(path)
    maps = avatar.mesh.maps
    assert np.array_equal(maps.normal, _normal_blocks(32, 4)) and maps.normal_scale == pytest.approx(0.7)
    assert np.array_equal(maps.metallic_roughness, orm) and maps.occlusion is maps.metallic_roughness
    assert (maps.metallic, maps.roughness, maps.occlusion_strength) == pytest.approx((0.3, 0.9, 0.8))
    assert np.array_equal(maps.emissive, _blocks(8, 5)) and maps.emissive_factor == pytest.approx((0.1, 0.2, 0.3))
    out = gltf.write(tmp_path / "again.glb", avatar)
    gltf_validator(out)
    doc = gl.GLTF2().load(str(out))
    mat = doc.materials[0]
    # One image each, the packed occlusion-metallic-roughness one written once.
    assert len(doc.images) == 4
    assert mat.occlusionTexture.index == mat.pbrMetallicRoughness.metallicRoughnessTexture.index
    again = gltf.read(out)[0].mesh.maps
    for name in MaterialMaps.IMAGES:
        assert np.array_equal(getattr(again, name), getattr(maps, name)), name
    assert (again.normal_scale, again.metallic, again.roughness, again.occlusion_strength) == pytest.approx(
        (0.7, 0.3, 0.9, 0.8))
    assert again.emissive_factor == pytest.approx((0.1, 0.2, 0.3))


def test_a_material_without_metallic_factors_is_read_as_glTF_defines_it(tmp_path):
    """glTF's defaults are metal (metallic 1, roughness 1): a file that says nothing is
    read as such, where a capture is written as a dielectric (metallic 0)."""
    d = _Doc()
    skin = _skin(d, _chain(d), _world(REST_R))
    v, f, j, w = _strip()
    d.doc.materials.append(gl.Material())                     # no pbrMetallicRoughness at all
    d.doc.meshes.append(gl.Mesh(primitives=[d.primitive(v, j, w, f, 0)]))
    d.doc.nodes.append(gl.Node(mesh=0, skin=skin))
    d.doc.scenes[0].nodes.append(len(d.doc.nodes) - 1)
    mesh = gltf.read(d.save(tmp_path / "bare.glb"))[0].mesh
    assert (mesh.maps.metallic, mesh.maps.roughness) == (1.0, 1.0)
    capture = SkinnedMesh(mesh.vertices, mesh.faces, mesh.joints, mesh.weights, mesh.inverse_bind)
    assert (capture.maps.metallic, capture.maps.roughness) == (0.0, 1.0)


def test_the_parts_maps_are_combined_on_the_base_colours_coordinates(tmp_path, gltf_validator):
    """Three parts: a skin with a base texture and a finer normal map (scale 0.5); a
    cloth with a metallic-roughness map whose red channel is its occlusion; a bare
    visor, metallic, glowing orange. One mesh comes out with four atlases, and every
    vertex reads in them what its own part's maps and factors said."""
    uv_a, uv_b = _block_uv(12, 10), _block_uv(12, 11)
    normal_a, orm_b = _normal_blocks(64, 12), _blocks(16, 13)
    parts = [(dict(base=_blocks(32, 14), normal=normal_a, scale=0.5, metallic=0.0, roughness=0.6), uv_a),
             (dict(factor=(0.2, 0.4, 0.6, 1.0), mr=orm_b, metallic=0.5, roughness=1.0, occlusion="packed",
                   strength=0.8), uv_b),
             (dict(metallic=1.0, roughness=0.2, glow=(1.0, 0.5, 0.0)), None)]
    path, n = _file(tmp_path / "three.glb", parts)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gltf.GltfWarning)
        avatar, _ = gltf.read(path)
    mesh = avatar.mesh
    maps = mesh.maps
    assert set(maps.images) == {"normal", "metallic_roughness", "occlusion", "emissive"}
    # The factors went into the texels.
    assert (maps.normal_scale, maps.metallic, maps.roughness, maps.occlusion_strength) == (1.0, 1.0, 1.0, 1.0)
    assert maps.emissive_factor == (1.0, 1.0, 1.0)
    a, b, c = slice(0, n), slice(n, 2 * n), slice(2 * n, 3 * n)
    flat = np.array([128, 128, 255])

    def read(image, part):
        return _at(image, mesh.uv[part]).astype(float)

    # The skin: its normal map with the scale applied, roughness 0.6, no metal, nothing else.
    assert np.abs(read(maps.normal, a) - _scaled_normal(_at(normal_a, uv_a).astype(float), 0.5)).max() <= 2
    assert np.abs(read(maps.metallic_roughness, a)[:, 1:] - [round(0.6 * 255), 0]).max() <= 1
    assert np.all(read(maps.occlusion, a)[:, 0] == 255) and np.all(read(maps.emissive, a) == 0)
    # The cloth: flat, its map times metallic 0.5, its occlusion at strength 0.8, and its
    # base colour factor (it has no base texture) in the base atlas.
    orm = _at(orm_b, uv_b).astype(float)
    assert np.all(read(maps.normal, b) == flat)
    assert np.abs(read(maps.metallic_roughness, b)[:, 1] - orm[:, 1]).max() <= 1
    assert np.abs(read(maps.metallic_roughness, b)[:, 2] - np.round(orm[:, 2] * 0.5)).max() <= 1
    assert np.abs(read(maps.occlusion, b)[:, 0] - np.round(255 - 0.8 * (255 - orm[:, 0]))).max() <= 1
    assert np.all(read(maps.emissive, b) == 0)
    assert np.abs(read(mesh.texture, b)[:, :3] - _srgb8([0.2, 0.4, 0.6])).max() <= 1
    # The visor: flat, metal, roughness 0.2, unoccluded, glowing (1, 0.5, 0) linear.
    assert np.all(read(maps.normal, c) == flat)
    assert np.abs(read(maps.metallic_roughness, c)[:, 1:] - [round(0.2 * 255), 255]).max() <= 1
    assert np.all(read(maps.occlusion, c)[:, 0] == 255)
    assert np.abs(read(maps.emissive, c) - _srgb8([1.0, 0.5, 0.0])).max() <= 1
    # Written and read again: the same maps.
    out = gltf.write(tmp_path / "combined.glb", avatar)
    gltf_validator(out)
    again = gltf.read(out)[0].mesh.maps
    for name in MaterialMaps.IMAGES:
        assert np.array_equal(getattr(again, name), getattr(maps, name)), name


def test_parts_that_differ_only_in_their_factors_get_a_map_of_solid_blocks(tmp_path):
    """Two untextured parts, one metal and one not: their vertex colours take the base
    colours as before, and a metallic-roughness map of two blocks tells them apart."""
    path, n = _file(tmp_path / "two.glb", [(dict(factor=(1, 0, 0, 1), metallic=1.0, roughness=0.3), None),
                                           (dict(factor=(0, 0, 1, 1), metallic=0.0, roughness=0.9), None)])
    mesh = gltf.read(path)[0].mesh
    mr = _at(mesh.maps.metallic_roughness, mesh.uv).astype(int)
    assert np.all(mr[:n, 1:] == [round(0.3 * 255), 255]) and np.all(mr[n:, 1:] == [round(0.9 * 255), 0])
    assert mesh.maps.normal is None and mesh.maps.emissive is None


def test_a_map_on_other_texture_coordinates_is_left_out_and_said(tmp_path):
    path, _ = _file(tmp_path / "coords.glb", [(dict(base=_blocks(16, 20), normal=_normal_blocks(16, 21),
                                                    normal_coord=1), _block_uv(12, 22))], extra_uv=True)
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always", gltf.GltfWarning)
        avatar, _ = gltf.read(path)
    assert any("normal map read other texture coordinates" in str(w.message) for w in said)
    assert avatar.meta["import"]["maps_dropped"] == ["normal map"]
    assert avatar.mesh.maps.normal is None and avatar.mesh.texture is not None


def test_bad_maps_are_refused_by_name(tmp_path):
    path, _ = _file(tmp_path / "one.glb", [(dict(normal=_normal_blocks(16, 30)), _block_uv(12, 31))])
    mesh = gltf.read(path)[0].mesh
    assert mesh.maps.normal is not None and mesh.texture is None
    with pytest.raises(MeshError, match="maps.normal: expected a .H, W, 3. uint8 image"):
        MaterialMaps(normal=np.zeros((4, 4, 3), np.float32))
    with pytest.raises(MeshError, match="maps.metallic: expected a number in"):
        MaterialMaps(metallic=1.5)
    with pytest.raises(MeshError, match="maps.emissive_factor: non-finite"):
        MaterialMaps(emissive_factor=(0.0, np.nan, 0.0))
    with pytest.raises(MeshError, match="the normal map needs texture coordinates"):
        SkinnedMesh(mesh.vertices, mesh.faces, mesh.joints, mesh.weights, mesh.inverse_bind, maps=mesh.maps)
    # Baking vertex colours would give the mesh new texture coordinates: the normal map
    # would no longer fit, so it is refused rather than silently broken.
    coloured = SkinnedMesh(mesh.vertices, mesh.faces, mesh.joints, mesh.weights, mesh.inverse_bind,
                           colors=np.full((mesh.vertex_count, 4), 200, np.uint8), uv=mesh.uv, maps=mesh.maps)
    with pytest.raises(TextureError, match="normal map reads its texture coordinates"):
        bake_vertex_colors(coloured)


def test_the_metallic_factors_of_a_capture_are_unchanged_in_the_file(tmp_path):
    d = _Doc()
    skin = _skin(d, _chain(d), _world(REST_R))
    v, f, j, w = _strip()
    d.doc.meshes.append(gl.Mesh(primitives=[d.primitive(v, j, w, f)]))
    d.doc.nodes.append(gl.Node(mesh=0, skin=skin))
    d.doc.scenes[0].nodes.append(len(d.doc.nodes) - 1)
    avatar, _ = gltf.read(d.save(tmp_path / "plain.glb"))
    plain = SkinnedMesh(avatar.mesh.vertices, avatar.mesh.faces, avatar.mesh.joints, avatar.mesh.weights,
                        avatar.mesh.inverse_bind)
    from avatars import Avatar

    out = gltf.write(tmp_path / "capture.glb", Avatar(plain, avatar.skeleton))
    doc = json.loads(gl.GLTF2().load(str(out)).to_json())
    pbr = doc["materials"][0]["pbrMetallicRoughness"]
    assert (pbr["metallicFactor"], pbr["roughnessFactor"]) == (0.0, 1.0)
    assert not doc.get("images") and "normalTexture" not in doc["materials"][0]


@pytest.mark.parametrize("mirrored", [False, True])
def test_tangents_run_along_u_with_the_handedness_of_v(mirrored):
    """A cylinder mapped round by u and up by v (v measured upwards): the tangent is the
    direction of increasing u round the axis, within 0.5 degrees, and ``cross(n, t) w``
    points up the cylinder; mirroring u turns the tangent round and flips w."""
    from avatars.mesh import vertex_tangents

    rings, segments = 12, 48
    angle = np.linspace(0, 2 * np.pi, segments + 1)        # a seam: the first column twice
    y = np.linspace(0.0, 1.0, rings)
    a, h = np.meshgrid(angle, y)
    v = np.c_[np.sin(a.ravel()), h.ravel(), np.cos(a.ravel())]
    n = np.c_[np.sin(a.ravel()), np.zeros(a.size), np.cos(a.ravel())]
    u = a.ravel() / (2 * np.pi)
    uv = np.c_[1.0 - u if mirrored else u, 1.0 - h.ravel()]       # glTF's v runs down
    cols = segments + 1
    quads = [(r * cols + s, r * cols + s + 1, (r + 1) * cols + s, (r + 1) * cols + s + 1)
             for r in range(rings - 1) for s in range(segments)]
    faces = np.array([f for q0, q1, q2, q3 in quads for f in ((q0, q1, q3), (q0, q3, q2))])
    t = vertex_tangents(v, n, uv, faces)
    round_ = np.c_[np.cos(a.ravel()), np.zeros(a.size), -np.sin(a.ravel())]    # d(position)/d(angle)
    want = -round_ if mirrored else round_
    error = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", t[:, :3], want), -1, 1)))
    assert error.max() < 0.5, error.max()
    assert np.allclose(np.linalg.norm(t[:, :3], axis=1), 1, atol=1e-5)
    bitangent = np.cross(n, t[:, :3]) * t[:, 3:4]
    assert np.all(bitangent[:, 1] > 0.99)


def test_re_rigging_a_character_keeps_its_maps(shared_data, tmp_path, gltf_validator):
    """CesiumMan given a normal map and a metallic-roughness map, then re-rigged from its
    mesh (`avatar rig`): the rigged file has the same maps, with tangents."""
    from dataclasses import replace

    from avatar_cli.main import main
    from avatars import Avatar

    source = shared_data / "gltf" / "CesiumMan.glb"
    if not source.exists():
        pytest.skip(f"{source} is absent")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gltf.GltfWarning)
        avatar, _ = gltf.read(source)
    maps = MaterialMaps(normal=_normal_blocks(64, 60), normal_scale=0.8, metallic_roughness=_blocks(32, 61),
                        metallic=0.2, roughness=0.7)
    dressed = gltf.write(tmp_path / "dressed.glb", Avatar(replace(avatar.mesh, maps=maps), avatar.skeleton))
    out = tmp_path / "rigged.glb"
    assert main(["rig", str(dressed), "--front", "x", "-o", str(out)]) == 0
    gltf_validator(out)
    rigged = gltf.read(out)[0].mesh
    assert np.array_equal(rigged.maps.normal, maps.normal) and rigged.maps.normal_scale == pytest.approx(0.8)
    assert np.array_equal(rigged.maps.metallic_roughness, maps.metallic_roughness)
    assert (rigged.maps.metallic, rigged.maps.roughness) == pytest.approx((0.2, 0.7))
    assert gl.GLTF2().load(str(out)).meshes[0].primitives[0].attributes.TANGENT is not None


def test_a_static_file_keeps_the_maps_of_its_meshes(tmp_path):
    """What `avatar rig` reads from an unrigged GLB (through trimesh): two boxes, one with
    a normal map, one metallic; one mesh with a normal atlas and a metallic-roughness
    atlas telling them apart."""
    import trimesh
    from PIL import Image
    from trimesh.visual import TextureVisuals
    from trimesh.visual.material import PBRMaterial

    from capture.rigging.rig import load_mesh

    boxes = []
    normal = _normal_blocks(16, 70)
    for k in range(2):
        box = trimesh.creation.box()
        box.apply_translation([2.0 * k, 0, 0])
        material = PBRMaterial(baseColorTexture=Image.fromarray(_blocks(8, 71 + k)),
                               normalTexture=Image.fromarray(normal) if k == 0 else None,
                               metallicFactor=float(k), roughnessFactor=0.5)
        # trimesh's v runs up: its (1/16, 15/16) is the top left block of the images.
        uv = np.tile([0.5 / BLOCKS, 1 - 0.5 / BLOCKS], (len(box.vertices), 1))
        box.visual = TextureVisuals(uv=uv, material=material)
        boxes.append(box)
    trimesh.Scene(boxes).export(tmp_path / "static.glb")
    loaded = load_mesh(tmp_path / "static.glb")
    left = loaded.vertices[:, 0] < 1
    assert loaded.maps.normal is not None and loaded.maps.metallic_roughness is not None
    got = _at(loaded.maps.normal, loaded.uv)
    assert np.array_equal(got[left], np.tile(normal[0, 0], (left.sum(), 1)))
    assert np.all(got[~left] == [128, 128, 255])
    mr = _at(loaded.maps.metallic_roughness, loaded.uv).astype(int)
    assert np.all(mr[left, 1:] == [128, 0]) and np.all(mr[~left, 1:] == [128, 255])
