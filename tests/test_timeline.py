"""Body measurements from sections (inseam, girths) and the subject timeline report.

Ground truth is built here: a body of stacked elliptic cylinders (hips, waist, chest)
on two cylinder legs, with arms hanging beside it and a canonical VRM skeleton at known
heights, assembled with trimesh. Its girths are the ellipses' perimeters (Ramanujan; the
256-gon the mesh approximates them with is within 1.1e-4 of it), its crotch is the torso's
flat underside, its volume the prisms' sum. The parametric human of capture.subjects
checks the same code on a blended, marching-tetrahedra mesh.
"""

from __future__ import annotations

import base64
import json
import math
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
import trimesh
from PIL import Image

from avatar_cli.main import main
from avatars import Avatar, SkinnedMesh
from avatars.library import AVATAR_FILE, Library
from avatars.measurements import SECTION_KEYS, body_measurements, horizontal_section, measure
from avatars.synthetic import tube_avatar
from avatars.timeline import (
    BONE_PREFIX,
    format_table,
    html_page,
    timeline_report,
    write_csv,
    write_html,
    write_plot,
)
from motions import Skeleton
from motions.humanoid import CANONICAL_BONES

MM = 1e-3
SECTIONS = 256
T0 = datetime(2026, 3, 2, 8, 30, tzinfo=UTC)


# --------------------------------------------------------------------------- ground truth


def ramanujan(a: float, b: float) -> float:
    """Perimeter of the ellipse with semi-axes a, b (Ramanujan's second approximation)."""
    h = ((a - b) / (a + b)) ** 2
    return math.pi * (a + b) * (1 + 3 * h / (10 + math.sqrt(4 - 3 * h)))


def prism_volume(a: float, b: float, length: float, n: int = SECTIONS) -> float:
    """Volume of the n-gon prism inscribed in an elliptic cylinder."""
    return 0.5 * n * math.sin(2 * math.pi / n) * a * b * length


def elliptic_cylinder(a: float, b: float, y0: float, y1: float, x: float = 0.0) -> trimesh.Trimesh:
    """Closed cylinder along +y from y0 to y1, semi-axes a (x) and b (z), centred on (x, z=0)."""
    m = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=SECTIONS)
    m.apply_transform(trimesh.transformations.rotation_matrix(-math.pi / 2, [1, 0, 0]))  # z -> y
    m.apply_scale([a, y1 - y0, b])
    m.apply_translation([x, 0.5 * (y0 + y1), 0.0])
    return m


BASE = dict(crotch=0.8234, height=1.80, hip=(0.19, 0.13), waist=(0.16, 0.11), chest=(0.18, 0.12))
LEG_R, LEG_X, ARM_X, ARM_R = 0.07, 0.10, 0.26, 0.04


def body_parts(crotch, height, hip, waist, chest):
    """(a, b, y0, y1, x) of each cylinder; everything above the crotch moves with it."""
    up = crotch - BASE["crotch"]
    parts = [(LEG_R, LEG_R, 0.0, crotch + 0.04, x) for x in (LEG_X, -LEG_X)]
    parts += [(*hip, crotch, 1.00 + up, 0.0), (*waist, 1.00 + up, 1.12 + up, 0.0),
              (*chest, 1.12 + up, 1.40 + up, 0.0), (0.06, 0.06, 1.40 + up, height, 0.0)]
    parts += [(ARM_R, ARM_R, 0.95 + up, 1.42 + up, x) for x in (ARM_X, -ARM_X)]
    return parts


