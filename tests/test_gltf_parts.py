"""Characters made of several meshes and materials (body, clothes, hair, eyes as
separate skinned nodes and primitives), read as one avatar that shows and moves as the
file does. The files are built here, byte by byte, with pygltflib."""

import io
import warnings

import numpy as np
import pygltflib as gl
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from avatars import gltf
from avatars.srgb import linear_to_srgb, srgb_to_linear
from motions import forward_kinematics

REST_T = np.array([[0.0, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.5, 0.0]])
REST_R = Rotation.from_euler("z", [[0.0], [20.0], [-10.0]], degrees=True)


class _Doc:
    def __init__(self):
        self.doc = gl.GLTF2(asset=gl.Asset(version="2.0"), scene=0, scenes=[gl.Scene(nodes=[])])
        self.blob = bytearray()

    def accessor(self, array, component, kind):
        array = np.ascontiguousarray(array)
        while len(self.blob) % 4:
            self.blob.append(0)
        self.doc.bufferViews.append(gl.BufferView(buffer=0, byteOffset=len(self.blob), byteLength=array.nbytes))
        self.blob += array.tobytes()
        extra = {}
        if kind == "VEC3" and component == 5126 and array.ndim == 2 and array.shape[1] == 3:
            extra = {"min": array.min(0).tolist(), "max": array.max(0).tolist()}
        self.doc.accessors.append(gl.Accessor(bufferView=len(self.doc.bufferViews) - 1, componentType=component,
                                              count=len(array), type=kind, **extra))
        return len(self.doc.accessors) - 1

    def image(self, pixels):
        png = io.BytesIO()
        Image.fromarray(pixels).save(png, format="PNG")
        data = png.getvalue()
        while len(self.blob) % 4:
            self.blob.append(0)
        self.doc.bufferViews.append(gl.BufferView(buffer=0, byteOffset=len(self.blob), byteLength=len(data)))
        self.blob += data
        self.doc.images.append(gl.Image(bufferView=len(self.doc.bufferViews) - 1, mimeType="image/png"))
        self.doc.textures.append(gl.Texture(source=len(self.doc.images) - 1))
        return len(self.doc.textures) - 1

    def material(self, factor, texture=None):
        pbr = gl.PbrMetallicRoughness(baseColorFactor=list(factor))
        if texture is not None:
            pbr.baseColorTexture = gl.TextureInfo(index=texture)
        self.doc.materials.append(gl.Material(pbrMetallicRoughness=pbr))
        return len(self.doc.materials) - 1

    def primitive(self, v, joints, weights, faces, material=None, uv=None):
        attrs = gl.Attributes(POSITION=self.accessor(np.asarray(v, np.float32), 5126, "VEC3"),
                              JOINTS_0=self.accessor(np.asarray(joints, np.uint16), 5123, "VEC4"),
                              WEIGHTS_0=self.accessor(np.asarray(weights, np.float32), 5126, "VEC4"))
        if uv is not None:
            attrs.TEXCOORD_0 = self.accessor(np.asarray(uv, np.float32), 5126, "VEC2")
        return gl.Primitive(attributes=attrs, indices=self.accessor(np.asarray(faces, np.uint32).ravel(), 5125,
                                                                    "SCALAR"), material=material)

    def save(self, path):
        self.doc.buffers.append(gl.Buffer(byteLength=len(self.blob)))
        self.doc.set_binary_blob(bytes(self.blob))
        self.doc.save_binary(str(path))
        return path


def _chain(d: _Doc, rotations: Rotation = REST_R) -> list[int]:
    """Three joint nodes root -> mid -> tip, added to the scene; their indices."""
    base = len(d.doc.nodes)
    for k in range(3):
        d.doc.nodes.append(gl.Node(name=f"j{k}", translation=REST_T[k].tolist(),
                                   rotation=rotations[k].as_quat().tolist(),
                                   children=[base + k + 1] if k < 2 else []))
    d.doc.scenes[0].nodes.append(base)
    return [base, base + 1, base + 2]


def _world(rotations: Rotation) -> np.ndarray:
    """(3, 4, 4) world matrices of the chain for local rotations (3 quaternions)."""
    out, m = [], np.eye(4)
    for k in range(3):
        local = np.eye(4)
        local[:3, :3] = rotations[k].as_matrix()
        local[:3, 3] = REST_T[k]
        m = m @ local
        out.append(m)
    return np.stack(out)


def _strip(n=6, x=0.1, rng=None):
    """A strip of 2n vertices up the chain (y 0-1.2 m), its triangles, and per vertex two
    influences blending the joints below and above."""
    y = np.linspace(0.0, 1.2, n)
    v = np.concatenate([np.c_[np.full(n, -x), y, np.zeros(n)], np.c_[np.full(n, x), y, np.zeros(n)]])
    f = np.array([[i, i + n, i + 1] for i in range(n - 1)] + [[i + 1, i + n, i + n + 1] for i in range(n - 1)])
    s = np.clip(v[:, 1] / 0.5, 0.0, 2.0)
    lo = np.minimum(np.floor(s), 1).astype(int)
    t = s - lo
    joints = np.c_[lo, lo + 1, np.zeros((len(v), 2), int)]
    weights = np.c_[1 - t, t, np.zeros((len(v), 2))]
    return v, f, joints, weights


def _skin(d, joint_nodes, bind_world):
    ibm = np.linalg.inv(bind_world).transpose(0, 2, 1).astype(np.float32)
    d.doc.skins.append(gl.Skin(joints=joint_nodes, inverseBindMatrices=d.accessor(ibm.reshape(-1, 16), 5126, "MAT4")))
    return len(d.doc.skins) - 1


