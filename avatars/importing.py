"""Adding characters made elsewhere (any rigged glTF/GLB) to the library."""

from __future__ import annotations

import warnings
from datetime import UTC, datetime
from pathlib import Path

from . import gltf
from .library import Capture, Library, UnknownSubject


def import_gltf(library: Library, path, subject_id: str, captured_at=None, *,
                display_name: str | None = None) -> tuple[Capture, list[str]]:
    """Read ``path`` and add it as a capture of ``subject_id`` (created when new).

    captured_at: datetime or ISO-8601 string; default now (UTC).
    The file's animations are kept in the capture's avatar.glb.
    Returns the capture and the import notes (renormalised weights and the like).
    """
    path = Path(path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", gltf.GltfWarning)
        avatar, clips = gltf.read(path)
    try:
        library.subject(subject_id)
    except UnknownSubject:
        library.add_subject(subject_id, display_name=display_name or path.stem)
    when = captured_at if captured_at is not None else datetime.now(UTC)
    capture = library.add_capture(subject_id, avatar, when,
                                  meta={"source_file": path.name, "sensor": "import"}, clips=clips)
    return capture, [str(w.message) for w in caught if issubclass(w.category, gltf.GltfWarning)]
