"""Locomotion for a crowd: speed- and turn-driven blending with root motion.

:class:`Locomotion` holds the per-character state as arrays (N,): ground position
(x, z), heading, ground speed, yaw rate, gait phase, idle clock, jump clock, and the
kind (which :class:`runtime.animation.LocomotionClips` animates the character). Each
:meth:`Locomotion.update` takes the desired ground velocities from steering and:

1. turns each heading towards its desired direction with a speed-dependent turn-rate
   limit and a yaw-acceleration limit (a walking person turns at about the rate of
   the ``turn`` clip, 70 degrees/s; standing people turn faster, runners slower), and
   slows down for sharp turns;
2. moves the speed towards the desired one with acceleration limits;
3. advances the gait phase at ``speed / blended stride`` cycles per second, so the
   cadence follows the speed (phase matching between walk and run is in the clips);
4. moves the character by the blended root motion of its animation between the old
   and the new phase (and of the jump while one plays): the ground speed is exactly
   the speed the feet show, so feet do not skate;
5. plays triggered jumps as one-shots, crossfaded in and out.

Everything is vectorised over characters; per-kind clip figures are gathered by kind.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .animation import IDLE, JUMP, RUN, WALK, LocomotionClips, locomotion_weights


class LocomotionError(ValueError):
    """Bad locomotion input (shapes, kinds, settings)."""


@dataclass(frozen=True)
class LocomotionSettings:
    """Limits of the locomotion controller (SI units).

    acceleration, deceleration: m/s^2 limits on the ground speed.
    max_speed: as a multiple of the kind's run-clip speed.
    turn_rate_idle, turn_rate_walk, turn_rate_run: rad/s heading-rate limits standing,
        at walk speed and at run speed (linear in between); None for walk takes the
        ``turn`` clip's own rate.
    turn_gain: 1/s, yaw rate asked per radian of heading error.
    yaw_acceleration: rad/s^2 limit on the yaw rate's change.
    jump_fade_in, jump_fade_out: seconds of crossfade into and out of a jump.
    """

    acceleration: float = 1.6
    deceleration: float = 3.0
    max_speed: float = 1.3
    turn_rate_idle: float = np.radians(150.0)
    turn_rate_walk: float | None = None
    turn_rate_run: float = np.radians(55.0)
    turn_gain: float = 4.0
    yaw_acceleration: float = np.radians(540.0)
    jump_fade_in: float = 0.15
    jump_fade_out: float = 0.3

    def __post_init__(self):
        for k in ("acceleration", "deceleration", "max_speed", "turn_rate_idle", "turn_rate_run",
                  "turn_gain", "yaw_acceleration"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise LocomotionError(f"LocomotionSettings.{k} = {v!r}: must be positive")


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


class Locomotion:
    """Locomotion state of N characters (see the module doc).

    kinds: LocomotionClips, one per kind; kind_of: (N,) index into kinds.
    position: (N, 2) ground x, z; heading: (N,) radians (0 faces +Z).
    """

    def __init__(self, kinds, kind_of, position, heading=None, settings: LocomotionSettings =
                 LocomotionSettings(), seed: int = 0):
        self.kinds = list(kinds)
        if not self.kinds or not all(isinstance(k, LocomotionClips) for k in self.kinds):
            raise LocomotionError("kinds: expected a non-empty list of LocomotionClips")
        self.kind_of = np.asarray(kind_of, np.int64)
        n = len(self.kind_of)
        bad = n and (self.kind_of.min() < 0 or self.kind_of.max() >= len(self.kinds))
        if self.kind_of.ndim != 1 or bad:
            raise LocomotionError(f"kind_of: expected (N,) indices into {len(self.kinds)} kinds")
        self.position = np.array(position, np.float64).reshape(n, 2)
        self.heading = np.zeros(n) if heading is None else np.array(heading, np.float64).reshape(n)
        self.settings = settings
        rng = np.random.default_rng(seed)
        self.speed = np.zeros(n)
        self.yaw_rate = np.zeros(n)
        self.phase = rng.uniform(0.0, 1.0, n)
        self.idle_time = rng.uniform(0.0, 4.0, n)
        self.jump_time = np.full(n, -1.0)
        self.time = 0.0
        k = self.kinds
        self.walk_speed = np.array([c.speeds[0] for c in k])[self.kind_of]
        self.run_speed = np.array([c.speeds[1] for c in k])[self.kind_of]
        self.stride = np.array([c.stride[:, 2] for c in k])[self.kind_of]            # (N, 2)
        self.jump_duration = np.array([c.jump_duration for c in k])[self.kind_of]
        self.can_jump = np.array([c.has_jump for c in k])[self.kind_of]
        walk_turn = np.array([c.turn_rate if settings.turn_rate_walk is None else settings.turn_rate_walk
                              for c in k])
        self.turn_walk = walk_turn[self.kind_of]
        # stacked tables: (K, 2, M + 1, 3) displacement; jump (K, Tmax, 3) padded
        self.m = k[0].settings.table_samples
        if any(c.settings.table_samples != self.m for c in k):
            raise LocomotionError("all kinds must use the same AnimationSettings.table_samples")
        self._disp = np.stack([c.disp for c in k])
        self._disp_flat = np.ascontiguousarray(self._disp.reshape(-1, 3))
        self._stride3 = np.stack([c.stride for c in k])
        tj = max(len(c.jump_disp) for c in k)
        self._jump = np.zeros((len(k), tj, 3))
        self._jump_fps = np.array([c.jump_fps for c in k])
        self._jump_len = np.array([len(c.jump_disp) for c in k])
        for i, c in enumerate(k):
            self._jump[i, :len(c.jump_disp)] = c.jump_disp
            self._jump[i, len(c.jump_disp):] = c.jump_disp[-1]
        self.last_displacement = np.zeros((n, 2))
        #: "numba" (a compiled kernel, the default) or "numpy" (the reference); the same result
        self.backend = "numba"

    @property
    def count(self) -> int:
        return len(self.kind_of)

    # -- derived ---------------------------------------------------------------------------

    def jump_weight(self) -> np.ndarray:
        """(N,) crossfade weight of the jump layer."""
        s = self.settings
        t = self.jump_time
        on = t >= 0
        w_in = _smoothstep(t / s.jump_fade_in)
        w_out = _smoothstep((self.jump_duration - t) / s.jump_fade_out)
        return np.where(on, np.minimum(w_in, w_out), 0.0)

    def weights(self, idx=None) -> np.ndarray:
        """(n, 4) layer weights (idle, walk, run, jump), summing to 1, of all characters
        or those in ``idx``."""
        sl = slice(None) if idx is None else idx
        loco = locomotion_weights(self.speed[sl], self.walk_speed[sl], self.run_speed[sl])
        wj = self.jump_weight()[sl]
        out = np.empty((len(loco), 4))
        out[:, :3] = loco * (1.0 - wj)[:, None]
        out[:, JUMP] = wj
        return out

    def cadence_rate(self, speed=None) -> np.ndarray:
        """(N,) gait cycles per second at ``speed`` (default the current speeds)."""
        v = self.speed if speed is None else np.asarray(speed, np.float64)
        w = locomotion_weights(v, self.walk_speed, self.run_speed)
        s = w[:, WALK] * self.stride[:, 0] + w[:, RUN] * self.stride[:, 1]
        return np.where(s > 1e-9, v / np.maximum(s, 1e-9), 0.0)

    def turn_limit(self) -> np.ndarray:
        """(N,) rad/s heading-rate limit at the current speed."""
        s = self.settings
        v = self.speed
        a = np.clip(v / self.walk_speed, 0.0, 1.0)
        b = np.clip((v - self.walk_speed) / (self.run_speed - self.walk_speed), 0.0, 1.0)
        low = s.turn_rate_idle + (self.turn_walk - s.turn_rate_idle) * a
        return np.where(v <= self.walk_speed, low, self.turn_walk + (s.turn_rate_run - self.turn_walk) * b)

    # -- control ---------------------------------------------------------------------------

    def trigger_jump(self, mask) -> np.ndarray:
        """Start a jump for characters in ``mask`` ((N,) bool or indices) that are not
        already jumping and whose kind has a jump clip; returns the (N,) bool started."""
        m = np.zeros(self.count, bool)
        m[mask] = True
        m &= (self.jump_time < 0) & self.can_jump
        self.jump_time[m] = 0.0
        return m

    def _table(self, kind, phase, layer):
        f = np.mod(phase, 1.0) * self.m
        i = np.minimum(f.astype(np.int64), self.m - 1)
        a = (f - i)[:, None]
        flat = (kind * 2 + layer) * (self.m + 1) + i
        t = self._disp_flat
        return t[flat] * (1 - a) + t[flat + 1] * a

    def _jump_table(self, kind, t):
        f = np.clip(t * self._jump_fps[kind], 0.0, self._jump_len[kind] - 1.0)
        i = np.minimum(f.astype(np.int64), np.maximum(self._jump_len[kind] - 2, 0))
        a = np.clip(f - i, 0.0, 1.0)[:, None]
        i1 = np.minimum(i + 1, self._jump.shape[1] - 1)
        return self._jump[kind, i] * (1 - a) + self._jump[kind, i1] * a

    def update(self, dt: float, desired_velocity, facing=None) -> np.ndarray:
        """Advance by ``dt`` seconds towards the desired ground velocities (N, 2) (x, z)
        m/s; moves :attr:`position` and returns the (N, 2) displacement applied.
        ``facing``: (N,) headings (radians) to stand and turn to for agents asked for
        less than 0.5 m/s (a shuffle into place; NaN: walk as asked), as people
        standing together turn to each other."""
        dt = float(dt)
        if not (np.isfinite(dt) and dt >= 0):
            raise LocomotionError(f"dt = {dt!r}: must be a finite number of seconds >= 0")
        n = self.count
        vd = np.asarray(desired_velocity, np.float64)
        if vd.shape != (n, 2):
            raise LocomotionError(f"desired_velocity: expected ({n}, 2), got {vd.shape}")
        f = None
        if facing is not None:
            f = np.asarray(facing, np.float64)
            if f.shape != (n,):
                raise LocomotionError(f"facing: expected ({n},) headings, got {f.shape}")
        if self.backend == "numba":
            return self._update_numba(dt, vd, f)
        return self._update_numpy(dt, vd, f)

    def _update_numba(self, dt, vd, f):
        """:meth:`update` by the compiled kernel (:func:`runtime._crowd_kernels.locomotion_step`)."""
        from ._fast import crowd_kernels, run_single_threaded

        p = self.position                 # may be shared (CrowdScene's crowd moves with it)
        if not (p.flags.c_contiguous and p.flags.writeable and p.dtype == np.float64):
            return self._update_numpy(dt, vd, f)
        s = self.settings
        prm = np.array([s.acceleration, s.deceleration, s.max_speed, s.turn_rate_idle, s.turn_rate_run,
                        s.turn_gain, s.yaw_acceleration, s.jump_fade_in, s.jump_fade_out], np.float64)
        n = self.count
        for k in ("heading", "yaw_rate", "speed", "phase", "idle_time", "jump_time"):
            a = getattr(self, k)
            if not (a.flags.c_contiguous and a.flags.writeable and a.dtype == np.float64):
                setattr(self, k, np.array(a, np.float64))        # the kernel writes in place
        disp = np.empty((n, 2))
        run_single_threaded(
            crowd_kernels().locomotion_step, n, dt, np.ascontiguousarray(vd),
            np.empty(0) if f is None else np.ascontiguousarray(f), f is not None, prm, self.kind_of,
            self.walk_speed, self.run_speed, self.stride, self.turn_walk, self.jump_duration, self._disp_flat,
            self.m, self._stride3, self._jump, self._jump_fps, self._jump_len, self.heading, self.yaw_rate,
            self.speed, self.phase, self.idle_time, self.jump_time, self.position, disp)
        self.last_displacement = disp
        self.time += dt
        return disp

    def _update_numpy(self, dt, vd, f):
        """:meth:`update` in numpy: the reference the compiled kernel is tested against."""
        n = self.count
        s = self.settings
        want = np.hypot(vd[:, 0], vd[:, 1])
        moving = want > 1e-3
        turn_to = None
        if f is not None:
            turn_to = np.isfinite(f) & (want < 0.5)
            moving &= ~turn_to
        err = np.where(moving, _wrap(np.arctan2(vd[:, 0], vd[:, 1]) - self.heading), 0.0)
        if turn_to is not None and turn_to.any():
            err = np.where(turn_to, _wrap(np.where(turn_to, f, 0.0) - self.heading), err)
        jumping = self.jump_time >= 0
        # 1. heading
        limit = self.turn_limit()
        rate = np.clip(err * s.turn_gain, -limit, limit)
        rate = np.where(jumping, 0.0, rate)
        self.yaw_rate += np.clip(rate - self.yaw_rate, -s.yaw_acceleration * dt, s.yaw_acceleration * dt)
        h_old = self.heading
        self.heading = _wrap(self.heading + self.yaw_rate * dt)
        # 2. speed (slow down to turn sharply)
        target = np.minimum(want, s.max_speed * self.run_speed) * np.maximum(0.1, 0.5 + 0.5 * np.cos(err))
        target = np.where(moving, target, 0.0)
        self.speed = np.maximum(0.0, self.speed + np.clip(target - self.speed, -s.deceleration * dt,
                                                           s.acceleration * dt))
        # 3. phase, 4. root motion
        w = locomotion_weights(self.speed, self.walk_speed, self.run_speed)
        wj = self.jump_weight()
        p0 = self.phase
        p1 = p0 + self.cadence_rate() * dt
        kind = self.kind_of
        d = np.zeros((n, 3))
        for layer, col in ((0, WALK), (1, RUN)):
            dl = self._table(kind, p1, layer) - self._table(kind, p0, layer)
            dl += np.floor(p1)[:, None] * self._stride3[kind, layer]      # wrapped cycles
            d += w[:, col, None] * dl
        d *= (1.0 - wj)[:, None]
        self.phase = np.mod(p1, 1.0)
        self.idle_time += dt
        if np.any(jumping):
            t0 = self.jump_time
            t1 = t0 + dt
            dj = self._jump_table(kind, t1) - self._jump_table(kind, np.maximum(t0, 0.0))
            d += np.where(jumping, wj, 0.0)[:, None] * dj
            done = jumping & (t1 >= self.jump_duration)
            self.jump_time = np.where(jumping, t1, self.jump_time)
            self.jump_time[done] = -1.0
        # the displacement is in the heading frame (x left, z forward): rotate to world
        h = h_old + 0.5 * _wrap(self.heading - h_old)
        c, sn = np.cos(h), np.sin(h)
        disp = np.stack([c * d[:, 0] + sn * d[:, 2], -sn * d[:, 0] + c * d[:, 2]], axis=1)
        self.position += disp
        self.last_displacement = disp
        self.time += dt
        return disp


__all__ = ["Locomotion", "LocomotionError", "LocomotionSettings", "IDLE", "WALK", "RUN", "JUMP"]
