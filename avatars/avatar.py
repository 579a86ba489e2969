"""``Avatar``: a skinned mesh with its skeleton and provenance, immutable."""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from motions import Skeleton

from .mesh import SkinnedMesh


class AvatarError(ValueError):
    """An avatar's parts do not fit together."""


@dataclass(frozen=True, eq=False)
class Avatar:
    """A rigged character.

    mesh: the skinned mesh; ``mesh.inverse_bind`` has one matrix per skeleton joint.
    skeleton: its joint hierarchy and rest pose.
    meta: JSON-ready provenance (subject id, capture time, sensor, pipeline version,
        per-stage timings, quality figures, body measurements); read-only.
    """

    mesh: SkinnedMesh
    skeleton: Skeleton
    meta: Any = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.mesh, SkinnedMesh):
            raise AvatarError(f"mesh: expected an avatars.SkinnedMesh, got {type(self.mesh).__name__}")
        if not isinstance(self.skeleton, Skeleton):
            raise AvatarError(f"skeleton: expected a motions.Skeleton, got {type(self.skeleton).__name__}")
        if self.mesh.joint_count != self.skeleton.joint_count:
            raise AvatarError(f"mesh has {self.mesh.joint_count} inverse bind matrices but the "
                              f"skeleton has {self.skeleton.joint_count} joints")
        try:
            meta = json.loads(json.dumps(dict(self.meta), allow_nan=False))
        except (TypeError, ValueError) as exc:
            raise AvatarError(f"meta: must be a JSON-ready mapping ({exc})") from None
        object.__setattr__(self, "meta", MappingProxyType(meta))

    def __repr__(self) -> str:
        return f"Avatar({self.mesh!r}, {self.skeleton!r})"

    def with_meta(self, **updates) -> Avatar:
        """A copy whose ``meta`` has ``updates`` merged in."""
        meta = copy.deepcopy(dict(self.meta))
        meta.update(updates)
        return Avatar(self.mesh, self.skeleton, meta)

    def bind_error(self) -> float:
        """Largest entry of ``rest_global @ inverse_bind - I``: 0 when the mesh is bound
        in the skeleton's rest pose (so the stored vertices are what the rest pose shows)."""
        prod = self.skeleton.rest_global @ self.mesh.inverse_bind.astype(np.float64)
        return float(np.abs(prod - np.eye(4)).max())
