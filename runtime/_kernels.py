"""Compiled (numba) twins of the per-frame controllers: path forward kinematics, the
leg IK of :mod:`runtime.footplant`, the gaze solve of :mod:`runtime.gaze` and the
skinning palette.

Each kernel is a line-by-line port of the numpy reference it sits beside (the leg IK is
:func:`motions.ik.solve_two_bone` with :func:`motions.ik.knee_pole`), one loop over
characters; tests check both give the same poses. numpy costs ~40 small array
operations per joint there, each a few microseconds of overhead; compiled, 200
characters take a fraction of a millisecond. Imported on first use (numba takes a
moment to import), compiled once and cached on disk.
"""

from __future__ import annotations

import math

import numba  # noqa: F401  (runtime._fast reads numba.get_num_threads from here)
import numpy as np
from numba import njit, prange

from motions.kinematics import quiet_numba_tbb

quiet_numba_tbb()

opts = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")

@njit(**opts)
def qmul(a, b):
    return (a[3] * b[0] + a[0] * b[3] + a[1] * b[2] - a[2] * b[1],
            a[3] * b[1] - a[0] * b[2] + a[1] * b[3] + a[2] * b[0],
            a[3] * b[2] + a[0] * b[1] - a[1] * b[0] + a[2] * b[3],
            a[3] * b[3] - a[0] * b[0] - a[1] * b[1] - a[2] * b[2])

@njit(**opts)
def qconj(a):
    return (-a[0], -a[1], -a[2], a[3])

@njit(**opts)
def qnorm(a):
    s = 1.0 / math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2] + a[3] * a[3])
    return (a[0] * s, a[1] * s, a[2] * s, a[3] * s)

@njit(**opts)
def qrot(q, v):
    tx = 2.0 * (q[1] * v[2] - q[2] * v[1])
    ty = 2.0 * (q[2] * v[0] - q[0] * v[2])
    tz = 2.0 * (q[0] * v[1] - q[1] * v[0])
    return (v[0] + q[3] * tx + (q[1] * tz - q[2] * ty),
            v[1] + q[3] * ty + (q[2] * tx - q[0] * tz),
            v[2] + q[3] * tz + (q[0] * ty - q[1] * tx))

@njit(**opts)
def vsub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])

@njit(**opts)
def vadd(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])

@njit(**opts)
def vscale(a, s):
    return (a[0] * s, a[1] * s, a[2] * s)

@njit(**opts)
def vdot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

@njit(**opts)
def vcross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])

@njit(**opts)
def vlen(a):
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])

@njit(**opts)
def vunit(v, fb):
    n = vlen(v)
    if n > 1e-9:
        return (v[0] / n, v[1] / n, v[2] / n)
    return fb

@njit(**opts)
def any_perp(v):
    if abs(v[0]) > 0.9:
        c = vcross(v, (0.0, 1.0, 0.0))
    else:
        c = vcross(v, (1.0, 0.0, 0.0))
    return vunit(c, (0.0, 0.0, 1.0))

@njit(**opts)
def rot_between(u, v, fb):
    if vlen(u) < 1e-9 or vlen(v) < 1e-9:
        return (0.0, 0.0, 0.0, 1.0)
    uu = vunit(u, (1.0, 0.0, 0.0))
    vv = vunit(v, uu)
    c = vdot(uu, vv)
    ax = vcross(uu, vv)
    if c < -1.0 + 1e-9:
        f = vsub(fb, vscale(uu, vdot(fb, uu)))
        f = vunit(f, any_perp(uu))
        return qnorm((f[0], f[1], f[2], 0.0))
    return qnorm((ax[0], ax[1], ax[2], 1.0 + c))

