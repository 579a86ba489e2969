"""Skinning weights: the cotangent Laplacian, bone heat, geodesic voxel binding, the
coarse solve for big meshes, and influences that are export-ready."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from avatars.synthetic import tube_avatar
from capture.rigging.voxels import VoxelSettings, voxelize
from capture.rigging.weights import (
    WeightError,
    WeightSettings,
    bone_heat,
    compute_weights,
    cotangent_laplacian,
    geodesic_binding,
    geodesic_falloff,
    joint_distances,
    limb_envelope,
    skeleton_bones,
    top_influences,
)


def _tube(rings=40, segments=16, joints=4):
    av = tube_avatar(rings=rings, segments=segments, joints=joints, height=1.6, radius=0.12)
    v = av.mesh.vertices.astype(np.float64)
    f = av.mesh.faces.astype(np.int64)
    return v, f, av.skeleton


def test_cotangent_laplacian_properties():
    m = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    K, M = cotangent_laplacian(m.vertices, m.faces)
    assert abs(K - K.T).max() < 1e-12
    assert np.abs(K @ np.ones(len(m.vertices))).max() < 1e-9          # constants in the kernel
    x = np.random.default_rng(0).normal(size=len(m.vertices))
    assert x @ (K @ x) > 0                                              # positive semi-definite
    assert M.sum() == pytest.approx(m.area, rel=1e-9)
    # K is the Dirichlet energy: for f = z on the unit sphere, x^T K x = integral |grad z|^2
    # = 8 pi / 3.
    z = m.vertices[:, 2]
    assert z @ (K @ z) == pytest.approx(8 * np.pi / 3, rel=0.02)


def test_bones_of_a_chain():
    positions = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0.0]])
    bones = skeleton_bones(positions, np.array([-1, 0, 1]), {2: [np.array([0, 2.5, 0.0])]})
    assert list(bones.joint) == [0, 1, 2]
    d, _ = joint_distances(np.array([[0.5, 0.5, 0.0], [0.0, 2.4, 0.3]]), bones)
    assert d[0, 0] == pytest.approx(0.5)
    assert np.argmin(d[1]) == 2


@pytest.mark.parametrize("method", ["heat", "geodesic"])
def test_weights_on_a_tube_follow_its_chain(method):
    v, f, skel = _tube()
    grid = voxelize(v, f, VoxelSettings(voxel_size=0.02))
    bones = skeleton_bones(skel.rest_positions, skel.parents, {3: [np.array([0, 1.6, 0.0])]})
    jt, wt, W = compute_weights(v, f, grid, bones, WeightSettings(method=method))
    assert jt.shape == (len(v), 4) and jt.dtype == np.uint16 and wt.dtype == np.float32
    assert np.allclose(wt.astype(np.float64).sum(1), 1.0, atol=1e-6)
    assert (wt >= 0).all()
    dominant = jt[np.arange(len(v)), np.argmax(wt, 1)]
    # Vertices in the middle of each segment belong to that segment's joint.
    for j in range(4):
        mid = np.abs(v[:, 1] - (j * 0.4 + 0.2)) < 0.05
        assert (dominant[mid] == j).mean() > 0.95, (j, method)
    # Weights fall off monotonically along the tube.
    ring = np.abs(v[:, 0] - 0.12) < 1e-6
    order = np.argsort(v[ring, 1])
    w0 = W[ring][order, 0] / W[ring][order].sum(1)
    assert np.all(np.diff(w0) <= 1e-6)


def test_geodesic_falloff_does_not_widen_with_the_limb():
    # Two bones, one 3 voxels farther than the other, seen from the skin of a thin
    # (radius 2 voxels) and a thick (radius 12) limb: beyond the nearest bone, the
    # farther bone's share does not depend on the limb's thickness.
    D = np.array([[2.0, 5.0], [12.0, 15.0], [np.inf, 4.0]])
    share = lambda w: w[:, 1] / w.sum(1)                              # noqa: E731
    beyond = geodesic_falloff(D, 0.2)
    assert share(beyond)[0] == pytest.approx(share(beyond)[1])
    assert share(beyond)[0] == pytest.approx(1 / (1 + (0.8 * 4 + 0.2 * 16) ** 2))     # d = 1 and 4
    plain = geodesic_falloff(D, 0.2, beyond_nearest=False)
    assert share(plain)[1] > 2 * share(plain)[0]                       # from the bone: wider
    assert beyond[2, 0] == 0 and plain[2, 0] == 0 and beyond[2, 1] == 1.0


def test_geodesic_binding_does_not_cross_a_gap():
    # An "arm" hanging 3 cm beside a "torso", joined only at the top: through the
    # volume the torso's bone is far from the arm's inner side (round the shoulder),
    # in straight lines it is 18 cm away.
    torso = trimesh.creation.box(extents=(0.3, 1.0, 0.2)).apply_translation((0, 0.5, 0))
    arm = trimesh.creation.box(extents=(0.08, 0.8, 0.08)).apply_translation((0.22, 0.6, 0))
    bridge = trimesh.creation.box(extents=(0.14, 0.08, 0.08)).apply_translation((0.17, 1.04, 0))
    body = trimesh.util.concatenate([torso, arm, bridge])
    v, f = trimesh.remesh.subdivide_to_size(body.vertices, body.faces, max_edge=0.02)
    grid = voxelize(v, f, VoxelSettings(voxel_size=0.01))
    positions = np.array([[0, 0.1, 0], [0, 1.0, 0], [0.22, 1.04, 0], [0.22, 0.2, 0.0]])
    parents = np.array([-1, 0, 1, 2])
    bones = skeleton_bones(positions, parents)
    W = geodesic_binding(v, grid, bones)
    inner = (np.abs(v[:, 0] - 0.18) < 1e-6) & (v[:, 1] < 0.8)        # the arm's side facing the torso
    assert inner.sum() >= 4
    share = W[inner] / W[inner].sum(1, keepdims=True)
    assert (share[:, 2] + share[:, 3]).min() > 0.95                    # the arm's own joints
    assert share[:, 0].max() < 0.05                                    # not the torso across the gap
    # Through the volume the torso's bone is at least the way round over the shoulder.
    d_straight, _ = joint_distances(v[inner], bones)
    assert d_straight[:, 0].min() < 0.2


def test_limb_envelope_keeps_an_arms_weights_near_its_bone():
    # The torso-and-arm of the test above with the arm touching the torso along its
    # length (the capture pose's close arm): heat spreads the arm's weight onto the
    # torso's side; the envelope takes it back beyond 2 arm radii, and keeps it on the arm.
    from capture.subjects import marching_tetrahedra

    step = 0.01
    lo = np.array([-0.25, -0.05, -0.15])
    g = np.stack(np.meshgrid(*[lo[k] + step * np.arange(n) for k, n in enumerate((50, 115, 31))],
                             indexing="ij"), axis=-1)
    q = np.abs(g - [0, 0.5, 0]) - [0.15, 0.5, 0.1]                    # a box: the torso
    box = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
    y = np.clip(g[..., 1], 0.2, 1.0)                                  # a capsule: the arm against it
    arm = np.linalg.norm(g - np.stack([np.full_like(y, 0.19), y, np.zeros_like(y)], -1), axis=-1) - 0.04
    v, f = marching_tetrahedra(np.minimum(box, arm), lo, step)
    grid = voxelize(v, f, VoxelSettings(voxel_size=0.01))
    positions = np.array([[0, 0.1, 0], [0, 1.0, 0], [0.19, 1.0, 0], [0.19, 0.2, 0.0]])
    bones = skeleton_bones(positions, np.array([-1, 0, 1, 2]))
    W = bone_heat(v, f, grid, bones)
    W /= W.sum(1, keepdims=True)
    enveloped = limb_envelope(W, v, grid, bones, [2], 1.0, 2.0)
    np.testing.assert_allclose(enveloped.sum(1), 1.0, atol=1e-9)
    d, _ = joint_distances(v, bones)
    radius = 0.04
    far = (d[:, 2] > 2.2 * radius) & (v[:, 1] < 0.9)                # the torso, away from the arm
    outer = (v[:, 0] > 0.2) & (v[:, 1] > 0.3) & (v[:, 1] < 0.9)      # the arm, away from the torso
    assert far.sum() > 100 and outer.sum() > 100
    assert W[far, 2].max() > 0.05                                     # heat had reached the torso
    assert enveloped[far, 2].max() < 1e-3                              # (smaller shares are left)
    assert (enveloped[outer, 2] >= 0.97 * W[outer, 2]).all()          # the arm keeps its own
    # A row that only the enveloped joint weighs keeps its weight.
    lone = np.zeros((1, 4))
    lone[0, 2] = 1.0
    np.testing.assert_array_equal(limb_envelope(lone, np.array([[0.6, 0.5, 0.0]]), grid, bones, [2],
                                                1.0, 2.0), lone)
    with pytest.raises(WeightError, match="arm_envelope"):
        WeightSettings(arm_envelope=(2.0, 1.0))


def test_heat_coarse_solve_matches_the_full_solve():
    v, f, skel = _tube(rings=80, segments=32)
    grid = voxelize(v, f, VoxelSettings(voxel_size=0.02))
    bones = skeleton_bones(skel.rest_positions, skel.parents)
    full = bone_heat(v, f, grid, bones, WeightSettings(max_solve_vertices=10 ** 6))
    coarse = bone_heat(v, f, grid, bones, WeightSettings(max_solve_vertices=1200))
    full /= full.sum(1, keepdims=True)
    coarse /= coarse.sum(1, keepdims=True)
    # The transitions between joints move by at most about one coarse cell (4 cm here).
    assert (full.argmax(1) == coarse.argmax(1)).mean() > 0.95
    assert np.abs(full - coarse).mean() < 0.03
    moved = np.abs(full - coarse).max(1) > 0.1
    assert (np.abs(v[moved, 1][:, None] - skel.rest_positions[None, 1:, 1]).min(1) < 0.04).all()


def test_disconnected_piece_outside_the_volume_is_weighted():
    v, f, skel = _tube()
    prop = trimesh.creation.icosphere(2, 0.05).apply_translation((0.6, 1.5, 0))
    v2 = np.concatenate([v, prop.vertices])
    f2 = np.concatenate([f, np.asarray(prop.faces) + len(v)])
    grid = voxelize(v2, f2, VoxelSettings(voxel_size=0.02))
    assert grid.stats["components_dropped"] == 1
    bones = skeleton_bones(skel.rest_positions, skel.parents)
    for method in ("heat", "geodesic"):
        jt, wt, _ = compute_weights(v2, f2, grid, bones, WeightSettings(method=method))
        piece = slice(len(v), len(v2))
        assert np.allclose(wt[piece].sum(1), 1.0, atol=1e-6)
        assert (jt[piece, 0] == 3).all(), method                       # the nearest joint


def test_top_influences():
    W = np.array([[0.5, 0.2, 0.1, 0.1, 0.1], [0, 0, 0, 0, 2.0]])
    jt, wt = top_influences(W)
    assert jt[1, 0] == 4 and wt[1, 0] == 1.0
    assert set(jt[0]) <= {0, 1, 2, 3, 4} and wt[0].sum() == pytest.approx(1.0)
    assert wt[0, 0] == pytest.approx(0.5 / 0.9)
    with pytest.raises(WeightError, match="vertex 0"):
        top_influences(np.zeros((1, 3)))
    with pytest.raises(WeightError, match="heat"):
        WeightSettings(method="magic")
