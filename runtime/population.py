"""A crowd's population: which avatar each character is, from the avatar library or
from glTF files, with the default clips retargeted onto each avatar once.

- :meth:`Population.from_library` samples ``count`` characters from the library's
  subjects (uniformly, with replacement) and, per character, the subject's latest
  capture or any of its readable captures (``captures="all"``). Each distinct capture
  is loaded once and becomes a :class:`Kind`: its avatar, its clips retargeted
  (:func:`avatars.animation.retarget_onto`) and prepared for locomotion
  (:class:`runtime.animation.LocomotionClips`).
- :meth:`Population.from_avatars` does the same for avatars in memory and
  :func:`load_gltf_kind` for rigged glTF files (e.g. Khronos' CesiumMan), which can
  join a library crowd with :meth:`Population.add`.
- Retargeting is cached (:class:`RetargetCache`): in memory for the process, and on
  disk as ``retarget/<key>.npz`` (:func:`runtime.cache.cache_folder`: inside a library
  capture's folder, like the LOD cache, and in the user's cache for any other file),
  keyed by the avatar's skeleton, the source clips and the retargeting code;
  :attr:`RetargetCache.computed` counts real retargets.
- Avatars that face +X or another way in their rest pose (CesiumMan faces +X) are
  turned to face +Z first (:func:`face_forward`), the convention every clip assumes.

Characters are ordered by kind (kinds take contiguous index ranges), so per-frame work
loops over the few kinds, never over characters.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from avatars import Avatar, SkinnedMesh
from motions import Clip, humanoid_map, quat
from motions.atomic import atomic_file
from motions.defaults import default_clips

from .animation import AnimationSettings, LocomotionClips
from .cache import cache_folder

#: Bump when the cached retarget files change meaning.
RETARGET_FORMAT = 1
CLIP_KEYS = ("idle", "walk", "run", "jump", "turn")


class PopulationWarning(UserWarning):
    """Captures left out of a crowd (damaged, or not a drivable humanoid)."""


class PopulationError(ValueError):
    """A population cannot be built as asked (empty library, bad count...)."""


@dataclass
class Kind:
    """One avatar of the crowd with its runtime assets.

    name: label (``subject/capture`` or a file name). avatar: facing +Z.
    clips: LocomotionClips on the avatar's skeleton. source: the avatar file, if any.
    retargeted: the retargeted clips by name.
    """

    name: str
    avatar: Avatar
    clips: LocomotionClips
    source: Path | None = None
    retargeted: dict = field(default_factory=dict)
    lods: object = None          # runtime.lod.Lods once built (by the scene)

    @property
    def height(self) -> float:
        v = self.avatar.mesh.vertices
        return float(v[:, 1].max() - v[:, 1].min())


# -- facing ------------------------------------------------------------------------------


def rest_facing(avatar: Avatar) -> float:
    """Heading (radians, 0 = +Z) the avatar faces in its rest pose: the direction from
    the feet to the toes (or, without toes, from the legs' plane: forward = left x up)."""
    sk = avatar.skeleton
    bones = humanoid_map(sk)
    pos = sk.rest_positions
    idx = sk.index
    f = None
    if all(b in bones for b in ("leftFoot", "rightFoot", "leftToes", "rightToes")):
        f = sum(pos[idx[bones[f"{s}Toes"]]] - pos[idx[bones[f"{s}Foot"]]] for s in ("left", "right"))
    if f is None or np.hypot(f[0], f[2]) < 1e-6:
        left = pos[idx[bones["leftUpperLeg"]]] - pos[idx[bones["rightUpperLeg"]]]
        f = np.cross(left, [0.0, 1.0, 0.0])
    return float(np.arctan2(f[0], f[2]))


def face_forward(avatar: Avatar, tolerance: float = np.radians(20.0)) -> Avatar:
    """The avatar turned about +Y to face +Z (unchanged when it already faces within
    ``tolerance``): mesh, normals, inverse binds and the root's rest transform turn
    together, so the bind stays exact."""
    h = rest_facing(avatar)
    if abs(h) <= tolerance:
        return avatar
    q = np.array([0.0, np.sin(-h / 2), 0.0, np.cos(-h / 2)])
    r = quat.to_matrix(q)
    sk = avatar.skeleton
    rt = np.array(sk.rest_translation)
    rr = np.array(sk.rest_rotation)
    for j in sk.roots:
        rt[j] = r @ rt[j]
        rr[j] = quat.multiply(q, rr[j])
    from motions import Skeleton

    sk2 = Skeleton(sk.names, sk.parents, rt, rr)
    m = avatar.mesh
    rot4 = np.eye(4)
    rot4[:3, :3] = r
    ib = (m.inverse_bind.astype(np.float64) @ np.linalg.inv(rot4)).astype(np.float32)
    mesh = replace(m, vertices=(m.vertices.astype(np.float64) @ r.T).astype(np.float32), inverse_bind=ib,
                   normals=(m.vertex_normals.astype(np.float64) @ r.T).astype(np.float32))
    return Avatar(mesh, sk2, {**dict(avatar.meta), "runtime_turned_deg": float(np.degrees(-h))})


# -- the retarget cache ----------------------------------------------------------------------


def _skeleton_digest(skeleton) -> str:
    return hashlib.sha256(json.dumps(skeleton.to_json()).encode()).hexdigest()


def _clips_digest(clips: dict) -> str:
    h = hashlib.sha256()
    for k in sorted(clips):
        c = clips[k]
        h.update(k.encode())
        h.update(np.ascontiguousarray(c.rotations).tobytes())
        h.update(np.ascontiguousarray(c.root_translation).tobytes())
        h.update(repr(c.fps).encode())
    return h.hexdigest()


def _code_digest() -> str:
    here = Path(__file__).resolve().parents[1] / "motions"
    h = hashlib.sha256(str(RETARGET_FORMAT).encode())
    for mod in ("retarget.py", "mapping.py", "ik.py", "contacts.py", "kinematics.py",
                "../avatars/armspace.py", "../avatars/animation.py"):
        p = here / mod
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _mesh_digest(avatar: Avatar) -> str:
    """The mesh's shape and skin: arm space keeps the arms out of this body's torso."""
    m = avatar.mesh
    h = hashlib.sha256()
    for a in (m.vertices, m.faces, m.joints, m.weights):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


class RetargetCache:
    """Clips retargeted onto avatars, computed once (see the module doc).

    computed: retargets actually run; memory_hits, disk_hits: reuses.
    """

    def __init__(self, disk: bool = True):
        self.disk = disk
        self._mem: dict = {}
        self.computed = 0
        self.memory_hits = 0
        self.disk_hits = 0

    def key(self, avatar: Avatar, clips: dict) -> str:
        digest = (_skeleton_digest(avatar.skeleton) + _mesh_digest(avatar) + _clips_digest(clips)
                  + _code_digest())
        return hashlib.sha256(digest.encode()).hexdigest()[:32]

    def get(self, avatar: Avatar, clips: dict, near: Path | None = None) -> dict:
        """{name: Clip on avatar.skeleton} for the clips {name: Clip}."""
        key = self.key(avatar, clips)
        hit = self._mem.get(key)
        if hit is not None:
            self.memory_hits += 1
            return hit
        path = None
        if self.disk and near is not None:
            path = cache_folder(near, "retarget") / f"{key}.npz"
            out = self._load(path, avatar, clips)
            if out is not None:
                self.disk_hits += 1
                self._mem[key] = out
                return out
        from avatars.animation import retarget_onto

        names = list(clips)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = retarget_onto([clips[k] for k in names], avatar)
        out = dict(zip(names, res.clips))
        self.computed += 1
        self._mem[key] = out
        if path is not None:
            try:
                self._save(path, out)
            except OSError as exc:
                warnings.warn(f"could not write the retarget cache {path}: {exc}", stacklevel=2)
        return out

    @staticmethod
    def _save(path: Path, clips: dict) -> None:
        arrays = {}
        for k, c in clips.items():
            arrays[f"{k}.rot"] = c.rotations
            arrays[f"{k}.root"] = c.root_translation
            arrays[f"{k}.fps"] = np.float64(c.fps)
            if c.contacts is not None:
                arrays[f"{k}.contacts"] = c.contacts
        with atomic_file(path, fsync=False) as fh:      # a cache: cheap to redo
            np.savez(fh, names=np.array(list(clips)), **arrays)

    @staticmethod
    def _load(path: Path, avatar: Avatar, clips: dict) -> dict | None:
        if not path.is_file():
            return None
        try:
            with np.load(path) as z:
                names = [str(x) for x in z["names"]]
                if sorted(names) != sorted(clips):
                    return None
                return {k: Clip(avatar.skeleton, float(z[f"{k}.fps"]), z[f"{k}.rot"], z[f"{k}.root"],
                                name=clips[k].name,
                                contacts=z[f"{k}.contacts"] if f"{k}.contacts" in z else None)
                        for k in names}
        except (OSError, KeyError, ValueError, EOFError):
            return None        # damaged: recomputed and rewritten


#: One cache for the process (populations share it unless given their own).
DEFAULT_CACHE = RetargetCache()


def motion_set(replace: dict | None = None) -> dict:
    """The crowd's clips on the canonical skeleton: the default set, with the slots of
    ``replace`` ({slot: Clip}, slots of :data:`CLIP_KEYS`) replaced by those clips (motion
    capture on any humanoid skeleton) converted as the default set is
    (:func:`motions.defaults.convert_clip`: walk, run and turn looped seamlessly, the
    feet kept planted). The locomotion checks the result (walk slower than run, both
    forward); a clip that is not one cycle is refused by the conversion."""
    from motions import Clip
    from motions.defaults import convert_clip

    out = dict(default_clips())
    for slot, clip in (replace or {}).items():
        if slot not in CLIP_KEYS:
            raise PopulationError(f"clip slot {slot!r}: expected one of {', '.join(CLIP_KEYS)}")
        if not isinstance(clip, Clip):
            raise PopulationError(f"clip for {slot!r}: expected a motions.Clip, got {type(clip).__name__}")
        out[slot] = convert_clip(clip, loop=slot in ("walk", "run", "turn")).replace(
            name=f"{slot} ({clip.name})")
    if replace:
        from .animation import LocomotionClips

        LocomotionClips(out, name="the crowd's motion set")     # walk slower than run, both forward
    return out


def _source_clips(clips) -> dict:
    if clips is None:
        clips = default_clips()
    clips = {k: v for k, v in dict(clips).items() if k in CLIP_KEYS}
    missing = [k for k in ("idle", "walk", "run") if k not in clips]
    if missing:
        raise PopulationError(f"clips: need idle, walk and run (missing {missing})")
    return clips


def make_kind(avatar: Avatar, name: str, clips=None, source=None, cache: RetargetCache | None = None,
              settings: AnimationSettings | None = None) -> Kind:
    """A :class:`Kind` of ``avatar`` (turned to face +Z) with ``clips`` (default: the
    default motion set) retargeted onto it through ``cache``."""
    cache = DEFAULT_CACHE if cache is None else cache
    avatar = face_forward(avatar)
    src = _source_clips(clips)
    out = cache.get(avatar, src, near=source)
    return Kind(name, avatar, LocomotionClips(out, settings or AnimationSettings(), name=name),
                Path(source) if source is not None else None, out)


def load_gltf_kind(path, clips=None, cache: RetargetCache | None = None, name: str | None = None) -> Kind:
    """A kind from a rigged glTF/GLB file (its own animations are not used)."""
    from avatars import gltf

    path = Path(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        avatar, _ = gltf.read(path)
    return make_kind(avatar, name or path.stem, clips, source=path, cache=cache)


# -- populations -------------------------------------------------------------------------------


@dataclass
class Population:
    """Characters and their kinds. kind_of: (N,) kind index, ordered by kind.
    scale: (N,) uniform scale of each character (1 = the avatar's own size)."""

    kinds: list
    kind_of: np.ndarray
    scale: np.ndarray
    cache: RetargetCache

    @property
    def count(self) -> int:
        return len(self.kind_of)

    def ranges(self) -> list[tuple[int, int]]:
        """(start, stop) of each kind's characters."""
        counts = np.bincount(self.kind_of, minlength=len(self.kinds))
        ends = np.cumsum(counts)
        return [(int(e - c), int(e)) for c, e in zip(counts, ends)]

    def add(self, kind: Kind, count: int) -> Population:
        """A population with ``count`` more characters of ``kind`` (e.g. glTF guests)."""
        if count < 0:
            raise PopulationError(f"count {count}: must be >= 0")
        k = len(self.kinds)
        return Population(self.kinds + [kind], np.concatenate([self.kind_of, np.full(count, k)]),
                          np.concatenate([self.scale, np.ones(count)]), self.cache)

    @classmethod
    def from_avatars(cls, avatars, count: int, seed: int = 0, clips=None, names=None,
                     cache: RetargetCache | None = None, sources=None) -> Population:
        """``count`` characters drawn uniformly from ``avatars`` (a list)."""
        avatars = list(avatars)
        if not avatars:
            raise PopulationError("from_avatars: no avatars given")
        if count < 1:
            raise PopulationError(f"count {count}: need at least one character")
        cache = DEFAULT_CACHE if cache is None else cache
        names = names or [f"avatar{i}" for i in range(len(avatars))]
        sources = sources or [None] * len(avatars)
        rng = np.random.default_rng(seed)
        pick = np.sort(rng.integers(0, len(avatars), count))
        used = np.unique(pick)
        kinds = [make_kind(avatars[u], names[u], clips, sources[u], cache) for u in used]
        remap = np.full(len(avatars), -1)
        remap[used] = np.arange(len(used))
        return cls(kinds, remap[pick], np.ones(count), cache)

    @classmethod
    def from_library(cls, library=None, count: int = 100, seed: int = 0, captures: str = "latest",
                     clips=None, cache: RetargetCache | None = None, progress: bool = False) -> Population:
        """``count`` characters sampled from a library (an :class:`avatars.library.Library`
        or a path; None: the default library). captures: ``"latest"`` (each subject's
        newest readable capture) or ``"all"`` (any readable capture of the subject)."""
        from avatars.library import Library

        if captures not in ("latest", "all"):
            raise PopulationError(f"captures {captures!r}: expected 'latest' or 'all'")
        if count < 1:
            raise PopulationError(f"count {count}: need at least one character")
        lib = library if isinstance(library, Library) else Library.open(library)
        cache = DEFAULT_CACHE if cache is None else cache
        rng = np.random.default_rng(seed)
        pools = []
        for subj in lib.subjects():
            caps = [c for c in lib.captures(subj.id) if c.error is None]
            if not caps:
                continue
            pools.append(caps[-1:] if captures == "latest" else caps)
        if not pools:
            raise PopulationError(f"library {str(lib.root)!r} has no subject with a readable capture; "
                                  f"add one with 'avatar capture' or 'avatar library add'")
        subj = rng.integers(0, len(pools), count)
        chosen = [pools[s][int(rng.integers(0, len(pools[s])))] for s in subj]   # sampling, not per frame
        keys = sorted({(c.subject_id, c.id) for c in chosen})
        index = {k: i for i, k in enumerate(keys)}
        kinds, bad = [], []
        it = keys
        if progress:
            from tqdm import tqdm

            it = tqdm(keys, desc="loading avatars", unit="avatar")
        for sid, cid in it:
            cap = next(c for c in chosen if (c.subject_id, c.id) == (sid, cid))
            try:
                av = lib.load(cap)
                kinds.append(make_kind(av, f"{sid}/{cid}", clips, source=cap.path / "avatar.glb",
                                       cache=cache))
            except ValueError as exc:      # damaged, or not a humanoid the clips can drive
                bad.append(f"{sid}/{cid}: {exc}")
                kinds.append(None)
        ok = np.array([k is not None for k in kinds])
        if not ok.any():
            raise PopulationError("no sampled capture could be used: " + "; ".join(bad))
        if bad:
            import warnings

            warnings.warn(f"left out of the crowd ({len(bad)} of {len(kinds)} captures): "
                          + "; ".join(b.split(": ")[0] + ": " + b.split(": ", 1)[1][:120] for b in bad),
                          PopulationWarning, stacklevel=2)
        kind_idx = np.array([index[(c.subject_id, c.id)] for c in chosen])
        # characters of unusable captures are drawn again from the usable ones (count kept)
        usable = np.flatnonzero(ok)
        lost = ~ok[kind_idx]
        kind_idx[lost] = usable[rng.integers(0, len(usable), int(lost.sum()))]
        remap = np.cumsum(ok) - 1
        kind_of = np.sort(remap[kind_idx])
        return cls([k for k in kinds if k is not None], kind_of, np.ones(len(kind_of)), cache)


# -- a built-in character ----------------------------------------------------------------------


def mannequin_avatar(height: float = 1.75, segments: int = 14, rings: int = 6,
                     color=(188, 160, 140)) -> Avatar:
    """A rigged mannequin on the canonical skeleton: one capsule per bone (rigidly
    skinned, blended across each joint), about 3,000 vertices at the defaults. The
    crowd's stand-in character when no library or glTF is given."""
    from motions import canonical_skeleton

    sk = canonical_skeleton(height)
    pos = sk.rest_positions
    s = height / 1.75
    radius = {"hips": 0.11, "spine": 0.12, "chest": 0.13, "upperChest": 0.13, "neck": 0.05, "head": 0.095,
              "Shoulder": 0.05, "UpperArm": 0.045, "LowerArm": 0.038, "Hand": 0.035, "UpperLeg": 0.07,
              "LowerLeg": 0.05, "Foot": 0.04, "Toes": 0.03}
    verts, faces, joints, weights = [], [], [], []
    off = 0
    ring_a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    for j, name in enumerate(sk.names):
        kids = sk.children[j]
        key = next((k for k in radius if name.endswith(k) or name == k), None)
        r = radius.get(key, 0.05) * s
        a = pos[j]
        if name == "head":
            b = a + np.array([0.0, 0.2 * s, 0.0])
        elif name.endswith("Toes"):
            b = a + np.array([0.0, 0.0, 0.06 * s])
        elif name.endswith("Hand"):
            b = a + np.sign(a[0]) * np.array([0.12 * s, 0.0, 0.0])
        elif name.endswith("Foot"):
            b = pos[kids[0]] if kids else a + np.array([0, 0, 0.1 * s])
        elif kids:
            b = pos[kids[0]] if name != "upperChest" else pos[sk.index["neck"]]
        else:
            continue
        axis = b - a
        length = float(np.linalg.norm(axis))
        if length < 1e-6:
            continue
        z = axis / length
        x = np.cross(z, [0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        t = np.linspace(0.0, 1.0, rings)
        # capsule: a cylinder with hemispherical caps made by shrinking the end rings
        cap = np.concatenate([[0.35, 0.8], np.ones(rings), [0.8, 0.35]])
        tt = np.concatenate([[-0.6 * r / length, -0.25 * r / length], t, [1 + 0.25 * r / length,
                                                                          1 + 0.6 * r / length]])
        nr = len(tt)
        ring = (np.cos(ring_a)[:, None] * x + np.sin(ring_a)[:, None] * y)             # (S, 3)
        v = a + tt[:, None, None] * axis + (cap[:, None, None] * r) * ring[None]
        v = v.reshape(-1, 3)
        tips = [a + (tt[0] - 0.3 * r / length) * axis, a + (tt[-1] + 0.3 * r / length) * axis]
        v = np.concatenate([v, tips])
        f = []
        for i in range(nr - 1):
            for k in range(segments):
                p0 = i * segments + k
                p1 = i * segments + (k + 1) % segments
                q0, q1 = p0 + segments, p1 + segments
                f += [(p0, p1, q1), (p0, q1, q0)]
        c0, c1 = nr * segments, nr * segments + 1
        for k in range(segments):
            f.append((c0, (k + 1) % segments, k))
            base = (nr - 1) * segments
            f.append((c1, base + k, base + (k + 1) % segments))
        f = np.array(f) + off
        # weights: rigid on this joint, blended with the parent near the start
        par = sk.parents[j]
        along = np.concatenate([np.repeat(tt, segments), [tt[0], tt[-1]]])
        wj = np.clip(0.5 + along / 0.3, 0.0, 1.0) if par >= 0 else np.ones(len(v))
        jt = np.zeros((len(v), 4), np.int64)
        wt = np.zeros((len(v), 4))
        jt[:, 0], wt[:, 0] = j, wj
        jt[:, 1], wt[:, 1] = max(par, 0), 1.0 - wj
        verts.append(v)
        faces.append(f)
        joints.append(jt)
        weights.append(wt)
        off += len(v)
    v = np.concatenate(verts).astype(np.float32)
    f = np.concatenate(faces).astype(np.uint32)
    from avatars import normalize_weights

    jt, wt = normalize_weights(np.concatenate(joints), np.concatenate(weights))
    col = np.tile(np.array([*color, 255], np.uint8), (len(v), 1))
    ib = np.linalg.inv(sk.rest_global).astype(np.float32)
    mesh = SkinnedMesh(v, f, jt, wt, ib, colors=col)
    return Avatar(mesh, sk, {"kind": "mannequin", "height": height})
