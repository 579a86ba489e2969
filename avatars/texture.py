"""Baking vertex colours into a base-colour texture on a UV atlas.

Why: a capture is coloured per vertex (``COLOR_0``), which glTF viewers draw, but the
shaders of Unity-based VRM applications (MToon, Standard: UniVRM and everything built
on it) ignore vertex colours, and UniVRM drops them on import and export
(vrm-c/UniVRM#1413), so a scanned person shows up white there. A texture is read by
every glTF and VRM tool. :func:`bake_vertex_colors` gives the mesh texture
coordinates and an image that shows the same colours.

UV atlas: xatlas (charts cut along creases and seams, parametrised, packed with
padding). Its chart growing costs more than linearly in the mesh size (on 2 cores,
the parametric human of 81K triangles: 20-31 s as one mesh, subdivided to 324K:
125 s, and a 328K-triangle sphere crashed it), so the mesh is cut into spatially
compact pieces of about ``piece_faces`` triangles (consecutive in the Morton order of
the triangle centroids) which xatlas charts separately and packs into the one atlas:
2.1 s at 81K triangles, 4.6 s at 324K (``benchmarks/bench_texture.py``). The cuts
become chart borders like any other.

Rasterising: written here (xatlas rasterises no attributes, and a GL context is not
the avatars package's to take): every texel whose centre lies within one texel of an
atlas triangle takes the colour of the triangle's point nearest to it, blended from
the corner colours by barycentric weights in linear light (glTF interpolates
``COLOR_0`` in linear light, and samplers filter sRGB textures after decoding, so
sampling the texture gives what the vertex colours gave); the rest of the image (the
gutters between charts) takes the colour of the nearest such texel
(``scipy.ndimage.distance_transform_edt``), so bilinear filtering and mipmaps at chart
borders read the chart's own colours. Corners split at a seam keep the normal of the
vertex they came from, so shading shows no seams.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .mesh import SkinnedMesh
from .srgb import linear_to_srgb, srgb_to_linear


class TextureError(ValueError):
    """A texture cannot be baked (no colours to bake, no room in the atlas)."""


@dataclass(frozen=True)
class BakeSettings:
    """Settings of :func:`bake_vertex_colors`.

    size: width and height of the texture in texels (a power of two, 64-8192).
    padding: texels kept between charts in the atlas; None: size / 128 (16 at 2048).
        Mipmaps blend neighbouring charts once a chart's border and the next chart fall
        in one texel of a level: on the parametric human drawn 200 pixels tall (mip
        level ~3 of 2048) with anisotropic filtering, the picture is 4.8 levels (8-bit,
        mean) from a 4x-supersampled drawing of its vertex colours with 4 texels of
        padding, 4.2 with 8, 2.8 with 16, 3.0 with 24 and 3.2 with 32 (coarser charts);
        the vertex colours themselves, aliased, 2.7.
    piece_faces: triangles per piece that xatlas charts on its own (module doc).
    """

    size: int = 2048
    padding: int | None = None
    piece_faces: int = 600

    def __post_init__(self):
        s = self.size
        if not isinstance(s, int) or s < 64 or s > 8192 or s & (s - 1):
            raise TextureError(f"size: expected a power of two from 64 to 8192 texels, got {s!r}")
        if self.padding is not None and not 1 <= self.padding <= 64:
            raise TextureError(f"padding: expected 1-64 texels, got {self.padding!r}")
        if self.piece_faces < 16:
            raise TextureError(f"piece_faces: expected at least 16 triangles, got {self.piece_faces!r}")

    @property
    def padding_texels(self) -> int:
        return self.padding if self.padding is not None else max(2, self.size // 128)


@dataclass(frozen=True)
class BakeReport:
    """What :func:`bake_vertex_colors` made: texture ``size`` (W, H), xatlas ``charts``
    from ``pieces`` pieces, ``utilization`` (share of the atlas the charts cover),
    ``vertices_before``/``vertices_after`` (corners split along chart seams), and the
    ``atlas_s``/``raster_s`` wall times."""

    size: tuple[int, int]
    charts: int
    pieces: int
    utilization: float
    vertices_before: int
    vertices_after: int
    atlas_s: float
    raster_s: float

    def to_json(self) -> dict:
        return {"size": list(self.size), "charts": self.charts, "pieces": self.pieces,
                "utilization": round(self.utilization, 4), "vertices_before": self.vertices_before,
                "vertices_after": self.vertices_after, "atlas_s": round(self.atlas_s, 3),
                "raster_s": round(self.raster_s, 3)}


def _xatlas():
    try:
        import xatlas
    except ImportError:                              # pragma: no cover - a dependency
        raise TextureError("baking a texture needs the xatlas package (pip install xatlas)") from None
    return xatlas


# --------------------------------------------------------------------------- atlas


def _morton_order(points: np.ndarray) -> np.ndarray:
    """Indices sorting ``points`` (N, 3) along a 3D Morton (Z-order) curve."""
    lo = points.min(0)
    span = max(float(np.ptp(points, axis=0).max()), 1e-12)
    q = np.clip(((points - lo) / span * 1023.0).astype(np.uint64), 0, 1023)
    code = np.zeros(len(points), np.uint64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return np.argsort(code, kind="stable")


#: Largest atlas xatlas packs in texels across: a larger texture takes the layout packed
#: at this size, scaled up (texture coordinates are fractions of the image), so its
#: charts and gutters grow with it. Packing is what grows with the size: the 324K-
#: triangle human's atlas took 5.4 s at 2048 and 18.7 s packed at 4096.
PACK_RESOLUTION = 2048


def uv_atlas(vertices: np.ndarray, faces: np.ndarray, settings: BakeSettings = BakeSettings()):
    """Charts and packs the mesh into one UV atlas (module doc).

    Returns ``(source, faces, uv, charts, utilization, pieces)``: per atlas vertex the
    mesh vertex it copies (V',), the triangles (F, 3) over atlas vertices in the order of
    ``faces``, texture coordinates (V', 2) in [0, 1] (u across, v down the image), the
    chart count, the covered share of the atlas and the number of pieces."""
    xatlas = _xatlas()
    v = np.ascontiguousarray(vertices, np.float32)
    f = np.asarray(faces, np.int64)
    order = _morton_order(v[f].mean(axis=1))
    per = settings.piece_faces
    pieces = [order[k:k + per] for k in range(0, len(order), per)]
    atlas = xatlas.Atlas()
    for idx in pieces:
        used, local = np.unique(f[idx], return_inverse=True)
        atlas.add_mesh(v[used], local.reshape(-1, 3).astype(np.uint32))
    chart_options = xatlas.ChartOptions()
    chart_options.max_iterations = 1
    pack = xatlas.PackOptions()
    pack.rotate_charts = False       # 0.5 s less at 81K triangles, the same utilisation
    # Packed at most PACK_RESOLUTION texels across, the layout scaled up to the size.
    resolution = min(settings.size, PACK_RESOLUTION)
    pack.resolution = resolution
    pack.padding = max(1, round(settings.padding_texels * resolution / settings.size))
    atlas.generate(chart_options, pack)
    if atlas.atlas_count != 1:
        raise TextureError(f"the charts did not fit one {settings.size}-texel atlas "
                           f"({atlas.atlas_count} atlases); use a larger size")
    source, uvs = [], []
    base = 0
    new_faces = np.empty_like(f)
    for k, idx in enumerate(pieces):
        used = np.unique(f[idx])
        vmap, local_faces, uv = atlas[k]
        source.append(used[vmap.astype(np.int64)])
        new_faces[idx] = local_faces.astype(np.int64) + base
        uvs.append(uv)
        base += len(vmap)
    source = np.concatenate(source)
    uv = np.concatenate(uvs).astype(np.float64)
    flat = _flat_in_atlas(uv, new_faces)
    if flat.any() and not flat.all():
        # xatlas puts triangles of (nearly) no area at (0, 0), and some of their corners
        # are copies no other triangle uses. Each such triangle gets three corners of its
        # own at the texture coordinates of the atlas vertex nearest its first corner, so
        # it shows the colour of its neighbourhood (a point in the atlas: the rasteriser
        # leaves it out), and vertices nothing uses any more are dropped.
        proper = np.unique(new_faces[~flat])
        _, nn = cKDTree(v[source[proper]]).query(v[source[new_faces[flat, 0]]])
        k = int(flat.sum())
        old_corners = new_faces[flat]
        new_faces[flat] = len(uv) + np.arange(3 * k).reshape(k, 3)
        source = np.concatenate([source, source[old_corners].ravel()])
        uv = np.concatenate([uv, np.repeat(uv[proper[nn]], 3, axis=0)])
        used = np.zeros(len(uv), bool)
        used[new_faces] = True
        renumber = np.cumsum(used) - 1
        new_faces, source, uv = renumber[new_faces], source[used], uv[used]
    return (source, new_faces, uv.astype(np.float32), int(atlas.chart_count),
            float(atlas.utilization), len(pieces))


def _flat_in_atlas(uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) True for the triangles with (nearly) no area in the atlas."""
    t = uv[faces]
    e0, e1 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    return np.abs(e0[:, 0] * e1[:, 1] - e0[:, 1] * e1[:, 0]) < 1e-14


# --------------------------------------------------------------------------- raster


#: 16-bit linear level -> 8-bit sRGB (the encoding of a whole image at once, exact to
#: well under half a level).
_SRGB8 = np.round(linear_to_srgb(np.arange(65536) / 65535.0) * 255).astype(np.uint8)


def _encode_srgb8(linear: np.ndarray) -> np.ndarray:
    return _SRGB8[np.round(np.clip(linear, 0.0, 1.0) * 65535).astype(np.uint16)]


#: Barycentric weight down to which a texel just outside a triangle takes the
#: triangle's colour extended linearly (rather than the colour of its nearest point).
EXTEND = 0.5

#: Texel candidates handled at once by the rasteriser (bounds its temporaries).
CANDIDATES = 1 << 21


def rasterize_colors(uv: np.ndarray, faces: np.ndarray, colors: np.ndarray, width: int, height: int,
                     reach: float = 1.0):
    """Colours (V, C) blended over the atlas triangles into a (H, W, C) float32 image.

    A texel whose centre lies in a triangle takes the barycentric blend there. A texel
    no triangle holds but within ``reach`` texels of a triangle's edges (measured to the
    edge lines: the triangle grown by ``reach``) takes the blend at the triangle's
    nearest point (barycentric weights clamped), so bilinear lookups inside a chart
    near its border read the chart's colours. Triangles of zero area in the atlas (what
    xatlas makes of degenerate ones) are left out. Returns the image and the (H, W)
    mask of the texels set.

    Triangles are processed in groups of equal bounding-box size, each group as one
    (T, rows, columns) array of texel centres."""
    uv = np.asarray(uv, np.float64)
    f = np.asarray(faces, np.int64)
    colors = np.asarray(colors, np.float64)
    px = uv * [width, height]                          # texel units; centres at k + 0.5
    corners = px[f]                                    # (F, 3, 2)
    # Edge k is opposite corner k; s_k = n_k . (p - start_k) is the signed distance to
    # its line, positive towards corner k, and w_k = s_k / h_k the barycentric weight.
    start = corners[:, [1, 2, 0]]
    edge = corners[:, [2, 0, 1]] - start
    normal = np.stack([-edge[..., 1], edge[..., 0]], -1)
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
    h = np.einsum("fkc,fkc->fk", normal, corners - start)
    normal *= np.sign(h)[..., None]                     # towards corner k
    h = np.abs(h)
    keep = h.min(1) > 1e-6
    f, corners, start, normal, h = f[keep], corners[keep], start[keep], normal[keep], h[keep]
    a, b = normal[..., 0], normal[..., 1]               # s_k = a_k x + b_k y + c_k
    c = -np.einsum("fkc,fkc->fk", normal, start)
    lim = [width - 1, height - 1]
    lo = np.clip(np.floor(corners.min(1) - reach - 0.5), 0, lim).astype(np.int64)
    hi = np.clip(np.ceil(corners.max(1) + reach - 0.5), 0, lim).astype(np.int64)
    dims = hi - lo + 1
    state = np.zeros(width * height, np.int8)          # 0 unset, 1 near a triangle, 2 inside one
    image = np.zeros((width * height, colors.shape[1]), np.float32)
    key = dims[:, 0] * (height + 1) + dims[:, 1]
    order = np.argsort(key, kind="stable")
    bounds = np.flatnonzero(np.diff(key[order])) + 1
    groups = []
    for group in np.split(order, bounds):
        per = max(1, CANDIDATES // int(dims[group[0]].prod()))    # bounded temporaries
        groups.extend(group[k:k + per] for k in range(0, len(group), per))

    def hits(group):
        # Texels near the group's triangles, their blended colours and whether inside.
        nx, ny = dims[group[0]]
        X = (lo[group, 0, None] + np.arange(nx))[:, None, :] + 0.5       # (T, 1, nx)
        Y = (lo[group, 1, None] + np.arange(ny))[:, :, None] + 0.5       # (T, ny, 1)
        s = (a[group, None, None, :] * X[..., None] + b[group, None, None, :] * Y[..., None]
             + c[group, None, None, :])                                  # (T, ny, nx, 3)
        score = s.min(-1)
        near = score >= -reach
        if not near.any():
            return None
        t_idx, yy, xx = np.nonzero(near)
        w = s[near] / h[group[t_idx]]                                    # (N, 3)
        texel = (lo[group[t_idx], 1] + yy) * width + lo[group[t_idx], 0] + xx
        inside = score[near] >= 0
        # Outside: extended linearly (what a bilinear lookup just inside the edge needs),
        # unless that reaches far past a corner of a thin triangle: then the nearest point.
        far = ~inside & (w.min(1) < -EXTEND)
        wf = np.clip(w[far], 0.0, None)
        w[far] = wf / wf.sum(1, keepdims=True)
        value = np.einsum("nk,nkc->nc", w, colors[f[group[t_idx]]]).astype(np.float32)
        return texel, inside, value

    # The groups are computed on threads (numpy's loops release the GIL) and written in
    # their order, so the image is the same for any thread count: a texel inside
    # triangles takes the last one's blend, one only near triangles the last of those.
    with ThreadPoolExecutor(max(1, min(4, os.cpu_count() or 1))) as pool:
        for got in pool.map(hits, groups):
            if got is None:
                continue
            texel, inside, value = got
            ring = ~inside & (state[texel] < 2)
            for sel, level in ((ring, 1), (inside, 2)):
                image[texel[sel]] = value[sel]
                state[texel[sel]] = level
    mask = (state > 0).reshape(height, width)
    return image.reshape(height, width, -1), mask


def fill_gutters(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``image`` (H, W, C) with every texel outside ``mask`` given the value of the
    nearest texel inside it."""
    if mask.all():
        return image
    if not mask.any():
        raise TextureError("the atlas covers no texel")
    iy, ix = ndimage.distance_transform_edt(~mask, return_distances=False, return_indices=True)
    return image[iy, ix]


def sample_bilinear(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Linear-light colours (N, C) of a uint8 sRGB ``texture`` (H, W, C) at texture
    coordinates ``uv`` (N, 2), read as a GL sampler reads the base level: bilinear
    between texel centres, clamped at the border (alpha is not decoded)."""
    tex = texture.astype(np.float64) / 255.0
    tex[..., :3] = srgb_to_linear(tex[..., :3])
    h, w = tex.shape[:2]
    uv = np.asarray(uv, np.float64)
    x, y = uv[:, 0] * w - 0.5, uv[:, 1] * h - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]

    def at(yy, xx):
        return tex[np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)]

    return ((1 - fx) * (1 - fy) * at(y0, x0) + fx * (1 - fy) * at(y0, x0 + 1)
            + (1 - fx) * fy * at(y0 + 1, x0) + fx * fy * at(y0 + 1, x0 + 1))


def surface_points(mesh: SkinnedMesh, points: int, seed: int = 0):
    """``points`` random points spread over the surface by area: their triangles (N,),
    barycentric weights (N, 3) and positions (N, 3) in metres."""
    rng = np.random.default_rng(seed)
    f = mesh.faces.astype(np.int64)
    tri = mesh.vertices[f].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(len(area), points, p=area / area.sum())
    bary = rng.dirichlet([1.0, 1.0, 1.0], points)
    return face, bary, np.einsum("nk,nkc->nc", bary, tri[face])


def surface_colors(mesh: SkinnedMesh, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Linear RGB (N, 3) that a glTF viewer shows at points of the mesh (triangles (N,),
    barycentric weights (N, 3)): the texture read at the points' texture coordinates
    (bilinear, base level), times the vertex colours blended in linear light; white
    where the mesh has neither."""
    f = mesh.faces.astype(np.int64)[face]
    out = np.ones((len(face), 3))
    if mesh.colors is not None:
        out *= np.einsum("nk,nkc->nc", bary, srgb_to_linear(mesh.colors[:, :3] / 255.0)[f])
    if mesh.texture is not None:
        uv = np.einsum("nk,nkc->nc", bary, mesh.uv[f].astype(np.float64))
        out *= sample_bilinear(mesh.texture, uv)[:, :3]
    return out


def srgb8(linear: np.ndarray) -> np.ndarray:
    """Linear RGB in [0, 1] as (unrounded) 8-bit sRGB levels."""
    return linear_to_srgb(linear) * 255


def bake_error(mesh: SkinnedMesh, baked: SkinnedMesh, points: int = 200_000, seed: int = 0) -> np.ndarray:
    """How far the baked texture's colours are from the vertex colours it replaced, in
    8-bit sRGB levels (largest channel), at ``points`` random points spread over the
    surface by area (as a viewer sees it): :func:`surface_colors` of both. ``baked``
    must be the result of :func:`bake_vertex_colors` on ``mesh`` (same triangles, same
    order)."""
    face, bary, _ = surface_points(mesh, points, seed)
    want, got = surface_colors(mesh, face, bary), surface_colors(baked, face, bary)
    return np.abs(srgb8(got) - srgb8(want)).max(axis=1)


# --------------------------------------------------------------------------- transfer


#: Candidate source triangles per texel (those with the nearest centroids): 4 are as
#: good as 8 on the parametric human simplified to 20K triangles (4.56 and 4.58 levels
#: mean from its colour rule) and take 30 % less time.
TRANSFER_CANDIDATES = 4


def _barycentric(q, a, b, c):
    """Barycentric weights (N, 3) of points q (N, 3) on triangles (a, b, c), clamped to
    the triangle."""
    v0, v1, v2 = b - a, c - a, q - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = np.where(np.abs(d00 * d11 - d01 ** 2) < 1e-30, 1e-30, d00 * d11 - d01 ** 2)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    bary = np.clip(np.stack([1.0 - v - w, v, w], 1), 0.0, None)
    return bary / np.maximum(bary.sum(1, keepdims=True), 1e-12)


def transfer_colors(points: np.ndarray, normals: np.ndarray, source: SkinnedMesh, chunk: int = 16384,
                    threads: int | None = None):
    """Linear-light RGBA (N, 4) of the ``source`` surface at the points (N, 3) of another
    surface close to it (a simplified copy), with that surface's unit normals (N, 3):
    each point takes the colour of the closest point on the source's triangles that face
    the same way (normals less than 90 degrees apart; any triangle where none does),
    among the :data:`TRANSFER_CANDIDATES` with the nearest centroids, blended from their
    corners' colours. The triangles facing the other way are the far side of something
    thin or a surface the simplification brought near (an arm against the flank).

    Chunks of ``chunk`` points run on ``threads`` threads (default: the CPU count, at
    most 4; the KD-tree queries and numpy's loops release the GIL): 2.1 s instead of
    3.9 s for 1.2M texels on 2 cores, the same result."""
    from .simplify import closest_on_triangles

    v = source.vertices.astype(np.float64)
    f = source.faces.astype(np.int64)
    tri_n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    rgba = source.colors.astype(np.float64) / 255.0
    rgba[:, :3] = srgb_to_linear(rgba[:, :3])
    k = min(TRANSFER_CANDIDATES, len(f))
    tree = cKDTree(v[f].mean(axis=1))
    out = np.empty((len(points), 4))

    def one(s: int) -> None:
        p = np.asarray(points[s:s + chunk], np.float64)
        _, idx = tree.query(p, k=k)
        idx = idx.reshape(len(p), k)
        t = v[f[idx]]                                                    # (n, k, 3, 3)
        q = closest_on_triangles(p[:, None], t[..., 0, :], t[..., 1, :], t[..., 2, :])
        dist = np.linalg.norm(q - p[:, None], axis=2)
        facing = np.einsum("nkc,nc->nk", tri_n[idx], normals[s:s + chunk]) > 0
        dist = np.where(facing | ~facing.any(1, keepdims=True), dist, np.inf)
        best = np.argmin(dist, axis=1)
        r = np.arange(len(p))
        face = idx[r, best]
        bary = _barycentric(q[r, best], *(v[f[face, c]] for c in range(3)))
        out[s:s + chunk] = np.einsum("nk,nkc->nc", bary, rgba[f[face]])

    workers = threads if threads is not None else min(4, os.cpu_count() or 1)
    with ThreadPoolExecutor(max(1, int(workers))) as pool:
        list(pool.map(one, range(0, len(points), chunk)))         # list(): raise a chunk's error
    return out


# --------------------------------------------------------------------------- the bake


def bake_vertex_colors(mesh: SkinnedMesh, settings: BakeSettings = BakeSettings(),
                       source: SkinnedMesh | None = None) -> tuple[SkinnedMesh, BakeReport]:
    """The mesh with texture coordinates and a base-colour texture that shows its vertex
    colours, and no vertex colours (they would multiply into the texture again).

    source: a mesh with vertex colours whose surface ``mesh`` approximates in the same
        pose (the full mesh ``mesh`` was simplified from): the texture then shows the
        source's colours (:func:`transfer_colors` at every texel's point of ``mesh``),
        the detail a simplified mesh's own vertex colours lose.

    Vertices are split where chart seams cut them (positions, normals and skinning
    copied, so the mesh deforms and shades as before). Raises :class:`TextureError`
    when there are no vertex colours to bake, or the mesh already has a texture or
    other maps on its texture coordinates."""
    for what, m in (("mesh", mesh), ("source", source)):
        if m is not None and not isinstance(m, SkinnedMesh):
            raise TypeError(f"{what}: expected an avatars.SkinnedMesh, got {type(m).__name__}")
    if (mesh if source is None else source).colors is None:
        raise TextureError("the mesh has no vertex colours to bake")
    if mesh.texture is not None:
        raise TextureError("the mesh already has a texture; baking would replace it")
    if mesh.maps.images:
        raise TextureError(f"the mesh's {', '.join(mesh.maps.images)} map reads its texture coordinates; "
                           f"baking would give it new ones")
    t0 = time.perf_counter()
    copied, faces, uv, charts, utilization, pieces = uv_atlas(mesh.vertices, mesh.faces, settings)
    t1 = time.perf_counter()
    colors = (mesh if source is None else source).colors
    channels = 4 if (colors[:, 3] < 255).any() else 3
    s = settings.size
    if source is None:
        rgba = colors.astype(np.float64) / 255.0
        rgba[:, :3] = srgb_to_linear(rgba[:, :3])
        linear, mask = rasterize_colors(uv, faces, rgba[copied][:, :channels], s, s)
    else:
        # Each texel's point and normal on this mesh, then the source's colour there.
        at = np.concatenate([mesh.vertices, mesh.vertex_normals], 1)[copied].astype(np.float64)
        where, mask = rasterize_colors(uv, faces, at, s, s)
        normals = where[mask][:, 3:]
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        linear = np.zeros((s, s, channels), np.float32)
        linear[mask] = transfer_colors(where[mask][:, :3], normals, source)[:, :channels]
    linear = fill_gutters(linear, mask)
    image = np.round(np.clip(linear, 0, 1) * 255).astype(np.uint8)
    image[..., :3] = _encode_srgb8(linear[..., :3])
    t2 = time.perf_counter()
    baked = replace(mesh, vertices=mesh.vertices[copied], faces=faces.astype(np.uint32),
                    joints=mesh.joints[copied], weights=mesh.weights[copied],
                    normals=mesh.vertex_normals[copied], colors=None, uv=uv, texture=image)
    report = BakeReport(size=(s, s), charts=charts, pieces=pieces, utilization=utilization,
                        vertices_before=mesh.vertex_count, vertices_after=baked.vertex_count,
                        atlas_s=t1 - t0, raster_s=t2 - t1)
    return baked, report


def bake_avatar(avatar, settings: BakeSettings = BakeSettings(), source=None):
    """:func:`bake_vertex_colors` on an avatar's mesh: ``(avatar, report)``; ``source``
    an avatar (or mesh) whose colours to show (the avatar before simplifying)."""
    from .avatar import Avatar

    if source is not None and not isinstance(source, SkinnedMesh):
        source = source.mesh
    mesh, report = bake_vertex_colors(avatar.mesh, settings, source)
    return Avatar(mesh, avatar.skeleton, avatar.meta), report


__all__ = ["BakeReport", "BakeSettings", "TextureError", "bake_avatar", "bake_error", "bake_vertex_colors",
           "fill_gutters", "rasterize_colors", "sample_bilinear", "srgb8", "surface_colors", "surface_points",
           "transfer_colors", "uv_atlas"]
