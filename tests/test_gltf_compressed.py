"""Compressed geometry as the wild has it: a character compressed with Draco by
glTF-Transform (Google's encoder), with meshopt by glTF-Transform (lossless) and by
gltfpack (quantised, with the octahedral, quaternion and exponential filters) reads as
its original within the encoders' quantisation; corrupt data and a missing decoder each
get one clear message."""

from __future__ import annotations

import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pygltflib as gl
import pytest
from scipy.spatial import cKDTree

from avatars import gltf

TOOL = Path(__file__).resolve().parent.parent / "tools" / "gltf-transform"


def _compress(source: Path, out: Path, how: str) -> Path:
    """``source`` compressed by glTF-Transform (tools/gltf-transform/compress.mjs: "draco"
    or "meshopt") or by gltfpack ("gltfpack": ``-cc``, quantised and filtered meshopt)."""
    node = shutil.which("node")
    if node is None or not (TOOL / "node_modules" / "@gltf-transform" / "core").exists():
        pytest.fail(f"Node.js or glTF-Transform is missing: run make test (it runs npm ci in {TOOL})")
    if how == "gltfpack":
        command = [node, str(TOOL / "node_modules" / "gltfpack" / "cli.js"), "-i", str(source), "-o", str(out),
                   "-cc"]
    else:
        command = [node, str(TOOL / "compress.mjs"), str(source), str(out), how]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return out


def _read(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gltf.GltfWarning)
        return gltf.read(path)


def _same_triangles(a, b, tolerance_mm: float) -> None:
    """Every triangle of mesh ``b`` lies on one of ``a`` and back, corners in order (a
    triangle may start at any corner; the winding counts): each triangle's nine corner
    coordinates against the nearest of the other mesh's triangles in any rotation."""
    def corners(mesh, rotations=(0,)):
        tri = mesh.vertices[mesh.faces].astype(np.float64) * 1000.0
        return np.concatenate([np.roll(tri, -r, axis=1).reshape(len(tri), 9) for r in rotations])

    for x, y in ((a, b), (b, a)):
        gap, _ = cKDTree(corners(y, (0, 1, 2))).query(corners(x))
        assert gap.max() < tolerance_mm * 3, gap.max()


@pytest.fixture(scope="module")
def cesium(shared_data):
    path = shared_data / "gltf" / "CesiumMan.glb"
    if not path.exists():
        pytest.skip(f"{path} is absent")
    return path


def test_a_draco_compressed_character_reads_as_its_original(cesium, tmp_path, gltf_validator):
    packed = _compress(cesium, tmp_path / "draco.glb", "draco")
    assert "KHR_draco_mesh_compression" in (gl.GLTF2().load(str(packed)).extensionsRequired or [])
    assert packed.stat().st_size < 0.7 * cesium.stat().st_size
    (a, clips_a), (b, clips_b) = _read(cesium), _read(packed)
    assert b.skeleton.names == a.skeleton.names
    assert np.allclose(b.skeleton.rest_global, a.skeleton.rest_global, atol=1e-6)
    # Draco reorders (and at seams duplicates) vertices: each decoded vertex is matched
    # to the original vertex nearest in position and texture coordinates together.
    mm, um = a.mesh.vertices * 1000.0, a.mesh.uv * 1000.0
    _, k = cKDTree(np.c_[mm, um]).query(np.c_[b.mesh.vertices * 1000.0, b.mesh.uv * 1000.0])
    position = np.linalg.norm(b.mesh.vertices - a.mesh.vertices[k], axis=1) * 1000.0
    # 14-bit positions over CesiumMan's 1.5 m: steps of 0.09 mm.
    assert position.max() < 0.1, position.max()
    assert np.abs(b.mesh.uv - a.mesh.uv[k]).max() < 2.0 / 4096          # 12-bit coordinates
    normal = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", b.mesh.vertex_normals,
                                                    a.mesh.vertex_normals[k]), -1, 1)))
    assert np.percentile(normal, 99) < 1.0, np.percentile(normal, 99)     # 10-bit normals
    # Skinning: the same joints, weights within the 12-bit steps.
    def dense(mesh, rows):
        w = np.zeros((len(rows), mesh.joint_count))
        np.add.at(w, (np.arange(len(rows))[:, None], mesh.joints[rows].astype(int)), mesh.weights[rows])
        return w

    assert np.abs(dense(b.mesh, np.arange(b.mesh.vertex_count)) - dense(a.mesh, k)).max() < 2e-3
    # Triangles: the same surface, the same texture, the same animation.
    assert b.mesh.face_count == a.mesh.face_count and np.array_equal(b.mesh.texture, a.mesh.texture)
    _same_triangles(a.mesh, b.mesh, 0.1)
    assert len(clips_b) == len(clips_a) == 1
    assert np.allclose(clips_b[0].rotations, clips_a[0].rotations, atol=1e-6)
    # What we write from it is plain glTF that validates.
    gltf_validator(gltf.write(tmp_path / "again.glb", b, clips_b))