@njit(**opts)
def slerp(a, b, t):
    d = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
    if d < 0:
        b = (-b[0], -b[1], -b[2], -b[3])
        d = -d
    theta = math.acos(min(max(d, -1.0), 1.0))
    s = math.sin(theta)
    if s < 1e-6:
        wa, wb = 1.0 - t, t
    else:
        wa, wb = math.sin((1.0 - t) * theta) / s, math.sin(t * theta) / s
    return qnorm((wa * a[0] + wb * b[0], wa * a[1] + wb * b[1], wa * a[2] + wb * b[2],
                  wa * a[3] + wb * b[3]))

@njit(**opts)
def fk_path(parents, offsets, path, rot, root, n, g, p):
    """Globals of the joints in ``path`` (sorted, ancestors first) of character n
    into g (J, 4), p (J, 3)."""
    for k in range(len(path)):
        j = path[k]
        pa = parents[j]
        q = (rot[n, j, 0], rot[n, j, 1], rot[n, j, 2], rot[n, j, 3])
        if pa < 0:
            if j == 0:
                pos = (root[n, 0], root[n, 1], root[n, 2])
            else:
                pos = (offsets[j, 0], offsets[j, 1], offsets[j, 2])
            gq = q
        else:
            gp = (g[pa, 0], g[pa, 1], g[pa, 2], g[pa, 3])
            o = qrot(gp, (offsets[j, 0], offsets[j, 1], offsets[j, 2]))
            pos = (p[pa, 0] + o[0], p[pa, 1] + o[1], p[pa, 2] + o[2])
            gq = qmul(gp, q)
        for c in range(4):
            g[j, c] = gq[c]
        for c in range(3):
            p[j, c] = pos[c]

@njit(parallel=False, **opts)
def path_positions(parents, offsets, path, joints, rot, root, out_p, out_g):
    """World (model) positions (n, K, 3) and rotations (n, K, 4) of ``joints``."""
    nj = rot.shape[1]
    for n in range(rot.shape[0]):
        g = np.empty((nj, 4))
        p = np.empty((nj, 3))
        fk_path(parents, offsets, path, rot, root, n, g, p)
        for k in range(len(joints)):
            j = joints[k]
            for c in range(3):
                out_p[n, k, c] = p[j, c]
            for c in range(4):
                out_g[n, k, c] = g[j, c]

