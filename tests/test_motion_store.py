import numpy as np
import pytest

from motions import Clip, canonical_skeleton
from motions.store import MotionStore, MotionStoreError


def clip():
    s = canonical_skeleton()
    rot = np.tile(s.rest_rotation, (5, 1, 1))
    return Clip(s, 30.0, rot, np.linspace([0, 0.9, 0], [0, 0.9, 1], 5), name="slide",
                contacts=np.ones((5, 2), bool))


def test_store_round_trip_exact(tmp_path):
    store = MotionStore(tmp_path / "m")
    assert store.names() == []
    store.save("slide-1", clip())
    back = store.load("slide-1")
    c = clip()
    assert store.names() == ["slide-1"] and "slide-1" in store
    assert np.array_equal(back.rotations, c.rotations)
    assert np.array_equal(back.root_translation, c.root_translation)
    assert np.array_equal(back.contacts, c.contacts) and back.fps == 30.0
    assert back.skeleton.topology_difference(c.skeleton) is None
    with pytest.raises(MotionStoreError, match="already exists"):
        store.save("slide-1", c)
    store.save("slide-1", c, overwrite=True)


@pytest.mark.parametrize("name", ["", "../x", "a/b", "Upper", "x" * 65, 7])
def test_bad_names_refused(tmp_path, name):
    with pytest.raises(MotionStoreError, match="must match"):
        MotionStore(tmp_path).save(name, clip())
    assert not any(tmp_path.iterdir())


def test_damaged_and_missing_clips_named(tmp_path):
    store = MotionStore(tmp_path)
    store.save("ok", clip())
    (tmp_path / "bad.npz").write_bytes(b"not npz")
    with pytest.raises(MotionStoreError, match=r"bad.npz: cannot read"):
        store.load("bad")
    with pytest.raises(MotionStoreError, match="no motion named 'gone'.*stored: bad, ok"):
        store.load("gone")