def test_a_draco_compressed_character_is_inspected_and_rigged(cesium, tmp_path, capsys):
    from avatar_cli.main import main

    packed = _compress(cesium, tmp_path / "draco.glb", "draco")
    from motions.humanoid import CANONICAL_BONES

    assert main(["inspect", str(packed)]) == 0
    said = capsys.readouterr().out
    assert "4672 faces, 19 joints" in said and "a 1024x1024 texture" in said
    out = tmp_path / "rigged.glb"
    assert main(["rig", str(packed), "--front", "x", "-o", str(out)]) == 0
    assert gltf.read(out)[0].skeleton.names == tuple(b for b, _ in CANONICAL_BONES)


@pytest.mark.parametrize("how", ["meshopt", "gltfpack"])
def test_a_meshopt_compressed_character_reads_as_its_original(cesium, tmp_path, how, gltf_validator):
    """glTF-Transform's meshopt keeps the attributes' types (lossless); gltfpack -cc
    quantises positions, normals, texture coordinates and animation, filters them
    (octahedral normals, quaternion rotations, exponential) and resamples the animation
    at 30 fps."""
    packed = _compress(cesium, tmp_path / f"{how}.glb", how)
    doc = gl.GLTF2().load(str(packed))
    assert "EXT_meshopt_compression" in (doc.extensionsRequired or [])
    filters = {(v.extensions or {}).get("EXT_meshopt_compression", {}).get("filter") for v in doc.bufferViews}
    if how == "gltfpack":
        assert {"OCTAHEDRAL", "QUATERNION", "EXPONENTIAL"} <= filters
    (a, clips_a), (b, clips_b) = _read(cesium), _read(packed)
    _, k = cKDTree(np.c_[a.mesh.vertices * 1000.0, a.mesh.uv * 1000.0]).query(
        np.c_[b.mesh.vertices * 1000.0, b.mesh.uv * 1000.0])
    position = np.linalg.norm(b.mesh.vertices - a.mesh.vertices[k], axis=1).max() * 1000.0
    normal = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", b.mesh.vertex_normals,
                                                    a.mesh.vertex_normals[k]), -1, 1)))
    # Measured: lossless 0.0002 mm; gltfpack 0.05 mm, normals 0.8 degrees (p99).
    lossless = how == "meshopt"
    assert position < (1e-3 if lossless else 0.1), position
    if lossless:
        assert np.abs(b.mesh.vertex_normals - a.mesh.vertex_normals[k]).max() < 1e-5
    assert np.percentile(normal, 99) < 1.5, np.percentile(normal, 99)
    assert np.abs(b.mesh.uv - a.mesh.uv[k]).max() < (1e-6 if lossless else 3e-4)
    if lossless:
        assert b.mesh.vertex_count == a.mesh.vertex_count and np.array_equal(b.mesh.joints, a.mesh.joints)
        assert np.array_equal(np.sort(b.mesh.faces, axis=1), np.sort(a.mesh.faces, axis=1))
    assert b.mesh.face_count == a.mesh.face_count
    _same_triangles(a.mesh, b.mesh, 0.1)
    assert np.allclose(b.skeleton.rest_global, a.skeleton.rest_global, atol=1e-6)
    # The animation poses the skeleton alike at times that are keys of both rates.
    from motions import forward_kinematics

    for t in (1 / 3, 1.0, 1.5):
        ra, pa = clips_a[0].sample([t])
        rb, pb = clips_b[0].sample([t])
        joints_a = forward_kinematics(a.skeleton, ra, pa)[..., :3, 3]
        joints_b = forward_kinematics(b.skeleton, rb, pb)[..., :3, 3]
        assert np.abs(joints_a - joints_b).max() < 1e-3, (t, np.abs(joints_a - joints_b).max())
    gltf_validator(gltf.write(tmp_path / "again.glb", b, clips_b))


def test_corrupt_meshopt_data_is_refused_with_one_message(cesium, tmp_path):
    packed = _compress(cesium, tmp_path / "meshopt.glb", "meshopt")
    doc = gl.GLTF2().load(str(packed))
    index = doc.meshes[0].primitives[0].indices
    ext = doc.bufferViews[doc.accessors[index].bufferView].extensions["EXT_meshopt_compression"]
    blob = bytearray(doc.binary_blob())
    blob[ext["byteOffset"]] = 0x00          # the index codec's header byte
    doc.set_binary_blob(bytes(blob))
    doc.save_binary(str(tmp_path / "corrupt.glb"))
    with pytest.raises(gltf.GltfError, match=r"corrupt.glb: bufferView \d+: the meshopt data cannot be decoded"):
        _read(tmp_path / "corrupt.glb")


