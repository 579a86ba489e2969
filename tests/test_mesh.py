import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from avatars import Avatar, AvatarError, MeshError, SkinnedMesh, normalize_weights
from avatars.synthetic import tube_avatar


def tri_args(**change):
    args = dict(vertices=np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32),
                faces=np.array([[0, 1, 2]]),
                joints=np.zeros((3, 4), np.uint16),
                weights=np.tile([1.0, 0, 0, 0], (3, 1)).astype(np.float32),
                inverse_bind=np.eye(4)[None])
    args.update(change)
    return args


def test_valid_mesh_derived_data_and_immutability():
    m = SkinnedMesh(**tri_args())
    assert m.vertex_count == 3 and m.face_count == 1 and m.joint_count == 1
    assert np.allclose(m.vertex_normals, [[0, 0, 1]] * 3)
    assert m.bounds.tolist() == [[0, 0, 0], [1, 1, 0]]
    assert m.max_influences == 1
    assert m.faces.dtype == np.uint32 and m.joints.dtype == np.uint16
    with pytest.raises(ValueError):
        m.vertices[0, 0] = 5
    with pytest.raises(ValueError):
        m.weights[0, 0] = 0.5


@pytest.mark.parametrize("change,match", [
    ({"vertices": np.zeros((3, 2))}, r"vertices: expected shape \(N, 3\), got \(3, 2\)"),
    ({"vertices": np.array([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]])},
     r"vertices: non-finite value nan at index \(1, 0\)"),
    ({"faces": np.array([[0, 1, 3]])}, r"faces\[0\] refers to vertex 3, outside 0..2"),
    ({"faces": np.array([[0, 1, -1]])}, r"faces\[0\] refers to vertex -1"),
    ({"joints": np.array([[0, 0, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0]])},
     r"joints: vertex 2 uses joint 1, outside 0..0 \(the skin has 1 joints\)"),
    ({"weights": np.array([[1, 0, 0, 0], [0.5, 0.4, 0, 0], [1, 0, 0, 0]], np.float32)},
     r"weights: vertex 1 sums to 0.9\d*, expected 1 within 1e-06 \(1 vertices in all\)"),
    ({"weights": np.array([[1, 0, 0, 0], [1.5, -0.5, 0, 0], [1, 0, 0, 0]], np.float32)},
     r"weights: vertex 1 has negative weight -0.5"),
    ({"inverse_bind": np.zeros((1, 4, 4))}, r"inverse_bind\[0\]: last row"),
    ({"inverse_bind": np.zeros((0, 4, 4))}, r"inverse_bind: expected 1..65535 joints, got 0"),
    ({"normals": np.zeros((3, 3))}, r"normals: vertex 0 has a zero normal"),
    ({"colors": np.full((3, 4), 300)}, r"colors: values must lie in 0..255"),
    ({"texture": np.zeros((4, 4, 3), np.uint8)}, r"texture: a texture needs texture coordinates"),
    ({"base_color": (1, 1, 2, 1)}, r"base_color: components must lie in \[0, 1\]"),
    ({"alpha_cutoff": 1.5}, r"alpha_cutoff: expected None \(opaque\) or a number in \[0, 1\], got 1.5"),
    ({"alpha_cutoff": True}, r"alpha_cutoff: expected None"),
    ({"alpha_cutoff": "0.5"}, r"alpha_cutoff: expected None"),
    ({"double_sided": "yes"}, r"double_sided: expected True or False, got 'yes'"),
])
def test_bad_meshes_are_refused_with_numbers(change, match):
    with pytest.raises(MeshError, match=match):
        SkinnedMesh(**tri_args(**change))


def test_colors_rgb_get_alpha():
    m = SkinnedMesh(**tri_args(colors=np.full((3, 3), 7, np.uint8)))
    assert m.colors.shape == (3, 4) and (m.colors[:, 3] == 255).all()


weights4 = arrays(np.float64, (16, 4), elements=st.floats(0, 10)).filter(
    lambda w: np.all(w.sum(axis=1) > 1e-3))


@settings(max_examples=60, deadline=None)
@given(weights4, arrays(np.int64, (16, 4), elements=st.integers(0, 9)))
def test_property_normalize_weights_gives_exact_sums(w, j):
    jt, wt = normalize_weights(j, w)
    assert wt.dtype == np.float32 and jt.dtype == np.uint16
    assert np.all(np.abs(wt.astype(np.float64).sum(axis=1) - 1.0) <= 2e-7)
    assert np.all(np.diff(wt, axis=1) <= 1e-7)        # sorted, largest first
    assert np.all(jt[wt == 0] == 0)
    SkinnedMesh(np.zeros((16, 3)), [[0, 1, 2]], jt, wt, np.tile(np.eye(4), (10, 1, 1)))


@settings(max_examples=60, deadline=None)
@given(arrays(np.float32, (5, 4), elements=st.floats(0, 1, width=32)))
def test_property_weight_validation_matches_its_rule(w):
    sums = w.astype(np.float64).sum(axis=1)
    args = tri_args(vertices=np.zeros((5, 3)), joints=np.zeros((5, 4)), weights=w)
    if np.all(np.abs(sums - 1.0) <= 1e-6):
        SkinnedMesh(**args)
    else:
        with pytest.raises(MeshError, match="weights: vertex"):
            SkinnedMesh(**args)


def test_normalize_weights_refuses_unweighted_vertex():
    with pytest.raises(MeshError, match="1 vertices have no positive weight"):
        normalize_weights(np.zeros((2, 4)), [[1, 0, 0, 0], [0, 0, 0, 0]])


def test_avatar_checks_joint_count_and_meta():
    a = tube_avatar(joints=3)
    assert a.bind_error() < 1e-6
    with pytest.raises(AvatarError, match="3 inverse bind matrices but the skeleton has 4"):
        Avatar(a.mesh, tube_avatar(joints=4).skeleton)
    with pytest.raises(AvatarError, match="meta: must be a JSON-ready mapping"):
        Avatar(a.mesh, a.skeleton, {"x": object()})
    b = a.with_meta(subject="s1")
    assert b.meta["subject"] == "s1" and "subject" not in a.meta
    with pytest.raises(TypeError):
        b.meta["subject"] = "other"
