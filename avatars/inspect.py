"""What is inside a rigged-character file, as the ``avatar inspect`` command reports it."""

from __future__ import annotations

import warnings
from pathlib import Path

from . import gltf


def describe(path) -> dict:
    """``{"vertices", "faces", "joints", "animations": [{"name", "duration"}],
    "max_influences", "colors", "texture", "maps", "metallic", "roughness", "alpha_cutoff",
    "double_sided", "import"}`` of a glTF/GLB file (durations in seconds; ``colors``:
    whether it has vertex colours, ``texture``: the base-colour texture's [width, height]
    or None; ``maps``: {"normal", "metallic_roughness", "occlusion", "emissive": [width,
    height]} of the maps it has (:class:`avatars.mesh.MaterialMaps`); ``alpha_cutoff``:
    None or the cut-out's; ``import``: what reading a third-party file changed, as in
    ``avatar.meta["import"]``), and ``"vrm"`` for a VRM file: ``version`` ("1.0" or
    "0.0"), ``name``, ``authors``, ``human_bones`` (count) and ``thumbnail`` ([width,
    height] or None).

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
        "colors": avatar.mesh.colors is not None,
        "texture": None if avatar.mesh.texture is None else [avatar.mesh.texture.shape[1],
                                                             avatar.mesh.texture.shape[0]],
        "maps": {name: [image.shape[1], image.shape[0]] for name, image in avatar.mesh.maps.images.items()},
        "metallic": avatar.mesh.maps.metallic,
        "roughness": avatar.mesh.maps.roughness,
        "alpha_cutoff": avatar.mesh.alpha_cutoff,
        "double_sided": avatar.mesh.double_sided,
        "import": dict(avatar.meta.get("import", {})) if isinstance(avatar.meta.get("import"), dict) else {},
    }
    vrm = _vrm(Path(path))
    if vrm is not None:
        info["vrm"] = vrm
    notes = [str(w.message) for w in caught if issubclass(w.category, gltf.GltfWarning)]
    if notes:
        info["warnings"] = notes
    return info


def _vrm(path: Path) -> dict | None:
    """The VRM part of :func:`describe` (None when the file is no VRM)."""
    import pygltflib

    data = path.read_bytes()
    # By content, not by suffix (pygltflib reads a .vrm as JSON otherwise).
    doc = pygltflib.GLTF2.load_from_bytes(data) if data[:4] == b"glTF" else pygltflib.GLTF2().load(str(path))
    ext = doc.extensions or {}
    if "VRMC_vrm" in ext:
        v = ext["VRMC_vrm"]
        meta = v.get("meta", {})
        return {"version": str(v.get("specVersion", "1.0")), "name": meta.get("name"),
                "authors": list(meta.get("authors", [])),
                "human_bones": len(v.get("humanoid", {}).get("humanBones", {})),
                "thumbnail": _image_size(doc, meta.get("thumbnailImage"))}
    if "VRM" in ext:
        v = ext["VRM"]
        meta = v.get("meta", {})
        texture = meta.get("texture")
        known = texture is not None and 0 <= texture < len(doc.textures)
        image = doc.textures[texture].source if known else None
        return {"version": str(v.get("specVersion", "0.0")), "name": meta.get("title"),
                "authors": [a.strip() for a in str(meta.get("author", "")).split(",") if a.strip()],
                "human_bones": len(v.get("humanoid", {}).get("humanBones", [])),
                "thumbnail": _image_size(doc, image)}
    return None


def _image_size(doc, index) -> list[int] | None:
    """[width, height] of image ``index`` stored in the GLB's binary chunk, or None."""
    import io

    from PIL import Image

    if index is None or not 0 <= index < len(doc.images) or doc.images[index].bufferView is None:
        return None
    view = doc.bufferViews[doc.images[index].bufferView]
    blob = doc.binary_blob() or b""
    start = view.byteOffset or 0
    try:
        with Image.open(io.BytesIO(blob[start:start + view.byteLength])) as im:
            return [im.width, im.height]
    except OSError:
        return None
