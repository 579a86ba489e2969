"""The joint hierarchy: ``Skeleton`` (names, parents, rest pose), immutable."""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from . import quat
from ._validate import as_array, frozen, unit_quaternions


class SkeletonError(ValueError):
    """A skeleton's arrays are inconsistent (shape, order, names, NaN)."""


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A topologically ordered joint hierarchy with its rest pose.

    names: (J,) unique joint names.
    parents: (J,) int; ``parents[j] < j``; roots have -1 (joint 0 is always a root).
    rest_translation: (J, 3) metres, each joint's offset in its parent's frame
        (for a root: in the model frame).
    rest_rotation: (J, 4) local rotations, unit quaternions ``(x, y, z, w)``.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    rest_translation: np.ndarray
    rest_rotation: np.ndarray

    def __post_init__(self):
        names = self.names
        if isinstance(names, str) or not hasattr(names, "__len__"):
            raise SkeletonError(f"names: expected a sequence of strings, got {type(names).__name__}")
        names = tuple(names)
        j = len(names)
        if j == 0:
            raise SkeletonError("names: a skeleton needs at least one joint, got 0")
        for i, n in enumerate(names):
            if not isinstance(n, str) or not n.strip():
                raise SkeletonError(f"names[{i}]: expected a non-empty string, got {n!r}")
        seen: dict[str, int] = {}
        for i, n in enumerate(names):
            if n in seen:
                raise SkeletonError(f"names[{i}]: {n!r} repeats names[{seen[n]}]; names must be unique")
            seen[n] = i
        parents = as_array(SkeletonError, "parents", self.parents, np.int64, (j,))
        for i, p in enumerate(parents):
            if p < -1 or p >= i:
                raise SkeletonError(
                    f"parents[{i}] = {int(p)} for joint {names[i]!r}: parents must be -1 "
                    f"(root) or an earlier joint (0..{i - 1}); reorder the joints topologically")
        tr = as_array(SkeletonError, "rest_translation", self.rest_translation, np.float64, (j, 3))
        rot = as_array(SkeletonError, "rest_rotation", self.rest_rotation, np.float64, (j, 4))
        rot = unit_quaternions(SkeletonError, "rest_rotation", rot)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "parents", frozen(parents))
        object.__setattr__(self, "rest_translation", frozen(tr))
        object.__setattr__(self, "rest_rotation", frozen(rot))

    # -- construction helpers -------------------------------------------------

    @classmethod
    def from_positions(cls, names, parents, positions) -> Skeleton:
        """A skeleton whose rest pose has identity rotations and joints at the given
        model-space ``positions`` (J, 3) metres."""
        positions = as_array(SkeletonError, "positions", positions, np.float64, (len(names), 3))
        parents = as_array(SkeletonError, "parents", parents, np.int64, (len(names),))
        offsets = positions.copy()
        has_parent = parents >= 0
        offsets[has_parent] -= positions[parents[has_parent]]
        return cls(names, parents, offsets, np.tile(quat.IDENTITY, (len(names), 1)))

    # -- derived data, computed once -----------------------------------------

    @property
    def joint_count(self) -> int:
        return len(self.names)

    def __len__(self) -> int:
        return len(self.names)

    def __repr__(self) -> str:
        return f"Skeleton({self.joint_count} joints, roots={[self.names[r] for r in self.roots]})"

    @cached_property
    def index(self) -> dict[str, int]:
        """Joint name -> index."""
        return {n: i for i, n in enumerate(self.names)}

    @cached_property
    def roots(self) -> tuple[int, ...]:
        return tuple(int(i) for i in np.flatnonzero(self.parents < 0))

    @cached_property
    def children(self) -> tuple[tuple[int, ...], ...]:
        kids: list[list[int]] = [[] for _ in self.names]
        for i, p in enumerate(self.parents):
            if p >= 0:
                kids[p].append(i)
        return tuple(tuple(k) for k in kids)

    @cached_property
    def rest_global(self) -> np.ndarray:
        """(J, 4, 4) float64 model-space rest transforms, read-only."""
        from .kinematics import forward_kinematics

        return frozen(forward_kinematics(self, self.rest_rotation, self.rest_translation[0]))

    @cached_property
    def rest_positions(self) -> np.ndarray:
        """(J, 3) model-space rest joint positions in metres, read-only."""
        return frozen(self.rest_global[:, :3, 3])

    @cached_property
    def bone_lengths(self) -> np.ndarray:
        """(J,) metres: distance of each joint from its parent (0 for roots), read-only."""
        lengths = np.linalg.norm(self.rest_translation, axis=1)
        lengths[self.parents < 0] = 0.0
        return frozen(lengths)

    # -- comparison -------------------------------------------------------------

    def topology_difference(self, other: Skeleton) -> str | None:
        """None when both skeletons have the same joint names and parents, in order;
        otherwise a sentence naming the first differing joint."""
        for i in range(max(len(self), len(other))):
            if i >= len(self):
                return (f"joint {i} {other.names[i]!r} exists only in the other skeleton "
                        f"(this one has {len(self)} joints)")
            if i >= len(other):
                return (f"joint {i} {self.names[i]!r} exists only in this skeleton "
                        f"(the other has {len(other)} joints)")
            if self.names[i] != other.names[i]:
                return f"joint {i} is {self.names[i]!r} here but {other.names[i]!r} in the other skeleton"
            if self.parents[i] != other.parents[i]:
                def pname(s, k):
                    return "none (root)" if s.parents[k] < 0 else repr(s.names[s.parents[k]])
                return (f"joint {i} {self.names[i]!r} has parent {pname(self, i)} here "
                        f"but {pname(other, i)} in the other skeleton")
        return None

    def to_json(self) -> dict:
        """A JSON-ready description (names, parents, rest pose)."""
        return {
            "names": list(self.names),
            "parents": [int(p) for p in self.parents],
            "rest_translation": self.rest_translation.tolist(),
            "rest_rotation": self.rest_rotation.tolist(),
        }

    @classmethod
    def from_json(cls, data: dict) -> Skeleton:
        try:
            return cls(data["names"], data["parents"], data["rest_translation"],
                       data["rest_rotation"])
        except (KeyError, TypeError) as exc:
            raise SkeletonError(f"skeleton description: missing or malformed field {exc}") from None


_SAFE_NAME = re.compile(r"[^A-Za-z0-9_.:-]+")


def sanitize_name(name: str) -> str:
    """A joint name safe for every file format we write (BVH, glTF, JSON)."""
    return _SAFE_NAME.sub("_", name.strip()) or "joint"
