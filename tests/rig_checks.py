"""Measures of a rig's quality that several test modules share."""

from __future__ import annotations

import numpy as np


def flank_motion(avatar) -> np.ndarray:
    """(N,) metres each vertex of the torso's sides 8-25 cm below the shoulder joints
    (more than 7 cm from the upper arm's axis, between half the shoulder's width and
    the shoulder) moves when the avatar is re-posed into the VRM T-pose, less the
    shift that grounds the model: how far raising the arms drags the flank."""
    from avatars.vrm import vrm_tpose

    posed, report = vrm_tpose(avatar)
    names = list(avatar.skeleton.names)
    joints = avatar.skeleton.rest_positions
    v = avatar.mesh.vertices.astype(np.float64)
    moved = np.linalg.norm(posed.mesh.vertices - v - np.asarray(report.shift_m), axis=1)
    out = []
    for side in ("left", "right"):
        a, b = joints[names.index(f"{side}UpperArm")], joints[names.index(f"{side}LowerArm")]
        t = np.clip(((v - a) @ (b - a)) / ((b - a) @ (b - a)), 0.0, 1.0)
        off_axis = np.linalg.norm(v - (a + t[:, None] * (b - a)), axis=1)
        below = a[1] - v[:, 1]
        x = v[:, 0] * np.sign(a[0])
        out.append(moved[(below > 0.08) & (below < 0.25) & (off_axis > 0.07) & (x > 0.5 * abs(a[0]))
                         & (x < abs(a[0]) + 0.02)])
    return np.concatenate(out)


def shoulder_stretch(avatar) -> np.ndarray:
    """(E,) how many times longer each mesh edge within 15 cm of a shoulder (upper arm)
    joint becomes when the avatar is re-posed into the VRM T-pose: where raising the
    arms stretches the skin (the armpit)."""
    from avatars.vrm import vrm_tpose

    posed, _ = vrm_tpose(avatar)
    v0 = avatar.mesh.vertices.astype(np.float64)
    v1 = posed.mesh.vertices.astype(np.float64)
    f = avatar.mesh.faces.astype(np.int64)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    rest = np.linalg.norm(v0[edges[:, 0]] - v0[edges[:, 1]], axis=1)
    posed_len = np.linalg.norm(v1[edges[:, 0]] - v1[edges[:, 1]], axis=1)
    names = list(avatar.skeleton.names)
    joints = avatar.skeleton.rest_positions
    near = np.zeros(len(edges), bool)
    for side in ("left", "right"):
        near |= np.linalg.norm(v0[edges[:, 0]] - joints[names.index(f"{side}UpperArm")], axis=1) < 0.15
    return posed_len[near] / np.maximum(rest[near], 1e-12)
