"""Voxelisation by depth carving.

Six orthographic depth images of the mesh, two per axis (looking along +a and along -a),
are rasterised by a vectorised scan converter that samples every pixel centre of every
triangle at once; one pass per axis gives both images (nearest and farthest hit) and
which side of the surface each hit saw. Pixels whose first hit is the *inside* of the
surface (a back face: the ray entered through a hole) and small enclosed pixels with
no hit at all (a hole seen straight through) are filled from the nearest valid pixel.
A voxel is kept when its column along every axis lies within that axis' two depths.
The same scan conversion accumulates each ray's winding number (+1 entering, -1
leaving the surface): a voxel that two of the three axes put outside is carved too,
which opens concavities no axis looks into (thighs pressed together, an arm against
the torso); a hole spoils the count only along the rays through it. The largest
6-connected component is kept and its cavities are filled, so the volume is
watertight and connected whatever the mesh topology (holes, several components,
interior parts such as eyes and teeth).

Grid convention: voxel ``(i, j, k)`` has its centre at ``origin + (ijk + 0.5) * size``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy import ndimage


class VoxelError(ValueError):
    """The mesh cannot be voxelised (empty, degenerate, or far too large a grid)."""


@dataclass(frozen=True)
class VoxelSettings:
    """Settings of :func:`voxelize`.

    voxel_size: edge of a cubic voxel in metres; None derives it from
        ``cells_along_height``.
    cells_along_height: cells along the mesh's largest extent (its height, for a
        standing body in A-pose) when ``voxel_size`` is None (default 192: 8.7 mm on a
        1.67 m body).
    max_hole_area: largest enclosed no-hit region of a depth image (in square metres)
        filled as a hole seen straight through the mesh (default 0.0025 = 5 cm x 5 cm).
    padding: empty cells kept around the mesh on every side.
    winding_vote: also carve what two of the three axes' winding numbers put outside
        (resolves concavities that no axis looks into; skipped when the surface's
        orientation is not consistent or the vote would remove over 30 %).
    max_cells: refuse grids with more cells than this (memory guard).
    """

    voxel_size: float | None = None
    cells_along_height: int = 192
    max_hole_area: float = 0.0025
    padding: int = 2
    max_cells: int = 64_000_000
    winding_vote: bool = True

    def __post_init__(self):
        if self.voxel_size is not None and not (np.isfinite(self.voxel_size) and self.voxel_size > 0):
            raise VoxelError(f"voxel_size must be a positive number of metres, got {self.voxel_size!r}")
        if self.cells_along_height < 8:
            raise VoxelError(f"cells_along_height must be at least 8, got {self.cells_along_height}")
        if self.padding < 1:
            raise VoxelError(f"padding must be at least 1 cell, got {self.padding}")


@dataclass(frozen=True, eq=False)
class DepthImages:
    """The two depth images along one axis: nearest and farthest hit per pixel
    (in model coordinates along the axis), after hole filling."""

    axis: int
    near: np.ndarray            # (nb, nc) float64, +inf where no hit
    far: np.ndarray             # (nb, nc) float64, -inf where no hit
    hit: np.ndarray             # (nb, nc) bool
    filled: int                 # pixels filled as holes (both images together)
    facing: bool = True         # the surface's orientation was trusted
    inside: np.ndarray | None = None    # (n_a, n_b, n_c) winding number > 0 at voxel centres
    surface: np.ndarray | None = None   # (n_a, n_b, n_c) voxels a ray crossed the surface in


@dataclass(frozen=True, eq=False)
class VoxelGrid:
    """A solid voxel volume.

    solid: (nx, ny, nz) bool, True inside.
    origin: (3,) corner of cell (0, 0, 0), metres.
    size: cell edge, metres.
    stats: what carving did (filled pixels, dropped components, ...).
    """

    solid: np.ndarray
    origin: np.ndarray
    size: float
    stats: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(s) for s in self.solid.shape)

    @property
    def count(self) -> int:
        return int(np.count_nonzero(self.solid))

    def centres(self, index: np.ndarray) -> np.ndarray:
        """Centres (N, 3) of voxel indices (N, 3)."""
        return self.origin + (np.asarray(index, np.float64) + 0.5) * self.size

    def index_of(self, points: np.ndarray) -> np.ndarray:
        """Voxel index (N, 3) int64 containing each point, clipped into the grid."""
        idx = np.floor((np.asarray(points, np.float64) - self.origin) / self.size).astype(np.int64)
        return np.clip(idx, 0, np.asarray(self.shape) - 1)

    @cached_property
    def distance(self) -> np.ndarray:
        """(nx, ny, nz) float32: distance in metres from each inside voxel centre to the
        nearest outside voxel centre (0 outside)."""
        d = ndimage.distance_transform_edt(self.solid).astype(np.float32)
        d *= np.float32(self.size)
        return d

    @cached_property
    def solid_index(self) -> np.ndarray:
        """(N, 3) int64 indices of the inside voxels, C order."""
        return np.argwhere(self.solid)

    def volume(self) -> float:
        return self.count * self.size ** 3


# --------------------------------------------------------------------------- rasteriser


#: Sample points sit this far (in pixels) off the pixel centres, an irrational-ish
#: offset so that no vertex or edge of a mesh on a regular lattice (a box model) passes
#: exactly through one: every ray then crosses a closed surface a well-defined number
#: of times.
_JITTER = (1.41421356e-4, 1.73205081e-4)


def rasterize_axis(vertices: np.ndarray, faces: np.ndarray, axis: int, origin: np.ndarray,
                   size: float, shape: tuple[int, int, int], chunk: int = 4_000_000,
                   winding: bool = False):
    """Orthographic scan conversion along ``axis`` at the pixel centres of the grid's
    columns. Returns (near, far, near_front, far_front, hit) images of shape
    (n_b, n_c) with (b, c) the other two axes in cyclic order (axis+1, axis+2), and
    with ``winding`` also the (n_a, n_b, n_c) int32 winding number of every voxel
    centre along the rays (each crossing of a surface facing -a adds 1, of one facing
    +a subtracts 1; > 0 inside a closed, outward-oriented surface).

    near/far: smallest/largest depth (coordinate along ``axis``) of any triangle
    covering the pixel centre; *_front: whether that hit faces the camera looking from
    -inf (near) / +inf (far), i.e. the ray met the outside of a consistently oriented
    surface.
    """
    a, b, c = axis, (axis + 1) % 3, (axis + 2) % 3
    nb, nc = shape[b], shape[c]
    v = np.asarray(vertices, np.float64)
    tri = v[faces]                                          # (F, 3, 3)
    pb = (tri[:, :, b] - origin[b]) / size - 0.5 - _JITTER[0]     # pixel coordinates
    pc = (tri[:, :, c] - origin[c]) / size - 0.5 - _JITTER[1]
    pa = tri[:, :, a]
    # Signed doubled area in the (b, c) plane: the a-component of the face normal.
    e1b, e1c = pb[:, 1] - pb[:, 0], pc[:, 1] - pc[:, 0]
    e2b, e2c = pb[:, 2] - pb[:, 0], pc[:, 2] - pc[:, 0]
    area = e1b * e2c - e1c * e2b
    j0 = np.ceil(pb.min(1) - 1e-9).astype(np.int64)
    j1 = np.floor(pb.max(1) + 1e-9).astype(np.int64)
    k0 = np.ceil(pc.min(1) - 1e-9).astype(np.int64)
    k1 = np.floor(pc.max(1) + 1e-9).astype(np.int64)
    j0, k0 = np.maximum(j0, 0), np.maximum(k0, 0)
    j1, k1 = np.minimum(j1, nb - 1), np.minimum(k1, nc - 1)
    wj, wk = j1 - j0 + 1, k1 - k0 + 1
    ok = (wj > 0) & (wk > 0) & (np.abs(area) > 1e-12)
    tid = np.flatnonzero(ok)
    counts = (wj * wk)[tid]

    near = np.full(nb * nc, np.inf)
    far = np.full(nb * nc, -np.inf)
    near_n = np.zeros(nb * nc)          # face normal a-component at the near hit
    far_n = np.zeros(nb * nc)
    na_cells = shape[a]
    wind = np.zeros((na_cells + 1) * nb * nc, np.int32) if winding else None
    surf = np.zeros(na_cells * nb * nc, bool) if winding else None
    # Chunks of triangles so the candidate arrays stay bounded for huge triangles.
    csum = np.cumsum(counts)
    start = 0
    while start < len(tid):
        base = csum[start - 1] if start else 0
        stop = int(np.searchsorted(csum, base + chunk, side="right"))
        stop = max(stop, start + 1)
        t = tid[start:stop]
        cnt = counts[start:stop]
        rep = np.repeat(np.arange(len(t)), cnt)
        local = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        tt = t[rep]
        jj = j0[tt] + local % wj[tt]
        kk = k0[tt] + local // wj[tt]
        # Barycentric coordinates of the pixel centre.
        db, dc = jj - pb[tt, 0], kk - pc[tt, 0]
        ar = area[tt]
        l1 = (db * e2c[tt] - dc * e2b[tt]) / ar
        l2 = (e1b[tt] * dc - e1c[tt] * db) / ar
        l0 = 1.0 - l1 - l2
        inside = (l0 > 0) & (l1 > 0) & (l2 > 0)
        tt, jj, kk = tt[inside], jj[inside], kk[inside]
        depth = l0[inside] * pa[tt, 0] + l1[inside] * pa[tt, 1] + l2[inside] * pa[tt, 2]
        pix = jj * nc + kk
        na = area[tt]
        np.minimum.at(near, pix, depth)
        np.maximum.at(far, pix, depth)
        win = depth <= near[pix]
        near_n[pix[win]] = na[win]
        win = depth >= far[pix]
        far_n[pix[win]] = na[win]
        if winding:
            ia = np.clip(np.ceil((depth - origin[a]) / size - 0.5), 0, na_cells).astype(np.int64)
            np.add.at(wind, ia * (nb * nc) + pix, np.where(na < 0, 1, -1).astype(np.int32))
            iv = np.clip(np.floor((depth - origin[a]) / size), 0, na_cells - 1).astype(np.int64)
            surf[iv * (nb * nc) + pix] = True
        start = stop
    hit = np.isfinite(near)
    shape2 = (nb, nc)
    out = (near.reshape(shape2), far.reshape(shape2), (near_n < 0).reshape(shape2),
           (far_n > 0).reshape(shape2), hit.reshape(shape2))
    if winding:
        out = out + (np.cumsum(wind.reshape(na_cells + 1, nb, nc)[:na_cells], axis=0, dtype=np.int32),
                     surf.reshape(na_cells, nb, nc))
    return out


def _fill_from_valid(img: np.ndarray, invalid: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """Replace ``invalid`` pixels by the value of the nearest valid hit pixel."""
    valid = hit & ~invalid
    if not invalid.any() or not valid.any():
        return img
    _, (ib, ic) = ndimage.distance_transform_edt(~valid, return_indices=True)
    out = img.copy()
    out[invalid] = img[ib[invalid], ic[invalid]]
    return out


def depth_images(vertices, faces, axis, origin, size, shape, max_hole_pixels: int,
                 use_facing: bool = True, winding: bool = False) -> DepthImages:
    """Both depth images along ``axis``, holes filled (see the module docstring);
    with ``winding`` also the rays' winding numbers and surface voxels."""
    r = rasterize_axis(vertices, faces, axis, origin, size, shape, winding=winding)
    near, far, near_front, far_front, hit = r[:5]
    # Enclosed no-hit regions small enough to be holes seen straight through.
    holes = ndimage.binary_fill_holes(hit) & ~hit
    if holes.any():
        lab, n = ndimage.label(holes)
        area = np.bincount(lab.ravel(), minlength=n + 1)
        small = area <= max_hole_pixels
        small[0] = False
        holes = small[lab]
    else:
        holes = np.zeros_like(hit)
    hit_all = hit | holes
    bad_near = holes.copy()
    bad_far = holes.copy()
    # Facing is trusted only where most hits see the outside (a consistently oriented
    # surface); a polygon soup is carved from its hits alone.
    facing = bool(use_facing and hit.any() and near_front[hit].mean() > 0.6
                  and far_front[hit].mean() > 0.6)
    if facing:
        bad_near |= hit & ~near_front
        bad_far |= hit & ~far_front
    near = _fill_from_valid(np.where(hit, near, 0.0), bad_near, hit)
    far = _fill_from_valid(np.where(hit, far, 0.0), bad_far, hit)
    near = np.where(hit_all, near, np.inf)
    far = np.where(hit_all, far, -np.inf)
    # A filled near must not pass the far (a hole on both sides): keep them ordered.
    swap = hit_all & (near > far)
    near, far = np.where(swap, far, near), np.where(swap, near, far)
    return DepthImages(axis, near, far, hit_all, int(bad_near.sum() + bad_far.sum()), facing,
                       r[5] > 0 if winding else None, r[6] if winding else None)


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    t = np.asarray(vertices, np.float64)[faces]
    t = t - t.reshape(-1, 3).mean(axis=0)
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def voxelize(vertices: np.ndarray, faces: np.ndarray, settings: VoxelSettings = VoxelSettings()
             ) -> VoxelGrid:
    """Carve a solid voxel volume from a triangle mesh (metres); see the module docstring."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
        raise VoxelError(f"vertices: expected (V >= 3, 3) coordinates, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise VoxelError(f"faces: expected (F >= 1, 3) vertex indices, got shape {f.shape}")
    if not np.isfinite(v).all():
        raise VoxelError(f"vertices: {int((~np.isfinite(v)).any(1).sum())} vertices are not finite")
    if f.min() < 0 or f.max() >= len(v):
        raise VoxelError(f"faces refer to vertices outside 0..{len(v) - 1}")
    used = np.unique(f)
    lo, hi = v[used].min(0), v[used].max(0)
    ext = hi - lo
    if ext.max() <= 0:
        raise VoxelError("the mesh has zero extent")
    size = settings.voxel_size or float(max(ext[1], ext.max())) / settings.cells_along_height
    pad = settings.padding
    shape = tuple(int(np.ceil(e / size)) + 1 + 2 * pad for e in ext)
    cells = int(np.prod(shape, dtype=np.int64))
    if cells > settings.max_cells:
        raise VoxelError(f"a {size * 1000:.1f} mm grid over a {ext[0]:.2f} x {ext[1]:.2f} x "
                         f"{ext[2]:.2f} m mesh needs {cells:,} cells (limit {settings.max_cells:,}); "
                         f"use a coarser voxel size")
    # Centre the mesh in the grid.
    origin = (lo + hi) / 2 - np.asarray(shape) * size / 2
    max_hole_pixels = max(1, int(settings.max_hole_area / size ** 2))
    # Facing is meaningful only for a consistently oriented surface; a globally inverted
    # one is flipped, one that is neither (a polygon soup) is carved without it.
    sv = _signed_volume(v, f)
    fw = f if sv >= 0 else f[:, ::-1]
    stats: dict = {"voxel_size": size, "shape": list(shape), "inverted_faces": bool(sv < 0)}
    solid = np.ones(shape, bool)
    filled = 0
    votes = np.zeros(shape, np.uint8)
    surface = np.zeros(shape, bool)
    facing = True
    for axis in range(3):
        img = depth_images(v, fw, axis, origin, size, shape, max_hole_pixels,
                           winding=settings.winding_vote)
        filled += img.filled
        facing &= img.facing
        if settings.winding_vote:
            order = (axis, (axis + 1) % 3, (axis + 2) % 3)
            votes += np.moveaxis(img.inside, (0, 1, 2), order)
            surface |= np.moveaxis(img.surface, (0, 1, 2), order)
        a, b, c = axis, (axis + 1) % 3, (axis + 2) % 3
        centre = origin[a] + (np.arange(shape[a]) + 0.5) * size
        half = size / 2
        inside = ((centre[:, None, None] + half >= img.near[None]) &
                  (centre[:, None, None] - half <= img.far[None]))       # (na, nb, nc)
        inside = np.moveaxis(inside, (0, 1, 2), (a, b, c))
        solid &= inside
    stats["filled_pixels"] = filled
    # Concavities no axis looks into (thighs touching in every view) are carved by the
    # winding numbers: a voxel stays if at least two of the three axes' rays find it
    # inside the surface, or a ray crossed the surface in it (thin parts). A hole
    # spoils the count only along the rays through it, so two votes out of three hold.
    if settings.winding_vote and facing:
        carved = solid.sum()
        voted = solid & ((votes >= 2) | surface)
        kept = voted.sum() / max(carved, 1)
        stats["winding_kept"] = float(kept)
        if kept > 0.7:
            solid = voted
    lab, n = ndimage.label(solid)
    if n == 0:
        raise VoxelError("depth carving left no voxel inside the mesh")
    counts = np.bincount(lab.ravel())
    counts[0] = 0
    keep = int(np.argmax(counts))
    solid = lab == keep
    stats["components_dropped"] = int(n - 1)
    stats["voxels_dropped"] = int(counts.sum() - counts[keep])
    solid = ndimage.binary_fill_holes(solid)
    stats["voxels"] = int(solid.sum())
    return VoxelGrid(solid, origin, float(size), stats)