def body_joints(crotch):
    up = crotch - BASE["crotch"]
    p = {"hips": (0, 0.95, 0), "spine": (0, 1.02, 0), "chest": (0, 1.15, 0),
         "upperChest": (0, 1.30, 0), "neck": (0, 1.42, 0), "head": (0, 1.55, 0)}
    for s, sg in (("left", 1), ("right", -1)):
        p[f"{s}Shoulder"] = (sg * 0.05, 1.38, 0)
        p[f"{s}UpperArm"] = (sg * ARM_X, 1.40, 0)
        p[f"{s}LowerArm"] = (sg * ARM_X, 1.18, 0)
        p[f"{s}Hand"] = (sg * ARM_X, 0.98, 0)
        p[f"{s}UpperLeg"] = (sg * LEG_X, 0.90, 0)
    p = {k: (x, y + up, z) for k, (x, y, z) in p.items()}
    for s, sg in (("left", 1), ("right", -1)):  # the knees and feet stay: the legs grow
        p[f"{s}LowerLeg"] = (sg * LEG_X, 0.48, 0)
        p[f"{s}Foot"] = (sg * LEG_X, 0.06, 0)
        p[f"{s}Toes"] = (sg * LEG_X, 0.02, 0.1)
    return p


def girth_body(names=None, **changes) -> Avatar:
    """The test body (``BASE`` with ``changes``) rigged to a canonical skeleton; names:
    optional joint renaming {VRM name: new name}."""
    shape = {**BASE, **changes}
    mesh = trimesh.util.concatenate([elliptic_cylinder(*p) for p in body_parts(**shape)])
    pos = body_joints(shape["crotch"])
    vrm = [b for b, _ in CANONICAL_BONES]
    parents = [-1 if p is None else vrm.index(p) for _, p in CANONICAL_BONES]
    skeleton = Skeleton.from_positions([(names or {}).get(n, n) for n in vrm], parents,
                                       np.array([pos[n] for n in vrm], float))
    v = np.asarray(mesh.vertices)
    joints = np.zeros((len(v), 4), np.uint16)
    weights = np.zeros((len(v), 4), np.float32)
    weights[:, 0] = 1.0
    skin = SkinnedMesh(v, np.asarray(mesh.faces), joints, weights, np.linalg.inv(skeleton.rest_global))
    return Avatar(skin, skeleton)


def truth(**changes) -> dict:
    s = {**BASE, **changes}
    return {"height_m": s["height"], "inseam_m": s["crotch"], "arm_span_m": 2 * (ARM_X + ARM_R),
            "chest_girth_m": ramanujan(*s["chest"]), "waist_girth_m": ramanujan(*s["waist"]),
            "hip_girth_m": ramanujan(*s["hip"]),
            "volume_m3": sum(prism_volume(a, b, y1 - y0) for a, b, y0, y1, _ in body_parts(**s))}


# --------------------------------------------------------------------------- measurements


@pytest.fixture(scope="module")
def body() -> Avatar:
    return girth_body()


def test_girths_and_inseam_of_the_test_body(body):
    m = measure(body)
    t = truth()
    for key in ("chest_girth_m", "waist_girth_m", "hip_girth_m"):
        assert m[key] == pytest.approx(t[key], rel=0.01), key
        assert m[key] == pytest.approx(t[key], rel=2e-4), key  # what it achieves (the 256-gon)
    assert m["inseam_m"] == pytest.approx(t["inseam_m"], abs=5 * MM)
    assert m["inseam_m"] == pytest.approx(t["inseam_m"], abs=0.5 * MM)
    assert m["height_m"] == pytest.approx(t["height_m"], abs=1e-6)
    assert m["arm_span_m"] == pytest.approx(t["arm_span_m"], abs=1e-6)
    assert json.loads(json.dumps(m, allow_nan=False)) == m


def test_waist_is_the_narrowest_and_hips_the_widest(body):
    """Each band holds pieces of other sizes: the waist band reaches into the hip and chest
    cylinders, the hip band starts 2 cm above the crotch inside the nested leg tops."""
    t = truth(hip=(0.21, 0.14), waist=(0.15, 0.10))
    m = body_measurements(girth_body(hip=(0.21, 0.14), waist=(0.15, 0.10)))
    assert m["waist_girth_m"] == pytest.approx(t["waist_girth_m"], rel=1e-3)
    assert m["hip_girth_m"] == pytest.approx(t["hip_girth_m"], rel=1e-3)
    assert m["chest_girth_m"] == pytest.approx(t["chest_girth_m"], rel=1e-3)


