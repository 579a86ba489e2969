"""The ``avatar`` command: exact JSON of inspect, library commands, clean errors."""

import json
import subprocess
import sys

import numpy as np
import pytest

from avatar_cli.main import main
from avatars import gltf
from avatars.library import Library
from avatars.synthetic import bend_clip_rotations, tube_avatar
from motions import Clip


def run(*args, env=None, cwd=None):
    """The command in a fresh process, as a user runs it."""
    return subprocess.run([sys.executable, "-m", "avatar_cli", *map(str, args)],
                          capture_output=True, text=True, env=env, cwd=cwd, timeout=120)


@pytest.fixture()
def glb(tmp_path):
    a = tube_avatar(joints=3)
    clip = Clip(a.skeleton, 30.0, bend_clip_rotations(a.skeleton, 31), [[0, 0, 0]] * 31,
                name="bend")
    return gltf.write(tmp_path / "tube.glb", a, [clip])


def test_inspect_json_is_exactly_the_documented_object(glb, capsys):
    assert main(["inspect", str(glb), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info == {"vertices": 386, "faces": 768, "joints": ["joint0", "joint1", "joint2"],
                    "animations": [{"name": "bend", "duration": 1.0}], "max_influences": 2,
                    "colors": True, "texture": [4, 64], "maps": {}, "metallic": 0.0, "roughness": 1.0,
                    "alpha_cutoff": None, "double_sided": False, "import": {}}


def test_inspect_khronos_sample(shared_data, capsys):
    assert main(["inspect", str(shared_data / "gltf" / "CesiumMan.glb"), "--json"]) == 0
    captured = capsys.readouterr()
    info = json.loads(captured.out)
    assert set(info) == {"vertices", "faces", "joints", "animations", "max_influences", "colors", "texture",
                         "maps", "metallic", "roughness", "alpha_cutoff", "double_sided", "import"}
    assert info["import"]["renormalized_weights"] == 210 and info["import"]["rebound"] is True
    assert info["texture"] == [1024, 1024] and info["colors"] is False
    assert info["vertices"] == 3273 and len(info["joints"]) == 19
    assert info["max_influences"] == 4
    assert info["animations"][0]["duration"] == pytest.approx(2.0, abs=0.05)
    assert "210 vertices" in captured.err


@pytest.mark.parametrize("args,needle", [
    (["inspect", "{tmp}/missing.glb"], "No such file"),
    (["inspect", "{tmp}/junk.glb"], "junk.glb: not a glTF file"),
    (["library", "list", "--library", "{tmp}/nowhere"], "does not exist"),
    (["library", "show", "../etc", "--library", "{tmp}/lib"], "../etc"),
    (["library", "add", "{tmp}/ok.glb", "--subject", "A/B", "--library", "{tmp}/lib"], "A/B"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, glb, args, needle):
    (tmp_path / "junk.glb").write_bytes(b"\x00garbage")
    (tmp_path / "ok.glb").write_bytes(glb.read_bytes())
    Library.open(tmp_path / "lib", create=True)
    proc = run(*[a.format(tmp=tmp_path) for a in args])
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert lines[0].startswith("avatar: error:") and needle in lines[0]


def test_library_commands_and_root_precedence(tmp_path, glb, monkeypatch, capsys, gltf_validator):
    env_lib, flag_lib = tmp_path / "env-lib", tmp_path / "flag-lib"
    monkeypatch.setenv("AVATAR_LIBRARY", str(env_lib))
    assert main(["library", "add", str(glb), "--subject", "bob", "--date",
                 "2026-12-01T10:00:00Z"]) == 0
    assert main(["library", "add", str(glb), "--subject", "bob", "--date",
                 "2026-12-02T10:00:00Z"]) == 0
    assert main(["library", "add", str(glb), "--subject", "carol", "--library", str(flag_lib)]) == 0
    capsys.readouterr()
    assert main(["library", "list", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)
    assert [s["id"] for s in listing["subjects"]] == ["bob"]
    assert listing["subjects"][0]["captures"] == 2
    assert main(["library", "list", "--json", "--library", str(flag_lib)]) == 0
    assert [s["id"] for s in json.loads(capsys.readouterr().out)["subjects"]] == ["carol"]
    assert main(["library", "show", "bob", "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert [c["id"] for c in shown["captures"]] == ["2026-12-01T100000Z", "2026-12-02T100000Z"]
    assert main(["library", "timeline", "bob", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 2 and rows[0]["height_m"] == pytest.approx(1.8, abs=1e-6)
    assert main(["library", "timeline", "bob"]) == 0
    assert "1.8000" in capsys.readouterr().out
    out = tmp_path / "back.glb"
    assert main(["library", "export", "bob", str(out)]) == 0
    assert "with 1 animations (bend)" in capsys.readouterr().out
    back, clips = gltf.read(out)
    assert back.mesh.vertex_count == 386
    # The added file's animation went into the library and comes back out with it.
    _, theirs = gltf.read(glb)
    assert [c.name for c in clips] == ["bend"]
    assert np.allclose(clips[0].rotations, theirs[0].rotations, atol=1e-6)
    gltf_validator(out, env_lib / "subjects" / "bob" / "captures" / "2026-12-01T100000Z" / "avatar.glb")
    # default root when neither is given: ./avatar-library
    monkeypatch.delenv("AVATAR_LIBRARY")
    monkeypatch.chdir(tmp_path)
    assert main(["library", "add", str(glb), "--subject", "dave"]) == 0
    assert (tmp_path / "avatar-library" / "subjects" / "dave").is_dir()


def test_validate_command(glb, tmp_path, capsys):
    from avatars import validation

    if not validation.available():
        pytest.fail("the Khronos validator is not installed (make test installs it)")
    assert main(["validate", str(glb)]) == 0
    assert "0 errors, 0 warnings" in capsys.readouterr().out


def test_library_verify_remove_and_edit(tmp_path, glb, capsys, monkeypatch):
    root = tmp_path / "lib"
    lib_args = ["--library", str(root)]
    for date in ("2026-12-01T08:00:00Z", "2026-12-08T08:00:00Z", "2026-12-15T08:00:00Z"):
        assert main(["library", "add", str(glb), "--subject", "ana", "--date", date, *lib_args]) == 0
    assert main(["library", "add", str(glb), "--subject", "bo", *lib_args]) == 0
    capsys.readouterr()

    assert main(["library", "verify", "--parse", *lib_args]) == 0
    out = capsys.readouterr().out
    assert "4 captures checked (sha256 and glTF), all sound" in out
    assert out.count(" ok (1 files") == 4

    lib = Library.open(root)
    glb_file = lib.capture_path("ana", "2026-12-08T080000Z") / "avatar.glb"
    data = bytearray(glb_file.read_bytes())
    data[-10] ^= 0xFF
    glb_file.write_bytes(bytes(data))
    assert main(["library", "verify", "ana", "--json", *lib_args]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["damaged"] == 1 and len(report["checked"]) == 3
    assert "checksum mismatch" in report["checked"][1]["problem"]

    # Nothing is removed without --yes when no one can be asked (stdin is not a terminal).
    proc = run("library", "remove", "ana", "--capture", "2026-12-08T080000Z", *lib_args)
    assert proc.returncode == 2 and "nothing removed: add --yes" in proc.stderr
    assert len(lib.captures("ana")) == 3
    # At a terminal the question is asked, and anything but y keeps the capture.
    monkeypatch.setattr(sys.stdin, "isatty", lambda: True)
    monkeypatch.setattr("builtins.input", lambda prompt: "n")
    assert main(["library", "remove", "ana", *lib_args]) == 1
    assert len(lib.captures("ana")) == 3
    monkeypatch.setattr("builtins.input", lambda prompt: "y")
    assert main(["library", "remove", "ana", "--capture", "2026-12-08T080000Z", *lib_args]) == 0
    assert "removed 1 capture of ana: 2026-12-08T080000Z" in capsys.readouterr().out
    assert [c.id for c in lib.captures("ana")] == ["2026-12-01T080000Z", "2026-12-15T080000Z"]
    assert main(["library", "verify", *lib_args]) == 0

    assert main(["library", "edit", "ana", "--name", "Ana Lima", "--notes", "knee", *lib_args]) == 0
    assert lib.subject("ana").display_name == "Ana Lima" and lib.subject("ana").notes == "knee"
    proc = run("library", "edit", "ana", *lib_args)
    assert proc.returncode == 2 and "--name and/or --notes" in proc.stderr

    assert main(["library", "remove", "bo", "--yes", *lib_args]) == 0
    assert "removed subject bo (tube) and its one capture" in capsys.readouterr().out
    assert [s.id for s in lib.subjects()] == ["ana"]
    proc = run("library", "remove", "bo", "--yes", *lib_args)
    assert proc.returncode == 2 and "'bo' is not in the library" in proc.stderr
    proc = run("library", "remove", "ana", "--capture", "2026-12-08T080000Z", "--yes", *lib_args)
    assert proc.returncode == 2 and "no capture '2026-12-08T080000Z'" in proc.stderr


def test_library_import(tmp_path, glb, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    for date in ("2026-12-01T08:00:00Z", "2026-12-08T08:00:00Z"):
        assert main(["library", "add", str(glb), "--subject", "ana", "--date", date, "--library", str(a)]) == 0
    assert main(["library", "add", str(glb), "--subject", "bo", "--library", str(a)]) == 0
    capsys.readouterr()
    assert main(["library", "import", str(a), "ana", "--library", str(b)]) == 0
    out = capsys.readouterr().out
    assert "2 captures copied (0 under a new id), 0 already there, 0 not copied" in out
    assert [s.id for s in Library.open(b).subjects()] == ["ana"]
    assert main(["library", "import", str(a), "--library", str(b), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [c["status"] for c in doc["captures"]] == ["identical", "identical", "copied"]
    assert doc["copied"] == 1 and doc["identical"] == 2
    proc = run("library", "import", str(tmp_path / "nowhere"), "--library", str(b))
    assert proc.returncode == 2 and "does not exist" in proc.stderr
