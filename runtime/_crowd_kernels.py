"""Compiled (numba) twins of the crowd's per-frame numpy code: the locomotion step of
:class:`runtime.locomotion.Locomotion`; for :class:`runtime.crowd.Crowd`, the
neighbour search, the neighbour terms of the steering (predictive avoidance,
separation, passing on the right, the headway speed), the groups' places and the
overlap projection with its pair search; for :class:`runtime.movers.Movers`, the
time to collision over the pieces of the horizon and the cells each mover will
cover on the planning grid.

Each kernel is a line-by-line port of the numpy reference it replaces, one loop over
characters (or pairs), written by hand because no library does these steps: numpy
spends a few microseconds on each of the ~100 small array operations the references
make per frame, so 1,000 characters cost milliseconds there and a tenth of one here.
The loops over characters whose iterations are independent (the locomotion step, the
neighbour search and terms) run on numba's threads from 2,048 characters
(``motions.kinematics.PARALLEL_MIN_CHARACTERS``; below, threads cost more than they save,
and far more on cores that other work holds). Tests run both and compare
(``tests/test_crowd_kernels.py``). Imported on first use,
compiled once and cached on disk.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from motions.kinematics import quiet_numba_tbb

from ._kernels import clip, smoothstep

quiet_numba_tbb()

opts = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")

PI = math.pi
TWO_PI = 2.0 * math.pi


@njit(**opts)
def _wrap(a):
    return (a + PI) % TWO_PI - PI


@njit(**opts)
def _table(disp, m, kind, layer, phase, c):
    f = (phase % 1.0) * m
    i = min(int(f), m - 1)
    a = f - i
    flat = (kind * 2 + layer) * (m + 1) + i
    return disp[flat, c] * (1.0 - a) + disp[flat + 1, c] * a


@njit(**opts)
def _jump_table(jump, fps, length, kind, t, c):
    f = clip(t * fps[kind], 0.0, length[kind] - 1.0)
    i = min(int(f), max(length[kind] - 2, 0))
    a = clip(f - i, 0.0, 1.0)
    i1 = min(i + 1, jump.shape[1] - 1)
    return jump[kind, i, c] * (1.0 - a) + jump[kind, i1, c] * a


@njit(parallel=True, **opts)
def locomotion_step(dt, vd, facing, use_facing, prm, kind_of, walk_speed, run_speed, stride, turn_walk,
                    jump_duration, disp, m, stride3, jump, jump_fps, jump_len,
                    heading, yaw_rate, speed, phase, idle_time, jump_time, position, out_disp):
    """One :meth:`runtime.locomotion.Locomotion.update` step for every character, in
    place on the state arrays (heading, yaw_rate, speed, phase, idle_time, jump_time,
    position (N, 2)); writes the (N, 2) world displacement to ``out_disp``.
    prm: (acceleration, deceleration, max_speed, turn_rate_idle, turn_rate_run,
    turn_gain, yaw_acceleration, jump_fade_in, jump_fade_out)."""
    acc, dec, max_speed, rate_idle, rate_run, gain, yaw_acc, fade_in, fade_out = (
        prm[0], prm[1], prm[2], prm[3], prm[4], prm[5], prm[6], prm[7], prm[8])
    n = len(kind_of)
    for i in prange(n):
        vx = vd[i, 0]
        vz = vd[i, 1]
        want = math.hypot(vx, vz)
        moving = want > 1e-3
        turn_to = False
        if use_facing:
            turn_to = math.isfinite(facing[i]) and want < 0.5
            moving = moving and not turn_to
        err = _wrap(math.atan2(vx, vz) - heading[i]) if moving else 0.0
        if turn_to:
            err = _wrap(facing[i] - heading[i])
        jt = jump_time[i]
        jumping = jt >= 0
        ws = walk_speed[i]
        rs = run_speed[i]
        tw = turn_walk[i]
        # 1. heading (the turn limit at the current speed)
        v = speed[i]
        a = clip(v / ws, 0.0, 1.0)
        b = clip((v - ws) / (rs - ws), 0.0, 1.0)
        if v <= ws:
            limit = rate_idle + (tw - rate_idle) * a
        else:
            limit = tw + (rate_run - tw) * b
        rate = 0.0 if jumping else clip(err * gain, -limit, limit)
        yaw_rate[i] += clip(rate - yaw_rate[i], -yaw_acc * dt, yaw_acc * dt)
        h_old = heading[i]
        h_new = _wrap(h_old + yaw_rate[i] * dt)
        heading[i] = h_new
        # 2. speed (slow down to turn sharply)
        target = min(want, max_speed * rs) * max(0.1, 0.5 + 0.5 * math.cos(err)) if moving else 0.0
        v = max(0.0, v + clip(target - v, -dec * dt, acc * dt))
        speed[i] = v
        # layer weights at the new speed (runtime.animation.locomotion_weights)
        vv = max(v, 0.0)
        if vv < ws:
            w_walk = math.sqrt(clip(vv / ws, 0.0, 1.0))
            w_run = 0.0
        else:
            a = clip((vv - ws) / (rs - ws), 0.0, 1.0)
            w_walk = 1.0 - a
            w_run = a
        if jumping:
            wj = min(smoothstep(jt / fade_in), smoothstep((jump_duration[i] - jt) / fade_out))
        else:
            wj = 0.0
        # 3. phase at the cadence of the blended stride, 4. root motion
        st = w_walk * stride[i, 0] + w_run * stride[i, 1]
        cadence = v / max(st, 1e-9) if st > 1e-9 else 0.0
        p0 = phase[i]
        p1 = p0 + cadence * dt
        k = kind_of[i]
        wrapped = math.floor(p1)
        d0 = 0.0
        d2 = 0.0
        for layer in range(2):
            wl = w_walk if layer == 0 else w_run
            d0 += wl * (_table(disp, m, k, layer, p1, 0) - _table(disp, m, k, layer, p0, 0)
                        + wrapped * stride3[k, layer, 0])
            d2 += wl * (_table(disp, m, k, layer, p1, 2) - _table(disp, m, k, layer, p0, 2)
                        + wrapped * stride3[k, layer, 2])
        d0 *= 1.0 - wj
        d2 *= 1.0 - wj
        phase[i] = p1 % 1.0
        idle_time[i] += dt
        if jumping:
            t1 = jt + dt
            t0 = max(jt, 0.0)
            d0 += wj * (_jump_table(jump, jump_fps, jump_len, k, t1, 0)
                        - _jump_table(jump, jump_fps, jump_len, k, t0, 0))
            d2 += wj * (_jump_table(jump, jump_fps, jump_len, k, t1, 2)
                        - _jump_table(jump, jump_fps, jump_len, k, t0, 2))
            jump_time[i] = -1.0 if t1 >= jump_duration[i] else t1
        # the displacement is in the heading frame (x left, z forward): rotate to world
        h = h_old + 0.5 * _wrap(h_new - h_old)
        c = math.cos(h)
        s = math.sin(h)
        ox = c * d0 + s * d2
        oz = -s * d0 + c * d2
        position[i, 0] += ox
        position[i, 1] += oz
        out_disp[i, 0] = ox
        out_disp[i, 1] = oz


@njit(parallel=True, **opts)
def steer_neighbours(px, pz, vx, vz, radius, j, valid, ex, ez, prm, out):
    """The neighbour terms of :meth:`runtime.crowd.Crowd.desired_velocity` for every
    agent, to ``out`` (N, 5): the summed predictive avoidance and separation (m/s, x
    and z), passing on the right (m/s, x and z), and the room along its way
    ``(ex, ez)`` to the first body walking the same way (metres, inf for none).
    j, valid: (N, K) neighbour indices and mask. prm: (time_horizon, avoid_strength,
    personal_space, separation_strength, pass_right, headway on (1/0))."""
    horizon, avoid, personal, separation, pass_right, headway = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5]
    n, k = j.shape
    for i in prange(n):
        ax = 0.0
        az = 0.0
        strength = 0.0
        room = np.inf
        for m in range(k):
            if not valid[i, m]:
                continue
            q = j[i, m]
            xx = px[q] - px[i]
            xz = pz[q] - pz[i]
            dx = vx[i] - vx[q]
            dz = vz[i] - vz[q]
            r = radius[i] + radius[q]
            a = dx * dx + dz * dz
            bb = xx * dx + xz * dz
            d2 = xx * xx + xz * xz
            c = d2 - r * r
            disc = bb * bb - a * c
            tau = (bb - math.sqrt(disc)) / a if (a > 1e-9 and disc > 0) else np.inf
            hit = tau > 0 and tau < horizon and c > 0
            th = tau if hit else 0.0
            sx = -(xx - dx * th)
            sz = -(xz - dz * th)
            sl = math.sqrt(sx * sx + sz * sz)
            if hit:
                mag = (horizon - tau) / (horizon * max(tau, 0.2))
            else:
                mag = 0.0
            mag = avoid * mag / max(sl, 1e-9)
            d = math.sqrt(d2)
            push = separation * max(r + personal - d, 0.0) / max(d, 1e-9)
            ax += sx * mag - xx * push
            az += sz * mag - xz * push
            strength += sl * mag
            if headway:
                along = xx * ex[i] + xz * ez[i]
                lateral2 = d2 - along * along
                toward = vx[q] * ex[i] + vz[q] * ez[i]
                if along > 0 and lateral2 < r * r and toward > 0.2:
                    gap = max(along - math.sqrt(max(r * r - lateral2, 0.0)), 0.0)
                    room = min(room, gap)
        out[i, 0] = ax
        out[i, 1] = az
        out[i, 2] = 0.0
        out[i, 3] = 0.0
        if pass_right:
            strength = pass_right * strength
            sp = max(math.hypot(vx[i], vz[i]), 1e-9)
            out[i, 2] = strength * -vz[i] / sp
            out[i, 3] = strength * vx[i] / sp
        out[i, 4] = room


@njit(**opts)
def uniform_grid(px, pz, cell):
    """Points (px, pz) binned in square cells of ``cell`` metres from their minimum:
    each point's cell (gx, gz), the grid's size (nx, nz), and the points of cell
    c = gz * nx + gx as ``items[start[c]:start[c + 1]]``."""
    n = len(px)
    minx = px.min()
    minz = pz.min()
    gx = np.empty(n, np.int64)
    gz = np.empty(n, np.int64)
    nx = 1
    nz = 1
    for i in range(n):
        gx[i] = int((px[i] - minx) / cell)
        gz[i] = int((pz[i] - minz) / cell)
        nx = max(nx, gx[i] + 1)
        nz = max(nz, gz[i] + 1)
    start = np.zeros(nx * nz + 1, np.int64)
    for i in range(n):
        start[gz[i] * nx + gx[i] + 1] += 1
    for c in range(nx * nz):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    items = np.empty(n, np.int64)
    for i in range(n):
        c = gz[i] * nx + gx[i]
        items[fill[c]] = i
        fill[c] += 1
    return gx, gz, nx, nz, start, items


@njit(**opts)
def cells_around(gx, gz, nx, nz, out):
    """The cells of a :func:`uniform_grid` within one step of cell (gx, gz), written to
    ``out`` (9,); returns how many there are (fewer at the grid's edges)."""
    m = 0
    for z in range(max(gz - 1, 0), min(gz + 2, nz)):
        for x in range(max(gx - 1, 0), min(gx + 2, nx)):
            out[m] = z * nx + x
            m += 1
    return m


@njit(parallel=True, **opts)
def grid_knn(px, pz, cell, radius, out_idx, out_d2):
    """The k nearest other points within ``radius`` of every point (k = out_idx.shape[1]),
    by a uniform grid of ``cell`` >= radius metres: indices (n where fewer) and squared
    distances, nearest first (the compiled twin of cKDTree.query with
    distance_upper_bound)."""
    n = len(px)
    k = out_idx.shape[1]
    r2 = radius * radius
    gx, gz, nx, nz, start, items = uniform_grid(px, pz, cell)
    for i in prange(n):
        cells = np.empty(9, np.int64)
        for m in range(k):
            out_idx[i, m] = n
            out_d2[i, m] = np.inf
        for t in range(cells_around(gx[i], gz[i], nx, nz, cells)):
            c = cells[t]
            for s in range(start[c], start[c + 1]):
                j = items[s]
                if j == i:
                    continue
                ddx = px[j] - px[i]
                ddz = pz[j] - pz[i]
                d2 = ddx * ddx + ddz * ddz
                if d2 >= r2 or d2 >= out_d2[i, k - 1]:
                    continue
                m = k - 1
                while m > 0 and out_d2[i, m - 1] > d2:
                    out_d2[i, m] = out_d2[i, m - 1]
                    out_idx[i, m] = out_idx[i, m - 1]
                    m -= 1
                out_d2[i, m] = d2
                out_idx[i, m] = j


@njit(**opts)
def near_pairs(px, pz, cut):
    """(P, 2) int64 pairs i < j of points closer than ``cut`` (a uniform grid of
    ``cut`` metres; the compiled twin of cKDTree.query_pairs), ordered by i, then j."""
    n = len(px)
    gx, gz, nx, nz, start, items = uniform_grid(px, pz, cut)
    cells = np.empty(9, np.int64)
    cut2 = cut * cut
    cap = 8 * n + 16
    out = np.empty((cap, 2), np.int64)
    count = 0
    for i in range(n):
        first = count
        for t in range(cells_around(gx[i], gz[i], nx, nz, cells)):
            c = cells[t]
            for s in range(start[c], start[c + 1]):
                q = items[s]
                if q <= i:
                    continue
                ddx = px[q] - px[i]
                ddz = pz[q] - pz[i]
                if ddx * ddx + ddz * ddz >= cut2:
                    continue
                if count == cap:
                    cap *= 2
                    grown = np.empty((cap, 2), np.int64)
                    grown[:count] = out[:count]
                    out = grown
                out[count, 0] = i
                out[count, 1] = q
                count += 1
        # sort this row's partners (a few) so the order is independent of the grid
        for a in range(first + 1, count):
            v = out[a, 1]
            b = a - 1
            while b >= first and out[b, 1] > v:
                out[b + 1, 1] = out[b, 1]
                b -= 1
            out[b + 1, 1] = v
    return out[:count].copy()


@njit(**opts)
def overlap_pass(position, i0, j0, rsum, cx, cz, cnt):
    """One Jacobi pass of :meth:`runtime.crowd.Crowd.resolve_overlaps` over the pairs
    (i0, j0) with contact distances ``rsum``: moves ``position`` (N, 2) in place, the
    corrections over-relaxed by 1.4 / sqrt(contacts). Returns the number of overlapping
    pairs, or -1 (nothing moved) when a pair coincides and needs a random direction."""
    n = position.shape[0]
    for a in range(n):
        cx[a] = 0.0
        cz[a] = 0.0
        cnt[a] = 0.0
    over = 0
    for p in range(len(i0)):
        i = i0[p]
        q = j0[p]
        x = position[q, 0] - position[i, 0]
        z = position[q, 1] - position[i, 1]
        d = math.hypot(x, z)
        pen = rsum[p] - d
        if pen <= 0:
            continue
        if d < 1e-9:
            return -1
        over += 1
        ux = x / d * (0.5 * pen)
        uz = z / d * (0.5 * pen)
        cx[i] -= ux
        cz[i] -= uz
        cx[q] += ux
        cz[q] += uz
        cnt[i] += 1.0
        cnt[q] += 1.0
    if over:
        for a in range(n):
            f = 1.4 / math.sqrt(max(cnt[a], 1.0))
            position[a, 0] += cx[a] * f
            position[a, 1] += cz[a] * f
    return over


@njit(**opts)
def group_slots(idx, g, group_count, px, pz, wx, wz, dwell, desired, spacing, strength, out):
    """The pull (m/s) of every group member to its place, to ``out`` (N, 2) at the
    members ``idx`` (M,) of groups ``g`` (M,): :meth:`runtime.crowd.Crowd._keep_together`.
    A walking group's places are a line abreast across its mean way (``wx``, ``wz``),
    ``spacing`` apart and centred on the members' centroid, in the order they stand
    from left to right; a group whose members all stand (``dwell`` > 0) makes a
    circle, each member at its own bearing from the centre."""
    m_count = len(idx)
    size = np.zeros(group_count)
    sx = np.zeros(group_count)
    sz = np.zeros(group_count)
    hx = np.zeros(group_count)
    hz = np.zeros(group_count)
    standing = np.ones(group_count, np.bool_)
    for m in range(m_count):
        i = idx[m]
        k = g[m]
        size[k] += 1.0
        sx[k] += px[i]
        sz[k] += pz[i]
        hx[k] += wx[i]
        hz[k] += wz[i]
        standing[k] = standing[k] and dwell[i] > 0
    # members of each group, in the order given (a stable counting sort)
    start = np.zeros(group_count + 1, np.int64)
    for m in range(m_count):
        start[g[m] + 1] += 1
    for k in range(group_count):
        start[k + 1] += start[k]
    fill = start[:-1].copy()
    order = np.empty(m_count, np.int64)
    for m in range(m_count):
        order[fill[g[m]]] = m
        fill[g[m]] += 1
    key = np.empty(m_count)
    bearing = np.empty(m_count)
    for k in range(group_count):
        a, b = start[k], start[k + 1]
        if a == b:
            continue
        cx = sx[k] / size[k]
        cz = sz[k] / size[k]
        norm = math.hypot(hx[k], hz[k])
        if norm < 1e-6:                                  # standing, or ways that cancel
            ex, ez = 0.0, 1.0
        else:
            ex, ez = hx[k] / max(norm, 1e-12), hz[k] / max(norm, 1e-12)
        rx, rz = -ez, ex                                 # the group's right
        for s in range(a, b):
            m = order[s]
            i = idx[m]
            bearing[m] = math.atan2(px[i] - cx, pz[i] - cz)
            key[m] = bearing[m] if standing[k] else (px[i] - cx) * rx + (pz[i] - cz) * rz
        # members by key, ties in the order given (insertion sort: groups are small)
        for s in range(a + 1, b):
            m = order[s]
            t = s - 1
            while t >= a and key[order[t]] > key[m]:
                order[t + 1] = order[t]
                t -= 1
            order[t + 1] = m
        n_k = size[k]
        ring = max(0.5 * spacing / math.sin(math.pi / max(n_k, 2.0)), 0.4)
        first = bearing[order[a]]
        for s in range(a, b):
            m = order[s]
            i = idx[m]
            rank = s - a
            if standing[k]:
                angle = first + 2 * math.pi * rank / n_k
                slot_x = cx + ring * math.sin(angle)
                slot_z = cz + ring * math.cos(angle)
                top = 0.3
            else:
                offset = (rank - 0.5 * (n_k - 1.0)) * spacing
                slot_x = cx + rx * offset
                slot_z = cz + rz * offset
                top = 0.8 * desired[i]
            ux = (slot_x - px[i]) * strength
            uz = (slot_z - pz[i]) * strength
            f = min(1.0, top / max(math.hypot(ux, uz), 1e-9))
            out[i, 0] = ux * f
            out[i, 1] = uz * f


@njit(**opts)
def obstacle_distance(px, pz, circles, boxes, out_d, out_n):
    """Signed distance of ground points (px, pz) to the nearest of the circles (C, 4)
    and turned boxes (B, 6) of :class:`runtime.navigation.Obstacles` (negative inside),
    and the unit outward normal there: the compiled twin of ``Obstacles._nearest``
    (ties go to the first obstacle, circles before boxes)."""
    for i in range(len(px)):
        best = np.inf
        bnx = 1.0
        bnz = 0.0
        for c in range(circles.shape[0]):
            x = px[i] - circles[c, 0]
            z = pz[i] - circles[c, 1]
            r = math.hypot(x, z)
            d = r - circles[c, 2]
            if d < best:
                best = d
                if r > 1e-12:
                    safe = max(r, 1e-12)
                    bnx, bnz = x / safe, z / safe
                else:
                    bnx, bnz = 1.0, 0.0
        for b in range(boxes.shape[0]):
            yaw = boxes[b, 4]
            cy = math.cos(-yaw)
            sy = math.sin(-yaw)
            wx = px[i] - boxes[b, 0]
            wz = pz[i] - boxes[b, 1]
            lx = cy * wx + sy * wz
            lz = -sy * wx + cy * wz
            qx = abs(lx) - boxes[b, 2]
            qz = abs(lz) - boxes[b, 3]
            ox = max(qx, 0.0)
            oz = max(qz, 0.0)
            out = math.hypot(ox, oz)
            d = out + min(max(qx, qz), 0.0)
            if d < best:
                best = d
                safe = max(out, 1e-12)
                if out > 1e-12:
                    nx, nz = ox / safe, oz / safe
                else:
                    face_x = qx >= qz
                    nx, nz = (1.0, 0.0) if face_x else (0.0, 1.0)
                nx *= 1.0 if lx >= 0 else -1.0
                nz *= 1.0 if lz >= 0 else -1.0
                c2 = math.cos(yaw)
                s2 = math.sin(yaw)
                bnx, bnz = c2 * nx + s2 * nz, -s2 * nx + c2 * nz
        out_d[i] = best
        out_n[i, 0] = bnx
        out_n[i, 1] = bnz


@njit(**opts)
def mover_collisions(px, pz, vx, vz, radius, t0, span, horizon, cut, mpx, mpz, mhead, mvx, mvz,
                     circle, size_x, size_z, out_tau, out_sep, out_x, out_w):
    """:meth:`runtime.movers.Movers._collisions` for N agents and M movers over K
    pieces of the horizon starting at ``t0`` (K,), the movers' positions, headings and
    velocities at each piece's start (K, M): the first piece in which each pair
    touches ends the search (the pieces come in time order and each answers for its
    own ``span`` only, when ``cut``). Writes tau (N, M), the separation at impact, the
    offset now and the relative velocity of the piece hit (N, M, 2)."""
    n, m, kk = px.shape[0], mpx.shape[1], t0.shape[0]
    for a in range(n):
        r = radius[a]
        for b in range(m):
            tau = np.inf
            sx = sz = 0.0
            w0x = vx[a] - mvx[0, b]
            w0z = vz[a] - mvz[0, b]
            hx, hz = w0x, w0z
            for k in range(kk):
                xx = px[a] + vx[a] * t0[k] - mpx[k, b]
                xz = pz[a] + vz[a] * t0[k] - mpz[k, b]
                wx = vx[a] - mvx[k, b]
                wz = vz[a] - mvz[k, b]
                local = np.inf
                if circle[b]:
                    rr = r + size_x[b]
                    aa = wx * wx + wz * wz
                    bb = xx * wx + xz * wz
                    cc = xx * xx + xz * xz - rr * rr
                    disc = bb * bb - aa * cc
                    if aa > 1e-9 and disc > 0 and cc > 0:
                        local = (-bb - math.sqrt(disc)) / aa
                    if cc <= 1e-6 * rr and (bb < 0 or k > 0):
                        local = 0.0
                    if local < 0:
                        local = np.inf
                else:
                    c, s = math.cos(-mhead[k, b]), math.sin(-mhead[k, b])
                    lx, lz = c * xx + s * xz, -s * xx + c * xz
                    ux, uz = c * wx + s * wz, -s * wx + c * wz
                    ex = 0.5 * size_x[b] + r
                    ez = 0.5 * size_z[b] + r
                    inside = abs(lx) < ex + 1e-6 and abs(lz) < ez + 1e-6
                    t_near, t_far = -np.inf, np.inf
                    for axis in range(2):
                        q, u, e = (lx, ux, ex) if axis == 0 else (lz, uz, ez)
                        if abs(u) > 1e-9:
                            lo0, hi0 = (-e - q) / u, (e - q) / u
                            lo, hi = min(lo0, hi0), max(lo0, hi0)
                        elif abs(q) < e:
                            lo, hi = -np.inf, np.inf
                        else:
                            lo, hi = np.inf, -np.inf
                        t_near, t_far = max(t_near, lo), min(t_far, hi)
                    if t_near <= t_far and t_near > 0 and not inside:
                        local = t_near
                    elif inside and (lx * ux + lz * uz < 0 or k > 0):
                        local = 0.0
                if cut and local > span:
                    local = np.inf
                if local < np.inf:
                    when = t0[k] + local
                    if when < horizon:
                        tau = when
                        sx, sz = xx + wx * local, xz + wz * local
                        hx, hz = wx, wz
                    break
            out_tau[a, b] = tau
            if tau == np.inf:
                sx = px[a] - mpx[0, b]
                sz = pz[a] - mpz[0, b]
            out_sep[a, b, 0], out_sep[a, b, 1] = sx, sz
            out_x[a, b, 0], out_x[a, b, 1] = px[a] - mpx[0, b], pz[a] - mpz[0, b]
            out_w[a, b, 0], out_w[a, b, 1] = (hx, hz) if tau < np.inf else (w0x, w0z)


@njit(**opts)
def mover_busy_grid(px, pz, head, circle, size_x, size_z, margin, x0, z0, cell, nz, nx, out_count, out_first):
    """:meth:`runtime.movers.Movers.busy` for the centres of a grid (``x0 + i cell``,
    ``z0 + j cell``; (nz, nx) row-major): for K sampled times, the movers' positions
    and headings (K, M); each mover visits only the cells round it. Writes the
    samples (nz * nx,) in which any mover covers each cell and the lowest mover index
    that ever does (M: none)."""
    kk, m = px.shape
    stamp = np.full(nz * nx, -1, np.int64)
    for k in range(kk):
        for b in range(m):
            if circle[b]:
                ex = size_x[b] + margin
                ez = ex
            else:
                ex = 0.5 * size_x[b] + margin
                ez = 0.5 * size_z[b] + margin
            reach = math.sqrt(ex * ex + ez * ez)
            i0 = max(0, int(math.ceil((px[k, b] - reach - x0) / cell)))
            i1 = min(nx - 1, int(math.floor((px[k, b] + reach - x0) / cell)))
            j0 = max(0, int(math.ceil((pz[k, b] - reach - z0) / cell)))
            j1 = min(nz - 1, int(math.floor((pz[k, b] + reach - z0) / cell)))
            c, s = math.cos(-head[k, b]), math.sin(-head[k, b])
            for j in range(j0, j1 + 1):
                for i in range(i0, i1 + 1):
                    x = x0 + cell * i - px[k, b]
                    z = z0 + cell * j - pz[k, b]
                    lx, lz = c * x + s * z, -s * x + c * z
                    if circle[b]:
                        inside = lx * lx + lz * lz < ex * ex
                    else:
                        inside = abs(lx) < ex and abs(lz) < ez
                    if inside:
                        q = j * nx + i
                        if stamp[q] != k:
                            stamp[q] = k
                            out_count[q] += 1
                        if b < out_first[q]:
                            out_first[q] = b