def _texture_pixels():
    rng = np.random.default_rng(3)
    return rng.integers(0, 256, (4, 8, 3), dtype=np.uint8)


def _character(path, tiling=False):
    """Body (two primitives: textured, and plain blue), hair (its own skin: two of the
    joints, listed tip first, bound in another pose, sharing the body's textured
    material), and a second character (another skeleton) that must be left out."""
    d = _Doc()
    chain = _chain(d)
    rest_world = _world(REST_R)
    tex = d.image(_texture_pixels())
    textured = d.material((1.0, 0.5, 0.25, 1.0), tex)
    blue = d.material((0.0, 0.0, 1.0, 1.0))
    v, f, j, w = _strip()
    # Texture coordinates at texel centres, so that the texel each vertex shows is known.
    cols, rows = np.arange(len(v)) % 8, (np.arange(len(v)) // 8) % 4
    uv = np.c_[(cols + 0.5) / 8, (rows + 0.5) / 4] + (np.c_[np.arange(len(v)) % 2, np.zeros(len(v))] if tiling else 0)
    body_skin = _skin(d, chain, rest_world)
    body = gl.Mesh(primitives=[d.primitive(v, j, w, f, textured, uv),
                               d.primitive(v + [0, 0, 0.1], j, w, f, blue)])
    # Hair: its own skin over [tip, mid], bound with the character turned 30 degrees and
    # moved 0.2 m (an exporter's offset), its positions stored in that bind space.
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_euler("y", 30, degrees=True).as_matrix()
    offset[:3, 3] = (0.2, 0.0, 0.0)
    bind_world = offset @ rest_world
    hv, hf, _, _ = _strip(4, 0.05)
    hv = hv * [1, 0.3, 1] + [0, 0.8, 0.05]             # around the top joints, in the rest pose
    s = np.clip(hv[:, 1] - 0.5, 0, 0.5) / 0.5
    hw = np.c_[1 - s, s, np.zeros((len(hv), 2))]
    hj = np.c_[np.ones(len(hv), int), np.full(len(hv), 2), np.zeros((len(hv), 2), int)]
    hv_bind = hv @ offset[:3, :3].T + offset[:3, 3]
    hair_skin = _skin(d, [chain[2], chain[1]], bind_world[[2, 1]])
    hair_j = np.where(hj == 2, 0, 1)                  # indices into [tip, mid]
    hair = gl.Mesh(primitives=[d.primitive(hv_bind, hair_j, hw, hf, textured, uv[:len(hv)])])
    # Another character: its own one-joint skeleton.
    d.doc.nodes.append(gl.Node(name="other", translation=[2.0, 0, 0]))
    other = len(d.doc.nodes) - 1
    d.doc.scenes[0].nodes.append(other)
    moved = np.eye(4)
    moved[0, 3] = 2.0
    other_skin = _skin(d, [other], moved[None])
    ov, of, oj, ow = _strip(3)
    one = np.c_[np.ones(len(ov)), np.zeros((len(ov), 3))]
    third = gl.Mesh(primitives=[d.primitive(ov + [2, 0, 0], np.zeros_like(oj), one, of, blue)])
    # Glasses: a mesh without a skin, a child of the tip joint; and a loose one at the
    # scene's top, hanging from no joint, to be left out.
    gv = np.array([[-0.05, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 0.05, 0.0]])
    glasses = gl.Mesh(primitives=[gl.Primitive(attributes=gl.Attributes(
        POSITION=d.accessor(gv.astype(np.float32), 5126, "VEC3")),
        indices=d.accessor(np.array([0, 1, 2], np.uint32), 5125, "SCALAR"), material=blue)])
    d.doc.meshes += [body, hair, third, glasses]
    for mesh, skin in ((0, body_skin), (1, hair_skin), (2, other_skin)):
        d.doc.nodes.append(gl.Node(mesh=mesh, skin=skin))
        d.doc.scenes[0].nodes.append(len(d.doc.nodes) - 1)
    glasses_local = np.eye(4)
    glasses_local[:3, :3] = Rotation.from_euler("y", 15, degrees=True).as_matrix()
    glasses_local[:3, 3] = (0.0, 0.1, 0.1)
    d.doc.nodes.append(gl.Node(mesh=3, matrix=glasses_local.T.ravel().tolist()))
    d.doc.nodes[chain[2]].children.append(len(d.doc.nodes) - 1)
    d.doc.nodes.append(gl.Node(mesh=3, translation=[5.0, 0, 0]))
    d.doc.scenes[0].nodes.append(len(d.doc.nodes) - 1)
    # One animation: the mid joint turns 40 degrees about x over a second.
    times = d.accessor(np.array([0.0, 1.0], np.float32), 5126, "SCALAR")
    keys = (REST_R[1] * Rotation.from_euler("x", [[0.0], [40.0]], degrees=True)).as_quat()
    keys = Rotation.from_quat(keys).as_quat().astype(np.float32)
    d.doc.animations.append(gl.Animation(name="bend", samplers=[gl.AnimationSampler(
        input=times, output=d.accessor(keys, 5126, "VEC4"))], channels=[gl.AnimationChannel(
            sampler=0, target=gl.AnimationChannelTarget(node=chain[1], path="rotation"))]))
    d.save(path)
    return {"body": (v, j, w, uv), "hair": (hv, hj, hw), "glasses": (gv, glasses_local), "rest_world": rest_world,
            "keys": keys}


def _expected_skinned(info, time):
    """Body then hair vertices at ``time`` of the bend, by the glTF skinning formula
    from the rest-pose positions (independent of avatars.gltf)."""
    rot = list(REST_R.as_quat())
    q = Rotation.from_quat(info["keys"])
    rot[1] = (q[0] * Rotation.from_rotvec(time * (q[0].inv() * q[1]).as_rotvec())).as_quat()
    world = _world(Rotation.from_quat(rot))
    skin = world @ np.linalg.inv(info["rest_world"])
    out = []
    for v, j, w in (info["body"][:3], (info["body"][0] + [0, 0, 0.1],) + info["body"][1:3], info["hair"]):
        m = np.einsum("vk,vkij->vij", w, skin[j])
        out.append(np.einsum("vij,vj->vi", m[:, :3, :3], v) + m[:, :3, 3])
    gv, local = info["glasses"]
    m = world[2] @ local
    out.append(gv @ m[:3, :3].T + m[:3, 3])
    return np.concatenate(out)


def _skinned(avatar, clip, time):
    rot, root = clip.sample(np.array([time]))
    g = forward_kinematics(avatar.skeleton, rot, root)[0] @ avatar.mesh.inverse_bind
    m = np.einsum("vk,vkij->vij", avatar.mesh.weights.astype(float), g[avatar.mesh.joints.astype(int)])
    return np.einsum("vij,vj->vi", m[:, :3, :3], avatar.mesh.vertices.astype(float)) + m[:, :3, 3]


def test_every_mesh_of_the_character_is_read_and_moves_with_its_own_skin(tmp_path, gltf_validator):
    info = _character(tmp_path / "character.glb")
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always", gltf.GltfWarning)
        avatar, clips = gltf.read(tmp_path / "character.glb")
    said = [str(w.message) for w in said]
    assert any("1 of 3 skinned mesh nodes belong to another skeleton than node 4" in m for m in said), said
    assert any("1 mesh nodes have no skin and hang from no joint" in m for m in said), said
    assert list(avatar.skeleton.names) == ["j0", "j1", "j2"]
    n_body, n_hair = len(info["body"][0]), len(info["hair"][0])
    # The other character and the loose mesh left out, the glasses kept.
    assert avatar.mesh.vertex_count == 2 * n_body + n_hair + 3
    assert avatar.meta["import"]["meshes_merged"] == 2 and avatar.meta["import"]["meshes_attached"] == 1
    for t in (0.0, 0.5, 1.0):
        err = np.abs(_skinned(avatar, clips[0], t) - _expected_skinned(info, t)).max()
        assert err < 1e-5, (t, err)
    out = gltf.write(tmp_path / "merged.glb", avatar, clips)
    gltf_validator(out)


def _shown(mesh) -> np.ndarray:
    """(V, 3) sRGB each vertex shows: its texel (nearest) times factor and colour."""
    rgb = np.ones((mesh.vertex_count, 3))
    if mesh.texture is not None:
        h, w = mesh.texture.shape[:2]
        col = np.clip((mesh.uv[:, 0] * w).astype(int), 0, w - 1)
        row = np.clip((mesh.uv[:, 1] * h).astype(int), 0, h - 1)
        rgb = srgb_to_linear(mesh.texture[row, col, :3] / 255.0)
    rgb = rgb * np.asarray(mesh.base_color[:3])
    if mesh.colors is not None:
        rgb = rgb * srgb_to_linear(mesh.colors[:, :3] / 255.0)
    return np.round(linear_to_srgb(rgb) * 255)


def test_each_part_keeps_its_material_in_one_texture(tmp_path, gltf_validator):
    info = _character(tmp_path / "character.glb")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gltf.GltfWarning)
        avatar, _ = gltf.read(tmp_path / "character.glb")
    mesh = avatar.mesh
    assert avatar.meta["import"]["materials_combined"] == 2
    assert mesh.texture is not None and mesh.base_color == (1.0, 1.0, 1.0, 1.0)
    # The textured parts show their texel times (1, 0.5, 0.25) in linear light.
    pixels = _texture_pixels()
    v, _, _, uv = info["body"]
    texel = pixels[(uv[:, 1] * 4).astype(int), (uv[:, 0] * 8).astype(int)] / 255.0
    want = np.round(linear_to_srgb(srgb_to_linear(texel) * [1.0, 0.5, 0.25]) * 255)
    shown = _shown(mesh)
    n = len(v)
    assert np.abs(shown[:n] - want).max() <= 1
    hair_uv = uv[:len(info["hair"][0])]
    hair_texel = pixels[(hair_uv[:, 1] * 4).astype(int), (hair_uv[:, 0] * 8).astype(int)] / 255.0
    hair = slice(2 * n, 2 * n + len(hair_uv))
    assert np.abs(shown[hair] - np.round(linear_to_srgb(srgb_to_linear(hair_texel) * [1, 0.5, 0.25]) * 255)).max() <= 1
    # The plain primitive and the glasses show their blue, with no texture coordinates.
    assert np.array_equal(shown[n:2 * n], np.tile([0, 0, 255], (n, 1)))
    assert np.array_equal(shown[hair.stop:], np.tile([0, 0, 255], (3, 1)))
    # Bilinear filtering at a vertex reads its own texel: texels around it are the same.
    h, w = mesh.texture.shape[:2]
    for du, dv in ((0.4, 0), (-0.4, 0), (0, 0.4), (0, -0.4)):
        col = np.clip(((mesh.uv[:n, 0] * w) + du).astype(int), 0, w - 1)
        row = np.clip(((mesh.uv[:n, 1] * h) + dv).astype(int), 0, h - 1)
        assert np.array_equal(mesh.texture[row, col], mesh.texture[(mesh.uv[:n, 1] * h).astype(int),
                                                                   (mesh.uv[:n, 0] * w).astype(int)])
    gltf_validator(gltf.write(tmp_path / "merged.glb", avatar))