@njit(**opts)
def leg_ik(parents, offsets, path, legs, rest_hip, fwd_axis, rot, root, target, drop, weight,
           min_knee, max_knee):
    """Two-bone IK of both legs of every character (see runtime.footplant)."""
    nj = rot.shape[1]
    for n in range(rot.shape[0]):
        g = np.empty((nj, 4))
        p = np.empty((nj, 3))
        fk_path(parents, offsets, path, rot, root, n, g, p)
        dy = drop[n]
        for leg in range(2):
            ju, jm, je = legs[leg, 0], legs[leg, 1], legs[leg, 2]
            a = (p[ju, 0], p[ju, 1] - dy, p[ju, 2])
            b = (p[jm, 0], p[jm, 1] - dy, p[jm, 2])
            c = (p[je, 0], p[je, 1] - dy, p[je, 2])
            tg = (target[n, leg, 0], target[n, leg, 1], target[n, leg, 2])
            gu = (g[ju, 0], g[ju, 1], g[ju, 2], g[ju, 3])
            # knee pole (motions.ik.knee_pole)
            rh = (rest_hip[leg, 0], rest_hip[leg, 1], rest_hip[leg, 2], rest_hip[leg, 3])
            delta = qmul(gu, qconj(rh))
            fwd = qrot(delta, (fwd_axis[0], fwd_axis[1], fwd_axis[2]))
            axis = vunit(vsub(c, a), (0.0, -1.0, 0.0))
            ba = vsub(b, a)
            off = vsub(ba, vscale(axis, vdot(ba, axis)))
            legl = vlen(ba) + vlen(vsub(c, b))
            fperp = vsub(fwd, vscale(axis, vdot(fwd, axis)))
            fhat = vunit(fperp, vunit(off, any_perp(axis)))
            trust = min(max(2.0 * vdot(vunit(off, fhat), fhat), 0.0), 1.0)
            pole = vadd(vscale(fhat, 0.05 * legl), vscale(off, trust))
            # analytic two-bone IK (motions.ik.solve_two_bone, stretch 1)
            up = vsub(b, a)
            s = vsub(c, b)
            l1 = vlen(up)
            l2 = vlen(s)
            dmax = math.sqrt(max(l1 * l1 + l2 * l2 - 2 * l1 * l2 * math.cos(max_knee), 0.0))
            dmin = math.sqrt(max(l1 * l1 + l2 * l2 - 2 * l1 * l2 * math.cos(min_knee), 0.0))
            d = vsub(tg, a)
            dist = vlen(d)
            dd = min(max(dist, dmin), dmax)
            cos_k = min(max((l1 * l1 + l2 * l2 - dd * dd) / max(2 * l1 * l2, 1e-9), -1.0), 1.0)
            knee_angle = math.acos(cos_k)
            e = vunit(vsub(a, b), vunit(vscale(s, -1.0), (0.0, 1.0, 0.0)))
            pp = vsub(pole, vscale(e, vdot(pole, e)))
            p_hat = vunit(pp, any_perp(e))
            sp = vsub(s, vscale(e, vdot(s, e)))
            bent_right = (vdot(sp, p_hat) < -1e-6 * max(l2, 1e-9)) and (vlen(sp) > 1e-6 * l2)
            if bent_right:
                f = vunit(sp, vscale(p_hat, -1.0))
            else:
                f = vscale(p_hat, -1.0)
            s_new = vadd(vscale(e, l2 * cos_k), vscale(f, l2 * math.sin(knee_angle)))
            hinge = vunit(vcross(e, f), any_perp(e))
            r_knee = rot_between(s, s_new, hinge)
            c1 = vadd(b, s_new)
            d_hat = vunit(d, vunit(vsub(c, a), vunit(vsub(c1, a), (0.0, -1.0, 0.0))))
            r_swing = rot_between(vsub(c1, a), d_hat, hinge)
            k = qrot(r_swing, up)
            kp = vsub(k, vscale(d_hat, vdot(k, d_hat)))
            qp = vsub(pole, vscale(d_hat, vdot(pole, d_hat)))
            phi = 0.0
            if vlen(kp) > 1e-9 * max(l1, 1e-9) and vlen(qp) > 1e-9:
                phi = math.atan2(vdot(d_hat, vcross(kp, qp)), vdot(kp, qp))
            sh = math.sin(phi / 2)
            r_twist = (d_hat[0] * sh, d_hat[1] * sh, d_hat[2] * sh, math.cos(phi / 2))
            upper = qmul(r_twist, r_swing)
            lower = qmul(upper, r_knee)
            # local rotations from the world corrections
            pu = parents[ju]
            gpu = (g[pu, 0], g[pu, 1], g[pu, 2], g[pu, 3]) if pu >= 0 else (0.0, 0.0, 0.0, 1.0)
            new_u = qnorm(qmul(qconj(gpu), qmul(upper, gu)))
            pm = parents[jm]
            gpm = qmul(upper, (g[pm, 0], g[pm, 1], g[pm, 2], g[pm, 3]))
            gm = (g[jm, 0], g[jm, 1], g[jm, 2], g[jm, 3])
            new_m = qnorm(qmul(qconj(gpm), qmul(lower, gm)))
            pe = parents[je]
            gpe = qmul(lower, (g[pe, 0], g[pe, 1], g[pe, 2], g[pe, 3]))
            ge = (g[je, 0], g[je, 1], g[je, 2], g[je, 3])
            new_e = qnorm(qmul(qconj(gpe), ge))
            w = weight[n]
            for jj, q in ((ju, new_u), (jm, new_m), (je, new_e)):
                if w < 1.0:
                    q = slerp((rot[n, jj, 0], rot[n, jj, 1], rot[n, jj, 2], rot[n, jj, 3]), q, w)
                for cc in range(4):
                    rot[n, jj, cc] = q[cc]

