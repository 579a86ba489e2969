"""``avatar capture``: a simulated session from the command line, resumed; a missing device."""

from avatar_cli.main import main
from capture.recording import Recording


def test_simulated_capture_and_resume(tmp_path, capsys):
    session = tmp_path / "session"
    args = ["capture", "--simulate", "human", "--session", str(session), "--frames-per-pose", "2",
            "--reduced"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "front (2 frames), left (2 frames), back (2 frames), right (2 frames)" in out
    rec = Recording(session)
    assert [len(list(rec.frames(p))) for p in ("front", "left", "back", "right")] == [2, 2, 2, 2]
    assert main(args) == 0                       # everything done: nothing recaptured
    assert "resumed, kept front, left, back, right" in capsys.readouterr().out


def test_missing_device_is_one_line(tmp_path, capsys):
    assert main(["capture", "--device", "kinect", "--session", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("avatar: error:") and "Kinect" in err[0]


def test_reconstruct_names_the_failing_stage(tmp_path, capsys):
    out = tmp_path / "mesh.ply"
    assert main(["reconstruct", str(tmp_path / "missing"), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "reconstruction stage 'input'" in err[0] and "no such session" in err[0]
    assert not out.exists()
