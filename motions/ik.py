"""Inverse kinematics, vectorised over any batch of poses (characters x frames).

- :func:`solve_two_bone` / :func:`two_bone_ik`: analytic IK of a hip-knee-ankle (or
  shoulder-elbow-wrist) chain with a knee pole vector. The knee bends only towards its
  pole (never backwards), the knee angle stays within [``min_knee_angle``,
  ``max_knee_angle``] (never hyper-extended, never folded through itself), an
  out-of-reach target gets the leg stretched straight towards it as far as
  ``max_knee_angle`` allows, and every output is finite: degenerate inputs (target at
  the hip, a straight leg, a pole along the leg) take a defined fallback.
- :func:`dls_ik`: damped least-squares (Levenberg-Marquardt) IK of a general chain,
  ``dtheta = J^T (J J^T + lambda^2 I)^-1 e`` with a per-iteration step cap (Buss 2004;
  REFERENCES.md, "IK and foot plants").

Both take local rotations, global targets, and return new local rotations of the chain
joints; joints in between that are not part of the chain keep their local rotation.
"""

from __future__ import annotations

import numpy as np

from . import quat
from .kinematics import global_pose
from .skeleton import Skeleton

_EPS = 1e-9


class IKError(ValueError):
    """Bad input to an IK solver (chain not in the skeleton, shapes, settings)."""


# -- small vector helpers ---------------------------------------------------------------------


def _norm(v: np.ndarray) -> np.ndarray:
    return np.linalg.norm(v, axis=-1, keepdims=True)