def test_mapped_joint_names_give_the_same_figures(body):
    """Mixamo names: motions.mapping.humanoid_map finds the bones."""
    rename = {"hips": "mixamorig:Hips", "spine": "mixamorig:Spine", "chest": "mixamorig:Spine1",
              "upperChest": "mixamorig:Spine2", "neck": "mixamorig:Neck", "head": "mixamorig:Head"}
    parts = {"Shoulder": "Shoulder", "UpperArm": "Arm", "LowerArm": "ForeArm", "Hand": "Hand",
             "UpperLeg": "UpLeg", "LowerLeg": "Leg", "Foot": "Foot", "Toes": "ToeBase"}
    for side, cap in (("left", "Left"), ("right", "Right")):
        for vrm, mix in parts.items():
            rename[side + vrm] = f"mixamorig:{cap}{mix}"
    assert body_measurements(girth_body(names=rename)) == body_measurements(body)


def test_not_humanoid_gives_none():
    m = measure(tube_avatar(rings=6, segments=12))
    assert all(m[k] is None for k in SECTION_KEYS)
    assert m["height_m"] == pytest.approx(1.8, abs=1e-6)


def test_sections_agree_with_trimesh_and_separate_loops(body):
    """The segments are trimesh.intersections.mesh_plane's; loops split limbs from torso."""
    from trimesh.intersections import mesh_plane

    tm = trimesh.Trimesh(body.mesh.vertices, body.mesh.faces, process=False)
    # legs: 2 loops; hips + leg tops nested: 3; waist + arms: 3; chest + arms: 3
    for y, loops in ((0.5, 2), (0.84, 3), (1.05, 3), (1.25, 3), (1.6, 1)):
        sec = horizontal_section(body.mesh.vertices, body.mesh.faces, y)
        ref = mesh_plane(tm, [0, 1, 0], [0, y, 0])
        assert len(sec.segments) == len(ref)
        ours = np.linalg.norm(sec.segments[:, 1] - sec.segments[:, 0], axis=1).sum()
        theirs = np.linalg.norm(ref[:, 1] - ref[:, 0], axis=1).sum()
        assert ours == pytest.approx(theirs, rel=1e-9)
        assert sec.loop_count == loops, y
    sec = horizontal_section(body.mesh.vertices, body.mesh.faces, 0.5)
    left, right, gap = sec.enclosing(np.array([[LEG_X, 0.0], [-LEG_X, 0.0], [0.0, 0.0]]))
    assert left >= 0 and right >= 0 and left != right and gap == -1
    assert sec.hull_perimeter(left) == pytest.approx(ramanujan(LEG_R, LEG_R), rel=1e-4)


@pytest.fixture(scope="module")
def human_shape():
    from capture.subjects import HumanShape

    return HumanShape(chest_girth=1.02, waist_girth=0.88, hip_girth=1.02)