def test_materials_without_textures_become_vertex_colours(tmp_path):
    d = _Doc()
    chain = _chain(d)
    skin = _skin(d, chain, _world(REST_R))
    v, f, j, w = _strip()
    red, grey = d.material((1.0, 0.0, 0.0, 1.0)), d.material((0.5, 0.5, 0.5, 1.0))
    d.doc.meshes.append(gl.Mesh(primitives=[d.primitive(v, j, w, f, red), d.primitive(v + [0, 0, 0.1], j, w, f, grey)]))
    d.doc.nodes.append(gl.Node(mesh=0, skin=skin))
    d.doc.scenes[0].nodes.append(len(d.doc.nodes) - 1)
    avatar, _ = gltf.read(d.save(tmp_path / "plain.glb"))
    n = len(v)
    assert avatar.mesh.texture is None
    assert np.array_equal(avatar.mesh.colors[:n], np.tile([255, 0, 0, 255], (n, 1)))
    assert np.array_equal(avatar.mesh.colors[n:], np.tile([188, 188, 188, 255], (n, 1)))   # linear 0.5


def test_tiling_texture_coordinates_are_wrapped_and_said(tmp_path):
    _character(tmp_path / "tiling.glb", tiling=True)
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always", gltf.GltfWarning)
        avatar, _ = gltf.read(tmp_path / "tiling.glb")
    assert any("texture coordinates outside [0, 1]" in str(w.message) for w in said)
    assert avatar.meta["import"]["texture_coordinates_wrapped"] > 0
    assert ((avatar.mesh.uv >= 0) & (avatar.mesh.uv <= 1)).all()


