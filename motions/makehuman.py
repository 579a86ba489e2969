"""The MakeHuman default rig (``rig.default.json``, MPFB2 assets, CC0) as a Skeleton.

The rig file gives, for each of its 163 bones, the parent and where the bone's head
and tail sit on the base mesh: ``"strategy": "CUBE"`` (the centre of a ``joint-*``
helper cube of ``base.obj``), ``"VERTEX"`` (one vertex) or ``"MEAN"`` (the mean of a
few vertices). The ``default_position`` numbers stored beside them belong to another
body shape and another frame (Blender's, Z up), so they are not used: positions are
resolved on ``base.obj`` (or on vertices the caller passes, e.g. a body composed from
targets, so the joints move with the body).

Conventions of the result: joints at bone heads, rest rotations identity, joints in
depth-first order from the root (``parents[j] < j``), names as in the file
(``upperarm01.L``), metres = MakeHuman units (decimetres) * ``scale``, +Y up, facing
+Z, the character's left at +X (as base.obj). With ``floor=True`` (the default)
everything is shifted up so the floor (the ``joint-ground`` cube) is at y = 0, the
project's capture frame; :attr:`MakeHumanRig.offset` is that shift, for anyone who
places the base mesh beside the skeleton: ``mesh_metres = obj_units * scale + offset``.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .skeleton import Skeleton

__all__ = ["MakeHumanError", "MakeHumanRig", "load_rig", "read_obj", "read_rig"]


class MakeHumanError(ValueError):
    """A MakeHuman rig or mesh file is malformed or refers to something missing."""


@dataclass(frozen=True, eq=False)
class MakeHumanRig:
    """A resolved MakeHuman rig.

    skeleton: joints at bone heads (see the module docstring).
    tails: (J, 3) metres, each bone's tail, in the skeleton's frame.
    rolls: (J,) radians, Blender bone rolls from the file (information only).
    offset: (3,) metres added after scaling (the floor shift).
    source: the rig file.
    """

    skeleton: Skeleton
    tails: np.ndarray
    rolls: np.ndarray
    offset: np.ndarray
    source: str


_VERTEX = re.compile(rb"^v[ \t]+(\S+)[ \t]+(\S+)[ \t]+(\S+)", re.MULTILINE)
_GROUP = re.compile(rb"^g[ \t]+(\S+)", re.MULTILINE)
_FACE_REF = re.compile(rb"(?:^|[ \t])(-?\d+)(?:/-?\d*){0,2}(?=[ \t\r\n]|$)", re.MULTILINE)


def read_obj(path, groups: str = "joint-") -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Vertices (V, 3) of an OBJ file and, for each face group whose name starts with
    ``groups``, the sorted unique vertex indices its faces use (0-based)."""
    path = Path(os.fspath(path))
    data = path.read_bytes()
    found = _VERTEX.findall(data)
    if not found:
        raise MakeHumanError(f"{path}: no 'v x y z' vertex lines")
    try:
        vertices = np.array(found, dtype=np.float64)
    except ValueError:
        raise MakeHumanError(f"{path}: a vertex line holds a value that is not a number") from None
    marks = list(_GROUP.finditer(data))
    out: dict[str, list[np.ndarray]] = {}
    prefix = groups.encode()
    for k, m in enumerate(marks):  # one pass per group (about 170), never per vertex
        name = m.group(1)
        if not name.startswith(prefix):
            continue
        end = marks[k + 1].start() if k + 1 < len(marks) else len(data)
        seg = data[m.end():end]
        faces = b"\n".join(line[1:] for line in seg.split(b"\n") if line.startswith(b"f "))
        refs = np.array(_FACE_REF.findall(faces), dtype=np.int64)
        if len(refs):
            refs = np.where(refs < 0, len(vertices) + refs, refs - 1)
            out.setdefault(name.decode(), []).append(refs)
    result = {n: np.unique(np.concatenate(v)) for n, v in out.items()}
    for n, idx in result.items():
        if idx.min() < 0 or idx.max() >= len(vertices):
            raise MakeHumanError(f"{path}: group {n!r} refers to vertex {int(idx.max()) + 1}, but the "
                                 f"file has {len(vertices)} vertices")
    return vertices, result


