"""Kinematics: skeletons, clips, quaternion math, forward kinematics.

Depends on nothing above it (see DESIGN.md): ``avatars``, ``capture`` and
``runtime`` import ``motions``, never the reverse.
"""

from . import quat
from .clip import Clip, ClipError
from .humanoid import CANONICAL_BONES, canonical_skeleton
from .kinematics import forward_kinematics
from .skeleton import Skeleton, SkeletonError

__all__ = ["CANONICAL_BONES", "Clip", "ClipError", "Skeleton", "SkeletonError",
           "canonical_skeleton", "forward_kinematics", "quat"]
