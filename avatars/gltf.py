"""glTF 2.0 interchange for avatars and clips (pygltflib).

``write(path, avatar, clips)`` writes one skinned mesh, its skin (inverse bind
matrices, ``JOINTS_0`` unsigned short, ``WEIGHTS_0`` float summing to 1), the skeleton
as a node hierarchy with rest TRS, vertex colours and/or an embedded PNG base-colour
texture, and one animation per clip (LINEAR rotation channels for every joint, a
translation channel for the root). GLB when the suffix is ``.glb``, ``.gltf`` + ``.bin``
otherwise. Avatar metadata and clip settings go into ``extras``.

``read(path)`` reads our own files exactly and third-party rigged characters: unnamed
joints get stable names from their node index, transforms of the nodes above the
skeleton are applied, node scales are baked into the rest pose, and the mesh is
re-bound so that its stored vertices are what the rest pose shows. When the nodes
stand in the pose the skins were bound in, up to one rigid motion (the Khronos
samples: a Z-up to Y-up turn), the mesh is moved by that motion; when they stand in
another pose (three.js's exporter writes the pose on screen), the rest pose becomes
the bind pose with the nodes' bone offsets, the mesh is kept as stored, and joints
that no channel turns hold their node rotations in the clips: either way every pose
skins exactly as the file does. Only a bind pose that is no rigid pose of the
skeleton (scaled, other bone offsets) is re-bound by linear blending, which is exact
in the rest pose only. Weights that do not sum to 1 are
renormalised, as Blender does. A character made of several skinned meshes (body,
clothes, hair, eyes) is read as one: every skinned mesh node whose skin's joints hang
from the same top node as the first one's, on the union of their joints, each mesh
re-bound by its own skin (others, a second character, are left out with a warning).
Meshes without a skin under a joint node (glasses, a prop in the hand) are weighted 1
to that joint. Primitives with different materials get one texture
(:mod:`avatars.materials`). What was changed on import is recorded in
``avatar.meta["import"]``.

Colour convention: ``SkinnedMesh.colors`` are sRGB bytes (what a camera records);
glTF's ``COLOR_0`` is linear, so it is written as float linear RGBA and converted back.
"""

from __future__ import annotations

import base64
import json
import struct
import warnings
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from urllib.parse import unquote

import numpy as np
import pygltflib as gl

from motions import Clip, Skeleton, quat
from motions.atomic import write_bytes
from motions.skeleton import sanitize_name

from .avatar import Avatar
from .materials import Look, combine_looks
from .mesh import (
    INFLUENCES,
    WEIGHT_SUM_TOLERANCE,
    MaterialMaps,
    MeshError,
    SkinnedMesh,
    normalize_weights,
    vertex_normals,
    vertex_tangents,
)
from .srgb import linear_to_srgb, srgb_to_linear

GENERATOR = "rapid-avatar"
EXTRAS_KEY = "rapid_avatar"
FORMAT = 1

_FLOAT, _UBYTE, _USHORT, _UINT = 5126, 5121, 5123, 5125
_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16,
              5125: np.uint32, 5126: np.float32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
#: Extensions a file may require: quantized attributes (gltfpack's default output: integer
#: positions dequantized through the inverse bind matrices or node transforms, normalised
#: texture coordinates, normals and weights, all read through the accessors) and texture
#: transforms (which gltfpack uses to dequantize texture coordinates), WebP images, and
#: Draco- or meshopt-compressed geometry.
_SUPPORTED_EXTENSIONS: frozenset[str] = frozenset({"KHR_mesh_quantization", "KHR_texture_transform",
                                                   "EXT_texture_webp", "KHR_draco_mesh_compression",
                                                   "EXT_meshopt_compression"})
#: Draco (KHR_draco_mesh_compression): each primitive's compressed triangles and
#: attributes decoded with Google's decoder (DracoPy), then read through the primitive's
#: accessors (their types, normalisation and counts) like any other.
_DRACO = "KHR_draco_mesh_compression"
#: meshopt (EXT_meshopt_compression, gltfpack's -c): buffer views compressed by zeux's
#: codecs, decoded (meshoptimizer) into the bytes the accessors then read.
_MESHOPT = "EXT_meshopt_compression"
_MESHOPT_FILTERS = {"OCTAHEDRAL": "decode_filter_oct", "QUATERNION": "decode_filter_quat",
                    "EXPONENTIAL": "decode_filter_exp"}


class GltfError(ValueError):
    """A glTF file is corrupt, truncated, or uses something we cannot represent."""


class GltfWarning(UserWarning):
    """Something in a glTF file was changed or dropped on import."""


# --------------------------------------------------------------------------- writing


class _Buffer:
    """Builds the one binary buffer of a file: 4-byte aligned views and accessors."""

    def __init__(self, doc: gl.GLTF2):
        self.doc = doc
        self.chunks: list[bytes] = []
        self.size = 0

    def view(self, data: bytes, target: int | None = None) -> int:
        pad = (-self.size) % 4
        if pad:
            self.chunks.append(b"\0" * pad)
            self.size += pad
        self.doc.bufferViews.append(gl.BufferView(buffer=0, byteOffset=self.size,
                                                  byteLength=len(data), target=target))
        self.chunks.append(data)
        self.size += len(data)
        return len(self.doc.bufferViews) - 1

    def accessor(self, array: np.ndarray, component: int, kind: str, *,
                 target: int | None = None, normalized: bool = False,
                 minmax: bool = False) -> int:
        array = np.ascontiguousarray(array, dtype=_COMPONENT[component])
        count = len(array)
        view = self.view(array.tobytes(), target)
        flat = array.reshape(count, -1)
        acc = gl.Accessor(bufferView=view, componentType=component, count=count, type=kind,
                          normalized=True if normalized else None)
        if minmax:
            acc.min = flat.min(axis=0).tolist()
            acc.max = flat.max(axis=0).tolist()
        self.doc.accessors.append(acc)
        return len(self.doc.accessors) - 1

    def blob(self) -> bytes:
        data = b"".join(self.chunks)
        return data + b"\0" * ((-len(data)) % 4)


def _png_bytes(image: np.ndarray) -> bytes:
    from PIL import Image

    out = BytesIO()
    Image.fromarray(image).save(out, format="PNG")
    return out.getvalue()


def _build(avatar: Avatar, clips, extensions: dict | None = None, images=()) -> tuple[gl.GLTF2, bytes]:
    mesh, skel = avatar.mesh, avatar.skeleton
    j = skel.joint_count
    doc = gl.GLTF2(asset=gl.Asset(version="2.0", generator=f"{GENERATOR} {_version()}"))
    buf = _Buffer(doc)

    for i in range(j):
        doc.nodes.append(gl.Node(name=skel.names[i],
                                 translation=skel.rest_translation[i].tolist(),
                                 rotation=skel.rest_rotation[i].tolist(),
                                 children=list(skel.children[i]) or None))
    mesh_node = j
    doc.nodes.append(gl.Node(name="avatar", mesh=0, skin=0))
    doc.scenes.append(gl.Scene(nodes=list(skel.roots) + [mesh_node]))
    doc.scene = 0

    ibm = buf.accessor(np.transpose(mesh.inverse_bind, (0, 2, 1)), _FLOAT, "MAT4")
    doc.skins.append(gl.Skin(joints=list(range(j)), inverseBindMatrices=ibm,
                             skeleton=skel.roots[0] if len(skel.roots) == 1 else None))

    attrs = gl.Attributes(
        POSITION=buf.accessor(mesh.vertices, _FLOAT, "VEC3", target=_ARRAY_BUFFER, minmax=True),
        NORMAL=buf.accessor(mesh.vertex_normals, _FLOAT, "VEC3", target=_ARRAY_BUFFER),
        JOINTS_0=buf.accessor(mesh.joints, _USHORT, "VEC4", target=_ARRAY_BUFFER),
        WEIGHTS_0=buf.accessor(mesh.weights, _FLOAT, "VEC4", target=_ARRAY_BUFFER),
    )
    if mesh.colors is not None:
        rgba = mesh.colors.astype(np.float64) / 255.0
        rgba[:, :3] = srgb_to_linear(rgba[:, :3])
        attrs.COLOR_0 = buf.accessor(rgba, _FLOAT, "VEC4", target=_ARRAY_BUFFER)
    maps = mesh.maps
    pbr = gl.PbrMetallicRoughness(baseColorFactor=list(mesh.base_color), metallicFactor=maps.metallic,
                                  roughnessFactor=maps.roughness)
    if mesh.uv is not None:
        attrs.TEXCOORD_0 = buf.accessor(mesh.uv, _FLOAT, "VEC2", target=_ARRAY_BUFFER)
    if maps.normal is not None:           # a normal map needs its tangent frame
        attrs.TANGENT = buf.accessor(vertex_tangents(mesh.vertices, mesh.vertex_normals, mesh.uv, mesh.faces),
                                     _FLOAT, "VEC4", target=_ARRAY_BUFFER)
    written: dict[int, int] = {}

    def texture(image: np.ndarray) -> int:
        """The texture of ``image``: one image and texture per array (an occlusion map
        packed with metalness and roughness is written once)."""
        if id(image) not in written:
            doc.images.append(gl.Image(bufferView=buf.view(_png_bytes(image)), mimeType="image/png"))
            if not doc.samplers:
                doc.samplers.append(gl.Sampler(magFilter=9729, minFilter=9987, wrapS=10497, wrapT=10497))
            doc.textures.append(gl.Texture(sampler=0, source=len(doc.images) - 1))
            written[id(image)] = len(doc.textures) - 1
        return written[id(image)]

    if mesh.texture is not None:
        pbr.baseColorTexture = gl.TextureInfo(index=texture(mesh.texture))
    material = gl.Material(name="skin", pbrMetallicRoughness=pbr, doubleSided=bool(mesh.double_sided))
    if maps.normal is not None:
        material.normalTexture = gl.NormalMaterialTexture(index=texture(maps.normal), scale=maps.normal_scale)
    if maps.metallic_roughness is not None:
        pbr.metallicRoughnessTexture = gl.TextureInfo(index=texture(maps.metallic_roughness))
    if maps.occlusion is not None:
        material.occlusionTexture = gl.OcclusionTextureInfo(index=texture(maps.occlusion),
                                                            strength=maps.occlusion_strength)
    if maps.emissive is not None:
        material.emissiveTexture = gl.TextureInfo(index=texture(maps.emissive))
    if any(maps.emissive_factor):
        material.emissiveFactor = list(maps.emissive_factor)
    if mesh.alpha_cutoff is not None:
        material.alphaMode, material.alphaCutoff = "MASK", mesh.alpha_cutoff
    doc.materials.append(material)
    for image in images:                  # extra images (a thumbnail), each with a texture
        texture(_image_array(image))
    indices = buf.accessor(mesh.faces.reshape(-1), _UINT, "SCALAR", target=_ELEMENT_ARRAY_BUFFER)
    doc.meshes.append(gl.Mesh(name="avatar", primitives=[
        gl.Primitive(attributes=attrs, indices=indices, material=0, mode=4)]))

    for k, clip in enumerate(clips):
        _add_animation(doc, buf, skel, clip, k)

    doc.extras = {EXTRAS_KEY: {"format": FORMAT, "meta": dict(avatar.meta)}}
    if extensions:
        doc.extensionsUsed = sorted(extensions)
        doc.extensions = dict(extensions)
    blob = buf.blob()
    doc.buffers.append(gl.Buffer(byteLength=len(blob)))
    return doc, blob


