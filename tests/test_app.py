"""The applications, headless: play and crowd record MP4 and PNG frames that show the
characters (pixels differ from the empty scene where they stand); a window without a
display says so in one line; the runtime benchmark reports its figures."""

from __future__ import annotations

import numpy as np
import pytest
from crowd_pixels import characters_seen, empty_frame, frames_of

from runtime import NoDisplayError
from runtime.app import AppError, bench_runtime, crowd, parse_size, play

SIZE = (320, 240)


def test_play_records_png_and_mp4(tmp_path, shared_data):
    glb = shared_data / "gltf" / "CesiumMan.glb"
    out = play(glb, clip="walk", record=tmp_path / "png", frames=6, size=SIZE)
    assert out["recorded"] == 6 and "walk" in out["clip"]
    frames = frames_of(tmp_path / "png")
    assert len(frames) == 6 and frames[0].shape == (SIZE[1], SIZE[0], 3)
    empty = empty_frame(out["camera"])
    assert characters_seen(frames[-1], empty, out["camera"], out["positions"], out["height"]) == 1
    diff = np.abs(frames[-1].astype(int) - empty.astype(int)).max(axis=2) > 24
    assert diff[30:].sum() > 1500                       # a character, not just the text line
    mp4 = play(glb, record=tmp_path / "cesium.mp4", frames=6, size=SIZE)      # its own animation
    import imageio.v2 as imageio

    video = [f for f in imageio.get_reader(str(tmp_path / "cesium.mp4"))]
    assert len(video) == 6 and video[0].shape == (SIZE[1], SIZE[0], 3)
    assert characters_seen(video[-1], empty_frame(mp4["camera"]), mp4["camera"], mp4["positions"],
                           mp4["height"]) == 1


def test_crowd_records_frames_that_show_the_crowd(tmp_path, monkeypatch):
    monkeypatch.setenv("AVATAR_LIBRARY", str(tmp_path / "no-library"))
    out = crowd(count=40, seed=3, record=tmp_path / "crowd.mp4", frames=5, size=SIZE)
    assert out["recorded"] == 5 and out["count"] == 40
    import imageio.v2 as imageio

    video = [f for f in imageio.get_reader(str(tmp_path / "crowd.mp4"))]
    assert len(video) == 5 and video[0].shape == (SIZE[1], SIZE[0], 3)
    out = crowd(count=40, seed=3, record=tmp_path / "frames", frames=5, size=SIZE)
    frames = frames_of(tmp_path / "frames")
    assert len(frames) == 5
    cam = out["camera"]
    px, depth = cam.project(out["positions"])
    inside = ((px[:, 0] > 4) & (px[:, 0] < SIZE[0] - 4) & (px[:, 1] > 24) & (px[:, 1] < SIZE[1] - 4)
              & (depth > 0)).sum()
    seen = characters_seen(frames[-1], empty_frame(cam), cam, out["positions"], 1.7)
    assert inside >= 10 and seen >= 0.8 * inside


def test_crowd_with_a_library_and_guests(tmp_path, shared_data):
    from avatars.library import Library
    from capture.subjects import HumanShape, MeshingSettings, parametric_human

    lib = Library.open(tmp_path / "lib", create=True)
    lib.add_subject("dee")
    lib.add_capture("dee", parametric_human(HumanShape(height=1.7), MeshingSettings(voxel=0.03)).to_avatar(),
                    "2026-03-01T09:00:00+00:00")
    out = crowd(library=tmp_path / "lib", count=12, frames=3, record=tmp_path / "f", size=SIZE,
                gltf=[shared_data / "gltf" / "CesiumMan.glb"])
    assert out["kinds"] == 2 and out["count"] == 13 and out["recorded"] == 3


def test_window_without_display(monkeypatch, shared_data):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(NoDisplayError) as err:
        play(shared_data / "gltf" / "CesiumMan.glb", window=True)
    msg = str(err.value)
    assert "\n" not in msg and "--record" in msg
    with pytest.raises(NoDisplayError, match="--record"):
        crowd(count=5, window=True)


def test_bad_requests(tmp_path):
    with pytest.raises(AppError, match="WIDTHxHEIGHT"):
        parse_size("big")
    with pytest.raises(FileNotFoundError):
        play(tmp_path / "missing.glb")
    with pytest.raises(AppError, match="even"):
        crowd(count=3, record=tmp_path / "odd.mp4", frames=2, size=(321, 240))


def test_bench_runtime_reports(capsys):
    res = bench_runtime(60, json=True, frames=4, near=20, size=SIZE)
    assert {"count", "update_ms", "frame_ms", "renderer"} <= set(res)
    assert res["count"] == 60 and res["update_ms"] > 0 and res["frame_ms"] > 0
    assert isinstance(res["renderer"], str) and res["renderer"]
    import json

    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["count"] == 60


