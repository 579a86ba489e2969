"""Skinning matrices, the numpy reference of the skinning shaders (linear-blend or
dual-quaternion), and the texture layout the vertex shaders read bone matrices from.

Bone (skinning) matrix of joint j: ``B_j = G_j @ inverse_bind_j``, with ``G_j`` the
joint's model-space transform from forward kinematics. A linear-blend skinned vertex
is ``sum_k w_k B_{j_k} v`` (4 influences). The shaders do the same sum per vertex.

Both blends (linear and dual-quaternion) are :mod:`avatars.skinning`'s; the shaders
compute the same (``quat.glsl`` for dual quaternions).

Bone texture layout: an RGBA32F texture ``MATRIX_TEXTURE_WIDTH`` (4095) texels wide;
matrix ``m`` occupies the three texels ``3 m .. 3 m + 2`` in row-major texel order,
texel ``k`` holding row ``k`` of the matrix (bone matrices are affine: the fourth row
is always (0, 0, 0, 1) and is not stored). Three texels instead of four cut the
vertex shader's fetches by a quarter: on llvmpipe 843K skinned vertices took 92 ms
instead of 110 ms (CesiumMan level 1 x 1000 instances, vertex stage only).
"""

from __future__ import annotations

import numpy as np

from avatars.skinning import SkinningError, blend_transforms
from motions import Skeleton, forward_kinematics

#: Texels per matrix (the affine rows) and per row of a matrix texture (a multiple of
#: 3, so a matrix never straddles two rows).
TEXELS_PER_MATRIX = 3
MATRIX_TEXTURE_WIDTH = 4095
MATRICES_PER_ROW = MATRIX_TEXTURE_WIDTH // TEXELS_PER_MATRIX


def skinning_matrices(global_transforms, inverse_bind, backend: str = "numba") -> np.ndarray:
    """(..., J, 4, 4) float32 bone matrices ``G @ inverse_bind`` (broadcast over ...),
    products in float64. backend: "numba" (a compiled loop, :func:`runtime._kernels.bind_multiply`:
    numpy's matmul costs ~0.2 us per 4 x 4 product, most of a millisecond a frame for
    200 characters) or "numpy" (``np.matmul``)."""
    g = np.asarray(global_transforms)
    ib = np.asarray(inverse_bind, np.float64)
    if g.shape[-3:] != ib.shape or ib.shape[-2:] != (4, 4):
        raise SkinningError(f"global transforms {g.shape} do not match inverse bind matrices {ib.shape}")
    if backend == "numpy":
        return np.matmul(np.asarray(g, np.float64), ib).astype(np.float32)
    if backend != "numba":
        raise SkinningError(f"backend {backend!r}: expected 'numba' or 'numpy'")
    from ._fast import kernels

    flat = np.ascontiguousarray(g.reshape((-1,) + ib.shape))
    if flat.dtype not in (np.float32, np.float64):
        flat = flat.astype(np.float64)
    out = np.empty(flat.shape, np.float32)
    kernels().bind_multiply(flat, np.ascontiguousarray(ib), out)
    return out.reshape(g.shape)


def pose_bones(skeleton: Skeleton, inverse_bind, rotations, root_translation=None) -> np.ndarray:
    """Bone matrices (..., J, 4, 4) float32 of poses (local rotations (..., J, 4))."""
    return skinning_matrices(forward_kinematics(skeleton, rotations, root_translation), inverse_bind)


def cpu_skin(mesh, bones, method: str = "linear") -> tuple[np.ndarray, np.ndarray]:
    """Skinning in numpy: positions (V, 3) and unit normals (V, 3), float32, of ``mesh``
    (a SkinnedMesh) under bone matrices (J, 4, 4), blended by ``method``
    (:data:`avatars.skinning.SKINNING_METHODS`: "linear" or "dual_quaternion")."""
    bones = np.asarray(bones, np.float32)
    if bones.shape != (mesh.joint_count, 4, 4):
        raise SkinningError(f"bones: expected ({mesh.joint_count}, 4, 4), got {bones.shape}")
    blend = blend_transforms(mesh.joints, mesh.weights, bones, method)
    v = mesh.vertices
    pos = np.einsum("vij,vj->vi", blend[:, :3, :3], v) + blend[:, :3, 3]
    nrm = np.einsum("vij,vj->vi", blend[:, :3, :3], mesh.vertex_normals)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return pos.astype(np.float32), nrm.astype(np.float32)


def instance_matrices(positions, headings=None, scale=None) -> np.ndarray:
    """(N, 4, 4) float32 model matrices placing characters at ``positions`` (N, 3),
    turned by ``headings`` (N,) radians about +Y (0 faces +Z, pi/2 faces +X), with an
    optional uniform ``scale`` (N,) or scalar."""
    p = np.asarray(positions, np.float64).reshape(-1, 3)
    n = len(p)
    h = np.zeros(n) if headings is None else np.broadcast_to(np.asarray(headings, np.float64), (n,))
    s = np.ones(n) if scale is None else np.broadcast_to(np.asarray(scale, np.float64), (n,))
    c, si = np.cos(h) * s, np.sin(h) * s
    m = np.zeros((n, 4, 4), np.float32)
    m[:, 0, 0], m[:, 0, 2] = c, si
    m[:, 1, 1] = s
    m[:, 2, 0], m[:, 2, 2] = -si, c
    m[:, :3, 3] = p
    m[:, 3, 3] = 1.0
    return m


def matrix_texels(matrices) -> np.ndarray:
    """(M, 4, 4) affine matrices -> (M * 3, 4) float32 texels, one matrix row per texel."""
    m = np.asarray(matrices, np.float32).reshape(-1, 4, 4)
    return np.ascontiguousarray(m[:, :3, :]).reshape(-1, 4)


def texture_rows(matrix_count: int) -> int:
    """Rows of a matrix texture that hold ``matrix_count`` matrices."""
    return max(1, -(-int(matrix_count) // MATRICES_PER_ROW))