def test_a_missing_meshopt_decoder_is_named(cesium, tmp_path, monkeypatch):
    packed = _compress(cesium, tmp_path / "meshopt.glb", "meshopt")
    monkeypatch.setitem(sys.modules, "meshoptimizer", None)
    with pytest.raises(gltf.GltfError, match=r"meshopt-compressed and meshoptimizer is not installed"):
        _read(packed)


def test_corrupt_draco_data_is_refused_with_one_message(cesium, tmp_path):
    packed = _compress(cesium, tmp_path / "draco.glb", "draco")
    doc = gl.GLTF2().load(str(packed))
    view = doc.bufferViews[doc.meshes[0].primitives[0].extensions["KHR_draco_mesh_compression"]["bufferView"]]
    blob = bytearray(doc.binary_blob())
    start = (view.byteOffset or 0) + 16
    blob[start:start + 64] = bytes(64)          # the connectivity's first bytes zeroed
    doc.set_binary_blob(bytes(blob))
    doc.save_binary(str(tmp_path / "corrupt.glb"))
    with pytest.raises(gltf.GltfError, match="corrupt.glb: mesh primitive 0: the Draco data"):
        _read(tmp_path / "corrupt.glb")


def test_a_missing_draco_decoder_is_named(cesium, tmp_path, monkeypatch):
    packed = _compress(cesium, tmp_path / "draco.glb", "draco")
    monkeypatch.setitem(sys.modules, "DracoPy", None)          # import DracoPy now fails
    with pytest.raises(gltf.GltfError, match=r"Draco-compressed and DracoPy is not installed \(pip install"):
        _read(packed)


def test_a_static_body_packed_by_gltfpack_rigs_as_its_original(shared_data, tmp_path):
    """The MakeHuman body as a static GLB (no rig), packed by gltfpack -cc (quantised
    positions: 14 bits over 1.7 m, about 0.1 mm; meshopt), is read with the file's node
    transforms (gltfpack's dequantising node) and rigs as the original does: the true
    joints within the issue's bound, and within 5 mm of the original's own rig."""
    import trimesh

    from capture.rigging import makehuman_truth as mt
    from capture.rigging import rig_mesh
    from capture.rigging.rig import load_mesh

    root = shared_data / "makehuman"
    if not (root / "base.obj").is_file():
        pytest.skip(f"MakeHuman data not found in {root}")
    body = mt.truth_body(root=root)
    trimesh.Trimesh(body.vertices, body.faces, process=False).export(tmp_path / "body.glb")
    packed = _compress(tmp_path / "body.glb", tmp_path / "packed.glb", "gltfpack")
    doc = gl.GLTF2().load(str(packed))
    assert "KHR_mesh_quantization" in doc.extensionsRequired and "EXT_meshopt_compression" in doc.extensionsRequired
    loaded = load_mesh(packed)
    gap, _ = cKDTree(body.vertices).query(loaded.vertices)
    assert gap.max() < 2e-4, gap.max()
    ours, _ = rig_mesh(packed)
    theirs, _ = rig_mesh(body.vertices, body.faces)
    a = dict(zip(ours.skeleton.names, ours.skeleton.rest_positions))
    b = dict(zip(theirs.skeleton.names, theirs.skeleton.rest_positions))
    # Measured: 2.0 mm at most (the voxel grid follows the bounds, moved 0.1 mm).
    assert max(np.linalg.norm(a[k] - b[k]) for k in a) < 5e-3
    errors = [np.linalg.norm(a[k] - p) for k, p in body.joints.items()]
    assert np.mean(errors) <= 0.015 and np.max(errors) <= 0.04


@pytest.fixture(scope="module")
def person():
    """The parametric human rigged, with its vertex colours (a capture's content)."""
    from dataclasses import replace

    from avatars import Avatar
    from capture.rigging import rig_mesh
    from capture.subjects import HumanShape, MeshingSettings, parametric_human

    human = parametric_human(HumanShape(), MeshingSettings(voxel=0.01))
    avatar, _ = rig_mesh(human.vertices, human.faces)
    return Avatar(replace(avatar.mesh, colors=human.colors), avatar.skeleton, avatar.meta)


