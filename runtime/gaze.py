"""Gaze in the manner of SmartBody's gaze controller (REFERENCES.md, "Gaze (SmartBody)").

The look-at rotation is spread over a chain of body parts from the bottom up: lumbar
(``spine``), thorax (``chest`` and ``upperChest``, sharing its limits), cervical
(``neck``), cranial (``head``) and the eyes when the skeleton has ``leftEye`` /
``rightEye``. Each joint gets an offset rotation on top of its animated local rotation,
``E = Ry(heading) Rx(-pitch)`` in the joint's *normalised* frame (its world rest
rotation folded out, so +Y is up and +Z forward for every rig), with:

- a **share** of the rotation still missing when its turn comes: SmartBody's weights
  ``1 / (p + 1 - i)`` for joint i below the priority (last) joint p, normalised over
  the joints not yet placed, so the last joint takes all that remains;
- **limits** per joint (degrees: heading, pitch up, pitch down; defaults lumbar 30,
  15, 15; thorax 15, 6, 6; cervical 60, 25, 25; cranial 45, 20, 20; eyes 40, 35, 35;
  roll is never introduced, so it stays within every roll limit): a desired angle is
  clamped before it is used, so no joint ever exceeds its limit;
- **angular-speed limits** per joint (degrees/s: lumbar and thorax 45, cervical 150,
  cranial 250, eyes 500): each frame an angle moves towards its (clamped) desired value
  by at most speed x dt, so the head and eyes lead and the body follows.

The last joint solves its part exactly (its own forward is the gaze direction, with
the eye point's parallax iterated), so a target inside the combined limits is reached.
A target beyond them (behind the character) is followed until every joint is at its
limit, never beyond; once the body turns one way round a target behind it, it keeps
that side (no flip-flop at 180 degrees). A per-character weight fades the gaze in and
out (0 returns the body to its animation, within the speed limits).
Vectorised over characters; loops over the 4-6 chain joints only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from motions import Skeleton, humanoid_map, quat
from motions.kinematics import global_pose
from motions.ops import yaw_quaternion

_Z = np.array([0.0, 0.0, 1.0])


class GazeError(ValueError):
    """A skeleton has no gaze chain, or bad gaze input."""


@dataclass(frozen=True)
class GazeJoint:
    """One part of the gaze chain. Angles in degrees; speed in degrees per second.

    bones: VRM bone names; those the skeleton has share this part's limits and share.
    """

    name: str
    bones: tuple
    heading: float
    pitch_up: float
    pitch_down: float
    roll: float
    speed: float


#: SmartBody's default limits (REFERENCES.md); speeds are this project's defaults.
SMARTBODY_CHAIN = (
    GazeJoint("lumbar", ("spine",), 30.0, 15.0, 15.0, 10.0, 45.0),
    GazeJoint("thorax", ("chest", "upperChest"), 15.0, 6.0, 6.0, 5.0, 45.0),
    GazeJoint("cervical", ("neck",), 60.0, 25.0, 25.0, 20.0, 150.0),
    GazeJoint("cranial", ("head",), 45.0, 20.0, 20.0, 15.0, 250.0),
    GazeJoint("eyes", ("leftEye", "rightEye"), 40.0, 35.0, 35.0, 0.0, 500.0),
)


@dataclass(frozen=True)
class GazeSettings:
    """chain: the parts, bottom up. behind_hysteresis: degrees past 180 a target must
    move before the body turns the other way round. eye_offset: the eye point above and
    in front of the head joint as fractions of body height (when there are no eye
    joints)."""

    chain: tuple = SMARTBODY_CHAIN
    behind_hysteresis: float = 30.0
    eye_offset: tuple = (0.0, 0.056, 0.05)


def _angles(v):
    """Heading (about +Y from +Z towards +X) and pitch (up positive) of vectors (..., 3)."""
    return np.arctan2(v[..., 0], v[..., 2]), np.arctan2(v[..., 1], np.hypot(v[..., 0], v[..., 2]))


def offset_quaternion(heading, pitch):
    """``Ry(heading) Rx(-pitch)`` as quaternions (..., 4): turns +Z to (heading, pitch)."""
    p = np.asarray(pitch, np.float64)
    qx = np.zeros(p.shape + (4,))
    qx[..., 0] = np.sin(-p / 2)
    qx[..., 3] = np.cos(-p / 2)
    return quat.multiply(yaw_quaternion(heading), qx)


def _waterfill_w(delta, weights, lo, hi):
    """:func:`_waterfill` with per-character weights and bounds (n, k)."""
    k = weights.shape[1]
    alloc = np.zeros(weights.shape)
    free = np.ones(weights.shape, bool)
    rem = np.asarray(delta, np.float64)
    for _ in range(k):
        wf = weights * free
        add = rem[:, None] * wf / np.maximum(wf.sum(axis=1, keepdims=True), 1e-12)
        alloc = np.clip(alloc + add, lo, hi)
        rem = delta - alloc.sum(axis=1)
        free &= (alloc > lo + 1e-9) & (alloc < hi - 1e-9)
        if not free.any():
            break
    return alloc


def _waterfill(delta, weights, lo, hi):
    """The first joint's part of ``delta`` (n,) shared over k joints in proportion to
    ``weights`` (k,) within [lo, hi] (k,): what a saturated joint cannot take goes to
    the others (in proportion again)."""
    k = len(weights)
    alloc = np.zeros((len(delta), k))
    free = np.ones((len(delta), k), bool)
    rem = np.asarray(delta, np.float64)
    for _ in range(k):
        wf = weights * free
        add = rem[:, None] * wf / np.maximum(wf.sum(axis=1, keepdims=True), 1e-12)
        alloc = np.clip(alloc + add, lo, hi)
        rem = delta - alloc.sum(axis=1)
        free &= (alloc > lo + 1e-9) & (alloc < hi - 1e-9)
        if not free.any():
            break
    return alloc


class GazeRig:
    """A skeleton's gaze chain, precomputed (joint indices, rest frames, limits).

    joints: (C,) chain joint indices bottom up (the eyes, when present, count as one
        part of two joints: ``eyes`` holds their indices and the part is last).
    """

    def __init__(self, skeleton: Skeleton, settings: GazeSettings = GazeSettings(), bones=None):
        self.skeleton = skeleton
        self.settings = settings
        bones = humanoid_map(skeleton) if bones is None else bones
        idx = skeleton.index
        joints, limits, speeds, part = [], [], [], []
        eyes = []
        for g in settings.chain:
            have = [idx[bones[b]] for b in g.bones if b in bones]
            if not have:
                continue
            if g.name == "eyes":
                eyes = have
                eye_limit = (g.heading, g.pitch_up, g.pitch_down, g.speed)
                continue
            k = len(have)
            for j in have:
                joints.append(j)
                limits.append((g.heading / k, g.pitch_up / k, g.pitch_down / k))
                speeds.append(g.speed)
                part.append(g.name)
        if not joints:
            raise GazeError(f"skeleton ({skeleton.joint_count} joints) has none of the gaze bones "
                            f"{[b for g in settings.chain for b in g.bones]}")
        order = np.argsort(joints)
        joints = [joints[i] for i in order]
        limits = [limits[i] for i in order]
        speeds = [speeds[i] for i in order]
        self.parts = tuple(part[i] for i in order)
        for a, b in zip(joints, joints[1:]):
            j = b
            while j >= 0 and j != a:
                j = int(skeleton.parents[j])
            if j != a:
                raise GazeError(f"gaze joints {skeleton.names[a]!r} and {skeleton.names[b]!r} are not "
                                f"on one chain")
        self.eyes = np.array(eyes, np.int64)
        if len(eyes):
            joints_all = joints + [eyes[0]]
            limits.append(eye_limit[:3])
            speeds.append(eye_limit[3])
            self.parts = self.parts + ("eyes",)
        else:
            joints_all = joints
        self.joints = np.array(joints_all, np.int64)
        self.limits = np.radians(np.array(limits, np.float64))          # (C, 3) heading, up, down
        self.speeds = np.radians(np.array(speeds, np.float64))          # (C,)
        c = len(self.joints)
        self.weights = 1.0 / (c - np.arange(c))                         # 1 / (p + 1 - i), p = c - 1
        self.share = self.weights / np.cumsum(self.weights[::-1])[::-1]  # of what remains
        rest_g = skeleton.rest_global
        self.rest = quat.from_matrix(rest_g[:, :3, :3])                  # (J, 4) world rest rotations
        pos = skeleton.rest_positions
        self.height = float(max(pos[:, 1].max() / 0.88, 1e-3))
        self.eye_offset = np.asarray(settings.eye_offset, np.float64) * self.height
        self.head = int(self.joints[len(joints) - 1])                   # last non-eye joint
        self.last = int(self.joints[-1])
        self.lower = int(skeleton.parents[self.joints[0]])
        self.heading_reach = float(self.limits[:, 0].sum())
        below = self.limits[:-1]
        self.bias_limit = np.array([below[:, 0].sum(), max(below[:, 1].sum(), below[:, 2].sum())])
        from ._fast import closure

        self.parents = np.ascontiguousarray(skeleton.parents, np.int64)
        self.rest_offsets = np.ascontiguousarray(skeleton.rest_translation, np.float64)
        self.path = closure(skeleton.parents, list(self.joints) + list(self.eyes))
        self.rest = np.ascontiguousarray(self.rest, np.float64)
        self.pitch_reach = (float(self.limits[:, 1].sum()), float(self.limits[:, 2].sum()))

    @property
    def count(self) -> int:
        return len(self.joints)

    def eye_point(self, grot, gpos) -> np.ndarray:
        """(..., 3) the eye point of posed skeletons (global rotations and positions)."""
        if len(self.eyes):
            return gpos[..., self.eyes, :].mean(axis=-2)
        n_head = quat.multiply(grot[..., self.head, :], quat.conjugate(self.rest[self.head]))
        return gpos[..., self.head, :] + quat.rotate(n_head, self.eye_offset)

    def gaze_direction(self, grot) -> np.ndarray:
        """(..., 3) unit gaze direction (the last part's normalised forward)."""
        n_last = quat.multiply(grot[..., self.last, :], quat.conjugate(self.rest[self.last]))
        return quat.rotate(n_last, _Z)

    def offsets(self, anim_rotations, rotations) -> np.ndarray:
        """(..., C, 3) heading, pitch, roll (radians) of each chain joint's gaze offset
        between an animated pose and a gazed pose (local rotations (..., J, 4)), in the
        joint's normalised frame (YXZ Euler angles; pitch up positive)."""
        from scipy.spatial.transform import Rotation

        j = self.joints
        rr = self.rest[j]
        q = quat.multiply(quat.conjugate(anim_rotations[..., j, :]), rotations[..., j, :])
        e = quat.multiply(rr, quat.multiply(q, quat.conjugate(rr)))
        eul = Rotation.from_quat(e.reshape(-1, 4)).as_euler("YXZ").reshape(e.shape[:-1] + (3,))
        eul[..., 1] *= -1.0
        return eul


class GazeController:
    """Gaze state (per character and chain joint: heading, pitch) for N characters."""

    def __init__(self, count: int, max_joints: int = 8):
        self.angles = np.zeros((int(count), max_joints, 2))
        self.bias = np.zeros((int(count), 2))
        self.weight = np.zeros(int(count))

    def reset(self, idx) -> None:
        self.angles[idx] = 0.0
        self.bias[idx] = 0.0

    def solve(self, rig: GazeRig, idx, rotations, root, target, dt: float, weight=None,
              backend: str = "numba") -> np.ndarray:
        """Turn characters ``idx`` (n,) towards ``target`` (n, 3) (model space of each
        character; None: no target, return to the animation). rotations (n, J, 4), root
        (n, 3): the pose to start from (animation and IK). weight: (n,) in [0, 1] (1).
        backend: "numba" (compiled, :mod:`runtime._kernels`) or "numpy" (the reference).
        Returns the new local rotations (n, J, 4) float64."""
        idx = np.asarray(idx, np.int64)
        n = len(idx)
        rot = np.array(rotations, np.float64)
        if n == 0:
            return rot
        c = rig.count
        if c > self.angles.shape[1]:
            raise GazeError(f"the rig has {c} gaze joints, the controller holds {self.angles.shape[1]}")
        if backend not in ("numba", "numpy"):
            raise GazeError(f"backend {backend!r}: expected 'numba' or 'numpy'")
        if backend == "numba":
            return self._solve_numba(rig, idx, rot, root, target, dt, weight)
        grot, gpos = global_pose(rig.skeleton, rot, root, joints=[rig.last])
        w = np.ones(n) if weight is None else np.clip(np.asarray(weight, np.float64), 0, 1)
        has_target = target is not None
        tgt = np.asarray(target, np.float64) if has_target else np.zeros((n, 3))
        j = rig.joints
        rest = rig.rest
        # animated pose: normalised frames and the eye point / forward relative to each joint
        n0 = quat.multiply(grot[:, j], quat.conjugate(rest[j]))                 # (n, C, 4)
        eye0 = rig.eye_point(grot, gpos)                                        # (n, 3)
        n_last = n0[:, -1]
        inv = quat.conjugate(n0)
        fwd = quat.rotate(quat.multiply(inv, n_last[:, None]), _Z)              # c_i (n, C, 3)
        eye_rel = quat.rotate(inv, eye0[:, None] - gpos[:, j])                  # e_i (n, C, 3)
        h_fwd, p_fwd = _angles(fwd)
        state = self.angles[idx, :c]                                            # (n, C, 2)
        new = np.empty_like(state)
        par = rig.skeleton.parents
        g_par = grot[:, par[j[0]]] if par[j[0]] >= 0 else np.broadcast_to(quat.IDENTITY, (n, 4))
        p_par = gpos[:, par[j[0]]] if par[j[0]] >= 0 else np.zeros((n, 3))
        prev_joint = None
        g_prev, p_prev = g_par, p_par
        branch = np.sign(state[:, :, 0].sum(axis=1))
        bias = self.bias[idx] if c > 1 else np.zeros((n, 2))
        hyst = np.radians(180.0 - rig.settings.behind_hysteresis)
        for i in range(c):
            ji = int(j[i])
            if prev_joint is not None:
                # from the previous chain joint (gazed) to this joint's parent (animated)
                pj = int(par[ji])
                rel = quat.multiply(quat.conjugate(grot[:, prev_joint]), grot[:, pj])
                d = quat.rotate(quat.conjugate(grot[:, prev_joint]), gpos[:, pj] - gpos[:, prev_joint])
                p_par = p_prev + quat.rotate(g_prev, d)
                g_par = quat.multiply(g_prev, rel)
            off = rig.skeleton.rest_translation[ji]
            p_i = p_par + quat.rotate(g_par, off)
            local = rot[:, ji]
            n_i0 = quat.multiply(quat.multiply(g_par, local), quat.conjugate(rest[ji]))
            t = quat.rotate(quat.conjugate(n_i0), tgt - p_i)
            lim = rig.limits[i]
            if i == c - 1:                         # the last part: exact, with parallax
                e = eye_rel[:, i]
                hd, pd = _angles(t - e)
                for _ in range(3):
                    hd = self._unwrap_behind(hd, state[:, i, 0], hyst)
                    hc, pc = np.clip(hd, -lim[0], lim[0]), np.clip(pd, -lim[2], lim[1])
                    q = offset_quaternion(hc, pc)
                    hd, pd = _angles(t - quat.rotate(q, e))
                hd = self._unwrap_behind(hd, state[:, i, 0], hyst)
                # what the last part cannot take, the parts below take more of next frame
                res = np.stack([hd - np.clip(hd, -lim[0], lim[0]), pd - np.clip(pd, -lim[2], lim[1])], 1)
                sat = np.abs(res) > 1e-6
                decay = np.exp(-dt / 0.3)
                nb = np.where(sat, bias + 0.5 * res, bias * decay)
                self.bias[idx] = np.clip(nb, -rig.bias_limit, rig.bias_limit) if has_target else 0.0
            else:
                ht, pt = _angles(t - eye_rel[:, i])
                dh = (ht - h_fwd[:, i] + np.pi) % (2 * np.pi) - np.pi
                dh = np.where((np.abs(dh) > hyst) & (branch != 0) & (np.sign(dh) != branch),
                              dh + 2 * np.pi * branch, dh)
                if i == 0:
                    branch = np.where(np.abs(dh) > np.radians(10), np.sign(dh), branch)
                    dh = dh + bias[:, 0]
                    pt = pt + bias[:, 1]
                lims = rig.limits[i:]
                ah = _waterfill(dh, rig.weights[i:], -lims[:, 0], lims[:, 0])          # (n, k)
                # a joint's pitch tilts the final gaze by pitch x cos(heading still to be
                # turned above it): share the pitch in those effective terms
                above = np.cumsum(ah[:, ::-1], axis=1)[:, ::-1] - ah
                eff = np.cos(above)
                lo = np.minimum(-eff * lims[:, 2], eff * lims[:, 1])
                hi = np.maximum(-eff * lims[:, 2], eff * lims[:, 1])
                wts = rig.weights[i:] * np.maximum(np.abs(eff), 1e-3)
                q = _waterfill_w(pt - p_fwd[:, i], wts, lo, hi)[:, 0]
                hd = ah[:, 0]
                useful = np.abs(eff[:, 0]) > 0.05
                pd = np.where(useful, q / np.where(useful, eff[:, 0], 1.0), 0.0)
            want = np.stack([np.clip(hd, -lim[0], lim[0]), np.clip(pd, -lim[2], lim[1])], axis=1)
            if not has_target:
                want[:] = 0.0
            want *= w[:, None]
            step = rig.speeds[i] * dt
            a = state[:, i] + np.clip(want - state[:, i], -step, step)
            a[:, 0] = np.clip(a[:, 0], -lim[0], lim[0])
            a[:, 1] = np.clip(a[:, 1], -lim[2], lim[1])
            new[:, i] = a
            e_q = offset_quaternion(a[:, 0], a[:, 1])
            qloc = quat.multiply(quat.conjugate(rest[ji]), quat.multiply(e_q, rest[ji]))
            targets = rig.eyes if (i == c - 1 and len(rig.eyes)) else [ji]
            for jj in targets:
                if jj != ji:
                    qloc = quat.multiply(quat.conjugate(rest[jj]), quat.multiply(e_q, rest[jj]))
                rot[:, jj] = quat.normalize(quat.multiply(rot[:, jj], qloc))
            g_prev = quat.multiply(g_par, rot[:, ji])
            p_prev = p_i
            prev_joint = ji
        self.angles[idx, :c] = new
        return rot

    def _solve_numba(self, rig, idx, rot, root, target, dt, weight):
        from . import _fast

        k = _fast.kernels()
        n, c = len(idx), rig.count
        has_target = target is not None
        tgt = np.ascontiguousarray(target if has_target else np.zeros((n, 3)), np.float64)
        w = np.ascontiguousarray(np.ones(n) if weight is None else np.clip(weight, 0, 1), np.float64)
        state = np.ascontiguousarray(self.angles[idx, :c])
        bias = np.ascontiguousarray(self.bias[idx])
        rot = np.ascontiguousarray(rot)
        _fast.run_single_threaded(
            k.gaze, n, rig.parents, rig.rest_offsets, rig.path, rig.joints, rig.eyes, rig.head, rig.rest,
            rig.limits, rig.speeds, rig.weights, rig.eye_offset, rig.bias_limit,
            float(np.radians(180.0 - rig.settings.behind_hysteresis)), has_target, rot,
            np.ascontiguousarray(root, np.float64), tgt, w, state, bias, float(dt))
        self.angles[idx, :c] = state
        self.bias[idx] = bias
        return rot

    @staticmethod
    def _unwrap_behind(h, prev, hyst):
        """Keep the side the joint is already turned to for targets behind."""
        s = np.sign(prev)
        flip = (np.abs(h) > hyst) & (s != 0) & (np.sign(h) != s) & (np.abs(prev) > 1e-3)
        return np.where(flip, h + 2 * np.pi * s, h)