def test_a_static_file_of_several_textured_meshes_keeps_every_texture(tmp_path):
    # What `avatar rig` reads from an unrigged GLB: a red textured box, and a green
    # cut-out one with a base-colour factor of 0.5, as one mesh with one texture.
    import trimesh
    from trimesh.visual import TextureVisuals
    from trimesh.visual.material import PBRMaterial

    from capture.rigging.rig import load_mesh

    boxes = []
    for k, (rgb, factor) in enumerate((((255, 0, 0), (255, 255, 255, 255)), ((0, 255, 0), (128, 128, 128, 255)))):
        box = trimesh.creation.box()
        box.apply_translation([2.0 * k, 0, 0])
        image = Image.fromarray(np.full((4, 4, 3), rgb, np.uint8))
        material = PBRMaterial(baseColorTexture=image, baseColorFactor=factor)
        if k == 1:
            material.alphaMode, material.alphaCutoff = "MASK", 0.25
        box.visual = TextureVisuals(uv=np.full((len(box.vertices), 2), 0.5), material=material)
        boxes.append(box)
    trimesh.Scene(boxes).export(tmp_path / "static.glb")
    loaded = load_mesh(tmp_path / "static.glb")
    assert loaded.texture is not None and len(loaded.vertices) == 16
    h, w = loaded.texture.shape[:2]
    texel = loaded.texture[(loaded.uv[:, 1] * h).astype(int), (loaded.uv[:, 0] * w).astype(int)]
    left = loaded.vertices[:, 0] < 1
    assert np.array_equal(texel[left, :3], np.tile([255, 0, 0], (left.sum(), 1)))
    green = round(float(linear_to_srgb(128 / 255)) * 255)          # 188: the factor is linear
    assert np.array_equal(texel[~left, :3], np.tile([0, green, 0], ((~left).sum(), 1)))
    assert loaded.alpha_cutoff == 0.25 and (texel.shape[1] == 3 or (texel[:, 3] == 255).all())


def _two_colour_file(path, *, transform=None, tex_coord=0, external=None):
    """One skinned strip with a texture red on its left half and green on its right; the
    first texture-coordinate set points at red, the second at green."""
    d = _Doc()
    chain = _chain(d)
    skin = _skin(d, chain, _world(REST_R))
    pixels = np.zeros((2, 4, 3), np.uint8)
    pixels[:, :2] = (255, 0, 0)
    pixels[:, 2:] = (0, 255, 0)
    tex = d.image(pixels)
    mat = d.material((1.0, 1.0, 1.0, 1.0), tex)
    info = d.doc.materials[mat].pbrMetallicRoughness.baseColorTexture
    info.texCoord = tex_coord
    if transform is not None:
        info.extensions = {"KHR_texture_transform": transform}
        d.doc.extensionsUsed = ["KHR_texture_transform"]
    v, f, j, w = _strip()
    prim = d.primitive(v, j, w, f, mat, np.tile([0.25, 0.5], (len(v), 1)))
    prim.attributes.TEXCOORD_1 = d.accessor(np.tile([0.75, 0.5], (len(v), 1)).astype(np.float32), 5126, "VEC2")
    d.doc.meshes.append(gl.Mesh(primitives=[prim]))
    d.doc.nodes.append(gl.Node(mesh=0, skin=skin))
    d.doc.scenes[0].nodes.append(len(d.doc.nodes) - 1)
    if external is not None:
        png = io.BytesIO()
        Image.fromarray(pixels).save(png, format="PNG")
        (path.parent / external).write_bytes(png.getvalue())
        d.doc.images[0] = gl.Image(uri=external.replace(" ", "%20"))
    return d.save(path)