def _add_animation(doc: gl.GLTF2, buf: _Buffer, skel: Skeleton, clip: Clip, k: int) -> None:
    if not isinstance(clip, Clip):
        raise TypeError(f"clips[{k}]: expected a motions.Clip, got {type(clip).__name__}")
    if clip.skeleton.topology_difference(skel) is not None:
        raise GltfError(f"clip {clip.name!r} animates another skeleton: "
                        f"{clip.skeleton.topology_difference(skel)}")
    times = buf.accessor(clip.times, _FLOAT, "SCALAR", minmax=True)
    samplers, channels = [], []
    for i in range(skel.joint_count):
        out = buf.accessor(clip.rotations[:, i], _FLOAT, "VEC4")
        samplers.append(gl.AnimationSampler(input=times, output=out, interpolation="LINEAR"))
        channels.append(gl.AnimationChannel(sampler=len(samplers) - 1,
                                            target=gl.AnimationChannelTarget(node=i, path="rotation")))
    out = buf.accessor(clip.root_translation, _FLOAT, "VEC3")
    samplers.append(gl.AnimationSampler(input=times, output=out, interpolation="LINEAR"))
    channels.append(gl.AnimationChannel(sampler=len(samplers) - 1,
                                        target=gl.AnimationChannelTarget(node=0, path="translation")))
    extras = {EXTRAS_KEY: {"fps": clip.fps}}
    if clip.contacts is not None:
        extras[EXTRAS_KEY]["contacts"] = clip.contacts.astype(int).tolist()
    doc.animations.append(gl.Animation(name=clip.name, samplers=samplers, channels=channels,
                                       extras=extras))


def material_image_count(mesh: SkinnedMesh) -> int:
    """How many images (and textures) :func:`to_glb_bytes` writes for ``mesh``'s
    material: extra ``images`` (a VRM thumbnail) follow them."""
    arrays = [mesh.texture, *mesh.maps.images.values()]
    return len({id(a) for a in arrays if a is not None})


def _image_array(image) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] not in (3, 4) or min(a.shape[:2]) < 1:
        raise GltfError(f"images: expected (H, W, 3 or 4) uint8 arrays, got {a.dtype} {a.shape}")
    return a


#: What :func:`write` can compress the geometry with: None, or "meshopt"
#: (EXT_meshopt_compression, lossless: :func:`_compress_meshopt`).
COMPRESSIONS = (None, "meshopt")


def _compress_meshopt(doc: gl.GLTF2, blob: bytes) -> bytes:
    """Compress the triangles and every accessor's data (vertex attributes, inverse bind
    matrices, animation) with zeux's codecs (EXT_meshopt_compression, vertex codec
    version 0 and index codec version 1, no filters, the vertex order kept): lossless,
    every accessor reads back bit for bit, a triangle perhaps from another corner. The
    compressed views move to a fallback buffer of no bytes (buffer 1), as the extension
    has it; images stay as they are. Returns the new buffer 0; ``doc`` is changed in
    place."""
    try:
        import meshoptimizer
    except ImportError:
        raise GltfError("writing meshopt-compressed files needs meshoptimizer "
                        "(pip install 'rapid-avatar[meshopt]')") from None
    meshoptimizer.encode_vertex_version(0)     # EXT_meshopt_compression reads version 0
    meshoptimizer.encode_index_version(1)
    triangles = {doc.accessors[prim.indices].bufferView: doc.accessors[prim.indices]
                 for gmesh in doc.meshes for prim in gmesh.primitives if prim.indices is not None}
    # Every other accessor's view (vertex attributes, inverse bind matrices, animation
    # times and values) as a stream of elements: strides here are 4..64 bytes.
    attributes = {acc.bufferView: acc for acc in doc.accessors
                  if acc.bufferView is not None and acc.bufferView not in triangles}
    out, fallback = bytearray(), 0
    for index, view in enumerate(doc.bufferViews):
        data = blob[view.byteOffset or 0: (view.byteOffset or 0) + view.byteLength]
        out += b"\0" * ((-len(out)) % 4)
        acc = attributes.get(index) or triangles.get(index)
        if acc is None or acc.count == 0:
            view.byteOffset = len(out)
            out += data
            continue
        stride = view.byteLength // acc.count
        if index in attributes and (stride % 4 or stride > 256 or stride * acc.count != view.byteLength):
            view.byteOffset = len(out)       # not a stream the vertex codec takes: as it is
            out += data
            continue
        if index in attributes:
            rows = np.frombuffer(data, np.uint8).reshape(acc.count, stride)
            encoded = meshoptimizer.encode_vertex_buffer(rows, acc.count, stride)
            ext = {"mode": "ATTRIBUTES", "byteStride": stride, "count": acc.count}
            view.byteStride = stride
        else:
            indices = np.frombuffer(data, np.dtype(_COMPONENT[acc.componentType]).newbyteorder("<"))
            encoded = meshoptimizer.encode_index_buffer(indices.astype(np.uint32), len(indices),
                                                        int(indices.max()) + 1)
            ext = {"mode": "TRIANGLES", "byteStride": indices.itemsize, "count": len(indices)}
        view.extensions = {**(view.extensions or {}), _MESHOPT: {"buffer": 0, "byteOffset": len(out),
                                                                  "byteLength": len(encoded), **ext}}
        out += encoded
        view.buffer, view.byteOffset = 1, fallback
        fallback += view.byteLength + (-view.byteLength) % 4
    doc.buffers.append(gl.Buffer(byteLength=fallback, extensions={_MESHOPT: {"fallback": True}}))
    doc.extensionsUsed = sorted({*(doc.extensionsUsed or []), _MESHOPT})
    doc.extensionsRequired = sorted({*(doc.extensionsRequired or []), _MESHOPT})
    out += b"\0" * ((-len(out)) % 4)
    doc.buffers[0].byteLength = len(out)
    return bytes(out)


def _document(avatar: Avatar, clips, extensions, images, compress) -> tuple[gl.GLTF2, bytes]:
    if compress not in COMPRESSIONS:
        raise GltfError(f"compress: expected one of {COMPRESSIONS}, got {compress!r}")
    doc, blob = _build(avatar, tuple(clips), extensions, tuple(images))
    if compress == "meshopt":
        blob = _compress_meshopt(doc, blob)
    return doc, blob


def to_glb_bytes(avatar: Avatar, clips=(), *, extensions: dict | None = None, images=(),
                 compress: str | None = None) -> bytes:
    """The GLB file that :func:`write` would write, as bytes. ``extensions``: glTF
    extension objects by name for the document's top level (e.g. ``VRMC_vrm``), listed
    in ``extensionsUsed``; node i is joint i of ``avatar.skeleton``. ``images``: more
    (H, W, 3 or 4) uint8 sRGB images to store (a thumbnail), each with a texture; they
    follow the material's, so image and texture k of them have index k plus
    :func:`material_image_count`. ``compress``: see :func:`write`."""
    doc, blob = _document(avatar, clips, extensions, images, compress)
    if compress is not None:
        return _glb(doc, blob)
    doc.set_binary_blob(blob)
    return b"".join(doc.save_to_bytes())


def _glb(doc: gl.GLTF2, blob: bytes) -> bytes:
    """GLB bytes of ``doc`` with ``blob`` as buffer 0's BIN chunk, the other buffers as
    they are (pygltflib's writer packs every buffer into one, which would give meshopt's
    fallback buffer bytes of its own)."""
    text = doc.gltf_to_json().encode("utf-8")
    text += b" " * ((-len(text)) % 4)
    blob += b"\0" * ((-len(blob)) % 4)
    size = 12 + 8 + len(text) + 8 + len(blob)
    return b"".join([struct.pack("<4sII", b"glTF", 2, size), struct.pack("<II", len(text), 0x4E4F534A), text,
                     struct.pack("<II", len(blob), 0x004E4942), blob])


def write(path, avatar: Avatar, clips=(), *, binary: bool | None = None, compress: str | None = None) -> Path:
    """Write ``avatar`` (and ``clips``, each animating ``avatar.skeleton``) to ``path``.

    binary: GLB (one file) or ``.gltf`` + ``.bin``; by default from the suffix
        (``.glb`` -> binary). The file appears in one rename: never half-written.
    compress: None, or "meshopt": the geometry compressed losslessly with meshopt
        (EXT_meshopt_compression, which three.js, Babylon.js, Godot, Unity's glTFast
        and gltfpack read; a scanned person's 19.6 MB GLB becomes about 7 MB). A reader
        without meshopt support cannot open such a file, and VRM applications do not
        read it, so VRM files are never compressed.
    Returns the path written.
    """
    if not isinstance(avatar, Avatar):
        raise TypeError(f"avatar: expected an avatars.Avatar, got {type(avatar).__name__}")
    path = Path(path)
    if binary is None:
        binary = path.suffix.lower() != ".gltf"
    if binary:
        write_bytes(path, to_glb_bytes(avatar, clips, compress=compress))
        return path
    doc, blob = _document(avatar, clips, None, (), compress)
    bin_path = path.with_suffix(".bin")
    doc.buffers[0].uri = bin_path.name
    write_bytes(bin_path, blob)
    write_bytes(path, doc.gltf_to_json().encode("utf-8"))
    return path


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("rapid-avatar")
    except PackageNotFoundError:
        return "dev"


