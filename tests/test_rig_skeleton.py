"""Skeleton fitting on synthetic mannequins built from capsules: topology, poses (T, A,
arms close to the body), up/front axes, and low-confidence refusals."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from capture.rigging import RigError, RigSettings, fit_skeleton, frame_rotation, voxelize
from capture.rigging.rig import rig_mesh
from capture.rigging.skeleton_fit import INDEX, NAMES, PARENTS
from motions.humanoid import CANONICAL_BONES, canonical_skeleton

H = 1.75


def _capsule(a, b, r):
    a, b = np.asarray(a, float), np.asarray(b, float)
    length = np.linalg.norm(b - a)
    m = trimesh.creation.capsule(height=max(length, 1e-3), radius=r, count=[12, 12])
    m.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], (b - a) / max(length, 1e-9)))
    m.apply_translation((a + b) / 2)
    return m


def _hand(wrist, direction):
    """A palm: 10 cm long, 8.5 cm wide (along z), 3 cm thick, from the wrist on."""
    d = direction / np.linalg.norm(direction)
    m = trimesh.creation.box(extents=(0.10, 0.03, 0.085))
    m.apply_translation((0.05, 0, 0))
    m.apply_transform(trimesh.geometry.align_vectors([1, 0, 0], d))
    m.apply_translation(wrist)
    return m


def _rot_z(p, pivot, deg):
    t = np.radians(deg)
    c, s = np.cos(t), np.sin(t)
    d = np.asarray(p) - pivot
    return pivot + np.array([c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]])


def mannequin(arm_down_deg=45.0, arm_gap=None):
    """A capsule humanoid on the canonical proportions; arms rotated down about the
    shoulder by ``arm_down_deg`` (0: T-pose). ``arm_gap``: instead hang the arms
    straight down with this clearance from the torso. Returns (mesh, joints)."""
    P = {n: p.copy() for n, p in zip(canonical_skeleton(H).names, canonical_skeleton(H).rest_positions)}
    for side, sign in (("left", 1), ("right", -1)):
        sh = P[f"{side}UpperArm"]
        for j in ("LowerArm", "Hand"):
            if arm_gap is not None:
                P[f"{side}{j}"] = sh + np.array([0.0, -(P[f"{side}{j}"][0] - sh[0]) * sign, 0.0])
            else:
                P[f"{side}{j}"] = _rot_z(P[f"{side}{j}"], sh, -sign * arm_down_deg)
    torso_r = 0.125                 # the torso is 1.3 times wider than deep
    arm_r = 0.04
    if arm_gap is not None:
        for side, sign in (("left", 1), ("right", -1)):
            x = sign * (1.3 * torso_r + arm_gap + arm_r)
            for j in ("UpperArm", "LowerArm", "Hand"):
                P[f"{side}{j}"][0] = x
    torso = _capsule(P["hips"] + [0, -0.02, 0], P["neck"] + [0, -0.03, 0], torso_r)
    torso.vertices[:, 0] *= 1.3
    parts = [
        torso,
        _capsule(P["neck"], P["head"], 0.05),
        trimesh.creation.icosphere(3, 0.11).apply_translation(P["head"] + [0, 0.08, 0.01]),
    ]
    for side in ("left", "right"):
        parts += [
            _capsule(P[f"{side}Shoulder"], P[f"{side}UpperArm"], 0.05),
            _capsule(P[f"{side}UpperArm"], P[f"{side}LowerArm"], arm_r),
            _capsule(P[f"{side}LowerArm"], P[f"{side}Hand"], 0.033),
            _hand(P[f"{side}Hand"], P[f"{side}Hand"] - P[f"{side}LowerArm"]),
            _capsule(P[f"{side}UpperLeg"], P[f"{side}LowerLeg"], 0.07),
            _capsule(P[f"{side}LowerLeg"], P[f"{side}Foot"], 0.05),
            _capsule(P[f"{side}Foot"] + [0, -0.02, -0.05], P[f"{side}Toes"] + [0, 0.0, 0.04], 0.035),
        ]
    m = trimesh.util.concatenate(parts)
    return m, P


def _errors(fit_or_positions, P, names):
    pos = fit_or_positions
    return {n: float(np.linalg.norm(pos[INDEX[n]] - P[n])) for n in names}


LIMB_JOINTS = ["leftLowerArm", "rightLowerArm", "leftHand", "rightHand",
               "leftLowerLeg", "rightLowerLeg", "leftFoot", "rightFoot"]


def test_topology_is_canonical():
    m, _ = mannequin()
    fit = fit_skeleton(voxelize(m.vertices, m.faces))
    skel = fit.skeleton()
    assert skel.topology_difference(canonical_skeleton()) is None
    assert skel.names == NAMES and list(skel.parents) == list(PARENTS)
    assert np.allclose(skel.rest_rotation, [0, 0, 0, 1])
    assert np.allclose(skel.rest_positions, fit.positions)
    assert [b for b, _ in CANONICAL_BONES] == list(NAMES)
    assert 0.5 <= fit.confidence <= 1.0


@pytest.mark.parametrize("pose", ["T", "A", "close"])
def test_poses(pose):
    m, P = mannequin(arm_down_deg={"T": 0.0, "A": 45.0}.get(pose, 0.0),
                     arm_gap=0.025 if pose == "close" else None)
    fit = fit_skeleton(voxelize(m.vertices, m.faces))
    err = _errors(fit.positions, P, LIMB_JOINTS)
    # The mannequin is not anatomical (its joints are where capsules meet, not where
    # a human's are), so the bound is loose: every limb joint on its limb.
    assert max(err.values()) < 0.06 * H, err
    # Left is +x, the order along the body holds.
    assert fit.joint("leftHand")[0] > 0 > fit.joint("rightHand")[0]
    assert fit.joint("head")[1] > fit.joint("neck")[1] > fit.joint("hips")[1] > fit.joint("leftLowerLeg")[1]


@pytest.mark.parametrize("up,front", [("z", "-x"), ("-y", "z"), ("x", "y")])
def test_up_and_front_axes(up, front):
    m, _ = mannequin()
    ref, _ = rig_mesh(m.vertices, m.faces)
    R = frame_rotation(up, front)
    # The same body stored with another up/front axis: rotate it out of the avatar frame.
    v_in = m.vertices @ R                         # R maps input -> avatar, so R^T maps back
    av, rep = rig_mesh(v_in, m.faces, settings=RigSettings(up=up, front=front))
    assert np.allclose(np.asarray(rep.rotation), R)
    diff = np.abs(av.skeleton.rest_positions - ref.skeleton.rest_positions).max()
    assert diff < 0.02                            # a voxel or two: the grid is re-aligned
    assert np.allclose(av.mesh.vertices, ref.mesh.vertices, atol=1e-5)


def test_frame_rotation():
    assert np.allclose(frame_rotation("y", "z"), np.eye(3))
    R = frame_rotation("z", "-x")
    assert np.allclose(R @ [0, 0, 1], [0, 1, 0]) and np.allclose(R @ [-1, 0, 0], [0, 0, 1])
    assert np.isclose(np.linalg.det(R), 1.0)
    with pytest.raises(RigError, match="different axes"):
        frame_rotation("y", "-y")
    with pytest.raises(RigError, match="axis"):
        frame_rotation("w", "z")


def _chair():
    parts = []
    for x in (-0.2, 0.2):
        for z in (-0.2, 0.2):
            parts.append(trimesh.creation.box(extents=(0.04, 0.45, 0.04)).apply_translation((x, 0.225, z)))
    parts.append(trimesh.creation.box(extents=(0.46, 0.04, 0.46)).apply_translation((0, 0.47, 0)))
    parts.append(trimesh.creation.box(extents=(0.46, 0.52, 0.04)).apply_translation((0, 0.75, -0.21)))
    return trimesh.util.concatenate(parts)


def test_chair_is_refused_with_a_confidence():
    chair = _chair()
    with pytest.raises(RigError) as info:
        rig_mesh(chair.vertices, chair.faces)
    err = info.value
    assert isinstance(err, ValueError)
    assert err.confidence < 0.5
    assert "confidence" in str(err) and "humanoid" in str(err)
    assert err.checks and min(err.checks.values()) == pytest.approx(err.confidence)


def test_lying_mannequin_and_a_pillar_are_refused():
    m, _ = mannequin()
    lying = m.vertices @ frame_rotation("z", "y")      # stored lying down, read as y-up
    with pytest.raises(RigError):
        rig_mesh(lying, m.faces)
    pillar = trimesh.creation.cylinder(radius=0.15, height=1.7)
    with pytest.raises(RigError, match="feet"):
        rig_mesh(pillar.vertices @ frame_rotation("z", "-y").T, pillar.faces)


def test_end_points_for_skinning():
    m, P = mannequin()
    fit = fit_skeleton(voxelize(m.vertices, m.faces))
    ends = fit.end_points()
    assert set(ends) == {INDEX[n] for n in ("head", "leftHand", "rightHand", "leftToes", "rightToes")}
    tip = ends[INDEX["leftHand"]][0]
    assert tip[0] > fit.joint("leftHand")[0]              # the fingertip is beyond the wrist
    assert ends[INDEX["head"]][0][1] == pytest.approx(m.vertices[:, 1].max(), abs=0.02)


def test_mesh_files_report_and_progress(tmp_path):
    import json

    from avatars import gltf

    m, _ = mannequin()
    stages = []
    for suffix in (".obj", ".ply"):
        path = tmp_path / f"mannequin{suffix}"
        m.export(path)
        av, rep = rig_mesh(path, progress=lambda stage, s: stages.append(stage))
        assert av.mesh.vertex_count > 0 and rep.confidence >= 0.5
    assert stages[:6] == ["load", "orient", "voxelize", "skeleton", "weights", "assemble"]
    data = json.loads(json.dumps(rep.to_json()))
    assert set(data["joints"]) == set(NAMES)
    assert {"orient", "voxelize", "skeleton", "weights", "total"} <= set(data["timings"])
    assert data["peak_rss_mb"] > 0 and 0 <= data["confidence"] <= 1
    # A rigged GLB is re-rigged from its mesh alone.
    glb = gltf.write(tmp_path / "rigged.glb", av)
    again, _ = rig_mesh(glb)
    assert np.abs(again.skeleton.rest_positions - av.skeleton.rest_positions).max() < 1e-3
    with pytest.raises(FileNotFoundError):
        rig_mesh(tmp_path / "missing.obj")


# --------------------------------------------------------------------------- the fit's small parts


def test_chin_is_the_deepest_recession_not_the_lips():
    from capture.rigging.skeleton_fit import _chin_step

    h, H = 0.0075, 1.6
    # Front edges going up the head: neck 6 cm, the chin receding over three sections
    # (to 11 cm), a one-section gap between the lips deeper than any single chin step,
    # then the nose.
    front = np.array([6.0, 6.0, 6.0, 7.5, 9.0, 11.0, 11.0, 11.5, 8.0, 12.5, 12.5, 13.0, 13.0, 12.0]) / 100
    k = _chin_step(front, H, h)
    assert 2 <= k <= 4                              # within the chin's stretch
    assert _chin_step(np.array([6.0, 6.0, 6.0, 11.0, 11.0, 11.0, 12.0, 12.0]) / 100, H, h) == 2


def test_wrist_narrowing_is_interpolated():
    from capture.rigging.skeleton_fit import _narrowing_point

    t = (np.arange(10) + 0.5) * 0.01
    seg = np.array([40.0, 36, 30, 24, 20, 18, 18, 19])   # from the palm's band (2) on
    # 30 % of the way from the palm (40) down to the narrowest (18): 24.6, between the
    # sections 30 (band 4) and 24 (band 5).
    p = _narrowing_point(t, seg, 2, 0.3)
    assert p == pytest.approx(t[4] + (30 - 24.6) / 6 * 0.01)
    # A flat bottom that would move "the first band within 10 % of the narrowest" by a
    # band does not move it.
    assert _narrowing_point(t, np.array([40.0, 36, 30, 24, 20.5, 19, 19, 18]), 2, 0.3) == pytest.approx(p)


def test_symmetry_compares_arm_bones_not_arm_poses():
    from capture.rigging.skeleton_fit import _asymmetry

    P = {n: p.copy() for n, p in zip(canonical_skeleton(H).names, canonical_skeleton(H).rest_positions)}
    assert _asymmetry(P, 0.0) < 1e-9
    sh = P["leftUpperArm"]
    for j in ("LowerArm", "Hand"):
        P[f"left{j}"] = _rot_z(P[f"left{j}"], sh, 45.0)       # one arm raised
    assert _asymmetry(P, 0.0) < 1e-9
    P["leftHand"] = P["leftHand"] + 0.1 * (P["leftHand"] - P["leftLowerArm"])     # a longer forearm
    assert _asymmetry(P, 0.0) > 0.01
    P = {n: p.copy() for n, p in zip(canonical_skeleton(H).names, canonical_skeleton(H).rest_positions)}
    P["leftUpperArm"] = P["leftUpperArm"] + [0, -0.2, 0]        # one shoulder at the elbow
    assert _asymmetry(P, 0.0) > 0.15


def test_upper_arm_length_score():
    from capture.rigging.skeleton_fit import FitSettings, _upper_arm_score

    good = FitSettings().upper_arm_range
    assert _upper_arm_score(0.14, good) == 1.0 and _upper_arm_score(0.17, good) == 1.0
    assert _upper_arm_score(0.05, good) == 0.0 and _upper_arm_score(0.3, good) == 0.0


def test_armpit_of_a_raised_arm():
    from capture.rigging.skeleton_fit import FitSettings, _armpit

    # A frontal silhouette (1 cm pixels): a torso 30 cm wide up to y = 1.40 m and a
    # horizontal arm 8 cm thick (y 1.36-1.44) out to x = 0.8 m; the armpit at x = 0.15.
    h = 0.01
    origin = np.array([-1.0, 0.0, 0.0])
    x = origin[0] + (np.arange(200) + 0.5) * h
    y = (np.arange(160) + 0.5) * h
    X, Y = np.meshgrid(x, y, indexing="ij")
    sil = ((np.abs(X) < 0.15) & (Y < 1.40)) | ((np.abs(X) < 0.8) & (np.abs(Y - 1.40) < 0.04))
    # The arm's axis: t is the distance from the fingertip (x = 0.8) towards the torso.
    a0, a1 = np.array([0.8, 1.40, 0.0]), np.array([-1.0, 0.0, 0.0])
    t, free = _armpit(sil, origin, h, a0, a1, 0.3, 0.75, FitSettings())
    assert free == pytest.approx(0.04, abs=0.01)
    assert 0.8 - t == pytest.approx(0.15, abs=0.015)
    # An arm hanging steeper than armpit_max_drop has no armpit cue.
    assert _armpit(sil, origin, h, a0, np.array([-0.5, 0.87, 0.0]), 0.3, 0.75, FitSettings()) is None
