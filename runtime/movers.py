"""Moving obstacles: carts, service vehicles, a cleaning robot, a tram, each a circle or
a box that follows a path at its own speed and yields to nobody.

:class:`Movers` holds M of them as arrays; :meth:`Movers.at` gives, for any time, their
ground positions, headings and velocities (a pure function of time, so a recorded or
replayed scene places them the same way), and :meth:`Movers.obstacles` the same as
:class:`runtime.navigation.Obstacles`, whose signed distance the crowd uses. A mover
travels its path (a polyline of two or more points) at a constant speed, facing the
way it goes: round and round (``loop``: the last point joins the first) or there and
back. ``start`` is how far along the path (metres) it is at time 0.

The crowd (:class:`runtime.crowd.Crowd`, ``movers=``) treats them as Unity's
NavMeshObstacle without carving or a Recast agent of infinite weight: agents predict
the time to collision with each mover near them and step aside from its path, keep
their personal space from it, and the overlap projection moves any body still inside
one back onto its surface (a mover is never pushed). The flow fields do not know
them: a mover crosses the ways, it does not block them.

In a scene file (:func:`runtime.navigation.read_scene`)::

    "movers": [{"box": [size_x, size_z], "path": [[x, z], ...], "speed": 1.5,
                "loop": true, "start": 0.0, "height": 1.6},
               {"circle": radius, "path": [[x, z], [x, z]], "speed": 0.8}]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .navigation import NavigationError, Obstacles, _numbers, _yaw_rotate


@dataclass(frozen=True)
class MoverState:
    """Where the movers are at one time: position (M, 2) x, z metres; heading (M,)
    radians about +Y (0 faces +Z, the characters' convention); velocity (M, 2) m/s."""

    position: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray


class Movers:
    """M moving obstacles (see the module doc).

    shapes: (M,) "circle" or "box"; sizes: (M, 2) the radius and 0, or the box's full
    size along its own x (across its way) and z (along its way), metres; paths: M
    arrays (P_i, 2) of ground points; speed: (M,) m/s > 0; loop: (M,) bool; start:
    (M,) metres along the path at time 0; height: (M,) metres (drawing only).
    """

    def __init__(self, shapes, sizes, paths, speed, loop=True, start=0.0, height=1.6):
        m = len(shapes)
        self.shapes = [str(s) for s in shapes]
        if any(s not in ("circle", "box") for s in self.shapes):
            raise NavigationError(f"movers: shapes must be 'circle' or 'box', got {self.shapes}")
        self.sizes = np.asarray(sizes, np.float64).reshape(m, 2)
        self.speed = np.broadcast_to(np.asarray(speed, np.float64), (m,)).copy()
        self.loop = np.broadcast_to(np.asarray(loop, bool), (m,)).copy()
        self.start = np.broadcast_to(np.asarray(start, np.float64), (m,)).copy()
        self.height = np.broadcast_to(np.asarray(height, np.float64), (m,)).copy()
        if len(paths) != m:
            raise NavigationError(f"movers: {m} shapes but {len(paths)} paths")
        self.paths = []
        for i, p in enumerate(paths):
            p = np.asarray(p, np.float64)
            if p.ndim != 2 or p.shape[1] != 2 or len(p) < 2 or not np.all(np.isfinite(p)):
                raise NavigationError(f"mover {i}: path must be two or more finite [x, z] points")
            self.paths.append(p)
        for k, a in (("speed", self.speed), ("start", self.start), ("height", self.height)):
            if not np.all(np.isfinite(a)):
                raise NavigationError(f"movers: every {k} must be finite")
        if np.any(self.speed <= 0) or np.any(self.height <= 0):
            raise NavigationError("movers: speeds and heights must be > 0")
        circle = np.array([s == "circle" for s in self.shapes], bool)
        if np.any(self.sizes[circle, 0] <= 0) or np.any(self.sizes[~circle] <= 0):
            raise NavigationError("movers: radii and sizes must be > 0")
        self._circle = circle
        self._last = None
        self._last_obstacles = None
        # Each path as segments (closing the loop where it loops), with their lengths and
        # the arc length at each segment's start, padded to one (M, S) table.
        segs = []
        for p, lp in zip(self.paths, self.loop):
            pts = np.vstack([p, p[:1]]) if lp else p
            d = np.diff(pts, axis=0)
            segs.append((pts[:-1], d, np.hypot(d[:, 0], d[:, 1])))
        self.length = np.array([s[2].sum() for s in segs])
        bad = np.flatnonzero(self.length <= 1e-9)
        if len(bad):
            raise NavigationError(f"mover {int(bad[0])}: its path has no length")
        s_max = max(len(s[2]) for s in segs)
        self._a = np.zeros((m, s_max, 2))
        self._d = np.zeros((m, s_max, 2))
        self._len = np.zeros((m, s_max))
        self._cum = np.full((m, s_max), np.inf)
        for i, (a, d, ln) in enumerate(segs):
            k = len(ln)
            self._a[i, :k], self._d[i, :k], self._len[i, :k] = a, d, ln
            self._cum[i, :k] = np.concatenate([[0.0], np.cumsum(ln)[:-1]])

    @property
    def count(self) -> int:
        return len(self.shapes)

    @property
    def reach(self) -> np.ndarray:
        """(M,) metres from a mover's centre to its farthest point (the radius, or half
        the box's diagonal)."""
        return np.where(self._circle, self.sizes[:, 0], 0.5 * np.hypot(self.sizes[:, 0], self.sizes[:, 1]))

    def at(self, t: float) -> MoverState:
        """Positions, headings and velocities at time ``t`` seconds (module doc); the
        last time asked is kept (a frame asks for it several times)."""
        t = float(t)
        cached = self._last
        if cached is not None and cached[0] == t:
            return cached[1]
        state = self._place(t)
        self._last = (t, state)
        return state

    def _place(self, t: float) -> MoverState:
        m = self.count
        s = self.start + self.speed * float(t)
        direction = np.ones(m)
        if np.any(self.loop):
            s = np.where(self.loop, np.mod(s, self.length), s)
        back = ~self.loop
        if np.any(back):                                 # there and back: a triangle wave
            u = np.mod(s, 2 * self.length)
            going = u <= self.length
            s = np.where(back, np.where(going, u, 2 * self.length - u), s)
            direction = np.where(back & ~going, -1.0, 1.0)
        k = np.maximum((self._cum <= s[:, None]).sum(axis=1) - 1, 0)
        rows = np.arange(m)
        ln = self._len[rows, k]
        f = np.clip((s - self._cum[rows, k]) / np.maximum(ln, 1e-12), 0.0, 1.0)
        d = self._d[rows, k]
        pos = self._a[rows, k] + f[:, None] * d
        unit = d / np.maximum(ln, 1e-12)[:, None] * direction[:, None]
        heading = np.arctan2(unit[:, 0], unit[:, 1])
        return MoverState(pos, heading, unit * self.speed[:, None])

    def obstacles(self, t: float | MoverState) -> Obstacles:
        """The movers at time ``t`` (or as in a :class:`MoverState`) as
        :class:`runtime.navigation.Obstacles`: their signed distance and normals, and
        model matrices to draw them; boxes turned to face their way."""
        if not isinstance(t, MoverState):
            cached = self._last_obstacles
            if cached is not None and cached[0] == float(t):
                return cached[1]
            out = self.obstacles(self.at(t))
            self._last_obstacles = (float(t), out)
            return out
        st = t
        c, b = self._circle, ~self._circle
        circles = np.column_stack([st.position[c], self.sizes[c, 0], self.height[c]])
        boxes = np.column_stack([st.position[b], 0.5 * self.sizes[b, 0], 0.5 * self.sizes[b, 1],
                                 st.heading[b], self.height[b]])
        return Obstacles(circles, boxes)

    def time_to_collision(self, t: float, points, velocity, radius, horizon: float):
        """For agents at ``points`` (N, 2) walking at ``velocity`` (N, 2) with body
        ``radius`` (N,): the time (N, M) seconds until each would touch each mover if
        both kept their velocities (0: touching it and closing in; inf: not within
        ``horizon``, or moving apart), and
        the separation (N, M, 2) from the mover to the agent at that moment, in the
        world. A circle: the agents' own quadratic; a box: a ray against the box grown
        by the radius (its corners square, so a touch at a corner is seen a little early)."""
        return self._collisions(t, points, velocity, radius, horizon)[:2]

    def aside(self, t: float, points, velocity, radius, horizon: float):
        """The time to collision (N, M) of :meth:`time_to_collision` and the direction
        (N, M, 2 unit vectors) for each agent to step out of each mover's path: the separation
        at impact across the relative velocity; head on, the agent's offset now across
        it; failing that, the agent's right of it."""
        tau, sep, x, w = self._collisions(t, points, velocity, radius, horizon)
        u = w / np.maximum(np.hypot(w[..., 0], w[..., 1]), 1e-9)[..., None]
        side = sep - (sep * u).sum(-1, keepdims=True) * u
        now = x - (x * u).sum(-1, keepdims=True) * u
        right = np.stack([-u[..., 1], u[..., 0]], -1)
        side = np.where(np.hypot(side[..., 0], side[..., 1])[..., None] > 0.05, side,
                        np.where(np.hypot(now[..., 0], now[..., 1])[..., None] > 0.05, now, right))
        return tau, side / np.maximum(np.hypot(side[..., 0], side[..., 1]), 1e-9)[..., None]

    def _collisions(self, t, points, velocity, radius, horizon):
        """:meth:`time_to_collision`'s (tau, separation at impact), with the offsets
        (N, M, 2) mover -> agent now and the relative velocities."""
        st = self.at(t)
        p = np.asarray(points, np.float64)
        v = np.asarray(velocity, np.float64)
        r = np.asarray(radius, np.float64)[:, None]
        x = p[:, None, :] - st.position[None]                     # (N, M, 2) mover -> agent
        w = v[:, None, :] - st.velocity[None]                     # relative velocity
        tau = np.full(x.shape[:2], np.inf)
        c = self._circle
        if np.any(c):
            xc, wc = x[:, c], w[:, c]
            rr = r + self.sizes[None, c, 0]
            a = (wc ** 2).sum(-1)
            bb = (xc * wc).sum(-1)
            cc = (xc ** 2).sum(-1) - rr ** 2
            disc = bb * bb - a * cc
            ok = (a > 1e-9) & (disc > 0) & (cc > 0)
            root = np.where(ok, (-bb - np.sqrt(np.where(ok, disc, 0.0))) / np.where(ok, a, 1.0), np.inf)
            root = np.where((cc <= 0) & (bb < 0), 0.0, root)          # touching and closing: now
            tau[:, c] = np.where(root >= 0, root, np.inf)
        b = ~c
        if np.any(b):
            h = st.heading[None, b]
            lx, lz = _yaw_rotate(-h, x[:, b, 0], x[:, b, 1])         # into the box's frame
            ux, uz = _yaw_rotate(-h, w[:, b, 0], w[:, b, 1])
            ex = 0.5 * self.sizes[None, b, 0] + r
            ez = 0.5 * self.sizes[None, b, 1] + r
            inside = (np.abs(lx) < ex) & (np.abs(lz) < ez)
            t_near = np.full(lx.shape, -np.inf)
            t_far = np.full(lx.shape, np.inf)
            for q, u, e in ((lx, ux, ex), (lz, uz, ez)):            # slabs of the grown box
                moving = np.abs(u) > 1e-9
                su = np.where(moving, u, 1.0)
                t0, t1 = (-e - q) / su, (e - q) / su
                lo, hi = np.minimum(t0, t1), np.maximum(t0, t1)
                lo = np.where(moving, lo, np.where(np.abs(q) < e, -np.inf, np.inf))
                hi = np.where(moving, hi, np.where(np.abs(q) < e, np.inf, -np.inf))
                t_near, t_far = np.maximum(t_near, lo), np.minimum(t_far, hi)
            hit = (t_near <= t_far) & (t_near > 0) & ~inside
            closing = (lx * ux + lz * uz) < 0
            tau[:, b] = np.where(hit, t_near, np.where(inside & closing, 0.0, np.inf))
        tau = np.where(tau < horizon, tau, np.inf)
        sep = x + w * np.where(np.isfinite(tau), tau, 0.0)[..., None]
        return tau, sep, x, w


def parse_movers(items, source: str) -> Movers | None:
    """:class:`Movers` from a scene file's ``movers`` list (module doc); every problem is
    one :class:`runtime.navigation.NavigationError` naming the file and the mover."""
    if items is None or items == []:
        return None
    if not isinstance(items, list):
        raise NavigationError(f"{source}: movers must be a list")
    shapes, sizes, paths, speed, loop, start, height = [], [], [], [], [], [], []
    for i, mv in enumerate(items):
        what = f"{source}: mover {i}"
        if not isinstance(mv, dict) or ("circle" in mv) == ("box" in mv):
            raise NavigationError(f"{what}: expected an object with either \"circle\" or \"box\"")
        extra = set(mv) - {"circle", "box", "path", "speed", "loop", "start", "height"}
        if extra:
            raise NavigationError(f"{what}: unknown key(s) {sorted(extra)}")
        if "path" not in mv or "speed" not in mv:
            raise NavigationError(f"{what}: needs a \"path\" ([[x, z], ...]) and a \"speed\" (m/s)")
        if "circle" in mv:
            shapes.append("circle")
            sizes.append([_numbers([mv["circle"]], 1, f"{what}: circle (radius)")[0], 0.0])
        else:
            shapes.append("box")
            sizes.append(_numbers(mv["box"], 2, f"{what}: box [size_x, size_z]"))
        pts = mv["path"]
        if not isinstance(pts, list) or len(pts) < 2:
            raise NavigationError(f"{what}: path must be a list of two or more [x, z] points")
        paths.append([_numbers(p, 2, f"{what}: path point {k}") for k, p in enumerate(pts)])
        speed.append(_numbers([mv["speed"]], 1, f"{what}: speed")[0])
        lp = mv.get("loop", True)
        if not isinstance(lp, bool):
            raise NavigationError(f"{what}: loop must be true or false")
        loop.append(lp)
        start.append(_numbers([mv.get("start", 0.0)], 1, f"{what}: start")[0])
        height.append(_numbers([mv.get("height", 1.6)], 1, f"{what}: height")[0])
        try:
            Movers(shapes[-1:], sizes[-1:], paths[-1:], speed[-1:], loop[-1:], start[-1:], height[-1:])
        except NavigationError as exc:
            raise NavigationError(f"{what}: {str(exc).split(': ', 1)[-1]}") from None
    return Movers(shapes, sizes, paths, speed, loop, start, height)


__all__ = ["MoverState", "Movers", "parse_movers"]
