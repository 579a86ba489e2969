"""Body measurements against the closed-form ground truth of the synthetic tube: a
capped prism over a regular ``segments``-gon of circumradius ``radius``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from avatars import Avatar, SkinnedMesh
from avatars.measurements import KEYS, area_and_volume, edge_manifold, measure
from avatars.synthetic import tube_avatar

HEIGHT, RADIUS, SEGMENTS, RINGS, JOINTS = 1.7, 0.12, 16, 10, 4
MM = 1e-3


def prism_area_volume(n: int, r: float, h: float) -> tuple[float, float]:
    """Exact surface area (m²) and volume (m³) of a prism over a regular n-gon."""
    polygon = 0.5 * n * r * r * np.sin(2 * np.pi / n)
    side = n * 2 * r * np.sin(np.pi / n) * h
    return side + 2 * polygon, polygon * h


def with_faces(avatar: Avatar, faces: np.ndarray) -> Avatar:
    m = avatar.mesh
    mesh = SkinnedMesh(m.vertices, faces, m.joints, m.weights, m.inverse_bind, normals=m.normals)
    return Avatar(mesh, avatar.skeleton)


@pytest.fixture(scope="module")
def tube() -> Avatar:
    return tube_avatar(rings=RINGS, segments=SEGMENTS, joints=JOINTS, height=HEIGHT,
                       radius=RADIUS)


def test_tube_matches_closed_form(tube):
    m = measure(tube)
    area, volume = prism_area_volume(SEGMENTS, RADIUS, HEIGHT)
    assert list(m) == list(KEYS)
    assert m["height_m"] == pytest.approx(HEIGHT, abs=0.01 * MM)
    # An even polygon has vertices at angle 0 and pi: the x extent is the diameter.
    assert m["arm_span_m"] == pytest.approx(2 * RADIUS, abs=0.01 * MM)
    assert m["surface_area_m2"] == pytest.approx(area, rel=1e-6)
    assert m["watertight"] is True
    assert m["volume_m3"] == pytest.approx(volume, rel=1e-6)
    assert m["vertex_count"] == RINGS * SEGMENTS + 2
    assert m["face_count"] == 2 * (RINGS - 1) * SEGMENTS + 2 * SEGMENTS


def test_volume_approaches_cylinder():
    m = measure(tube_avatar(segments=256, height=HEIGHT, radius=RADIUS))
    assert m["volume_m3"] == pytest.approx(np.pi * RADIUS**2 * HEIGHT, rel=1e-3)


def test_bone_lengths_omit_roots(tube):
    bones = measure(tube)["bone_lengths_m"]
    assert list(bones) == [f"joint{i}" for i in range(1, JOINTS)]
    for length in bones.values():
        assert length == pytest.approx(HEIGHT / JOINTS, abs=0.01 * MM)


def test_json_ready(tube):
    m = measure(tube)
    assert json.loads(json.dumps(m, allow_nan=False)) == m


def test_open_tube_is_not_watertight(tube):
    m = measure(with_faces(tube, tube.mesh.faces[1:]))
    assert m["watertight"] is False
    assert m["volume_m3"] is None
    assert m["face_count"] == tube.mesh.face_count - 1


def test_inconsistent_winding_has_no_volume(tube):
    faces = tube.mesh.faces.copy()
    faces[0] = faces[0, ::-1]
    m = measure(with_faces(tube, faces))
    assert m["watertight"] is True
    assert m["volume_m3"] is None


def test_inside_out_volume_is_negative(tube):
    m = measure(with_faces(tube, tube.mesh.faces[:, ::-1]))
    _, volume = prism_area_volume(SEGMENTS, RADIUS, HEIGHT)
    assert m["volume_m3"] == pytest.approx(-volume, rel=1e-6)


def test_edge_shared_by_three_faces_is_not_watertight(tube):
    faces = np.concatenate([tube.mesh.faces, tube.mesh.faces[:1]])
    assert edge_manifold(faces, tube.mesh.vertex_count) == (False, False)


@pytest.mark.parametrize("broken", [False, True])
def test_agrees_with_trimesh(tube, broken):
    faces = tube.mesh.faces[1:] if broken else tube.mesh.faces
    tm = with_faces(tube, faces).mesh.to_trimesh()
    area, volume = area_and_volume(tube.mesh.vertices, faces)
    assert area == pytest.approx(tm.area, rel=1e-9)
    assert edge_manifold(faces, tube.mesh.vertex_count)[0] == tm.is_watertight
    if not broken:
        assert volume == pytest.approx(tm.volume, rel=1e-9)


def test_volume_independent_of_position(tube):
    moved = tube.mesh.vertices.astype(np.float64) + (1000.0, 0.0, -500.0)
    _, far = area_and_volume(moved, tube.mesh.faces)
    _, near = area_and_volume(tube.mesh.vertices, tube.mesh.faces)
    assert far == pytest.approx(near, rel=1e-6)
