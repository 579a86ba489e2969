"""Atomic writes (motions.atomic), which every package's writers go through."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from motions.atomic import atomic_file, temporary_name, write_bytes, write_text


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = write_text(tmp_path / "a.json", "old\n")
    with pytest.raises(RuntimeError, match="disk on fire"):
        with atomic_file(path, "w") as fh:
            fh.write("half of the new")
            raise RuntimeError("disk on fire")
    assert path.read_text() == "old\n" and _leftovers(tmp_path) == []


def test_a_failed_first_write_leaves_nothing(tmp_path):
    with pytest.raises(ValueError):
        with atomic_file(tmp_path / "sub" / "x.npz") as fh:
            np.savez(fh, a=np.arange(3))
            raise ValueError
    assert not (tmp_path / "sub" / "x.npz").exists() and _leftovers(tmp_path / "sub") == []


def test_writes_replace_whole_files(tmp_path):
    path = write_bytes(tmp_path / "deep" / "b.bin", b"\x00" * 1000)
    write_bytes(path, b"\x01\x02", fsync=False)
    assert path.read_bytes() == b"\x01\x02"
    with atomic_file(tmp_path / "c.npz") as fh:
        np.savez(fh, a=np.arange(4))
    with np.load(tmp_path / "c.npz") as z:
        assert z["a"].tolist() == [0, 1, 2, 3]
    write_text(tmp_path / "t.txt", "é\nline\n")
    assert (tmp_path / "t.txt").read_bytes() == "é\nline\n".encode()
    assert _leftovers(tmp_path) == []


def test_files_follow_the_umask_and_temporaries_never_collide(tmp_path):
    old = os.umask(0o022)
    try:
        path = write_bytes(tmp_path / "p.bin", b"x")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644          # not mkstemp's owner-only 0600
    names = {temporary_name(path).name for _ in range(200)}
    assert len(names) == 200 and all(n.startswith(".p.bin.") and n.endswith(".tmp") for n in names)
    with pytest.raises(ValueError, match="mode"):
        with atomic_file(path, "a"):
            pass
