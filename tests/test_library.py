"""The dated on-disk library: layout, validation, tolerant reading, crash safety (writers
SIGKILLed at each stage of a write) and concurrent writers."""

from __future__ import annotations

import hashlib
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest

from avatars import Avatar
from avatars.library import (
    CAPTURE_STAGES,
    SUBJECT_ID_RULE,
    TMP_DIR,
    Capture,
    DamagedCapture,
    InvalidCaptureId,
    InvalidSubjectId,
    Library,
    LibraryError,
    NoCapture,
    SubjectExists,
    TopologyMismatch,
    UnknownCapture,
    UnknownSubject,
    default_root,
)
from avatars.measurements import measure
from avatars.synthetic import tube_avatar
from motions import Skeleton

REPO = Path(__file__).resolve().parents[1]
WRITER = Path(__file__).with_name("library_writer.py")
T0 = datetime(2026, 12, 13, 10, 15, 0, tzinfo=UTC)


@pytest.fixture(scope="module")
def tube() -> Avatar:
    return tube_avatar(meta={"sensor": "synthetic", "pipeline_version": "test"})


@pytest.fixture
def lib(tmp_path) -> Library:
    return Library.open(tmp_path / "lib", create=True)


@pytest.fixture
def alice(lib, tube) -> Library:
    """A library with subject 'alice' and one capture at T0."""
    lib.add_subject("alice", "Alice A.")
    lib.add_capture("alice", tube, T0)
    return lib