# --------------------------------------------------------------------------- reading


@dataclass
class _Doc:
    """A parsed glTF document with its binary buffers resolved."""

    doc: gl.GLTF2
    buffers: list[bytes]
    name: str
    base: Path | None = None
    images: dict = field(default_factory=dict)     # decoded images by index (_texture_image)
    decoded: dict = field(default_factory=dict)    # accessor index -> Draco-decoded values
    views: dict = field(default_factory=dict)      # bufferView index -> meshopt-decoded bytes

    def fail(self, what: str) -> GltfError:
        return GltfError(f"{self.name}: {what}")

    def view_bytes(self, index: int) -> tuple[bytes, int, int | None]:
        """The bytes bufferView ``index`` lies in, where it starts in them, and its stride
        (a meshopt-compressed view: its decoded bytes, from 0)."""
        try:
            v = self.doc.bufferViews[index]
            data = self.buffers[v.buffer]
        except (IndexError, TypeError):
            raise self.fail(f"bufferView {index} or its buffer does not exist") from None
        if _MESHOPT in (v.extensions or {}):
            if index not in self.views:
                self.views[index] = _decode_meshopt(self, index, v)
            return self.views[index], 0, v.byteStride
        start = v.byteOffset or 0
        if start + v.byteLength > len(data):
            raise self.fail(f"bufferView {index} spans bytes {start}..{start + v.byteLength} "
                            f"but buffer {v.buffer} has only {len(data)} bytes (truncated?)")
        return data, start, v.byteStride

    def accessor(self, index: int) -> np.ndarray:
        """Accessor ``index`` as an (count, ncomp) array (float64 when normalised)."""
        try:
            acc = self.doc.accessors[index]
        except (IndexError, TypeError):
            raise self.fail(f"accessor {index} does not exist") from None
        if acc.componentType not in _COMPONENT or acc.type not in _NCOMP:
            raise self.fail(f"accessor {index} has unknown componentType/type "
                            f"{acc.componentType}/{acc.type}")
        dtype = np.dtype(_COMPONENT[acc.componentType]).newbyteorder("<")
        ncomp, count = _NCOMP[acc.type], acc.count
        if index in self.decoded:
            out = self.decoded[index]
        elif acc.bufferView is None:
            out = np.zeros((count, ncomp), dtype)
        else:
            data, start, stride = self.view_bytes(acc.bufferView)
            view_end = start + self.doc.bufferViews[acc.bufferView].byteLength
            start += acc.byteOffset or 0
            elem = dtype.itemsize * ncomp
            stride = stride or elem
            need = start + stride * (count - 1) + elem if count else start
            if need > view_end:
                raise self.fail(f"accessor {index} needs bytes up to {need} but its bufferView "
                                f"ends at {view_end}")
            if stride == elem:
                out = np.frombuffer(data, dtype, count * ncomp, start).reshape(count, ncomp)
            else:
                raw = np.frombuffer(data, np.uint8, stride * (count - 1) + elem, start)
                rows = np.lib.stride_tricks.as_strided(raw, (count, elem), (stride, 1))
                out = np.ascontiguousarray(rows).view(dtype).reshape(count, ncomp)
        if acc.sparse is not None:
            out = out.copy()
            sp = acc.sparse
            idx_acc = gl.Accessor(bufferView=sp.indices.bufferView,
                                  byteOffset=sp.indices.byteOffset,
                                  componentType=sp.indices.componentType, count=sp.count,
                                  type="SCALAR")
            val_acc = gl.Accessor(bufferView=sp.values.bufferView, byteOffset=sp.values.byteOffset,
                                  componentType=acc.componentType, count=sp.count, type=acc.type)
            self.doc.accessors.extend([idx_acc, val_acc])
            ii = self.accessor(len(self.doc.accessors) - 2)[:, 0].astype(np.int64)
            vals = self.accessor(len(self.doc.accessors) - 1)
            del self.doc.accessors[-2:]
            if ii.size and (ii.min() < 0 or ii.max() >= count):
                raise self.fail(f"accessor {index}: sparse index outside 0..{count - 1}")
            out[ii] = vals
        if acc.normalized:
            info = np.iinfo(dtype)
            out = np.maximum(out.astype(np.float64) / info.max, -1.0)
        if np.issubdtype(out.dtype, np.floating) and not np.all(np.isfinite(out)):
            raise self.fail(f"accessor {index} contains NaN or infinity")
        return out


def _parse(data: bytes, name: str, base: Path | None) -> _Doc:
    """Parse GLB or glTF JSON bytes; resolve buffers (GLB chunk, data URI, file)."""
    bin_chunk = None
    if data[:4] == b"glTF":
        if len(data) < 20:
            raise GltfError(f"{name}: truncated GLB header ({len(data)} bytes)")
        magic, version, length = struct.unpack_from("<4sII", data, 0)
        if version != 2:
            raise GltfError(f"{name}: GLB version {version}, expected 2")
        if length != len(data):
            raise GltfError(f"{name}: GLB header says {length} bytes but the file has "
                            f"{len(data)} (truncated or padded)")
        offset, chunks = 12, []
        while offset < length:
            if offset + 8 > length:
                raise GltfError(f"{name}: truncated GLB chunk header at byte {offset}")
            clen, ctype = struct.unpack_from("<II", data, offset)
            if offset + 8 + clen > length:
                raise GltfError(f"{name}: GLB chunk at byte {offset} claims {clen} bytes, "
                                f"only {length - offset - 8} remain (truncated)")
            chunks.append((ctype, data[offset + 8: offset + 8 + clen]))
            offset += 8 + clen
        if not chunks or chunks[0][0] != 0x4E4F534A:
            raise GltfError(f"{name}: GLB has no JSON chunk first")
        text = chunks[0][1]
        bin_chunk = next((c for t, c in chunks[1:] if t == 0x004E4942), None)
    else:
        text = data
    try:
        obj = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise GltfError(f"{name}: not a glTF file (JSON does not parse: {exc})") from None
    if not isinstance(obj, dict) or not isinstance(obj.get("asset"), dict):
        raise GltfError(f"{name}: not a glTF file (no 'asset' object)")
    if not str(obj["asset"].get("version", "")).startswith("2."):
        raise GltfError(f"{name}: glTF version {obj['asset'].get('version')!r}, expected 2.x")
    missing = set(obj.get("extensionsRequired", [])) - _SUPPORTED_EXTENSIONS
    if missing:
        raise GltfError(f"{name}: requires unsupported extensions {sorted(missing)}")
    try:
        doc = gl.GLTF2.from_json(json.dumps(obj), infer_missing=True)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise GltfError(f"{name}: malformed glTF JSON ({exc})") from None
    buffers = []
    for i, b in enumerate(doc.buffers):
        if b.uri is None and ((b.extensions or {}).get(_MESHOPT) or {}).get("fallback"):
            buffers.append(b"")             # meshopt's stand-in: its views are decoded from another
            continue
        if b.uri is None:
            if bin_chunk is None:
                raise GltfError(f"{name}: buffer {i} has no uri and there is no GLB BIN chunk")
            raw = bin_chunk
        elif b.uri.startswith("data:"):
            try:
                raw = base64.b64decode(b.uri.split(",", 1)[1], validate=True)
            except (IndexError, ValueError):
                raise GltfError(f"{name}: buffer {i} has a malformed data URI") from None
        else:
            if base is None:
                raise GltfError(f"{name}: buffer {i} refers to external file {b.uri!r}")
            target = (base / unquote(b.uri)).resolve()
            try:
                raw = target.read_bytes()
            except OSError as exc:
                raise GltfError(f"{name}: cannot read buffer {i} from {b.uri!r} ({exc.strerror})") \
                    from None
        if len(raw) < b.byteLength:
            raise GltfError(f"{name}: buffer {i} should have {b.byteLength} bytes, found "
                            f"{len(raw)} (truncated)")
        buffers.append(raw)
    return _Doc(doc, buffers, name, base)


def _local_matrix(node: gl.Node) -> np.ndarray:
    if node.matrix is not None:
        return np.asarray(node.matrix, np.float64).reshape(4, 4).T
    t = node.translation if node.translation is not None else (0.0, 0.0, 0.0)
    r = node.rotation if node.rotation is not None else (0.0, 0.0, 0.0, 1.0)
    s = node.scale if node.scale is not None else (1.0, 1.0, 1.0)
    return quat.compose_trs(t, quat.normalize(r), s)


def _node_parents(d: _Doc) -> np.ndarray:
    parents = np.full(len(d.doc.nodes), -1, np.int64)
    for i, n in enumerate(d.doc.nodes):
        for c in n.children or []:
            if not 0 <= c < len(parents) or parents[c] >= 0:
                raise d.fail(f"node {i} lists child {c}, which does not exist or has two parents")
            parents[c] = i
    return parents


def _depths(parents: np.ndarray) -> np.ndarray:
    depth = np.full(len(parents), -1, np.int64)
    for i in range(len(parents)):
        chain, k = [], i
        while k >= 0 and depth[k] < 0:
            chain.append(k)
            k = parents[k]
            if len(chain) > len(parents):
                raise GltfError("node hierarchy has a cycle")
        base = -1 if k < 0 else depth[k]
        for m in reversed(chain):
            base += 1
            depth[m] = base
    return depth


def _world_matrices(d: _Doc, parents: np.ndarray, local: np.ndarray) -> np.ndarray:
    """(..., Nn, 4, 4) world matrices of all nodes from local ones (parents first)."""
    order = np.argsort(_depths(parents), kind="stable")
    world = np.empty_like(local)
    for i in order:
        p = parents[i]
        world[..., i, :, :] = local[..., i, :, :] if p < 0 else world[..., p, :, :] @ local[..., i, :, :]
    return world


