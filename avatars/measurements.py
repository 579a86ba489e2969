"""Body measurements of an avatar, JSON-ready, in metres, m² and m³.

The library stores them in each capture's ``capture.json`` so a subject's timeline can
be compared without loading meshes. Everything is vectorised numpy over the triangles
(about 0.1 s for a 300K-vertex mesh); trimesh's own ``is_watertight`` and ``volume``
give the same figures (the tests check that) but take about 1 s at that size.
"""

from __future__ import annotations

import numpy as np

from .avatar import Avatar

#: The keys :func:`measure` returns, in order.
KEYS = ("height_m", "arm_span_m", "bone_lengths_m", "surface_area_m2", "watertight",
        "volume_m3", "vertex_count", "face_count")


def measure(avatar: Avatar) -> dict:
    """Measurements of ``avatar`` in its capture frame (+Y up, facing +Z).

    Returns a JSON-ready dict:
        height_m: float, extent of the mesh along y (metres).
        arm_span_m: float, extent of the mesh along x, the character's left-right axis.
        bone_lengths_m: {joint name: float}, rest distance of each joint from its
            parent (roots omitted), from ``avatar.skeleton.bone_lengths``.
        surface_area_m2: float, total triangle area.
        watertight: bool, every edge is shared by exactly two triangles.
        volume_m3: float enclosed volume when the mesh is watertight and consistently
            wound (negative if wound inside-out), else None.
        vertex_count, face_count: int.
    """
    mesh = avatar.mesh
    lo, hi = mesh.bounds
    extent = hi - lo
    watertight, consistent = edge_manifold(mesh.faces, mesh.vertex_count)
    area, volume = area_and_volume(mesh.vertices, mesh.faces)
    return {
        "height_m": float(extent[1]),
        "arm_span_m": float(extent[0]),
        "bone_lengths_m": bone_lengths(avatar),
        "surface_area_m2": area,
        "watertight": watertight,
        "volume_m3": volume if consistent else None,
        "vertex_count": mesh.vertex_count,
        "face_count": mesh.face_count,
    }


def bone_lengths(avatar: Avatar) -> dict[str, float]:
    """{joint name: metres from its parent in the rest pose}, roots omitted."""
    skeleton = avatar.skeleton
    lengths = skeleton.bone_lengths
    return {name: float(lengths[j]) for j, name in enumerate(skeleton.names)
            if skeleton.parents[j] >= 0}


def area_and_volume(vertices: np.ndarray, faces: np.ndarray) -> tuple[float, float]:
    """Total area (m²) and signed enclosed volume (m³) of the triangles ``faces`` (F, 3)
    over ``vertices`` (V, 3) metres.

    The volume (divergence theorem: tetrahedra from the vertex mean to each face) is
    meaningful only for a closed, consistently wound mesh; it is positive when the faces
    wind counter-clockwise seen from outside. Centring on the vertex mean keeps the
    signed sum well conditioned far from the origin. Both figures share one cross
    product per face: ``a . ((b - a) x (c - a)) = a . (b x c)``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    v = v - v.mean(axis=0)
    f = np.asarray(faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e1, e2 = b - a, c - a
    cx = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
    cy = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
    cz = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    area = 0.5 * np.sqrt(cx * cx + cy * cy + cz * cz).sum()
    volume = (a[:, 0] * cx + a[:, 1] * cy + a[:, 2] * cz).sum() / 6.0
    return float(area), float(volume)


def edge_manifold(faces: np.ndarray, vertex_count: int) -> tuple[bool, bool]:
    """(watertight, watertight and consistently wound) for triangles ``faces`` (F, 3).

    Watertight: every undirected edge belongs to exactly two triangles. Consistently
    wound: in addition the two triangles traverse their shared edge in opposite
    directions. One sort of the 3F directed edges decides both.
    """
    f = np.asarray(faces, dtype=np.int64)
    a = f.reshape(-1)
    b = f[:, [1, 2, 0]].reshape(-1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    # Key: undirected edge in the high bits, direction in the lowest bit.
    keys = np.sort((lo * vertex_count + hi) * 2 + (a > b))
    if len(keys) % 2:
        return False, False
    edge = keys >> 1
    first, second = edge[0::2], edge[1::2]
    paired = np.array_equal(first, second)
    watertight = bool(paired and np.all(first[1:] != second[:-1]))
    consistent = watertight and bool(np.all(keys[0::2] != keys[1::2]))
    return watertight, consistent