def read_rig(path, scale: float = 0.1, *, obj=None, vertices=None, floor: bool = True) -> MakeHumanRig:
    """Resolve ``rig.default.json`` on a MakeHuman base mesh.

    path: the rig JSON. obj: the base mesh (default: ``base.obj`` beside the rig), which
    gives the joint cubes and, unless ``vertices`` is given, the vertex positions.
    vertices: optional (V, 3) positions in MakeHuman units with base.obj's vertex order
    (a body with targets applied). scale: metres per unit. floor: shift so that the
    ``joint-ground`` cube is at y = 0.
    """
    path = Path(os.fspath(path))
    src = str(path)
    if not np.isfinite(scale) or scale <= 0:
        raise MakeHumanError(f"{src}: scale must be a positive number, got {scale!r}")
    try:
        bones = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise MakeHumanError(f"{src}: not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") \
            from None
    if not isinstance(bones, dict) or not bones:
        raise MakeHumanError(f"{src}: expected a JSON object of bones, got {type(bones).__name__}")
    obj_path = Path(os.fspath(obj)) if obj is not None else path.with_name("base.obj")
    if not obj_path.is_file():
        raise FileNotFoundError(f"{src}: the rig's positions refer to the base mesh, but {obj_path} "
                                f"does not exist (pass obj=)")
    base, cubes = read_obj(obj_path)
    if vertices is not None:
        v = np.asarray(vertices, dtype=np.float64)
        if v.shape != base.shape:
            raise MakeHumanError(f"{src}: vertices has shape {v.shape}, but {obj_path} has "
                                 f"{base.shape[0]} vertices: expected {base.shape}")
        if not np.all(np.isfinite(v)):
            raise MakeHumanError(f"{src}: vertices contain NaN or infinity")
        base = v

    def locate(bone: str, end: str) -> np.ndarray:
        spec = bones[bone].get(end)
        if not isinstance(spec, dict):
            raise MakeHumanError(f"{src}: bone {bone!r} has no {end!r} description")
        strategy = spec.get("strategy")
        try:
            if strategy == "CUBE":
                cube = spec["cube_name"]
                if cube not in cubes:
                    raise MakeHumanError(f"{src}: bone {bone!r} {end} sits on cube {cube!r}, which "
                                         f"{obj_path.name} does not have")
                return base[cubes[cube]].mean(axis=0)
            if strategy == "VERTEX":
                return base[_vertex(spec["vertex_index"], len(base), src, bone)]
            if strategy == "MEAN":
                idx = [_vertex(i, len(base), src, bone) for i in spec["vertex_indices"]]
                if not idx:
                    raise MakeHumanError(f"{src}: bone {bone!r} {end}: MEAN of no vertices")
                return base[idx].mean(axis=0)
        except KeyError as exc:
            raise MakeHumanError(f"{src}: bone {bone!r} {end}: strategy {strategy} needs {exc}") from None
        raise MakeHumanError(f"{src}: bone {bone!r} {end}: unknown strategy {strategy!r} "
                             f"(expected CUBE, VERTEX or MEAN)")

    # Depth-first order from the roots, siblings in file order: parents come first.
    children: dict[str, list[str]] = {}
    for name, b in bones.items():
        parent = b.get("parent") or ""
        if parent and parent not in bones:
            raise MakeHumanError(f"{src}: bone {name!r} has parent {parent!r}, which is not a bone")
        children.setdefault(parent, []).append(name)
    order: list[str] = []
    stack = list(reversed(children.get("", [])))
    while stack:
        n = stack.pop()
        order.append(n)
        stack.extend(reversed(children.get(n, [])))
    if len(order) != len(bones):
        missing = sorted(set(bones) - set(order))
        raise MakeHumanError(f"{src}: {len(missing)} bones are not reachable from a root (a parent "
                             f"cycle?): {missing[:5]}")
    index = {n: i for i, n in enumerate(order)}
    parents = [index[bones[n]["parent"]] if bones[n].get("parent") else -1 for n in order]
    heads = np.array([locate(n, "head") for n in order]) * scale
    tails = np.array([locate(n, "tail") for n in order]) * scale
    rolls = np.array([float(bones[n].get("roll", 0.0)) for n in order])
    offset = np.zeros(3)
    if floor:
        if "joint-ground" not in cubes:
            raise MakeHumanError(f"{obj_path}: floor=True needs the 'joint-ground' cube, which is missing")
        offset[1] = -base[cubes["joint-ground"]].mean(axis=0)[1] * scale
    skeleton = Skeleton.from_positions(order, parents, heads + offset)
    return MakeHumanRig(skeleton, tails + offset, rolls, offset, src)


def _vertex(i, n: int, src: str, bone: str) -> int:
    if not isinstance(i, int) or not 0 <= i < n:
        raise MakeHumanError(f"{src}: bone {bone!r} refers to vertex {i!r}; the mesh has {n} vertices")
    return i


def load_rig(path, scale: float = 0.1, **kwargs) -> Skeleton:
    """The skeleton of :func:`read_rig` (163 joints for rig.default.json)."""
    return read_rig(path, scale, **kwargs).skeleton
