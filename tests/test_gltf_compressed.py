"""Compressed geometry as the wild has it: a character compressed with Draco by
glTF-Transform (Google's encoder) reads as its original within the encoder's
quantisation; meshopt-compressed files are refused by name; corrupt Draco data and a
missing decoder each get one clear message."""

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
    """``source`` compressed by glTF-Transform (tools/gltf-transform/compress.mjs)."""
    node = shutil.which("node")
    if node is None or not (TOOL / "node_modules" / "@gltf-transform" / "core").exists():
        pytest.fail(f"Node.js or glTF-Transform is missing: run make test (it runs npm ci in {TOOL})")
    done = subprocess.run([node, str(TOOL / "compress.mjs"), str(source), str(out), how],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return out


def _read(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gltf.GltfWarning)
        return gltf.read(path)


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


def test_meshopt_compression_is_refused_by_name(cesium, tmp_path):
    packed = _compress(cesium, tmp_path / "meshopt.glb", "meshopt")
    with pytest.raises(gltf.GltfError, match="EXT_meshopt_compression"):
        gltf.read(packed)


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
