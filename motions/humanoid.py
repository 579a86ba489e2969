"""The canonical humanoid: VRM 1.0 bone names and a reference skeleton in T-pose.

Every clip of the default motion set is authored on :func:`canonical_skeleton`, and
every avatar's skeleton maps onto the same bone names, so motion moves between them
by name. Conventions (DESIGN.md, VRM 1.0): metres, +Y up, the character faces +Z, its
left is +X, soles at y = 0, arms along +-X in the rest pose, rest rotations identity.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from .skeleton import Skeleton

#: (bone, parent) in topological order: the canonical skeleton's joints.
CANONICAL_BONES: tuple[tuple[str, str | None], ...] = (
    ("hips", None),
    ("spine", "hips"),
    ("chest", "spine"),
    ("upperChest", "chest"),
    ("neck", "upperChest"),
    ("head", "neck"),
    ("leftShoulder", "upperChest"),
    ("leftUpperArm", "leftShoulder"),
    ("leftLowerArm", "leftUpperArm"),
    ("leftHand", "leftLowerArm"),
    ("rightShoulder", "upperChest"),
    ("rightUpperArm", "rightShoulder"),
    ("rightLowerArm", "rightUpperArm"),
    ("rightHand", "rightLowerArm"),
    ("leftUpperLeg", "hips"),
    ("leftLowerLeg", "leftUpperLeg"),
    ("leftFoot", "leftLowerLeg"),
    ("leftToes", "leftFoot"),
    ("rightUpperLeg", "hips"),
    ("rightLowerLeg", "rightUpperLeg"),
    ("rightFoot", "rightLowerLeg"),
    ("rightToes", "rightFoot"),
)

#: VRM 1.0 required bones (REFERENCES.md, "Canonical humanoid").
REQUIRED_BONES: frozenset[str] = frozenset({
    "hips", "spine", "head",
    "leftUpperLeg", "leftLowerLeg", "leftFoot", "rightUpperLeg", "rightLowerLeg", "rightFoot",
    "leftUpperArm", "leftLowerArm", "leftHand", "rightUpperArm", "rightLowerArm", "rightHand",
})

#: Every VRM 1.0 humanoid bone name (torso, head, limbs, fingers).
VRM_BONES: tuple[str, ...] = tuple(b for b, _ in CANONICAL_BONES) + (
    "jaw", "leftEye", "rightEye",
) + tuple(
    f"{side}{finger}{seg}"
    for side in ("left", "right")
    for finger, segs in (("Thumb", ("Metacarpal", "Proximal", "Distal")),
                         ("Index", ("Proximal", "Intermediate", "Distal")),
                         ("Middle", ("Proximal", "Intermediate", "Distal")),
                         ("Ring", ("Proximal", "Intermediate", "Distal")),
                         ("Little", ("Proximal", "Intermediate", "Distal")))
    for seg in segs
)

#: Joint positions of the canonical T-pose as fractions of body height, (x, y, z):
#: rounded adult proportions after Winter's anthropometric segment table (hip joint at
#: 0.53 H, knee 0.285 H, ankle 0.039 H, ball of the foot 0.08 H ahead of the ankle,
#: shoulder joint 0.815 H, arm span = H).
_T_POSE_FRACTIONS: dict[str, tuple[float, float, float]] = {
    "hips": (0.0, 0.530, 0.0),
    "spine": (0.0, 0.580, 0.0),
    "chest": (0.0, 0.650, 0.0),
    "upperChest": (0.0, 0.730, 0.0),
    "neck": (0.0, 0.830, 0.0),
    "head": (0.0, 0.880, 0.0),
    "leftShoulder": (0.020, 0.810, 0.0),
    "leftUpperArm": (0.105, 0.815, 0.0),
    "leftLowerArm": (0.277, 0.815, 0.0),
    "leftHand": (0.422, 0.815, 0.0),
    "leftUpperLeg": (0.052, 0.500, 0.0),
    "leftLowerLeg": (0.052, 0.285, 0.0),
    "leftFoot": (0.052, 0.039, 0.0),
    "leftToes": (0.052, 0.010, 0.080),
}


def mirror_name(name: str) -> str:
    """``leftX`` <-> ``rightX``; other names unchanged."""
    if name.startswith("left"):
        return "right" + name[4:]
    if name.startswith("right"):
        return "left" + name[5:]
    return name


@lru_cache(maxsize=16)
def canonical_skeleton(height: float = 1.75) -> Skeleton:
    """The canonical humanoid in T-pose for a person ``height`` metres tall (to the top
    of the head; the head joint sits at 0.88 of it). Immutable and cached."""
    if not np.isfinite(height) or height <= 0:
        raise ValueError(f"canonical_skeleton: height must be a positive number of metres, "
                         f"got {height!r}")
    names = [b for b, _ in CANONICAL_BONES]
    index = {n: i for i, n in enumerate(names)}
    parents = [-1 if p is None else index[p] for _, p in CANONICAL_BONES]
    pos = np.zeros((len(names), 3))
    for i, n in enumerate(names):
        if n in _T_POSE_FRACTIONS:
            pos[i] = _T_POSE_FRACTIONS[n]
        else:  # right side: mirror of the left across x = 0
            x, y, z = _T_POSE_FRACTIONS[mirror_name(n)]
            pos[i] = (-x, y, z)
    return Skeleton.from_positions(names, parents, pos * height)