def _colour_of_first_vertex(path):
    avatar, _ = gltf.read(path)
    return tuple(int(x) for x in _shown(avatar.mesh)[0])


def test_texture_transform_and_the_second_coordinate_set_are_honoured(tmp_path):
    assert _colour_of_first_vertex(_two_colour_file(tmp_path / "plain.glb")) == (255, 0, 0)
    assert _colour_of_first_vertex(_two_colour_file(tmp_path / "set1.glb", tex_coord=1)) == (0, 255, 0)
    # u' = 0.5 + 0.5 u: the red quarter moves into the green half.
    moved = _two_colour_file(tmp_path / "moved.glb", transform={"offset": [0.5, 0.0], "scale": [0.5, 1.0]})
    assert _colour_of_first_vertex(moved) == (0, 255, 0)
    # Turned a quarter about the origin: (u, v) -> (v, -u) per the extension's matrix.
    turned = _two_colour_file(tmp_path / "turned.glb", transform={"rotation": np.pi / 2, "offset": [0.25, 1.0]})
    avatar, _ = gltf.read(turned)
    assert np.allclose(avatar.mesh.uv[0], [0.25 + 0.5, 1.0 - 0.25], atol=1e-6)


def test_an_external_texture_is_read_from_beside_the_file(tmp_path):
    path = _two_colour_file(tmp_path / "external.glb", external="skin tex.png")
    assert _colour_of_first_vertex(path) == (255, 0, 0)
    (tmp_path / "skin tex.png").unlink()
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always", gltf.GltfWarning)
        avatar, _ = gltf.read(path)
    assert avatar.mesh.texture is None
    assert any("external texture 'skin%20tex.png' cannot be read" in str(w.message) for w in said)


# ----------------------------------------------------------------- cut-outs (alpha MASK)


def _masked_file(path, mode="MASK", cutoff=0.3):
    d = _Doc()
    chain = _chain(d)
    skin = _skin(d, chain, _world(REST_R))
    pixels = np.full((2, 2, 4), 255, np.uint8)
    pixels[1, :, 3] = 0                                    # the lower row: see-through
    mat = d.material((1.0, 1.0, 1.0, 1.0), d.image(pixels))
    d.doc.materials[mat].alphaMode = mode
    d.doc.materials[mat].alphaCutoff = cutoff if mode == "MASK" else None
    v, f, j, w = _strip()
    d.doc.meshes.append(gl.Mesh(primitives=[d.primitive(v, j, w, f, mat, np.tile([0.25, 0.25], (len(v), 1)))]))
    d.doc.nodes.append(gl.Node(mesh=0, skin=skin))
    d.doc.scenes[0].nodes.append(len(d.doc.nodes) - 1)
    return d.save(path)


def test_cut_outs_keep_their_cutoff_through_a_round_trip(tmp_path, gltf_validator):
    avatar, _ = gltf.read(_masked_file(tmp_path / "mask.glb"))
    assert avatar.mesh.alpha_cutoff == 0.3
    out = gltf.write(tmp_path / "again.glb", avatar)
    gltf_validator(out)
    doc = gl.GLTF2().load_binary(str(out))
    assert doc.materials[0].alphaMode == "MASK" and doc.materials[0].alphaCutoff == 0.3
    assert gltf.read(out)[0].mesh.alpha_cutoff == 0.3
    # Opaque materials stay opaque, whatever alpha their texture holds.
    assert gltf.read(_masked_file(tmp_path / "opaque.glb", mode="OPAQUE"))[0].mesh.alpha_cutoff is None
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always", gltf.GltfWarning)
        blended, _ = gltf.read(_masked_file(tmp_path / "blend.glb", mode="BLEND"))
    assert blended.mesh.alpha_cutoff == 0.5
    assert blended.meta["import"]["alpha_cutoff_approximated"] == 0.5
    assert any("drawn as one cut-out at alpha 0.5" in str(w.message) for w in said)


def test_combined_opaque_parts_lose_the_alpha_glTF_ignored(tmp_path):
    # An opaque body whose texture has a see-through row (ignored: OPAQUE) and a cut-out
    # part: one mask for the mesh, so the body's texels must become opaque.
    d = _Doc()
    chain = _chain(d)
    skin = _skin(d, chain, _world(REST_R))
    pixels = np.full((2, 2, 4), 255, np.uint8)
    pixels[1, :, 3] = 0
    body = d.material((1.0, 1.0, 1.0, 1.0), d.image(pixels))
    lashes = d.material((1.0, 1.0, 1.0, 1.0), d.image(pixels))
    d.doc.materials[lashes].alphaMode, d.doc.materials[lashes].alphaCutoff = "MASK", 0.4
    v, f, j, w = _strip()
    low = np.tile([0.25, 0.75], (len(v), 1))               # the see-through row
    d.doc.meshes.append(gl.Mesh(primitives=[d.primitive(v, j, w, f, body, low),
                                            d.primitive(v + [0, 0, 0.1], j, w, f, lashes, low)]))
    d.doc.nodes.append(gl.Node(mesh=0, skin=skin))
    d.doc.scenes[0].nodes.append(len(d.doc.nodes) - 1)
    avatar, _ = gltf.read(d.save(tmp_path / "parts.glb"))
    m = avatar.mesh
    assert m.alpha_cutoff == 0.4 and m.texture.shape[2] == 4
    h, w_ = m.texture.shape[:2]
    alpha = m.texture[(m.uv[:, 1] * h).astype(int), (m.uv[:, 0] * w_).astype(int), 3]
    n = len(v)
    assert (alpha[:n] == 255).all() and (alpha[n:] == 0).all()


