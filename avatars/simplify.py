"""Simplifying skinned meshes: quadric decimation that keeps skinning, colours, UVs
and chart seams, and the distance from points to a triangle mesh that measures it.

Decimation welds the mesh by position (UV seams split vertices, which would open
cracks), runs quadric decimation (``fast_simplification``), then transfers skinning
joints/weights, colours and UVs from the nearest original vertex (scipy cKDTree),
choosing for each output corner a vertex of the same UV chart as its triangle so that
seams stay seams; weights are renormalised and cut to ``influences`` per vertex. The
runtime's levels of detail (:mod:`runtime.lod`) and exports for applications that want
light meshes (:func:`simplify_avatar`) both use it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from .mesh import SkinnedMesh, normalize_weights


class SimplifyError(ValueError):
    """A mesh cannot be simplified as asked."""


def _vertex_charts(faces: np.ndarray, n: int) -> np.ndarray:
    """Connected component (UV chart) of each vertex of the unwelded mesh."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    a = faces[:, [0, 1, 2]].ravel()
    b = faces[:, [1, 2, 0]].ravel()
    g = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n, n))
    return connected_components(g, directed=False)[1]


def _area_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    acc = np.zeros_like(v)
    for k in range(3):
        np.add.at(acc, f[:, k], fn)
    n = np.linalg.norm(acc, axis=1, keepdims=True)
    acc = np.where(n > 1e-20, acc / np.maximum(n, 1e-30), [0.0, 1.0, 0.0])
    return acc