def tree(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` (relative), with file contents (None for folders)."""
    return {p.relative_to(root).as_posix(): (p.read_bytes() if p.is_file() else None)
            for p in sorted(root.rglob("*"))}


def stable_tree(root: Path) -> dict[str, bytes | None]:
    """:func:`tree` without the lock file and the writers' staging area."""
    return {k: v for k, v in tree(root).items()
            if k != ".lock" and k != TMP_DIR and not k.startswith(TMP_DIR + "/")}


def staging_entries(lib: Library) -> list[str]:
    tmp = lib.root / TMP_DIR
    return sorted(os.listdir(tmp)) if tmp.exists() else []


def assert_same_avatar(a: Avatar, b: Avatar) -> None:
    for name in ("vertices", "faces", "joints", "weights", "colors", "uv", "texture"):
        np.testing.assert_array_equal(getattr(a.mesh, name), getattr(b.mesh, name), err_msg=name)
    np.testing.assert_allclose(a.mesh.inverse_bind, b.mesh.inverse_bind, atol=1e-6)
    np.testing.assert_allclose(a.mesh.vertex_normals, b.mesh.vertex_normals, atol=1e-6)
    assert a.skeleton.names == b.skeleton.names
    np.testing.assert_array_equal(a.skeleton.parents, b.skeleton.parents)
    np.testing.assert_allclose(a.skeleton.rest_translation, b.skeleton.rest_translation,
                               atol=1e-6)


def glb_path(capture: Capture) -> Path:
    return capture.path / "avatar.glb"


# --------------------------------------------------------------------------- opening


def test_open_missing_root_names_path(tmp_path):
    with pytest.raises(LibraryError, match="does not exist") as err:
        Library.open(tmp_path / "nowhere")
    assert str(tmp_path / "nowhere") in str(err.value)
    assert not (tmp_path / "nowhere").exists()


def test_create_makes_layout(tmp_path):
    lib = Library.open(tmp_path / "new", create=True)
    assert json.loads((lib.root / "library.json").read_text()) == {"format": 1}
    assert (lib.root / "subjects").is_dir()
    assert lib.subjects() == []
    again = Library.open(tmp_path / "new", create=True)  # idempotent
    assert again.root == lib.root


def test_folder_without_library_json(tmp_path):
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "holiday.jpg").write_bytes(b"x")
    with pytest.raises(LibraryError, match="library.json is missing"):
        Library.open(tmp_path / "plain")
    with pytest.raises(LibraryError, match="not empty"):
        Library.open(tmp_path / "plain", create=True)
    assert os.listdir(tmp_path / "plain") == ["holiday.jpg"]


@pytest.mark.parametrize("content, problem", [('{"format": 2}', "format 2 is not supported"),
                                              ("{oops", "not valid JSON"),
                                              ("[1]", "expected a JSON object")])
def test_bad_library_json(lib, content, problem):
    (lib.root / "library.json").write_text(content)
    with pytest.raises(LibraryError, match=problem) as err:
        Library.open(lib.root)
    assert "library.json" in str(err.value)


def test_default_root(monkeypatch, tmp_path):
    monkeypatch.delenv("AVATAR_LIBRARY", raising=False)
    assert default_root() == Path("avatar-library")
    monkeypatch.setenv("AVATAR_LIBRARY", str(tmp_path / "x"))
    assert default_root() == tmp_path / "x"


# --------------------------------------------------------------------------- subjects


def test_subjects_sorted_with_fields(lib):
    lib.add_subject("zoe")
    made = lib.add_subject("bob-2", "Bob Two", notes="left-handed")
    lib.add_subject("al_1")
    assert [s.id for s in lib.subjects()] == ["al_1", "bob-2", "zoe"]
    bob = lib.subject("bob-2")
    assert (bob.display_name, bob.notes, bob.error) == ("Bob Two", "left-handed", None)
    assert bob.created == made.created and bob.created.tzinfo is not None
    assert abs(bob.created - datetime.now(UTC)) < timedelta(minutes=1)
    assert bob.path == lib.root / "subjects" / "bob-2"
    assert (bob.path / "captures").is_dir()
    assert lib.subject("zoe").display_name == "zoe"
    assert lib.captures("zoe") == []


def test_add_existing_subject_refused(lib):
    lib.add_subject("bob")
    with pytest.raises(SubjectExists, match="'bob' already exists"):
        lib.add_subject("bob", "Other Bob")
    assert lib.subject("bob").display_name == "bob"


def test_unknown_subject(lib, tube):
    with pytest.raises(UnknownSubject, match="'carol'"):
        lib.captures("carol")
    with pytest.raises(UnknownSubject, match="'carol'"):
        lib.add_capture("carol", tube, T0)
    assert stable_tree(lib.root) == {"library.json": b'{\n  "format": 1\n}\n', "subjects": None}


BAD_IDS = ["../x", "a/b", "", "a" * 65, "Alice", 42, None, "-lead", "_lead", "a b", ".",
           "..", "a\x00", "ü", "a\\b"]


@pytest.mark.parametrize("bad", BAD_IDS, ids=repr)
def test_bad_subject_id_refused_and_nothing_created(alice, tube, bad):
    before = tree(alice.root)
    capture_id = alice.latest("alice").id
    calls = [lambda: alice.add_subject(bad), lambda: alice.captures(bad),
             lambda: alice.add_capture(bad, tube, T0 + timedelta(days=1)),
             lambda: alice.load((bad, capture_id)), lambda: alice.latest(bad),
             lambda: alice.timeline(bad)]
    for call in calls:
        with pytest.raises(InvalidSubjectId) as err:
            call()
        assert repr(bad) in str(err.value)
        if isinstance(bad, str):
            assert SUBJECT_ID_RULE in str(err.value)
    assert tree(alice.root) == before


def test_longest_subject_id_accepted(lib):
    assert lib.add_subject("a" * 64).id == "a" * 64


BAD_CAPTURE_IDS = ["../../library.json", "2026-12-13T101500Z/..", "latest", "",
                   "2026-13-13T101500Z", "2026-12-13T101500Z-0", "2026-12-13T101500",
                   "2026-12-13T10:15:00Z", ".tmp", 7]


@pytest.mark.parametrize("bad", BAD_CAPTURE_IDS, ids=repr)
def test_bad_capture_id_refused(alice, bad):
    before = tree(alice.root)
    for call in (lambda: alice.load(("alice", bad)), lambda: alice.capture("alice", bad),
                 lambda: alice.load("alice", bad)):
        with pytest.raises(InvalidCaptureId) as err:
            call()
        assert repr(bad) in str(err.value)
    assert tree(alice.root) == before


def test_unknown_capture(alice):
    with pytest.raises(UnknownCapture, match="2020-01-01T000000Z"):
        alice.load(("alice", "2020-01-01T000000Z"))


# --------------------------------------------------------------------------- captures


def test_captures_sorted_and_latest(lib, tube):
    lib.add_subject("bob")
    times = [T0 + timedelta(days=d) for d in (3, 1, 2)]
    for t in times:
        lib.add_capture("bob", tube, t)
    listed = lib.captures("bob")
    assert [c.captured_at for c in listed] == sorted(times)
    assert [c.id for c in listed] == ["2026-12-14T101500Z", "2026-12-15T101500Z",
                                      "2026-12-16T101500Z"]
    assert lib.latest("bob").id == "2026-12-16T101500Z"
    assert all(c.error is None for c in listed)


def test_latest_without_captures(lib):
    lib.add_subject("bob")
    with pytest.raises(NoCapture, match="'bob' has no readable capture"):
        lib.latest("bob")


def test_capture_id_is_utc_time_with_suffix(lib, tube):
    lib.add_subject("bob")
    plus_one = timezone(timedelta(hours=1))
    first = lib.add_capture("bob", tube, datetime(2026, 12, 13, 11, 15, 0, tzinfo=plus_one))
    second = lib.add_capture("bob", tube, "2026-12-13T10:15:00.250Z")
    third = lib.add_capture("bob", tube, "2026-12-13T10:15:00+00:00")
    assert [first.id, second.id, third.id] == ["2026-12-13T101500Z", "2026-12-13T101500Z-1",
                                               "2026-12-13T101500Z-2"]
    assert first.captured_at == T0 and first.captured_at.utcoffset() == timedelta(0)
    # Order: time first (second is 0.25 s later than third), then the suffix.
    assert [c.id for c in lib.captures("bob")] == [first.id, third.id, second.id]
    assert lib.latest("bob").id == second.id


def test_suffix_order_is_numeric(tmp_path):
    caps = [Capture("s", f"2026-12-13T101500Z{s}", T0, tmp_path) for s in ("-10", "-2", "")]
    assert [c.id[-3:] for c in sorted(caps, key=lambda c: c.sort_key)] == ["00Z", "Z-2", "-10"]


@pytest.mark.parametrize("when, problem", [
    (datetime(2026, 12, 13, 10, 15), "no time zone"),
    ("2026-12-13T10:15:00", "no time zone"),
    ("yesterday", "not an ISO-8601 time"),
    (1797201885, "expected a datetime"),
])
def test_bad_captured_at(alice, tube, when, problem):
    before = tree(alice.root)
    with pytest.raises(LibraryError, match=problem):
        alice.add_capture("alice", tube, when)
    assert tree(alice.root) == before


def test_load_round_trips(alice, tube):
    capture = alice.latest("alice")
    for ref in (capture, ("alice", capture.id)):
        back = alice.load(ref)
        assert_same_avatar(back, tube)
        assert back.meta["sensor"] == "synthetic"
        assert back.meta["subject"] == "alice" and back.meta["capture"] == capture.id
    assert_same_avatar(alice.load("alice", capture.id), tube)


def test_library_meta_keys_name_the_capture(alice, tube):
    loaded = alice.load(alice.latest("alice"))
    alice.add_subject("bob")
    copy = alice.add_capture("bob", loaded, T0 + timedelta(days=1), meta={"capture": "x"})
    record = json.loads((copy.path / "capture.json").read_text())
    assert record["meta"] == {"sensor": "synthetic", "pipeline_version": "test"}
    again = alice.load(copy)
    assert (again.meta["subject"], again.meta["capture"]) == ("bob", "2026-12-14T101500Z")
    assert again.meta["captured_at"] == "2026-12-14T10:15:00Z"


def test_capture_json_records_everything(lib, tube, tmp_path):
    lib.add_subject("bob")
    scans = tmp_path / "scan-src"
    (scans / "front").mkdir(parents=True)
    (scans / "front" / "depth.png").write_bytes(b"\x89PNG\r\n\x1a\nfake depth")
    (scans / "notes.txt").write_text("four poses")
    image = np.zeros((8, 6, 3), np.uint8)
    image[2:5, 1:4] = (200, 30, 30)
    capture = lib.add_capture("bob", tube, T0, preview=image, scans=scans,
                              meta={"pipeline_version": "1.2.3", "timings_s": {"fusion": 1.5}})
    record = json.loads((capture.path / "capture.json").read_text())
    assert record["format"] == 1
    assert (record["subject"], record["id"]) == ("bob", "2026-12-13T101500Z")
    assert record["captured_at"] == "2026-12-13T10:15:00Z"
    assert datetime.fromisoformat(record["written_at"]).tzinfo is not None
    assert record["pipeline_version"] == capture.pipeline_version
    assert record["skeleton"] == {"names": list(tube.skeleton.names),
                                  "parents": tube.skeleton.parents.tolist()}
    assert record["measurements"] == measure(tube)
    # Caller's meta merged over the avatar's.
    assert record["meta"] == {"sensor": "synthetic", "pipeline_version": "1.2.3",
                              "timings_s": {"fusion": 1.5}}
    assert capture.meta == record["meta"]
    assert sorted(record["files"]) == ["avatar.glb", "preview.png", "scans/front/depth.png",
                                       "scans/notes.txt"]
    for rel, entry in record["files"].items():
        data = (capture.path / rel).read_bytes()
        assert entry == {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    assert (capture.path / "scans" / "notes.txt").read_text() == "four poses"
    from PIL import Image

    np.testing.assert_array_equal(np.asarray(Image.open(capture.path / "preview.png")), image)
    lib.verify(capture)


def test_preview_from_bytes_and_path(lib, tube, tmp_path):
    from PIL import Image

    png = tmp_path / "p.png"
    Image.fromarray(np.full((4, 4, 4), 9, np.uint8)).save(png)
    lib.add_subject("bob")
    a = lib.add_capture("bob", tube, T0, preview=png.read_bytes())
    b = lib.add_capture("bob", tube, T0 + timedelta(hours=1), preview=png)
    assert (a.path / "preview.png").read_bytes() == png.read_bytes()
    assert (b.path / "preview.png").read_bytes() == png.read_bytes()
    with pytest.raises(LibraryError, match="not a PNG"):
        lib.add_capture("bob", tube, T0, preview=b"GIF89a")
    with pytest.raises(LibraryError, match=r"\(H, W, 3 or 4\) uint8"):
        lib.add_capture("bob", tube, T0, preview=np.zeros((4, 4), np.float32))
    assert len(lib.captures("bob")) == 2


def test_meta_must_be_json_ready(alice, tube):
    with pytest.raises(LibraryError, match="meta: not JSON-ready"):
        alice.add_capture("alice", tube, T0, meta={"bad": object()})
    assert len(alice.captures("alice")) == 1


def test_bad_meta_and_scans(alice, tube, tmp_path):
    with pytest.raises(LibraryError, match="meta must be a dict"):
        alice.add_capture("alice", tube, T0, meta=[("a", 1)])
    with pytest.raises(LibraryError, match="not a folder"):
        alice.add_capture("alice", tube, T0, scans=tmp_path / "absent")
    with pytest.raises(LibraryError, match="must be an avatars.Avatar"):
        alice.add_capture("alice", "avatar.glb", T0)
    assert len(alice.captures("alice")) == 1


def test_timeline(alice, tube):
    other = tube_avatar(height=1.9, meta={})
    alice.add_capture("alice", other, T0 + timedelta(days=7))
    rows = alice.timeline("alice")
    assert [r["capture"] for r in rows] == ["2026-12-13T101500Z", "2026-12-20T101500Z"]
    assert rows[0]["captured_at"] == "2026-12-13T10:15:00Z"
    assert rows[0]["height_m"] == pytest.approx(1.8, abs=1e-6)
    assert rows[1]["height_m"] == pytest.approx(1.9, abs=1e-6)
    assert rows[1]["bone_lengths_m"]["joint1"] == pytest.approx(1.9 / 4)
    assert set(rows[0]) >= {"capture", "captured_at", "height_m", "arm_span_m", "inseam_m",
                            "surface_area_m2", "volume_m3", "bone_lengths_m", "error", "changes"}
    assert rows[1]["changes"]["height_m"] == pytest.approx(0.1, abs=1e-6)
    assert rows[0]["error"] is None
    json.dumps(rows, allow_nan=False)


# --------------------------------------------------------------------------- topology


def renamed_joint(avatar: Avatar, index: int, name: str) -> Avatar:
    s = avatar.skeleton
    names = list(s.names)
    names[index] = name
    return Avatar(avatar.mesh, Skeleton(names, s.parents, s.rest_translation, s.rest_rotation))


def test_topology_mismatch_refused(alice, tube):
    before = tree(alice.root)
    with pytest.raises(TopologyMismatch, match="joint 2 is 'spine' here but 'joint2'") as err:
        alice.add_capture("alice", renamed_joint(tube, 2, "spine"), T0 + timedelta(days=1))
    assert "'alice'" in str(err.value) and "2026-12-13T101500Z" in str(err.value)
    extra = r"joint 4 'joint4' exists only in this skeleton \(the other has 4 joints\)"
    with pytest.raises(TopologyMismatch, match=extra):
        alice.add_capture("alice", tube_avatar(joints=5), T0 + timedelta(days=1))
    assert tree(alice.root) == before
    # Bone lengths may differ: same topology, taller subject.
    alice.add_capture("alice", tube_avatar(height=2.0), T0 + timedelta(days=1))


# --------------------------------------------------------------------------- damage


@pytest.fixture
def two_subjects(alice, tube) -> Library:
    alice.add_capture("alice", tube, T0 + timedelta(days=1))
    alice.add_subject("bob")
    alice.add_capture("bob", tube, T0)
    return alice


def assert_bob_fine(lib: Library, tube: Avatar) -> None:
    assert [s.id for s in lib.subjects()] == ["alice", "bob"]
    assert_same_avatar(lib.load(lib.latest("bob")), tube)


def test_truncated_glb(two_subjects, tube):
    lib = two_subjects
    newest = lib.latest("alice")
    path = glb_path(newest)
    size = path.stat().st_size
    path.write_bytes(path.read_bytes()[:1000])
    listed = {c.id: c for c in lib.captures("alice")}
    error = listed[newest.id].error
    assert str(path) in error and f"truncated: expected {size} bytes, found 1000" in error
    with pytest.raises(DamagedCapture, match=f"expected {size} bytes, found 1000") as err:
        lib.load(newest)
    assert str(path) in str(err.value)
    assert lib.latest("alice").id == "2026-12-13T101500Z"  # falls back to the older one
    assert_same_avatar(lib.load(lib.latest("alice")), tube)
    assert [r["error"] is None for r in lib.timeline("alice")] == [True, False]
    assert_bob_fine(lib, tube)


def test_overwritten_glb_bytes(two_subjects, tube):
    lib = two_subjects
    capture = lib.latest("alice")
    path = glb_path(capture)
    data = bytearray(path.read_bytes())
    data[len(data) // 2: len(data) // 2 + 16] = bytes(16)
    path.write_bytes(bytes(data))
    with pytest.raises(DamagedCapture, match="checksum mismatch") as err:
        lib.load(capture)
    assert str(path) in str(err.value)
    with pytest.raises(DamagedCapture, match="checksum mismatch"):
        lib.verify(capture)
    assert_bob_fine(lib, tube)


def test_glb_that_does_not_parse(two_subjects, tube):
    """A consistent record of a broken file (e.g. written by a buggy tool) is caught by
    the glTF reader and reported with the file name."""
    lib = two_subjects
    capture = lib.latest("alice")
    path = glb_path(capture)
    garbage = b"glTF" + bytes(200)
    path.write_bytes(garbage)
    record_path = capture.path / "capture.json"
    record = json.loads(record_path.read_text())
    record["files"]["avatar.glb"] = {"bytes": len(garbage),
                                     "sha256": hashlib.sha256(garbage).hexdigest()}
    record_path.write_text(json.dumps(record))
    with pytest.raises(DamagedCapture, match="does not parse as glTF") as err:
        lib.load(capture)
    assert str(path) in str(err.value)
    assert_bob_fine(lib, tube)


def test_missing_glb(two_subjects, tube):
    lib = two_subjects
    capture = lib.latest("alice")
    glb_path(capture).unlink()
    assert "avatar.glb: missing" in lib.capture("alice", capture.id).error
    with pytest.raises(DamagedCapture, match="avatar.glb: missing"):
        lib.load(capture)
    assert_bob_fine(lib, tube)


@pytest.mark.parametrize("content, problem", [
    (b"{not json", "not valid JSON"),
    (b"", "not valid JSON"),
    (b'{"format": 1}', "records None/None"),
    (b"\xff\xfe", "not UTF-8"),
    (None, "capture.json: missing"),
])
def test_corrupt_capture_json_listed_with_error(two_subjects, tube, content, problem):
    lib = two_subjects
    capture = lib.latest("alice")
    record = capture.path / "capture.json"
    if content is None:
        record.unlink()
    else:
        record.write_bytes(content)
    listed = lib.captures("alice")
    assert [c.id for c in listed] == ["2026-12-13T101500Z", capture.id]
    damaged = listed[1]
    assert str(record) in damaged.error and problem in damaged.error
    assert damaged.captured_at == capture.captured_at  # from the folder name
    with pytest.raises(DamagedCapture, match="capture.json"):
        lib.load(damaged)
    assert lib.timeline("alice")[1]["error"] == damaged.error
    assert lib.latest("alice").id == "2026-12-13T101500Z"
    # Writing goes on: topology is checked against the readable capture.
    new = lib.add_capture("alice", tube, T0 + timedelta(days=5))
    assert lib.latest("alice").id == new.id
    assert_bob_fine(lib, tube)


def test_capture_json_time_must_match_folder(alice):
    capture = alice.latest("alice")
    path = capture.path / "capture.json"
    record = json.loads(path.read_text())
    record["captured_at"] = "2031-01-01T00:00:00Z"
    path.write_text(json.dumps(record))
    error = alice.capture("alice", capture.id).error
    assert "does not match the folder name '2026-12-13T101500Z'" in error
    assert str(path) in error


@pytest.mark.parametrize("content", [b"{oops", b'{"id": "someone-else", "created": "x"}',
                                     b'{"id": "alice"}', None])
def test_damaged_subject_json(two_subjects, tube, content):
    lib = two_subjects
    path = lib.root / "subjects" / "alice" / "subject.json"
    if content is None:
        path.unlink()
    else:
        path.write_bytes(content)
    subjects = lib.subjects()
    assert [s.id for s in subjects] == ["alice", "bob"]
    assert str(path) in subjects[0].error and "'alice'" in subjects[0].error
    assert subjects[1].error is None
    assert_same_avatar(lib.load(lib.latest("alice")), tube)  # its captures still load
    assert_bob_fine(lib, tube)


def test_strays_ignored(alice):
    (alice.root / "subjects" / "Not-An-Id").mkdir()
    (alice.root / "subjects" / "notes.txt").write_text("x")
    (alice.root / "subjects" / "alice" / "captures" / "draft").mkdir()
    assert [s.id for s in alice.subjects()] == ["alice"]
    assert [c.id for c in alice.captures("alice")] == ["2026-12-13T101500Z"]


# --------------------------------------------------------------------------- writer internals


def test_stage_hook_sees_every_stage_in_order(lib, tube):
    seen: list[str] = []
    hooked = Library.open(lib.root, stage_hook=seen.append)
    hooked.add_subject("bob")
    assert seen == ["subject-locked", "subject-staged", "subject-after-rename"]
    seen.clear()
    hooked.add_capture("bob", tube, T0)
    assert tuple(seen) == CAPTURE_STAGES


def test_python_error_while_writing_leaves_nothing(alice, tube):
    before = stable_tree(alice.root)

    def fail(stage):
        if stage == "glb-written":
            raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space left"):
        Library.open(alice.root, stage_hook=fail).add_capture("alice", tube, T0)
    assert stable_tree(alice.root) == before
    assert staging_entries(alice) == []


def test_stale_staging_ignored_then_cleaned(alice, tube):
    stale = alice.root / TMP_DIR / "deadbeef"
    (stale / "scans").mkdir(parents=True)
    (stale / "avatar.glb").write_bytes(b"half")
    assert [c.id for c in alice.captures("alice")] == ["2026-12-13T101500Z"]
    alice.add_capture("alice", tube, T0 + timedelta(days=1))
    assert staging_entries(alice) == []


def test_threads_write_concurrently(alice, tube):
    errors: list[BaseException] = []

    def write(when):
        try:
            Library.open(alice.root).add_capture("alice", tube, when)
        except BaseException as exc:  # reported to the main thread below
            errors.append(exc)

    when = T0 + timedelta(days=2)
    threads = [threading.Thread(target=write, args=(when,)) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert errors == []
    ids = [c.id for c in alice.captures("alice")]
    assert ids == ["2026-12-13T101500Z", "2026-12-15T101500Z", "2026-12-15T101500Z-1",
                   "2026-12-15T101500Z-2"]
    for capture_id in ids:
        alice.load(("alice", capture_id))


# --------------------------------------------------------------------------- subprocesses


class Writer:
    """``tests/library_writer.py`` in a subprocess; its stdout lines in a queue."""

    def __init__(self, *args: str, **env: str):
        full_env = {**os.environ, "PYTHONPATH": str(REPO), **env}
        self.proc = subprocess.Popen([sys.executable, str(WRITER), *args], env=full_env,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def wait_for(self, prefix: str, timeout: float = 30.0) -> str:
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self.lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                self.kill()
                raise AssertionError(f"writer never printed {prefix!r}; saw {self.seen}") from None
            if line is None:
                err = self.proc.stderr.read()
                raise AssertionError(f"writer ended before {prefix!r}; saw {self.seen}; "
                                     f"stderr: {err}")
            self.seen.append(line)
            if line.startswith(prefix):
                return line

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def finish(self, timeout: float = 30.0) -> str:
        """Wait for a normal exit; returns the id printed after DONE."""
        done = self.wait_for("DONE", timeout)
        assert self.proc.wait(timeout) == 0, self.proc.stderr.read()
        return done.split()[1]


KILL_POINTS = ["locked",                # lock held, nothing written
               "staging-created",       # empty staging folder
               "glb-written",
               "capture-json-written",  # every file staged, folder not yet fsynced
               "before-rename",
               "after-rename"]          # in place, parent folder not yet fsynced


@pytest.mark.parametrize("stage", KILL_POINTS)
def test_sigkill_during_add_capture(alice, tube, stage):
    first = alice.latest("alice")
    before = stable_tree(alice.root)
    writer = Writer("capture", str(alice.root), "alice", "2026-12-14T08:00:00Z",
                    LIBRARY_WRITER_PAUSE_AT=stage)
    writer.wait_for(f"PAUSED {stage}")
    writer.kill()
    assert writer.proc.returncode == -signal.SIGKILL

    lib = Library.open(alice.root)
    listed = lib.captures("alice")
    after = stable_tree(lib.root)
    if stage == "after-rename":  # the new state, complete
        assert [c.id for c in listed] == [first.id, "2026-12-14T080000Z"]
        assert all(c.error is None for c in listed)
        assert_same_avatar(lib.load(listed[1]), tube)
        prefix = "subjects/alice/captures/2026-12-14T080000Z"
        after = {k: v for k, v in after.items() if not k.startswith(prefix)}
    else:  # the old state
        assert [c.id for c in listed] == [first.id]
    assert after == before  # earlier captures byte-identical, nothing partial visible
    assert_same_avatar(lib.load(first), tube)
    assert len(staging_entries(lib)) == (stage in KILL_POINTS[1:5])

    # The crashed writer's lock died with it; the next writer cleans up.
    nxt = lib.add_capture("alice", tube, "2026-12-15T08:00:00Z")
    assert staging_entries(lib) == []
    assert lib.latest("alice").id == nxt.id
    assert_same_avatar(lib.load(nxt), tube)


def test_sigkill_during_add_subject(alice, tube):
    before = stable_tree(alice.root)
    writer = Writer("subject", str(alice.root), "carol",
                    LIBRARY_WRITER_PAUSE_AT="subject-staged")
    writer.wait_for("PAUSED subject-staged")
    writer.kill()
    lib = Library.open(alice.root)
    assert [s.id for s in lib.subjects()] == ["alice"]
    assert stable_tree(lib.root) == before
    assert len(staging_entries(lib)) == 1
    assert lib.add_subject("carol").error is None
    assert staging_entries(lib) == []
    assert [s.id for s in lib.subjects()] == ["alice", "carol"]


@pytest.mark.parametrize("same_time", [False, True], ids=["different-times", "same-time"])
def test_processes_write_concurrently(alice, tube, tmp_path, same_time):
    go = tmp_path / "go"
    times = ["2026-12-20T09:00:00Z", "2026-12-20T09:00:00Z" if same_time
             else "2026-12-21T09:00:00Z"]
    # Each writer holds the lock 0.3 s after staging its glb, so whichever gets the lock
    # second must wait for the first.
    writers = [Writer("capture", str(alice.root), "alice", t, LIBRARY_WRITER_GO=str(go),
                      LIBRARY_WRITER_HOLD="glb-written:0.3") for t in times]
    for w in writers:
        w.wait_for("READY")
    go.touch()
    ids = [w.finish() for w in writers]
    expected = ({"2026-12-20T090000Z", "2026-12-20T090000Z-1"} if same_time
                else {"2026-12-20T090000Z", "2026-12-21T090000Z"})
    assert set(ids) == expected

    # Serialised: one writer's locked..done interval ends before the other's begins.
    spans = []
    for w in writers:
        stamps = {line.split()[1]: float(line.split()[2]) for line in w.seen
                  if line.startswith("STAGE")}
        spans.append((stamps["locked"], stamps["done"]))
    spans.sort()
    assert spans[0][1] <= spans[1][0], spans

    listed = alice.captures("alice")
    assert {c.id for c in listed} == expected | {"2026-12-13T101500Z"}
    for capture in listed:
        assert capture.error is None
        assert_same_avatar(alice.load(capture), tube)
    assert staging_entries(alice) == []


def test_clips_stored_with_a_capture_load_back(tmp_path):
    from avatars.synthetic import bend_clip_rotations
    from motions import Clip

    lib = Library.open(tmp_path / "lib", create=True)
    lib.add_subject("ann")
    a = tube_avatar(joints=3)
    clip = Clip(a.skeleton, 30.0, bend_clip_rotations(a.skeleton, 31), [[0, 0, 0]] * 31, name="bend")
    cap = lib.add_capture("ann", a, "2026-12-01T08:00:00Z", clips=[clip])
    avatar, clips = lib.load_animated(cap)
    assert [c.name for c in clips] == ["bend"] and clips[0].frame_count == 31
    assert np.allclose(clips[0].rotations, clip.rotations, atol=1e-6)
    assert avatar.meta["capture"] == cap.id
    assert lib.load(cap).mesh.vertex_count == avatar.mesh.vertex_count
    bare = lib.add_capture("ann", a, "2026-12-02T08:00:00Z")
    assert lib.load_animated(bare)[1] == []


def test_a_compressed_library_stores_new_captures_in_meshopt(tmp_path, capsys):
    """`avatar library compress meshopt`: captures added afterwards are meshopt GLBs
    (lossless: they load bit for bit as the avatar added), smaller; the one added before
    is untouched, byte for byte; `none` turns it off again."""
    from avatar_cli.main import main
    from avatars.synthetic import bend_clip_rotations
    from motions import Clip

    root = tmp_path / "lib"
    lib = Library.open(root, create=True)
    lib.add_subject("ann")
    a = tube_avatar(joints=3)
    clip = Clip(a.skeleton, 30.0, bend_clip_rotations(a.skeleton, 31), [[0, 0, 0]] * 31, name="bend")
    first = lib.add_capture("ann", a, "2026-12-01T08:00:00Z", clips=[clip])
    glb = next(root.glob("subjects/ann/captures/2026-12-01T080000Z/avatar.glb"))
    before = glb.read_bytes()
    assert lib.compression is None
    assert main(["library", "compress", "meshopt", "--library", str(root)]) == 0
    assert "from now on: compressed with meshopt" in capsys.readouterr().out
    assert Library.open(root).compression == "meshopt"
    second = lib.add_capture("ann", a, "2026-12-02T08:00:00Z", clips=[clip])
    packed = next(root.glob("subjects/ann/captures/2026-12-02T080000Z/avatar.glb"))
    assert b"EXT_meshopt_compression" in packed.read_bytes()[:4096]
    assert packed.stat().st_size < glb.stat().st_size
    assert glb.read_bytes() == before                       # the earlier capture untouched
    x, clips_x = lib.load_animated(first)
    y, clips_y = lib.load_animated(second)
    for name in ("vertices", "normals", "joints", "weights", "inverse_bind"):
        assert np.array_equal(getattr(x.mesh, name), getattr(y.mesh, name)), name
    assert np.array_equal(clips_x[0].rotations, clips_y[0].rotations)
    assert main(["library", "compress", "none", "--library", str(root)]) == 0
    third = lib.add_capture("ann", a, "2026-12-03T08:00:00Z")
    plain = next(root.glob("subjects/ann/captures/2026-12-03T080000Z/avatar.glb"))
    assert b"EXT_meshopt_compression" not in plain.read_bytes()[:4096] and lib.load(third).mesh.vertex_count
    with pytest.raises(LibraryError, match="compress: expected None or 'meshopt'"):
        lib.set_compression("zip")


# --------------------------------------------------------------------------- removing, editing, checking


@pytest.fixture
def family(alice, tube, tmp_path) -> Library:
    """alice with three captures (1.8, 1.85, 1.9 m; the middle one with a preview and
    scans), bob with one."""
    scans = tmp_path / "scans"
    scans.mkdir()
    (scans / "front.ply").write_bytes(b"ply\n" + bytes(range(256)) * 40)
    alice.add_capture("alice", tube_avatar(height=1.85, meta={}), T0 + timedelta(days=1),
                      preview=np.zeros((8, 8, 3), np.uint8), scans=scans)
    alice.add_capture("alice", tube_avatar(height=1.9, meta={}), T0 + timedelta(days=2))
    alice.add_subject("bob", "Bob B.")
    alice.add_capture("bob", tube, T0)
    return alice


def _without(snapshot: dict, prefix: str) -> dict:
    return {k: v for k, v in snapshot.items() if k != prefix and not k.startswith(prefix + "/")}


def test_remove_capture_leaves_everything_else_byte_identical(family, tube):
    lib = family
    before = stable_tree(lib.root)
    middle = "2026-12-14T101500Z"
    (lib.capture_path("alice", middle) / "lod").mkdir()          # a runtime cache in it
    (lib.capture_path("alice", middle) / "lod" / "x.npz").write_bytes(b"cache")
    removed = lib.remove_capture("alice", middle)
    assert removed.id == middle and removed.error is None
    assert [c.id for c in lib.captures("alice")] == ["2026-12-13T101500Z", "2026-12-15T101500Z"]
    assert stable_tree(lib.root) == _without(before, f"subjects/alice/captures/{middle}")
    assert staging_entries(lib) == []                            # its files are gone too
    rows = lib.timeline("alice")                                 # changes skip the hole
    assert [r["capture"] for r in rows] == ["2026-12-13T101500Z", "2026-12-15T101500Z"]
    assert rows[1]["changes"]["height_m"] == pytest.approx(0.1, abs=1e-6)

    lib.remove_capture("alice", "2026-12-15T101500Z")            # the newest: latest falls back
    assert lib.latest("alice").id == "2026-12-13T101500Z"
    assert_same_avatar(lib.load(lib.latest("alice")), tube)
    assert_bob_fine(lib, tube)
    with pytest.raises(UnknownCapture, match=middle):
        lib.remove_capture("alice", middle)
    kept = stable_tree(lib.root)
    for bad in ("../bob", "2026-12-13T101500Z/../..", ""):
        with pytest.raises(InvalidCaptureId):
            lib.remove_capture("alice", bad)
    with pytest.raises(InvalidSubjectId):
        lib.remove_capture("../alice", "2026-12-13T101500Z")
    with pytest.raises(UnknownSubject):
        lib.remove_capture("carol", "2026-12-13T101500Z")
    assert stable_tree(lib.root) == kept


def test_a_damaged_capture_can_be_removed(two_subjects, tube):
    lib = two_subjects
    newest = lib.latest("alice")
    glb_path(newest).write_bytes(b"garbage")
    assert lib.captures("alice")[-1].error is not None
    assert "truncated" in lib.remove_capture("alice", newest.id).error
    assert [c.id for c in lib.captures("alice")] == ["2026-12-13T101500Z"]
    assert_bob_fine(lib, tube)


def test_remove_subject_erases_every_trace(family, tube):
    lib = family
    before = stable_tree(lib.root)
    removed = lib.remove_subject("alice")
    assert removed.id == "alice" and removed.display_name == "Alice A."
    assert [s.id for s in lib.subjects()] == ["bob"]
    assert stable_tree(lib.root) == _without(before, "subjects/alice")
    assert staging_entries(lib) == []
    for path in lib.root.rglob("*"):                             # nothing of her is left
        assert "alice" not in path.as_posix()
        if path.is_file():
            assert b"alice" not in path.read_bytes(), path
    assert_same_avatar(lib.load(lib.latest("bob")), tube)
    with pytest.raises(UnknownSubject):
        lib.remove_subject("alice")
    with pytest.raises(InvalidSubjectId):
        lib.remove_subject("..")
    lib.add_subject("alice")                                     # the id is free again
    assert lib.captures("alice") == []


def test_update_subject_changes_only_what_is_asked(family):
    lib = family
    path = lib.root / "subjects" / "alice" / "subject.json"
    record = json.loads(path.read_text())
    record["clinic"] = "north"                                   # a field of a later version
    path.write_text(json.dumps(record))
    before = stable_tree(lib.root)
    seen: list[str] = []
    s = Library.open(lib.root, stage_hook=seen.append).update_subject("alice", display_name="Alice Ø")
    assert seen == ["edit-locked", "edit-staged", "edit-after-replace"]
    assert (s.display_name, s.notes, s.created) == ("Alice Ø", "", lib.subject("alice").created)
    s = lib.update_subject("alice", notes="left knee brace\nsince 2026-11")
    assert (s.display_name, s.notes) == ("Alice Ø", "left knee brace\nsince 2026-11")
    after = json.loads(path.read_text())
    assert after == {**record, "display_name": "Alice Ø", "notes": "left knee brace\nsince 2026-11"}
    assert _without(stable_tree(lib.root), "subjects/alice/subject.json") == \
        _without(before, "subjects/alice/subject.json")
    assert staging_entries(lib) == []
    for name, problem in [("", "empty"), ("  ", "empty"), ("Al\nice", "control characters"),
                          ("Al\x1bice", "control characters"), (3, "must be a string")]:
        with pytest.raises(LibraryError, match=problem):
            lib.update_subject("alice", display_name=name)
    with pytest.raises(LibraryError, match="control characters"):
        lib.update_subject("alice", notes="beep\x07")
    with pytest.raises(LibraryError, match="control characters"):
        lib.add_subject("dora", display_name="Do\rra")
    with pytest.raises(UnknownSubject):
        lib.update_subject("carol", display_name="Carol")
    path.write_bytes(b"{oops")
    with pytest.raises(LibraryError, match="cannot edit.*subject.json.*not valid JSON"):
        lib.update_subject("alice", display_name="Alice")
    assert path.read_bytes() == b"{oops"


def test_check_reads_back_every_file(family, tube):
    lib = family
    checked = lib.check(parse=True)
    assert [(c.subject_id, c.capture_id, c.problem) for c in checked] == [
        ("alice", "2026-12-13T101500Z", None), ("alice", "2026-12-14T101500Z", None),
        ("alice", "2026-12-15T101500Z", None), ("bob", "2026-12-13T101500Z", None)]
    middle = checked[1]
    assert middle.files == 3                                     # glb, preview, scans/front.ply
    assert middle.bytes == sum(p.stat().st_size for p in
                               lib.capture_path("alice", middle.capture_id).rglob("*")
                               if p.is_file() and p.name != "capture.json")
    seen = []
    assert len(lib.check(["bob"], progress=seen.append)) == 1 and seen[0].subject_id == "bob"
    with pytest.raises(UnknownSubject):
        lib.check(["carol"])

    folder = lib.capture_path("alice", "2026-12-14T101500Z")
    scan = folder / "scans" / "front.ply"
    data = bytearray(scan.read_bytes())
    data[100] ^= 1                                               # one flipped bit in a scan
    scan.write_bytes(bytes(data))
    problem = lib.check(["alice"])[1].problem
    assert str(scan) in problem and "checksum mismatch" in problem
    with pytest.raises(DamagedCapture, match="checksum mismatch"):
        lib.verify("alice", "2026-12-14T101500Z")
    scan.write_bytes(bytes(data[:50]))
    assert f"expected {len(data)} bytes, found 50" in lib.check(["alice"])[1].problem
    (folder / "preview.png").unlink()                            # checked in name order
    assert "preview.png: missing" in lib.check(["alice"])[1].problem

    # A glb whose bytes match its record but do not parse: found only by parsing.
    newest = lib.capture_path("alice", "2026-12-15T101500Z")
    glb = newest / "avatar.glb"
    junk = b"glTF" + bytes(glb.stat().st_size - 4)
    glb.write_bytes(junk)
    record = json.loads((newest / "capture.json").read_text())
    record["files"]["avatar.glb"]["sha256"] = hashlib.sha256(junk).hexdigest()
    record["files"]["../../bob/captures/2026-12-13T101500Z/avatar.glb"] = \
        record["files"]["avatar.glb"]
    (newest / "capture.json").write_text(json.dumps(record))
    assert "records a file outside the capture" in lib.check(["alice"])[2].problem
    del record["files"]["../../bob/captures/2026-12-13T101500Z/avatar.glb"]
    (newest / "capture.json").write_text(json.dumps(record))
    assert lib.check(["alice"])[2].problem is None
    assert "does not parse as glTF" in lib.check(["alice"], parse=True)[2].problem

    (lib.root / "subjects" / "bob" / "subject.json").write_bytes(b"[]")
    bob = lib.check(["bob"])
    assert [(c.capture_id, c.problem is None) for c in bob] == [(None, False),
                                                                ("2026-12-13T101500Z", True)]
    assert lib.unfinished_writes() == 0
    (lib.root / TMP_DIR).mkdir(exist_ok=True)
    (lib.root / TMP_DIR / "deadbeef").mkdir()
    assert lib.unfinished_writes() == 1


@pytest.mark.parametrize("stage", ["remove-locked", "remove-after-rename"])
@pytest.mark.parametrize("what", ["capture", "subject"])
def test_sigkill_during_remove(family, tube, stage, what):
    lib = family
    before = stable_tree(lib.root)
    target = ["alice", "2026-12-14T101500Z"] if what == "capture" else ["alice"]
    writer = Writer("remove", str(lib.root), *target, LIBRARY_WRITER_PAUSE_AT=stage)
    writer.wait_for(f"PAUSED {stage}")
    writer.kill()
    lib = Library.open(lib.root)
    gone = "subjects/alice" + ("/captures/2026-12-14T101500Z" if what == "capture" else "")
    if stage == "remove-locked":                                 # nothing happened
        assert stable_tree(lib.root) == before and staging_entries(lib) == []
    else:                                                        # gone, in one step
        assert stable_tree(lib.root) == _without(before, gone)
        assert len(staging_entries(lib)) == 1                    # its files, not listed
        subjects = [s.id for s in lib.subjects()]
        assert subjects == (["alice", "bob"] if what == "capture" else ["bob"])
    lib.add_capture("bob", tube, T0 + timedelta(days=9))         # the next writer cleans up
    assert staging_entries(lib) == []
    assert_same_avatar(lib.load(lib.latest("bob")), tube)


@pytest.mark.parametrize("stage", ["edit-staged", "edit-after-replace"])
def test_sigkill_during_edit(family, stage):
    lib = family
    writer = Writer("edit", str(lib.root), "alice", "Alice New", LIBRARY_WRITER_PAUSE_AT=stage)
    writer.wait_for(f"PAUSED {stage}")
    writer.kill()
    lib = Library.open(lib.root)
    s = lib.subject("alice")
    assert s.error is None
    assert s.display_name == ("Alice A." if stage == "edit-staged" else "Alice New")
    assert len(lib.captures("alice")) == 3


def test_remove_waits_for_a_writer_holding_the_lock(family, tube):
    lib = family
    writer = Writer("capture", str(lib.root), "alice", "2026-12-20T08:00:00Z",
                    LIBRARY_WRITER_HOLD="glb-written:0.5")
    writer.wait_for("STAGE glb-written")
    lib.remove_capture("alice", "2026-12-13T101500Z")
    removed_at = time.time()
    writer.finish()
    done_at = next(float(line.split()[2]) for line in writer.seen if line.startswith("STAGE done"))
    assert done_at <= removed_at
    assert [c.id for c in lib.captures("alice")] == ["2026-12-14T101500Z", "2026-12-15T101500Z",
                                                     "2026-12-20T080000Z"]
    assert all(c.error is None for c in lib.captures("alice"))


# --------------------------------------------------------------------------- importing another library


def test_import_merges_another_library_byte_for_byte(family, tube, tmp_path):
    src = family
    dst = Library.open(tmp_path / "station-b", create=True)
    dst.add_subject("bob", "Bob from B")
    dst.add_capture("bob", tube_avatar(height=1.7, meta={}), T0)       # the same second as src's bob
    before = stable_tree(dst.root)
    seen = []
    done = dst.import_from(src, progress=seen.append)
    assert seen == done
    assert [(i.subject_id, i.source_id, i.status, i.capture_id) for i in done] == [
        ("alice", "2026-12-13T101500Z", "copied", "2026-12-13T101500Z"),
        ("alice", "2026-12-14T101500Z", "copied", "2026-12-14T101500Z"),
        ("alice", "2026-12-15T101500Z", "copied", "2026-12-15T101500Z"),
        ("bob", "2026-12-13T101500Z", "renamed", "2026-12-13T101500Z-1")]
    after = stable_tree(dst.root)
    assert {k: v for k, v in after.items() if k in before} == before       # nothing here changed
    assert dst.subject("alice").display_name == "Alice A." and dst.subject("bob").display_name == "Bob from B"
    for item in done:                                                   # every file as it was
        mine, theirs = dst.capture(item.subject_id, item.capture_id), src.capture(item.subject_id, item.source_id)
        assert mine.files == theirs.files and mine.captured_at == theirs.captured_at
        for rel in theirs.files:
            assert (mine.path / rel).read_bytes() == (theirs.path / rel).read_bytes()
        record = json.loads((mine.path / "capture.json").read_text())
        assert record["imported_from"]["capture"] == item.source_id
        assert record["imported_from"]["library"] == str(src.root)
        assert_same_avatar(dst.load(mine), src.load(theirs))
        assert dst.load(mine).meta["capture"] == item.capture_id
    assert all(c.problem is None for c in dst.check(parse=True))
    assert [r["capture"] for r in dst.timeline("alice")] == [r["capture"] for r in src.timeline("alice")]
    assert staging_entries(dst) == []

    # Again: nothing is copied twice, renamed ones included; a new capture is.
    src.add_capture("alice", tube, T0 + timedelta(days=30))
    again = dst.import_from(src)
    assert [(i.status, i.capture_id) for i in again] == [
        ("identical", "2026-12-13T101500Z"), ("identical", "2026-12-14T101500Z"),
        ("identical", "2026-12-15T101500Z"), ("copied", "2027-01-12T101500Z"),
        ("identical", "2026-12-13T101500Z-1")]
    assert len(dst.captures("bob")) == 2
    with pytest.raises(LibraryError, match="is this library"):
        dst.import_from(Library.open(dst.root))
    with pytest.raises(UnknownSubject):
        dst.import_from(src, ["carol"])


def test_import_leaves_out_damaged_and_mismatched_captures(family, tube, tmp_path):
    src = family
    glb = glb_path(src.capture("alice", "2026-12-14T101500Z"))
    data = bytearray(glb.read_bytes())
    data[-5] ^= 1                                                      # same size, one bit off
    glb.write_bytes(bytes(data))
    dst = Library.open(tmp_path / "b", create=True)
    dst.add_subject("bob")
    dst.add_capture("bob", renamed_joint(tube, 1, "elsewhere"), T0 - timedelta(days=3))
    before = stable_tree(dst.root)
    done = {(i.subject_id, i.source_id): i for i in dst.import_from(src)}
    damaged = done[("alice", "2026-12-14T101500Z")]
    assert damaged.status == "damaged" and "checksum mismatch" in damaged.problem
    refused = done[("bob", "2026-12-13T101500Z")]
    assert refused.status == "refused" and "differs" in refused.problem
    assert [c.id for c in dst.captures("alice")] == ["2026-12-13T101500Z", "2026-12-15T101500Z"]
    assert [c.id for c in dst.captures("bob")] == ["2026-12-10T101500Z"]
    assert {k: v for k, v in stable_tree(dst.root).items() if k.startswith("subjects/bob")} == \
        {k: v for k, v in before.items() if k.startswith("subjects/bob")}
    assert staging_entries(dst) == []


@pytest.mark.parametrize("stage", ["import-staged", "import-after-rename"])
def test_sigkill_during_import(family, tube, tmp_path, stage):
    dst = Library.open(tmp_path / "b", create=True)
    writer = Writer("import", str(dst.root), str(family.root), LIBRARY_WRITER_PAUSE_AT=stage)
    writer.wait_for(f"PAUSED {stage}")
    writer.kill()
    dst = Library.open(dst.root)
    listed = dst.captures("alice")                                     # the subject came first
    assert [c.id for c in listed] == (["2026-12-13T101500Z"] if stage == "import-after-rename" else [])
    assert all(c.error is None for c in listed)
    done = dst.import_from(family)                                     # a rerun finishes the job
    assert [i.status for i in done] == (["identical"] if listed else []) + ["copied"] * (4 - len(listed))
    assert staging_entries(dst) == [] and all(c.problem is None for c in dst.check())
