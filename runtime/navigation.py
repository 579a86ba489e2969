"""Static obstacles on the ground and the crowd's way around them: flow fields to
waypoints, and scene files.

:class:`Obstacles` holds circles (pillars, trees, bollards) and boxes (walls, kiosks,
buildings; each turned by a yaw) as arrays, with a vectorised signed distance and its
outward normal for any number of ground points (x, z). Agents use it twice: steering
pushes a body away from an obstacle it comes within its personal space of, and the
overlap projection (:meth:`runtime.crowd.Crowd.resolve_overlaps`) moves any body still
inside one back onto its surface, so no character stands in a wall.

Going *around* an obstacle needs more than a push: an agent whose goal lies behind a
wall walks into it and stays there. :class:`Navigation` therefore lays a grid over the
walkable area (``cell`` metres), blocks the cells whose centres lie within
``clearance`` (a body's radius) of an obstacle, and computes for each waypoint the
shortest walking distance from every cell: one multi-source call of scipy's Dijkstra
on the 16-connected grid, edges weighted by their length (the 8 neighbours and the 8
knight's moves, which cut the grid's overestimate of a slanted way from up to 8 % to
up to 3 %). From each cell the first step of the shortest way is the neighbour down
which that distance falls fastest; agents read these directions bilinearly at their
positions each frame, all at once (a flow field, as crowd systems use for many agents
sharing few goals: one field per waypoint, not one path per agent). Goals are the
waypoints: an agent that reaches one picks another at random.

The shortest way is not the quickest once a crowd is on it: a narrow gap jams while a
wider one farther off stands empty, and two streams meeting head-on in one gap block
each other. :meth:`Navigation.replan` therefore plans the ways again round the crowd
as it stands, in the manner of continuum crowds (Treuille, Cooper and Popović 2006):
the crowd's density and mean velocity are spread on the grid, each step costs the time
it takes at the speed one can walk it there (free where the crowd is thin; in a dense
crowd its own speed along the step, so that walking with a stream is cheap and against
one or into a queue dear), and a Dijkstra per waypoint on the directed grid gives the
cost to go, whose cheapest first steps become the new directions. The crowd replans
every waypoint once every ``SteeringSettings.replan_interval`` seconds, a waypoint or
two a frame.

A scene file (:func:`read_scene`) is JSON::

    {"bounds": [xmin, zmin, xmax, zmax],
     "obstacles": [{"circle": [x, z, radius], "height": 2.0},
                   {"box": [x, z, size_x, size_z], "yaw": 30, "height": 3.0}],
     "waypoints": [[x, z], {"at": [x, z], "dwell": [2, 8]}, ...],
     "movers": [{"box": [size_x, size_z], "path": [[x, z], ...], "speed": 1.5}]}

with metres, degrees and seconds; every key is optional (no waypoints: 16 spread over
the free area). A waypoint's ``dwell`` (seconds, or [min, max]) is how long an agent
arriving there stands (in the idle clip) before walking on to the next. Movers are
carts and vehicles on paths (:mod:`runtime.movers`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from avatars import SkinnedMesh


class NavigationError(ValueError):
    """Bad obstacles, waypoints or scene file."""


def _yaw_rotate(yaw: np.ndarray, x: np.ndarray, z: np.ndarray):
    """(x, z) turned by ``yaw`` radians about +Y (as headings: yaw pi/2 takes +Z to +X)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return c * x + s * z, -s * x + c * z


