"""Motion onto avatars: load clips from any supported source and retarget them onto an
avatar's own skeleton. This is where ``motions`` (which never imports ``avatars``) and
the glTF reader meet, so the command line only calls these functions.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

from motions import Clip, bvh, deepmimic, humanoid_map
from motions.defaults import CLIP_NAMES, default_clips
from motions.retarget import RetargetReport, RetargetSettings, retarget
from motions.store import MotionStore

from . import gltf
from .avatar import Avatar

MOTION_SUFFIXES = {".bvh": "BVH", ".glb": "glTF", ".gltf": "glTF", ".txt": "DeepMimic",
                   ".json": "DeepMimic", ".vrma": "VRM Animation"}


class MotionSourceError(ValueError):
    """A motion source that is neither a readable file nor a known clip name."""


def load_motion(source, *, scale: float = 1.0, up: str = "y", fps: float | None = None,
                store: MotionStore | None = None) -> list[Clip]:
    """Clips from ``source``: a ``.bvh``, ``.glb``/``.gltf`` (its animations), VRM Animation
    ``.vrma`` or DeepMimic ``.txt``/``.json`` file, or the name of a stored or default clip.

    scale, up, fps: for BVH only (units to metres, the file's up axis, a frame-rate
    override for files whose header is wrong).
    """
    path = Path(str(source))
    suffix = path.suffix.lower()
    if suffix in MOTION_SUFFIXES:
        if not path.is_file():
            raise FileNotFoundError(f"motion file {str(path)!r} does not exist")
        if suffix == ".bvh":
            return [bvh.read(path, scale=scale, up=up, fps=fps)]
        if suffix == ".vrma":
            from .vrma import read_vrma

            return [read_vrma(path)]
        if suffix in (".glb", ".gltf"):
            _avatar, clips = gltf.read(path)
            if not clips:
                raise MotionSourceError(f"{path.name}: the file has no animations")
            return clips
        return [deepmimic.read(path)]
    name = str(source)
    if store is not None and store.root.is_dir() and name in store.names():
        return [store.load(name)]
    if name in CLIP_NAMES:
        return [default_clips()[name]]
    stored = store.names() if store is not None else []
    raise MotionSourceError(
        f"motion {name!r}: not a file ({', '.join(sorted(MOTION_SUFFIXES))}) and not a known "
        f"clip (default: {', '.join(CLIP_NAMES)}; stored: {', '.join(stored) or 'none'})")


def load_one_motion(source, what: str, **kwargs) -> Clip:
    """The one clip of ``source`` (:func:`load_motion`'s sources and ``kwargs``); a
    MotionSourceError naming ``what`` when the file holds several."""
    clips = load_motion(source, **kwargs)
    if len(clips) != 1:
        raise MotionSourceError(f"{what}: {source} holds {len(clips)} clips; import the one to use with "
                                f"'avatar motions import' and name it")
    return clips[0]


@dataclass(frozen=True)
class RetargetResult:
    """Clips on the avatar's skeleton and what retargeting measured for each.

    arm_space: per clip, how deep the arms went into the torso before and after
    :func:`avatars.armspace.arm_space` and the abduction it added (None: not applied;
    ``arm_space_note`` then says why when it could not be)."""

    clips: list[Clip]
    reports: list[RetargetReport]
    seconds: float
    arm_space: list | None = None
    arm_space_note: str | None = None

    def to_json(self) -> dict:
        rows = []
        for k, (c, r) in enumerate(zip(self.clips, self.reports)):
            row = {"name": c.name, "frames": c.frame_count, "fps": c.fps, "duration_s": c.duration,
                   **r.to_json()}
            if self.arm_space is not None:
                row["arm_space"] = self.arm_space[k].to_json()
            rows.append(row)
        out = {"seconds": self.seconds, "clips": rows}
        if self.arm_space_note:
            out["arm_space_note"] = self.arm_space_note
        return out


def retarget_onto(clips, avatar: Avatar, *, ik: bool = True, source_map=None,
                  target_map=None, settings: RetargetSettings | None = None,
                  arm_space: bool = True) -> RetargetResult:
    """Retarget each clip onto ``avatar.skeleton`` (maps: :func:`motions.humanoid_map`,
    with optional override dicts or JSON files); ``arm_space``: then keep the arms out
    of the avatar's torso (:func:`avatars.armspace.arm_space`; skipped, with a note,
    for a mesh without a torso and arms to tell apart)."""
    from .armspace import ArmSpaceError
    from .armspace import arm_space as clear_arms

    t0 = time.perf_counter()
    target = humanoid_map(avatar.skeleton, target_map)
    out, reports = [], []
    for clip in clips:
        source = humanoid_map(clip.skeleton, source_map)
        new, report = retarget(clip, avatar.skeleton, source, target, ik=ik, settings=settings)
        out.append(new)
        reports.append(report)
    spaces, note = None, None
    if arm_space and out:
        try:
            out, spaces = clear_arms(avatar, out)
        except ArmSpaceError as exc:
            note = f"arm space not applied: {exc}"
    return RetargetResult(out, reports, time.perf_counter() - t0, spaces, note)


def motion_set_onto(avatar: Avatar, clips: dict | None = None) -> tuple[list[Clip], dict]:
    """A named set of clips (default: the default motion set, idle, walk, run, jump,
    turn) retargeted onto ``avatar``, each clip named by its key (the glTF animation's
    name), and the figures a build or rig report keeps: seconds, and per clip its
    frames, duration and foot sliding after IK (mm) and largest bone-direction error."""
    source = dict(clips) if clips is not None else default_clips()
    result = retarget_onto(list(source.values()), avatar)
    named = [c if c.name == k else replace(c, name=k) for c, k in zip(result.clips, source)]
    figures = {"seconds": round(result.seconds, 4), "clips": {
        k: {"frames": c.frame_count, "duration_s": round(c.duration, 4),
            "sliding_after_mm": [round(float(x), 3) for x in r.sliding_after_mm],
            "direction_error_max_deg": round(float(r.direction_error_max_deg), 3)}
        for k, c, r in zip(source, result.clips, result.reports)}}
    for k, space in zip(source, result.arm_space or ()):
        figures["clips"][k]["arm_space"] = space.to_json()
    if result.arm_space_note:
        figures["arm_space_note"] = result.arm_space_note
    return named, figures


def retarget_file(source, onto, out, *, scale: float = 1.0, up: str = "y",
                  fps: float | None = None, ik: bool = True, store: MotionStore | None = None,
                  source_map=None, target_map=None, report=None, arm_space: bool = True) -> RetargetResult:
    """Write ``out`` (glTF/GLB): the mesh and skin of ``onto`` with ``source``'s motion
    retargeted onto it; optionally a JSON report (sliding before/after IK, bone-direction
    error, arm space, timings)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", gltf.GltfWarning)
        avatar, _ = gltf.read(onto)
    clips = load_motion(source, scale=scale, up=up, fps=fps, store=store)
    result = retarget_onto(clips, avatar, ik=ik, source_map=source_map, target_map=target_map,
                           arm_space=arm_space)
    gltf.write(out, avatar, result.clips)
    if report is not None:
        Path(report).write_text(json.dumps({"source": str(source), "onto": str(onto),
                                            "out": str(out), **result.to_json()}, indent=2))
    return result