def test_the_renderer_leaves_holes_where_a_cut_out_is_see_through():
    from dataclasses import replace

    from gl_fixture import PLAIN, front_camera, render_frame, silhouette

    from avatars import Avatar
    from avatars.synthetic import tube_avatar
    from runtime import GLContext, Renderer, instance_matrices, pose_bones

    tube = tube_avatar(height=1.8)
    y = tube.mesh.vertices[:, 1]
    uv = np.c_[np.full(len(y), 0.5), 1.0 - y / y.max()].astype(np.float32)   # v = 0 at the top
    pixels = np.full((8, 2, 4), 255, np.uint8)
    pixels[4:, :, 3] = 0                                   # the lower half: see-through
    drawn = {}
    for cutoff in (None, 0.5):
        mesh = replace(tube.mesh, uv=uv, texture=pixels, colors=None, alpha_cutoff=cutoff)
        avatar = Avatar(mesh, tube.skeleton)
        with GLContext(160, 240) as g, Renderer(g, PLAIN) as r:
            gpu = r.add_mesh(avatar.mesh)
            bones = pose_bones(avatar.skeleton, avatar.mesh.inverse_bind,
                               np.array(avatar.skeleton.rest_rotation)[None])
            _, depth = render_frame(r, front_camera(center=(0.0, 0.9, 0.0), distance=3.0, size=(160, 240)),
                                    [dict(mesh=gpu, model=instance_matrices([[0.0, 0.0, 0.0]]), bones=bones)])
            assert g.ctx.error == "GL_NO_ERROR"
        drawn[cutoff] = silhouette(depth)
    rows = np.flatnonzero(drawn[None].any(axis=1))
    top, bottom = rows.min(), rows.max()
    middle = (top + bottom) // 2
    # Opaque: the whole tube. Cut out: its upper half only (a few rows of filtering at
    # the border between the halves).
    assert drawn[None][middle + 10:bottom].any(axis=1).all()
    assert not drawn[0.5][middle + 10:bottom].any()
    assert drawn[0.5][top:middle - 10].any(axis=1).all()


def test_double_sided_parts_are_drawn_from_behind(tmp_path, gltf_validator):
    from gl_fixture import PLAIN, front_camera, render_frame, silhouette

    from avatars import Avatar, SkinnedMesh
    from motions import Skeleton
    from runtime import GLContext, Renderer, instance_matrices, pose_bones

    # The file's flag is read and written back.
    d = _Doc()
    chain = _chain(d)
    skin = _skin(d, chain, _world(REST_R))
    mat = d.material((1.0, 1.0, 1.0, 1.0))
    d.doc.materials[mat].doubleSided = True
    v, f, j, w = _strip()
    d.doc.meshes.append(gl.Mesh(primitives=[d.primitive(v, j, w, f, mat)]))
    d.doc.nodes.append(gl.Node(mesh=0, skin=skin))
    d.doc.scenes[0].nodes.append(len(d.doc.nodes) - 1)
    avatar, _ = gltf.read(d.save(tmp_path / "card.glb"))
    assert avatar.mesh.double_sided
    out = gltf.write(tmp_path / "again.glb", avatar)
    gltf_validator(out)
    assert gl.GLTF2().load_binary(str(out)).materials[0].doubleSided is True
    # A card facing +Z, seen from -Z by a renderer that culls back faces.
    skeleton = Skeleton(["root"], [-1], np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]))
    quad = np.array([[-0.5, 0.5, 0], [0.5, 0.5, 0], [0.5, 1.5, 0], [-0.5, 1.5, 0]], np.float32)
    seen = {}
    for sides in (False, True):
        mesh = SkinnedMesh(quad, [[0, 1, 2], [0, 2, 3]], np.zeros((4, 4)), np.tile([1.0, 0, 0, 0], (4, 1)),
                           np.eye(4)[None], double_sided=sides)
        card = Avatar(mesh, skeleton)
        with GLContext(120, 120) as g, Renderer(g, PLAIN) as r:
            assert r.settings.cull_back_faces
            gpu = r.add_mesh(card.mesh)
            bones = pose_bones(skeleton, mesh.inverse_bind, np.array(skeleton.rest_rotation)[None])
            cam = front_camera(center=(0.0, 1.0, 0.0), distance=-3.0, size=(120, 120))
            _, depth = render_frame(r, cam, [dict(mesh=gpu, model=instance_matrices([[0.0, 0.0, 0.0]]),
                                                  bones=bones)])
            assert g.ctx.error == "GL_NO_ERROR"
        seen[sides] = silhouette(depth).mean()
    assert seen[False] == 0 and seen[True] > 0.1


def test_morph_targets_default_weights_shape_the_rest_pose(tmp_path):
    d = _Doc()
    chain = _chain(d)
    skin = _skin(d, chain, _world(REST_R))
    v, f, j, w = _strip()
    prim = d.primitive(v, j, w, f)
    lift = np.tile([0.0, 0.0, 0.1], (len(v), 1)).astype(np.float32)
    prim.targets = [{"POSITION": d.accessor(lift, 5126, "VEC3")}, {"POSITION": d.accessor(2 * lift, 5126, "VEC3")}]
    d.doc.meshes.append(gl.Mesh(name="face", primitives=[prim], weights=[0.5, 0.0]))
    d.doc.nodes.append(gl.Node(mesh=0, skin=skin))
    d.doc.scenes[0].nodes.append(len(d.doc.nodes) - 1)
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always", gltf.GltfWarning)
        avatar, _ = gltf.read(d.save(tmp_path / "morph.glb"))
    assert np.allclose(avatar.mesh.vertices, v + [0.0, 0.0, 0.05], atol=1e-6)
    assert any("mesh 'face' has 2 morph targets" in str(m.message) for m in said)


