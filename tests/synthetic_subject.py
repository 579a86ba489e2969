"""A human-like articulated test subject made of trimesh primitives, a floor and
clutter, and noise-free range scans of them ray-cast with Open3D (capture.scan.raycast_scan).

The primitives overlap and are not unioned: a ray cast returns the first hit, which is
the union's surface. The body stands on y = 0 facing +z, about 1.75 m tall, in an A-pose,
with nine rigid parts (torso+head, upper/lower arms, upper/lower legs) whose joints are
known, so tests can pose the arms differently per scan and know the truth.

Used by tests/test_ground.py, tests/test_registration.py and benchmarks/bench_registration.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from capture.registration import BODY_PART_NAMES, BODY_PART_PARENTS, BodyParts, body_parts_from_joints
from capture.scan import Intrinsics, look_at

PART_NAMES = BODY_PART_NAMES   # torso, leftUpperArm, leftLowerArm, rightUpperArm, ...
PART_PARENTS = BODY_PART_PARENTS

# Rest joints (metres). The subject's left is +x (it faces +z).
JOINTS = {
    "pelvis": (0.0, 0.95, 0.0), "neck": (0.0, 1.47, 0.0), "head": (0.0, 1.62, 0.01),
    "l_shoulder": (0.19, 1.43, 0.0), "r_shoulder": (-0.19, 1.43, 0.0),
    "l_hip": (0.09, 0.92, 0.0), "r_hip": (-0.09, 0.92, 0.0),
    "l_knee": (0.10, 0.50, 0.01), "r_knee": (-0.10, 0.50, 0.01),
    "l_ankle": (0.10, 0.09, -0.01), "r_ankle": (-0.10, 0.09, -0.01),
}
_A = np.radians(28.0)  # arm abduction of the A-pose
for side, sx in (("l", 1.0), ("r", -1.0)):
    s = np.array(JOINTS[f"{side}_shoulder"])
    e = s + 0.29 * np.array([sx * np.sin(_A), -np.cos(_A), 0.02])
    w = e + 0.26 * np.array([sx * np.sin(_A), -np.cos(_A), 0.08])
    JOINTS[f"{side}_elbow"] = tuple(e)
    JOINTS[f"{side}_wrist"] = tuple(w)
    JOINTS[f"{side}_hand"] = tuple(w + 0.09 * np.array([sx * np.sin(_A), -np.cos(_A), 0.0]))


def _capsule(a, b, r, sx=1.0, sz=1.0):
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    length = float(np.linalg.norm(d))
    m = trimesh.creation.capsule(height=length, radius=r, count=[24, 24])
    m.apply_scale([sx, 1.0, sz]) if (sx != 1.0 or sz != 1.0) else None
    # trimesh's capsule is centred on the origin along z: rotate z onto d, centre it
    # between a and b.
    rot = trimesh.geometry.align_vectors([0, 0, 1], d / length)
    m.apply_transform(rot)
    m.apply_translation((a + b) / 2)
    return m


def _ellipsoid(c, radii, subdiv=3):
    m = trimesh.creation.icosphere(subdivisions=subdiv, radius=1.0)
    m.apply_scale(radii)
    m.apply_translation(c)
    return m


def _box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m = trimesh.creation.box(extents=hi - lo)
    m.apply_translation((lo + hi) / 2)
    return m


def _parts_meshes() -> list[tuple[int, trimesh.Trimesh]]:
    J = {k: np.array(v) for k, v in JOINTS.items()}
    torso = [
        _ellipsoid((0, 1.22, -0.005), (0.17, 0.27, 0.11)),            # chest/abdomen
        _ellipsoid((0, 1.00, -0.01), (0.16, 0.13, 0.105)),            # pelvis
        _capsule((-0.15, 1.41, -0.01), (0.15, 1.41, -0.01), 0.055),   # shoulder girdle
        _capsule((0, 1.42, 0), (0, 1.55, 0.005), 0.05),               # neck
        _ellipsoid((0, 1.64, 0.01), (0.08, 0.105, 0.095)),            # head
        _ellipsoid((0, 1.63, 0.105), (0.015, 0.025, 0.02), subdiv=2), # nose
        _ellipsoid((0.035, 1.26, 0.085), (0.06, 0.05, 0.04), subdiv=2),  # chest asymmetry
    ]
    out = [(0, m) for m in torso]
    for side, base in (("l", 1), ("r", 3)):
        out.append((base, _capsule(J[f"{side}_shoulder"], J[f"{side}_elbow"], 0.047)))
        out.append((base + 1, _capsule(J[f"{side}_elbow"], J[f"{side}_wrist"], 0.038)))
        out.append((base + 1, _capsule(J[f"{side}_wrist"], J[f"{side}_hand"], 0.03, sz=0.6)))
    for side, base in (("l", 5), ("r", 7)):
        out.append((base, _capsule(J[f"{side}_hip"], J[f"{side}_knee"], 0.075)))
        out.append((base + 1, _capsule(J[f"{side}_knee"], J[f"{side}_ankle"], 0.055)))
        x = J[f"{side}_ankle"][0]
        out.append((base + 1, _box((x - 0.05, 0.0, -0.07), (x + 0.05, 0.09, 0.19))))  # shoe
    return out


_PART_JOINT = {1: "l_shoulder", 2: "l_elbow", 3: "r_shoulder", 4: "r_elbow",
               5: "l_hip", 6: "l_knee", 7: "r_hip", 8: "r_knee"}


@dataclass
class Subject:
    vertices: np.ndarray     # (V, 3) world, posed
    faces: np.ndarray        # (F, 3)
    face_part: np.ndarray    # (F,) part index of each face
    part_transforms: np.ndarray  # (9, 4, 4) rest-to-posed transform of each part
    joints: dict             # posed joint positions


def _rot_about(axis, angle, pivot):
    r = trimesh.transformations.rotation_matrix(angle, axis, pivot)
    return np.asarray(r, float)


def build_subject(arm_angles: dict | None = None) -> Subject:
    """The subject posed by ``arm_angles``: ``{part index: (axis (3,), angle rad)}``,
    each a rotation of that part (and its children) about its own joint, in the rest
    frame. Rest pose for None."""
    arm_angles = arm_angles or {}
    local = np.tile(np.eye(4), (9, 1, 1))
    for p, (axis, ang) in arm_angles.items():
        local[p] = _rot_about(axis, ang, JOINTS[_PART_JOINT[p]])
    glob = np.zeros_like(local)
    for p in range(9):
        par = PART_PARENTS[p]
        glob[p] = local[p] if par < 0 else glob[par] @ local[p]
    vs, fs, fp = [], [], []
    nv = 0
    for p, m in _parts_meshes():
        v = np.asarray(m.vertices) @ glob[p][:3, :3].T + glob[p][:3, 3]
        vs.append(v)
        fs.append(np.asarray(m.faces) + nv)
        fp.append(np.full(len(m.faces), p))
        nv += len(v)
    joints = {}
    owner = {"l_shoulder": 1, "l_elbow": 2, "l_wrist": 2, "l_hand": 2, "r_shoulder": 3, "r_elbow": 4,
             "r_wrist": 4, "r_hand": 4, "l_hip": 5, "l_knee": 6, "l_ankle": 6, "r_hip": 7,
             "r_knee": 8, "r_ankle": 8}
    for k, v in JOINTS.items():
        g = glob[owner.get(k, 0)]
        joints[k] = g[:3, :3] @ np.array(v) + g[:3, 3]
    return Subject(np.concatenate(vs), np.concatenate(fs), np.concatenate(fp), glob, joints)


def vrm_joints(joints: dict | None = None) -> dict:
    """The subject's joints under the VRM names that capture.registration uses."""
    J = {k: np.array(v, float) for k, v in (joints or JOINTS).items()}
    out = {"hips": J["pelvis"], "neck": J["neck"], "head": np.array([0.0, 1.745, 0.01])}
    for side, s in (("left", "l"), ("right", "r")):
        out[f"{side}UpperArm"] = J[f"{s}_shoulder"]
        out[f"{side}LowerArm"] = J[f"{s}_elbow"]
        out[f"{side}Hand"] = J[f"{s}_wrist"]
        out[f"{side}HandEnd"] = J[f"{s}_hand"]
        out[f"{side}UpperLeg"] = J[f"{s}_hip"]
        out[f"{side}LowerLeg"] = J[f"{s}_knee"]
        out[f"{side}Foot"] = J[f"{s}_ankle"]
        out[f"{side}Toes"] = J[f"{s}_ankle"] + np.array([0.0, -0.06, 0.17])
    return out