@njit(**opts)
def angles(v):
    return math.atan2(v[0], v[2]), math.atan2(v[1], math.sqrt(v[0] * v[0] + v[2] * v[2]))

@njit(**opts)
def offq(h, pt):
    # Ry(h) Rx(-pt)
    return qmul((0.0, math.sin(h / 2), 0.0, math.cos(h / 2)),
                (math.sin(-pt / 2), 0.0, 0.0, math.cos(-pt / 2)))

@njit(**opts)
def clip(x, lo, hi):
    return min(max(x, lo), hi)

@njit(**opts)
def smoothstep(x):
    x = clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)

@njit(**opts)
def sign(x):
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)

@njit(**opts)
def waterfill(delta, w, lo, hi, k, alloc, free):
    for m in range(k):
        alloc[m] = 0.0
        free[m] = True
    rem = delta
    for _ in range(k):
        ws = 0.0
        for m in range(k):
            if free[m]:
                ws += w[m]
        ws = max(ws, 1e-12)
        anyfree = False
        tot = 0.0
        for m in range(k):
            if free[m]:
                alloc[m] = clip(alloc[m] + rem * w[m] / ws, lo[m], hi[m])
            tot += alloc[m]
        rem = delta - tot
        for m in range(k):
            free[m] = free[m] and (alloc[m] > lo[m] + 1e-9) and (alloc[m] < hi[m] - 1e-9)
            anyfree = anyfree or free[m]
        if not anyfree:
            break

@njit(**opts)
def unwrap(h, prev, hyst):
    s = sign(prev)
    if abs(h) > hyst and s != 0 and sign(h) != s and abs(prev) > 1e-3:
        return h + 2 * math.pi * s
    return h