def test_a_quantized_file_reads_as_its_float_original(tmp_path):
    # KHR_mesh_quantization as gltfpack writes it: int16 positions whose scale is folded
    # into the inverse bind matrices, normalised uint16 texture coordinates scaled back by
    # KHR_texture_transform, normalised uint8 weights.
    info = _character(tmp_path / "float.glb")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gltf.GltfWarning)
        reference, clips = gltf.read(tmp_path / "float.glb")
    d = _Doc()
    chain = _chain(d)
    step = 1e-4                                             # metres per position unit
    v, f, j, w = _strip()
    q = np.round(v / step).astype(np.int16)
    ibm = (np.linalg.inv(info["rest_world"]) @ np.diag([step, step, step, 1.0])).transpose(0, 2, 1)
    d.doc.skins.append(gl.Skin(joints=chain, inverseBindMatrices=d.accessor(ibm.reshape(-1, 16).astype(np.float32),
                                                                             5126, "MAT4")))
    uv = info["body"][3]
    quv = np.round(uv / 2.0 * 65535).astype(np.uint16)      # stored as uv / 2, scaled back by 2
    tex = d.image(_texture_pixels())
    mat = d.material((1.0, 0.5, 0.25, 1.0), tex)
    d.doc.materials[mat].pbrMetallicRoughness.baseColorTexture.extensions = {
        "KHR_texture_transform": {"scale": [2.0, 2.0]}}
    qw = np.round(w * 255).astype(np.uint8)
    attrs = gl.Attributes(POSITION=d.accessor(q, 5122, "VEC3"), JOINTS_0=d.accessor(j.astype(np.uint8), 5121, "VEC4"),
                          WEIGHTS_0=d.accessor(qw, 5121, "VEC4"), TEXCOORD_0=d.accessor(quv, 5123, "VEC2"))
    d.doc.accessors[attrs.WEIGHTS_0].normalized = True
    d.doc.accessors[attrs.TEXCOORD_0].normalized = True
    d.doc.meshes.append(gl.Mesh(primitives=[gl.Primitive(attributes=attrs, material=mat, indices=d.accessor(
        f.astype(np.uint32).ravel(), 5125, "SCALAR"))]))
    d.doc.nodes.append(gl.Node(mesh=0, skin=0))
    d.doc.scenes[0].nodes.append(len(d.doc.nodes) - 1)
    d.doc.extensionsUsed = d.doc.extensionsRequired = ["KHR_mesh_quantization", "KHR_texture_transform"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gltf.GltfWarning)
        avatar, _ = gltf.read(d.save(tmp_path / "quantized.glb"))
    n = len(v)
    assert np.abs(avatar.mesh.vertices - reference.mesh.vertices[:n]).max() <= step
    assert np.abs(avatar.mesh.uv - uv).max() < 1e-4
    for t in (0.0, 1.0):
        assert np.abs(_skinned(avatar, clips[0], t) - _expected_skinned(info, t)[:n]).max() < 2e-3


def test_a_file_needing_an_unsupported_extension_is_refused_by_name(tmp_path):
    d = _Doc()
    chain = _chain(d)
    skin = _skin(d, chain, _world(REST_R))
    v, f, j, w = _strip()
    d.doc.meshes.append(gl.Mesh(primitives=[d.primitive(v, j, w, f)]))
    d.doc.nodes.append(gl.Node(mesh=0, skin=skin))
    d.doc.scenes[0].nodes.append(len(d.doc.nodes) - 1)
    d.doc.extensionsUsed = d.doc.extensionsRequired = ["KHR_texture_basisu"]     # KTX2 textures
    path = d.save(tmp_path / "ktx2.glb")
    with pytest.raises(gltf.GltfError, match=r"ktx2.glb: requires unsupported extensions \['KHR_texture_basisu'\]"):
        gltf.read(path)


