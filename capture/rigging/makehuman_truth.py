"""The MakeHuman base body as ground truth for the rigger's tests and benchmarks.

Reads ``../shared/data/makehuman`` (CC0 MPFB2 assets; see PROVENANCE.md) at run time,
nothing is copied into the project:

- ``base.obj``: 19,158 vertices in face groups (quads), decimetres, Y-up, facing +Z;
  group ``body`` is the skin, ``joint-*`` groups are small helper cubes whose centres
  are the true joint positions, ``helper-*`` groups are eyes, teeth, hair, clothes.
- ``targets/*.target.gz``: shape targets (``vertex dx dy dz`` lines, decimetres),
  composed into bodies by the recipes of ``bodies.json``; the offsets move all
  vertices, cubes included, so the truth moves with the body.
- ``weights.default.json``: the default rig's skinning weights (163 bones), mapped
  here onto the canonical VRM bones by name (:data:`MAKEHUMAN_TO_VRM`, inherited down
  the bone hierarchy of ``rig.default.json``).

Everything is returned in metres (MakeHuman units x 0.1), +Y up, facing +Z, the
character's left (MakeHuman's ``l`` / ``.L``) on +X.
"""

from __future__ import annotations

import gzip
import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from motions.humanoid import CANONICAL_BONES

#: MakeHuman units are decimetres.
UNIT = 0.1

#: Default data folder: ``<repo>/../shared/data/makehuman``.
DEFAULT_ROOT = Path(__file__).resolve().parents[3] / "shared" / "data" / "makehuman"

#: Canonical joint <- the helper cube whose centre is its true position.
TRUTH_CUBES: dict[str, str] = {
    "hips": "joint-pelvis",
    "leftUpperLeg": "joint-l-upper-leg", "rightUpperLeg": "joint-r-upper-leg",
    "leftLowerLeg": "joint-l-knee", "rightLowerLeg": "joint-r-knee",
    "leftFoot": "joint-l-ankle", "rightFoot": "joint-r-ankle",
    "leftUpperArm": "joint-l-shoulder", "rightUpperArm": "joint-r-shoulder",
    "leftLowerArm": "joint-l-elbow", "rightLowerArm": "joint-r-elbow",
    "leftHand": "joint-l-hand", "rightHand": "joint-r-hand",
    "neck": "joint-neck",
    "head": "joint-head",
}

#: Helper groups that belong to the body as extra components (eyes, lashes, teeth,
#: tongue, hair, genitals); ``helper-skirt`` and ``helper-tights`` are clothes proxies.
EXTRA_GROUPS: tuple[str, ...] = (
    "helper-l-eye", "helper-r-eye",
    "helper-l-eyelashes-1", "helper-l-eyelashes-2", "helper-r-eyelashes-1", "helper-r-eyelashes-2",
    "helper-upper-teeth", "helper-lower-teeth", "helper-tongue", "helper-hair", "helper-genital",
)

#: MakeHuman default-rig bone -> canonical bone. Bones not listed inherit the mapping
#: of their nearest listed ancestor (fingers -> hand, toes -> toes, face -> head).
MAKEHUMAN_TO_VRM: dict[str, str] = {
    "root": "hips", "spine05": "hips", "pelvis.L": "hips", "pelvis.R": "hips",
    "spine04": "spine", "spine03": "spine", "spine02": "chest", "spine01": "upperChest",
    "neck01": "neck", "neck02": "neck", "neck03": "neck", "head": "head",
    **{f"{mh}.{s}": f"{side}{vrm}"
       for s, side in (("L", "left"), ("R", "right"))
       for mh, vrm in (("clavicle", "Shoulder"), ("shoulder01", "Shoulder"),
                       ("upperarm01", "UpperArm"), ("upperarm02", "UpperArm"),
                       ("lowerarm01", "LowerArm"), ("lowerarm02", "LowerArm"),
                       ("wrist", "Hand"),
                       ("upperleg01", "UpperLeg"), ("upperleg02", "UpperLeg"),
                       ("lowerleg01", "LowerLeg"), ("lowerleg02", "LowerLeg"),
                       ("foot", "Foot"),
                       *((f"toe{t}-1", "Toes") for t in range(1, 6)))},
}


