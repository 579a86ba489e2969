"""DeepMimic reference motions (the ``humanoid3d_*.txt`` files) as :class:`motions.Clip`.

The format (Peng et al. 2018, DeepMimic; the files ship in the ``pybullet`` wheel under
``pybullet_data/data/motions/``) is JSON ``{"Loop": "wrap"|"none", "Frames": [...]}``
with 44 numbers a frame::

    dt, root position (3), root rotation (w, x, y, z),
    chest (4), neck (4), right hip (4), right knee (1), right ankle (4),
    right shoulder (4), right elbow (1), left hip (4), left knee (1), left ankle (4),
    left shoulder (4), left elbow (1)

Quaternions are scalar-first, local to the parent joint; knees and elbows are 1-DoF
revolute joints about their local z axis (angles in radians, knee flexion negative).
The files' quaternions are rounded, and a few are far from unit length (pybullet's
``humanoid3d_kick.txt`` has a hip at 0.58 over 20 frames): all are renormalised, with a
:class:`DeepMimicWarning` when one is more than 5 % off.
``dt`` is the duration of the frame (0 on the last frame). The root position and
rotation are global, metres, in the simulation frame: +Y up, the character faces +X
and its right is +Z (the hips are at z = +-0.085; the walk moves along +X).

The reader converts to the project frame (+Y up, facing +Z, left +X) by a rotation of
-90 degrees about Y, ``(x, y, z) -> (-z, y, x)``: offsets and root translation are
rotated and local rotations conjugated, so the rest pose keeps identity rotations.

The skeleton's offsets are those of the DeepMimic humanoid, as pybullet ships it in
``pybullet_data/humanoid/humanoid.urdf`` (joint origins) loaded with
``globalScaling=0.25`` (``pybullet_envs/deep_mimic/env/humanoid_stable_pd.py``): the
same numbers as DeepMimic's own ``data/characters/humanoid3d.txt`` (hip 0.084887,
knee 0.421546, ankle 0.40987, ...). They are constants here so that reading needs no
pybullet; :func:`urdf_offsets` reads them from the URDF, and the tests check that both
agree when pybullet is installed. Four fixed joints are added as leaves so that every
moving bone has a tip: ``head`` (the centre of the head sphere of the ``neck`` link),
``right_wrist``/``left_wrist`` (the URDF's fixed wrist joints) and
``right_toe``/``left_toe`` (the front edge of the sole of the foot box, 0.05 m below
and 0.1335 m ahead of the ankle). Their rotations are always identity.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np

from . import quat
from .clip import Clip
from .skeleton import Skeleton

__all__ = ["DeepMimicError", "DeepMimicWarning", "FRAME_VALUES", "JOINTS", "SOLE_BELOW_ANKLE", "read",
           "skeleton", "urdf_offsets"]


class DeepMimicError(ValueError):
    """A DeepMimic motion file is malformed; the message names the file and the problem."""


class DeepMimicWarning(UserWarning):
    """A DeepMimic motion file holds something the reader repaired (it says what)."""


#: pybullet's humanoid.urdf is DeepMimic's humanoid scaled by 4; the env loads it at 0.25.
URDF_SCALE = 0.25

#: (joint, parent, offset in humanoid.urdf units, kind) in topological order. Offsets are
#: the URDF joint origins (pybullet_data/humanoid/humanoid.urdf); "leaf" joints are fixed
#: points added for bone tips (see the module docstring).
_JOINTS: tuple[tuple[str, str | None, tuple[float, float, float], str], ...] = (
    ("root", None, (0.0, 0.0, 0.0), "root"),
    ("chest", "root", (0.0, 0.944604, 0.0), "spherical"),
    ("neck", "chest", (0.0, 0.895576, 0.0), "spherical"),
    ("head", "neck", (0.0, 0.700000, 0.0), "leaf"),            # centre of the neck link's sphere
    ("right_hip", "root", (0.0, 0.0, 0.339548), "spherical"),
    ("right_knee", "right_hip", (0.0, -1.686184, 0.0), "revolute"),
    ("right_ankle", "right_knee", (0.0, -1.639480, 0.0), "spherical"),
    ("right_toe", "right_ankle", (0.534, -0.2, 0.0), "leaf"),  # foot box centre (0.18, -0.09) + half size
    ("right_shoulder", "chest", (-0.096200, 0.974000, 0.732440), "spherical"),
    ("right_elbow", "right_shoulder", (0.0, -1.099152, 0.0), "revolute"),
    ("right_wrist", "right_elbow", (0.0, -1.035788, 0.0), "leaf"),  # fixed joint in the URDF
    ("left_hip", "root", (0.0, 0.0, -0.339548), "spherical"),
    ("left_knee", "left_hip", (0.0, -1.686184, 0.0), "revolute"),
    ("left_ankle", "left_knee", (0.0, -1.639480, 0.0), "spherical"),
    ("left_toe", "left_ankle", (0.534, -0.2, 0.0), "leaf"),
    ("left_shoulder", "chest", (-0.096200, 0.974000, -0.732440), "spherical"),
    ("left_elbow", "left_shoulder", (0.0, -1.099152, 0.0), "revolute"),
    ("left_wrist", "left_elbow", (0.0, -1.035788, 0.0), "leaf"),
)

JOINTS: tuple[str, ...] = tuple(j[0] for j in _JOINTS)

#: Order of the joints in a frame after dt, root position and root rotation.
_FRAME_JOINTS = ("chest", "neck", "right_hip", "right_knee", "right_ankle", "right_shoulder",
                 "right_elbow", "left_hip", "left_knee", "left_ankle", "left_shoulder", "left_elbow")
FRAME_VALUES = 1 + 3 + 4 + sum(1 if j.endswith(("knee", "elbow")) else 4 for j in _FRAME_JOINTS)

#: Metres from the ankle joint down to the sole of the foot box (0.09 + 0.22 / 2, x 0.25).
SOLE_BELOW_ANKLE = 0.05

#: Simulation frame (faces +X, right +Z) -> project frame (faces +Z, left +X): -90 deg about Y.
_TO_PROJECT = np.array([0.0, -np.sqrt(0.5), 0.0, np.sqrt(0.5)])


def urdf_offsets(path=None) -> dict[str, np.ndarray]:
    """Joint origins (metres, simulation frame, times :data:`URDF_SCALE`) read from a
    humanoid URDF; by default pybullet's ``pybullet_data/humanoid/humanoid.urdf``
    (ImportError naming ``pip install pybullet`` when pybullet is absent)."""
    import xml.etree.ElementTree as ET

    if path is None:
        try:
            import pybullet_data
        except ImportError as exc:
            raise ImportError("reading the DeepMimic humanoid from pybullet needs pybullet: "
                              "pip install pybullet") from exc
        path = Path(pybullet_data.getDataPath()) / "humanoid" / "humanoid.urdf"
    path = Path(os.fspath(path))
    data = path.read_bytes().rstrip(b"\0\r\n ")  # pybullet's file ends in a NUL byte
    try:
        robot = ET.fromstring(data)
    except ET.ParseError as exc:
        raise DeepMimicError(f"{path}: not a readable URDF ({exc})") from None
    out = {}
    for joint in robot.iter("joint"):
        origin = joint.find("origin")
        xyz = origin.get("xyz", "0 0 0") if origin is not None else "0 0 0"
        out[joint.get("name")] = np.array([float(v) for v in xyz.split()]) * URDF_SCALE
    return out


def _sim_skeleton() -> Skeleton:
    names = [j[0] for j in _JOINTS]
    index = {n: i for i, n in enumerate(names)}
    parents = [-1 if p is None else index[p] for _, p, _, _ in _JOINTS]
    offsets = np.array([o for _, _, o, _ in _JOINTS]) * URDF_SCALE
    # Rest: the root at the height where the soles touch y = 0 with straight legs.
    leg = -(offsets[index["right_knee"], 1] + offsets[index["right_ankle"], 1])
    offsets[0] = (0.0, leg + SOLE_BELOW_ANKLE, 0.0)
    return Skeleton(names, parents, offsets, np.tile(quat.IDENTITY, (len(names), 1)))


def skeleton() -> Skeleton:
    """The DeepMimic humanoid in the project frame (metres, +Y up, facing +Z), rest pose
    standing with the soles at y = 0 and the arms hanging down."""
    s = _sim_skeleton()
    return Skeleton(s.names, s.parents, quat.rotate(_TO_PROJECT, s.rest_translation), s.rest_rotation)


def read(path, name: str | None = None) -> Clip:
    """A DeepMimic ``humanoid3d_*.txt`` motion as a :class:`Clip` on :func:`skeleton`.

    The frame rate is 1 / dt of the first frame (a rate within 1e-4 of a whole number
    is read as that number: the files' 0.033332 s is 30 fps); every frame's dt (but the
    last, 0) must agree with it within 1 %. ``name`` defaults to the file's stem.
    """
    path = Path(os.fspath(path))
    src = str(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise DeepMimicError(f"{src}: not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") \
            from None
    except UnicodeDecodeError as exc:
        raise DeepMimicError(f"{src}: not a text file ({exc.reason} at byte {exc.start})") from None
    if not isinstance(doc, dict) or "Frames" not in doc:
        raise DeepMimicError(f"{src}: expected a JSON object with a 'Frames' list")
    frames = doc["Frames"]
    if not isinstance(frames, list) or not frames:
        raise DeepMimicError(f"{src}: 'Frames' must be a non-empty list of frames")
    lengths = [len(f) if isinstance(f, list) else -1 for f in frames]
    bad = [i for i, n in enumerate(lengths) if n != FRAME_VALUES]
    if bad:
        raise DeepMimicError(f"{src}: frame {bad[0]} has {lengths[bad[0]]} values, expected "
                             f"{FRAME_VALUES} (dt, root position 3, root rotation 4, 8 joints x 4, "
                             f"4 joints x 1); {len(bad)} frames are wrong")
    try:
        f = np.array(frames, dtype=np.float64)
    except (TypeError, ValueError):
        raise DeepMimicError(f"{src}: 'Frames' holds values that are not numbers") from None
    if not np.all(np.isfinite(f)):
        i, k = (int(v) for v in np.argwhere(~np.isfinite(f))[0])
        raise DeepMimicError(f"{src}: frame {i} value {k} is {f[i, k]!r}")
    return _to_clip(f, src, name if name is not None else path.stem)


def _wxyz(a: np.ndarray, what: str, src: str) -> np.ndarray:
    """(T, 4) x, y, z, w unit quaternions from w, x, y, z columns, renormalised."""
    q = np.concatenate([a[:, 1:4], a[:, :1]], axis=1)
    n = np.linalg.norm(q, axis=1)
    if np.any(n < 1e-6):
        i = int(np.argmin(n))
        raise DeepMimicError(f"{src}: frame {i}: {what} quaternion is zero, not a rotation")
    off = np.abs(n - 1.0) > 0.05
    if np.any(off):
        i = int(np.argmax(np.abs(n - 1.0)))
        warnings.warn(f"{src}: {what} quaternions of {int(off.sum())} frames are more than 5 % off unit "
                      f"length (frame {i}: {n[i]:.3g}); renormalised", DeepMimicWarning, stacklevel=4)
    return q / n[:, None]


def _to_clip(f: np.ndarray, src: str, name: str) -> Clip:
    t = f.shape[0]
    dt = f[:, 0]
    if dt[0] <= 0:
        raise DeepMimicError(f"{src}: frame 0 has duration {dt[0]!r}, expected a positive dt")
    steps = dt[:-1] if t > 1 else dt
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0))
        raise DeepMimicError(f"{src}: frame {i} has duration {steps[i]!r}; only the last frame may have 0")
    off = np.abs(steps - dt[0]) > 0.01 * dt[0]
    sim = _sim_skeleton()
    index = sim.index
    rot = np.tile(quat.IDENTITY, (t, len(sim.names), 1))
    rot[:, 0] = _wxyz(f[:, 4:8], "root", src)
    col = 8
    for joint in _FRAME_JOINTS:
        if joint.endswith(("knee", "elbow")):
            half = 0.5 * f[:, col]
            rot[:, index[joint]] = np.stack([np.zeros(t), np.zeros(t), np.sin(half), np.cos(half)], axis=1)
            col += 1
        else:
            rot[:, index[joint]] = _wxyz(f[:, col:col + 4], joint, src)
            col += 4
    root = f[:, 1:4]
    c = _TO_PROJECT
    rot = quat.multiply(quat.multiply(c, rot), quat.conjugate(c))
    root = quat.rotate(c, root)
    fps = _frame_rate(float(dt[0]))
    if np.any(off):  # resample onto a uniform grid at the first frame's rate
        i = int(np.argmax(off))
        warnings.warn(f"{src}: frame {i} lasts {steps[i]:.6g} s but frame 0 lasts {dt[0]:.6g} s; "
                      f"resampled to a uniform {fps:g} fps", DeepMimicWarning, stacklevel=3)
        stamps = np.concatenate([[0.0], np.cumsum(steps)])
        grid = np.arange(int(np.floor(stamps[-1] * fps + 1e-6)) + 1) / fps
        k = np.clip(np.searchsorted(stamps, grid, side="right") - 1, 0, t - 2)
        a = np.clip((grid - stamps[k]) / (stamps[k + 1] - stamps[k]), 0.0, 1.0)
        rot = quat.slerp(rot[k], rot[k + 1], a[:, None])
        root = root[k] * (1 - a)[:, None] + root[k + 1] * a[:, None]
    return Clip(skeleton(), fps, rot, root, name=name)


def _frame_rate(dt: float) -> float:
    """1 / dt, read as a whole number when within 1e-4 of one (0.033332 s -> 30 fps)."""
    fps = 1.0 / dt
    whole = round(fps)
    return float(whole) if whole > 0 and abs(fps - whole) <= 1e-4 * fps else fps
