"""Forward kinematics, vectorised over any number of characters.

This is the pure-numpy reference: J steps, each a batched matrix product over all
characters. Faster paths (compiled, GPU) are checked against it.
"""

from __future__ import annotations

import numpy as np

from . import quat
from .skeleton import Skeleton


def forward_kinematics(skeleton: Skeleton, rotations: np.ndarray,
                       root_translation: np.ndarray | None = None) -> np.ndarray:
    """Model-space joint transforms.

    rotations: (..., J, 4) local joint rotations (x, y, z, w).
    root_translation: (..., 3) metres, replaces joint 0's rest offset (other roots
        keep theirs); None keeps the rest offset.
    Returns (..., J, 4, 4) float64 transforms (column-vector convention).
    """
    rotations = np.asarray(rotations, dtype=np.float64)
    j = skeleton.joint_count
    if rotations.shape[-2:] != (j, 4):
        raise ValueError(f"rotations: expected shape (..., {j}, 4), got {rotations.shape}")
    batch = rotations.shape[:-2]
    offsets = np.broadcast_to(skeleton.rest_translation, batch + (j, 3)).copy()
    if root_translation is not None:
        offsets[..., 0, :] = np.asarray(root_translation, dtype=np.float64)
    local = quat.compose_trs(offsets, rotations)
    world = np.empty_like(local)
    for i, p in enumerate(skeleton.parents):
        if p < 0:
            world[..., i, :, :] = local[..., i, :, :]
        else:
            world[..., i, :, :] = world[..., p, :, :] @ local[..., i, :, :]
    return world
