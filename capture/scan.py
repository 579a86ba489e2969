"""``RangeScan``: one 2.5D range scan seen from one pinhole camera, and the image-space
helpers that ground removal and contour-coherence registration share.

Conventions (DESIGN.md): metres; depth float32 with 0 = no reading; camera space is
OpenCV's (x right, y down, z forward); a pixel ``(row r, column c)`` has its centre at
image coordinates ``(u, v) = (c, r)``; ``pose`` is the 4x4 camera-to-world matrix in the
column-vector convention (``p_world = pose @ p_camera``), float64.

Everything here is vectorised over pixels and points: no per-pixel Python loops.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
from scipy import ndimage


class ScanError(ValueError):
    """A range scan's arrays are inconsistent (shape, dtype, NaN, pose not rigid)."""


# --------------------------------------------------------------------------- cameras


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (OpenCV): ``u = fx x / z + cx``, ``v = fy y / z + cy``.

    The ROS default for a Kinect v1 is ``Intrinsics(575.8, 575.8, 314.5, 235.5)``
    (REFERENCES.md, "Kinect v1")."""

    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in vals) or self.fx <= 0 or self.fy <= 0:
            raise ScanError(f"intrinsics: need finite fx, fy > 0 and finite cx, cy; got "
                            f"fx={self.fx}, fy={self.fy}, cx={self.cx}, cy={self.cy}")

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_fov(cls, width: int, height: int, vertical_fov: float) -> Intrinsics:
        """Square pixels, principal point at the image centre, ``vertical_fov`` radians."""
        f = 0.5 * height / np.tan(0.5 * vertical_fov)
        return cls(float(f), float(f), (width - 1) / 2.0, (height - 1) / 2.0)

    def scaled(self, s: float) -> Intrinsics:
        """The intrinsics of the image resized by ``s`` (pixel centres kept consistent)."""
        return Intrinsics(self.fx * s, self.fy * s, (self.cx + 0.5) * s - 0.5,
                          (self.cy + 0.5) * s - 0.5)


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Camera-to-world pose (OpenCV camera: z toward ``target``, y down along ``-up``)."""
    eye = np.asarray(eye, np.float64)
    z = np.asarray(target, np.float64) - eye
    nz = np.linalg.norm(z)
    if nz < 1e-12:
        raise ScanError(f"look_at: eye {eye.tolist()} and target coincide")
    z = z / nz
    x = np.cross(-np.asarray(up, np.float64), z)
    nx = np.linalg.norm(x)
    if nx < 1e-9:
        raise ScanError(f"look_at: viewing direction {z.tolist()} is parallel to up {list(up)}")
    x = x / nx
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m