@njit(parallel=True, **opts)
def gaze(parents, offsets, path, chain, eyes, head, rest, limits, speeds, weights, eye_offset,
         bias_limit, hyst, has_target, rot, root, target, wgt, state, bias, dt):
    nj = rot.shape[1]
    cc = len(chain)
    ne = len(eyes)
    last = chain[cc - 1]
    for n in prange(rot.shape[0]):
        g = np.empty((nj, 4))
        p = np.empty((nj, 3))
        fk_path(parents, offsets, path, rot, root, n, g, p)
        if ne > 0:
            eye0 = (0.0, 0.0, 0.0)
            for k in range(ne):
                eye0 = vadd(eye0, (p[eyes[k], 0], p[eyes[k], 1], p[eyes[k], 2]))
            eye0 = vscale(eye0, 1.0 / ne)
        else:
            nh = qmul((g[head, 0], g[head, 1], g[head, 2], g[head, 3]),
                      qconj((rest[head, 0], rest[head, 1], rest[head, 2], rest[head, 3])))
            eye0 = vadd((p[head, 0], p[head, 1], p[head, 2]),
                        qrot(nh, (eye_offset[0], eye_offset[1], eye_offset[2])))
        nlast = qmul((g[last, 0], g[last, 1], g[last, 2], g[last, 3]),
                     qconj((rest[last, 0], rest[last, 1], rest[last, 2], rest[last, 3])))
        hfw = np.empty(cc)
        pfw = np.empty(cc)
        erel = np.empty((cc, 3))
        for i in range(cc):
            ji = chain[i]
            rr = (rest[ji, 0], rest[ji, 1], rest[ji, 2], rest[ji, 3])
            n0 = qmul((g[ji, 0], g[ji, 1], g[ji, 2], g[ji, 3]), qconj(rr))
            inv = qconj(n0)
            fw = qrot(qmul(inv, nlast), (0.0, 0.0, 1.0))
            hfw[i], pfw[i] = angles(fw)
            er = qrot(inv, vsub(eye0, (p[ji, 0], p[ji, 1], p[ji, 2])))
            erel[i, 0], erel[i, 1], erel[i, 2] = er[0], er[1], er[2]
        tot = 0.0
        for i in range(cc):
            tot += state[n, i, 0]
        branch = sign(tot)
        b0 = bias[n, 0] if cc > 1 else 0.0
        b1 = bias[n, 1] if cc > 1 else 0.0
        j0 = chain[0]
        pa = parents[j0]
        if pa >= 0:
            gpar = (g[pa, 0], g[pa, 1], g[pa, 2], g[pa, 3])
            ppar = (p[pa, 0], p[pa, 1], p[pa, 2])
        else:
            gpar = (0.0, 0.0, 0.0, 1.0)
            ppar = (0.0, 0.0, 0.0)
        gprev = gpar
        pprev = ppar
        prev = -1
        tgt = (target[n, 0], target[n, 1], target[n, 2])
        alloc = np.empty(cc)
        free = np.empty(cc, np.bool_)
        wts = np.empty(cc)
        lo = np.empty(cc)
        hi = np.empty(cc)
        ah = np.empty(cc)
        for i in range(cc):
            ji = chain[i]
            if prev >= 0:
                pj = parents[ji]
                gpv = (g[prev, 0], g[prev, 1], g[prev, 2], g[prev, 3])
                rel = qmul(qconj(gpv), (g[pj, 0], g[pj, 1], g[pj, 2], g[pj, 3]))
                d = qrot(qconj(gpv), vsub((p[pj, 0], p[pj, 1], p[pj, 2]),
                                          (p[prev, 0], p[prev, 1], p[prev, 2])))
                ppar = vadd(pprev, qrot(gprev, d))
                gpar = qmul(gprev, rel)
            p_i = vadd(ppar, qrot(gpar, (offsets[ji, 0], offsets[ji, 1], offsets[ji, 2])))
            rr = (rest[ji, 0], rest[ji, 1], rest[ji, 2], rest[ji, 3])
            loc = (rot[n, ji, 0], rot[n, ji, 1], rot[n, ji, 2], rot[n, ji, 3])
            ni0 = qmul(qmul(gpar, loc), qconj(rr))
            t = qrot(qconj(ni0), vsub(tgt, p_i))
            l0, l1, l2 = limits[i, 0], limits[i, 1], limits[i, 2]
            if i == cc - 1:
                e = (erel[i, 0], erel[i, 1], erel[i, 2])
                hd, pd = angles(vsub(t, e))
                for _ in range(3):
                    hd = unwrap(hd, state[n, i, 0], hyst)
                    q = offq(clip(hd, -l0, l0), clip(pd, -l2, l1))
                    hd, pd = angles(vsub(t, qrot(q, e)))
                hd = unwrap(hd, state[n, i, 0], hyst)
                rh = hd - clip(hd, -l0, l0)
                rp = pd - clip(pd, -l2, l1)
                decay = math.exp(-dt / 0.3)
                nb0 = b0 + 0.5 * rh if abs(rh) > 1e-6 else b0 * decay
                nb1 = b1 + 0.5 * rp if abs(rp) > 1e-6 else b1 * decay
                if has_target:
                    bias[n, 0] = clip(nb0, -bias_limit[0], bias_limit[0])
                    bias[n, 1] = clip(nb1, -bias_limit[1], bias_limit[1])
                else:
                    bias[n, 0] = 0.0
                    bias[n, 1] = 0.0
            else:
                ht, pt = angles(vsub(t, (erel[i, 0], erel[i, 1], erel[i, 2])))
                dh = (ht - hfw[i] + math.pi) % (2 * math.pi) - math.pi
                if abs(dh) > hyst and branch != 0 and sign(dh) != branch:
                    dh += 2 * math.pi * branch
                if i == 0:
                    if abs(dh) > math.radians(10.0):
                        branch = sign(dh)
                    dh += b0
                    pt += b1
                k = cc - i
                for m in range(k):
                    wts[m] = weights[i + m]
                    lo[m] = -limits[i + m, 0]
                    hi[m] = limits[i + m, 0]
                waterfill(dh, wts, lo, hi, k, alloc, free)
                for m in range(k):
                    ah[m] = alloc[m]
                above = 0.0
                for m in range(k - 1, -1, -1):
                    eff = math.cos(above)
                    a1 = -eff * limits[i + m, 2]
                    a2 = eff * limits[i + m, 1]
                    lo[m] = min(a1, a2)
                    hi[m] = max(a1, a2)
                    wts[m] = weights[i + m] * max(abs(eff), 1e-3)
                    if m == 0:
                        eff0 = eff
                    above += ah[m]
                waterfill(pt - pfw[i], wts, lo, hi, k, alloc, free)
                hd = ah[0]
                pd = alloc[0] / eff0 if abs(eff0) > 0.05 else 0.0
            want_h = clip(hd, -l0, l0)
            want_p = clip(pd, -l2, l1)
            if not has_target:
                want_h = 0.0
                want_p = 0.0
            want_h *= wgt[n]
            want_p *= wgt[n]
            step = speeds[i] * dt
            ahh = clip(state[n, i, 0] + clip(want_h - state[n, i, 0], -step, step), -l0, l0)
            app = clip(state[n, i, 1] + clip(want_p - state[n, i, 1], -step, step), -l2, l1)
            state[n, i, 0] = ahh
            state[n, i, 1] = app
            eq = offq(ahh, app)
            if i == cc - 1 and ne > 0:
                for k2 in range(ne):
                    jj = eyes[k2]
                    r2 = (rest[jj, 0], rest[jj, 1], rest[jj, 2], rest[jj, 3])
                    ql = qmul(qconj(r2), qmul(eq, r2))
                    nq = qnorm(qmul((rot[n, jj, 0], rot[n, jj, 1], rot[n, jj, 2], rot[n, jj, 3]), ql))
                    for c4 in range(4):
                        rot[n, jj, c4] = nq[c4]
            else:
                ql = qmul(qconj(rr), qmul(eq, rr))
                nq = qnorm(qmul(loc, ql))
                for c4 in range(4):
                    rot[n, ji, c4] = nq[c4]
            gprev = qmul(gpar, (rot[n, ji, 0], rot[n, ji, 1], rot[n, ji, 2], rot[n, ji, 3]))
            pprev = p_i
            prev = ji