def limit_influences(joints, weights, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Keep each vertex's ``k`` largest weights, renormalised (ready for SkinnedMesh)."""
    joints, weights = normalize_weights(joints, weights)          # sorted largest first
    w = weights.astype(np.float64)
    w[:, k:] = 0.0
    return normalize_weights(joints, w)


def decimate(mesh: SkinnedMesh, ratio: float, aggressiveness: float = 7.0,
             influences: int = 4, source: SkinnedMesh | None = None) -> SkinnedMesh:
    """A skinned mesh with about ``ratio`` of the triangles of ``mesh`` and at most
    ``influences`` skinning influences per vertex.

    source: the mesh the skinning, colours and UVs are transferred from (default
    ``mesh``;
    :func:`runtime.lod.build_lods` decimates each level from the previous one but
    always transfers from level 0)."""
    import fast_simplification
    from scipy.spatial import cKDTree

    if not 0.0 < ratio < 1.0:
        raise SimplifyError(f"decimation ratio {ratio!r}: must lie in (0, 1)")
    origin = mesh if source is None else source
    if origin.joint_count != mesh.joint_count:
        raise SimplifyError(f"decimate: source has {origin.joint_count} joints, the mesh {mesh.joint_count}")
    v = mesh.vertices.astype(np.float64)
    f = mesh.faces.astype(np.int64)
    # Weld coincident vertices (UV and normal seams) so decimation sees one surface.
    scale = max(float(np.ptp(v, axis=0).max()), 1e-9)
    key = np.round(v / (scale * 1e-7)).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.ravel()
    wv, wf = v[first], inv[f]
    wf = wf[(wf[:, 0] != wf[:, 1]) & (wf[:, 1] != wf[:, 2]) & (wf[:, 2] != wf[:, 0])]
    target = max(4, int(round(len(wf) * ratio)))
    pts, tris = fast_simplification.simplify(wv, wf.astype(np.int32), target_count=target,
                                             agg=aggressiveness)
    tris = np.asarray(tris, np.int64)
    if len(tris) == 0:
        raise SimplifyError(f"decimating {mesh!r} to ratio {ratio} left no triangles")
    used = np.unique(tris)
    remap = np.full(len(pts), -1, np.int64)
    remap[used] = np.arange(len(used))
    pts, tris = np.asarray(pts, np.float64)[used], remap[tris]
    normals = _area_normals(pts, tris)

    # UV chart of each output triangle: that of the nearest source triangle.
    sv, sf = origin.vertices.astype(np.float64), origin.faces.astype(np.int64)
    charts = _vertex_charts(sf, len(sv))
    n_charts = int(charts.max()) + 1
    _, near_face = cKDTree(sv[sf].mean(axis=1)).query(pts[tris].mean(axis=1))
    corner_chart = np.repeat(charts[sf[near_face, 0]], 3)
    corner_v = tris.ravel()
    # Source vertex of each corner: the nearest source vertex of the same chart.
    k = min(16, len(sv))
    _, cand = cKDTree(sv).query(pts[corner_v], k=k)
    cand = cand.reshape(len(corner_v), k)
    same = charts[cand] == corner_chart[:, None]
    pick = np.argmax(same, axis=1)
    src = np.where(same.any(axis=1), cand[np.arange(len(cand)), pick], cand[:, 0])
    # One output vertex per (decimated vertex, chart): seams are split again.
    ckey = corner_v * n_charts + corner_chart
    _, first_c, inv_c = np.unique(ckey, return_index=True, return_inverse=True)
    out_v = corner_v[first_c]
    src_v = src[first_c]
    joints, weights = limit_influences(origin.joints[src_v], origin.weights[src_v], influences)
    return replace(  # the material (texture, factor, cut-out, sides) carried over as it is
        origin, vertices=pts[out_v].astype(np.float32), faces=inv_c.reshape(-1, 3).astype(np.uint32),
        joints=joints, weights=weights, normals=normals[out_v].astype(np.float32),
        colors=None if origin.colors is None else origin.colors[src_v],
        uv=None if origin.uv is None else origin.uv[src_v])


# --------------------------------------------------------------------------- distances


def closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points on triangles (a, b, c) to points p, all (..., 3) (Ericson, RTCD 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("...i,...i", ab, ap), np.einsum("...i,...i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("...i,...i", ab, bp), np.einsum("...i,...i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("...i,...i", ab, cp), np.einsum("...i,...i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = va + vb + vc
    denom = np.where(np.abs(denom) < 1e-30, 1e-30, denom)
    v, w = vb / denom, vc / denom
    out = a + ab * v[..., None] + ac * w[..., None]          # inside the face

    def put(mask, value):
        nonlocal out
        out = np.where(mask[..., None], value, out)

    def safe(x):
        return np.where(np.abs(x) < 1e-30, 1e-30, x)

    # edges (checked before vertices, which override them)
    put((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
        b + (c - b) * ((d4 - d3) / safe((d4 - d3) + (d5 - d6)))[..., None])
    put((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * (d2 / safe(d2 - d6))[..., None])
    put((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * (d1 / safe(d1 - d3))[..., None])
    put((d6 >= 0) & (d5 <= d6), c)
    put((d3 >= 0) & (d4 <= d3), b)
    put((d1 <= 0) & (d2 <= 0), a)
    return out


def surface_distance(points, vertices, faces, candidates: int = 12) -> np.ndarray:
    """(N,) approximate distance from points to a triangle mesh: the exact distance to
    the nearest of the ``candidates`` triangles whose centroids are closest (an upper
    bound of the true distance)."""
    from scipy.spatial import cKDTree

    p = np.asarray(points, np.float64)
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    k = min(candidates, len(f))
    tree = cKDTree(v[f].mean(axis=1))
    out = np.empty(len(p))
    for s in range(0, len(p), 16384):                        # bounded memory for big scans
        ps = p[s:s + 16384]
        _, idx = tree.query(ps, k=k)
        tri = v[f[idx.reshape(len(ps), k)]]                   # (n, k, 3, 3)
        q = closest_on_triangles(ps[:, None], tri[..., 0, :], tri[..., 1, :], tri[..., 2, :])
        out[s:s + 16384] = np.linalg.norm(q - ps[:, None], axis=2).min(axis=1)
    return out


def geometric_error(full: SkinnedMesh, low: SkinnedMesh, percentile: float = 99.0,
                    max_points: int = 20000) -> float:
    """Metres: a high percentile of the two-sided vertex-to-surface distance between a
    mesh and its decimated level (bind pose), from at most ``max_points`` vertices of
    each (a fixed random subset on big meshes)."""
    rng = np.random.default_rng(0)

    def pick(v):
        return v if len(v) <= max_points else v[rng.choice(len(v), max_points, replace=False)]

    d = np.concatenate([surface_distance(pick(full.vertices), low.vertices, low.faces),
                        surface_distance(pick(low.vertices), full.vertices, full.faces)])
    return float(np.percentile(d, percentile))


# --------------------------------------------------------------------------- avatars


@dataclass(frozen=True)
class SimplifyReport:
    """What :func:`simplify_avatar` did: triangles and vertices before and after, the
    geometric error (99th percentile of the two-sided vertex-to-surface distance, metres,
    bind pose) and the wall time."""

    faces_before: int
    faces_after: int
    vertices_before: int
    vertices_after: int
    error_p99_m: float
    seconds: float

    def to_json(self) -> dict:
        return {"faces_before": self.faces_before, "faces_after": self.faces_after,
                "vertices_before": self.vertices_before, "vertices_after": self.vertices_after,
                "error_p99_mm": round(self.error_p99_m * 1000, 3), "seconds": round(self.seconds, 3)}


def simplify_avatar(avatar, faces: int, influences: int = 4):
    """``(avatar, report)``: the avatar with its mesh decimated to about ``faces``
    triangles (:func:`decimate`), skeleton and meta unchanged; the avatar itself (and a
    report saying so) when it has no more triangles than that."""
    from .avatar import Avatar

    if not isinstance(avatar, Avatar):
        raise TypeError(f"avatar: expected an avatars.Avatar, got {type(avatar).__name__}")
    if not isinstance(faces, (int, np.integer)) or isinstance(faces, bool) or faces < 100:
        raise SimplifyError(f"faces: expected a whole number of triangles of at least 100, got {faces!r}")
    mesh = avatar.mesh
    t0 = time.perf_counter()
    if mesh.face_count <= faces:
        low, error = mesh, 0.0
    else:
        low = decimate(mesh, faces / mesh.face_count, influences=influences)
        error = geometric_error(mesh, low)
    report = SimplifyReport(mesh.face_count, low.face_count, mesh.vertex_count, low.vertex_count, error,
                            time.perf_counter() - t0)
    return (avatar if low is mesh else Avatar(low, avatar.skeleton, avatar.meta)), report


__all__ = ["SimplifyError", "SimplifyReport", "closest_on_triangles", "decimate", "geometric_error",
           "limit_influences", "simplify_avatar", "surface_distance"]