def rigid_inverse(m: np.ndarray) -> np.ndarray:
    """Inverse of rigid 4x4 matrices ``(..., 4, 4)``."""
    m = np.asarray(m, np.float64)
    out = np.zeros_like(m)
    rt = np.swapaxes(m[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, m[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def transform_points(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``m @ [p, 1]`` for points ``(N, 3)`` and one 4x4 matrix."""
    m = np.asarray(m, np.float64)
    return np.asarray(p, np.float64) @ m[:3, :3].T + m[:3, 3]


def check_pose(pose, what: str = "pose", error: type[ValueError] = ScanError) -> np.ndarray:
    """``pose`` as a float64 rigid 4x4 matrix; raises ``error`` naming ``what`` otherwise."""
    try:
        m = np.array(pose, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise error(f"{what}: not a 4x4 matrix ({exc})") from None
    if m.shape != (4, 4):
        raise error(f"{what}: expected a 4x4 matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise error(f"{what}: {int((~np.isfinite(m)).sum())} non-finite entries")
    orth = float(np.abs(m[:3, :3].T @ m[:3, :3] - np.eye(3)).max())
    if orth > 1e-5 or np.linalg.det(m[:3, :3]) < 0 or np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise error(f"{what}: not a rigid transform (|R^T R - I| = {orth:.3g}, "
                    f"det = {np.linalg.det(m[:3, :3]):.6g}, last row {m[3].tolist()})")
    return m


def project(points_cam: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Image coordinates ``(N, 2)`` as ``(u, v)`` and depths ``(N,)`` of camera-frame points.
    Points with ``z <= 0`` get NaN coordinates."""
    p = np.asarray(points_cam, np.float64)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(z > 0, 1.0 / z, np.nan)
    uv = np.stack([intr.fx * p[:, 0] * inv + intr.cx, intr.fy * p[:, 1] * inv + intr.cy], axis=1)
    return uv, z


def pixel_rays(uv: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Unit viewing rays ``(N, 3)`` in the camera frame through image points ``(N, 2)``."""
    uv = np.asarray(uv, np.float64)
    d = np.stack([(uv[:, 0] - intr.cx) / intr.fx, (uv[:, 1] - intr.cy) / intr.fy,
                  np.ones(len(uv))], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def backproject(depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Camera-frame points ``(H, W, 3)`` of every pixel (zero where depth is 0)."""
    h, w = depth.shape
    z = depth.astype(np.float64)
    u = np.arange(w, dtype=np.float64)[None, :]
    v = np.arange(h, dtype=np.float64)[:, None]
    return np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], axis=-1)


# --------------------------------------------------------------------------- the scan


@dataclass(frozen=True, eq=False)
class RangeScan:
    """One range scan: a depth image from one pinhole camera and what goes with it.

    depth: (H, W) float32 metres along the optical axis, 0 = no reading. NaN/inf and
        negative values are rejected (convert them to 0 first).
    intrinsics: the pinhole camera (:class:`Intrinsics`).
    pose: 4x4 float64 camera-to-world (rigid).
    colour: optional (H, W, 3) uint8 sRGB.
    normals: optional (H, W, 3) float32 unit normals in the camera frame, facing the
        camera; None: :attr:`normal_map` estimates them from the depth.
    mask: optional (H, W) bool; a pixel is used only where ``mask & (depth > 0)``.
    name: a label for messages ("front", "bun000.ply", ...).
    """

    depth: np.ndarray
    intrinsics: Intrinsics
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    colour: np.ndarray | None = None
    normals: np.ndarray | None = None
    mask: np.ndarray | None = None
    name: str = "scan"

    def __post_init__(self):
        what = f"scan {self.name!r}"
        d = np.asarray(self.depth)
        if d.ndim != 2 or d.shape[0] < 2 or d.shape[1] < 2:
            raise ScanError(f"{what}: depth must be an (H, W) image, got shape {d.shape}")
        if not (np.issubdtype(d.dtype, np.floating) or np.issubdtype(d.dtype, np.integer)):
            raise ScanError(f"{what}: depth must be numeric, got dtype {d.dtype}")
        d = d.astype(np.float32)
        bad = ~np.isfinite(d)
        if np.any(bad):
            r, c = np.argwhere(bad)[0]
            raise ScanError(f"{what}: depth has {int(bad.sum())} non-finite pixels (first at "
                            f"row {r}, column {c}: {d[r, c]}); use 0 for 'no reading'")
        if np.any(d < 0):
            r, c = np.argwhere(d < 0)[0]
            raise ScanError(f"{what}: depth has {int((d < 0).sum())} negative pixels (first at "
                            f"row {r}, column {c}: {d[r, c]:.4g} m)")
        if not isinstance(self.intrinsics, Intrinsics):
            raise ScanError(f"{what}: intrinsics must be a capture.scan.Intrinsics, got "
                            f"{type(self.intrinsics).__name__}")
        object.__setattr__(self, "depth", _frozen(d))
        object.__setattr__(self, "pose", _frozen(check_pose(self.pose, f"{what}: pose")))
        h, w = d.shape
        if self.colour is not None:
            c = np.asarray(self.colour)
            if c.shape != (h, w, 3):
                raise ScanError(f"{what}: colour must be ({h}, {w}, 3), got {c.shape}")
            object.__setattr__(self, "colour", _frozen(c.astype(np.uint8)))
        if self.normals is not None:
            n = np.asarray(self.normals, np.float32)
            if n.shape != (h, w, 3):
                raise ScanError(f"{what}: normals must be ({h}, {w}, 3), got {n.shape}")
            if not np.all(np.isfinite(n)):
                raise ScanError(f"{what}: normals have {int((~np.isfinite(n)).sum())} non-finite entries")
            object.__setattr__(self, "normals", _frozen(n))
        if self.mask is not None:
            m = np.asarray(self.mask)
            if m.shape != (h, w):
                raise ScanError(f"{what}: mask must be ({h}, {w}), got {m.shape}")
            object.__setattr__(self, "mask", _frozen(m.astype(bool)))

    # -- basic views

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth.shape

    @cached_property
    def valid(self) -> np.ndarray:
        """(H, W) bool: pixels with a reading that the mask keeps (the silhouette)."""
        v = self.depth > 0
        return v & self.mask if self.mask is not None else v

    @property
    def valid_count(self) -> int:
        return int(np.count_nonzero(self.valid))

    @cached_property
    def pixel_index(self) -> np.ndarray:
        """Flat indices ``(N,)`` (row * W + column) of the valid pixels, row-major."""
        return np.flatnonzero(self.valid.ravel())

    def points(self, frame: str = "world") -> np.ndarray:
        """``(N, 3)`` float64 points of the valid pixels (order of :attr:`pixel_index`), in
        the ``"world"`` or ``"camera"`` frame."""
        p = backproject(self.depth, self.intrinsics).reshape(-1, 3)[self.pixel_index]
        if frame == "camera":
            return p
        if frame == "world":
            return transform_points(self.pose, p)
        raise ScanError(f"points: frame must be 'world' or 'camera', got {frame!r}")

    @cached_property
    def normal_map(self) -> np.ndarray:
        """(H, W, 3) float32 camera-frame unit normals facing the camera (zero where
        invalid): the given ``normals``, else :func:`depth_normals`."""
        if self.normals is not None:
            return np.where(self.valid[..., None], self.normals, 0.0).astype(np.float32)
        return depth_normals(self.depth, self.intrinsics, self.valid)

    def camera_normals(self) -> np.ndarray:
        """``(N, 3)`` camera-frame normals of the valid pixels."""
        return self.normal_map.reshape(-1, 3)[self.pixel_index].astype(np.float64)

    def with_pose(self, pose) -> RangeScan:
        return replace(self, pose=np.asarray(pose, np.float64))

    def with_mask(self, mask) -> RangeScan:
        """This scan with ``mask`` applied: depth zeroed outside it as well."""
        m = np.asarray(mask, bool)
        if m.shape != self.shape:
            raise ScanError(f"scan {self.name!r}: mask must be {self.shape}, got {m.shape}")
        keep = m & self.valid
        return replace(self, depth=np.where(keep, self.depth, 0).astype(np.float32), mask=keep)

    def project_world(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Image coordinates ``(N, 2)`` and camera depths ``(N,)`` of world points."""
        return project(transform_points(rigid_inverse(self.pose), points_world), self.intrinsics)

    @classmethod
    def from_points(cls, points_world: np.ndarray, intrinsics: Intrinsics, pose, shape: tuple[int, int],
                    fill_px: int = 1, normals_world: np.ndarray | None = None,
                    name: str = "scan") -> RangeScan:
        """A range scan made by splatting points into a camera (z-buffer, nearest pixel),
        with holes of up to ``fill_px`` pixels closed (see :func:`splat`). Optional
        per-point ``normals_world`` (N, 3) go with the points (else normals come from the
        depth image); see :func:`point_normals`."""
        pose = check_pose(pose, f"scan {name!r}: pose")
        p = np.asarray(points_world, np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
            raise ScanError(f"scan {name!r}: points must be (N >= 1, 3), got {p.shape}")
        p_cam = transform_points(rigid_inverse(pose), p)
        depth, index = splat(p_cam, intrinsics, shape, fill_px=fill_px)
        normals = None
        if normals_world is not None:
            n = np.asarray(normals_world, np.float64)
            if n.shape != p.shape:
                raise ScanError(f"scan {name!r}: normals {n.shape} must match points {p.shape}")
            n_cam = n @ pose[:3, :3]
            n_cam *= np.where(np.sum(n_cam * p_cam, axis=1) > 0, -1.0, 1.0)[:, None]
            normals = np.where((index >= 0)[..., None], n_cam[np.maximum(index, 0)], 0.0)
        return cls(depth=depth, intrinsics=intrinsics, pose=pose, normals=normals, name=name)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True, order="C")
    a.flags.writeable = False
    return a


# --------------------------------------------------------------------------- image ops


def depth_normals(depth: np.ndarray, intr: Intrinsics, valid: np.ndarray | None = None,
                  jump_px: float = 8.0) -> np.ndarray:
    """Camera-frame unit normals ``(H, W, 3)`` from a depth image by central differences
    (one-sided where a neighbour is missing or across a depth jump of more than
    ``jump_px`` pixel footprints), oriented toward the camera; zero where undefined."""
    valid = depth > 0 if valid is None else valid
    p = backproject(np.where(valid, depth, 0), intr)
    z = p[..., 2]
    tol = jump_px * z / min(intr.fx, intr.fy)

    def diff(axis: int) -> np.ndarray:
        fwd = np.zeros_like(p)
        bwd = np.zeros_like(p)
        ok_f = np.zeros(z.shape, bool)
        ok_b = np.zeros(z.shape, bool)
        sl_a = [slice(None)] * 2
        sl_b = [slice(None)] * 2
        sl_a[axis], sl_b[axis] = slice(0, -1), slice(1, None)
        sa, sb = tuple(sl_a), tuple(sl_b)
        fwd[sa] = p[sb] - p[sa]
        ok_f[sa] = valid[sb] & valid[sa] & (np.abs(z[sb] - z[sa]) < tol[sa])
        bwd[sb] = p[sb] - p[sa]
        ok_b[sb] = valid[sb] & valid[sa] & (np.abs(z[sb] - z[sa]) < tol[sb])
        n = ok_f.astype(np.float64) + ok_b
        d = (fwd * ok_f[..., None] + bwd * ok_b[..., None]) / np.maximum(n, 1)[..., None]
        return d, n > 0

    du, okx = diff(1)
    dv, oky = diff(0)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    good = valid & okx & oky & (norm[..., 0] > 0)
    n = np.where(good[..., None], n / np.where(norm > 0, norm, 1.0), 0.0)
    flip = np.sum(n * p, axis=-1) > 0
    n[flip] *= -1.0
    return n.astype(np.float32)


def splat(points_cam: np.ndarray, intr: Intrinsics, shape: tuple[int, int],
          fill_px: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffer camera-frame points into an image: ``(depth (H, W) float32, index (H, W)
    int64)``, index = the point seen in each pixel (-1 none). Each point lands on its
    nearest pixel; the nearest point wins. ``fill_px > 0`` closes holes up to about
    ``2 fill_px`` pixels wide (morphological closing of the coverage), filling each with
    the depth and index of the nearest covered pixel; the outline is not grown."""
    h, w = shape
    uv, z = project(points_cam, intr)
    col = np.rint(uv[:, 0])
    row = np.rint(uv[:, 1])
    ok = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    idx = np.flatnonzero(ok)
    index = np.full((h, w), -1, np.int64)
    if len(idx) == 0:
        return np.zeros((h, w), np.float32), index
    r_i = row[ok].astype(np.int64)
    c_i = col[ok].astype(np.int64)
    # Work in the bounding box of the projected points (plus room for the closing).
    pad = fill_px + 1
    r0, r1 = max(int(r_i.min()) - pad, 0), min(int(r_i.max()) + pad + 1, h)
    c0, c1 = max(int(c_i.min()) - pad, 0), min(int(c_i.max()) + pad + 1, w)
    bw = c1 - c0
    flat = (r_i - r0) * bw + (c_i - c0)
    order = np.lexsort((z[ok], flat))
    flat_s = flat[order]
    first = np.ones(len(flat_s), bool)
    first[1:] = flat_s[1:] != flat_s[:-1]
    win = order[first]
    box = np.full((r1 - r0) * bw, -1, np.int64)
    box[flat[win]] = idx[win]
    box = box.reshape(r1 - r0, bw)
    if fill_px > 0:
        covered = box >= 0
        st = ndimage.generate_binary_structure(2, 2)
        closed = ndimage.binary_closing(covered, st, iterations=fill_px, border_value=0) | covered
        holes = closed & ~covered
        if np.any(holes):
            _, (ri, ci) = ndimage.distance_transform_edt(~covered, return_indices=True)
            box = np.where(holes, box[ri, ci], box)
    index[r0:r1, c0:c1] = box
    depth = np.where(index >= 0, z[np.maximum(index, 0)], 0.0).astype(np.float32)
    return depth, index


# 4-neighbours decide contour membership; 8-neighbours give the outward direction.
_N4 = ((0, 1), (0, -1), (1, 0), (-1, 0))
_N8 = _N4 + ((1, 1), (1, -1), (-1, 1), (-1, -1))


@dataclass(frozen=True, eq=False)
class Contour:
    """The apparent (occluding) contour of a depth image.

    rows, cols: (M,) int pixel positions; uv: (M, 2) float their image coordinates;
    normal: (M, 2) unit outward directions in (u, v) (from the surface toward the
    background or the farther surface); depth: (M,) metres."""

    rows: np.ndarray
    cols: np.ndarray
    uv: np.ndarray
    normal: np.ndarray
    depth: np.ndarray

    def __len__(self) -> int:
        return len(self.rows)


def _shifted(a: np.ndarray, dr: int, dc: int, fill) -> np.ndarray:
    """``out[r, c] = a[r + dr, c + dc]`` with ``fill`` outside the image."""
    out = np.full_like(a, fill)
    h, w = a.shape
    rs = slice(max(0, -dr), min(h, h - dr))
    cs = slice(max(0, -dc), min(w, w - dc))
    rs2 = slice(max(0, dr), min(h, h + dr))
    cs2 = slice(max(0, dc), min(w, w + dc))
    out[rs, cs] = a[rs2, cs2]
    return out


def silhouette(depth: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool: pixels with a depth reading (and inside ``mask``)."""
    v = np.asarray(depth) > 0
    return v & mask if mask is not None else v


def apparent_contour(depth: np.ndarray, intr: Intrinsics, valid: np.ndarray | None = None,
                     jump_px: float = 8.0, smooth_px: float = 1.0) -> Contour:
    """Occluding-contour pixels of a depth image.

    A valid pixel is on the contour when one of its 4-neighbours is background (no
    reading) or lies farther by more than ``jump_px`` pixel footprints (``jump_px * z / f``
    metres): the near side of a depth discontinuity. The far side of a jump is not an
    occluding contour and is not returned, nor is the image border (a silhouette cut off
    by the field of view says nothing about the object's outline). The outward
    direction averages the directions toward such "far" 8-neighbours, smoothed by a
    Gaussian of ``smooth_px``; pixels where it cancels out (one-pixel-thin spurs) are
    dropped."""
    valid = np.asarray(depth) > 0 if valid is None else np.asarray(valid, bool)
    rows_any = np.flatnonzero(valid.any(axis=1))
    if len(rows_any) == 0:
        empty = np.zeros(0, np.int64)
        return Contour(rows=empty, cols=empty, uv=np.zeros((0, 2)), normal=np.zeros((0, 2)),
                       depth=np.zeros(0))
    # Work on the bounding box of the valid pixels plus a margin (the result is the same).
    h_img, w_img = valid.shape
    cols_any = np.flatnonzero(valid.any(axis=0))
    pad = int(np.ceil(3 * smooth_px)) + 2
    r0, r1 = max(rows_any[0] - pad, 0), min(rows_any[-1] + pad + 1, valid.shape[0])
    c0, c1 = max(cols_any[0] - pad, 0), min(cols_any[-1] + pad + 1, valid.shape[1])
    valid = valid[r0:r1, c0:c1]
    z = np.where(valid, np.asarray(depth)[r0:r1, c0:c1], 0).astype(np.float64)
    tol = jump_px * z / min(intr.fx, intr.fy)
    on = np.zeros(z.shape, bool)
    nu = np.zeros(z.shape)
    nv = np.zeros(z.shape)
    rr = np.arange(r0, r1)
    cc = np.arange(c0, c1)
    for k, (dr, dc) in enumerate(_N8):
        vn = _shifted(valid, dr, dc, False)
        zn = _shifted(z, dr, dc, 0.0)
        in_img = ((rr + dr >= 0) & (rr + dr < h_img))[:, None] & ((cc + dc >= 0) & (cc + dc < w_img))[None, :]
        far = valid & in_img & (~vn | (zn - z > tol))
        if k < 4:
            on |= far
        s = 1.0 / np.hypot(dr, dc)
        nu += far * (dc * s)
        nv += far * (dr * s)
    if smooth_px > 0:
        nu = ndimage.gaussian_filter(nu, smooth_px, mode="constant")
        nv = ndimage.gaussian_filter(nv, smooth_px, mode="constant")
    rows, cols = np.nonzero(on)
    n = np.stack([nu[rows, cols], nv[rows, cols]], axis=1)
    norm = np.linalg.norm(n, axis=1)
    keep = norm > 1e-3
    rows, cols, n, norm = rows[keep], cols[keep], n[keep], norm[keep]
    zc = z[rows, cols]
    rows, cols = rows + r0, cols + c0
    uv = np.stack([cols, rows], axis=1).astype(np.float64)
    return Contour(rows=rows, cols=cols, uv=uv, normal=n / norm[:, None], depth=zc)


# --------------------------------------------------------------------------- synthesis


def raycast_scan(vertices: np.ndarray, faces: np.ndarray, intrinsics: Intrinsics, pose,
                 shape: tuple[int, int], name: str = "scan",
                 with_ids: bool = False) -> RangeScan | tuple[RangeScan, np.ndarray]:
    """Ray-cast a triangle mesh (world frame) into a noise-free range scan with Open3D's
    CPU ``RaycastingScene``: depth along the optical axis and camera-facing normals of the
    hit triangles. Overlapping closed meshes may be passed together: the first hit is
    their union's surface. ``with_ids`` also returns the (H, W) hit triangle index
    (-1 = no hit)."""
    import open3d as o3d

    pose = check_pose(pose, f"scan {name!r}: pose")
    h, w = shape
    v = np.ascontiguousarray(vertices, np.float32)
    f = np.ascontiguousarray(faces, np.uint32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    d_cam = np.stack([(uu - intrinsics.cx) / intrinsics.fx, (vv - intrinsics.cy) / intrinsics.fy,
                      np.ones_like(uu)], axis=-1)
    d_world = d_cam @ pose[:3, :3].T
    origin = np.broadcast_to(pose[:3, 3], d_world.shape)
    rays = np.concatenate([origin, d_world], axis=-1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy()  # in units of the (unnormalised) direction = depth along z
    hit = np.isfinite(t)
    depth = np.where(hit, t, 0).astype(np.float32)
    n_world = ans["primitive_normals"].numpy().astype(np.float64)
    n_cam = n_world @ pose[:3, :3]
    flip = np.sum(n_cam * d_cam, axis=-1) > 0
    n_cam[flip] *= -1
    n_cam[~hit] = 0
    scan = RangeScan(depth=depth, intrinsics=intrinsics, pose=pose, normals=n_cam.astype(np.float32),
                     name=name)
    if with_ids:
        ids = ans["primitive_ids"].numpy().astype(np.int64)
        ids[~hit] = -1
        return scan, ids
    return scan


def scanner_side(points: np.ndarray, axis=(0.0, 0.0, 1.0)) -> int:
    """Which way along ``axis`` a range scanner looked at a single-view point list: +1
    when it stood on the +axis side (so it looked along -axis), -1 otherwise.

    A range scan covers the part of the object facing the scanner, so the scanned
    surface bulges toward it: points in the middle of the scan (in the plane across
    ``axis``) lie closer to the scanner than points on its rim. The test compares their
    mean coordinates along ``axis`` (innermost 20 % against outermost 10 % by distance
    from the centroid across the axis). Raises ScanError when the difference is under
    1 % of the scan's extent (a flat scan says nothing)."""
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 10:
        raise ScanError(f"scanner_side: need (N >= 10, 3) points, got {p.shape}")
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    h = p @ a
    across = p - np.outer(h, a)
    r = np.linalg.norm(across - across.mean(axis=0), axis=1)
    inner = h[r <= np.quantile(r, 0.2)].mean()
    outer = h[r >= np.quantile(r, 0.9)].mean()
    extent = float(np.ptp(across, axis=0).max())
    if abs(inner - outer) < 0.01 * extent:
        raise ScanError(f"scanner_side: the scan is flat along {a.tolist()} (middle {inner:.4g} vs "
                        f"rim {outer:.4g} over an extent of {extent:.4g}): cannot tell the view side")
    return 1 if inner > outer else -1


def synthesise_camera(points: np.ndarray, view_direction, pixel_size: float, distance: float,
                      margin: float = 0.5,
                      up=(0.0, 1.0, 0.0)) -> tuple[Intrinsics, np.ndarray, tuple[int, int]]:
    """A pinhole camera for a range scan given as a point list (in its own frame): it
    stands ``distance`` metres from the points' centroid, looks along
    ``view_direction`` with image y along ``-up``, has pixels of ``pixel_size`` metres
    at the centroid's depth, and an image that covers the points' projection plus
    ``margin`` of its size on every side (room for other scans projected into it).
    Returns (intrinsics, camera-to-frame pose, (H, W))."""
    p = np.asarray(points, np.float64)
    d = np.asarray(view_direction, np.float64)
    d = d / np.linalg.norm(d)
    if not (pixel_size > 0 and distance > 0):
        raise ScanError(f"synthesise_camera: pixel_size {pixel_size} and distance {distance} must be > 0")
    c = p.mean(axis=0)
    pose = look_at(c - distance * d, c, up)
    f = distance / pixel_size
    pc = transform_points(rigid_inverse(pose), p)
    x = pc[:, 0] / pc[:, 2] * f
    y = pc[:, 1] / pc[:, 2] * f
    lo = np.array([x.min(), y.min()])
    hi = np.array([x.max(), y.max()])
    size = hi - lo
    lo, hi = lo - margin * size, hi + margin * size
    w, h = int(np.ceil(hi[0] - lo[0])) + 1, int(np.ceil(hi[1] - lo[1])) + 1
    return Intrinsics(f, f, -lo[0], -lo[1]), pose, (h, w)


def point_normals(points: np.ndarray, viewpoint, neighbours: int = 24) -> np.ndarray:
    """Unit normals ``(N, 3)`` of a point list by PCA of its ``neighbours`` nearest points
    (Open3D), each turned toward ``viewpoint`` (the scanner's position)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(neighbours))
    pc.orient_normals_towards_camera_location(np.asarray(viewpoint, np.float64))
    return np.asarray(pc.normals)
