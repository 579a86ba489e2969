"""Rigged avatars: the data model (``SkinnedMesh``, ``Avatar``), the dated on-disk
library and glTF 2.0 interchange. Depends on ``motions`` only."""

from .avatar import Avatar, AvatarError
from .mesh import MaterialMaps, MeshError, SkinnedMesh, normalize_weights

__all__ = ["Avatar", "AvatarError", "MaterialMaps", "MeshError", "SkinnedMesh", "normalize_weights"]