def _unit(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    n = _norm(v)
    return np.where(n > _EPS, v / np.maximum(n, _EPS), fallback)


def _dot(a, b) -> np.ndarray:
    return np.sum(a * b, axis=-1, keepdims=True)


def _any_perpendicular(v: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to each unit vector ``v``."""
    x = np.array([1.0, 0.0, 0.0])
    y = np.array([0.0, 1.0, 0.0])
    use_y = np.abs(v[..., :1]) > 0.9
    return _unit(np.cross(v, np.where(use_y, y, x)), np.broadcast_to([0.0, 0.0, 1.0], v.shape))


def axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) rotating by ``angle`` (...,) radians about unit ``axis`` (..., 3)."""
    half = np.asarray(angle, dtype=np.float64)[..., None] / 2
    return np.concatenate([axis * np.sin(half), np.cos(half)], axis=-1)


def rotation_between(u: np.ndarray, v: np.ndarray, fallback_axis: np.ndarray | None = None) -> np.ndarray:
    """The shortest-arc rotation (..., 4) taking the direction of ``u`` to that of ``v``.

    When they point opposite ways the rotation is half a turn about ``fallback_axis``
    (made perpendicular to ``u``), or about any perpendicular axis. Zero vectors give
    the identity. Always finite and unit length."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    shape = np.broadcast_shapes(u.shape, v.shape)
    u = np.broadcast_to(u, shape)
    v = np.broadcast_to(v, shape)
    zero = (_norm(u) < _EPS) | (_norm(v) < _EPS)
    uu = _unit(u, np.broadcast_to([1.0, 0.0, 0.0], shape))
    vv = _unit(v, uu)
    c = _dot(uu, vv)
    axis = np.cross(uu, vv)
    q = np.concatenate([axis, 1.0 + c], axis=-1)
    opposite = (c < -1.0 + 1e-9) & ~zero
    if np.any(opposite):
        if fallback_axis is None:
            fb = _any_perpendicular(uu)
        else:
            fa = np.broadcast_to(np.asarray(fallback_axis, dtype=np.float64), shape)
            fa = fa - _dot(fa, uu) * uu
            fb = _unit(fa, _any_perpendicular(uu))
        q = np.where(opposite, np.concatenate([fb, np.zeros(shape[:-1] + (1,))], axis=-1), q)
    q = np.where(zero, quat.IDENTITY, q)
    return q / _norm(q)


def _rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    angle = _norm(v)[..., 0]
    axis = _unit(v, np.broadcast_to([1.0, 0.0, 0.0], v.shape))
    return axis_angle(axis, angle)


# -- analytic two-bone IK ------------------------------------------------------------------------


def solve_two_bone(a, b, c, target, pole, *, min_knee_angle: float = np.radians(10.0),
                   max_knee_angle: float = np.radians(175.0), stretch: float = 1.0):
    """Analytic two-bone IK on world positions, batched over leading axes.

    a, b, c: (..., 3) current hip, knee and ankle positions; target: (..., 3) where the
    ankle should go; pole: (..., 3) the direction the knee should point to (a vector,
    not a point), e.g. forward for a human knee.
    min_knee_angle, max_knee_angle: the knee's interior angle stays within these
        (radians; pi would be a straight, singular leg).
    stretch: >= 1; when the target is beyond reach, both bones may lengthen by up to
        this factor (Kovar et al. 2002 allow a few percent); returned, to apply where the
        representation allows scaled bones.

    Returns (upper, lower, knee, ankle, scale): world-space rotations (..., 4) to
    pre-multiply onto the upper and lower bones' global rotations, the new knee and
    ankle positions (..., 3), and the stretch factor (...,) applied (1 where none).

    The solve: (1) bend the knee about its current hinge to the interior angle that
    puts the ankle at the target distance (flipping to the pole side when the knee is
    straight or bent backwards, so it never reverses); (2) swing the whole chain about
    the hip onto the target direction; (3) twist it about the hip-target axis so the
    knee faces the pole.
    """
    if not (0.0 <= min_knee_angle < max_knee_angle <= np.pi):
        raise IKError(f"knee angle limits: need 0 <= min < max <= pi, got {min_knee_angle!r}, "
                      f"{max_knee_angle!r}")
    if not (np.isfinite(stretch) and stretch >= 1.0):
        raise IKError(f"stretch: must be >= 1, got {stretch!r}")
    a, b, c, target, pole = (np.asarray(x, dtype=np.float64) for x in (a, b, c, target, pole))
    shape = np.broadcast_shapes(a.shape, b.shape, c.shape, target.shape, pole.shape)
    a, b, c, target, pole = (np.broadcast_to(x, shape) for x in (a, b, c, target, pole))
    up = b - a
    s = c - b
    l1 = _norm(up)
    l2 = _norm(s)
    # reachable distances hip-ankle for the allowed knee angles (law of cosines)
    dmax = np.sqrt(np.maximum(l1 ** 2 + l2 ** 2 - 2 * l1 * l2 * np.cos(max_knee_angle), 0.0))
    dmin = np.sqrt(np.maximum(l1 ** 2 + l2 ** 2 - 2 * l1 * l2 * np.cos(min_knee_angle), 0.0))
    d = target - a
    dist = _norm(d)
    scale = np.clip(dist / np.maximum(dmax, _EPS), 1.0, stretch)
    dd = np.clip(dist / scale, dmin, dmax)
    cos_k = np.clip((l1 ** 2 + l2 ** 2 - dd ** 2) / np.maximum(2 * l1 * l2, _EPS), -1.0, 1.0)
    knee_angle = np.arccos(cos_k)

    # (1) the knee: the ankle at the new interior angle, on the side away from the pole
    e = _unit(a - b, _unit(-s, np.broadcast_to([0.0, 1.0, 0.0], shape)))
    p_perp = pole - _dot(pole, e) * e
    p_hat = _unit(p_perp, _any_perpendicular(e))
    s_perp = s - _dot(s, e) * e
    bent_right = (_dot(s_perp, p_hat) < -1e-6 * np.maximum(l2, _EPS)) & (_norm(s_perp) > 1e-6 * l2)
    f = np.where(bent_right, _unit(s_perp, -p_hat), -p_hat)
    s_new = l2 * (cos_k * e + np.sin(knee_angle) * f)
    hinge = _unit(np.cross(e, f), _any_perpendicular(e))
    r_knee = rotation_between(s, s_new, hinge)
    c1 = b + s_new

    # (2) swing the chain onto the target direction
    d_hat = _unit(d, _unit(c - a, _unit(c1 - a, np.broadcast_to([0.0, -1.0, 0.0], shape))))
    r_swing = rotation_between(c1 - a, d_hat, hinge)

    # (3) twist about the hip-target axis so that the knee faces the pole
    k = quat.rotate(r_swing, up)
    k_perp = k - _dot(k, d_hat) * d_hat
    q_perp = pole - _dot(pole, d_hat) * d_hat
    ok = (_norm(k_perp) > 1e-9 * np.maximum(l1, _EPS)) & (_norm(q_perp) > 1e-9)
    phi = np.arctan2(_dot(d_hat, np.cross(k_perp, q_perp)), _dot(k_perp, q_perp))
    phi = np.where(ok, phi, 0.0)[..., 0]
    r_twist = axis_angle(d_hat, phi)

    upper = quat.multiply(r_twist, r_swing)
    lower = quat.multiply(upper, r_knee)
    knee = a + quat.rotate(upper, up) * scale
    ankle = knee + quat.rotate(lower, s) * scale
    return upper, lower, knee, ankle, scale[..., 0]


def _chain_indices(skeleton: Skeleton, chain) -> list[int]:
    out = []
    for j in chain:
        if isinstance(j, (int, np.integer)):
            if not 0 <= int(j) < skeleton.joint_count:
                raise IKError(f"chain: joint index {int(j)} out of range (0..{skeleton.joint_count - 1})")
            out.append(int(j))
        elif j in skeleton.index:
            out.append(skeleton.index[j])
        else:
            raise IKError(f"chain: no joint named {j!r} in the skeleton ({skeleton.joint_count} joints)")
    return out


def _is_ancestor(skeleton: Skeleton, anc: int, j: int) -> bool:
    while j >= 0:
        if j == anc:
            return True
        j = int(skeleton.parents[j])
    return False


def _ident_where_root(skeleton: Skeleton, grot: np.ndarray, j: int) -> np.ndarray:
    p = int(skeleton.parents[j])
    if p < 0:
        return np.broadcast_to(quat.IDENTITY, grot.shape[:-2] + (4,))
    return grot[..., p, :]


def knee_pole(skeleton: Skeleton, grot: np.ndarray, gpos: np.ndarray, chain,
              forward=(0.0, 0.0, 1.0)) -> np.ndarray:
    """A knee pole (..., 3) for a leg chain (hip, knee, ankle) in a posed skeleton.

    The anatomical reference is the thigh's forward axis: ``forward`` (the direction
    the knee points in the rest pose, +Z for a humanoid facing +Z) carried along by the
    hip joint's rotation away from its rest rotation. Where the knee is visibly bent
    within about 60 degrees of that axis its actual bend direction is used instead, so
    IK keeps the animation's knee plane; a straight or backward-bent knee falls back to
    the thigh's forward axis, so the knee never reverses."""
    hip, knee, ankle = _chain_indices(skeleton, chain)
    rest_g, _ = global_pose(skeleton, skeleton.rest_rotation, skeleton.rest_translation[0], joints=[hip])
    delta = quat.multiply(grot[..., hip, :], quat.conjugate(rest_g[hip]))
    fwd = quat.rotate(delta, np.asarray(forward, dtype=np.float64))
    a, b, c = gpos[..., hip, :], gpos[..., knee, :], gpos[..., ankle, :]
    axis = _unit(c - a, np.broadcast_to([0.0, -1.0, 0.0], a.shape))
    off = (b - a) - _dot(b - a, axis) * axis
    leg = _norm(b - a) + _norm(c - b)
    fwd_perp = fwd - _dot(fwd, axis) * axis
    fwd_hat = _unit(fwd_perp, _unit(off, _any_perpendicular(axis)))
    trust = np.clip(2.0 * _dot(_unit(off, fwd_hat), fwd_hat), 0.0, 1.0)
    return 0.05 * leg * fwd_hat + trust * off


def _slerp_where(a, b, w):
    if w is None:
        return b
    return quat.slerp(a, b, np.broadcast_to(w, a.shape[:-1]))


def two_bone_ik(skeleton: Skeleton, rotations: np.ndarray, root_translation: np.ndarray | None,
                chain, target: np.ndarray, pole: np.ndarray | None = None, *,
                weight: np.ndarray | None = None, keep_end_rotation: bool = True,
                min_knee_angle: float = np.radians(10.0), max_knee_angle: float = np.radians(175.0),
                forward=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Two-bone IK on a posed skeleton, batched over leading axes.

    rotations: (..., J, 4) local rotations; root_translation: (..., 3) or None.
    chain: (upper, middle, end) joints by name or index, e.g. (leftUpperLeg,
        leftLowerLeg, leftFoot); the middle joint must descend from the upper, the end
        from the middle (twist joints in between are allowed and keep their rotation).
    target: (..., 3) world position for the end joint.
    pole: (..., 3) knee direction; None derives it with :func:`knee_pole`.
    weight: optional (...,) in [0, 1]; the chain's local rotations are slerped from
        the input (0) to the solution (1), to blend IK in and out without a pop.
    keep_end_rotation: keep the end joint's global rotation (a planted foot stays
        level) instead of letting it turn with the shin.
    Returns new local rotations (..., J, 4) (only the chain's joints change).
    """
    upper_j, mid_j, end_j = _chain_indices(skeleton, chain)
    if not (_is_ancestor(skeleton, upper_j, mid_j) and _is_ancestor(skeleton, mid_j, end_j)) \
            or len({upper_j, mid_j, end_j}) < 3:
        names = [skeleton.names[i] for i in (upper_j, mid_j, end_j)]
        raise IKError(f"chain {names}: each joint must descend from the one before it")
    rotations = np.asarray(rotations, dtype=np.float64)
    grot, gpos = global_pose(skeleton, rotations, root_translation, joints=[end_j])
    if pole is None:
        pole = knee_pole(skeleton, grot, gpos, (upper_j, mid_j, end_j), forward)
    target = np.asarray(target, dtype=np.float64)
    if target.shape[-1:] != (3,):
        raise IKError(f"target: expected shape (..., 3), got {target.shape}")
    upper, lower, _, _, _ = solve_two_bone(gpos[..., upper_j, :], gpos[..., mid_j, :], gpos[..., end_j, :],
                                           target, pole, min_knee_angle=min_knee_angle,
                                           max_knee_angle=max_knee_angle)
    batch = np.broadcast_shapes(rotations.shape[:-2], upper.shape[:-1])
    out = np.array(np.broadcast_to(rotations, batch + rotations.shape[-2:]))
    grot = np.broadcast_to(grot, batch + grot.shape[-2:])
    # upper: L' = Gp^-1 D Gp L
    gp_u = _ident_where_root(skeleton, grot, upper_j)
    new_g_upper = quat.multiply(upper, grot[..., upper_j, :])
    new_upper = quat.multiply(quat.conjugate(gp_u), new_g_upper)
    # middle: its parent's global turned with the upper bone
    gp_m = quat.multiply(upper, grot[..., skeleton.parents[mid_j], :])
    new_g_mid = quat.multiply(lower, grot[..., mid_j, :])
    new_mid = quat.multiply(quat.conjugate(gp_m), new_g_mid)
    gp_e = quat.multiply(lower, grot[..., skeleton.parents[end_j], :])
    if keep_end_rotation:
        new_end = quat.multiply(quat.conjugate(gp_e), grot[..., end_j, :])
    else:
        new_end = out[..., end_j, :]
    w = None if weight is None else np.clip(np.asarray(weight, dtype=np.float64), 0.0, 1.0)
    for j, q in ((upper_j, new_upper), (mid_j, new_mid), (end_j, new_end)):
        q = q / _norm(q)
        out[..., j, :] = _slerp_where(out[..., j, :], q, w)
    if w is not None and keep_end_rotation:
        # the blended legs moved the end joint's parent: turn the end joint back to its
        # world rotation (the chain between the joints is fixed in their frames)
        g_up = quat.multiply(gp_u, out[..., upper_j, :])
        g_mp = quat.multiply(g_up, quat.multiply(quat.conjugate(grot[..., upper_j, :]),
                                                 grot[..., skeleton.parents[mid_j], :]))
        g_mid = quat.multiply(g_mp, out[..., mid_j, :])
        g_ep = quat.multiply(g_mid, quat.multiply(quat.conjugate(grot[..., mid_j, :]),
                                                  grot[..., skeleton.parents[end_j], :]))
        q = quat.multiply(quat.conjugate(g_ep), grot[..., end_j, :])
        out[..., end_j, :] = q / _norm(q)
    return out


# -- damped least squares for general chains --------------------------------------------------------


def dls_ik(skeleton: Skeleton, rotations: np.ndarray, root_translation: np.ndarray | None,
           chain, effector, target: np.ndarray, *, damping: float | None = None,
           max_step: float = np.radians(45.0), max_error_step: float | None = None,
           iterations: int = 30, tolerance: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """Damped least-squares IK for a general chain, batched over leading axes.

    chain: the joints that may rotate (names or indices), each an ancestor of (or
        equal to) ``effector``, whose world position should reach ``target`` (..., 3).
    damping: lambda in metres; None uses 0.1 x the chain's reach (Buss's lambda of about
        1 for his 10-unit chains). Larger is steadier near singularities, slower to
        converge.
    max_step: cap on any joint's rotation per iteration (radians; Buss uses 45 degrees).
    max_error_step: optional cap on the error vector's length per iteration (metres).
    iterations, tolerance: stop after this many iterations or when every error in the
        batch is under ``tolerance`` metres.

    Each iteration: e = target - effector; J (3 x 3n) of world-axis rotations at each
    chain joint (column i,k: axis_k x (p_effector - p_i)); dtheta = J^T (J J^T +
    lambda^2 I)^-1 e, scaled down uniformly so no joint turns more than ``max_step``;
    each joint's subtree turns about its own position. An unreachable target leaves the
    chain stretched towards it.

    Returns (rotations (..., J, 4), error (...,) metres remaining).
    """
    chain_j = _chain_indices(skeleton, chain)
    (eff,) = _chain_indices(skeleton, [effector])
    for j in chain_j:
        if not _is_ancestor(skeleton, j, eff):
            raise IKError(f"chain: joint {skeleton.names[j]!r} is not an ancestor of the effector "
                          f"{skeleton.names[eff]!r}")
    if iterations < 1 or not np.isfinite(max_step) or max_step <= 0:
        raise IKError(f"iterations must be >= 1 and max_step > 0, got {iterations!r}, {max_step!r}")
    rotations = np.array(rotations, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    batch = np.broadcast_shapes(rotations.shape[:-2], target.shape[:-1])
    rotations = np.array(np.broadcast_to(rotations, batch + rotations.shape[-2:]))
    if root_translation is not None:
        root_translation = np.broadcast_to(np.asarray(root_translation, dtype=np.float64), batch + (3,))
    target = np.broadcast_to(target, batch + (3,))
    # the path from the top chain joint down to the effector, in order
    top = min(chain_j, key=lambda j: sum(1 for _ in _ancestors(skeleton, j)))
    path = [eff]
    while path[-1] != top:
        path.append(int(skeleton.parents[path[-1]]))
    path = path[::-1]
    chain_set = set(chain_j)
    active = [j for j in path if j in chain_set]
    slot = {j: i for i, j in enumerate(active)}
    reach = float(sum(skeleton.bone_lengths[j] for j in path[1:]))
    lam = 0.1 * max(reach, 1e-3) if damping is None else float(damping)
    if not np.isfinite(lam) or lam < 0:
        raise IKError(f"damping: must be a non-negative number of metres, got {damping!r}")
    # the world transform above the path is fixed: compute it once
    grot, gpos = global_pose(skeleton, rotations, root_translation, joints=[eff])
    top_parent = int(skeleton.parents[top])
    if top_parent >= 0:
        base_rot, base_pos = grot[..., top_parent, :], gpos[..., top_parent, :]
    else:
        base_rot = np.broadcast_to(quat.IDENTITY, batch + (4,))
        base_pos = np.zeros(batch + (3,))
    top_offset = (root_translation if (top == 0 and root_translation is not None)
                  else np.broadcast_to(skeleton.rest_translation[top], batch + (3,)))
    eye = np.eye(3)
    err = np.zeros(batch)
    for _ in range(iterations):
        # FK along the path
        prot, ppos, parent_rot = {}, {}, {}
        r, p = base_rot, base_pos
        for j in path:
            off = top_offset if j == top else skeleton.rest_translation[j]
            parent_rot[j] = r
            p = p + quat.rotate(r, off)
            r = quat.multiply(r, rotations[..., j, :])
            prot[j], ppos[j] = r, p
        e = target - ppos[eff]
        err = np.linalg.norm(e, axis=-1)
        if np.all(err < tolerance):
            break
        if max_error_step is not None:
            e = e * np.minimum(1.0, max_error_step / np.maximum(err, _EPS))[..., None]
        cols = np.stack([ppos[eff] - ppos[j] for j in active], axis=-2)          # (..., n, 3)
        # J_i = -[r_i]x ; J J^T = sum_i [r_i]x [r_i]x^T = sum_i (|r_i|^2 I - r_i r_i^T)
        rr = np.einsum("...ni,...nj->...ij", cols, cols)
        jjt = np.sum(cols * cols, axis=(-1, -2))[..., None, None] * eye - rr
        y = np.linalg.solve(jjt + lam ** 2 * eye, e[..., None])[..., 0]
        dtheta = np.cross(cols, y[..., None, :])                                # J_i^T y = r_i x y
        big = np.max(np.linalg.norm(dtheta, axis=-1), axis=-1)
        dtheta *= np.minimum(1.0, max_step / np.maximum(big, _EPS))[..., None, None]
        for j in active:
            dq = _rotvec_to_quat(dtheta[..., slot[j], :])
            gp = parent_rot[j]
            turned = quat.multiply(dq, quat.multiply(gp, rotations[..., j, :]))
            local = quat.multiply(quat.conjugate(gp), turned)
            rotations[..., j, :] = local / _norm(local)
    else:
        # error after the last update
        r, p = base_rot, base_pos
        for j in path:
            off = top_offset if j == top else skeleton.rest_translation[j]
            p = p + quat.rotate(r, off)
            r = quat.multiply(r, rotations[..., j, :])
        err = np.linalg.norm(target - p, axis=-1)
    return rotations, err


def _ancestors(skeleton: Skeleton, j: int):
    j = int(skeleton.parents[j])
    while j >= 0:
        yield j
        j = int(skeleton.parents[j])
