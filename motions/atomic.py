"""Atomic file writes: a reader sees the old file or the whole new one, never half.

Every package writes through these (motion caches and BVH here, glTF and timelines in
``avatars``, recordings and meshes in ``capture``, LOD and retarget caches in
``runtime``), so it lives in the lowest package. The data goes to a temporary file in
the destination's folder (same file system, so the rename is atomic), is flushed and
fsynced, then renamed onto the destination; on any error the temporary file is removed
and the destination is untouched. Temporary names start with ``.`` and end in ``.tmp``
and carry the process id and a random part, so concurrent writers never share one; the
file is created with the process's umask like any other (``tempfile.mkstemp`` would
make it owner-only).
"""

from __future__ import annotations

import os
import secrets
from contextlib import contextmanager
from pathlib import Path


def temporary_name(path: Path) -> Path:
    """A fresh temporary path beside ``path``: ``.<name>.<pid>.<random>.tmp``."""
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")


@contextmanager
def atomic_file(path, mode: str = "wb", *, fsync: bool = True, encoding: str | None = None):
    """``with atomic_file(path) as fh: ...``: write ``fh``; on a clean exit the file is
    renamed onto ``path`` (its folder created if needed), on an exception removed.

    mode: ``"wb"`` or ``"w"`` (text: ``encoding`` defaults to UTF-8, ``\\n`` newlines).
    fsync: flush to disk before the rename (off for caches that are cheap to redo).
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_file: mode must be 'wb' or 'w', got {mode!r}")
    path = Path(os.fspath(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    text = mode == "w"
    try:
        with open(tmp, "x" if text else "xb", encoding=(encoding or "utf-8") if text else None,
                  newline="\n" if text else None) as fh:
            yield fh
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes(path, data: bytes, *, fsync: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_file(path, "wb", fsync=fsync) as fh:
        fh.write(data)
    return Path(os.fspath(path))


def write_text(path, text: str, *, fsync: bool = True) -> Path:
    """Write ``text`` (UTF-8, ``\\n`` newlines) to ``path`` atomically; returns the path."""
    with atomic_file(path, "w", fsync=fsync) as fh:
        fh.write(text)
    return Path(os.fspath(path))
