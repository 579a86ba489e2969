"""Comparing two captures of a body: a known offset read back in mm wherever the body
stands, the same answer with the rigger's rigs as with the exact ones, weight gained
between two visits of a person of the cast, and the command line's table and picture."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from avatars import Avatar
from avatars.compare import CompareError, compare_shapes, heat_colors, vertex_regions
from capture.people import CAST
from capture.rigging import rig_mesh
from capture.subjects import HumanShape, MeshingSettings, parametric_human
from motions import Skeleton

OFFSET = 0.005              # metres


def _moved(avatar: Avatar, angle: float, shift) -> Avatar:
    """``avatar`` turned ``angle`` radians about +Y and shifted (mesh, skeleton, bind)."""
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    sk = avatar.skeleton
    skel = Skeleton.from_positions(sk.names, sk.parents, sk.rest_positions @ rot.T + shift)
    v = avatar.mesh.vertices.astype(np.float64) @ rot.T + shift
    mesh = replace(avatar.mesh, vertices=v.astype(np.float32), normals=None,
                   inverse_bind=np.linalg.inv(skel.rest_global).astype(np.float32))
    return Avatar(mesh, skel, dict(avatar.meta))


@pytest.fixture(scope="module")
def body():
    return parametric_human(HumanShape(), MeshingSettings(voxel=0.012)).to_avatar()


def test_a_known_offset_is_read_back_wherever_the_body_stands(body):
    # The torso (the vertices its joints weigh most on) moved 5 mm out along its
    # normals, the rest unchanged; the second capture stands turned 20 degrees, 40 cm
    # to the side.
    region = vertex_regions(body)
    torso = region == "torso"
    v = body.mesh.vertices.astype(np.float64) + OFFSET * torso[:, None] * body.mesh.vertex_normals
    grown = replace(body, mesh=replace(body.mesh, vertices=v.astype(np.float32), normals=None))
    result = compare_shapes(body, _moved(grown, math.radians(20.0), [0.4, 0.0, -0.1]))
    r = result.regions
    assert abs(r["torso"]["mean_mm"] - 5.0) < 0.3, r["torso"]
    # Vertex by vertex: the torso's read 5 mm (but at its edge, where the offset has a
    # seam with the regions left as they were).
    assert np.median(np.abs(result.distance[torso] * 1000 - 5.0)) < 0.1
    for name in ("head", "forearms and hands", "lower legs and feet"):
        assert abs(r[name]["mean_mm"]) < 0.2, (name, r[name])
    assert result.fit_rms_mm < 0.3
    same = compare_shapes(body, body)
    assert np.abs(same.distance).max() < 1e-5 and same.fit_rms_mm < 1e-3


def test_weight_gained_between_visits_reads_the_same_with_the_riggers_rigs():
    # ada two visits on (soft girths 3 % up): the exact rigs of the virtual body and the
    # rigger's own (joints a centimetre off, differently each visit) give the same
    # change per region within half a millimetre where the body changed; the parts a
    # change of weight leaves alone read within 0.3 mm of nothing.
    person = CAST["ada"]
    subjects = [person.subject(visit) for visit in (0, 2)]
    exact = compare_shapes(*(s.to_avatar() for s in subjects)).regions
    ours = compare_shapes(*(rig_mesh(s.vertices, s.faces)[0] for s in subjects)).regions
    for name in ("torso", "thighs", "head", "lower legs and feet"):
        assert abs(ours[name]["mean_mm"] - exact[name]["mean_mm"]) < 0.5, (name, ours[name], exact[name])
    for name in ("head", "lower legs and feet"):
        assert abs(ours[name]["mean_mm"]) < 0.3, (name, ours[name])
    # The torso grew by about its girths' growth over 2 pi: chest, waist and hips by
    # 4.5, 3.7 and 4.8 mm; the shoulders and neck in the region not at all.
    assert 2.5 < ours["torso"]["mean_mm"] < 4.8, ours["torso"]
    assert ours["thighs"]["mean_mm"] > 1.0


def test_a_childs_growth_reads_as_bone_lengths_and_the_girths_as_unchanged():
    # A child of 1.30 m grown to 1.36 m, every length 4.6 % longer, girths as they were.
    # Compared plainly, the longer limbs read as misfit; with the later proportions
    # every bone reads 4.6 % longer and the limbs and torso within a millimetre of no
    # change (the head grew as a whole, with the height: it reads the difference).
    small = HumanShape(height=1.30)
    girths = {k: v for k, v in small.resolved().items() if k.endswith("girth")}
    shapes = [HumanShape(height=h, **girths) for h in (1.30, 1.36)]
    subjects = [parametric_human(sh, MeshingSettings(voxel=0.012)) for sh in shapes]
    exact = [s.to_avatar() for s in subjects]
    plain = compare_shapes(*exact)
    grown = compare_shapes(*exact, proportions=True)
    limbs = ("torso", "upper arms", "forearms and hands", "thighs", "lower legs and feet")
    print("\nplain:", {k: round(plain.regions[k]["mean_mm"], 2) for k in plain.regions},
          "\nwith the later proportions:", {k: round(grown.regions[k]["mean_mm"], 2) for k in grown.regions})
    assert abs(plain.regions["lower legs and feet"]["mean_mm"]) > 5.0
    assert plain.regions["lower legs and feet"]["p95_mm"] > 20.0
    for name in limbs:
        assert abs(grown.regions[name]["mean_mm"]) < 1.0, (name, grown.regions[name])
    assert grown.fit_rms_mm < 0.25 * plain.fit_rms_mm
    assert set(grown.bones) >= {"hips", "spine", "neck", "leftUpperLeg", "leftLowerLeg", "leftFoot",
                                "rightUpperArm", "rightLowerArm", "leftShoulder"}
    for name, b in grown.bones.items():
        assert abs(b["change_pct"] - 100 * (1.36 / 1.30 - 1)) < 0.05, (name, b)
    assert abs(grown.height_mm[1] - grown.height_mm[0] - 60.0) < 1.0
    # The rigger's own rigs: the same picture (its joints sit a centimetre off, so
    # single bones read several mm either way; the height is the mesh's own).
    ours = compare_shapes(*(rig_mesh(s.vertices, s.faces)[0] for s in subjects), proportions=True)
    for name in limbs:
        assert abs(ours.regions[name]["mean_mm"] - grown.regions[name]["mean_mm"]) < 1.0, (name, ours.regions[name])
    assert abs(ours.height_mm[1] - ours.height_mm[0] - 60.0) < 2.0
    leg = sum(ours.bones[b]["change_mm"] for b in ("leftUpperLeg", "leftLowerLeg"))
    true_leg = sum(grown.bones[b]["change_mm"] for b in ("leftUpperLeg", "leftLowerLeg"))
    print(f"leg (hip to ankle) longer by {leg:.1f} mm by the rigger's joints, {true_leg:.1f} mm truly")
    assert abs(leg - true_leg) < 20.0


def test_heat_colours_and_bad_input(body):
    c = heat_colors(np.array([-0.04, -0.01, 0.0, 0.01, 0.04]), limit=0.02)
    assert c.shape == (5, 4) and (c[:, 3] == 255).all()
    assert tuple(c[2, :3]) == (245, 245, 245)
    assert c[4, 0] > c[4, 2] and c[0, 2] > c[0, 0]                       # red out, blue in
    assert (c[0] == heat_colors(np.array([-0.02]), 0.02)[0]).all()     # saturated
    from avatars.synthetic import tube_avatar

    with pytest.raises(CompareError, match="not humanoid"):
        compare_shapes(body, tube_avatar())


def test_cli_compares_the_two_latest_captures(tmp_path, capsys):
    from PIL import Image

    from avatar_cli.main import main
    from avatars.library import Library

    lib = Library.open(tmp_path / "lib", create=True)
    lib.add_subject("ada")
    person = CAST["ada"]
    for visit, date in ((0, "2026-01-01T09:00:00+00:00"), (2, "2026-03-01T09:00:00+00:00")):
        lib.add_capture("ada", person.subject(visit, MeshingSettings(voxel=0.015)).to_avatar(), date)
    png = tmp_path / "change.png"
    assert main(["library", "compare", "ada", "--library", str(tmp_path / "lib"), "--png", str(png),
                 "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["before"] == "2026-01-01T090000Z" and row["after"] == "2026-03-01T090000Z"
    assert row["regions"]["torso"]["mean_mm"] > 2.0
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert img.shape[1] > 2 * img.shape[0]                              # front, back, colour bar
    reddish = (img[..., 0] - img[..., 2] > 30).sum()
    assert reddish > 500                                                 # the grown torso, in red
    assert main(["library", "compare", "ada", "--library", str(tmp_path / "lib"), "--proportions"]) == 0
    text = capsys.readouterr().out
    assert "with the later bone lengths" in text and "height" in text
    assert any(line.split()[0] == "leftUpperLeg" and line.rstrip().endswith("%)") for line in text.splitlines()
               if line.strip())
    assert main(["library", "compare", "ada", "--library", str(tmp_path / "lib"),
                 "--after", "2026-01-01T090000Z"]) == 2
    assert "first capture" in capsys.readouterr().err


def test_timeline_page_shows_where_the_body_changed(tmp_path, capsys):
    import base64
    import re

    from avatar_cli.main import main
    from avatars.library import Library

    lib = Library.open(tmp_path / "lib", create=True)
    lib.add_subject("ada")
    person = CAST["ada"]
    dates = ("2026-01-01T09:00:00+00:00", "2026-02-01T09:00:00+00:00", "2026-03-01T09:00:00+00:00")
    for visit, date in enumerate(dates):
        lib.add_capture("ada", person.subject(visit, MeshingSettings(voxel=0.02)).to_avatar(), date)
    page = tmp_path / "ada.html"
    assert main(["library", "timeline", "ada", "--library", str(tmp_path / "lib"), "--html", str(page),
                 "--changes"]) == 0
    text = page.read_text()
    assert "Where the body changed" in text
    figures = re.findall(r'<figure title="([^"]+) against ([^"]+)"><img class="plot" '
                         r'src="data:image/png;base64,([^"]+)"', text)
    assert [(a, b) for a, b, _ in figures] == [("2026-02-01T090000Z", "2026-01-01T090000Z"),
                                               ("2026-03-01T090000Z", "2026-02-01T090000Z")]
    assert all(base64.b64decode(png)[:8] == b"\x89PNG\r\n\x1a\n" for _, _, png in figures)
    capsys.readouterr()
