"""What is inside a rigged-character file, as the ``avatar inspect`` command reports it."""

from __future__ import annotations

import warnings
from pathlib import Path

from . import gltf


def describe(path) -> dict:
    """``{"vertices", "faces", "joints", "animations": [{"name", "duration"}],
    "max_influences"}`` of a glTF/GLB file (durations in seconds).

    Import notes (renormalised weights, dropped channels) are returned as warnings
    under ``"warnings"`` only when there are any, so callers may drop that key.
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", gltf.GltfWarning)
        avatar, clips = gltf.read(Path(path))
    info = {
        "vertices": avatar.mesh.vertex_count,
        "faces": avatar.mesh.face_count,
        "joints": list(avatar.skeleton.names),
        "animations": [{"name": c.name, "duration": round(c.duration, 6)} for c in clips],
        "max_influences": avatar.mesh.max_influences,
    }
    notes = [str(w.message) for w in caught if issubclass(w.category, gltf.GltfWarning)]
    if notes:
        info["warnings"] = notes
    return info
