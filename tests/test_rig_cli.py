"""``avatar rig``: a mesh in, a validated rigged GLB, report and preview out; a chair refused."""

import json

import numpy as np
import trimesh

from avatar_cli.main import main
from avatars import gltf
from motions.humanoid import CANONICAL_BONES


def test_rig_cesium_man_from_its_mesh(shared_data, tmp_path, capsys, gltf_validator):
    out, report, preview = tmp_path / "cesium.glb", tmp_path / "rig.json", tmp_path / "front.png"
    assert main(["rig", str(shared_data / "gltf" / "CesiumMan.glb"), "--front", "x", "-o", str(out),
                 "--report", str(report), "--preview", str(preview)]) == 0
    gltf_validator(out)
    avatar, _ = gltf.read(out)
    assert avatar.skeleton.names == tuple(b for b, _ in CANONICAL_BONES)
    rep = json.loads(report.read_text())
    assert rep["confidence"] >= 0.5 and set(rep["joints"]) >= {"hips", "leftHand", "rightFoot"}
    from PIL import Image

    img = np.asarray(Image.open(preview))
    assert img.shape[2] == 3 and img.std() > 10          # a rendered figure, not a blank frame
    assert "confidence" in capsys.readouterr().out


def test_rig_refuses_a_chair(tmp_path, capsys):
    parts = [trimesh.creation.box((0.5, 0.05, 0.5), transform=trimesh.transformations.translation_matrix(
        (0, 0.45, 0)))]
    parts += [trimesh.creation.box((0.05, 0.45, 0.05), transform=trimesh.transformations.translation_matrix(
        (x, 0.225, z))) for x in (-0.22, 0.22) for z in (-0.22, 0.22)]
    parts.append(trimesh.creation.box((0.5, 0.5, 0.05), transform=trimesh.transformations.translation_matrix(
        (0, 0.72, -0.22))))
    chair = tmp_path / "chair.ply"
    trimesh.util.concatenate(parts).export(chair)
    assert main(["rig", str(chair), "-o", str(tmp_path / "chair.glb")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("avatar: error:") and "confidence" in err[-1]
    assert not (tmp_path / "chair.glb").exists()


def test_rig_with_the_default_motions(shared_data, tmp_path, gltf_validator):
    # One command from a mesh to an animated character: the default set retargeted onto
    # the new rig and stored as the GLB's animations, with its foot-sliding figures.
    out, report = tmp_path / "figure.glb", tmp_path / "rig.json"
    assert main(["rig", str(shared_data / "gltf" / "RiggedFigure.glb"), "-o", str(out), "--motions",
                 "--report", str(report)]) == 0
    gltf_validator(out)
    avatar, clips = gltf.read(out)
    assert [c.name for c in clips] == ["idle", "walk", "run", "jump", "turn"]
    assert all(c.skeleton.names == avatar.skeleton.names and c.frame_count > 10 for c in clips)
    motions = json.loads(report.read_text())["motions"]
    assert set(motions["clips"]) == {"idle", "walk", "run", "jump", "turn"}
    # The retargeting's IK holds the planted feet: under a millimetre of sliding.
    assert max(max(c["sliding_after_mm"]) for c in motions["clips"].values()) < 1.0
