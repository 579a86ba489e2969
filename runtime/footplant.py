"""Online foot-plant IK: planted feet stay where they landed, on flat ground or a
height field (Kovar, Schreiner and Gleicher 2002, done per frame; REFERENCES.md, "IK and
foot plants").

Per near character and foot, every frame (:meth:`FootPlanter.solve`):

1. The animated ankle is placed in the world (character position, heading, ground
   height under the character) and moved vertically by the ground's height under the
   foot relative to under the character, so swinging feet follow the terrain too.
2. **Lock**: when the blended clip contact of a foot turns on, the foot's *displayed*
   position is stored as its plant and the IK target stays there, exactly, for the
   whole stance (in 3D: the ankle does not move while the heel is down).
3. **Unlock, smoothly**: when the contact ends (or the animated foot has drifted more
   than ``max_lock_distance`` away), the difference plant - animated foot becomes an
   offset that fades out with a smoothstep over ``release_time``; a new plant made
   during the fade starts from the displayed foot, so there is never a pop.
4. **Pelvis**: the hips are lowered just enough for both legs to reach their targets
   (downhill feet, steps, crouches), falling instantly when needed and rising back
   with time constant ``pelvis_rise``.
5. **Legs**: both legs of all characters in one call of the analytic two-bone IK of
   :func:`motions.ik.solve_two_bone`, knee towards :func:`motions.ik.knee_pole`, the
   foot keeping its animated world rotation; the chain's local rotations are rebuilt
   from the world corrections. Characters entering the near set fade the IK in over
   ``blend_in`` seconds.

State is kept as arrays over all N characters; only the near ones are read and written.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from motions import quat
from motions.ik import knee_pole, solve_two_bone
from motions.kinematics import global_pose

from . import _fast
from .animation import LocomotionClips


class FootPlantError(ValueError):
    """Bad input to the foot-plant controller."""


@dataclass(frozen=True)
class FootPlantSettings:
    """Foot-plant parameters (metres, seconds).

    lock_threshold: blended contact value above which a foot is planted.
    release_time: seconds over which an unlocked foot's offset fades out.
    max_lock_distance: a plant further than this from the animated foot (metres,
        horizontally) is released (the character turned or was pushed far away).
    pelvis_rise: seconds, time constant of the pelvis rising back after a drop.
    reach: fraction of the leg's reach (at the largest knee angle) the IK may use.
    blend_in: seconds to fade the IK in when a character becomes near.
    """

    lock_threshold: float = 0.5
    release_time: float = 0.2
    max_lock_distance: float = 0.3
    pelvis_rise: float = 0.12
    reach: float = 0.995
    blend_in: float = 0.25

    def __post_init__(self):
        for k in ("release_time", "max_lock_distance", "pelvis_rise", "reach", "blend_in"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise FootPlantError(f"FootPlantSettings.{k} = {v!r}: must be positive")
        if not 0 < self.reach <= 1:
            raise FootPlantError(f"FootPlantSettings.reach = {self.reach!r}: must lie in (0, 1]")


def flat_height(x, z):
    """The flat ground y = 0 (the default ground)."""
    return np.zeros(np.broadcast_shapes(np.shape(x), np.shape(z)))


def yaw_rotate(heading, v):
    """Rotate vectors v (..., 3) by headings (...,) about +Y (0 faces +Z)."""
    c, s = np.cos(heading), np.sin(heading)
    out = np.empty(np.broadcast_shapes(v.shape, np.shape(heading) + (3,)))
    out[..., 0] = c * v[..., 0] + s * v[..., 2]
    out[..., 1] = v[..., 1]
    out[..., 2] = -s * v[..., 0] + c * v[..., 2]
    return out


_FORWARD = np.array([0.0, 0.0, 1.0])
#: the knee's bend limits (radians) of the leg IK, and the reach they leave a leg
_KNEE_MIN, _KNEE_MAX = np.radians(10.0), np.radians(175.0)


def _leg_rig(clips: LocomotionClips) -> dict:
    """Arrays the compiled leg IK needs, computed once per clip set."""
    rig = getattr(clips, "_leg_rig", None)
    if rig is None:
        sk = clips.skeleton
        legs = clips.legs
        rest_g, _ = global_pose(sk, sk.rest_rotation, sk.rest_translation[0], joints=list(legs[:, 0]))
        rig = {"parents": np.ascontiguousarray(sk.parents, np.int64),
               "offsets": np.ascontiguousarray(sk.rest_translation, np.float64),
               "path": _fast.closure(sk.parents, legs[:, 2]),
               "joints": np.ascontiguousarray(legs.ravel(), np.int64),
               "rest_hip": np.ascontiguousarray(rest_g[legs[:, 0]], np.float64)}
        clips._leg_rig = rig
    return rig


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


class FootPlanter:
    """Foot-plant state for N characters (see the module doc)."""

    def __init__(self, count: int, settings: FootPlantSettings = FootPlantSettings()):
        n = int(count)
        self.settings = settings
        self.locked = np.zeros((n, 2), bool)
        self.lock = np.zeros((n, 2, 3))
        self.offset = np.zeros((n, 2, 3))
        self.release = np.zeros((n, 2))
        self.pelvis = np.zeros(n)
        self.weight = np.zeros(n)
        self.last_frame = np.full(n, -10, np.int64)
        self.frame = 0
        #: world ankle targets of the last solve (n, 2, 3), for tests and debugging
        self.last_targets = np.zeros((0, 2, 3))

    def _prm(self) -> np.ndarray:
        s = self.settings
        return np.array([s.lock_threshold, s.max_lock_distance, s.release_time, s.reach, s.pelvis_rise,
                         s.blend_in, np.cos(_KNEE_MAX)])

    def step(self) -> None:
        """Mark a new frame (characters not solved in the previous frame restart)."""
        self.frame += 1

    def solve(self, clips: LocomotionClips, idx, rotations, root, origin, heading, contact,
              ground=None, dt: float = 1 / 60, backend: str = "numba"):
        """Plant the feet of characters ``idx`` (n,).

        rotations: (n, J, 4) local rotations of the animated pose; root: (n, 3) its root
        translation (model space); origin: (n, 3) world position of each character's
        model origin (on the ground under it); heading: (n,) radians; contact: (n, 2)
        blended foot contacts (left, right); ground: a height function ``h(x, z)``
        (vectorised; e.g. :meth:`runtime.scene.HeightField.height`), None for y = 0.
        backend: "numba" (compiled twin, :mod:`runtime._kernels`) or "numpy" (the
        reference: :func:`motions.ik.solve_two_bone` and :func:`motions.ik.knee_pole`).
        Returns new (rotations (n, J, 4) float64, root (n, 3)).
        """
        if backend not in ("numba", "numpy"):
            raise FootPlantError(f"backend {backend!r}: expected 'numba' or 'numpy'")
        s = self.settings
        idx = np.asarray(idx, np.int64)
        n = len(idx)
        rot = np.asarray(rotations, np.float64)
        root = np.array(root, np.float64)
        if n == 0:
            return rot, root
        sk = clips.skeleton
        if rot.shape != (n, sk.joint_count, 4) or root.shape != (n, 3):
            raise FootPlantError(f"rotations {rot.shape} / root {root.shape}: expected ({n}, "
                                 f"{sk.joint_count}, 4) / ({n}, 3)")
        height = flat_height if ground is None else ground
        origin = np.asarray(origin, np.float64)
        heading = np.asarray(heading, np.float64)
        legs = clips.legs                                       # (2, 3): hip, knee, ankle
        if backend == "numba":
            rig = _leg_rig(clips)
            k = _fast.kernels()
            rot = np.ascontiguousarray(rot)
            lp = np.empty((n, 6, 3))
            lg = np.empty((n, 6, 4))
            k.path_positions(rig["parents"], rig["offsets"], rig["path"], rig["joints"], rot,
                             np.ascontiguousarray(root), lp, lg)
            lp = lp.reshape(n, 2, 3, 3)
            hip, knee, ank_m = lp[:, :, 0], lp[:, :, 1], lp[:, :, 2]
        else:
            grot, gpos = global_pose(sk, rot, root, joints=legs[:, 2])
            hip, knee, ank_m = gpos[:, legs[:, 0]], gpos[:, legs[:, 1]], gpos[:, legs[:, 2]]
        ank_w = origin[:, None] + yaw_rotate(heading[:, None], ank_m)
        h_foot = height(ank_w[..., 0], ank_w[..., 2])
        if backend == "numba":
            target, t_m = np.empty((n, 2, 3)), np.empty((n, 2, 3))
            pelvis, w = np.empty(n), np.empty(n)
            def c(a):
                return np.ascontiguousarray(a, np.float64)

            k.plant_feet(idx, self.frame, float(dt), self._prm(), c(hip), c(knee), c(ank_m), c(ank_w),
                         c(h_foot), c(origin), c(heading), c(contact),
                         self.locked, self.lock, self.offset, self.release, self.pelvis, self.weight,
                         self.last_frame, target, t_m, pelvis, w)
            self.last_targets = target
            out = rot.copy()
            k.leg_ik(rig["parents"], rig["offsets"], rig["path"], legs, rig["rest_hip"], _FORWARD, out,
                     np.ascontiguousarray(root), t_m, pelvis, w,
                     float(_KNEE_MIN), float(_KNEE_MAX))
            root[:, 1] -= pelvis * w
            return out, root
        anim = ank_w.copy()
        anim[..., 1] += h_foot - origin[:, None, 1]
        # (re)start characters that were not solved last frame
        fresh = self.last_frame[idx] != self.frame - 1
        if np.any(fresh):
            f = idx[fresh]
            self.locked[f] = False
            self.offset[f] = 0.0
            self.release[f] = 0.0
            self.pelvis[f] = 0.0
            self.weight[f] = 0.0
        self.last_frame[idx] = self.frame
        locked = self.locked[idx]
        lock = self.lock[idx]
        offset = self.offset[idx]
        release = self.release[idx]
        shown = anim + offset * _smoothstep(release)[..., None]
        on = np.asarray(contact) > s.lock_threshold
        drift = np.hypot(lock[..., 0] - anim[..., 0], lock[..., 2] - anim[..., 2])
        release_now = locked & (~on | (drift > s.max_lock_distance))
        start = on & ~locked & ~release_now
        # unlock: carry the difference as a fading offset
        offset = np.where(release_now[..., None], lock - anim, offset)
        release = np.where(release_now, 1.0, np.maximum(release - dt / s.release_time, 0.0))
        locked = (locked & ~release_now) | start
        lock = np.where(start[..., None], shown, lock)
        release = np.where(start, 0.0, release)
        offset = np.where(start[..., None], 0.0, offset)
        target = np.where(locked[..., None], lock, anim + offset * _smoothstep(release)[..., None])
        self.locked[idx], self.lock[idx], self.offset[idx], self.release[idx] = locked, lock, offset, release
        self.last_targets = target
        # targets in model space
        t_m = yaw_rotate(-heading[:, None], target - origin[:, None])
        # pelvis drop so both legs reach
        l1 = np.linalg.norm(knee - hip, axis=-1)
        l2 = np.linalg.norm(ank_m - knee, axis=-1)
        reach = s.reach * np.sqrt(np.maximum(l1 ** 2 + l2 ** 2 - 2 * l1 * l2 * np.cos(_KNEE_MAX), 0))
        v = hip[..., 1] - t_m[..., 1]
        r = np.hypot(hip[..., 0] - t_m[..., 0], hip[..., 2] - t_m[..., 2])
        need = np.where(r < reach, v - np.sqrt(np.maximum(reach ** 2 - r ** 2, 0.0)), v)
        need = np.maximum(need.max(axis=1), 0.0)
        fall = np.exp(-dt / s.pelvis_rise)
        pelvis = np.maximum(need, self.pelvis[idx] * fall + need * (1 - fall))
        self.pelvis[idx] = pelvis
        w = np.minimum(self.weight[idx] + dt / s.blend_in, 1.0)
        self.weight[idx] = w
        drop = np.zeros((n, 1, 3))
        drop[:, 0, 1] = -pelvis
        root[:, 1] -= pelvis
        # legs: one batched analytic solve for both legs
        poles = np.stack([knee_pole(sk, grot, gpos, tuple(leg)) for leg in legs], axis=1)
        upper, lower, _, _, _ = solve_two_bone(hip + drop, knee + drop, ank_m + drop, t_m, poles)
        par = sk.parents
        ju, jm, je = legs[:, 0], legs[:, 1], legs[:, 2]
        g_u, g_m, g_e = grot[:, ju], grot[:, jm], grot[:, je]
        gp_u = grot[:, par[ju]]
        new_u = quat.multiply(quat.conjugate(gp_u), quat.multiply(upper, g_u))
        gp_m = quat.multiply(upper, grot[:, par[jm]])
        new_m = quat.multiply(quat.conjugate(gp_m), quat.multiply(lower, g_m))
        gp_e = quat.multiply(lower, grot[:, par[je]])
        new_e = quat.multiply(quat.conjugate(gp_e), g_e)                 # the foot keeps its rotation
        out = rot.copy()
        for col, q in ((ju, new_u), (jm, new_m), (je, new_e)):
            q = q / np.linalg.norm(q, axis=-1, keepdims=True)
            out[:, col] = q
        partial = w < 1.0
        if np.any(partial):
            cols = legs.ravel()
            a = rot[partial][:, cols]
            b = out[partial][:, cols]
            out_p = out[partial]
            out_p[:, cols] = quat.slerp(a, b, np.broadcast_to(w[partial][:, None], a.shape[:-1]))
            out[partial] = out_p
            root[partial, 1] += pelvis[partial] * (1.0 - w[partial])
        return out, root
