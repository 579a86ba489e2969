"""Kinematics: skeletons, clips, quaternion math, forward kinematics, BVH / DeepMimic
I/O, the canonical humanoid and name mapping, contacts, IK and retargeting.

Depends on nothing above it (see DESIGN.md): ``avatars``, ``capture`` and
``runtime`` import ``motions``, never the reverse.
"""

from . import quat
from .clip import Clip, ClipError
from .contacts import detect_contacts
from .humanoid import CANONICAL_BONES, canonical_skeleton
from .kinematics import forward_kinematics
from .mapping import MappingError, humanoid_map
from .skeleton import Skeleton, SkeletonError

__all__ = ["CANONICAL_BONES", "Clip", "ClipError", "MappingError", "Skeleton", "SkeletonError",
           "canonical_skeleton", "detect_contacts", "forward_kinematics", "humanoid_map", "quat"]