def test_parametric_human_girths_match_its_shape(human_shape):
    """Within a few % of the HumanShape figures. Those are the primitives' sections, not
    quite the blended surface: the hip primitive's rounded top still reaches out past the
    waist ellipse at its height (the surface's narrowest section, from the implicit
    function, is +3.4% on the nominal waist; the mesh matches that to 0.2%), and the hull
    around the hips takes in the thighs."""
    from capture.subjects import MeshingSettings, human_implicit, parametric_human

    s = parametric_human(human_shape, MeshingSettings(voxel=0.012))
    m = body_measurements(s.to_avatar())
    r = human_shape.resolved()
    assert m["chest_girth_m"] == pytest.approx(r["chest_girth"], rel=0.03)
    assert m["waist_girth_m"] == pytest.approx(r["waist_girth"], rel=0.045)
    assert m["hip_girth_m"] == pytest.approx(r["hip_girth"], rel=0.03)
    # crotch: the lowest point inside the body on the mid-plane x = 0; floor: the lowest
    # under the left foot, both from the implicit function (not the mesh)
    f = human_implicit(human_shape, MeshingSettings(voxel=0.012))

    def lowest_inside(x, ys, zs):
        yy, zz = np.meshgrid(ys, zs, indexing="ij")
        inside = f(np.stack([np.full(yy.size, x), yy.ravel(), zz.ravel()], 1)).reshape(yy.shape) < 0
        return ys[np.flatnonzero(inside.any(axis=1))[0]]

    knee = s.skeleton.rest_positions[s.skeleton.index["leftLowerLeg"], 1]
    crotch = lowest_inside(0.0, np.arange(knee, r["leg_length"] + 0.1, 0.25 * MM),
                           np.arange(-0.15, 0.15, 1 * MM))
    floor = lowest_inside(r["hip_width"] / 2, np.arange(-0.02, 0.03, 0.1 * MM),
                          np.arange(-0.1, 0.2, 1 * MM))
    assert m["inseam_m"] == pytest.approx(crotch - floor, abs=3 * MM)


def test_parametric_human_arms_down_still_has_a_chest(human_shape):
    """Arms hanging at 80 degrees touch the chest: the arm's triangles (by skinning) are
    left out of the torso hull instead of giving up or measuring around the arms."""
    from dataclasses import replace

    from capture.subjects import MeshingSettings, parametric_human

    shape = replace(human_shape, arm_angle=math.radians(80))
    m = body_measurements(parametric_human(shape, MeshingSettings(voxel=0.012)).to_avatar())
    assert m["chest_girth_m"] == pytest.approx(human_shape.resolved()["chest_girth"], rel=0.03)


# --------------------------------------------------------------------------- timeline

DAYS = [  # (offset in days, body changes), added out of date order
    (2, dict(crotch=BASE["crotch"] + 0.012, height=BASE["height"] + 0.012,
             hip=(0.19, 0.135), waist=(0.165, 0.11), chest=(0.18, 0.125))),
    (0, {}),
    (1, dict(hip=(0.19, 0.135), waist=(0.17, 0.11))),
]
DAMAGED_DAY = 1.5


def preview_image(day: float) -> np.ndarray:
    img = np.zeros((96, 64, 3), np.uint8)
    img[..., 0] = int(40 + 60 * day)
    img[20:80, 22:42] = (230, 200, 170)  # a "person"
    return img


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    lib = Library.open(tmp_path_factory.mktemp("timeline") / "lib", create=True)
    lib.add_subject("ana", display_name="Ana")
    for day, changes in DAYS:
        lib.add_capture("ana", girth_body(**changes), T0 + timedelta(days=day), preview=preview_image(day))
    bad = lib.add_capture("ana", girth_body(), T0 + timedelta(days=DAMAGED_DAY),
                          preview=preview_image(DAMAGED_DAY))
    glb = bad.path / AVATAR_FILE
    glb.write_bytes(glb.read_bytes()[:1000])  # truncated on disk
    return lib


@pytest.fixture(scope="module")
def report(library):
    return timeline_report(library, "ana")