@njit(**opts)
def bind_multiply(g, inverse_bind, out):
    """out[n, j] = g[n, j] @ inverse_bind[j] for (N, J, 4, 4) joint matrices and (J, 4, 4)
    inverse binds: the skinning palette (numpy's matmul spends ~0.2 us on each 4 x 4
    product, 0.8 ms for 200 characters of 19 joints)."""
    for n in range(g.shape[0]):
        for j in range(g.shape[1]):
            for r in range(4):
                for c in range(4):
                    acc = 0.0
                    for k in range(4):
                        acc += g[n, j, r, k] * inverse_bind[j, k, c]
                    out[n, j, r, c] = acc


@njit(**opts)
def plant_feet(idx, frame, dt, prm, hip, knee, ank_m, ank_w, h_foot, origin, heading, contact,
               locked, lock, offset, release, pelvis, weight, last_frame, out_target, out_tm, out_pelvis,
               out_w):
    """Steps 1-4 of :meth:`runtime.footplant.FootPlanter.solve` for the characters ``idx``
    (n,): the feet's locks and fading offsets (state arrays over all N characters, in
    place), the world ankle targets (n, 2, 3), the targets in model space, the pelvis
    drop and the IK's fade-in weight. hip, knee, ank_m: (n, 2, 3) model-space leg
    joints; ank_w: the animated ankles in the world; h_foot: (n, 2) ground height
    under them. prm: (lock_threshold, max_lock_distance, release_time, reach,
    pelvis_rise, blend_in, cos of the largest knee angle)."""
    threshold, max_lock, release_time, reach_share, rise, blend_in, cos_knee = (
        prm[0], prm[1], prm[2], prm[3], prm[4], prm[5], prm[6])
    fall = math.exp(-dt / rise)
    for a in range(len(idx)):
        i = idx[a]
        if last_frame[i] != frame - 1:                       # (re)start
            for f in range(2):
                locked[i, f] = False
                release[i, f] = 0.0
                for c in range(3):
                    offset[i, f, c] = 0.0
            pelvis[i] = 0.0
            weight[i] = 0.0
        last_frame[i] = frame
        c_h = math.cos(-heading[a])
        s_h = math.sin(-heading[a])
        need = -np.inf
        for f in range(2):
            anim0 = ank_w[a, f, 0]
            anim1 = ank_w[a, f, 1] + (h_foot[a, f] - origin[a, 1])
            anim2 = ank_w[a, f, 2]
            sm = smoothstep(release[i, f])
            shown0 = anim0 + offset[i, f, 0] * sm
            shown1 = anim1 + offset[i, f, 1] * sm
            shown2 = anim2 + offset[i, f, 2] * sm
            on = contact[a, f] > threshold
            drift = math.hypot(lock[i, f, 0] - anim0, lock[i, f, 2] - anim2)
            was = locked[i, f]
            release_now = was and (not on or drift > max_lock)
            start = on and not was and not release_now
            if release_now:                    # unlock: carry the difference as a fading offset
                offset[i, f, 0] = lock[i, f, 0] - anim0
                offset[i, f, 1] = lock[i, f, 1] - anim1
                offset[i, f, 2] = lock[i, f, 2] - anim2
                release[i, f] = 1.0
            else:
                release[i, f] = max(release[i, f] - dt / release_time, 0.0)
            locked[i, f] = (was and not release_now) or start
            if start:
                lock[i, f, 0] = shown0
                lock[i, f, 1] = shown1
                lock[i, f, 2] = shown2
                release[i, f] = 0.0
                for c in range(3):
                    offset[i, f, c] = 0.0
            if locked[i, f]:
                t0, t1, t2 = lock[i, f, 0], lock[i, f, 1], lock[i, f, 2]
            else:
                sm = smoothstep(release[i, f])
                t0 = anim0 + offset[i, f, 0] * sm
                t1 = anim1 + offset[i, f, 1] * sm
                t2 = anim2 + offset[i, f, 2] * sm
            out_target[a, f, 0] = t0
            out_target[a, f, 1] = t1
            out_target[a, f, 2] = t2
            # the target in model space
            x = t0 - origin[a, 0]
            z = t2 - origin[a, 2]
            m0 = c_h * x + s_h * z
            m1 = t1 - origin[a, 1]
            m2 = -s_h * x + c_h * z
            out_tm[a, f, 0] = m0
            out_tm[a, f, 1] = m1
            out_tm[a, f, 2] = m2
            # the pelvis drop so that this leg reaches
            u0 = knee[a, f, 0] - hip[a, f, 0]
            u1 = knee[a, f, 1] - hip[a, f, 1]
            u2 = knee[a, f, 2] - hip[a, f, 2]
            l1 = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
            u0 = ank_m[a, f, 0] - knee[a, f, 0]
            u1 = ank_m[a, f, 1] - knee[a, f, 1]
            u2 = ank_m[a, f, 2] - knee[a, f, 2]
            l2 = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
            reach = reach_share * math.sqrt(max(l1 ** 2 + l2 ** 2 - 2 * l1 * l2 * cos_knee, 0.0))
            v = hip[a, f, 1] - m1
            r = math.hypot(hip[a, f, 0] - m0, hip[a, f, 2] - m2)
            nd = v - math.sqrt(max(reach ** 2 - r ** 2, 0.0)) if r < reach else v
            need = max(need, nd)
        need = max(need, 0.0)
        p = max(need, pelvis[i] * fall + need * (1 - fall))
        pelvis[i] = p
        out_pelvis[a] = p
        w = min(weight[i] + dt / blend_in, 1.0)
        weight[i] = w
        out_w[a] = w