@dataclass(frozen=True, eq=False)
class Obstacles:
    """Circles (C, 4): x, z, radius, height; boxes (B, 6): x, z, half size x, half size
    z, yaw (radians about +Y), height. Metres; every obstacle stands on y = 0."""

    circles: np.ndarray
    boxes: np.ndarray

    def __init__(self, circles=(), boxes=()):
        c = np.asarray(circles, np.float64).reshape(-1, 4)
        b = np.asarray(boxes, np.float64).reshape(-1, 6)
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(b))):
            raise NavigationError("obstacles: every figure must be finite")
        if np.any(c[:, 2:] <= 0) or np.any(b[:, [2, 3, 5]] <= 0):
            raise NavigationError("obstacles: radii, sizes and heights must be > 0")
        object.__setattr__(self, "circles", c)
        object.__setattr__(self, "boxes", b)

    @property
    def count(self) -> int:
        return len(self.circles) + len(self.boxes)

    def signed_distance(self, points, chunk: int = 16384,
                        backend: str = "numba") -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (N,) metres from ground points (N, 2) x, z to the nearest
        obstacle (negative inside) and the unit outward normal (N, 2) there (+X for a
        point with no obstacle at all, whose distance is +inf). backend: "numba" (a
        compiled loop, :func:`runtime._crowd_kernels.obstacle_distance`) or "numpy"
        (the reference; chunks of ``chunk`` points bound its (N, M) temporaries)."""
        p = np.asarray(points, np.float64).reshape(-1, 2)
        if backend not in ("numba", "numpy"):
            raise NavigationError(f"backend {backend!r}: expected 'numba' or 'numpy'")
        if backend == "numba":
            from ._fast import crowd_kernels

            d, n = np.empty(len(p)), np.empty((len(p), 2))
            crowd_kernels().obstacle_distance(np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1]),
                                              self.circles, self.boxes, d, n)
            return d, n
        d = np.full(len(p), np.inf)
        n = np.zeros((len(p), 2))
        n[:, 0] = 1.0
        for s in range(0, len(p), chunk):                       # bounded (n, M) temporaries
            ds, ns = self._nearest(p[s:s + chunk])
            d[s:s + chunk], n[s:s + chunk] = ds, ns
        return d, n

    def _nearest(self, p: np.ndarray):
        parts_d, parts_n = [], []
        if len(self.circles):
            c = self.circles
            x = p[:, None, 0] - c[None, :, 0]
            z = p[:, None, 1] - c[None, :, 1]
            r = np.hypot(x, z)
            safe = np.maximum(r, 1e-12)
            parts_d.append(r - c[None, :, 2])
            away = r > 1e-12
            parts_n.append(np.stack([np.where(away, x / safe, 1.0), np.where(away, z / safe, 0.0)], -1))
        if len(self.boxes):
            b = self.boxes
            lx, lz = _yaw_rotate(-b[None, :, 4], p[:, None, 0] - b[None, :, 0], p[:, None, 1] - b[None, :, 1])
            qx, qz = np.abs(lx) - b[None, :, 2], np.abs(lz) - b[None, :, 3]
            ox, oz = np.maximum(qx, 0.0), np.maximum(qz, 0.0)
            out = np.hypot(ox, oz)
            parts_d.append(out + np.minimum(np.maximum(qx, qz), 0.0))
            # Outward normal: from the nearest point outside; the nearest face's inside.
            safe = np.maximum(out, 1e-12)
            face_x = qx >= qz
            nx = np.where(out > 1e-12, ox / safe, face_x.astype(np.float64)) * np.sign(lx + (lx == 0))
            nz = np.where(out > 1e-12, oz / safe, (~face_x).astype(np.float64)) * np.sign(lz + (lz == 0))
            wx, wz = _yaw_rotate(b[None, :, 4], nx, nz)
            parts_n.append(np.stack([wx, wz], -1))
        if not parts_d:
            return np.full(len(p), np.inf), np.tile([1.0, 0.0], (len(p), 1))
        d = np.concatenate(parts_d, axis=1)
        nrm = np.concatenate(parts_n, axis=1)
        k = np.argmin(d, axis=1)
        rows = np.arange(len(p))
        return d[rows, k], nrm[rows, k]

    def model_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """(C, 4, 4) and (B, 4, 4) float32 model matrices placing :func:`cylinder_mesh`
        and :func:`box_mesh` (unit primitives) as the circles and the boxes."""
        def place(x, z, sx, sz, yaw, h):
            m = np.zeros((len(x), 4, 4), np.float32)
            c, s = np.cos(yaw), np.sin(yaw)
            m[:, 0, 0], m[:, 0, 2] = c * sx, s * sz
            m[:, 2, 0], m[:, 2, 2] = -s * sx, c * sz
            m[:, 1, 1] = h
            m[:, 0, 3], m[:, 2, 3], m[:, 3, 3] = x, z, 1.0
            return m

        c, b = self.circles, self.boxes
        return (place(c[:, 0], c[:, 1], c[:, 2], c[:, 2], np.zeros(len(c)), c[:, 3]),
                place(b[:, 0], b[:, 1], b[:, 2], b[:, 3], b[:, 4], b[:, 5]))

    def to_json(self) -> list[dict]:
        out = [{"circle": [float(x), float(z), float(r)], "height": float(h)} for x, z, r, h in self.circles]
        out += [{"box": [float(x), float(z), 2 * float(hx), 2 * float(hz)], "yaw": math.degrees(float(y)),
                 "height": float(h)} for x, z, hx, hz, y, h in self.boxes]
        return out


def _one_joint(v, f, n, color) -> SkinnedMesh:
    k = len(v)
    col = np.tile(np.array([*color, 255], np.uint8), (k, 1))
    j = np.zeros((k, 4), np.uint16)
    w = np.zeros((k, 4), np.float32)
    w[:, 0] = 1.0
    return SkinnedMesh(np.asarray(v, np.float32), np.asarray(f, np.uint32), j, w,
                       np.eye(4, dtype=np.float32)[None], normals=np.asarray(n, np.float32), colors=col)


def box_mesh(color=(176, 168, 156)) -> SkinnedMesh:
    """A box from (-1, 0, -1) to (1, 1, 1) (one joint), flat-shaded: 24 vertices."""
    v, n, f = [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            normal = np.zeros(3)
            normal[axis] = sign
            u, w = [a for a in range(3) if a != axis]
            corners = []
            for cu, cw in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                q = np.zeros(3)
                q[axis], q[u], q[w] = sign, cu, cw
                corners.append(q)
            base = len(v)
            a, b, c = corners[0], corners[1], corners[2]
            quad = [0, 1, 2, 0, 2, 3] if np.dot(np.cross(b - a, c - a), normal) > 0 else [0, 2, 1, 0, 3, 2]
            v += corners
            n += [normal] * 4
            f += [tuple(base + q for q in quad[:3]), tuple(base + q for q in quad[3:])]
    v = np.array(v)
    v[:, 1] = 0.5 * (v[:, 1] + 1.0)                    # y from 0 to 1
    return _one_joint(v, f, n, color)


def cylinder_mesh(segments: int = 24, color=(150, 156, 166)) -> SkinnedMesh:
    """A cylinder of radius 1 from y = 0 to y = 1 (one joint): smooth sides, a flat top
    and bottom."""
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(a), np.zeros(segments), np.sin(a)], 1)
    side = np.concatenate([ring, ring + [0.0, 1.0, 0.0]])
    k = np.arange(segments)
    k1 = (k + 1) % segments
    f_side = np.concatenate([np.stack([k, k + segments, k1], 1),
                             np.stack([k1, k + segments, k1 + segments], 1)])
    top = ring + [0.0, 1.0, 0.0]
    bottom = ring.copy()
    base_t, base_b = 2 * segments, 3 * segments
    ct, cb = 4 * segments, 4 * segments + 1
    f_top = np.stack([np.full(segments, ct), base_t + k1, base_t + k], 1)
    f_bot = np.stack([np.full(segments, cb), base_b + k, base_b + k1], 1)
    v = np.concatenate([side, top, bottom, [[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]]])
    up, down = np.tile([0.0, 1.0, 0.0], (segments, 1)), np.tile([0.0, -1.0, 0.0], (segments, 1))
    n = np.concatenate([ring, ring, up, down, [[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]])
    f = np.concatenate([f_side, f_top, f_bot])
    # Outward winding (counter-clockwise seen from outside), as the renderer culls back faces.
    tri = v[f]
    outward = np.einsum("fi,fi->f", np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), n[f].mean(1))
    f = np.where(outward[:, None] < 0, f[:, [0, 2, 1]], f)
    return _one_joint(v, f, n, color)


def _grid_moves():
    """The 16 moves of the grid (dz, dx) with the cells each passes through on its way
    (which must be free too): 4 straight, 4 diagonal, 8 knight's moves."""
    moves = []
    for dz in (-2, -1, 0, 1, 2):
        for dx in (-2, -1, 0, 1, 2):
            if (dz, dx) == (0, 0) or max(abs(dz), abs(dx)) == 2 and min(abs(dz), abs(dx)) != 1:
                continue
            sz, sx = int(np.sign(dz)), int(np.sign(dx))
            if abs(dz) == 2:
                through = ((sz, 0), (sz, dx))
            elif abs(dx) == 2:
                through = ((0, sx), (dz, sx))
            elif dz and dx:
                through = ((0, dx), (dz, 0))
            else:
                through = ()
            moves.append((dz, dx, through))
    return tuple(moves)