def test_we_write_meshopt_that_reads_back_exactly(person, tmp_path):
    """Our meshopt files (lossless: no quantisation, no filters, the vertex order kept):
    every vertex attribute reads back bit for bit, every triangle with its winding (the
    codec may start it at another corner), the clips exactly; another decoder
    (glTF-Transform's, zeux's JavaScript one) reads them too; the file is well under half
    the size."""
    from avatars.animation import motion_set_onto

    clips, _ = motion_set_onto(person)
    plain = gltf.write(tmp_path / "plain.glb", person, clips)
    packed = gltf.write(tmp_path / "packed.glb", person, clips, compress="meshopt")
    doc = gl.GLTF2().load(str(plain))
    assert "EXT_meshopt_compression" not in (doc.extensionsUsed or [])
    # Measured: 0.42 of the size for this person with its five clips (0.38 for a
    # 222K-vertex scan's mesh: 19.6 -> 7.5 MB).
    assert packed.stat().st_size < 0.5 * plain.stat().st_size, (packed.stat().st_size, plain.stat().st_size)
    a, clips_a = gltf.read(plain)
    b, clips_b = gltf.read(packed)
    for name in ("vertices", "normals", "joints", "weights", "colors", "inverse_bind"):
        assert np.array_equal(getattr(a.mesh, name), getattr(b.mesh, name)), name
    rotations = [np.roll(a.mesh.faces, -r, axis=1) for r in range(3)]
    keys = {tuple(row) for r in rotations for row in r}
    assert all(tuple(row) in keys for row in b.mesh.faces)
    assert len({tuple(np.roll(row, -int(np.argmin(row)))) for row in b.mesh.faces}) == a.mesh.face_count
    for x, y in zip(clips_a, clips_b):
        assert x.name == y.name and np.array_equal(x.rotations, y.rotations)
    split = gltf.write(tmp_path / "split.gltf", person, compress="meshopt")     # .gltf + .bin
    assert np.array_equal(gltf.read(split)[0].mesh.colors, a.mesh.colors)
    again = _compress(packed, tmp_path / "again.glb", "draco")       # glTF-Transform decodes it
    c, _ = _read(again)
    assert c.mesh.face_count == a.mesh.face_count


def test_three_js_draws_our_meshopt_file_as_the_plain_one(person, tmp_path):
    import threejs
    from gl_fixture import front_camera
    from threejs import compare

    if threejs.missing():
        pytest.fail(f"{threejs.missing()}: run make test")
    plain = gltf.write(tmp_path / "plain.glb", person)
    packed = gltf.write(tmp_path / "packed.glb", person, compress="meshopt")
    camera = front_camera(center=(0.0, 0.95, 0.0), distance=2.6, size=(240, 320))
    a, b = threejs.render(plain, camera), threejs.render(packed, camera)
    overlap, diff = compare(a, a[..., 3] > 0, b, b[..., 3] > 0)
    assert (a[..., 3] > 0).mean() > 0.05 and overlap == 1.0 and diff.max() == 0, (overlap, diff.max())


def test_bad_compression_requests_are_refused(person, tmp_path, monkeypatch):
    from avatar_cli.main import main

    with pytest.raises(gltf.GltfError, match="compress: expected one of"):
        gltf.write(tmp_path / "x.glb", person, compress="zip")
    monkeypatch.setitem(sys.modules, "meshoptimizer", None)
    with pytest.raises(gltf.GltfError, match=r"writing meshopt-compressed files needs meshoptimizer"):
        gltf.write(tmp_path / "x.glb", person, compress="meshopt")
    assert not (tmp_path / "x.glb").exists()
    monkeypatch.undo()
    mesh = tmp_path / "body.ply"
    person.mesh.to_trimesh().export(mesh)
    assert main(["rig", str(mesh), "-o", str(tmp_path / "body.vrm"), "--compress", "meshopt"]) == 2


@pytest.mark.parametrize("how", [None, "draco", "gltfpack"])
def test_corrupt_bytes_give_one_clear_error_or_a_mesh(cesium, tmp_path, how):
    """Bytes of the binary chunk overwritten at random (50 files, 1-20 bytes each: the
    geometry, its compressed streams, the skin, the animation): each file either reads
    (a changed value can be a valid one) or fails with a GltfError naming it, never
    another exception (before: scipy's on a degenerate joint frame, an unbounded
    allocation for corrupt key times, faces or weights rejected without the file's
    name)."""
    import struct

    path = cesium if how is None else _compress(cesium, tmp_path / f"{how}.glb", how)
    data = path.read_bytes()
    start = 20 + struct.unpack_from("<I", data, 12)[0] + 8
    size = len(data) - start
    rng = np.random.default_rng(11)
    failed = 0
    for _ in range(50):
        b = bytearray(data)
        for _ in range(int(rng.integers(1, 21))):
            b[start + int(rng.integers(0, size // 2))] = int(rng.integers(0, 256))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")       # ours, and Pillow's on a damaged image
                gltf.read_bytes(bytes(b), "corrupt.glb")
        except gltf.GltfError as exc:
            assert str(exc).startswith("corrupt.glb: "), exc
            failed += 1
    assert failed > 0
