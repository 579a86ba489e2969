"""VRM Animation (``.vrma``): a motion clip for any VRM avatar, in the format VRM
applications and three-vrm's ``@pixiv/three-vrm-animation`` read.

A ``.vrma`` is a glTF 2.0 binary with no mesh: a humanoid skeleton of nodes, one glTF
animation (the humanoid bones' rotations and the hips' translation), and the
``VRMC_vrm_animation`` extension (specVersion 1.0) naming which node is which VRM human
bone. The skeleton written here is the canonical humanoid
(:func:`motions.canonical_skeleton`): the VRM T-pose, facing +Z, every rest rotation the
identity. So each rotation in the file is already what the VRM specification calls a
normalised local rotation (``how_to_transform_human_pose``: with no rest rotation the
conversion is the identity), and a player applies it to any VRM as it is, scaling the
hips' translation by the ratio of the two hips heights.

A clip on another skeleton is first put on the canonical one by
:func:`motions.defaults.convert_clip` (the retargeting the default set goes through).

:func:`read_vrma` reads any ``.vrma`` (ours, or one from another application: rest
rotations, nodes between the bones, a root transform above the hips) into a clip whose
joints are the file's human bones, named by their VRM names, so the retargeting maps it
at once. Expression and look-at tracks are left out, with a warning.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pygltflib as gl

from motions import Clip, canonical_skeleton

from . import gltf
from .gltf import GENERATOR, _add_animation, _Buffer, _glb, _version

#: The glTF extension of VRM Animation and the version written.
EXTENSION = "VRMC_vrm_animation"
SPEC_VERSION = "1.0"


class VrmaError(ValueError):
    """A clip cannot be written as VRM Animation."""


def on_canonical(clip: Clip) -> Clip:
    """``clip`` on the canonical humanoid: as it is when it already animates that
    skeleton (same joints, parents, rest pose), else retargeted onto it."""
    if not isinstance(clip, Clip):
        raise VrmaError(f"expected a motions.Clip, got {type(clip).__name__}")
    target = canonical_skeleton()
    sk = clip.skeleton
    if sk.topology_difference(target) is None \
            and np.allclose(sk.rest_translation, target.rest_translation, atol=1e-9) \
            and np.allclose(np.abs(np.sum(sk.rest_rotation * target.rest_rotation, axis=1)), 1.0, atol=1e-12):
        return clip
    from motions.defaults import convert_clip

    return convert_clip(clip, target)


def to_vrma_bytes(clip: Clip) -> bytes:
    """The ``.vrma`` bytes of ``clip`` (any humanoid skeleton; module docstring)."""
    clip = on_canonical(clip)
    sk = clip.skeleton
    if clip.frame_count < 2:
        raise VrmaError(f"clip {clip.name!r}: VRM Animation needs at least 2 frames")
    hips_height = float(sk.rest_positions[sk.index["hips"]][1])
    if hips_height < 1e-3:          # three-vrm refuses a rest pose with the hips on the ground
        raise VrmaError(f"clip {clip.name!r}: the hips' rest height is {hips_height:g} m")
    doc = gl.GLTF2(asset=gl.Asset(version="2.0", generator=f"{GENERATOR} {_version()}"))
    buf = _Buffer(doc)
    for i in range(sk.joint_count):
        doc.nodes.append(gl.Node(name=sk.names[i], translation=sk.rest_translation[i].tolist(),
                                 children=list(sk.children[i]) or None))
    doc.scenes.append(gl.Scene(nodes=list(sk.roots)))
    doc.scene = 0
    _add_animation(doc, buf, sk, clip, 0)
    doc.extensionsUsed = [EXTENSION]
    doc.extensions = {EXTENSION: {"specVersion": SPEC_VERSION,
                                  "humanoid": {"humanBones": {name: {"node": i}
                                                              for i, name in enumerate(sk.names)}}}}
    blob = buf.blob()
    doc.buffers.append(gl.Buffer(byteLength=len(blob)))
    return _glb(doc, blob)


def write_vrma(path, clip: Clip) -> Path:
    """Write ``clip`` to ``path`` (``.vrma``) atomically. Returns the path."""
    from motions.atomic import write_bytes

    path = Path(path)
    if path.suffix.lower() != ".vrma":
        raise VrmaError(f"{path}: a VRM Animation file is named .vrma")
    return write_bytes(path, to_vrma_bytes(clip))


def read_vrma(path) -> Clip:
    """The humanoid animation of a ``.vrma`` file as a clip on a skeleton of its human
    bones (VRM names; their rest pose from the nodes, everything above and between them
    folded in). GltfError (a ValueError) naming the file and the problem."""
    import warnings

    path = Path(path)
    d = gltf._parse(path.read_bytes(), path.name, path.parent)
    ext = (d.doc.extensions or {}).get(EXTENSION)
    if not isinstance(ext, dict):
        raise d.fail(f"not a VRM Animation: no {EXTENSION} extension")
    bones = ((ext.get("humanoid") or {}).get("humanBones") or {})
    try:
        by_node = {int(v["node"]): str(k) for k, v in bones.items()}
    except (TypeError, KeyError, ValueError):
        raise d.fail(f"{EXTENSION}.humanoid.humanBones: every bone needs a node index") from None
    n_nodes = len(d.doc.nodes)
    if "hips" not in bones or any(not 0 <= n < n_nodes for n in by_node):
        raise d.fail(f"{EXTENSION}.humanoid.humanBones: needs hips, and nodes that exist")
    if len(by_node) != len(bones):
        raise d.fail(f"{EXTENSION}.humanoid.humanBones: two bones share a node")
    if ext.get("expressions") or ext.get("lookAt"):
        warnings.warn(f"{path.name}: its expression and look-at tracks are left out (a clip holds "
                      f"the humanoid's motion)", gltf.GltfWarning, stacklevel=2)
    if not d.doc.animations:
        raise d.fail("the file has no animation")
    node_parent = gltf._node_parents(d)
    listed = sorted(by_node)
    joint_nodes = [listed[k] for k in gltf._topological_order(listed, node_parent)]
    in_joints = {n: k for k, n in enumerate(joint_nodes)}
    parents = []
    for n in joint_nodes:
        p = node_parent[n]
        while p >= 0 and p not in in_joints:
            p = node_parent[p]
        parents.append(in_joints[p] if p >= 0 else -1)
    if parents.count(-1) != 1 or by_node[joint_nodes[0]] != "hips":
        raise d.fail("the human bones must form one tree under hips")
    local = np.stack([gltf._local_matrix(node) for node in d.doc.nodes])
    world = gltf._world_matrices(d, node_parent, local)[joint_nodes]
    names = [by_node[n] for n in joint_nodes]
    skeleton = gltf._skeleton_from_world(d, names, parents, world)
    clip = gltf._read_animation(d, 0, d.doc.animations[0], joint_nodes, node_parent, local, skeleton,
                                plain=False)
    if clip is None:
        raise d.fail("its animation moves none of the human bones")
    return clip.replace(name=d.doc.animations[0].name or path.stem)


__all__ = ["EXTENSION", "SPEC_VERSION", "VrmaError", "on_canonical", "read_vrma", "to_vrma_bytes",
           "write_vrma"]