_MOVES = _grid_moves()


class Navigation:
    """Flow fields to ``waypoints`` (K, 2) around ``obstacles`` inside ``bounds`` (xmin,
    zmin, xmax, zmax) on a ``cell``-metre grid whose cells within ``clearance`` of an
    obstacle or of the bounds' edge are blocked (see the module doc). ``dwell``: (K, 2)
    [min, max] seconds an agent stands at each waypoint before walking on (None: none)."""

    def __init__(self, obstacles: Obstacles, bounds, waypoints, cell: float = 0.5, clearance: float = 0.35,
                 dwell=None):
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra

        b = np.asarray(bounds, np.float64)
        if b.shape != (4,) or not (b[0] < b[2] and b[1] < b[3]):
            raise NavigationError(f"bounds {bounds!r}: expected (xmin, zmin, xmax, zmax) with min < max")
        if not (cell > 0 and clearance >= 0):
            raise NavigationError("cell must be > 0 and clearance >= 0")
        wp = np.asarray(waypoints, np.float64).reshape(-1, 2)
        if len(wp) < 2:
            raise NavigationError(f"need at least 2 waypoints, got {len(wp)}")
        self.obstacles, self.bounds, self.cell, self.clearance = obstacles, b, float(cell), float(clearance)
        nx = int(math.ceil((b[2] - b[0]) / cell)) + 1
        nz = int(math.ceil((b[3] - b[1]) / cell)) + 1
        self.shape = (nz, nx)
        gx = b[0] + cell * np.arange(nx)
        gz = b[1] + cell * np.arange(nz)
        centres = np.stack(np.meshgrid(gx, gz), -1).reshape(-1, 2)       # row-major (z, x)
        sd, _ = obstacles.signed_distance(centres)
        self.clearance_field = sd.reshape(nz, nx)          # signed distance at each cell centre
        # the ground's edge bounds the bodies as a wall does: a slot narrower than a body
        # between an obstacle and the edge is no way through
        edge = np.minimum(np.minimum(centres[:, 0] - b[0], b[2] - centres[:, 0]),
                          np.minimum(centres[:, 1] - b[1], b[3] - centres[:, 1]))
        free = ((sd > clearance) & (edge > clearance)).reshape(nz, nx)
        self.free = free
        wd, _ = obstacles.signed_distance(wp)
        bad = np.flatnonzero(wd <= clearance)
        if len(bad):
            raise NavigationError(f"waypoint {int(bad[0])} {wp[bad[0]].tolist()} lies within {clearance} m "
                                  f"of an obstacle")
        outside = (wp[:, 0] < b[0]) | (wp[:, 0] > b[2]) | (wp[:, 1] < b[1]) | (wp[:, 1] > b[3])
        if outside.any():
            raise NavigationError(f"waypoint {int(np.flatnonzero(outside)[0])} lies outside the bounds "
                                  f"{b.tolist()}")
        self.waypoints = wp
        d = np.zeros((len(wp), 2)) if dwell is None else np.asarray(dwell, np.float64).reshape(-1, 2)
        ok = d.shape == (len(wp), 2) and np.all(np.isfinite(d)) and np.all(d >= 0)
        if not ok or np.any(d[:, 0] > d[:, 1]):
            raise NavigationError(f"dwell: expected ({len(wp)}, 2) [min, max] seconds with 0 <= min <= max")
        #: (K, 2) seconds an agent arriving at each waypoint stands there (uniform in [min, max])
        self.dwell = d
        # The 16-connected grid graph over the free cells, edges weighted by length:
        # a move is walkable where its cell, the cell it reaches and the cells it passes
        # through are free (no corner cutting past a blocked cell). Entry (b, a) of the
        # graph is the step from cell a to cell b, so that a Dijkstra from a waypoint sums
        # the cost of walking *to* it (the same while steps cost their length).
        pad = np.pad(free, 2, constant_values=False)
        valid = []
        for dz, dx, through in _MOVES:
            ok = free & pad[2 + dz:2 + dz + nz, 2 + dx:2 + dx + nx]
            for tz, tx in through:
                ok = ok & pad[2 + tz:2 + tz + nz, 2 + tx:2 + tx + nx]
            valid.append(ok)
        self._valid = np.stack(valid)                    # (16, nz, nx)
        m, src = np.nonzero(self._valid.reshape(len(_MOVES), -1))
        offset = np.array([dz * nx + dx for dz, dx, _ in _MOVES])
        self._length = np.array([cell * math.hypot(dz, dx) for dz, dx, _ in _MOVES])
        order = coo_matrix((np.arange(len(m), dtype=np.float64), (src + offset[m], src)),
                           shape=(nz * nx, nz * nx)).tocsr()
        slot = order.data.astype(np.int64)               # edge (in valid's order) of each slot
        #: flat index into a (16, nz, nx) array of move costs of each slot of the graph
        self._graph_slots = np.flatnonzero(self._valid.ravel())[slot]
        graph = order.copy()
        graph.data = self._length[m][slot]
        self._graph = graph
        self._step_cost = None                           # (cost, graph) of the last measured crowd
        # Each waypoint starts from the nearest free cell centre, plus the straight
        # distance from the waypoint to it.
        start = self._nearest_free(wp)
        self._start = start
        centre = np.stack([b[0] + cell * (start % nx), b[1] + cell * (start // nx)], 1)
        self._start_offset = np.linalg.norm(wp - centre, axis=1)
        dist = dijkstra(graph, directed=True, indices=start)             # (K, cells); graph symmetric
        dist += self._start_offset[:, None]
        #: (K, nz, nx) walking distance (metres) from each cell centre to each waypoint
        self.distance = dist.reshape(len(wp), nz, nx)
        #: (K, nz, nx, 2) unit direction to walk in from each cell (x, z): down
        #: ``distance``, or down the crowd-aware cost after :meth:`replan`
        self.direction = self._descent(self.distance)
        #: (nz, nx) persons a square metre and (nz, nx, 2) their mean velocity (m/s) at
        #: the last :meth:`replan` (zero before)
        self.density = np.zeros((nz, nx))
        self.flow = np.zeros((nz, nx, 2))

    def _nearest_free(self, p: np.ndarray) -> np.ndarray:
        """(N,) flat index of the free cell whose centre is nearest each point."""
        from scipy.spatial import cKDTree

        nz, nx = self.shape
        cells = np.flatnonzero(self.free.ravel())
        if not len(cells):
            raise NavigationError("the obstacles block the whole walkable area")
        centres = np.stack([self.bounds[0] + self.cell * (cells % nx),
                            self.bounds[1] + self.cell * (cells // nx)], 1)
        _, j = cKDTree(centres).query(p)
        return cells[j]

    def _descent(self, dist: np.ndarray) -> np.ndarray:
        """(K, nz, nx, 2) unit directions from each cell to its neighbour (of 8) down
        which the walking distance falls fastest: the first step of the shortest path,
        so that following them never leads into an obstacle nor stalls on the ridge
        behind one, where the distance field's gradient vanishes (zero where blocked,
        unreachable, or at the waypoint itself)."""
        k, nz, nx = dist.shape
        pad = np.pad(dist, ((0, 0), (2, 2), (2, 2)), constant_values=np.inf)

        def shifted(dz, dx):
            return pad[:, 2 + dz:2 + dz + nz, 2 + dx:2 + dx + nx]

        best = np.zeros(dist.shape)
        out = np.zeros(dist.shape + (2,))
        for dz, dx, through in _MOVES:
            nb = shifted(dz, dx)
            for tz, tx in through:                   # no corner cutting past a blocked cell
                nb = np.where(np.isfinite(shifted(tz, tx)), nb, np.inf)
            length = math.hypot(dz, dx)
            with np.errstate(invalid="ignore"):
                slope = np.where(np.isfinite(nb) & np.isfinite(dist), (nb - dist) / length, 0.0)
            take = slope < best - 1e-12
            best = np.where(take, slope, best)
            out[take] = (dx / length, dz / length)
        return out

    def crowd_fields(self, positions, velocities, smoothing: float = 0.75) -> tuple[np.ndarray, np.ndarray]:
        """The crowd on the grid: (nz, nx) persons a square metre and (nz, nx, 2) their
        mean velocity (m/s), from agents at ``positions`` (N, 2) walking at
        ``velocities`` (N, 2), each spread bilinearly over its four nearest cell centres
        and then over a Gaussian of ``smoothing`` metres (a body covers about 0.2 m²:
        density is a neighbourhood's, not a cell's)."""
        from scipy.ndimage import gaussian_filter

        nz, nx = self.shape
        p = np.asarray(positions, np.float64).reshape(-1, 2)
        v = np.asarray(velocities, np.float64).reshape(-1, 2)
        fx = np.clip((p[:, 0] - self.bounds[0]) / self.cell, 0, nx - 1 - 1e-9)
        fz = np.clip((p[:, 1] - self.bounds[1]) / self.cell, 0, nz - 1 - 1e-9)
        i0, k0 = np.floor(fx).astype(np.int64), np.floor(fz).astype(np.int64)
        a, c = fx - i0, fz - k0
        idx = np.concatenate([k0 * nx + i0, k0 * nx + i0 + 1, (k0 + 1) * nx + i0, (k0 + 1) * nx + i0 + 1])
        w = np.concatenate([(1 - a) * (1 - c), a * (1 - c), (1 - a) * c, a * c])
        size = nz * nx
        count = np.bincount(idx, w, size).reshape(nz, nx)
        mx = np.bincount(idx, w * np.tile(v[:, 0], 4), size).reshape(nz, nx)
        mz = np.bincount(idx, w * np.tile(v[:, 1], 4), size).reshape(nz, nx)
        sigma = smoothing / self.cell
        count, mx, mz = (gaussian_filter(x, sigma, mode="constant") for x in (count, mx, mz))
        density = count / (self.cell * self.cell)
        flow = np.stack([mx, mz], -1) / np.maximum(count, 1e-6)[..., None]
        return density, flow

    def replan(self, positions, velocities, waypoints=None, free_speed: float = 1.3,
               density_range=(0.3, 1.5), slowest: float = 0.1, refresh: bool = True,
               delay=None) -> None:
        """Recompute the walking directions to ``waypoints`` (indices; None: all) for a
        crowd at ``positions`` (N, 2) walking at ``velocities`` (N, 2), as continuum
        crowds do (Treuille, Cooper and Popović 2006): each step of the grid costs the
        time it takes, its length over the speed one can walk it at. Below
        ``density_range[0]`` persons a square metre that is ``free_speed``; above
        ``density_range[1]`` it is the crowd's own speed along the step (its mean
        velocity there projected on the step: walking with a stream costs little,
        against it or into a standing jam a great deal), never under ``slowest`` times
        ``free_speed``; in between, a blend. One sparse Dijkstra a waypoint on the same
        16-connected grid, then its descent directions, in place of
        :attr:`direction` (:attr:`distance` stays the walking distance, which says
        when a waypoint is reached). ``refresh``: measure the crowd afresh (False:
        reuse the step costs of the last call where there was one); with no
        ``waypoints`` (an empty list) it only measures. ``delay``: (nz, nx) seconds a
        metre that walking through each cell takes on top (moving obstacles: the
        seconds one will be there in the coming ones, over its width, so that crossing
        a standing tram costs the wait for it and a way round its end is taken when
        that is sooner). The crowd calls
        this for a waypoint or two a frame (``SteeringSettings.replan_interval``;
        timings in benchmarks/bench_navigation.py)."""
        from scipy.sparse.csgraph import dijkstra

        ks = np.arange(len(self.waypoints)) if waypoints is None else np.asarray(waypoints, np.int64).ravel()
        lo, hi = (float(x) for x in density_range)
        if not (0 <= lo < hi and 0 < slowest <= 1 and free_speed > 0):
            raise NavigationError("replan: expected 0 <= density_range[0] < density_range[1], "
                                  "0 < slowest <= 1 and free_speed > 0")
        if not len(ks) and not refresh:
            return
        nz, nx = self.shape
        if not refresh and self._step_cost is not None:
            cost, graph = self._step_cost
        else:
            cost, graph = self._measure(positions, velocities, free_speed, lo, hi, slowest, delay)
        if not len(ks):
            return                                       # measured only: the waypoints come later
        field = dijkstra(graph, directed=True, indices=self._start[ks]) + self._start_offset[ks, None]
        self.direction[ks] = self._first_steps(field.reshape(len(ks), nz, nx), cost)

    def _measure(self, positions, velocities, free_speed, lo, hi, slowest, delay=None):
        """The crowd's fields and each move's cost (16, nz, nx) from them, with the
        graph of those costs (see :meth:`replan`)."""
        from scipy.sparse import csr_matrix

        self.density, self.flow = self.crowd_fields(positions, velocities)
        extra = None if delay is None else np.pad(np.asarray(delay, np.float64).reshape(self.shape), 2)
        nz, nx = self.shape
        rho = np.pad(self.density, 2)
        fx, fz = (np.pad(self.flow[..., i], 2) for i in (0, 1))
        cost = np.full((len(_MOVES), nz, nx), np.inf)
        for m, (dz, dx, _) in enumerate(_MOVES):
            here, there = np.s_[2:2 + nz, 2:2 + nx], np.s_[2 + dz:2 + dz + nz, 2 + dx:2 + dx + nx]
            crowd = np.clip(0.5 * (rho[here] + rho[there]) - lo, 0.0, hi - lo) / (hi - lo)
            along = 0.5 * ((fx[here] + fx[there]) * dx + (fz[here] + fz[there]) * dz) / (math.hypot(dz, dx)
                                                                                        * free_speed)
            speed = (1.0 - crowd) + crowd * np.clip(along, slowest, 1.0)
            step = self._length[m] / speed
            if extra is not None:
                step = step + self._length[m] * free_speed * 0.5 * (extra[here] + extra[there])
            cost[m] = np.where(self._valid[m], step, np.inf)
        g = self._graph
        graph = csr_matrix((cost.ravel()[self._graph_slots], g.indices, g.indptr), shape=g.shape)
        self._step_cost = cost, graph
        return cost, graph

    def _first_steps(self, field: np.ndarray, cost: np.ndarray) -> np.ndarray:
        """(K, nz, nx, 2) unit directions of the first step of the cheapest way from
        each cell, given the cost-to-go ``field`` (K, nz, nx) and each move's cost
        ``cost`` (16, nz, nx): the move whose cost plus the cost to go from where it
        leads is least (zero where none leads on: blocked, unreachable, the waypoint's
        own cell). Unlike the steepest descent of :meth:`_descent`, right where steps
        cost differently in different directions (against a stream, say)."""
        k, nz, nx = field.shape
        pad = np.pad(field, ((0, 0), (2, 2), (2, 2)), constant_values=np.inf)
        total = np.empty((len(_MOVES), k, nz, nx))
        for m, (dz, dx, _) in enumerate(_MOVES):
            np.add(cost[m], pad[:, 2 + dz:2 + dz + nz, 2 + dx:2 + dx + nx], out=total[m])
        best = total.argmin(0)
        on = np.take_along_axis(total, best[None], 0)[0] < field + 1e-6
        steps = np.array([(dx, dz) for dz, dx, _ in _MOVES], np.float64)
        steps /= np.hypot(steps[:, 0], steps[:, 1])[:, None]
        return np.where(on[..., None], steps[best], 0.0)

    def near_obstacles(self, points, within: float) -> np.ndarray:
        """(N,) bool: the ground points that may lie within ``within`` metres of an
        obstacle (every one that does, and some a little farther), from the signed
        distance at the nearest cell centre (a distance changes by at most the 0.71 cell
        to the centre; points outside the grid always count)."""
        p = np.asarray(points, np.float64).reshape(-1, 2)
        nz, nx = self.shape
        fx = (p[:, 0] - self.bounds[0]) / self.cell
        fz = (p[:, 1] - self.bounds[1]) / self.cell
        i, k = np.rint(fx).astype(np.int64), np.rint(fz).astype(np.int64)
        inside = (i >= 0) & (i < nx) & (k >= 0) & (k < nz)
        near = np.ones(len(p), bool)
        near[inside] = self.clearance_field[k[inside], i[inside]] - 0.71 * self.cell < within
        return near

    def sample(self, points, waypoint) -> tuple[np.ndarray, np.ndarray]:
        """For ground points (N, 2) heading to waypoints (N,) (indices): the walking
        distance (N,) metres left (inf where the waypoint cannot be reached) and the unit
        direction (N, 2) to walk in (zero where none is known), both interpolated
        bilinearly from the grid. Within 1.5 cells of the waypoint the direction is
        straight at it."""
        p = np.asarray(points, np.float64).reshape(-1, 2)
        k = np.asarray(waypoint, np.int64).reshape(-1)
        nz, nx = self.shape
        fx = np.clip((p[:, 0] - self.bounds[0]) / self.cell, 0, nx - 1 - 1e-9)
        fz = np.clip((p[:, 1] - self.bounds[1]) / self.cell, 0, nz - 1 - 1e-9)
        i0, k0 = np.floor(fx).astype(np.int64), np.floor(fz).astype(np.int64)
        i1, k1 = np.minimum(i0 + 1, nx - 1), np.minimum(k0 + 1, nz - 1)
        a, c = fx - i0, fz - k0
        corners = ((k0, i0, (1 - a) * (1 - c)), (k0, i1, a * (1 - c)), (k1, i0, (1 - a) * c), (k1, i1, a * c))
        d = np.zeros(len(p))
        wsum = np.zeros(len(p))
        v = np.zeros((len(p), 2))
        strongest = np.zeros(len(p))
        fallback = np.zeros((len(p), 2))
        for kk, ii, w in corners:
            dc = self.distance[k, kk, ii]
            ok = np.isfinite(dc)
            w = np.where(ok, w, 0.0)
            d += w * np.where(ok, dc, 0.0)
            wsum += w
            dirs = self.direction[k, kk, ii]
            v += w[:, None] * dirs
            better = w > strongest
            strongest = np.where(better, w, strongest)
            fallback = np.where(better[:, None], dirs, fallback)
        dist = np.where(wsum > 1e-9, d / np.maximum(wsum, 1e-9), np.inf)
        # Where neighbouring cells part ways (either side of an obstacle) their blend
        # cancels: take the direction of the reachable corner that weighs most.
        weak = np.hypot(v[:, 0], v[:, 1]) < 0.5 * np.maximum(wsum, 1e-9)
        v = np.where(weak[:, None], fallback, v)
        to = self.waypoints[k] - p
        straight = np.hypot(to[:, 0], to[:, 1])
        near = straight < 1.5 * self.cell
        v = np.where(near[:, None], to, v)
        dist = np.where(near, straight, dist)
        norm = np.hypot(v[:, 0], v[:, 1])
        return dist, v / np.maximum(norm, 1e-12)[:, None]


def straight_line(navigation: Navigation) -> Navigation:
    """A copy of ``navigation`` that seeks its waypoints in a straight line, through
    whatever stands between (its :meth:`~Navigation.sample` ignores the flow fields;
    obstacles still push bodies off them): the baseline the flow fields are measured
    against."""
    import copy

    out = copy.copy(navigation)

    def sample(points, waypoint):
        to = out.waypoints[np.asarray(waypoint, np.int64)] - np.asarray(points, np.float64).reshape(-1, 2)
        d = np.hypot(to[:, 0], to[:, 1])
        return d, to / np.maximum(d, 1e-9)[:, None]

    out.sample = sample
    out.replan = lambda *args, **kwargs: None        # nothing to replan: the line is straight
    return out


def spread_waypoints(obstacles: Obstacles, bounds, count: int = 16, clearance: float = 0.35,
                     seed: int = 0) -> np.ndarray:
    """(count, 2) waypoints spread over the free part of ``bounds`` (farthest-point
    sampling of free candidate points, 1 m inside the bounds)."""
    b = np.asarray(bounds, np.float64)
    rng = np.random.default_rng(seed)
    m = min(1.0, 0.25 * (b[2] - b[0]), 0.25 * (b[3] - b[1]))
    cand = np.stack([rng.uniform(b[0] + m, b[2] - m, 4096), rng.uniform(b[1] + m, b[3] - m, 4096)], 1)
    sd, _ = obstacles.signed_distance(cand)
    cand = cand[sd > clearance + 0.5]
    if len(cand) < count:
        raise NavigationError("the obstacles leave too little free ground for waypoints")
    chosen = [0]
    d = np.linalg.norm(cand - cand[0], axis=1)
    for _ in range(count - 1):
        j = int(np.argmax(d))
        chosen.append(j)
        d = np.minimum(d, np.linalg.norm(cand - cand[j], axis=1))
    return cand[chosen]


@dataclass(frozen=True, eq=False)
class SceneLayout:
    """What a scene file holds: obstacles, waypoints (None: spread automatically), their
    dwell times ((K, 2) [min, max] seconds, or None), the walkable bounds (None: sized
    from the crowd) and moving obstacles."""

    obstacles: Obstacles
    waypoints: np.ndarray | None = None
    bounds: tuple | None = None
    dwell: np.ndarray | None = None
    #: moving obstacles (:class:`runtime.movers.Movers`) or None
    movers: object | None = None


def _numbers(value, count: int, what: str) -> list[float]:
    def number(x):
        return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

    if not isinstance(value, (list, tuple)) or len(value) != count or not all(number(x) for x in value):
        raise NavigationError(f"{what}: expected {count} finite numbers, got {value!r}")
    return [float(x) for x in value]


def parse_scene(data: dict, source: str = "scene") -> SceneLayout:
    """A :class:`SceneLayout` from a scene file's JSON object (module doc)."""
    if not isinstance(data, dict):
        raise NavigationError(f"{source}: expected a JSON object")
    unknown = set(data) - {"bounds", "obstacles", "waypoints", "movers"}
    if unknown:
        raise NavigationError(f"{source}: unknown key(s) {sorted(unknown)} (bounds, obstacles, waypoints, "
                              f"movers)")
    bounds = None
    if data.get("bounds") is not None:
        bounds = tuple(_numbers(data["bounds"], 4, f"{source}: bounds"))
        if not (bounds[0] < bounds[2] and bounds[1] < bounds[3]):
            raise NavigationError(f"{source}: bounds {list(bounds)}: expected xmin < xmax and zmin < zmax")
    circles, boxes = [], []
    obstacles = data.get("obstacles") or []
    if not isinstance(obstacles, list):
        raise NavigationError(f"{source}: obstacles must be a list")
    for i, ob in enumerate(obstacles):
        what = f"{source}: obstacle {i}"
        if not isinstance(ob, dict) or ("circle" in ob) == ("box" in ob):
            raise NavigationError(f"{what}: expected an object with either \"circle\" or \"box\"")
        extra = set(ob) - {"circle", "box", "yaw", "height"}
        if extra:
            raise NavigationError(f"{what}: unknown key(s) {sorted(extra)}")
        height = _numbers([ob.get("height", 2.0)], 1, f"{what}: height")[0]
        if "circle" in ob:
            x, z, r = _numbers(ob["circle"], 3, f"{what}: circle [x, z, radius]")
            if "yaw" in ob:
                raise NavigationError(f"{what}: a circle has no yaw")
            circles.append((x, z, r, height))
        else:
            x, z, sx, sz = _numbers(ob["box"], 4, f"{what}: box [x, z, size_x, size_z]")
            yaw = _numbers([ob.get("yaw", 0.0)], 1, f"{what}: yaw")[0]
            boxes.append((x, z, sx / 2, sz / 2, math.radians(yaw), height))
    try:
        obs = Obstacles(circles, boxes)
    except NavigationError as exc:
        raise NavigationError(f"{source}: {exc}") from None
    waypoints, dwell = None, None
    if data.get("waypoints") is not None:
        wp = data["waypoints"]
        if not isinstance(wp, list):
            raise NavigationError(f"{source}: waypoints must be a list of [x, z] or "
                                  f"{{\"at\": [x, z], \"dwell\": seconds}}")
        points, stays = [], []
        for i, w in enumerate(wp):
            what = f"{source}: waypoint {i}"
            stay = [0.0, 0.0]
            if isinstance(w, dict):
                extra = set(w) - {"at", "dwell"}
                if extra or "at" not in w:
                    raise NavigationError(f"{what}: expected {{\"at\": [x, z], \"dwell\": "
                                          f"seconds or [min, max]}}")
                d = w.get("dwell", 0.0)
                stay = _numbers(d if isinstance(d, list) else [d, d], 2, f"{what}: dwell")
                if stay[0] < 0 or stay[0] > stay[1]:
                    raise NavigationError(f"{what}: dwell {d!r}: expected 0 <= min <= max seconds")
                w = w["at"]
            points.append(_numbers(w, 2, what))
            stays.append(stay)
        waypoints = np.array(points).reshape(-1, 2)
        if len(waypoints) < 2:
            raise NavigationError(f"{source}: need at least 2 waypoints, got {len(waypoints)}")
        dwell = np.array(stays) if np.any(np.array(stays) > 0) else None
    from .movers import parse_movers

    return SceneLayout(obs, waypoints, bounds, dwell, parse_movers(data.get("movers"), source))


def read_scene(path) -> SceneLayout:
    """Read a scene file (JSON, module doc); every problem is one :class:`NavigationError`
    naming the file and the entry."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise NavigationError(f"scene file {str(p)!r} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise NavigationError(f"scene file {str(p)!r} is not readable JSON: {exc}") from None
    return parse_scene(data, f"scene file {p.name}")