def test_nodes_in_another_pose_than_the_bind_pose_skin_exactly(tmp_path):
    # The skin was bound in REST_R's pose; the nodes stand elsewhere (the mid joint
    # turned 40 degrees about x, the tip 25 degrees about z: what three.js's exporter
    # writes mid-animation). Only the mid joint is animated, so the tip holds its
    # node rotation throughout.
    posed_r = Rotation.from_quat(np.stack([
        REST_R[0].as_quat(), (REST_R[1] * Rotation.from_euler("x", 40, degrees=True)).as_quat(),
        (REST_R[2] * Rotation.from_euler("z", 25, degrees=True)).as_quat()]))
    d = _Doc()
    chain = _chain(d, posed_r)
    bind_world = _world(REST_R)
    skin = _skin(d, chain, bind_world)
    v, f, j, w = _strip()
    mat = d.material((1.0, 1.0, 1.0, 1.0))
    d.doc.meshes.append(gl.Mesh(primitives=[d.primitive(v, j, w, f, mat)]))
    d.doc.nodes.append(gl.Node(mesh=0, skin=skin))
    d.doc.scenes[0].nodes.append(len(d.doc.nodes) - 1)
    gv = np.array([[-0.05, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 0.05, 0.0]])
    d.doc.meshes.append(gl.Mesh(primitives=[gl.Primitive(attributes=gl.Attributes(
        POSITION=d.accessor(gv.astype(np.float32), 5126, "VEC3")),
        indices=d.accessor(np.array([0, 1, 2], np.uint32), 5125, "SCALAR"), material=mat)]))
    d.doc.nodes.append(gl.Node(mesh=1, translation=[0.0, 0.1, 0.1]))
    d.doc.nodes[chain[2]].children.append(len(d.doc.nodes) - 1)
    times = d.accessor(np.array([0.0, 1.0], np.float32), 5126, "SCALAR")
    keys = (REST_R[1] * Rotation.from_euler("x", [[0.0], [60.0]], degrees=True)).as_quat().astype(np.float32)
    d.doc.animations.append(gl.Animation(name="bend", samplers=[gl.AnimationSampler(
        input=times, output=d.accessor(keys, 5126, "VEC4"))], channels=[gl.AnimationChannel(
            sampler=0, target=gl.AnimationChannelTarget(node=chain[1], path="rotation"))]))
    avatar, clips = gltf.read(d.save(tmp_path / "posed.glb"))
    assert avatar.meta["import"]["rest_pose_from_bind_pose"] is True
    assert np.abs(avatar.mesh.vertices[:len(v)] - v).max() < 1e-6          # the stored mesh, unmoved
    for t in (0.0, 0.5, 1.0):
        q = Rotation.from_quat(keys)
        mid = q[0] * Rotation.from_rotvec(t * (q[0].inv() * q[1]).as_rotvec())
        world = _world(Rotation.from_quat(np.stack([posed_r[0].as_quat(), mid.as_quat(), posed_r[2].as_quat()])))
        m = np.einsum("vk,vkij->vij", w, (world @ np.linalg.inv(bind_world))[j])
        want = np.einsum("vij,vj->vi", m[:, :3, :3], v) + m[:, :3, 3]
        local = np.eye(4)
        local[:3, 3] = (0.0, 0.1, 0.1)
        g = world[2] @ local
        want = np.concatenate([want, gv @ g[:3, :3].T + g[:3, 3]])
        err = np.abs(_skinned(avatar, clips[0], t) - want).max()
        assert err < 1e-5, (t, err)


def test_a_webp_only_texture_is_read(tmp_path):
    # EXT_texture_webp with no PNG fallback (the extension required): the texture's
    # image comes from the extension's source.
    d = _Doc()
    chain = _chain(d)
    skin = _skin(d, chain, _world(REST_R))
    pixels = _texture_pixels()
    webp = io.BytesIO()
    Image.fromarray(pixels).save(webp, format="WEBP", lossless=True)
    data = webp.getvalue()
    d.doc.bufferViews.append(gl.BufferView(buffer=0, byteOffset=len(d.blob), byteLength=len(data)))
    d.blob += data
    d.doc.images.append(gl.Image(bufferView=len(d.doc.bufferViews) - 1, mimeType="image/webp"))
    d.doc.textures.append(gl.Texture(extensions={"EXT_texture_webp": {"source": 0}}))
    mat = d.material((1.0, 1.0, 1.0, 1.0), 0)
    v, f, j, w = _strip()
    d.doc.meshes.append(gl.Mesh(primitives=[d.primitive(v, j, w, f, mat, np.full((len(v), 2), 0.5))]))
    d.doc.nodes.append(gl.Node(mesh=0, skin=skin))
    d.doc.scenes[0].nodes.append(len(d.doc.nodes) - 1)
    d.doc.extensionsUsed = d.doc.extensionsRequired = ["EXT_texture_webp"]
    avatar, _ = gltf.read(d.save(tmp_path / "webp.glb"))
    assert np.array_equal(avatar.mesh.texture, pixels)


def test_a_static_file_is_read_with_its_node_transforms(tmp_path):
    """read_static (what `avatar rig` reads from a file without a rig): each mesh node of
    the scene placed by its transform, a mirrored node's triangles turned back so that
    they still face out, a node outside the scene left out."""
    d = _Doc()
    v, f, _, _ = _strip()
    attrs = gl.Attributes(POSITION=d.accessor(np.asarray(v, np.float32), 5126, "VEC3"))
    d.doc.meshes.append(gl.Mesh(primitives=[gl.Primitive(attributes=attrs, indices=d.accessor(
        np.asarray(f, np.uint32).ravel(), 5125, "SCALAR"))]))
    d.doc.nodes += [gl.Node(mesh=0, translation=[1.0, 0.0, 0.0]), gl.Node(mesh=0, scale=[-1.0, 2.0, 1.0]),
                    gl.Node(mesh=0, translation=[9.0, 9.0, 9.0])]
    d.doc.scenes[0].nodes = [0, 1]
    parts = gltf.read_static(d.save(tmp_path / "static.glb"))
    assert len(parts) == 2
    assert np.allclose(parts[0]["vertices"], v + [1.0, 0.0, 0.0])
    assert np.allclose(parts[1]["vertices"], v * [-1.0, 2.0, 1.0])

    def facing(part):
        t = part["vertices"][part["faces"]]
        return np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])[:, 2]

    assert np.all(facing(parts[0]) > 0) and np.all(facing(parts[1]) > 0)     # both still face +Z
    with pytest.raises(gltf.GltfError, match="static.glb: the scene holds no mesh"):
        d.doc.scenes[0].nodes = []
        gltf.read_static(d.save(tmp_path / "static.glb"))
