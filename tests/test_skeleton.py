import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from motions import Skeleton, SkeletonError, forward_kinematics, quat


def chain(n=3):
    return Skeleton([f"j{i}" for i in range(n)], np.arange(-1, n - 1),
                    np.tile([0.0, 0.5, 0.0], (n, 1)), np.tile(quat.IDENTITY, (n, 1)))


def test_rest_pose_derived_data():
    s = chain(3)
    assert np.allclose(s.rest_positions, [[0, 0.5, 0], [0, 1.0, 0], [0, 1.5, 0]])
    assert s.bone_lengths.tolist() == [0.0, 0.5, 0.5]
    assert s.children == ((1,), (2,), ())
    assert s.index["j2"] == 2 and s.roots == (0,)
    assert s.rest_global is s.rest_global  # cached


def test_arrays_are_immutable():
    s = chain()
    with pytest.raises(ValueError):
        s.rest_translation[0, 0] = 1.0
    with pytest.raises(ValueError):
        s.parents[1] = 0
    with pytest.raises(AttributeError):
        s.names = ("a",)


def test_from_positions_and_fk_with_rotation():
    s = Skeleton.from_positions(["a", "b"], [-1, 0], [[0, 1, 0], [1, 1, 0]])
    rot = np.tile(quat.IDENTITY, (2, 1))
    rot[0] = Rotation.from_euler("z", 90, degrees=True).as_quat()
    g = forward_kinematics(s, rot[None], np.array([[0.0, 1.0, 0.0]]))
    assert np.allclose(g[0, 1, :3, 3], [0, 2, 0], atol=1e-12)


@pytest.mark.parametrize("kwargs,match", [
    ({"parents": [-1, 1, 0]}, r"parents\[1\] = 1"),
    ({"parents": [-1, 2, 1]}, r"parents\[1\] = 2.*reorder"),
    ({"parents": [0, 0, 1]}, r"parents\[0\] = 0"),
    ({"parents": [-1, 0]}, r"parents: expected shape \(3,\)"),
    ({"names": ["a", "b", "a"]}, r"names\[2\]: 'a' repeats"),
    ({"names": ["a", "", "c"]}, r"names\[1\]"),
    ({"rest_translation": [[0, 0, 0]] * 2}, r"rest_translation: expected shape \(3, 3\), got \(2, 3\)"),
    ({"rest_translation": [[0, np.nan, 0]] * 3}, r"rest_translation: non-finite value nan at index \(0, 1\)"),
    ({"rest_rotation": [[0, 0, 0, 2]] * 3}, r"rest_rotation: quaternion at index \(0,\) has norm 2"),
    ({"rest_rotation": [[0, 0, 0, 1, 0]] * 3}, r"rest_rotation: expected shape \(3, 4\)"),
])
def test_bad_skeletons_are_refused_with_numbers(kwargs, match):
    args = {"names": ["a", "b", "c"], "parents": [-1, 0, 1],
            "rest_translation": np.zeros((3, 3)), "rest_rotation": np.tile(quat.IDENTITY, (3, 1))}
    args.update(kwargs)
    with pytest.raises(SkeletonError, match=match):
        Skeleton(**args)


def test_topology_difference_names_first_differing_joint():
    a = chain(3)
    assert a.topology_difference(chain(3)) is None
    b = Skeleton(["j0", "j1", "x"], [-1, 0, 1], np.zeros((3, 3)), np.tile(quat.IDENTITY, (3, 1)))
    assert "joint 2 is 'j2' here but 'x'" in a.topology_difference(b)
    c = Skeleton(["j0", "j1", "j2"], [-1, 0, 0], np.zeros((3, 3)), np.tile(quat.IDENTITY, (3, 1)))
    assert "'j2' has parent 'j1' here but 'j0'" in a.topology_difference(c)
    assert "joint 2 'j2' exists only in this skeleton (the other has 2 joints)" == \
        a.topology_difference(chain(2))
    assert "joint 2 'j2' exists only in the other skeleton" in chain(2).topology_difference(a)


def test_json_round_trip():
    s = chain(4)
    t = Skeleton.from_json(s.to_json())
    assert t.topology_difference(s) is None
    assert np.array_equal(t.rest_translation, s.rest_translation)


@st.composite
def parent_arrays(draw):
    n = draw(st.integers(1, 12))
    parents = [-1] + [draw(st.integers(-1, i - 1)) for i in range(1, n)]
    return n, parents


@settings(max_examples=60, deadline=None)
@given(parent_arrays(), st.integers(0, 11), st.integers(0, 11))
def test_property_any_topological_order_is_accepted_and_any_violation_refused(np_, k, bad):
    n, parents = np_
    s = Skeleton([f"j{i}" for i in range(n)], parents, np.zeros((n, 3)),
                 np.tile(quat.IDENTITY, (n, 1)))
    # FK places every joint at its parent's position plus the offset (here all zero).
    assert np.allclose(s.rest_positions, 0.0)
    if n > 1:
        k = 1 + k % (n - 1)
        broken = list(parents)
        broken[k] = k + bad % (n - k)  # a parent at or after the joint itself
        with pytest.raises(SkeletonError, match=rf"parents\[{k}\]"):
            Skeleton([f"j{i}" for i in range(n)], broken, np.zeros((n, 3)),
                     np.tile(quat.IDENTITY, (n, 1)))


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.integers(0, 5), st.integers(0, 2),
       st.sampled_from([np.nan, np.inf, -np.inf]))
def test_property_any_non_finite_offset_is_refused(n, j, c, value):
    offsets = np.zeros((n, 3))
    offsets[j % n, c] = value
    with pytest.raises(SkeletonError, match=rf"index \({j % n}, {c}\)"):
        Skeleton([f"j{i}" for i in range(n)], np.arange(-1, n - 1), offsets,
                 np.tile(quat.IDENTITY, (n, 1)))