def test_rows_in_date_order_with_known_changes(report):
    rows = report.rows
    assert [r.captured_at for r in rows] == sorted(r.captured_at for r in rows)
    assert len(rows) == 4 and len(report.readable) == 3
    day0, day1, day2 = report.readable
    t0, t1, t2 = (truth(**c) for _, c in sorted(DAYS, key=lambda d: d[0]))
    assert day0.compared_with is None and all(v is None for v in day0.changes.values())
    assert day1.compared_with == day0.capture
    assert day2.compared_with == day1.capture  # skips the damaged capture between them
    for row, prev, now in ((day1, t0, t1), (day2, t1, t2)):
        assert row.changes["height_m"] == pytest.approx(now["height_m"] - prev["height_m"], abs=1e-6)
        assert row.changes["inseam_m"] == pytest.approx(now["inseam_m"] - prev["inseam_m"], abs=0.5 * MM)
        for key in ("chest_girth_m", "waist_girth_m", "hip_girth_m"):
            assert row.changes[key] == pytest.approx(now[key] - prev[key], abs=0.01 * now[key]), key
            assert row.changes[key] == pytest.approx(now[key] - prev[key], abs=0.1 * MM), key
        assert row.changes["volume_m3"] == pytest.approx(now["volume_m3"] - prev["volume_m3"], abs=1e-7)
    # the legs grew 12 mm between day 1 and day 2: the thigh bone (hip joint to knee)
    assert day2.changes[BONE_PREFIX + "leftLowerLeg"] == pytest.approx(0.012, abs=1e-6)
    assert day2.changes[BONE_PREFIX + "rightLowerLeg"] == pytest.approx(0.012, abs=1e-6)
    assert day2.changes[BONE_PREFIX + "spine"] == pytest.approx(0.0, abs=1e-6)
    assert report.keys[:8] == ("height_m", "arm_span_m", "inseam_m", "chest_girth_m",
                                            "waist_girth_m", "hip_girth_m", "volume_m3",
                                            "surface_area_m2")
    assert len(report.bone_keys) == len(CANONICAL_BONES) - 1


def test_damaged_capture_is_listed_with_its_error(report):
    (bad,) = report.damaged
    assert bad.captured_at == T0 + timedelta(days=DAMAGED_DAY)
    assert "truncated" in bad.error and AVATAR_FILE in bad.error
    assert all(v is None for v in bad.values.values())
    doc = json.loads(json.dumps(report.to_json(), allow_nan=False))
    assert [c["error"] is not None for c in doc] == [False, False, True, False]
    assert doc[1]["changes"]["waist_girth_m"] == pytest.approx(report.readable[1].changes["waist_girth_m"])
    assert doc[3]["compared_with"] == report.readable[1].capture
    # capture.json's shape: bone lengths in one dict, for values and changes alike
    assert doc[3]["bone_lengths_m"]["leftLowerLeg"] == pytest.approx(0.432, abs=1e-6)
    assert doc[3]["changes"]["bone_lengths_m"]["leftLowerLeg"] == pytest.approx(0.012, abs=1e-6)
    assert doc[2]["height_m"] is None and doc[2]["preview"].endswith("preview.png")


def test_plot_is_a_real_image(report, tmp_path):
    path = write_plot(report, tmp_path / "timeline.png")
    img = np.asarray(Image.open(path).convert("RGB"))
    h, w, _ = img.shape
    assert 600 <= w <= 3000 and 400 <= h <= 2000
    ink = (img.astype(int).sum(axis=2) < 600).mean()  # anything clearly not white
    assert 0.02 < ink < 0.6
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50  # lines in several colours, text
    # the damaged capture's red dotted marker is drawn
    red = (img[..., 0] > 170) & (img[..., 1] < 90) & (img[..., 2] < 90)
    assert red.sum() > 50


def test_html_embeds_previews_plot_and_values(library, report, tmp_path):
    path = write_html(report, tmp_path / "timeline.html")
    page = path.read_text("utf-8")
    previews = [r.preview for r in report.rows if r.preview is not None]
    assert len(previews) == 4  # the damaged capture's preview is still there
    assert page.count("<img") == len(previews) + 1  # plus the plot
    for p in previews:
        assert base64.b64encode(p.read_bytes()).decode() in page
    assert page.count('alt="timeline plot"') == 1
    day0, day1, day2 = report.readable
    assert f"{day2.values['height_m']:.4f}" in page and "+12.0" in page
    assert 'class="change up"' in page and 'class="change down"' in page  # waist: up, then down
    assert "truncated" in page
    assert "src=\"data:image/png;base64," in page and "file:" not in page