def body_parts() -> BodyParts:
    """The nine-part hierarchy of the rest subject, for piecewise-rigid registration."""
    return body_parts_from_joints(vrm_joints())


def floor_and_clutter(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 6 m x 6 m floor slab (top at y = 0) and boxes/a pole outside a 0.8 m cylinder.
    Returns vertices, faces and a per-face kind (1 floor, 2 clutter)."""
    rng = np.random.default_rng(seed)
    meshes = [(1, _box((-3, -0.05, -3), (3, 0.0, 3)))]
    for ang, dist in ((0.6, 1.1), (2.3, 1.3), (-1.2, 1.0), (3.6, 1.5)):
        c = np.array([np.sin(ang) * dist, 0.0, np.cos(ang) * dist - 0.4])
        size = rng.uniform(0.2, 0.5, 3)
        meshes.append((2, _box(c - [size[0] / 2, 0, size[2] / 2], c + [size[0] / 2, size[1] * 2, size[2] / 2])))
    meshes.append((2, _capsule((-0.9, 0.0, -1.0), (-0.9, 1.9, -1.0), 0.05)))
    vs, fs, kind, nv = [], [], [], 0
    for k, m in meshes:
        vs.append(np.asarray(m.vertices))
        fs.append(np.asarray(m.faces) + nv)
        kind.append(np.full(len(m.faces), k))
        nv += len(m.vertices)
    return np.concatenate(vs), np.concatenate(fs), np.concatenate(kind)


def kinect_camera(width: int = 480, height: int = 640, distance: float = 2.2,
                  height_m: float = 1.0, f: float = 580.0) -> tuple[Intrinsics, np.ndarray]:
    """A Kinect-like pinhole (f = 580 px) on the +z side looking at the subject: portrait
    480x640 by default so a whole standing person fits at ``distance``."""
    intr = Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2)
    pose = look_at((0.0, height_m, distance), (0.0, height_m - 0.05, 0.0))
    return intr, pose


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    m = np.eye(4)
    m[0, 0], m[0, 2], m[2, 0], m[2, 2] = c, s, -s, c
    return m


def placement(yaw: float, tilt: tuple[float, float] = (0.0, 0.0),
              offset: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """The subject's world placement: turned by ``yaw`` about +y, tilted slightly about x
    and z, shifted by ``offset`` (x, z) metres on the floor."""
    m = rot_y(yaw)
    m = _rot_about((1, 0, 0), tilt[0], (0, 0, 0)) @ _rot_about((0, 0, 1), tilt[1], (0, 0, 0)) @ m
    m[0, 3] += offset[0]
    m[2, 3] += offset[1]
    return m
