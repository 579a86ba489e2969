"""Where the runtime keeps what it derives from an avatar file (levels of detail,
retargeted clips), so a second run reads them instead of computing them.

- An avatar inside a library capture (its folder holds ``capture.json``) keeps its
  caches in that capture folder (``lod/``, ``retarget/``): the library owns the folder,
  the caches travel and vanish with the capture, and ``Library.verify`` ignores them.
- Any other file (a GLB a user passes to ``avatar crowd --gltf``, the test data in
  ``../shared/data``) is never written beside: its folder may be read-only, shared or
  someone else's. Its caches go to the user's cache folder
  (:func:`motions.defaults.user_cache_root`: ``$RAPID_AVATAR_CACHE`` if set, else
  ``$XDG_CACHE_HOME/rapid-avatar``, else ``~/.cache/rapid-avatar``). Every
  cache entry is named by a hash of what it was computed from, so one folder serves
  every file.
- A folder given explicitly is used as it is (``<folder>/lod``, ``<folder>/retarget``).
"""

from __future__ import annotations

from pathlib import Path

from avatars.library import CAPTURE_FILE
from motions.defaults import user_cache_root


def cache_folder(near, kind: str) -> Path:
    """The ``kind`` cache folder (``"lod"``, ``"retarget"``) for ``near``: a folder, or
    the avatar file the cached data comes from (module doc). Nothing is created."""
    if not kind or "/" in kind or kind.startswith("."):
        raise ValueError(f"cache kind {kind!r}: expected a plain folder name")
    p = Path(near)
    if p.is_dir():
        return p / kind
    if (p.parent / CAPTURE_FILE).is_file():
        return p.parent / kind
    return user_cache_root() / kind


__all__ = ["cache_folder", "user_cache_root"]
