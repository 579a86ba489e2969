"""VRM Animation files (avatars.vrma): written from any humanoid clip, read back from
ours and from files shaped as other applications write them. (That three-vrm-animation
plays ours as the spec says is in test_threejs.py.)"""

from __future__ import annotations

import numpy as np
import pygltflib as gl
import pytest

from avatars.gltf import GltfError
from avatars.vrma import EXTENSION, VrmaError, on_canonical, read_vrma, write_vrma
from motions import canonical_skeleton, forward_kinematics, quat
from motions.defaults import default_clips


def _world(clip, names):
    p = forward_kinematics(clip.skeleton, clip.rotations, clip.root_translation)[..., :3, 3]
    return p[:, [clip.skeleton.index[n] for n in names]]


@pytest.fixture(scope="module")
def walk():
    return default_clips()["walk"]


def test_our_file_reads_back_as_the_clip(walk, tmp_path):
    path = write_vrma(tmp_path / "walk.vrma", walk)
    back = read_vrma(path)
    names = canonical_skeleton().names
    assert set(back.skeleton.names) == set(names) and back.frame_count == walk.frame_count
    assert back.fps == walk.fps and back.name == walk.name
    assert np.abs(_world(back, names) - _world(walk, names)).max() < 1e-5          # float32
    assert on_canonical(walk) is walk                                            # written as it is


def test_a_file_shaped_by_another_application(walk, tmp_path):
    # A root transform above the hips (turned 90 degrees, moved), a node between two
    # bones, and a rest rotation on a bone: the bones still move as the file says.
    doc = gl.GLTF2.load_binary(str(write_vrma(tmp_path / "walk.vrma", walk)))
    nodes = doc.nodes
    idx = {n.name: i for i, n in enumerate(nodes)}
    turn = np.array([0.0, np.sin(np.pi / 4), 0.0, np.cos(np.pi / 4)])     # 90 degrees about +Y
    nodes.append(gl.Node(name="Armature", rotation=list(map(float, turn)), translation=[1.0, 0.0, 2.0],
                         children=[idx["hips"]]))
    doc.scenes[0].nodes = [len(nodes) - 1]
    upper = nodes[idx["upperChest"]]
    half = (np.asarray(upper.translation) / 2).tolist()
    nodes.append(gl.Node(name="chestTwist", translation=half, children=[idx["upperChest"]]))
    chest = nodes[idx["chest"]]
    chest.children = [len(nodes) - 1 if c == idx["upperChest"] else c for c in chest.children]
    upper.translation = half
    nodes[idx["spine"]].rotation = [0.0, 0.0, float(np.sin(0.2)), float(np.cos(0.2))]   # overridden by its track
    foreign = tmp_path / "foreign.vrma"
    doc.save_binary(str(foreign))
    back = read_vrma(foreign)
    names = canonical_skeleton().names
    ours = _world(walk, names)
    expected = quat.rotate(turn, ours) + [1.0, 0.0, 2.0]
    assert np.abs(_world(back, names) - expected).max() < 1e-5
    assert back.skeleton.parents[back.skeleton.index["upperChest"]] == back.skeleton.index["chest"]


def test_bad_files_and_clips(walk, tmp_path):
    plain = tmp_path / "plain.glb"
    from avatars import gltf
    from avatars.synthetic import tube_avatar

    gltf.write(plain, tube_avatar())
    not_vrma = tmp_path / "not.vrma"
    not_vrma.write_bytes(plain.read_bytes())
    with pytest.raises(GltfError, match=f"no {EXTENSION}"):
        read_vrma(not_vrma)
    doc = gl.GLTF2.load_binary(str(write_vrma(tmp_path / "w.vrma", walk)))
    doc.extensions[EXTENSION]["humanoid"]["humanBones"]["spine"] = {"node": 999}
    broken = tmp_path / "broken.vrma"
    doc.save_binary(str(broken))
    with pytest.raises(GltfError, match="needs hips, and nodes that exist"):
        read_vrma(broken)
    with pytest.raises(VrmaError, match="named .vrma"):
        write_vrma(tmp_path / "w.glb", walk)
    with pytest.raises(VrmaError, match="at least 2 frames"):
        write_vrma(tmp_path / "one.vrma", walk.slice(0, 1))