class MakeHumanDataError(OSError):
    """The MakeHuman data folder is missing or a file in it is malformed."""


@dataclass(frozen=True, eq=False)
class MakeHumanBase:
    """``base.obj`` in metres: all vertices, its quads split into triangles, and the
    group of each triangle."""

    root: Path
    vertices: np.ndarray        # (N, 3) float64 metres
    faces: np.ndarray           # (F, 3) int64, counter-clockwise from outside
    face_group: np.ndarray      # (F,) int64 index into groups
    groups: tuple[str, ...]

    def group_faces(self, names) -> np.ndarray:
        """Indices of the triangles of the named groups."""
        names = [names] if isinstance(names, str) else list(names)
        unknown = [n for n in names if n not in self.groups]
        if unknown:
            raise KeyError(f"base.obj has no group {unknown[0]!r}")
        ids = [self.groups.index(n) for n in names]
        return np.flatnonzero(np.isin(self.face_group, ids))


def _root(root) -> Path:
    root = Path(root) if root is not None else DEFAULT_ROOT
    if not (root / "base.obj").is_file():
        raise MakeHumanDataError(f"MakeHuman data not found: {root / 'base.obj'} is missing")
    return root


@lru_cache(maxsize=4)
def load_base(root=None) -> MakeHumanBase:
    """Parse ``base.obj`` (cached)."""
    root = _root(root)
    text = (root / "base.obj").read_text()
    verts: list[str] = []
    face_tokens: list[str] = []
    face_groups: list[int] = []
    groups: list[str] = []
    gid = {}
    current = -1
    for line in text.splitlines():
        if line.startswith("v "):
            verts.append(line[2:])
        elif line.startswith("f "):
            face_tokens.append(line[2:])
            face_groups.append(current)
        elif line.startswith("g "):
            name = line[2:].strip()
            if name not in gid:
                gid[name] = len(groups)
                groups.append(name)
            current = gid[name]
    v = np.array(" ".join(verts).split(), dtype=np.float64).reshape(-1, 3) * UNIT
    toks = [t.split() for t in face_tokens]
    if any(len(t) != 4 for t in toks):
        raise MakeHumanDataError(f"{root / 'base.obj'}: expected quads only")
    quads = np.array([int(x.split("/")[0]) - 1 for t in toks for x in t], np.int64).reshape(-1, 4)
    tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    fg = np.asarray(face_groups, np.int64)
    return MakeHumanBase(root, v, tri, np.concatenate([fg, fg]), tuple(groups))


def submesh(vertices: np.ndarray, faces: np.ndarray, face_index: np.ndarray):
    """The triangles ``faces[face_index]`` with only their vertices, re-indexed.
    Returns (vertices, faces, original vertex index of each new vertex)."""
    f = faces[face_index]
    used, inverse = np.unique(f.reshape(-1), return_inverse=True)
    return vertices[used], inverse.reshape(-1, 3).astype(np.int64), used