def test_html_without_plot_is_lighter(report):
    assert html_page(report, plot=False).count("<img") == 4


def test_table_text(report):
    text = format_table(report)
    lines = text.splitlines()
    assert "Ana (ana): 4 captures (1 damaged)" in lines[0]
    assert any("DAMAGED" in ln and "truncated" in ln for ln in lines)
    day2 = [ln for ln in lines if ln.startswith("2026-03-04 08:30")][0]
    assert "+12.0" in day2  # height and inseam, mm
    assert "leftLowerLeg" in text


def test_cli_prints_changes_and_writes_plot_and_page(library, tmp_path, capsys):
    png, page = tmp_path / "t.png", tmp_path / "t.html"
    rc = main(["library", "timeline", "ana", "--library", str(library.root), "--plot", str(png),
               "--html", str(page)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "+12.0" in out and "DAMAGED" in out
    assert f"wrote plot {png}" in out and f"wrote page {page}" in out
    assert Image.open(png).size[0] > 600 and page.read_text("utf-8").count("<img") == 5

    rc = main(["library", "timeline", "ana", "--library", str(library.root), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and [c["capture"] for c in doc] == [r.capture for r in timeline_report(library, "ana").rows]


def test_csv_reads_back_as_the_report(library, report, tmp_path, capsys):
    import csv

    path = write_csv(report, tmp_path / "t.csv")
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["capture"] for r in rows] == [r.capture for r in report.rows]
    assert list(rows[0])[:4] == ["subject", "capture", "captured_at", "error"]
    assert set(rows[0]) == {"subject", "capture", "captured_at", "error", *report.keys,
                            *(f"change.{k}" for k in report.keys)}
    for got, row in zip(rows, report.rows):
        assert got["subject"] == "ana" and got["captured_at"] == row.to_json()["captured_at"]
        for key in report.keys:
            for cell, value in ((got[key], row.values.get(key)), (got[f"change.{key}"], row.changes.get(key))):
                assert (cell == "") if value is None else (float(cell) == value), (key, cell, value)
    damaged = rows[2]
    assert "truncated" in damaged["error"] and damaged["height_m"] == ""
    assert rows[0]["change.height_m"] == "" and float(rows[3]["change.inseam_m"]) > 0.011
    rc = main(["library", "timeline", "ana", "--library", str(library.root), "--csv", str(tmp_path / "c.csv")])
    assert rc == 0 and f"wrote table {tmp_path / 'c.csv'}" in capsys.readouterr().out
    assert (tmp_path / "c.csv").read_bytes() == path.read_bytes()


def test_cli_unknown_subject(library, capsys):
    assert main(["library", "timeline", "nobody", "--library", str(library.root)]) == 2
    assert "nobody" in capsys.readouterr().err


def test_one_capture_and_no_body_figures(tmp_path):
    """A non-humanoid subject with one capture: girths are '-', the plot still draws."""
    lib = Library.open(tmp_path / "lib", create=True)
    lib.add_subject("tube")
    lib.add_capture("tube", tube_avatar(rings=6, segments=12), T0)
    rep = timeline_report(lib, "tube")
    assert rep.rows[0].values["chest_girth_m"] is None
    row = [ln for ln in format_table(rep).splitlines() if ln.startswith("2026-03-02 08:30")][0]
    assert row.split()[2:6] == ["1.8000", "-", "0.3000", "-"]  # height, arm span, no changes yet
    assert row.split()[6:8] == ["-", "-"]  # no inseam
    img = np.asarray(Image.open(write_plot(rep, tmp_path / "one.png")).convert("L"))
    assert (img < 200).mean() > 0.01