def _rigid(world: np.ndarray, what: str, d: _Doc) -> tuple[np.ndarray, np.ndarray, float]:
    """Positions (..., 3), rotations (..., 4) of world matrices, and the largest
    relative deviation of their scale from uniform."""
    try:
        t, r, s = quat.decompose_trs(world)
    except ValueError:                   # scipy: a null or mirrored frame (corrupt data)
        raise d.fail(f"{what}: a degenerate transform (zero scale or mirrored): corrupt data") from None
    if np.any(s <= 0):
        raise d.fail(f"{what}: a mirrored (negative-scale) joint transform is not supported")
    spread = float(np.max(np.abs(s / s.mean(axis=-1, keepdims=True) - 1.0))) if s.size else 0.0
    return t, r, spread


def _unique_names(raw: list[str | None], nodes: list[int]) -> list[str]:
    names, used = [], set()
    for n, node in zip(raw, nodes):
        base = sanitize_name(n) if n else f"node{node}"
        name, k = base, 1
        while name in used:
            name, k = f"{base}_{k}", k + 1
        used.add(name)
        names.append(name)
    return names


def _topological_order(skin_joints: list[int], node_parent: np.ndarray) -> list[int]:
    """Indices into ``skin_joints`` with every joint after its nearest joint ancestor:
    the skin's own order when it already is (our files, most exporters), else a
    depth-first walk that keeps the skin's order among siblings."""
    in_skin = {n: k for k, n in enumerate(skin_joints)}

    def joint_parent(n: int) -> int:
        p = node_parent[n]
        while p >= 0 and p not in in_skin:
            p = node_parent[p]
        return in_skin.get(p, -1) if p >= 0 else -1

    parent = [joint_parent(n) for n in skin_joints]
    if all(p < k for k, p in enumerate(parent)):
        return list(range(len(skin_joints)))
    children: list[list[int]] = [[] for _ in skin_joints]
    for k, p in enumerate(parent):
        if p >= 0:
            children[p].append(k)
    order: list[int] = []
    stack = [k for k, p in enumerate(parent) if p < 0][::-1]
    while stack:
        k = stack.pop()
        order.append(k)
        stack.extend(children[k][::-1])
    return order


def read(path, *, rebind: bool = True) -> tuple[Avatar, list[Clip]]:
    """Read a rigged character and its animations.

    rebind: re-bind the mesh in the skeleton's rest pose when the file's bind pose
        differs or node transforms had to be folded in (the skinned result is the
        same; the stored vertices then show the rest pose in the scene's frame).
    Raises GltfError (a ValueError) naming the file and the problem; OSError when the
    file cannot be read.
    """
    path = Path(path)
    data = path.read_bytes()
    d = _parse(data, path.name, path.parent)
    return _read_doc(d, rebind)


def read_bytes(data: bytes, name: str = "<bytes>", *, rebind: bool = True):
    """:func:`read` for GLB (or self-contained glTF) bytes."""
    return _read_doc(_parse(data, name, None), rebind)


def read_static(path) -> list[dict]:
    """The triangles of every mesh node of a glTF file's scene, skinned or not, placed by
    the node transforms (the file's rest, with morph targets' default weights): what
    ``avatar rig`` reads from a mesh that is to be rigged. Each primitive is a dict:
    ``vertices`` (V, 3) float64 in the file's units and axes, ``faces`` (F, 3)
    counter-clockwise (mirroring nodes turned back), ``normals`` (V, 3) or None,
    ``colors`` (V, 4) uint8 sRGB or None, ``uv`` (V, 2) with the material's texture
    transform applied (None where its material has no texture), ``look`` (a
    :class:`~avatars.materials.Look`) and ``key`` (the material index). Every format
    :func:`read` reads (quantised, Draco, meshopt, WebP, texture transforms) is read."""
    path = Path(path)
    d = _parse(path.read_bytes(), path.name, path.parent)
    if not d.doc.nodes:
        raise d.fail("the file has no nodes")
    parents = _node_parents(d)
    world = _world_matrices(d, parents, np.stack([_local_matrix(n) for n in d.doc.nodes]))
    roots = [i for i, q in enumerate(parents) if q < 0]
    try:
        scene = d.doc.scenes[d.doc.scene or 0].nodes if d.doc.scenes else roots
    except IndexError:
        raise d.fail(f"scene {d.doc.scene} does not exist") from None
    shown = {int(n) for n in scene or []}
    note: dict = {}
    looks: dict = {}
    parts = []
    for i, node in enumerate(d.doc.nodes):
        if node.mesh is None or _top(parents, i) not in shown:
            continue
        try:
            gmesh = d.doc.meshes[node.mesh]
        except IndexError:
            raise d.fail(f"node {i} refers to mesh {node.mesh}, which does not exist") from None
        m = world[i]
        linear = m[:3, :3]
        for prim in _read_primitives(d, gmesh, skinned=False):
            key = prim["material"]
            if key not in looks:
                looks[key] = _read_material(d, key, note)
            look, tex_coord, transform = looks[key]
            uv = None
            if look.texture is not None or look.maps.images:
                uv = prim["uv_sets"].get(tex_coord)
                if uv is not None and transform is not None:
                    uv = (uv.astype(np.float64) @ transform[:2, :2].T + transform[:2, 2]).astype(np.float32)
            faces = prim["faces"] if np.linalg.det(linear) > 0 else prim["faces"][:, ::-1]
            normals = prim["normals"]
            if normals is not None:
                normals = normals @ np.linalg.inv(linear)
                normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
            parts.append({"vertices": prim["vertices"] @ linear.T + m[:3, 3], "faces": faces,
                          "normals": normals, "colors": prim["colors"], "uv": uv, "look": look, "key": key})
    if not parts:
        raise d.fail("the scene holds no mesh")
    return parts


def _skin_joint_list(d: _Doc, node_index: int) -> list[int]:
    node = d.doc.nodes[node_index]
    try:
        skin = d.doc.skins[node.skin]
        d.doc.meshes[node.mesh]
    except (IndexError, TypeError):
        raise d.fail(f"node {node_index} refers to a missing mesh or skin") from None
    joints = list(skin.joints or [])
    if not joints or len(set(joints)) != len(joints) or min(joints) < 0 or max(joints) >= len(d.doc.nodes):
        raise d.fail(f"skin {node.skin} has an invalid joint list {joints[:8]}...")
    return joints


def _top(node_parent: np.ndarray, n: int) -> int:
    while node_parent[n] >= 0:
        n = int(node_parent[n])
    return n


@dataclass
class _Rig:
    """The skeleton a file's skinned meshes share, and the node data reading needs."""

    joint_nodes: list[int]
    pos_of_node: dict
    node_parent: np.ndarray
    nodes_local: np.ndarray
    world: np.ndarray
    plain: bool
    skeleton: Skeleton

    @property
    def joint_world(self) -> np.ndarray:
        return self.world[self.joint_nodes]


def _read_doc(d: _Doc, rebind: bool) -> tuple[Avatar, list[Clip]]:
    """The avatar and clips of a parsed document, in stages: which meshes, the skeleton,
    the meshes' parts, their binding, their look."""
    doc = d.doc
    note: dict = {}
    node_parent = _node_parents(d)
    merged, skin_lists = _merged_nodes(d, node_parent, note)
    rig = _read_skeleton(d, merged, skin_lists, node_parent, note)
    prims, binds, bind_joints, ibm, attached = _read_parts(d, rig, merged, skin_lists, note)
    _clean_influences(d, prims, note)
    node_rotations = rig.skeleton.rest_rotation
    several = len(merged) > 1 or attached > 0
    skeleton, ibm = _bind(d, rig, prims, binds, bind_joints, ibm, rebind, several, note)
    verts, normals, faces, jts, wts, look = _appearance(d, prims, note)
    mesh = SkinnedMesh(verts.astype(np.float32), faces, jts, wts, ibm, normals=normals, **look)
    if isinstance(doc.extras, dict) and EXTRAS_KEY in doc.extras:     # our own file
        meta = doc.extras[EXTRAS_KEY].get("meta", {}) or {}
    else:
        meta = {"source": d.name, "import": note}
    avatar = Avatar(mesh, skeleton, meta)
    clips = [_read_animation(d, k, anim, rig.joint_nodes, node_parent, rig.nodes_local, skeleton, rig.plain,
                             node_rotations) for k, anim in enumerate(doc.animations)]
    return avatar, [c for c in clips if c is not None]


def _merged_nodes(d: _Doc, node_parent: np.ndarray, note: dict) -> tuple[list[int], dict]:
    """The skinned mesh nodes read: every one whose skin's joints hang from the first
    one's top node (a character's body, hair, clothes, eyes); and each node's skin
    joints."""
    skinned = [i for i, n in enumerate(d.doc.nodes) if n.mesh is not None and n.skin is not None]
    if not skinned:
        raise d.fail("no skinned mesh (a node with both 'mesh' and 'skin')")
    skin_lists = {n: _skin_joint_list(d, n) for n in skinned}
    top = _top(node_parent, skin_lists[skinned[0]][0])
    merged = [n for n in skinned if all(_top(node_parent, j) == top for j in skin_lists[n])]
    if len(merged) < len(skinned):
        warnings.warn(f"{d.name}: {len(skinned) - len(merged)} of {len(skinned)} skinned mesh nodes "
                      f"belong to another skeleton than node {skinned[0]}'s and are left out",
                      GltfWarning, stacklevel=4)
    if len(merged) > 1:
        note["meshes_merged"] = len(merged)
    return merged, skin_lists


def _read_skeleton(d: _Doc, merged: list[int], skin_lists: dict, node_parent: np.ndarray, note: dict) -> _Rig:
    """The joints of the merged skins, in topological order, as the nodes stand."""
    doc = d.doc
    skin_joints: list[int] = []
    for n in merged:
        skin_joints += [j for j in skin_lists[n] if j not in skin_joints]
    order = _topological_order(skin_joints, node_parent)
    joint_nodes = [skin_joints[k] for k in order]
    pos_of_node = {n: i for i, n in enumerate(joint_nodes)}
    parents, direct = [], True
    for n in joint_nodes:
        p = node_parent[n]
        while p >= 0 and p not in pos_of_node:
            p = node_parent[p]
            direct = False
        if p < 0 and node_parent[n] >= 0:
            direct = False          # ancestors above the skeleton root(s)
        parents.append(pos_of_node.get(p, -1) if p >= 0 else -1)
    names = _unique_names([doc.nodes[n].name for n in joint_nodes], joint_nodes)
    nodes_local = np.stack([_local_matrix(n) for n in doc.nodes])
    world = _world_matrices(d, node_parent, nodes_local)
    scales = np.linalg.norm(nodes_local[joint_nodes][:, :3, :3], axis=1)
    has_matrix = any(doc.nodes[n].matrix is not None for n in joint_nodes)
    plain = bool(direct and not has_matrix and np.all(np.abs(scales - 1) < 1e-6))
    if plain:
        trans = np.array([doc.nodes[n].translation or (0, 0, 0) for n in joint_nodes], np.float64)
        rots = np.array([doc.nodes[n].rotation or (0, 0, 0, 1) for n in joint_nodes], np.float64)
        skeleton = Skeleton(names, parents, trans, rots)
    else:
        skeleton = _skeleton_from_world(d, names, parents, world[joint_nodes])
        note["node_transforms_baked"] = True
    return _Rig(joint_nodes, pos_of_node, node_parent, nodes_local, world, plain, skeleton)


