"""A folder of named clips the user imported (``avatar motions import``).

Each clip is one ``<name>.npz`` holding its skeleton (names, parents, rest pose), frame
rate, rotations, root translation and contacts, so it is stored exactly, on its own
skeleton, and retargeted when used. Writes go to a temporary file and are renamed into
place: a crash never leaves half a clip.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from .atomic import atomic_file
from .clip import Clip
from .skeleton import Skeleton

NAME_RULE = r"[a-z0-9][a-z0-9_-]{0,63}"


class MotionStoreError(ValueError):
    """A bad clip name, or a stored clip that cannot be read."""


def validate_name(name) -> str:
    """``name`` if it matches ``[a-z0-9][a-z0-9_-]{0,63}``, else MotionStoreError."""
    if not isinstance(name, str) or not re.fullmatch(NAME_RULE, name):
        raise MotionStoreError(f"motion name {name!r}: must match {NAME_RULE} (lower-case "
                               f"letters, digits, '_' and '-', at most 64 characters)")
    return name


class MotionStore:
    """Named clips under ``root`` (created on the first save)."""

    def __init__(self, root):
        self.root = Path(root)

    def path(self, name: str) -> Path:
        return self.root / f"{validate_name(name)}.npz"

    def names(self) -> list[str]:
        """Stored clip names, sorted."""
        if not self.root.is_dir():
            return []
        return sorted(p.stem for p in self.root.glob("*.npz") if re.fullmatch(NAME_RULE, p.stem))

    def __contains__(self, name: str) -> bool:
        return self.path(name).is_file()

    def save(self, name: str, clip: Clip, *, overwrite: bool = False) -> Path:
        """Store ``clip`` under ``name``; MotionStoreError if taken (unless ``overwrite``)."""
        path = self.path(name)
        if path.exists() and not overwrite:
            raise MotionStoreError(f"motion {name!r} already exists in {self.root}")
        with atomic_file(path) as fh:
            np.savez(fh, skeleton=np.array(json.dumps(clip.skeleton.to_json())),
                     name=np.array(clip.name), fps=np.array(clip.fps),
                     rotations=clip.rotations, root_translation=clip.root_translation,
                     contacts=(clip.contacts if clip.contacts is not None else np.zeros((0, 2), bool)))
        return path

    def load(self, name: str) -> Clip:
        """The stored clip; MotionStoreError naming the file when absent or damaged."""
        path = self.path(name)
        if not path.is_file():
            known = ", ".join(self.names()) or "none"
            raise MotionStoreError(f"no motion named {name!r} in {self.root} (stored: {known})")
        try:
            with np.load(path, allow_pickle=False) as z:
                skeleton = Skeleton.from_json(json.loads(str(z["skeleton"])))
                contacts = z["contacts"]
                return Clip(skeleton, float(z["fps"]), z["rotations"], z["root_translation"],
                            name=str(z["name"]), contacts=contacts if len(contacts) else None)
        except (OSError, KeyError, ValueError, EOFError) as exc:
            raise MotionStoreError(f"{path}: cannot read the stored motion ({exc})") from None
