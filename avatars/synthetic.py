"""Synthetic rigged avatars built from closed formulas: a skinned, capped tube along a
chain of joints. Tests and benchmarks use them as ground truth (known skeleton, known
volume) and at any size (the benchmark's 300K vertices)."""

from __future__ import annotations

import numpy as np

from motions import Skeleton, quat

from .avatar import Avatar
from .mesh import SkinnedMesh, normalize_weights


def tube_avatar(rings: int = 24, segments: int = 16, joints: int = 4, height: float = 1.8,
                radius: float = 0.15, meta: dict | None = None) -> Avatar:
    """A watertight tube of ``rings * segments + 2`` vertices standing on y = 0, skinned to
    a chain of ``joints`` joints along +Y (``joint0`` the root at the base).

    Each vertex is weighted between the two joints nearest in height (linear falloff),
    coloured by height, and mapped to a 64x4 gradient texture.
    """
    if rings < 2 or segments < 3 or joints < 1:
        raise ValueError(f"tube_avatar: need rings >= 2, segments >= 3, joints >= 1; "
                         f"got {rings}, {segments}, {joints}")
    names = [f"joint{i}" for i in range(joints)]
    parents = np.arange(-1, joints - 1)
    spacing = height / joints
    positions = np.zeros((joints, 3))
    positions[:, 1] = np.arange(joints) * spacing
    skeleton = Skeleton.from_positions(names, parents, positions)

    theta = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ys = np.linspace(0.0, height, rings)
    ring_v = np.stack(np.broadcast_arrays(radius * np.cos(theta)[None, :], ys[:, None],
                                          -radius * np.sin(theta)[None, :]), axis=-1)
    verts = np.concatenate([ring_v.reshape(-1, 3), [[0, 0, 0], [0, height, 0]]])
    bottom, top = rings * segments, rings * segments + 1

    r = np.arange(rings - 1)[:, None]
    s = np.arange(segments)[None, :]
    a = r * segments + s
    b = r * segments + (s + 1) % segments
    c = a + segments
    d = b + segments
    side = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                           np.stack([a, d, c], -1).reshape(-1, 3)])
    s1 = np.arange(segments)
    s2 = (s1 + 1) % segments
    cap_lo = np.stack([np.full(segments, bottom), s2, s1], -1)
    top_ring = (rings - 1) * segments
    cap_hi = np.stack([np.full(segments, top), top_ring + s1, top_ring + s2], -1)
    faces = np.concatenate([side, cap_lo, cap_hi])

    # Linear blend between the two joints bracketing each vertex's height.
    f = np.clip(verts[:, 1] / spacing, 0.0, joints - 1)
    j0 = np.minimum(np.floor(f).astype(np.int64), max(joints - 2, 0))
    t = np.clip(f - j0, 0.0, 1.0) if joints > 1 else np.zeros(len(verts))
    jt = np.zeros((len(verts), 4), np.int64)
    w = np.zeros((len(verts), 4))
    jt[:, 0], w[:, 0] = j0, 1.0 - t
    if joints > 1:
        jt[:, 1], w[:, 1] = j0 + 1, t
    jt, w = normalize_weights(jt, w)

    h = verts[:, 1] / height
    colors = np.stack([40 + 200 * h, 180 - 100 * h, 90 + 120 * (1 - h),
                       np.full_like(h, 255)], -1).round().astype(np.uint8)
    uv = np.stack([np.concatenate([np.tile(theta / (2 * np.pi), rings), [0.5, 0.5]]),
                   1.0 - h], -1)
    texture = np.zeros((64, 4, 3), np.uint8)
    texture[..., 0] = np.linspace(255, 0, 64)[:, None].astype(np.uint8)
    texture[..., 2] = 128

    normals = verts.copy()
    normals[:, 1] = 0.0
    normals[bottom] = (0, -1, 0)
    normals[top] = (0, 1, 0)
    inverse_bind = np.linalg.inv(skeleton.rest_global)
    mesh = SkinnedMesh(verts, faces, jt, w, inverse_bind, normals=normals, colors=colors,
                       uv=uv, texture=texture)
    return Avatar(mesh, skeleton, meta or {})


def bend_clip_rotations(skeleton: Skeleton, frames: int = 30, amplitude: float = 0.5) -> np.ndarray:
    """(T, J, 4) local rotations bending every joint about +X by up to ``amplitude``
    radians, sinusoidally over ``frames`` frames (a known test motion)."""
    phase = np.sin(np.linspace(0.0, 2 * np.pi, frames))[:, None] * amplitude
    angles = np.broadcast_to(phase, (frames, skeleton.joint_count))
    axis = np.array([1.0, 0.0, 0.0])
    q = np.concatenate([np.sin(angles / 2)[..., None] * axis, np.cos(angles / 2)[..., None]], -1)
    return quat.multiply(skeleton.rest_rotation[None], q)
