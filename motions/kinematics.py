"""Forward kinematics, vectorised over any number of characters.

Three implementations of one function, local joint rotations + root translation ->
model-space joint transforms:

- :func:`forward_kinematics`, the pure-numpy reference: J steps, each a batched 4x4
  matrix product over all characters, float64. Everything else is checked against it.
- :func:`global_pose`, quaternion FK in float64 (global rotations and joint positions,
  one vectorised step per depth level of the hierarchy, not per joint). Offline code
  (contacts, IK, retargeting) works on it.
- :class:`FastFK`, the runtime path: float32 output for the GPU. With numba installed
  it runs one compiled loop over characters (threads over characters, one character's
  joints composed as quaternions and written once as matrices); without numba it falls
  back to a level-by-level numpy version in struct-of-arrays layout (4, J, N). Measured
  on the 2-core development machine, FK alone for 1,000 characters of 25 joints: the
  reference 5.3 ms, numpy levels 1.9 ms, numba 0.35 ms on one thread, 0.17 ms on two
  (``benchmarks/bench_motions.py`` prints the current figures).

numba is optional: it is imported on first use of the fast path only (0.35 s), the
kernels compile once (about 3 s for FK and 5 s for sampling here) and are cached on
disk (``cache=True``); ``backend="numpy"`` or ``MOTIONS_NO_NUMBA=1`` forces the fallback.
"""

from __future__ import annotations

import os
import threading
from functools import lru_cache

import numpy as np

from . import quat
from .skeleton import Skeleton


def forward_kinematics(skeleton: Skeleton, rotations: np.ndarray,
                       root_translation: np.ndarray | None = None) -> np.ndarray:
    """Model-space joint transforms.

    rotations: (..., J, 4) local joint rotations (x, y, z, w).
    root_translation: (..., 3) metres, replaces joint 0's rest offset (other roots
        keep theirs); None keeps the rest offset.
    Returns (..., J, 4, 4) float64 transforms (column-vector convention).
    """
    rotations = np.asarray(rotations, dtype=np.float64)
    j = skeleton.joint_count
    if rotations.shape[-2:] != (j, 4):
        raise ValueError(f"rotations: expected shape (..., {j}, 4), got {rotations.shape}")
    batch = rotations.shape[:-2]
    offsets = np.broadcast_to(skeleton.rest_translation, batch + (j, 3)).copy()
    if root_translation is not None:
        offsets[..., 0, :] = np.asarray(root_translation, dtype=np.float64)
    local = quat.compose_trs(offsets, rotations)
    world = np.empty_like(local)
    for i, p in enumerate(skeleton.parents):
        if p < 0:
            world[..., i, :, :] = local[..., i, :, :]
        else:
            world[..., i, :, :] = world[..., p, :, :] @ local[..., i, :, :]
    return world


# -- quaternion FK (float64, offline) --------------------------------------------------


@lru_cache(maxsize=256)
def _levels_cached(parents: tuple[int, ...]) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    parents_a = np.asarray(parents, dtype=np.int64)
    depth = np.zeros(len(parents_a), dtype=np.int64)
    for j, p in enumerate(parents_a):
        if p >= 0:
            depth[j] = depth[p] + 1
    out = []
    for d in range(1, int(depth.max(initial=0)) + 1):
        idx = np.flatnonzero(depth == d)
        idx.flags.writeable = False
        par = parents_a[idx]
        par.flags.writeable = False
        out.append((idx, par))
    return tuple(out)


def joint_levels(parents) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """The hierarchy by depth: for each depth d >= 1, (joints at depth d, their parents).

    Joints of one level are independent of each other, so FK takes one vectorised
    step per level (7 for the canonical humanoid) instead of one per joint.
    """
    return _levels_cached(tuple(int(p) for p in np.asarray(parents)))


def _check_pose(skeleton: Skeleton, rotations, root_translation):
    rotations = np.asarray(rotations, dtype=np.float64)
    j = skeleton.joint_count
    if rotations.shape[-2:] != (j, 4):
        raise ValueError(f"rotations: expected shape (..., {j}, 4), got {rotations.shape}")
    if root_translation is not None:
        root_translation = np.asarray(root_translation, dtype=np.float64)
        if root_translation.shape[-1:] != (3,):
            raise ValueError(f"root_translation: expected shape (..., 3), got {root_translation.shape}")
    return rotations, root_translation