def cube_centres(base: MakeHumanBase, vertices: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Centre (mean of its distinct vertices) of every ``joint-*`` helper cube, metres."""
    v = base.vertices if vertices is None else vertices
    out = {}
    for k, g in enumerate(base.groups):
        if g.startswith("joint-"):
            idx = np.unique(base.faces[base.face_group == k])
            out[g] = v[idx].mean(axis=0)
    return out


def truth_joints(base: MakeHumanBase, vertices: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Canonical joint name -> true position (metres) for the joints of :data:`TRUTH_CUBES`."""
    cubes = cube_centres(base, vertices)
    return {j: cubes[c] for j, c in TRUTH_CUBES.items()}


@lru_cache(maxsize=32)
def load_target(name: str, root=None) -> tuple[np.ndarray, np.ndarray]:
    """A shape target: (vertex indices (K,), offsets (K, 3) metres)."""
    path = _root(root) / "targets" / f"{name}.target.gz"
    if not path.is_file():
        raise MakeHumanDataError(f"MakeHuman target not found: {path}")
    with gzip.open(path, "rt") as f:
        data = np.array(f.read().split(), dtype=np.float64)
    if data.size % 4:
        raise MakeHumanDataError(f"{path}: expected lines 'vertex dx dy dz'")
    data = data.reshape(-1, 4)
    return data[:, 0].astype(np.int64), data[:, 1:] * UNIT


def body_recipes(root=None) -> dict[str, list[tuple[str, float]]]:
    """``bodies.json``: body name -> [(target name, weight), ...]."""
    path = _root(root) / "bodies.json"
    data = json.loads(path.read_text())
    return {k: [(str(t), float(w)) for t, w in v] for k, v in data["bodies"].items()}


def body_vertices(name: str | None = None, root=None) -> np.ndarray:
    """All base vertices (metres) with the recipe ``name`` of ``bodies.json`` applied
    (None: the plain base mesh)."""
    base = load_base(root)
    v = base.vertices.copy()
    if name is None:
        return v
    recipes = body_recipes(root)
    if name not in recipes:
        raise KeyError(f"bodies.json has no body {name!r} (has {sorted(recipes)})")
    for target, weight in recipes[name]:
        idx, off = load_target(target, root)
        np.add.at(v, idx, weight * off)
    return v


@dataclass(frozen=True, eq=False)
class TruthBody:
    """A MakeHuman body ready to rig: triangle mesh (metres) and its true joints."""

    name: str
    vertices: np.ndarray        # (V, 3)
    faces: np.ndarray           # (F, 3)
    source_index: np.ndarray    # (V,) index of each vertex in base.obj
    joints: dict[str, np.ndarray]

    @property
    def height(self) -> float:
        return float(np.ptp(self.vertices[:, 1]))


def truth_body(name: str | None = None, groups=("body",), root=None) -> TruthBody:
    """The body of recipe ``name`` (None: base mesh) made of ``groups``, with the true
    joint positions moved by the same targets."""
    base = load_base(root)
    v_all = body_vertices(name, root)
    v, f, used = submesh(v_all, base.faces, base.group_faces(groups))
    return TruthBody(name or "base", v, f, used, truth_joints(base, v_all))


@lru_cache(maxsize=2)
def _raw_weights(root=None) -> dict:
    path = _root(root) / "weights.default.json"
    return json.loads(path.read_text())["weights"]


def bone_to_canonical(root=None) -> dict[str, str]:
    """Every bone of ``rig.default.json`` -> its canonical bone (explicit map, else the
    nearest mapped ancestor)."""
    rig = json.loads((_root(root) / "rig.default.json").read_text())
    out: dict[str, str] = {}
    for bone in rig:
        b = bone
        while b and b not in MAKEHUMAN_TO_VRM:
            b = rig[b]["parent"]
        if not b:
            raise MakeHumanDataError(f"rig.default.json: bone {bone!r} has no mapped ancestor")
        out[bone] = MAKEHUMAN_TO_VRM[b]
    return out


def canonical_weights(vertex_count: int | None = None, root=None) -> np.ndarray:
    """MakeHuman's default skinning as a dense (N, J) matrix over the canonical bones
    (columns in :data:`motions.humanoid.CANONICAL_BONES` order): the weights of the
    bones mapped to one canonical bone are summed; rows are renormalised."""
    base = load_base(root)
    n = base.vertices.shape[0] if vertex_count is None else vertex_count
    names = [b for b, _ in CANONICAL_BONES]
    col = {b: i for i, b in enumerate(names)}
    mapping = bone_to_canonical(root)
    w = np.zeros((n, len(names)))
    for bone, pairs in _raw_weights(root).items():
        if not pairs:
            continue
        arr = np.asarray(pairs, np.float64)
        np.add.at(w[:, col[mapping[bone]]], arr[:, 0].astype(np.int64), arr[:, 1])
    s = w.sum(axis=1, keepdims=True)
    return np.divide(w, s, out=np.zeros_like(w), where=s > 0)
