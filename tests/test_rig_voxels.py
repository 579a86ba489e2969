"""Voxelisation by depth carving: watertight, connected volumes whatever the mesh."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from capture.rigging.voxelgraph import VoxelGraph
from capture.rigging.voxels import VoxelError, VoxelSettings, rasterize_axis, voxelize


def _sphere(radius=0.5, centre=(0.0, 0.0, 0.0), subdivisions=4):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    m.apply_translation(centre)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _box(centre, extents):
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(centre)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _concat(*parts):
    vs, fs, n = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def test_rasterizer_depths_match_a_sphere():
    v, f = _sphere(0.5, subdivisions=5)
    size = 0.02
    shape = (60, 60, 60)
    origin = np.full(3, -0.6)
    near, far, near_front, far_front, hit = rasterize_axis(v, f, 2, origin, size, shape)
    xs = origin[0] + (np.arange(60) + 0.5) * size
    X, Y = np.meshgrid(xs, xs, indexing="ij")               # axes (b, c) = (x, y) for axis z
    r2 = X ** 2 + Y ** 2
    inside = r2 < 0.49 ** 2
    assert hit[inside].all() and not hit[r2 > 0.51 ** 2].any()
    expect = np.sqrt(0.25 - r2[inside])
    assert np.abs(far[inside] - expect).max() < 0.01           # the polygonal sphere is within 1 cm
    assert np.abs(near[inside] + expect).max() < 0.01
    assert near_front[hit].all() and far_front[hit].all()       # outward faces seen from outside


def test_sphere_volume_and_watertight():
    v, f = _sphere(0.5)
    g = voxelize(v, f, VoxelSettings(voxel_size=0.02))
    true = trimesh.Trimesh(v, f).volume
    assert abs(g.volume() - true) / true < 0.08                 # half-voxel-conservative carving
    assert ndimage.label(g.solid)[1] == 1
    assert np.array_equal(ndimage.binary_fill_holes(g.solid), g.solid)


def test_default_resolution_from_height():
    v, f = _box((0, 0.9, 0), (0.4, 1.8, 0.3))
    g = voxelize(v, f)
    assert g.size == pytest.approx(1.8 / 192)


def test_holes_do_not_tunnel_the_volume():
    v, f = _sphere(0.5, subdivisions=5)
    g_full = voxelize(v, f, VoxelSettings(voxel_size=0.02))
    centres = v[f].mean(axis=1)
    # Punch three 8 cm holes: front, side and top.
    keep = np.ones(len(f), bool)
    for p in ([0, 0, 0.5], [0.5, 0, 0], [0, 0.5, 0]):
        keep &= np.linalg.norm(centres - p, axis=1) > 0.08
    assert (~keep).sum() > 30
    g = voxelize(v, f[keep], VoxelSettings(voxel_size=0.02))
    assert g.stats["filled_pixels"] > 0
    lost = (g_full.solid & ~g.solid).sum() / g_full.count
    assert lost < 0.02
    assert ndimage.label(g.solid)[1] == 1


def test_several_components_interior_parts_and_inverted_faces():
    body = _sphere(0.5)
    eye = _sphere(0.1, (0.0, 0.2, 0.3))                        # inside the body
    prop = _sphere(0.05, (1.5, 0.0, 0.0))                      # a small separate piece
    v, f = _concat(body, eye, prop)
    g = voxelize(v, f, VoxelSettings(voxel_size=0.02))
    assert g.stats["components_dropped"] == 1                  # the prop, not the eye
    assert ndimage.label(g.solid)[1] == 1
    i, j, k = g.index_of(np.array([[0.0, 0.2, 0.3]]))[0]
    assert g.solid[i, j, k]                                    # the eye's inside is solid
    # The same body wound inside out carves the same volume.
    g2 = voxelize(body[0], body[1][:, ::-1], VoxelSettings(voxel_size=0.02))
    assert g2.stats["inverted_faces"]
    g1 = voxelize(*body, VoxelSettings(voxel_size=0.02))
    assert np.array_equal(g1.solid, g2.solid)


def test_narrow_gap_between_parts_survives():
    # Two slabs 3 voxels apart, as an arm held close to the torso.
    v, f = _concat(_box((-0.1, 0, 0), (0.16, 1.0, 0.3)), _box((0.1, 0, 0), (0.16, 1.0, 0.3)))
    g = voxelize(v, f, VoxelSettings(voxel_size=0.0125))
    lab, n = ndimage.label(g.solid)
    assert g.stats["components_dropped"] == 1 and n == 1       # kept one slab, the gap is open


def test_winding_vote_opens_a_gap_no_axis_looks_into():
    # Two plates 6 cm apart whose gap faces (1, 1, 1): along every axis a ray crosses
    # plate, gap, plate, so carving alone fills the gap (as between thighs pressed
    # together); the rays' winding numbers see it open.
    parts = []
    for z in (-0.08, 0.08):
        m = trimesh.creation.box(extents=(0.5, 0.5, 0.1))
        m.apply_translation((0, 0, z))
        parts.append(m)
    both = trimesh.util.concatenate(parts)
    both.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], [1, 1, 1]))
    v, f = np.asarray(both.vertices), np.asarray(both.faces)
    carved = voxelize(v, f, VoxelSettings(voxel_size=0.01, winding_vote=False))
    voted = voxelize(v, f, VoxelSettings(voxel_size=0.01))
    assert carved.stats["components_dropped"] == 0             # one merged block
    assert voted.stats["components_dropped"] == 1              # the plates stay apart
    assert voted.volume() == pytest.approx(0.025, rel=0.15)    # one plate, 0.5 x 0.5 x 0.1


def test_bad_input_is_a_value_error():
    with pytest.raises(VoxelError, match="vertices"):
        voxelize(np.zeros((2, 3)), np.array([[0, 1, 1]]))
    v, f = _sphere(0.5)
    with pytest.raises(VoxelError, match="cells"):
        voxelize(v, f, VoxelSettings(voxel_size=1e-4))
    with pytest.raises(VoxelError, match="voxel_size"):
        VoxelSettings(voxel_size=-1.0)


def test_voxel_graph_geodesics():
    solid = np.zeros((12, 5, 5), bool)
    solid[1:11, 1:4, 1:4] = True
    g = VoxelGraph(solid, np.zeros(3), 0.1)
    start = g.nearest_node([0.15, 0.25, 0.25])
    d = g.geodesic(start)
    far = g.nearest_node([1.05, 0.25, 0.25])
    assert d[far] == pytest.approx(0.9)
    with pytest.raises(ValueError, match="border"):
        VoxelGraph(np.ones((3, 3, 3), bool), np.zeros(3), 0.1)


def test_voxel_graph_is_symmetric_so_directed_search_is_exact():
    # geodesic() searches the graph as directed (scipy would otherwise transpose it on
    # every call); on a symmetric graph that is the undirected distance.
    from scipy.sparse import csgraph

    rng = np.random.default_rng(4)
    solid = np.zeros((14, 12, 10), bool)
    solid[1:-1, 1:-1, 1:-1] = rng.random((12, 10, 8)) < 0.7
    g = VoxelGraph(solid, np.zeros(3), 0.01)
    assert abs(g.graph - g.graph.T).max() == 0
    sources = rng.choice(len(g), 5, replace=False)
    expected = csgraph.dijkstra(g.graph, directed=False, indices=sources, min_only=True, limit=0.05)
    np.testing.assert_array_equal(g.geodesic(sources, limit=0.05), expected)
