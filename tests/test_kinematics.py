import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from motions import Skeleton, canonical_skeleton, forward_kinematics, kinematics, quat
from motions.kinematics import FastFK, forward_kinematics_fast, global_pose, joint_levels, local_rotations


def random_pose(sk, n, seed=0, spread=1.0):
    rng = np.random.default_rng(seed)
    rot = Rotation.from_rotvec(rng.normal(size=(n * sk.joint_count, 3)) * spread).as_quat()
    return rot.reshape(n, sk.joint_count, 4), rng.normal(size=(n, 3))


def two_root_skeleton():
    """Joint 0 and joint 3 are roots; joint 3 keeps its rest offset (a prop, say)."""
    return Skeleton(["a", "b", "c", "prop", "d"], [-1, 0, 1, -1, 3],
                    [[0, 1, 0], [0, 0.5, 0], [0.2, 0, 0.1], [1, 2, 3], [0, 0, 0.3]],
                    Rotation.from_euler("xyz", np.arange(15).reshape(5, 3) * 7, degrees=True).as_quat())


def straight_matrix_fk(sk, rot, root):
    """Independent FK: per frame, per joint, 4x4 products built with scipy."""
    t = rot.shape[0]
    out = np.zeros((t, sk.joint_count, 4, 4))
    for f in range(t):
        for j in range(sk.joint_count):
            m = np.eye(4)
            m[:3, :3] = Rotation.from_quat(rot[f, j]).as_matrix()
            m[:3, 3] = root[f] if j == 0 else sk.rest_translation[j]
            out[f, j] = m if sk.parents[j] < 0 else out[f, sk.parents[j]] @ m
    return out


def test_reference_fk_matches_straight_matrix_products():
    sk = two_root_skeleton()
    rot, root = random_pose(sk, 6)
    assert np.allclose(forward_kinematics(sk, rot, root), straight_matrix_fk(sk, rot, root), atol=1e-12)


def test_fk_of_cmu_clip_matches_straight_matrix_products(shared_data):
    from motions import bvh

    clip = bvh.read(shared_data / "bvh/cmu/cmu_02_walk.bvh", scale=0.056444)
    frames = slice(0, 344, 43)
    rot, root = clip.rotations[frames], clip.root_translation[frames]
    ref = straight_matrix_fk(clip.skeleton, rot, root)
    assert np.abs(forward_kinematics(clip.skeleton, rot, root) - ref).max() < 1e-6
    _, pos = global_pose(clip.skeleton, rot, root)
    assert np.abs(pos - ref[..., :3, 3]).max() < 1e-6
    fast = FastFK(clip.skeleton, "auto")(rot, root)
    assert np.abs(fast - ref).max() < 1e-5


@pytest.mark.parametrize("sk", [canonical_skeleton(), two_root_skeleton()], ids=["canonical", "two-roots"])
def test_global_pose_equals_reference_and_inverts(sk):
    rot, root = random_pose(sk, 50, seed=3)
    ref = forward_kinematics(sk, rot, root)
    grot, gpos = global_pose(sk, rot, root)
    assert np.allclose(gpos, ref[..., :3, 3], atol=1e-12)
    assert np.allclose(quat.to_matrix(grot), ref[..., :3, :3], atol=1e-12)
    assert np.allclose(local_rotations(sk, grot), rot, atol=1e-12)
    # batch axes of any rank; root None keeps the rest offset
    g2, p2 = global_pose(sk, rot.reshape(5, 10, -1, 4))
    assert p2.shape == (5, 10, sk.joint_count, 3)
    assert np.allclose(p2.reshape(50, -1, 3), forward_kinematics(sk, rot)[..., :3, 3], atol=1e-12)


def test_joint_levels_cover_every_joint_once_parents_first():
    sk = canonical_skeleton()
    levels = joint_levels(sk.parents)
    seen = set(sk.roots)
    for idx, par in levels:
        assert set(par.tolist()) <= seen and not set(idx.tolist()) & seen
        seen |= set(idx.tolist())
    assert seen == set(range(sk.joint_count))
    assert len(levels) == 7  # hips .. hand is the deepest chain


@pytest.mark.parametrize("backend", ["numpy", "numba"])
@pytest.mark.parametrize("sk", [canonical_skeleton(), two_root_skeleton()], ids=["canonical", "two-roots"])
def test_fast_fk_agrees_with_reference(backend, sk):
    if backend == "numba" and not kinematics.have_numba():
        pytest.skip("numba is not installed (the numpy fallback is tested)")
    rot, root = random_pose(sk, 300, seed=7, spread=2.0)
    ref = forward_kinematics(sk, rot, root)
    fk = FastFK(sk, backend)
    m = fk(rot, root)
    assert m.dtype == np.float32 and m.shape == (300, sk.joint_count, 4, 4)
    assert np.abs(m - ref).max() < 1e-5
    out = np.empty((300, sk.joint_count, 3, 4), np.float32)
    m3 = fk(rot.astype(np.float32), root.astype(np.float32), out=out, rows=3)
    assert m3 is out and np.abs(m3 - ref[..., :3, :]).max() < 1e-5
    assert np.array_equal(forward_kinematics_fast(sk, rot, root, backend=backend), m)


def test_fast_fk_backends_agree_closely():
    if not kinematics.have_numba():
        pytest.skip("numba is not installed")
    sk = canonical_skeleton()
    rot, root = random_pose(sk, 1000, seed=11)
    a = FastFK(sk, "numpy")(rot, root)
    b = FastFK(sk, "numba")(rot, root)
    assert np.abs(a - b).max() < 2e-6


def test_fast_fk_refuses_bad_input():
    sk = canonical_skeleton()
    fk = FastFK(sk, "numpy")
    rot, root = random_pose(sk, 4)
    with pytest.raises(ValueError, match=r"rotations: expected shape \(N, 22, 4\), got \(4, 21, 4\)"):
        fk(rot[:, :21], root)
    with pytest.raises(ValueError, match=r"root_translation: expected shape \(4, 3\), got \(3, 3\)"):
        fk(rot, root[:3])
    with pytest.raises(ValueError, match="out: expected a C-contiguous float32 array"):
        fk(rot, root, out=np.empty((4, 22, 4, 4)))
    with pytest.raises(ValueError, match="rows: expected 3 or 4, got 2"):
        fk(rot, root, rows=2)
    with pytest.raises(ValueError, match="backend: expected 'auto', 'numba' or 'numpy', got 'gpu'"):
        FastFK(sk, "gpu")


def test_without_numba_auto_falls_back_and_numba_request_is_refused(monkeypatch):
    monkeypatch.setattr(kinematics, "_NUMBA", False)
    assert not kinematics.have_numba()
    assert FastFK(canonical_skeleton(), "auto").backend == "numpy"
    with pytest.raises(ValueError, match="numba is not installed"):
        FastFK(canonical_skeleton(), "numba")


def test_numba_thread_counts_give_identical_matrices_and_restore_the_setting():
    if not kinematics.have_numba():
        pytest.skip("numba is not installed")
    import numba

    sk = canonical_skeleton()
    rot, root = random_pose(sk, kinematics.PARALLEL_MIN_CHARACTERS + 10, seed=12)
    before = numba.get_num_threads()
    results = [FastFK(sk, "numba", threads=t)(rot, root) for t in (1, 2, None)]
    assert numba.get_num_threads() == before
    assert np.array_equal(results[0], results[1]) and np.array_equal(results[0], results[2])
