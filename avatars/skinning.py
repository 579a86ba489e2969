"""Skinning: how a vertex blends the transforms of the bones that influence it.

Linear-blend skinning, what glTF viewers do: ``sum_k w_k B_{j_k}``, the weighted sum of
the influences' bone matrices (``B_j = G_j @ inverse_bind_j``).

Dual-quaternion skinning (Kavan, Collins, Zara and O'Sullivan 2008, "Geometric
skinning with approximate dual quaternion blending") blends the bones' rigid motions
instead of their matrices: each bone matrix, a rotation, a uniform scale and a
translation, becomes a unit dual quaternion ``(q_r, q_d)`` with
``q_d = 1/2 (t, 0) q_r``; a vertex blends ``sum_k w_k (q_r, q_d)_k`` (each, in order, turned
into the hemisphere of the blend so far), divides by ``|sum w q_r|`` and applies
the result, a rigid motion, after the blended scale ``sum w s``. Matrices average into
a shrunk, sheared transform where bones rotate apart (a twisted forearm narrows to a
"candy wrapper", a bent knee or elbow collapses); a blend of rigid motions is rigid, so
the limb keeps its girth. Bones must be rigid with a uniform scale (what the clips and
baked animation produce): a shear or a non-uniform scale is not representable (its
rotation is then read approximately, its scale as the cube root of the determinant).
"""

from __future__ import annotations

import numpy as np

from motions import quat


class SkinningError(ValueError):
    """Bone matrices, influences or the skinning method are wrong (shape, values, name)."""


#: How bones are blended: here, in ``runtime.cpu_skin``, the renderer
#: (``RenderSettings.skinning``) and ``avatars.vrm.vrm_tpose``.
SKINNING_METHODS = ("linear", "dual_quaternion")


def check_skinning_method(method: str, error=None) -> str:
    """``method`` if it is one of :data:`SKINNING_METHODS`, else ``error`` (default
    :class:`SkinningError`) naming the choices."""
    if method not in SKINNING_METHODS:
        raise (error or SkinningError)(f"skinning method must be one of {', '.join(SKINNING_METHODS)}, "
                                       f"got {method!r}")
    return method


def dual_quaternions(bones) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bone matrices (..., 4, 4) as unit dual quaternions: real parts (..., 4) and dual
    parts (..., 4), scalar-last, and uniform scales (...,), float64: ``B p = s R p + t``
    with ``R`` the rotation of the real part and ``t = 2 q_d conj(q_r)``."""
    b = np.asarray(bones, np.float64)
    if b.shape[-2:] != (4, 4):
        raise SkinningError(f"bones: expected (..., 4, 4) matrices, got {b.shape}")
    lead = b.shape[:-2]
    m = b[..., :3, :3].reshape(-1, 3, 3)
    det = np.linalg.det(m)
    if not np.all(np.isfinite(det)) or np.any(det <= 0):
        raise SkinningError("dual-quaternion skinning needs bone matrices with a positive determinant "
                            "(a rotation and a uniform scale); found a mirrored or degenerate one")
    scale = np.cbrt(det)
    real = quat.from_matrix(m / scale[:, None, None]).reshape(*lead, 4)
    t = np.concatenate([b[..., :3, 3], np.zeros((*lead, 1))], -1)
    return real, 0.5 * quat.multiply(t, real), scale.reshape(lead)


def blend_transforms(joints, weights, bones, method: str = "linear") -> np.ndarray:
    """(V, 4, 4) float64 per-vertex skinning transforms of influences ``joints`` (V, K)
    with ``weights`` (V, K) under bone matrices ``bones`` (J, 4, 4): the weighted sum of
    the matrices (``"linear"``), or of their dual quaternions made back into a matrix
    (``"dual_quaternion"``, see the module doc)."""
    jt = np.asarray(joints).astype(np.intp)
    w = np.asarray(weights, np.float64)
    if check_skinning_method(method) == "linear":
        return np.einsum("vk,vkij->vij", w, np.asarray(bones, np.float64)[jt])
    real, dual, scale = dual_quaternions(bones)
    qr, qd = real[jt], dual[jt]                                   # (V, 4, 4): influence, xyzw
    br, bd = np.zeros((len(w), 4)), np.zeros((len(w), 4))
    for k in range(jt.shape[1]):         # each into the hemisphere of the blend so far
        wk = np.where(np.sum(br * qr[:, k], -1) < 0, -w[:, k], w[:, k])[:, None]
        br += wk * qr[:, k]
        bd += wk * qd[:, k]
    norm = np.linalg.norm(br, axis=1, keepdims=True)
    br, bd = br / norm, bd / norm
    out = np.zeros((len(w), 4, 4))
    out[:, :3, :3] = quat.to_matrix(br) * np.einsum("vk,vk->v", w, scale[jt])[:, None, None]
    out[:, :3, 3] = 2.0 * quat.multiply(bd, quat.conjugate(br))[:, :3]
    out[:, 3, 3] = 1.0
    return out