def _closure(parents: np.ndarray, joints) -> np.ndarray:
    """Sorted indices of ``joints`` and all their ancestors."""
    keep = np.zeros(len(parents), dtype=bool)
    for j in np.atleast_1d(np.asarray(joints, dtype=np.int64)):
        j = int(j)
        if not 0 <= j < len(parents):
            raise ValueError(f"joints: index {j} out of range (0..{len(parents) - 1})")
        while j >= 0 and not keep[j]:
            keep[j] = True
            j = int(parents[j])
    return np.flatnonzero(keep)


def global_pose(skeleton: Skeleton, rotations: np.ndarray,
                root_translation: np.ndarray | None = None, joints=None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Global (model-space) joint rotations and positions by quaternion FK.

    rotations: (..., J, 4) local rotations; root_translation: (..., 3) or None (as in
    :func:`forward_kinematics`).
    joints: optional joint indices; only they and their ancestors are computed, the
        other entries of the result are NaN (for IK and contacts, which need a few).
    Returns rotations (..., J, 4) and positions (..., J, 3), float64, equal to the
    rotation and translation parts of :func:`forward_kinematics`.

    Internally struct-of-arrays, (4, J, M) with M the flattened batch, one vectorised
    step per depth level.
    """
    rotations, root_translation = _check_pose(skeleton, rotations, root_translation)
    batch = rotations.shape[:-2]
    if root_translation is not None:
        batch = np.broadcast_shapes(batch, root_translation.shape[:-1])
    j = skeleton.joint_count
    m = int(np.prod(batch, dtype=np.int64))
    rot = np.broadcast_to(rotations, batch + (j, 4)).reshape(m, j, 4)
    parents = skeleton.parents
    offsets = skeleton.rest_translation
    if joints is None:
        sub = None
        levels = joint_levels(parents)
        r = np.ascontiguousarray(rot.transpose(2, 1, 0))                   # (4, J, M)
    else:
        sub = _closure(parents, joints)
        # re-index the closure as a small skeleton of its own
        remap = np.full(j, -1, dtype=np.int64)
        remap[sub] = np.arange(len(sub))
        parents = np.where(parents[sub] >= 0, remap[np.maximum(parents[sub], 0)], -1)
        offsets = offsets[sub]
        levels = joint_levels(parents)
        r = np.ascontiguousarray(rot[:, sub].transpose(2, 1, 0))
    k = r.shape[1]
    g = r.copy()
    p = np.empty((3, k, m))
    p[...] = offsets.T[:, :, None]
    if (sub is None or sub[0] == 0) and root_translation is not None:
        p[:, 0] = np.broadcast_to(root_translation, batch + (3,)).reshape(m, 3).T
    for idx, par in levels:
        ax, ay, az, aw = g[:, par]
        bx, by, bz, bw = r[:, idx]
        g[0, idx] = aw * bx + ax * bw + ay * bz - az * by
        g[1, idx] = aw * by - ax * bz + ay * bw + az * bx
        g[2, idx] = aw * bz + ax * by - ay * bx + az * bw
        g[3, idx] = aw * bw - ax * bx - ay * by - az * bz
        vx, vy, vz = offsets[idx].T[:, :, None]
        tx = 2.0 * (ay * vz - az * vy)
        ty = 2.0 * (az * vx - ax * vz)
        tz = 2.0 * (ax * vy - ay * vx)
        p[0, idx] = p[0, par] + vx + aw * tx + (ay * tz - az * ty)
        p[1, idx] = p[1, par] + vy + aw * ty + (az * tx - ax * tz)
        p[2, idx] = p[2, par] + vz + aw * tz + (ax * ty - ay * tx)
    if sub is None:
        grot = g.transpose(2, 1, 0).reshape(batch + (j, 4))
        gpos = p.transpose(2, 1, 0).reshape(batch + (j, 3))
        return np.ascontiguousarray(grot), np.ascontiguousarray(gpos)
    grot = np.full((m, j, 4), np.nan)
    gpos = np.full((m, j, 3), np.nan)
    grot[:, sub] = g.transpose(2, 1, 0)
    gpos[:, sub] = p.transpose(2, 1, 0)
    return grot.reshape(batch + (j, 4)), gpos.reshape(batch + (j, 3))


def local_rotations(skeleton: Skeleton, global_rotations: np.ndarray) -> np.ndarray:
    """Inverse of the rotation part of :func:`global_pose`: local rotations (..., J, 4)
    from global rotations (..., J, 4)."""
    g = np.asarray(global_rotations, dtype=np.float64)
    local = g.copy()
    has_parent = skeleton.parents >= 0
    idx = np.flatnonzero(has_parent)
    local[..., idx, :] = quat.multiply(quat.conjugate(g[..., skeleton.parents[idx], :]), g[..., idx, :])
    return local


# -- the fast path ---------------------------------------------------------------------

_prange = range  # replaced by numba.prange before the kernels compile


def quiet_numba_tbb() -> None:
    """Numba tries its TBB threading layer first and warns when the system's TBB is too
    old before falling back to OpenMP (which is what runs); that warning says nothing a
    user can act on, so it is filtered."""
    import warnings

    warnings.filterwarnings("ignore", message=r"The TBB threading layer requires")
_NUMBA = None
_NUMBA_LOCK = threading.Lock()


def _fk_kernel(parents, offsets, rot, root, out):  # pragma: no cover - compiled by numba
    n_chars, n_joints = rot.shape[0], rot.shape[1]
    rows = out.shape[2]
    for n in _prange(n_chars):
        g = np.empty((n_joints, 4), np.float32)
        p = np.empty((n_joints, 3), np.float32)
        for j in range(n_joints):
            x = rot[n, j, 0]
            y = rot[n, j, 1]
            z = rot[n, j, 2]
            w = rot[n, j, 3]
            pa = parents[j]
            if pa < 0:
                if j == 0:
                    px = root[n, 0]
                    py = root[n, 1]
                    pz = root[n, 2]
                else:
                    px = offsets[j, 0]
                    py = offsets[j, 1]
                    pz = offsets[j, 2]
            else:
                ax = g[pa, 0]
                ay = g[pa, 1]
                az = g[pa, 2]
                aw = g[pa, 3]
                vx = offsets[j, 0]
                vy = offsets[j, 1]
                vz = offsets[j, 2]
                tx = 2.0 * (ay * vz - az * vy)
                ty = 2.0 * (az * vx - ax * vz)
                tz = 2.0 * (ax * vy - ay * vx)
                px = p[pa, 0] + vx + aw * tx + (ay * tz - az * ty)
                py = p[pa, 1] + vy + aw * ty + (az * tx - ax * tz)
                pz = p[pa, 2] + vz + aw * tz + (ax * ty - ay * tx)
                nx = aw * x + ax * w + ay * z - az * y
                ny = aw * y - ax * z + ay * w + az * x
                nz = aw * z + ax * y - ay * x + az * w
                nw = aw * w - ax * x - ay * y - az * z
                x = nx
                y = ny
                z = nz
                w = nw
            g[j, 0] = x
            g[j, 1] = y
            g[j, 2] = z
            g[j, 3] = w
            p[j, 0] = px
            p[j, 1] = py
            p[j, 2] = pz
            xx = x * x
            yy = y * y
            zz = z * z
            xy = x * y
            xz = x * z
            yz = y * z
            wx = w * x
            wy = w * y
            wz = w * z
            out[n, j, 0, 0] = 1.0 - 2.0 * (yy + zz)
            out[n, j, 0, 1] = 2.0 * (xy - wz)
            out[n, j, 0, 2] = 2.0 * (xz + wy)
            out[n, j, 0, 3] = px
            out[n, j, 1, 0] = 2.0 * (xy + wz)
            out[n, j, 1, 1] = 1.0 - 2.0 * (xx + zz)
            out[n, j, 1, 2] = 2.0 * (yz - wx)
            out[n, j, 1, 3] = py
            out[n, j, 2, 0] = 2.0 * (xz - wy)
            out[n, j, 2, 1] = 2.0 * (yz + wx)
            out[n, j, 2, 2] = 1.0 - 2.0 * (xx + yy)
            out[n, j, 2, 3] = pz
            if rows == 4:
                out[n, j, 3, 0] = 0.0
                out[n, j, 3, 1] = 0.0
                out[n, j, 3, 2] = 0.0
                out[n, j, 3, 3] = 1.0


def _sample_blend_kernel(frames, roots, start, count, fps, clip, times, weights, loop,
                         out_rot, out_root):  # pragma: no cover - compiled by numba
    """nlerp sampling of K layers per character and their weighted blend (see
    motions.ops.ClipBank for the numpy twin, which this must match)."""
    n_chars, n_layers = clip.shape
    n_joints = frames.shape[1]
    for n in _prange(n_chars):
        i0 = np.empty(n_layers, np.int64)
        i1 = np.empty(n_layers, np.int64)
        al = np.empty(n_layers, np.float64)
        wn = np.empty(n_layers, np.float64)
        wsum = 0.0
        kref = 0
        for k in range(n_layers):
            wsum += weights[n, k]
            if weights[n, k] > weights[n, kref]:
                kref = k
        rx = 0.0
        ry = 0.0
        rz = 0.0
        for k in range(n_layers):
            c = clip[n, k]
            last = count[c] - 1
            wn[k] = weights[n, k] / wsum
            if last == 0:
                i0[k] = start[c]
                i1[k] = start[c]
                al[k] = 0.0
            else:
                f = times[n, k] * fps[c]
                if loop:
                    f = f - np.floor(f / last) * last
                    if f >= last:
                        f = 0.0
                else:
                    f = min(max(f, 0.0), float(last))
                i = int(np.floor(f))
                if i > last - 1:
                    i = last - 1
                al[k] = f - i
                i0[k] = start[c] + i
                i1[k] = start[c] + i + 1
            a = al[k]
            rx += wn[k] * (roots[i0[k], 0] * (1.0 - a) + roots[i1[k], 0] * a)
            ry += wn[k] * (roots[i0[k], 1] * (1.0 - a) + roots[i1[k], 1] * a)
            rz += wn[k] * (roots[i0[k], 2] * (1.0 - a) + roots[i1[k], 2] * a)
        out_root[n, 0] = rx
        out_root[n, 1] = ry
        out_root[n, 2] = rz
        for j in range(n_joints):
            ox = 0.0
            oy = 0.0
            oz = 0.0
            ow = 0.0
            refx = 0.0
            refy = 0.0
            refz = 0.0
            refw = 0.0
            for kk in range(n_layers):
                # the reference layer (largest weight) first, the others aligned to it
                if kk == 0:
                    k = kref
                elif kk <= kref:
                    k = kk - 1
                else:
                    k = kk
                a = al[k]
                ax = frames[i0[k], j, 0]
                ay = frames[i0[k], j, 1]
                az = frames[i0[k], j, 2]
                aw = frames[i0[k], j, 3]
                bx = frames[i1[k], j, 0]
                by = frames[i1[k], j, 1]
                bz = frames[i1[k], j, 2]
                bw = frames[i1[k], j, 3]
                if ax * bx + ay * by + az * bz + aw * bw < 0.0:
                    bx = -bx
                    by = -by
                    bz = -bz
                    bw = -bw
                qx = ax * (1.0 - a) + bx * a
                qy = ay * (1.0 - a) + by * a
                qz = az * (1.0 - a) + bz * a
                qw = aw * (1.0 - a) + bw * a
                s = 1.0 / np.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
                qx *= s
                qy *= s
                qz *= s
                qw *= s
                if kk == 0:
                    refx = qx
                    refy = qy
                    refz = qz
                    refw = qw
                elif qx * refx + qy * refy + qz * refz + qw * refw < 0.0:
                    qx = -qx
                    qy = -qy
                    qz = -qz
                    qw = -qw
                ox += wn[k] * qx
                oy += wn[k] * qy
                oz += wn[k] * qz
                ow += wn[k] * qw
            s = 1.0 / np.sqrt(ox * ox + oy * oy + oz * oz + ow * ow)
            out_rot[n, j, 0] = ox * s
            out_rot[n, j, 1] = oy * s
            out_rot[n, j, 2] = oz * s
            out_rot[n, j, 3] = ow * s


class _Kernels:
    def __init__(self, numba):
        global _prange
        _prange = numba.prange
        # fastmath: inputs are validated finite and weights positive before any call;
        # measured 14 % faster (1,000 characters, one thread), same results to 1e-7
        opts = dict(parallel=True, cache=True, nogil=True, boundscheck=False, error_model="numpy",
                    fastmath=True)
        self.fk = numba.njit(**opts)(_fk_kernel)
        self.sample_blend = numba.njit(**opts)(_sample_blend_kernel)
        self.numba = numba


def numba_kernels() -> _Kernels | None:
    """The compiled kernels, or None when numba is not installed (or disabled by the
    environment variable ``MOTIONS_NO_NUMBA=1``). Imports numba on first call."""
    global _NUMBA
    if _NUMBA is None:
        with _NUMBA_LOCK:
            if _NUMBA is None:
                kernels: _Kernels | bool = False
                if os.environ.get("MOTIONS_NO_NUMBA", "") not in ("1", "true", "yes"):
                    try:
                        import numba
                    except ImportError:
                        numba = None
                    quiet_numba_tbb()
                    if numba is not None:
                        kernels = _Kernels(numba)
                _NUMBA = kernels
    return _NUMBA or None


def have_numba() -> bool:
    """Whether the compiled fast path is available."""
    return numba_kernels() is not None


#: Below this many characters the compiled kernels run on one thread: a parallel region
#: costs little on an idle machine but, with OpenMP, stalls for whole scheduler ticks
#: when another process holds a core (measured: 1,000 characters 1.05 ms on one thread,
#: 0.54 ms on two idle cores, 16 ms on two cores while a third process ran).
PARALLEL_MIN_CHARACTERS = 2048


def run_kernel(kernel, n_items: int, threads: int | None, *args) -> None:
    """Call a compiled kernel with ``threads`` threads (None: one below
    :data:`PARALLEL_MIN_CHARACTERS` items, else numba's current setting)."""
    numba = numba_kernels().numba
    prev = numba.get_num_threads()
    want = (1 if n_items < PARALLEL_MIN_CHARACTERS else prev) if threads is None else int(threads)
    want = max(1, min(want, numba.config.NUMBA_NUM_THREADS))
    if want == prev:
        kernel(*args)
        return
    numba.set_num_threads(want)
    try:
        kernel(*args)
    finally:
        numba.set_num_threads(prev)


def _resolve_backend(backend: str) -> str:
    if backend not in ("auto", "numba", "numpy"):
        raise ValueError(f"backend: expected 'auto', 'numba' or 'numpy', got {backend!r}")
    if backend == "auto":
        return "numba" if have_numba() else "numpy"
    if backend == "numba" and not have_numba():
        raise ValueError("backend 'numba' requested but numba is not installed "
                         "(pip install numba, or use backend='auto')")
    return backend


class FastFK:
    """The runtime's forward kinematics for one skeleton: float32 transforms for N
    characters at once, the 4x4 (or 3x4, rows 0-2) column-vector matrices ready to
    upload. Precomputes the skeleton's arrays once.

    backend: "auto" (numba when installed, else numpy), "numba" or "numpy".
    threads: numba threads; None runs small crowds (< :data:`PARALLEL_MIN_CHARACTERS`)
        on one thread and large ones on numba's current thread count.
    """

    def __init__(self, skeleton: Skeleton, backend: str = "auto", threads: int | None = None):
        self.skeleton = skeleton
        self.backend = _resolve_backend(backend)
        self.threads = threads
        self.parents = np.ascontiguousarray(skeleton.parents, dtype=np.int64)
        self.offsets = np.ascontiguousarray(skeleton.rest_translation, dtype=np.float32)
        self._levels = joint_levels(skeleton.parents)
        self._roots = np.flatnonzero(self.parents < 0)

    def __call__(self, rotations: np.ndarray, root_translation: np.ndarray,
                 out: np.ndarray | None = None, rows: int = 4) -> np.ndarray:
        """rotations (N, J, 4) local unit quaternions, root_translation (N, 3) metres
        (joint 0's translation) -> (N, J, rows, 4) float32; ``rows`` 4 (full matrices)
        or 3 (affine rows only). ``out`` may be given to avoid an allocation."""
        j = self.skeleton.joint_count
        rotations = np.asarray(rotations)
        root_translation = np.asarray(root_translation)
        if rotations.ndim != 3 or rotations.shape[1:] != (j, 4):
            raise ValueError(f"rotations: expected shape (N, {j}, 4), got {rotations.shape}")
        n = rotations.shape[0]
        if root_translation.shape != (n, 3):
            raise ValueError(f"root_translation: expected shape ({n}, 3), got {root_translation.shape}")
        if rows not in (3, 4):
            raise ValueError(f"rows: expected 3 or 4, got {rows!r}")
        if out is None:
            out = np.empty((n, j, rows, 4), np.float32)
        elif out.shape != (n, j, rows, 4) or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise ValueError(f"out: expected a C-contiguous float32 array of shape {(n, j, rows, 4)}, "
                             f"got {out.dtype} {out.shape}")
        rot32 = np.ascontiguousarray(rotations, dtype=np.float32)
        root32 = np.ascontiguousarray(root_translation, dtype=np.float32)
        if self.backend == "numba":
            run_kernel(numba_kernels().fk, n, self.threads, self.parents, self.offsets, rot32, root32, out)
        else:
            self._numpy(rot32, root32, out)
        return out

    def _numpy(self, rot: np.ndarray, root: np.ndarray, out: np.ndarray) -> None:
        # Struct of arrays: (4, J, N) so each component of one level is contiguous over N.
        n = rot.shape[0]
        r = np.ascontiguousarray(rot.transpose(2, 1, 0))
        g = r.copy()
        p = np.empty((3, self.skeleton.joint_count, n), np.float32)
        p[:, self._roots] = self.offsets[self._roots].T[:, :, None]
        p[:, 0] = root.T
        for idx, par in self._levels:
            ax, ay, az, aw = g[:, par]
            bx, by, bz, bw = r[:, idx]
            g[0, idx] = aw * bx + ax * bw + ay * bz - az * by
            g[1, idx] = aw * by - ax * bz + ay * bw + az * bx
            g[2, idx] = aw * bz + ax * by - ay * bx + az * bw
            g[3, idx] = aw * bw - ax * bx - ay * by - az * bz
            vx, vy, vz = self.offsets[idx].T[:, :, None]
            tx = 2.0 * (ay * vz - az * vy)
            ty = 2.0 * (az * vx - ax * vz)
            tz = 2.0 * (ax * vy - ay * vx)
            p[0, idx] = p[0, par] + vx + aw * tx + (ay * tz - az * ty)
            p[1, idx] = p[1, par] + vy + aw * ty + (az * tx - ax * tz)
            p[2, idx] = p[2, par] + vz + aw * tz + (ax * ty - ay * tx)
        x, y, z, w = g
        xx, yy, zz = x * x, y * y, z * z
        xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
        o = out.transpose(1, 0, 2, 3)  # (J, N, rows, 4) view
        o[..., 0, 0] = 1 - 2 * (yy + zz)
        o[..., 0, 1] = 2 * (xy - wz)
        o[..., 0, 2] = 2 * (xz + wy)
        o[..., 0, 3] = p[0]
        o[..., 1, 0] = 2 * (xy + wz)
        o[..., 1, 1] = 1 - 2 * (xx + zz)
        o[..., 1, 2] = 2 * (yz - wx)
        o[..., 1, 3] = p[1]
        o[..., 2, 0] = 2 * (xz - wy)
        o[..., 2, 1] = 2 * (yz + wx)
        o[..., 2, 2] = 1 - 2 * (xx + yy)
        o[..., 2, 3] = p[2]
        if out.shape[2] == 4:
            o[..., 3, :3] = 0.0
            o[..., 3, 3] = 1.0


def forward_kinematics_fast(skeleton: Skeleton, rotations: np.ndarray, root_translation: np.ndarray,
                            *, backend: str = "auto", out: np.ndarray | None = None,
                            rows: int = 4, threads: int | None = None) -> np.ndarray:
    """One-off call of :class:`FastFK` (build a FastFK once per skeleton in a frame loop)."""
    return FastFK(skeleton, backend, threads)(rotations, root_translation, out=out, rows=rows)
