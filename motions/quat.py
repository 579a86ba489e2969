"""Batched quaternion and rigid-transform math.

Quaternions are scalar-last ``(x, y, z, w)`` (glTF, scipy), batched on the leading
axes: every function takes ``(..., 4)`` arrays. Matrices are 4x4, column-vector
convention (``p' = M @ p``). These are a handful of closed formulas that must run
vectorised over thousands of characters per frame; ``scipy.spatial.transform`` is
used where speed does not matter (conversions at I/O boundaries).
"""

from __future__ import annotations

import numpy as np

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)``; raises ValueError on a zero or non-finite one."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    bad = ~np.isfinite(n) | (n < 1e-12)
    if np.any(bad):
        idx = np.argwhere(bad[..., 0])[0]
        raise ValueError(f"quaternion at index {tuple(int(i) for i in idx)} has norm "
                         f"{float(n[tuple(idx)][0])!r}: cannot normalise")
    return q / n


def multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``), broadcasting."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], axis=-1)


def conjugate(q: np.ndarray) -> np.ndarray:
    """Inverse of unit quaternions."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``(..., 3)`` by unit quaternions ``(..., 4)``."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    u, w = q[..., :3], q[..., 3:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions ``(..., 4)``."""
    x, y, z, w = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    m = np.stack([
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    ], axis=-1)
    return m.reshape(m.shape[:-1] + (3, 3))


def from_matrix(m: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` of rotation matrices ``(..., 3, 3)`` (w >= 0)."""
    from scipy.spatial.transform import Rotation

    m = np.asarray(m, dtype=np.float64)
    flat = m.reshape(-1, 3, 3)
    q = Rotation.from_matrix(flat).as_quat() if len(flat) else np.zeros((0, 4))
    q = np.where(q[:, 3:] < 0, -q, q)
    return q.reshape(m.shape[:-2] + (4,))


def slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation from ``a`` to ``b`` along the shorter arc.

    ``a``, ``b``: ``(..., 4)`` unit quaternions; ``t``: broadcastable to ``(...)``.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)[..., None]
    d = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(d < 0, -b, b)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(theta)
    near = s < 1e-6
    safe_s = np.where(near, 1.0, s)
    wa = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe_s)
    wb = np.where(near, t, np.sin(t * theta) / safe_s)
    return normalize(wa * a + wb * b)


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle in radians ``(...)`` that takes ``a`` to ``b``."""
    d = np.abs(np.sum(np.asarray(a, np.float64) * np.asarray(b, np.float64), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def compose_trs(translation: np.ndarray, rotation: np.ndarray,
                scale: np.ndarray | None = None) -> np.ndarray:
    """4x4 matrices ``(..., 4, 4)`` from translation ``(..., 3)``, rotation ``(..., 4)``
    and an optional scale ``(..., 3)``: ``M = T @ R @ S``."""
    translation = np.asarray(translation, dtype=np.float64)
    r = to_matrix(rotation)
    if scale is not None:
        r = r * np.asarray(scale, dtype=np.float64)[..., None, :]
    shape = np.broadcast_shapes(translation.shape[:-1], r.shape[:-2])
    m = np.zeros(shape + (4, 4))
    m[..., :3, :3] = r
    m[..., :3, 3] = translation
    m[..., 3, 3] = 1.0
    return m


def decompose_trs(m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`compose_trs` for matrices without shear:
    translation ``(..., 3)``, rotation ``(..., 4)``, scale ``(..., 3)``."""
    m = np.asarray(m, dtype=np.float64)
    t = m[..., :3, 3].copy()
    lin = m[..., :3, :3]
    s = np.linalg.norm(lin, axis=-2)
    det = np.linalg.det(lin)
    s[..., 0] *= np.where(det < 0, -1.0, 1.0)
    r = lin / np.where(np.abs(s) < 1e-12, 1.0, s)[..., None, :]
    return t, from_matrix(r), s
