"""``avatar motions list|import|retarget`` on the real data."""

import json

import pytest

from avatar_cli.main import main
from avatars import gltf

CMU = 0.056444  # CMU ASF length unit in metres


def test_import_list_and_retarget_onto_cesium_man(shared_data, tmp_path, capsys, gltf_validator,
                                                  monkeypatch):
    monkeypatch.setenv("AVATAR_MOTIONS", str(tmp_path / "motions"))
    walk = shared_data / "bvh" / "cmu" / "cmu_131_01_start_walk_stop.bvh"
    assert main(["motions", "import", str(walk), "--name", "startstop", "--scale", str(CMU)]) == 0
    assert "994 frames at 120 fps" in capsys.readouterr().out
    assert main(["motions", "list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    names = [r["name"] for r in rows]
    assert names[:5] == ["idle", "walk", "run", "jump", "turn"] and "startstop" in names
    stored = next(r for r in rows if r["name"] == "startstop")
    assert stored["frames"] == 994 and stored["fps"] == 120

    out, report = tmp_path / "cesium-walk.glb", tmp_path / "report.json"
    cesium = shared_data / "gltf" / "CesiumMan.glb"
    assert main(["motions", "retarget", "startstop", "--onto", str(cesium), "-o", str(out),
                 "--report", str(report)]) == 0
    gltf_validator(out)
    avatar, clips = gltf.read(out)
    assert avatar.mesh.vertex_count == 3273 and len(clips) == 1
    assert clips[0].frame_count == 994
    rep = json.loads(report.read_text())["clips"][0]
    assert max(rep["sliding_after_mm"]) <= 5.0
    assert rep["direction_error_mean_deg"] <= 2.0
    assert {"sliding_before_mm", "timings", "direction_error_max_deg"} <= set(rep)


def test_retarget_without_ik_and_from_a_file(shared_data, tmp_path, capsys):
    out = tmp_path / "figure.glb"
    src = shared_data / "deepmimic" / "humanoid3d_run.txt"
    assert main(["motions", "retarget", str(src), "--onto",
                 str(shared_data / "gltf" / "RiggedFigure.glb"), "-o", str(out), "--no-ik"]) == 0
    assert "before IK" in capsys.readouterr().out
    assert len(gltf.read(out)[1]) == 1


@pytest.mark.parametrize("args,needle", [
    (["motions", "retarget", "nope", "--onto", "{x}", "-o", "{tmp}/o.glb"], "motion 'nope'"),
    (["motions", "import", "{tmp}/missing.bvh", "--name", "m"], "does not exist"),
    (["motions", "import", "{bvh}", "--name", "Bad/Name"], "must match"),
])
def test_motions_bad_input_exit_2(shared_data, tmp_path, capsys, monkeypatch, args, needle):
    monkeypatch.setenv("AVATAR_MOTIONS", str(tmp_path / "motions"))
    fill = {"tmp": tmp_path, "x": shared_data / "gltf" / "CesiumMan.glb",
            "bvh": shared_data / "bvh" / "cmu" / "cmu_02_walk.bvh"}
    assert main([a.format(**fill) for a in args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


def test_import_edits_a_take_and_a_stored_clip(shared_data, tmp_path, capsys, monkeypatch):
    from motions.ops import loop_seam_report
    from motions.store import MotionStore

    monkeypatch.setenv("AVATAR_MOTIONS", str(tmp_path / "motions"))
    store = MotionStore(tmp_path / "motions")
    walk = shared_data / "bvh" / "cmu" / "cmu_02_walk.bvh"
    assert main(["motions", "import", str(walk), "--scale", str(CMU), "--name", "walk02",
                 "--trim", "0.5:2.5", "--loop", "--in-place"]) == 0
    out = capsys.readouterr().out
    assert "looped: seam 38.9 -> 0.00 degrees" in out and "m of travel removed" in out
    clip = store.load("walk02")
    assert loop_seam_report(clip).pop.max() < 1e-6
    assert abs(clip.root_translation[:, [0, 2]] - clip.root_translation[0, [0, 2]]).max() == 0.0
    # A stored clip's name is a source too: a mirrored copy.
    assert main(["motions", "import", "walk02", "--name", "walk02-m", "--mirror"]) == 0
    assert "mirrored" in capsys.readouterr().out
    assert store.load("walk02-m").frame_count == clip.frame_count
    # Nothing is written when the edit does not fit or the name is taken.
    before = sorted(p.name for p in (tmp_path / "motions").iterdir())
    assert main(["motions", "import", str(walk), "--scale", str(CMU), "--name", "late",
                 "--trim", "5:"]) == 2
    assert "beyond the clip's last frame" in capsys.readouterr().err
    assert main(["motions", "import", "walk02", "--name", "walk02-m"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["motions", "import", "walk02", "--name", "x", "--trim", "2"]) == 2
    assert "START:END" in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "motions").iterdir()) == before


def test_export_a_clip_as_vrm_animation(shared_data, tmp_path, capsys, monkeypatch, gltf_validator):
    import pygltflib

    from motions import canonical_skeleton

    monkeypatch.setenv("AVATAR_MOTIONS", str(tmp_path / "motions"))
    walk = shared_data / "bvh" / "cmu" / "cmu_02_walk.bvh"
    assert main(["motions", "import", str(walk), "--scale", str(CMU), "--name", "walk02",
                 "--trim", "0.5:2.5", "--loop"]) == 0
    for source in ("walk02", "run"):
        out = tmp_path / f"{source}.vrma"
        assert main(["motions", "export", source, str(out)]) == 0
        assert "as VRM Animation" in capsys.readouterr().out
        gltf_validator(out)
        doc = pygltflib.GLTF2.load_binary(str(out))
        bones = doc.extensions["VRMC_vrm_animation"]["humanoid"]["humanBones"]
        assert doc.extensions["VRMC_vrm_animation"]["specVersion"] == "1.0"
        assert set(bones) == set(canonical_skeleton().names) and not doc.meshes
        assert all(n.rotation is None for n in doc.nodes)        # rest rotations: none (T-pose)
        (anim,) = doc.animations
        paths = sorted((c.target.path, doc.nodes[c.target.node].name) for c in anim.channels)
        assert ("translation", "hips") in paths and sum(p == "translation" for p, _ in paths) == 1
    assert main(["motions", "export", "walk02", str(tmp_path / "w.glb")]) == 2
    assert ".vrma (VRM Animation) or .bvh" in capsys.readouterr().err
    # A .vrma is a motion source like any other: stored, and retargeted onto a character.
    assert main(["motions", "import", str(tmp_path / "run.vrma"), "--name", "run-vrma"]) == 0
    out = tmp_path / "cesium-run.glb"
    assert main(["motions", "retarget", "run-vrma", "--onto", str(shared_data / "gltf" / "CesiumMan.glb"),
                 "-o", str(out)]) == 0
    gltf_validator(out)


def test_export_bvh_on_the_canonical_humanoid_and_on_a_characters_skeleton(tmp_path, capsys, monkeypatch):
    import numpy as np

    from avatars.animation import retarget_onto
    from motions import bvh, forward_kinematics
    from motions.defaults import default_clips
    from runtime.population import mannequin_avatar

    monkeypatch.setenv("AVATAR_MOTIONS", str(tmp_path / "motions"))

    def positions(clip):
        return forward_kinematics(clip.skeleton, clip.rotations, clip.root_translation)[..., :3, 3]

    # The canonical humanoid, in centimetres: read back, every joint of every frame where
    # it was (to the printed precision, 1e-6 cm).
    walk = default_clips(progress=False)["walk"]
    out = tmp_path / "walk.bvh"
    assert main(["motions", "export", "walk", str(out)]) == 0
    assert "as BVH on the canonical humanoid" in capsys.readouterr().out
    back = bvh.read(out, scale=0.01)
    assert back.skeleton.names == walk.skeleton.names and back.frame_count == walk.frame_count
    assert np.abs(positions(back) - positions(walk)).max() < 1e-5            # metres: 0.01 mm
    assert abs(bvh.read_raw(out).joints[1].offset[1] / walk.skeleton.rest_translation[1, 1] - 100) < 1e-6
    # Onto a character: its own joints and offsets, the retargeted motion, bone tips as
    # End Sites (head, hands, feet or toes), in metres this time.
    avatar = mannequin_avatar(1.8)
    glb = gltf.write(tmp_path / "m.glb", avatar)
    out = tmp_path / "m-run.bvh"
    assert main(["motions", "export", "run", str(out), "--onto", str(glb), "--units", "m"]) == 0
    assert "m.glb's skeleton" in capsys.readouterr().out
    raw = bvh.read_raw(out)
    back = bvh.read(out)
    expected = retarget_onto([default_clips(progress=False)["run"]], gltf.read(glb)[0]).clips[0]
    assert back.skeleton.names == avatar.skeleton.names
    assert np.allclose(back.skeleton.rest_translation, avatar.skeleton.rest_translation, atol=1e-6)
    assert np.abs(positions(back) - positions(expected)).max() < 1e-5
    tips = {j.name: np.linalg.norm(j.end_sites[0]) for j in raw.joints if j.end_sites}
    leaves = {avatar.skeleton.names[k] for k, kids in enumerate(avatar.skeleton.children) if not kids}
    assert set(tips) == leaves
    head = next(n for n in tips if "head" in n.lower())
    assert 0.1 < tips[head] < 0.35, tips                                     # crown above the head joint
    assert all(0.02 < t < 0.35 for t in tips.values()), tips
    # Refused, with a reason: a format not offered, --onto for VRM Animation.
    assert main(["motions", "export", "walk", str(tmp_path / "w.fbx")]) == 2
    assert ".vrma (VRM Animation) or .bvh" in capsys.readouterr().err
    assert main(["motions", "export", "walk", str(tmp_path / "w.vrma"), "--onto", str(glb)]) == 2
    assert "--onto applies to .bvh" in capsys.readouterr().err
    assert not (tmp_path / "w.fbx").exists() and not (tmp_path / "w.vrma").exists()