#: units a written BVH file may use, and metres per unit
BVH_UNITS = {"cm": 0.01, "m": 1.0}


def leaf_tips(avatar: Avatar) -> dict:
    """{joint name: (3,) metres} for each leaf joint of ``avatar``'s skeleton (head,
    hands, toes): from the joint to the farthest vertex it moves most, along the bone
    that leads to it, in the joint's own rest frame; what a BVH file's End Sites hold,
    so that the last bones of a chain have a length in the tools that draw bones
    (Blender, MotionBuilder). A leaf no vertex follows most gets none."""
    import numpy as np

    from motions import quat

    skel, mesh = avatar.skeleton, avatar.mesh
    rest = skel.rest_global
    owner = mesh.joints[np.arange(len(mesh.joints)), np.argmax(mesh.weights, axis=1)]
    tips = {}
    for j, kids in enumerate(skel.children):
        parent = int(skel.parents[j])
        mine = np.asarray(mesh.vertices, np.float64)[owner == j]
        if kids or parent < 0 or not len(mine):
            continue
        joint = rest[j, :3, 3]
        along = joint - rest[parent, :3, 3]
        length = np.linalg.norm(along)
        if length < 1e-9:
            continue
        along /= length
        reach = float(((mine - joint) @ along).max())
        if reach <= 0:
            continue
        local = quat.rotate(quat.conjugate(quat.from_matrix(rest[j, :3, :3])), along * reach)
        tips[skel.names[j]] = np.asarray(local, np.float64)
    return tips


def export_motion(source, out, *, onto=None, ik: bool = True, units: str = "cm", scale: float = 1.0,
                  up: str = "y", fps: float | None = None,
                  store: MotionStore | None = None) -> tuple[Path, Clip]:
    """Write ``source``'s one clip (a stored or default clip's name, or a motion file) to
    ``out``: VRM Animation (``.vrma``: the canonical humanoid, which VRM applications
    put onto any VRM), or BVH (``.bvh``, +Y up, in ``units``, ``cm`` or ``m``), on the
    canonical humanoid or, with ``onto`` (a rigged .glb/.gltf/.vrm), retargeted onto that
    character's own skeleton (its joint names, offsets and bone tips as End Sites) for
    tools that animate it (Blender, MotionBuilder). scale, up, fps: for a BVH source.
    Returns the path and the clip written."""
    from motions.atomic import write_text

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".vrma", ".bvh"):
        raise MotionSourceError(f"{out.name}: a motion is exported to .vrma (VRM Animation) or .bvh")
    if suffix == ".vrma" and onto is not None:
        raise MotionSourceError("a .vrma holds the canonical humanoid, which VRM applications retarget "
                                "themselves; --onto applies to .bvh")
    if units not in BVH_UNITS:
        raise MotionSourceError(f"units {units!r}: expected one of {', '.join(BVH_UNITS)}")
    clip = load_one_motion(source, "export", scale=scale, up=up, fps=fps, store=store)
    if suffix == ".vrma":
        from .vrma import write_vrma

        return write_vrma(out, clip), clip
    tips = None
    if onto is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", gltf.GltfWarning)
            avatar, _ = gltf.read(onto)
        clip = retarget_onto([clip], avatar, ik=ik).clips[0]
        tips = leaf_tips(avatar)
    text = bvh.dumps(clip, scale=BVH_UNITS[units], end_sites=tips)
    return write_text(out, text), clip
