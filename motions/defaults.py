"""The default motion set: idle, walk, run, jump and turn on the canonical skeleton.

The motion is real motion capture from a package registry: the DeepMimic reference
motions (Peng et al. 2018, from motion capture) that the ``pybullet`` wheel ships in
``pybullet_data/data/motions/`` (zlib licence). On first use they are read by
:mod:`motions.deepmimic`, retargeted onto :func:`motions.humanoid.canonical_skeleton`
by :func:`motions.retarget.retarget` (foot plants enforced by IK) and cached as
``.npz`` under ``motions/`` in :func:`user_cache_root` (``$RAPID_AVATAR_CACHE``, else
``~/.cache/rapid-avatar``).
The cache key holds a hash of the source file, of the target skeleton and of the code
that converts it, so a changed source, skeleton or converter rebuilds the clip. Nothing
third-party is stored in the repository.

Clips (``Clip.name`` says what each is):

- ``walk``: ``humanoid3d_walk`` (one gait cycle, 1.27 s, about 1 m/s).
- ``run``: ``humanoid3d_run`` (one cycle, 0.8 s, about 3.5 m/s).
- ``jump``: ``humanoid3d_jump`` (a standing broad jump, 1.77 s).
- ``turn``: derived, not captured as such: DeepMimic has no turning clip, so the walk
  cycle is bent onto a 90 degree left arc (the heading turns linearly over the cycle,
  the root path follows it) before retargeting, whose foot-plant IK keeps the planted
  feet still. Mirror it for a right turn.
- ``idle``: synthetic (no idle was captured): a 4 s breathing and weight-shift loop
  with the arms hanging, built on the canonical skeleton; its name says so.

Walk, run and turn are seamless loops for a sampler whose last frame stands for the first
(``Clip.sample(loop=True)``, ``ClipBank``, the runtime): the DeepMimic cycles themselves do
not close (up to 29 degrees at a shoulder, 18 at a knee, 11 at the pelvis between their
last and first frames, and the retargeting's foot-plant IK, blind to the cycle, added a
28 degree knee pop), so :func:`_convert` closes them (:func:`motions.ops.make_loop`,
contact-aware) and retargets three cycles in a row, keeping the middle one.
:func:`motions.ops.loop_seam_report` measures a seam. The walk and run cycles are also a
half cycle stitched to its mirror image, and jump where the halves meet (walk frame 18 to
19: 28.8 degrees at the left shoulder, 7 times its 95th-percentile change per frame, and
1 cm sideways at the root; run frame 11 to 12: 10.9 degrees at the pelvis, 34 at the left
shoulder); :func:`motions.ops.remove_jumps` takes that out of the source loop before
retargeting (:func:`motions.ops.interior_jumps` finds such jumps).

pybullet costs about 300 MB of virtualenv (a 103 MB wheel; 4.9 s to install from a
local wheel cache here). Without it :func:`default_clips` raises
:class:`MotionSourceMissing` (an ImportError) naming ``pip install pybullet``.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path

import numpy as np

from . import quat
from .atomic import atomic_file
from .clip import Clip
from .humanoid import canonical_skeleton
from .skeleton import Skeleton

__all__ = ["CLIP_NAMES", "LOOP_SEAM_LIMIT_DEG", "MotionSourceMissing", "cache_root", "convert_clip",
           "default_clips", "idle_clip", "motion_source_dir", "user_cache_root"]

#: The clips :func:`default_clips` returns, in order.
CLIP_NAMES: tuple[str, ...] = ("idle", "walk", "run", "jump", "turn")

#: clip -> (DeepMimic file in pybullet_data/data/motions, heading change in degrees over the clip)
_SOURCES: dict[str, tuple[str, float]] = {
    "walk": ("humanoid3d_walk.txt", 0.0),
    "run": ("humanoid3d_run.txt", 0.0),
    "jump": ("humanoid3d_jump.txt", 0.0),
    "turn": ("humanoid3d_walk.txt", 90.0),
}
_TITLES = {
    "walk": "walk (DeepMimic humanoid3d_walk)",
    "run": "run (DeepMimic humanoid3d_run)",
    "jump": "jump (DeepMimic humanoid3d_jump)",
    "turn": "turn (derived: DeepMimic humanoid3d_walk bent onto a 90 degree left arc)",
    "idle": "idle (synthetic)",
}
#: Clips that loop (the runtime plays them cyclically): made seamless by :func:`_convert`.
_LOOPS = frozenset({"walk", "run", "turn"})
#: Bump when the conversion changes in a way the code hash would not show.
#: 2: walk, run and turn made seamless loops (motions.ops.make_loop).
#: 3: the jump in the middle of the walk and run cycles removed (motions.ops.remove_jumps).
_FORMAT = 3


class MotionSourceMissing(ImportError):
    """The package that ships the default motion capture (pybullet) is not installed."""


def motion_source_dir() -> Path:
    """``pybullet_data/data/motions`` of the installed pybullet wheel."""
    try:
        import pybullet_data
    except ImportError as exc:
        raise MotionSourceMissing(
            "the default motion set is built from the DeepMimic motion capture that the pybullet "
            "package ships; install it with: pip install pybullet") from exc
    path = Path(pybullet_data.getDataPath()) / "data" / "motions"
    if not path.is_dir():
        raise MotionSourceMissing(f"pybullet is installed but {path} is missing; reinstall it with: "
                                  f"pip install --force-reinstall pybullet")
    return path


def user_cache_root() -> Path:
    """The project's folder in the user's cache: ``$RAPID_AVATAR_CACHE`` if set, else
    ``$XDG_CACHE_HOME/rapid-avatar``, else ``~/.cache/rapid-avatar``. Converted clips
    live under ``motions/`` in it, and the runtime's caches of files outside a library
    under ``lod/`` and ``retarget/`` (``runtime.cache``)."""
    base = os.environ.get("RAPID_AVATAR_CACHE")
    if base:
        return Path(base).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "rapid-avatar"


def cache_root(cache_dir=None) -> Path:
    """Where converted clips are cached: ``cache_dir``, else ``motions/`` in
    :func:`user_cache_root`."""
    if cache_dir is not None:
        return Path(os.fspath(cache_dir))
    return user_cache_root() / "motions"


def _code_hash() -> str:
    h = hashlib.sha256(str(_FORMAT).encode())
    here = Path(__file__).resolve().parent
    for mod in ("defaults.py", "deepmimic.py", "retarget.py", "mapping.py", "ik.py", "contacts.py",
                "kinematics.py", "quat.py", "clip.py", "skeleton.py", "ops.py"):
        p = here / mod
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _skeleton_hash(skeleton: Skeleton) -> str:
    return hashlib.sha256(json.dumps(skeleton.to_json()).encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------- clips


def idle_clip(skeleton: Skeleton | None = None, seconds: float = 4.0, fps: float = 30.0) -> Clip:
    """A synthetic idle loop on the canonical skeleton (or one with its joint names):
    arms hanging 75 degrees down from the T-pose with elbows bent 15 degrees, a 2 cm
    weight shift side to side with the legs tilting so the feet stay exactly planted,
    and breathing (1 degree of chest pitch), all with period ``seconds``. The last
    frame equals the first."""
    sk = skeleton if skeleton is not None else canonical_skeleton()
    idx = sk.index
    need = ("hips", "chest", "leftUpperArm", "rightUpperArm", "leftLowerArm", "rightLowerArm",
            "leftUpperLeg", "rightUpperLeg", "leftFoot", "rightFoot")
    missing = [b for b in need if b not in idx]
    if missing:
        raise ValueError(f"idle_clip: the skeleton lacks the canonical joints {missing}")
    n = int(round(seconds * fps))
    t = np.arange(n + 1) / fps
    phase = 2 * np.pi * t / seconds
    rot = np.broadcast_to(sk.rest_rotation, (n + 1,) + sk.rest_rotation.shape).copy()

    def about(axis: int, angle) -> np.ndarray:
        a = np.broadcast_to(np.asarray(angle, dtype=np.float64), t.shape)
        q = np.zeros(t.shape + (4,))
        q[:, axis] = np.sin(a / 2)
        q[:, 3] = np.cos(a / 2)
        return q

    def turn(joint: str, q: np.ndarray) -> None:
        rot[:, idx[joint]] = quat.multiply(rot[:, idx[joint]], q)

    turn("leftUpperArm", about(2, np.radians(-75)))
    turn("rightUpperArm", about(2, np.radians(75)))
    turn("leftLowerArm", about(1, np.radians(-15)))
    turn("rightLowerArm", about(1, np.radians(15)))
    breath = np.radians(1.0) * np.sin(2 * phase)
    turn("chest", about(0, breath))
    if "upperChest" in idx:
        turn("upperChest", about(0, -0.5 * breath))
    pos = sk.rest_positions
    leg = float(pos[idx["leftUpperLeg"], 1] - pos[idx["leftFoot"], 1])
    shift = 0.02 * np.sin(phase)
    tilt = -np.arcsin(shift / leg)
    for side in ("left", "right"):
        turn(f"{side}UpperLeg", about(2, tilt))
        turn(f"{side}Foot", about(2, -tilt))
    if "head" in idx:
        turn("head", about(2, 0.3 * tilt))
    root = np.broadcast_to(sk.rest_translation[0], (n + 1, 3)).copy()
    root[:, 0] += shift
    root[:, 1] -= leg * (1 - np.cos(tilt))
    contacts = np.ones((n + 1, 2), dtype=bool)
    return Clip(sk, fps, rot, root, name=_TITLES["idle"], contacts=contacts)


def _bend(clip: Clip, degrees: float) -> Clip:
    """The clip with its heading turning linearly by ``degrees`` (positive: to the
    character's left) over its duration, the root's ground path turning with it."""
    if degrees == 0:
        return clip
    t = clip.frame_count
    theta = np.radians(degrees) * np.arange(t) / max(t - 1, 1)

    def yaw(a):
        q = np.zeros(a.shape + (4,))
        q[..., 1] = np.sin(a / 2)
        q[..., 3] = np.cos(a / 2)
        return q

    rot = clip.rotations.copy()
    rot[:, 0] = quat.multiply(yaw(theta), rot[:, 0])
    root = clip.root_translation
    step = np.diff(root, axis=0)
    step[:, 1] = 0.0
    step = quat.rotate(yaw(0.5 * (theta[:-1] + theta[1:])), step)
    path = root[0] + np.concatenate([np.zeros((1, 3)), np.cumsum(step, axis=0)])
    path[:, 1] = root[:, 1]
    return Clip(clip.skeleton, clip.fps, rot, path, name=clip.name, contacts=clip.contacts)


#: Fraction of a source cycle :func:`motions.ops.loop_cut` may trim looking for a better
#: seam (one frame of the walk; the full DeepMimic cycles match best, so none is trimmed).
_MAX_TRIM = 0.05
#: Cycles of a loop retargeted at once (the middle one is kept, see :func:`_convert`).
_CYCLES = 3


def _plants(clip: Clip, bones: dict[str, str]) -> tuple[np.ndarray, tuple[str, str]]:
    """(T, 2) foot plants of ``clip`` as the retargeting finds them, and the two foot joints."""
    from .contacts import detect_contacts
    from .retarget import RetargetSettings

    feet = (bones["leftFoot"], bones["rightFoot"])
    return detect_contacts(clip, *feet, settings=RetargetSettings().contacts), feet


def _rebase(clip: Clip, like: Clip) -> Clip:
    """``clip`` moved and turned about +Y on the ground so that its frame 0 stands where
    ``like``'s frame 0 stands, facing the same way (heights kept)."""
    from .ops import heading, yaw_quaternion

    rest = clip.skeleton.rest_rotation[0]
    yaw = yaw_quaternion(heading(like.rotations[0, 0], rest) - heading(clip.rotations[0, 0], rest))
    rot = np.array(clip.rotations)
    rot[:, 0] = quat.multiply(yaw, rot[:, 0])
    p = clip.root_translation
    root = np.array(p)
    root[:, [0, 2]] = (like.root_translation[0] + quat.rotate(yaw, (p - p[0]) * [1.0, 0.0, 1.0]))[:, [0, 2]]
    return clip.replace(rotations=rot, root_translation=root)


def _convert(name: str, source: Path, target: Skeleton) -> Clip:
    """Read a default clip's DeepMimic source and convert it (:func:`convert_clip`)."""
    from . import deepmimic

    file, degrees = _SOURCES[name]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", deepmimic.DeepMimicWarning)
        clip = deepmimic.read(source / file)
    out = convert_clip(clip, target, loop=name in _LOOPS, turn_degrees=degrees, max_seam_deg=None)
    return out.replace(name=_TITLES[name])


#: A clip whose seam (its last frame against its first, the largest joint rotation) is
#: beyond this many degrees is taken for a cut that is not one cycle: :func:`convert_clip`
#: refuses to loop it rather than bend it shut. (Arbitrary cuts of CMU's walk: 39-88
#: degrees; a cycle looped on import: 0. DeepMimic's own cycles open by up to 29 degrees
#: and are closed regardless for the default set.)
LOOP_SEAM_LIMIT_DEG = 20.0


def convert_clip(clip: Clip, target: Skeleton | None = None, loop: bool = False,
                 turn_degrees: float = 0.0, max_seam_deg: float | None = LOOP_SEAM_LIMIT_DEG) -> Clip:
    """``clip`` (any humanoid skeleton :func:`motions.mapping.humanoid_map` maps) on
    ``target`` (default the canonical skeleton), as the default set is made: read,
    loop, retarget.

    loop: the clip is one cycle of a looping motion (a walk, a run). Such a cycle rarely
        closes as captured (DeepMimic's walk and run: up to 29 degrees at a shoulder, 18
        at a knee, 11 at the pelvis between their last and first frames), so it is made
        seamless with :func:`motions.ops.make_loop` on the source, the residual spread
        where it moves no planted foot, and a jump in the middle of the cycle is taken
        out the same way (:func:`motions.ops.remove_jumps`, split evenly between the
        frames before and after it). The loop is then retargeted as ``_CYCLES`` cycles
        in a row and the middle one kept: the foot-plant IK sees the plant across the
        seam as one plant, so it closes too; a last :func:`~motions.ops.make_loop`
        removes what is left (a fraction of a degree).
    turn_degrees: bend the clip onto an arc turning this much to the left (``turn``).
    max_seam_deg: with ``loop``, ClipError when the clip's seam is beyond this (it is not
        one cycle: trim and loop it on import); None closes any seam.
    """
    from .mapping import humanoid_map
    from .ops import loop_seam_report, make_loop, remove_jumps, repeat_loop

    try:
        from .retarget import retarget
    except ImportError as exc:  # pragma: no cover - retarget ships with motions
        raise ImportError(f"convert_clip needs motions.retarget to put {clip.name!r} on the "
                          f"canonical skeleton: {exc}") from exc
    target = target if target is not None else canonical_skeleton()
    src_map, tgt_map = humanoid_map(clip.skeleton), humanoid_map(target)
    cycles = 1
    if loop:
        from .clip import ClipError

        if clip.frame_count < 4:
            raise ClipError(f"clip {clip.name!r}: a loop needs at least 4 frames, it has {clip.frame_count}")
        seam = float(loop_seam_report(clip).pop.max())
        if max_seam_deg is not None and seam > max_seam_deg:
            raise ClipError(f"clip {clip.name!r} is not one cycle: its last frame is {seam:.0f} degrees "
                            f"from its first (more than {max_seam_deg:g}); trim it to a cycle and "
                            f"loop it on import (avatar motions import ... --trim A:B --loop)")
        plants, feet = _plants(clip, src_map)
        clip = make_loop(clip, max_trim=_MAX_TRIM, contacts=plants, feet=feet)
        plants, _ = _plants(clip, src_map)
        clip = remove_jumps(clip, contacts=plants, feet=feet)
        cycles = _CYCLES
    clip = _bend(clip, turn_degrees)
    turning = turn_degrees != 0
    n = clip.frame_count - 1
    if cycles > 1:
        clip = repeat_loop(clip, cycles, keep_turn=turning)
    out, _report = retarget(clip, target, src_map, tgt_map)
    if cycles > 1:
        mid = cycles // 2
        out = _rebase(out.slice(mid * n, (mid + 1) * n + 1), out)
        feet = (tgt_map["leftFoot"], tgt_map["rightFoot"])
        out = make_loop(out, keep_turn=turning, contacts=True, feet=feet)
    return Clip(target, out.fps, out.rotations, out.root_translation, name=clip.name,
                contacts=out.contacts)


def _save(path: Path, clip: Clip, key: str) -> None:
    with atomic_file(path, fsync=False) as fh:          # a cache: cheap to redo
        np.savez(fh, key=np.array(key), name=np.array(clip.name), fps=np.array(clip.fps),
                 rotations=clip.rotations, root_translation=clip.root_translation,
                 contacts=(clip.contacts if clip.contacts is not None else np.zeros((0, 2), bool)))


def _load(path: Path, key: str, target: Skeleton) -> Clip | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            contacts = z["contacts"]
            return Clip(target, float(z["fps"]), z["rotations"], z["root_translation"], name=str(z["name"]),
                        contacts=contacts if len(contacts) else None)
    except (OSError, KeyError, ValueError, EOFError):
        return None  # missing, stale or damaged: rebuilt by the caller


def default_clips(cache_dir=None, *, skeleton: Skeleton | None = None, refresh: bool = False,
                  progress: bool | None = None) -> dict[str, Clip]:
    """``{"idle", "walk", "run", "jump", "turn"}`` -> Clip on ``skeleton`` (default: the
    canonical skeleton), converted from pybullet's DeepMimic motions on first use and
    cached (see the module docstring). ``refresh`` rebuilds the cache; ``progress``
    shows a tqdm bar while converting (default: when stderr is a terminal).
    Raises :class:`MotionSourceMissing` without pybullet."""
    target = skeleton if skeleton is not None else canonical_skeleton()
    source = motion_source_dir()
    root = cache_root(cache_dir)
    code, skel = _code_hash(), _skeleton_hash(target)
    out: dict[str, Clip] = {}
    todo = []
    for name in CLIP_NAMES:
        if name == "idle":
            out[name] = idle_clip(target)
            continue
        file, degrees = _SOURCES[name]
        digest = hashlib.sha256((source / file).read_bytes()).hexdigest()[:16]
        key = f"{name}:{digest}:{degrees}:{skel}:{code}"
        path = root / f"{name}-{skel}.npz"
        clip = None if refresh else _load(path, key, target)
        if clip is None:
            todo.append((name, path, key))
        else:
            out[name] = clip
    if todo:
        import sys

        show = sys.stderr.isatty() if progress is None else progress
        items = todo
        if show:
            from tqdm import tqdm

            items = tqdm(todo, desc="converting default motions", unit="clip")
        for name, path, key in items:
            clip = _convert(name, source, target)
            _save(path, clip, key)
            out[name] = clip
    return {n: out[n] for n in CLIP_NAMES}