def _read_parts(d: _Doc, rig: _Rig, merged: list[int], skin_lists: dict, note: dict):
    """The primitives of the merged skinned meshes, each with its skin's inverse bind
    matrices on the skeleton's joints (``binds``, (J, 4, 4)) and joints (``bind_joints``),
    then those of the meshes without a skin under a joint (glasses, a prop in the hand:
    their rest-pose positions, weighted 1 to the nearest joint above them; ``binds``
    None). Also the skeleton's inverse bind matrices (each joint's from the first skin
    that has it) and how many meshes were attached."""
    doc = d.doc
    n_j = len(rig.joint_nodes)
    ibm = np.full((n_j, 4, 4), np.nan)
    prims, binds, bind_joints = [], [], []
    for node_index in merged:
        node = doc.nodes[node_index]
        skin = doc.skins[node.skin]
        to_skeleton = np.array([rig.pos_of_node[j] for j in skin_lists[node_index]], np.int64)
        k = len(to_skeleton)
        ibm_raw = (d.accessor(skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
                   if skin.inverseBindMatrices is not None else np.tile(np.eye(4), (k, 1, 1)))
        if len(ibm_raw) < k:
            raise d.fail(f"skin {node.skin} has {k} joints but {len(ibm_raw)} inverse bind matrices")
        own = np.tile(np.eye(4), (n_j, 1, 1))
        own[to_skeleton] = ibm_raw[:k]
        fresh = np.isnan(ibm[to_skeleton, 0, 0])
        ibm[to_skeleton[fresh]] = ibm_raw[:k][fresh]
        for prim in _read_primitives(d, doc.meshes[node.mesh]):
            if prim["joints"].size and (prim["joints"].min() < 0 or prim["joints"].max() >= k):
                raise d.fail(f"mesh {node.mesh}: a vertex names joint {int(prim['joints'].max())} of a "
                             f"skin with {k} joints")
            prim["joints"] = to_skeleton[prim["joints"]]
            prims.append(prim)
            binds.append(own)
            bind_joints.append(to_skeleton)
    ibm[np.isnan(ibm[:, 0, 0])] = np.eye(4)
    attached, loose = 0, 0
    for node_index, node in enumerate(doc.nodes):
        if node.mesh is None or node.skin is not None:
            continue
        k = node_index
        while k >= 0 and k not in rig.pos_of_node:
            k = int(rig.node_parent[k])
        if k < 0:
            loose += 1
            continue
        m = rig.world[node_index]
        for prim in _read_primitives(d, doc.meshes[node.mesh], skinned=False):
            prim["vertices"] = prim["vertices"] @ m[:3, :3].T + m[:3, 3]
            if prim["normals"] is not None:
                n = prim["normals"] @ np.linalg.inv(m[:3, :3])
                prim["normals"] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            if np.linalg.det(m[:3, :3]) < 0:
                prim["faces"] = prim["faces"][:, ::-1].copy()
            prim["joints"][:, 0] = rig.pos_of_node[k]
            prims.append(prim)
            binds.append(None)                        # already where the rest pose shows it
            bind_joints.append(np.array([rig.pos_of_node[k]]))
        attached += 1
    if attached:
        note["meshes_attached"] = attached
    if loose:
        warnings.warn(f"{d.name}: {loose} mesh nodes have no skin and hang from no joint of the "
                      f"skeleton; they are left out", GltfWarning, stacklevel=4)
    return prims, binds, bind_joints, ibm, attached


def _clean_influences(d: _Doc, prims: list[dict], note: dict) -> None:
    """Each primitive's influences as 4 per vertex summing to 1 (renormalised where the
    file's did not, as Blender does), unused slots naming joint 0."""
    renormalized = 0
    for prim in prims:
        jts, wts = prim["joints"], prim["weights"]
        off = np.abs(wts.sum(axis=1) - 1.0) > WEIGHT_SUM_TOLERANCE
        if np.any(off) or wts.shape[1] != INFLUENCES:
            try:
                jts, wts = _top_influences(jts, wts)
            except MeshError as exc:          # a vertex weighted to nothing
                raise d.fail(str(exc)) from None
            renormalized += int(off.sum())
        jts = np.where(wts > 0, jts, 0)   # unused slots name joint 0 (the validator warns otherwise)
        prim["joints"], prim["weights"] = jts.astype(np.uint16), wts.astype(np.float32)
    if renormalized:
        note["renormalized_weights"] = renormalized
        warnings.warn(f"{d.name}: renormalised the weights of {renormalized} vertices "
                      f"that did not sum to 1", GltfWarning, stacklevel=4)


def _bind(d: _Doc, rig: _Rig, prims, binds, bind_joints, ibm, rebind: bool, several: bool, note: dict):
    """The rest pose and inverse bind matrices the parts are read in (module doc); moves
    the parts' vertices and normals there. Returns ``(skeleton, ibm)``."""
    skeleton, plain = rig.skeleton, rig.plain
    joint_world = rig.joint_world
    rest_global = skeleton.rest_global
    skin_worlds = [None if own is None else joint_world @ own for own in binds]
    bound = [(own, sw) for own, sw in zip(binds, skin_worlds) if own is not None]
    bind_error = max((float(np.abs(rest_global @ own - sw).max()) for own, sw in bound),
                     default=0.0) if not plain else 0.0
    rest_ok = all(float(np.abs(rest_global @ own - np.eye(4)).max()) < 1e-5 for own, _ in bound)
    in_bind_pose = None
    if rebind and not rest_ok and all(np.abs(own[jj] - ibm[jj]).max() < 1e-6 * max(1.0, np.abs(ibm[jj]).max())
                                      for own, jj in zip(binds, bind_joints) if own is not None):
        in_bind_pose = _bind_pose_skeleton(skeleton, joint_world, ibm)
    if in_bind_pose is not None:
        # The nodes stand in another pose than the one the skins were bound in (three.js's
        # exporter, for one, writes the pose on screen): the rest pose becomes the bind
        # pose, so the stored mesh is kept as it is, moved only by the one rigid motion
        # between the skins' space and the nodes', and every pose skins exactly as the
        # file does (linear re-binding into the nodes' pose would not).
        old_global = rest_global
        skeleton, motion = in_bind_pose
        rest_global = skeleton.rest_global
        for prim, own, jj in zip(prims, binds, bind_joints):
            m = motion if own is not None else rest_global[jj[0]] @ np.linalg.inv(old_global[jj[0]])
            prim["vertices"] = prim["vertices"] @ m[:3, :3].T + m[:3, 3]
            if prim["normals"] is not None:
                prim["normals"] = prim["normals"] @ m[:3, :3].T
        note["rest_pose_from_bind_pose"] = True
        return skeleton, np.linalg.inv(rest_global)
    if rebind and (not plain or not rest_ok):
        for prim, sw in zip(prims, skin_worlds):
            if sw is not None:
                prim["vertices"], prim["normals"] = _skin_rest(prim["vertices"], prim["normals"],
                                                               prim["joints"], prim["weights"], sw)
        note["rebound"] = True
        return skeleton, np.linalg.inv(rest_global)
    if not plain and bind_error > 1e-4:
        raise d.fail("node transforms must be baked to represent this skeleton; "
                     "read it with rebind=True")
    if several and not rest_ok:
        raise d.fail("the meshes are bound in different poses; read them with rebind=True")
    return skeleton, ibm


def _appearance(d: _Doc, prims: list[dict], note: dict):
    """The parts as one mesh's arrays and one material: ``(vertices, normals, faces,
    joints, weights, look)``, ``look`` the SkinnedMesh keywords of colour, texture and
    the rest (parts with different materials combined: :mod:`avatars.materials`)."""
    looks, keys = [], {}
    for prim in prims:
        key = prim["material"]
        if key not in keys:
            keys[key] = len(looks)
            look, tex_coord, transform = _read_material(d, key, note)
            looks.append((look, tex_coord, transform))
        look, tex_coord, transform = looks[keys[key]]
        if look.texture is not None or look.maps.images:
            uv = prim["uv_sets"].get(tex_coord)
            if uv is not None and transform is not None:
                uv = (uv.astype(np.float64) @ transform[:2, :2].T + transform[:2, 2]).astype(np.float32)
            prim["uv"] = uv
    looks = [look for look, _, _ in looks]
    verts, normals, faces, colors, uv, jts, wts, part = _concatenate(prims)
    vertex_look = np.array([keys[prim["material"]] for prim in prims])[part]
    c = combine_looks(looks, vertex_look, uv, colors)
    if len(looks) > 1:
        note["materials_combined"] = len(looks)
    if c.wrapped:
        note["texture_coordinates_wrapped"] = c.wrapped
        warnings.warn(f"{d.name}: {c.wrapped} texture coordinates outside [0, 1] (a tiling "
                      f"texture) were wrapped into one atlas tile; triangles across a tile's "
                      f"border show the wrong texels", GltfWarning, stacklevel=4)
    if c.approximated:
        note["alpha_cutoff_approximated"] = c.alpha_cutoff
        warnings.warn(f"{d.name}: blended transparency, or cut-outs with different cutoffs, drawn as "
                      f"one cut-out at alpha {c.alpha_cutoff:g}", GltfWarning, stacklevel=4)
    look = {"colors": c.colors, "uv": c.uv, "texture": c.texture, "base_color": c.base_color,
            "alpha_cutoff": c.alpha_cutoff, "double_sided": c.double_sided, "maps": c.maps}
    return verts, normals, faces, jts, wts, look


def _bind_pose_skeleton(skeleton: Skeleton, joint_world: np.ndarray, ibm: np.ndarray):
    """``skeleton`` posed as the skin's inverse bind matrices ``ibm`` (J, 4, 4) say it was
    bound, and the rigid motion (4, 4) from the skin's space to the nodes' (the root's
    ``joint_world @ ibm``); None when the nodes stand in the bind pose up to that one
    motion (re-binding is exact then), or when the bind pose is no rigid pose of this
    skeleton (scaled, or with other bone offsets)."""
    m = joint_world @ ibm
    if np.abs(m - m[0]).max() < 1e-5:
        return None
    motion = m[0]
    t, r, s = quat.decompose_trs(motion[None] @ np.linalg.inv(ibm))
    motion_scale = quat.decompose_trs(motion)[2]
    if np.any(s <= 0) or np.abs(s - 1.0).max() > 1e-4 or np.abs(motion_scale - 1.0).max() > 1e-4:
        return None
    trans, rots = _local_from_world(np.asarray(skeleton.parents), t, r)
    size = max(float(np.ptp(t, axis=0).max()), 1e-6)
    if np.abs(trans[1:] - skeleton.rest_translation[1:]).max() > 1e-4 * size:
        return None
    return Skeleton(skeleton.names, skeleton.parents, skeleton.rest_translation, rots), motion


def _skeleton_from_world(d: _Doc, names, parents, world: np.ndarray) -> Skeleton:
    pos, rot, spread = _rigid(world, "skeleton", d)
    if spread > 1e-3:
        warnings.warn(f"{d.name}: non-uniform joint scale (up to {spread:.1%}) cannot be "
                      f"represented; the rest pose keeps positions and rotations only",
                      GltfWarning, stacklevel=4)
    trans, rots = _local_from_world(np.asarray(parents), pos, rot)
    return Skeleton(names, parents, trans, rots)


def _local_from_world(parents: np.ndarray, pos: np.ndarray, rot: np.ndarray):
    """Local offsets (..., J, 3) and rotations (..., J, 4) from world positions and
    rotations of joints with the given parents (roots keep their world values)."""
    trans, rots = pos.copy(), rot.copy()
    child = np.flatnonzero(parents >= 0)
    if len(child):
        p = parents[child]
        inv = quat.conjugate(rot[..., p, :])
        trans[..., child, :] = quat.rotate(inv, pos[..., child, :] - pos[..., p, :])
        rots[..., child, :] = quat.multiply(inv, rot[..., child, :])
    return trans, quat.normalize(rots)


def _skin_rest(verts, normals, jts, wts, skin_world):
    """Linear-blend skinning of the bind-space vertices with matrices (J, 4, 4)."""
    blend = np.einsum("vk,vkij->vij", wts.astype(np.float64), skin_world[jts.astype(np.int64)])
    v = np.einsum("vij,vj->vi", blend[:, :3, :3], verts.astype(np.float64)) + blend[:, :3, 3]
    n = None
    if normals is not None:
        n = np.einsum("vij,vj->vi", np.linalg.inv(blend[:, :3, :3]).transpose(0, 2, 1), normals)
        length = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.where(length > 1e-12, n / np.maximum(length, 1e-12), (0.0, 1.0, 0.0))
    return v, n


def _top_influences(jts: np.ndarray, wts: np.ndarray):
    """Keep the 4 largest influences per vertex (of any number of sets), renormalised."""
    if wts.shape[1] > INFLUENCES:
        top = np.argsort(-wts, axis=1, kind="stable")[:, :INFLUENCES]
        jts = np.take_along_axis(jts, top, 1)
        wts = np.take_along_axis(wts, top, 1)
    elif wts.shape[1] < INFLUENCES:
        pad = INFLUENCES - wts.shape[1]
        jts = np.pad(jts, ((0, 0), (0, pad)))
        wts = np.pad(wts, ((0, 0), (0, pad)))
    return normalize_weights(jts, wts)


def _read_primitives(d: _Doc, gmesh: gl.Mesh, skinned: bool = True) -> list[dict]:
    """The triangle primitives of a mesh, each a dict of its arrays (``vertices``,
    ``normals``, ``faces``, ``colors``, ``uv``, ``joints``, ``weights``: None where the
    primitive has none) and its ``material`` index. ``skinned`` False: a mesh without a
    skin, its vertices weighted 1 to joint 0 (influences in the file are ignored, as
    glTF ignores them without a skin)."""
    parts = []
    for p_i, prim in enumerate(gmesh.primitives):
        mode = 4 if prim.mode is None else prim.mode
        if mode != 4:
            raise d.fail(f"mesh primitive {p_i} has mode {mode}; only triangles (4) are supported")
        if _DRACO in (prim.extensions or {}):
            _decode_draco(d, prim, p_i)
        a = prim.attributes
        if a.POSITION is None or (skinned and (a.JOINTS_0 is None or a.WEIGHTS_0 is None)):
            raise d.fail(f"mesh primitive {p_i} lacks POSITION, JOINTS_0 or WEIGHTS_0")
        v = d.accessor(a.POSITION).astype(np.float64)
        n = d.accessor(a.NORMAL).astype(np.float64) if a.NORMAL is not None else None
        v, n = _apply_morph_weights(d, gmesh, prim, v, n)
        if skinned:
            sets_j = [d.accessor(a.JOINTS_0)]
            sets_w = [d.accessor(a.WEIGHTS_0)]
            extra = getattr(a, "JOINTS_1", None), getattr(a, "WEIGHTS_1", None)
            if extra[0] is not None and extra[1] is not None:
                sets_j.append(d.accessor(extra[0]))
                sets_w.append(d.accessor(extra[1]))
            jt = np.concatenate(sets_j, 1).astype(np.int64)
            wt = np.concatenate(sets_w, 1).astype(np.float64)
        else:
            jt = np.zeros((len(v), INFLUENCES), np.int64)
            wt = np.tile(np.eye(1, INFLUENCES)[0], (len(v), 1))
        if len(jt) != len(v) or len(wt) != len(v):
            raise d.fail(f"mesh primitive {p_i}: {len(v)} positions but {len(jt)} joints and "
                         f"{len(wt)} weights")
        f = (d.accessor(prim.indices)[:, 0].astype(np.int64) if prim.indices is not None
             else np.arange(len(v)))
        if len(f) % 3:
            raise d.fail(f"mesh primitive {p_i}: {len(f)} indices is not a multiple of 3")
        if len(f) and (f.min() < 0 or f.max() >= len(v)):
            raise d.fail(f"mesh primitive {p_i}: index {int(f.max())} refers to no vertex (it has {len(v)})")
        c = None
        if a.COLOR_0 is not None:
            c = d.accessor(a.COLOR_0).astype(np.float64)
            if c.shape[1] == 3:
                c = np.concatenate([c, np.ones((len(c), 1))], 1)
            c[:, :3] = linear_to_srgb(c[:, :3])
            c = np.round(np.clip(c, 0, 1) * 255).astype(np.uint8)
        uv_sets = {k: d.accessor(getattr(a, f"TEXCOORD_{k}")).astype(np.float32) for k in (0, 1)
                   if getattr(a, f"TEXCOORD_{k}", None) is not None}
        parts.append({"vertices": v, "normals": n, "faces": f.reshape(-1, 3), "colors": c,
                      "uv": uv_sets.get(0), "uv_sets": uv_sets, "joints": jt, "weights": wt,
                      "material": prim.material})
    if not parts:
        raise d.fail("the skinned mesh has no primitives")
    return parts


def _decode_draco(d: _Doc, prim: gl.Primitive, p_i: int) -> None:
    """Decode a Draco-compressed primitive (KHR_draco_mesh_compression) into
    ``d.decoded``: its indices and each compressed attribute, by accessor, in the
    accessor's component type (integers stay integers, for normalised accessors too),
    so that :meth:`_Doc.accessor` reads them as it reads a buffer view."""
    ext = prim.extensions[_DRACO]
    if not isinstance(ext, dict) or not isinstance(ext.get("attributes"), dict) \
            or ext.get("bufferView") is None:
        raise d.fail(f"mesh primitive {p_i}: {_DRACO} without a bufferView and attributes")
    if prim.targets:
        raise d.fail(f"mesh primitive {p_i}: Draco-compressed morph targets are not supported")
    try:
        import DracoPy
    except ImportError:
        raise d.fail("the file's geometry is Draco-compressed and DracoPy is not installed "
                     "(pip install DracoPy)") from None
    data, start, _ = d.view_bytes(int(ext["bufferView"]))
    raw = data[start: start + d.doc.bufferViews[int(ext["bufferView"])].byteLength]
    try:
        mesh = DracoPy.decode(raw)
    except Exception as exc:    # DracoPy raises its own types for corrupt data
        raise d.fail(f"mesh primitive {p_i}: the Draco data cannot be decoded ({exc})") from None
    faces = getattr(mesh, "faces", None)
    if faces is None or len(faces) == 0:
        raise d.fail(f"mesh primitive {p_i}: the Draco data holds no triangles (a point cloud)")
    points = len(mesh.points)
    for name, unique_id in ext["attributes"].items():
        index = getattr(prim.attributes, name, None)
        if index is None:
            continue                         # an attribute the primitive does not list
        attribute = mesh.get_attribute_by_unique_id(int(unique_id))
        if attribute is None:
            raise d.fail(f"mesh primitive {p_i}: the Draco data has no attribute {unique_id} ({name})")
        values = np.asarray(attribute["data"]).reshape(points, -1)
        acc = d.doc.accessors[index]
        if acc.count != points or values.shape[1] != _NCOMP.get(acc.type):
            raise d.fail(f"mesh primitive {p_i}: Draco {name} is {values.shape}, its accessor says "
                         f"{acc.count} x {acc.type}")
        dtype = np.dtype(_COMPONENT[acc.componentType])
        if np.issubdtype(dtype, np.integer) and np.issubdtype(values.dtype, np.floating):
            raise d.fail(f"mesh primitive {p_i}: Draco {name} decodes to floats for an integer accessor")
        d.decoded[index] = values.astype(dtype)
    if prim.indices is not None:
        d.decoded[prim.indices] = np.asarray(faces, np.int64).reshape(-1, 1).astype(
            np.dtype(_COMPONENT[d.doc.accessors[prim.indices].componentType]))


def _decode_meshopt(d: _Doc, index: int, view: gl.BufferView) -> bytes:
    """The bytes of meshopt-compressed bufferView ``index`` (EXT_meshopt_compression:
    vertex attributes, triangles or an index sequence, then the view's filter)."""
    ext = view.extensions[_MESHOPT]
    try:
        count, stride = int(ext["count"]), int(ext["byteStride"])
        mode, kind = ext["mode"], ext.get("filter", "NONE")
        source = d.buffers[int(ext["buffer"])]
        start = int(ext.get("byteOffset", 0))
        raw = source[start: start + int(ext["byteLength"])]
    except (KeyError, TypeError, ValueError, IndexError):
        raise d.fail(f"bufferView {index}: malformed {_MESHOPT} ({ext})") from None
    if len(raw) < int(ext["byteLength"]):
        raise d.fail(f"bufferView {index}: its meshopt data ends past its buffer (truncated?)")
    if kind != "NONE" and kind not in _MESHOPT_FILTERS:
        raise d.fail(f"bufferView {index}: meshopt filter {kind!r} is not supported")
    try:
        import meshoptimizer
    except ImportError:
        raise d.fail("the file's geometry is meshopt-compressed and meshoptimizer is not installed "
                     "(pip install 'rapid-avatar[meshopt]')") from None
    try:
        if mode == "ATTRIBUTES":
            out = meshoptimizer.decode_vertex_buffer(count, stride, raw).view(np.uint8)
            if kind != "NONE":
                out = getattr(meshoptimizer, _MESHOPT_FILTERS[kind])(out, count, stride)
        elif mode in ("TRIANGLES", "INDICES"):
            decode = meshoptimizer.decode_index_buffer if mode == "TRIANGLES" else \
                meshoptimizer.decode_index_sequence
            # Decoded as 4-byte indices whatever the view's size (the codec's stream is the
            # same): the binding returns a uint32 array, and asked for 2-byte indices it
            # packs them into its first half.
            out = np.asarray(decode(count, 4, raw), np.uint32).astype({2: np.uint16, 4: np.uint32}[stride])
        else:
            raise d.fail(f"bufferView {index}: meshopt mode {mode!r} is not ATTRIBUTES, TRIANGLES or INDICES")
    except (RuntimeError, ValueError, KeyError) as exc:
        raise d.fail(f"bufferView {index}: the meshopt data cannot be decoded ({exc})") from None
    data = np.ascontiguousarray(out).tobytes()
    if len(data) != count * stride or view.byteLength > len(data):
        raise d.fail(f"bufferView {index}: meshopt decoded {len(data)} bytes, the view has {view.byteLength}")
    return data


def _apply_morph_weights(d: _Doc, gmesh: gl.Mesh, prim: gl.Primitive, v: np.ndarray, n):
    """Positions and normals with the mesh's default morph-target weights applied (what
    the file shows at rest). The targets themselves (facial expressions, correctives)
    have no place in a SkinnedMesh and are left out, with a warning."""
    targets = prim.targets or []
    if not targets:
        return v, n
    weights = list(gmesh.weights or [])
    for k, target in enumerate(targets):
        w = float(weights[k]) if k < len(weights) else 0.0
        if w == 0.0:
            continue
        target = target if isinstance(target, dict) else vars(target)   # pygltflib keeps them as dicts
        if target.get("POSITION") is not None:
            v = v + w * d.accessor(target["POSITION"]).astype(np.float64)
        if n is not None and target.get("NORMAL") is not None:
            n = n + w * d.accessor(target["NORMAL"]).astype(np.float64)
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    warnings.warn(f"{d.name}: mesh {gmesh.name or ''!r} has {len(targets)} morph targets (blend shapes); "
                  f"their default weights are applied and the targets left out", GltfWarning, stacklevel=5)
    return v, n


def _concatenate(parts: list[dict]):
    """One mesh's arrays from primitives' (:func:`_read_primitives`), and (V,) the
    primitive each vertex came from."""
    offsets = np.cumsum([0] + [len(p["vertices"]) for p in parts])[:-1]

    def cat(key, fill):
        items = [p[key] for p in parts]
        if all(x is None for x in items):
            return None
        return np.concatenate([fill(p) if x is None else x for p, x in zip(parts, items)])

    verts = np.concatenate([p["vertices"] for p in parts])
    faces = np.concatenate([p["faces"] + o for p, o in zip(parts, offsets)])
    normals = cat("normals", lambda p: vertex_normals(p["vertices"], p["faces"]))
    colors = cat("colors", lambda p: np.full((len(p["vertices"]), 4), 255, np.uint8))
    uv = cat("uv", lambda p: np.zeros((len(p["vertices"]), 2), np.float32))
    jts = np.concatenate([p["joints"] for p in parts])
    wts = np.concatenate([p["weights"] for p in parts])
    part = np.repeat(np.arange(len(parts)), [len(p["vertices"]) for p in parts])
    return verts, normals, faces, colors, uv, jts, wts, part


def _uv_transform(info) -> tuple[int, np.ndarray | None]:
    """The texture-coordinate set a texture reference reads and its
    ``KHR_texture_transform`` (3, 3) matrix (None: none), as the extension defines it:
    translation x rotation x scale applied to (u, v, 1)."""
    tex_coord = int(info.texCoord or 0)
    ext = (info.extensions or {}).get("KHR_texture_transform")
    if not ext:
        return tex_coord, None
    ox, oy = ext.get("offset", (0.0, 0.0))
    sx, sy = ext.get("scale", (1.0, 1.0))
    r = float(ext.get("rotation", 0.0))
    t = np.array([[1.0, 0.0, ox], [0.0, 1.0, oy], [0.0, 0.0, 1.0]])
    rot = np.array([[np.cos(r), np.sin(r), 0.0], [-np.sin(r), np.cos(r), 0.0], [0.0, 0.0, 1.0]])
    return int(ext.get("texCoord", tex_coord)), t @ rot @ np.diag([sx, sy, 1.0])


def _image_bytes(d: _Doc, source: int, what: str) -> bytes | None:
    """The encoded bytes of image ``source`` (a buffer view, a data URI or a file
    beside the glTF), or None, with a warning, where an external file cannot be read."""
    try:
        image = d.doc.images[source]
    except (IndexError, TypeError):
        raise d.fail(f"{what} texture refers to a missing image") from None
    if image.bufferView is not None:
        data, start, _ = d.view_bytes(image.bufferView)
        return data[start: start + d.doc.bufferViews[image.bufferView].byteLength]
    if image.uri and image.uri.startswith("data:"):
        return base64.b64decode(image.uri.split(",", 1)[1])
    try:
        if d.base is None:
            raise OSError("no folder to read it from")
        return (d.base / unquote(image.uri or "")).read_bytes()
    except OSError as exc:
        warnings.warn(f"{d.name}: external texture {image.uri!r} cannot be read "
                      f"({getattr(exc, 'strerror', None) or exc}); the {what} is left out",
                      GltfWarning, stacklevel=5)
        return None


def _texture_image(d: _Doc, info, what: str) -> np.ndarray | None:
    """The (H, W, 3 or 4) uint8 image a texture reference ``info`` shows (WebP where
    the file offers it), or None where its external file cannot be read. Images are
    decoded once per file (``d.images``), so one image in two roles (occlusion packed with
    metalness and roughness) stays one array."""
    try:
        texture = d.doc.textures[info.index]
        source = texture.source
        webp = (texture.extensions or {}).get("EXT_texture_webp")
        if webp and webp.get("source") is not None:
            source = webp["source"]         # WebP where the file offers it (Pillow reads it)
    except (IndexError, TypeError):
        raise d.fail(f"{what} texture refers to a missing texture or image") from None
    if source in d.images:
        return d.images[source]
    raw = _image_bytes(d, source, what)
    if raw is None:
        return None
    from PIL import Image, UnidentifiedImageError

    try:
        img = Image.open(BytesIO(raw))
        img = img.convert("RGBA" if "A" in img.getbands() else "RGB")
    except (UnidentifiedImageError, OSError) as exc:
        raise d.fail(f"{what} image {source} cannot be decoded ({exc})") from None
    d.images[source] = np.asarray(img, np.uint8)
    return d.images[source]


#: The maps of a glTF material besides the base colour: MaterialMaps field, the
#: material's attribute (or the pbrMetallicRoughness one), and what it is called.
_MAP_FIELDS = (("normal", "normalTexture", "normal map"),
               ("metallic_roughness", "metallicRoughnessTexture", "metallic-roughness map"),
               ("occlusion", "occlusionTexture", "occlusion map"),
               ("emissive", "emissiveTexture", "emissive map"))


def _same_coordinates(a: tuple[int, np.ndarray | None], b: tuple[int, np.ndarray | None]) -> bool:
    if a[0] != b[0] or (a[1] is None) != (b[1] is None):
        return False
    return a[1] is None or bool(np.allclose(a[1], b[1], atol=1e-7))


def _read_material(d: _Doc, mat_index: int | None, note: dict | None = None
                   ) -> tuple[Look, int, np.ndarray | None]:
    """A material's :class:`Look` (base-colour texture (H, W, C) uint8 or None and
    factor, alpha mode, sides, and the normal, metallic-roughness, occlusion and
    emissive maps and factors as :class:`~avatars.mesh.MaterialMaps`), and the
    texture-coordinate set and transform its textures read (:func:`_uv_transform`):
    the base colour's, or the first map's where it has none. A map that reads other
    coordinates than that is left out, with a warning (the mesh keeps one set)."""
    if mat_index is None:                 # glTF's default material: metallic 1, roughness 1
        return Look(None, maps=MaterialMaps(metallic=1.0, roughness=1.0)), 0, None
    try:
        mat = d.doc.materials[mat_index]
    except IndexError:
        raise d.fail(f"material {mat_index} does not exist") from None
    mode = mat.alphaMode or "OPAQUE"
    if mode not in ("OPAQUE", "MASK", "BLEND"):
        raise d.fail(f"material {mat_index}: alphaMode {mode!r} is not OPAQUE, MASK or BLEND")
    cutoff = float(0.5 if mat.alphaCutoff is None else mat.alphaCutoff)
    sides = bool(mat.doubleSided)
    pbr = mat.pbrMetallicRoughness or gl.PbrMetallicRoughness()
    factor = tuple(float(x) for x in (pbr.baseColorFactor or (1.0, 1.0, 1.0, 1.0)))
    refs = [("base", pbr.baseColorTexture, "base-colour")]
    refs += [(kind, getattr(pbr if attr == "metallicRoughnessTexture" else mat, attr), what)
             for kind, attr, what in _MAP_FIELDS]
    refs = [(kind, info, what) for kind, info, what in refs if info is not None and info.index is not None]
    coords = refs and _uv_transform(refs[0][1])
    images, dropped = {}, []
    for kind, info, what in refs:
        if not _same_coordinates(_uv_transform(info), coords):
            dropped.append(what)
            continue
        image = _texture_image(d, info, what)
        if image is not None:
            images[kind] = image if kind == "base" or image.shape[2] == 3 else image[..., :3]
    if dropped:
        if note is not None:
            note.setdefault("maps_dropped", []).extend(dropped)
        warnings.warn(f"{d.name}: material {mat_index}'s {', '.join(dropped)} read other texture "
                      f"coordinates than its {refs[0][2]} and are left out (a mesh here keeps one set)",
                      GltfWarning, stacklevel=4)

    def number(value, default, low=0.0, high=1.0):
        value = default if value is None else float(value)
        if not np.isfinite(value):
            raise d.fail(f"material {mat_index}: a factor is {value}")
        return float(np.clip(value, low, high))

    normal_info, occlusion_info = mat.normalTexture, mat.occlusionTexture
    emissive = tuple(number(c, 0.0) for c in (mat.emissiveFactor or (0.0, 0.0, 0.0)))
    maps = MaterialMaps(
        normal=images.get("normal"),
        normal_scale=number(getattr(normal_info, "scale", None), 1.0, -1e3, 1e3),
        metallic_roughness=images.get("metallic_roughness"),
        metallic=number(pbr.metallicFactor, 1.0), roughness=number(pbr.roughnessFactor, 1.0),
        occlusion=images.get("occlusion"),
        occlusion_strength=number(getattr(occlusion_info, "strength", None), 1.0),
        emissive=images.get("emissive"), emissive_factor=emissive)
    tex_coord, transform = coords if refs else (0, None)
    return Look(images.get("base"), factor, mode, cutoff, sides, maps), tex_coord, transform


# --------------------------------------------------------------------------- animation


def _sample_channel(times_in: np.ndarray, values: np.ndarray, interp: str, t: np.ndarray,
                    rotation: bool) -> np.ndarray:
    """Evaluate one sampler (keys ``times_in`` (K,), outputs) at times ``t`` (T,)."""
    k = len(times_in)
    if interp == "CUBICSPLINE":
        values = values.reshape(k, 3, -1)
        v_in, v, v_out = values[:, 0], values[:, 1], values[:, 2]
    else:
        v = values
    if k == 1:
        out = np.repeat(v[:1], len(t), axis=0)
        return quat.normalize(out) if rotation else out
    i = np.clip(np.searchsorted(times_in, t, side="right") - 1, 0, k - 2)
    dt = times_in[i + 1] - times_in[i]
    a = np.clip((t - times_in[i]) / np.where(dt > 0, dt, 1.0), 0.0, 1.0)
    if interp == "STEP":
        out = np.where((a >= 1.0)[:, None], v[i + 1], v[i])
    elif interp == "CUBICSPLINE":
        a2, a3 = a * a, a * a * a
        h = [2 * a3 - 3 * a2 + 1, a3 - 2 * a2 + a, -2 * a3 + 3 * a2, a3 - a2]
        out = (h[0][:, None] * v[i] + (h[1] * dt)[:, None] * v_out[i]
               + h[2][:, None] * v[i + 1] + (h[3] * dt)[:, None] * v_in[i + 1])
    elif rotation:
        return quat.slerp(quat.normalize(v[i]), quat.normalize(v[i + 1]), a)
    else:
        out = v[i] * (1 - a)[:, None] + v[i + 1] * a[:, None]
    return quat.normalize(out) if rotation else out


_COMMON_RATES = (24.0, 25.0, 30.0, 48.0, 50.0, 60.0, 100.0, 120.0)
_MIN_IMPORT_FPS, _MAX_IMPORT_FPS = 24.0, 120.0


#: The longest animation read (frames at its rate): more is corrupt times, not motion.
_MAX_IMPORT_FRAMES = 1_000_000


def _frame_times(d: _Doc, inputs: list[np.ndarray], fps_hint: float | None):
    if any(len(x) > 1 and np.any(np.diff(x) <= 0) for x in inputs):
        raise d.fail("an animation's key times do not increase (glTF requires them to)")
    start = min(float(x[0]) for x in inputs)
    end = max(float(x[-1]) for x in inputs)
    if fps_hint:
        fps = float(fps_hint)
    else:
        keys = np.unique(np.concatenate(inputs))
        steps = np.diff(keys)
        if len(steps) == 0:
            fps = 30.0
        elif steps.max() - steps.min() <= 1e-3 * steps.mean() + 1e-5:
            fps = 1.0 / steps.mean()
        else:
            fps = 1.0 / max(steps.min(), 1e-6)
        # Key rates exported through float32 land near a common rate: snap to it.
        nice = min(_COMMON_RATES, key=lambda r: abs(fps - r))
        if abs(fps - nice) <= 2e-3 * nice:
            fps = nice
        # Sparse keys (RiggedFigure has two, 1.25 s apart) are resampled, losslessly for
        # linear keys, to a rate the runtime can blend with other clips.
        fps = min(max(fps, _MIN_IMPORT_FPS), _MAX_IMPORT_FPS)
    if not 0 < fps < 1e4 or (end - start) * fps > _MAX_IMPORT_FRAMES:
        raise d.fail(f"an animation spans {end - start:.6g} s at {fps:.6g} fps: more than "
                     f"{_MAX_IMPORT_FRAMES:,} frames (corrupt key times?)")
    count = int(round((end - start) * fps)) + 1
    return start, fps, start + np.arange(count) / fps


def _read_animation(d: _Doc, k: int, anim: gl.Animation, joint_nodes, node_parent,
                    nodes_local, skeleton: Skeleton, plain: bool, node_rotations=None) -> Clip | None:
    """One animation as a clip. ``node_rotations`` (J, 4): the joints' rotations in the
    nodes (what a joint no channel turns holds; the skeleton's rest rotations when
    None)."""
    name = anim.name or f"animation{k}"
    slot = {n: i for i, n in enumerate(joint_nodes)}
    channels, inputs = [], []
    for c in anim.channels:
        node = c.target.node
        if node is None or c.target.path not in ("rotation", "translation", "scale"):
            continue
        try:
            s = anim.samplers[c.sampler]
        except (IndexError, TypeError):
            raise d.fail(f"animation {name!r}: channel refers to missing sampler {c.sampler}") \
                from None
        t_in = d.accessor(s.input)[:, 0].astype(np.float64)
        if len(t_in) == 0 or np.any(np.diff(t_in) < 0):
            raise d.fail(f"animation {name!r}: sampler {c.sampler} has empty or decreasing times")
        out = d.accessor(s.output).astype(np.float64)
        interp = s.interpolation or "LINEAR"
        if interp not in ("LINEAR", "STEP", "CUBICSPLINE"):
            raise d.fail(f"animation {name!r}: unknown interpolation {interp!r}")
        channels.append((node, c.target.path, t_in, out, interp))
        inputs.append(t_in)
    if not channels:
        return None
    extras = anim.extras.get(EXTRAS_KEY, {}) if isinstance(anim.extras, dict) else {}
    start, fps, times = _frame_times(d, inputs, extras.get("fps"))
    n_t, n_j = len(times), skeleton.joint_count

    def evaluate(t_in, out, interp, rotation):
        if interp != "CUBICSPLINE" and len(t_in) == n_t and np.allclose(t_in, times, atol=1e-6):
            return quat.normalize(out) if rotation else out
        return _sample_channel(t_in, out, interp, times, rotation)

    if plain:
        held = skeleton.rest_rotation if node_rotations is None else node_rotations
        rot = np.broadcast_to(held, (n_t, n_j, 4)).copy()
        root = np.broadcast_to(skeleton.rest_translation[0], (n_t, 3)).copy()
        for node, path, t_in, out, interp in channels:
            j = slot.get(node)
            if j is None:
                continue
            if path == "rotation":
                rot[:, j] = evaluate(t_in, out, interp, True)
            elif path == "translation" and j == 0:
                root = evaluate(t_in, out, interp, False)
    else:
        local = np.broadcast_to(nodes_local, (n_t,) + nodes_local.shape).copy()
        trs = {}
        for node, path, t_in, out, interp in channels:
            trs.setdefault(node, {})[path] = evaluate(t_in, out, interp, path == "rotation")
        for node, paths in trs.items():
            base_t, base_r, base_s = quat.decompose_trs(nodes_local[node])
            local[:, node] = quat.compose_trs(
                paths.get("translation", np.broadcast_to(base_t, (n_t, 3))),
                paths.get("rotation", np.broadcast_to(base_r, (n_t, 4))),
                paths.get("scale", np.broadcast_to(base_s, (n_t, 3))))
        world = _world_matrices(d, node_parent, local)[:, joint_nodes]
        pos, r, _ = _rigid(world, f"animation {name!r}", d)
        trans, rot = _local_from_world(skeleton.parents, pos, r)
        root = trans[:, 0]
        drift = np.linalg.norm(trans[:, 1:] - skeleton.rest_translation[1:], axis=-1)
        if drift.size and drift.max() > 1e-3:
            j = int(np.argmax(drift.max(axis=0))) + 1
            warnings.warn(f"{d.name}: animation {name!r} moves joint {skeleton.names[j]!r} "
                          f"{drift.max() * 1000:.1f} mm off its rest offset; clips keep only "
                          f"the root's translation", GltfWarning, stacklevel=4)
    contacts = extras.get("contacts")
    if contacts is not None:
        contacts = np.asarray(contacts, bool)
        if contacts.shape != (n_t, 2):
            contacts = None
    return Clip(skeleton, fps, rot, root, name=name, contacts=contacts)