def test_cli_play_crowd_and_bench(tmp_path, capsys):
    """The command line wires play / crowd / bench runtime (built-in mannequins when
    there is no library)."""
    import json

    from avatar_cli.main import main
    from avatars import gltf
    from runtime import mannequin_avatar

    glb = gltf.write(tmp_path / "m.glb", mannequin_avatar())
    assert main(["play", str(glb), "--clip", "walk", "--record", str(tmp_path / "p.mp4"),
                 "--frames", "6", "--size", "160x128"]) == 0
    assert (tmp_path / "p.mp4").stat().st_size > 0
    assert main(["crowd", "--count", "12", "--record", str(tmp_path / "frames"), "--frames", "3",
                 "--size", "160x128", "--library", str(tmp_path / "nolib")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["bench", "runtime", "--count", "20", "--frames", "3", "--near", "5", "--size",
                 "160x128", "--json"]) == 0
    row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert row["count"] == 20 and {"update_ms", "frame_ms", "renderer"} <= set(row)


def test_cli_crowd_walks_with_a_stored_clip(tmp_path, shared_data, monkeypatch, capsys):
    from avatar_cli.main import main

    monkeypatch.setenv("AVATAR_LIBRARY", str(tmp_path / "no-library"))
    monkeypatch.setenv("AVATAR_MOTIONS", str(tmp_path / "motions"))
    walk = shared_data / "bvh" / "cmu" / "cmu_02_walk.bvh"
    assert main(["motions", "import", str(walk), "--scale", "0.056444", "--name", "walk02",
                 "--trim", "0.5:2.5", "--loop"]) == 0
    assert main(["crowd", "--count", "6", "--frames", "3", "--record", str(tmp_path / "f"),
                 "--size", "160x120", "--motion", "walk=walk02"]) == 0
    assert len(frames_of(tmp_path / "f")) == 3
    capsys.readouterr()
    assert main(["crowd", "--count", "2", "--frames", "1", "--record", str(tmp_path / "g"),
                 "--motion", "walk"]) == 2
    assert "expected SLOT=CLIP" in capsys.readouterr().err
    assert main(["motions", "import", str(walk), "--scale", "0.056444", "--name", "raw"]) == 0
    assert main(["crowd", "--count", "2", "--frames", "1", "--record", str(tmp_path / "g"),
                 "--motion", "walk=raw"]) == 2
    assert "not one cycle" in capsys.readouterr().err


def test_play_an_imported_take_on_a_character(tmp_path, shared_data, monkeypatch, capsys):
    from avatar_cli.main import main
    from motions import bvh

    monkeypatch.setenv("AVATAR_MOTIONS", str(tmp_path / "motions"))
    walk = shared_data / "bvh" / "cmu" / "cmu_02_walk.bvh"
    cesium = shared_data / "gltf" / "CesiumMan.glb"
    assert main(["motions", "import", str(walk), "--scale", "0.056444", "--name", "walk02",
                 "--trim", "0.5:2.5", "--loop"]) == 0
    assert main(["play", str(cesium), "--motion", "walk02", "--frames", "4", "--record",
                 str(tmp_path / "p"), "--size", "160x120"]) == 0
    assert len(frames_of(tmp_path / "p")) == 4
    out = play(cesium, motion=bvh.read(walk, scale=0.056444), frames=2, record=tmp_path / "q", size=(160, 120))
    assert out["recorded"] == 2 and out["clip"] == "cmu_02_walk"          # not the file's own clip
    with pytest.raises(AppError, match="not both"):
        play(cesium, clip="walk", motion=bvh.read(walk, scale=0.056444), frames=1, record=tmp_path / "r")


def test_play_and_bench_with_dual_quaternion_skinning(tmp_path, shared_data, capsys):
    """``--skinning dq`` reaches the renderer: the same frame of CesiumMan's walk shows
    the character, differs from linear blending where joints bend, and agrees elsewhere."""
    import json

    from avatar_cli.main import main

    glb = shared_data / "gltf" / "CesiumMan.glb"
    for method in ("linear", "dq"):
        assert main(["play", str(glb), "--record", str(tmp_path / method), "--frames", "4",
                     "--size", "320x240", "--skinning", method]) == 0
    lin, dq = frames_of(tmp_path / "linear")[-1], frames_of(tmp_path / "dq")[-1]
    out = play(glb, record=tmp_path / "again", frames=4, size=SIZE)
    empty = empty_frame(out["camera"])
    assert characters_seen(dq, empty, out["camera"], out["positions"], out["height"]) == 1
    body = [np.abs(f.astype(int) - empty.astype(int)).max(axis=2)[30:] > 24 for f in (lin, dq)]
    changed = np.abs(lin.astype(int) - dq.astype(int)).max(axis=2)[30:] > 24
    assert changed.sum() > 0
    assert changed.sum() < 0.2 * (body[0] | body[1]).sum()
    assert main(["bench", "runtime", "--count", "10", "--frames", "2", "--near", "3", "--size", "160x128",
                 "--json", "--skinning", "dq"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["skinning"] == "dual_quaternion"
