"""The dated on-disk avatar library: subjects, their captures, and timelines.

Layout (DESIGN.md, "The on-disk library")::

    <library>/
      library.json                   {"format": 1} (and "compress": "meshopt" when set)
      subjects/<subject-id>/
        subject.json                 id, display_name, created (ISO UTC), notes
        captures/<UTC timestamp, e.g. 2026-12-13T101500Z>/
          avatar.glb                 the rigged avatar (glTF 2.0 binary)
          capture.json               provenance, files (size, sha256), skeleton, measurements
          preview.png                optional
          scans/                     optional
      .lock                          writers' lock file (filelock)
      .tmp/                          writers' staging folders; readers never look inside

Writing is atomic: a capture (or a new subject) is staged complete in
``.tmp/<uuid>/``, every file and the folder fsynced, then renamed into place in one
step and the parent folder fsynced. A crash at any moment leaves either the old state
or the new one; earlier captures are never opened for writing. Writers (threads or
processes) are serialised by ``filelock.FileLock`` on ``.lock``; a writer holding the
lock removes whatever a crashed writer left in ``.tmp``.

Reading is tolerant: a damaged ``subject.json`` or ``capture.json`` yields an entry with
``error`` set instead of an exception, so listing always works; :meth:`Library.load`
checks ``avatar.glb`` against the size and sha256 recorded in ``capture.json`` before
parsing it and raises :class:`DamagedCapture` naming the file and the problem.

Importing another library's captures (:meth:`Library.import_from`) copies each one as
it is, checked against its recorded sha256, and renames it into place the same way.

Removing is atomic too: a capture or a subject leaves the listing in one rename (into
``.tmp/``, under the lock) and its files are deleted after; a crash in between leaves
them in ``.tmp`` for the next writer to delete. Nothing else removes anything: adding,
editing and reading never touch another capture.

Names a user types are validated before they touch a path: subject ids must match
:data:`SUBJECT_ID_RULE`; capture ids must be names this library makes
(:data:`CAPTURE_ID_RULE`), so no path can leave the library root.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from motions import Skeleton, quat

from .avatar import Avatar
from .measurements import measure

FORMAT = 1
CAPTURE_FORMAT = 1
SUBJECT_FORMAT = 1

#: Subject ids: lower-case letters, digits, ``_`` and ``-``; 1 to 64 characters.
SUBJECT_ID_RULE = r"[a-z0-9][a-z0-9_-]{0,63}"
#: Capture ids: the UTC capture time, plus ``-N`` when that second is already taken.
CAPTURE_ID_RULE = r"\d{4}-\d{2}-\d{2}T\d{6}Z(?:-[1-9][0-9]{0,5})?"
CAPTURE_TIME_FORMAT = "%Y-%m-%dT%H%M%SZ"

LIBRARY_FILE = "library.json"
SUBJECTS_DIR = "subjects"
CAPTURES_DIR = "captures"
SUBJECT_FILE = "subject.json"
CAPTURE_FILE = "capture.json"
AVATAR_FILE = "avatar.glb"
PREVIEW_FILE = "preview.png"
SCANS_DIR = "scans"
LOCK_FILE = ".lock"
TMP_DIR = ".tmp"

#: Seconds a writer waits for the lock before giving up with a LibraryError.
LOCK_TIMEOUT_S = 120.0

#: The points of :meth:`Library.add_capture` (in order) and :meth:`Library.add_subject`
#: at which ``stage_hook`` is called. Test-only: crash-safety tests pause or kill the
#: writer at each of them.
CAPTURE_STAGES = ("locked", "staging-created", "glb-written", "preview-written",
                  "scans-written", "capture-json-written", "before-rename", "after-rename",
                  "done")
SUBJECT_STAGES = ("subject-locked", "subject-staged", "subject-after-rename")
#: The points of :meth:`Library.remove_capture` / :meth:`Library.remove_subject` and of
#: :meth:`Library.update_subject` at which ``stage_hook`` is called (test-only, as above).
REMOVE_STAGES = ("remove-locked", "remove-after-rename", "remove-done")
EDIT_STAGES = ("edit-locked", "edit-staged", "edit-after-replace")
#: The points of :meth:`Library.import_from` (per capture copied) for ``stage_hook``.
IMPORT_STAGES = ("import-locked", "import-staged", "import-after-rename")

#: Keys of ``Avatar.meta`` that the library sets: in avatar.glb and in loaded avatars they
#: name the capture (``subject``, ``capture``, ``captured_at``).
LIBRARY_META_KEYS = ("subject", "capture", "captured_at")

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_HASH_CHUNK = 1 << 20


# --------------------------------------------------------------------------- errors


class LibraryError(ValueError):
    """The library, a subject or a capture cannot be used as asked."""


class InvalidSubjectId(LibraryError):
    """A subject id breaks :data:`SUBJECT_ID_RULE`."""


class InvalidCaptureId(LibraryError):
    """A capture id is not a name this library makes."""


class UnknownSubject(LibraryError):
    """No subject with that id."""


class UnknownCapture(LibraryError):
    """No capture with that id."""


class SubjectExists(LibraryError):
    """``add_subject`` with an id that is taken."""


class TopologyMismatch(LibraryError):
    """A new capture's skeleton differs in joint names or parents from the subject's."""


class DamagedCapture(LibraryError):
    """A capture's files are missing, truncated, altered or do not parse."""


class NoCapture(LibraryError):
    """A subject has no readable capture."""


# --------------------------------------------------------------------------- records


@dataclass(frozen=True, eq=False)
class Subject:
    """One person in the library.

    created: timezone-aware UTC datetime, or None when subject.json is damaged.
    error: None, or what is wrong with subject.json (the subject's captures may still
        be readable).
    """

    id: str
    display_name: str
    created: datetime | None
    notes: str
    path: Path
    error: str | None = None


@dataclass(frozen=True, eq=False)
class Capture:
    """One dated capture of a subject, as recorded in its capture.json.

    captured_at: timezone-aware UTC datetime (from capture.json, or from the folder
        name when capture.json is damaged).
    meta: the avatar's metadata merged with the writer's (JSON-ready dict).
    measurements: :func:`avatars.measurements.measure` of the avatar (JSON-ready dict).
    files: {relative path: {"bytes": int, "sha256": hex str}} of every file written.
    skeleton: {"names": [...], "parents": [...]}; the topology all captures share.
    error: None, or what is wrong (naming the file); a capture with an error is
        listed but not used by :meth:`Library.latest`.
    """

    subject_id: str
    id: str
    captured_at: datetime
    path: Path
    meta: dict = field(default_factory=dict)
    measurements: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)
    skeleton: dict | None = None
    written_at: datetime | None = None
    pipeline_version: str | None = None
    error: str | None = None

    @property
    def sort_key(self) -> tuple:
        """Chronological order: capture time, then the ``-N`` suffix, then the id."""
        suffix = self.id.rpartition("Z-")[2] if "Z-" in self.id else "0"
        return (self.captured_at, int(suffix), self.id)


@dataclass(frozen=True)
class Checked:
    """What :meth:`Library.check` found for one capture, or for a subject's own record
    (``capture_id`` None).

    problem: None when sound, else what is wrong, naming the file.
    files, bytes: how many recorded files were read back, and their size in bytes.
    """

    subject_id: str
    capture_id: str | None
    problem: str | None
    files: int = 0
    bytes: int = 0

    def to_json(self) -> dict:
        return {"subject": self.subject_id, "capture": self.capture_id,
                "problem": self.problem, "files": self.files, "bytes": self.bytes}


@dataclass(frozen=True)
class Imported:
    """What :meth:`Library.import_from` did with one capture of the other library.

    status: "copied" (under the same id), "renamed" (the id was taken here by a
        different capture: copied under ``capture_id``), "identical" (already here with
        the same files: nothing written), "damaged" (it failed verification in the other
        library: not copied) or "refused" (its skeleton differs from the subject's
        captures here: not copied).
    capture_id: its id here (None when not copied and not already here).
    problem: why it was not copied, else None.
    """

    subject_id: str
    source_id: str
    status: str
    capture_id: str | None = None
    problem: str | None = None

    def to_json(self) -> dict:
        return {"subject": self.subject_id, "source": self.source_id, "status": self.status,
                "capture": self.capture_id, "problem": self.problem}


# --------------------------------------------------------------------------- helpers


def default_root() -> Path:
    """The library folder: ``$AVATAR_LIBRARY`` when set, else ``./avatar-library``."""
    return Path(os.environ.get("AVATAR_LIBRARY") or "avatar-library")


def validate_subject_id(subject_id) -> str:
    """``subject_id`` when it matches :data:`SUBJECT_ID_RULE`, else InvalidSubjectId."""
    if not isinstance(subject_id, str):
        raise InvalidSubjectId(f"subject id {subject_id!r}: expected a string, got "
                               f"{type(subject_id).__name__}")
    if not re.fullmatch(SUBJECT_ID_RULE, subject_id):
        raise InvalidSubjectId(
            f"subject id {subject_id!r} is not allowed: ids are 1 to 64 characters of "
            f"lower-case letters, digits, '_' and '-', starting with a letter or digit "
            f"(rule {SUBJECT_ID_RULE})")
    return subject_id


def validate_capture_id(capture_id) -> str:
    """``capture_id`` when it is a name this library makes (:data:`CAPTURE_ID_RULE`, a
    real UTC time), else InvalidCaptureId."""
    if not isinstance(capture_id, str):
        raise InvalidCaptureId(f"capture id {capture_id!r}: expected a string, got "
                               f"{type(capture_id).__name__}")
    if re.fullmatch(CAPTURE_ID_RULE, capture_id):
        try:
            _time_of_capture_id(capture_id)
            return capture_id
        except ValueError:
            pass
    raise InvalidCaptureId(f"capture id {capture_id!r} is not a capture name: expected a UTC "
                           f"time like 2026-12-13T101500Z, optionally with a suffix -N")


def _time_of_capture_id(capture_id: str) -> datetime:
    stamp = capture_id.split("Z", 1)[0] + "Z"
    return datetime.strptime(stamp, CAPTURE_TIME_FORMAT).replace(tzinfo=UTC)


def parse_time(value, what: str = "captured_at") -> datetime:
    """A timezone-aware ``datetime`` or ISO-8601 string as a UTC datetime; naive times
    (no offset) are refused since their instant is unknown."""
    if isinstance(value, str):
        try:
            value = datetime.fromisoformat(value)
        except ValueError:
            raise LibraryError(f"{what}: {value!r} is not an ISO-8601 time") from None
    if not isinstance(value, datetime):
        raise LibraryError(f"{what}: expected a datetime or ISO-8601 string, got "
                           f"{type(value).__name__}")
    if value.tzinfo is None or value.utcoffset() is None:
        raise LibraryError(f"{what}: {value.isoformat()} has no time zone; give an aware "
                           f"datetime or an ISO string with an offset (e.g. ...Z or +01:00)")
    return value.astimezone(UTC)


def _check_text(value, what: str, where: str, *, one_line: bool) -> str:
    """``value`` when it is a string (one line of printable text when ``one_line``:
    display names appear in listings, timelines and VRM metadata), else LibraryError."""
    if not isinstance(value, str):
        raise LibraryError(f"{where}: {what} must be a string, got {type(value).__name__}")
    allowed = "" if one_line else "\n\t"
    bad = sorted({repr(ch) for ch in value if not ch.isprintable() and ch not in allowed})
    if bad:
        raise LibraryError(f"{where}: {what} holds control characters ({', '.join(bad[:3])})")
    return value


def _iso(t: datetime) -> str:
    return t.astimezone(UTC).isoformat().replace("+00:00", "Z")


def _now() -> datetime:
    return datetime.now(UTC)


def _pipeline_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("rapid-avatar")
    except PackageNotFoundError:
        return "dev"


def _json_bytes(obj, what: str) -> bytes:
    try:
        return (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode("utf-8")
    except (TypeError, ValueError) as exc:
        raise LibraryError(f"{what}: not JSON-ready ({exc})") from None


def _read_json(path: Path) -> dict:
    """The JSON object in ``path``; ValueError/OSError with a short reason otherwise."""
    with open(path, "rb") as f:
        obj = json.loads(f.read().decode("utf-8"))
    if not isinstance(obj, dict):
        raise ValueError(f"expected a JSON object, found {type(obj).__name__}")
    return obj


def _describe(exc: BaseException) -> str:
    if isinstance(exc, FileNotFoundError):
        return "missing"
    if isinstance(exc, OSError):
        return f"unreadable ({exc.strerror or exc})"
    if isinstance(exc, json.JSONDecodeError):
        return f"not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})"
    if isinstance(exc, UnicodeDecodeError):
        return "not UTF-8 text"
    return str(exc)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_file(path: Path, data: bytes) -> dict:
    """Write ``data`` to a new file, fsync it; returns its {"bytes", "sha256"} record."""
    with open(path, "xb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def _hash_file(path: Path, sync: bool = False) -> dict:
    """The {"bytes", "sha256"} record of an existing file, read back in 1 MiB chunks;
    sync: fsync it too."""
    digest = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        while chunk := f.read(_HASH_CHUNK):
            digest.update(chunk)
            size += len(chunk)
        if sync:
            os.fsync(f.fileno())
    return {"bytes": size, "sha256": digest.hexdigest()}


def _outside_problem(capture_path: Path, rel: str) -> str | None:
    """The problem when capture.json records a path that leaves the capture, else None."""
    if Path(rel).is_absolute() or ".." in Path(rel).parts:
        return f"{capture_path / CAPTURE_FILE} records a file outside the capture: {rel!r}"
    return None


def _recorded_file_problem(capture_path: Path, rel: str, expected, found: dict | None = None) -> str | None:
    """What is wrong with file ``rel`` of a capture against its capture.json record
    ``expected`` ({"bytes", "sha256"}), reading it unless ``found`` (its own record, e.g.
    of a copy) is given; None when it matches. Paths that leave the capture are refused
    without being read."""
    outside = _outside_problem(capture_path, rel)
    if outside is not None:
        return outside
    path = capture_path / rel
    if found is None:
        try:
            found = _hash_file(path)
        except OSError as exc:
            return f"{path}: {_describe(exc)}"
    want = expected.get("bytes") if isinstance(expected, dict) else None
    if found["bytes"] != want:
        return f"{path}: expected {want} bytes, found {found['bytes']}"
    if found["sha256"] != expected.get("sha256"):
        return (f"{path}: checksum mismatch: sha256 is {found['sha256'][:16]}..., {CAPTURE_FILE} "
                f"records {str(expected.get('sha256'))[:16]}...")
    return None


def _preview_bytes(preview) -> bytes:
    """PNG bytes from PNG bytes, a path to a PNG, or an (H, W, 3|4) uint8 image."""
    if isinstance(preview, (bytes, bytearray, memoryview)):
        data = bytes(preview)
        what = "preview bytes"
    elif isinstance(preview, (str, os.PathLike)):
        try:
            data = Path(preview).read_bytes()
        except OSError as exc:
            raise LibraryError(f"preview {str(preview)!r}: {_describe(exc)}") from None
        what = f"preview {str(preview)!r}"
    else:
        image = np.asarray(preview)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] not in (3, 4) \
                or 0 in image.shape:
            raise LibraryError(f"preview: expected PNG bytes, a path or an (H, W, 3 or 4) "
                               f"uint8 image, got {image.dtype} {image.shape}")
        from PIL import Image

        out = io.BytesIO()
        Image.fromarray(image).save(out, format="PNG")
        return out.getvalue()
    if not data.startswith(_PNG_SIGNATURE):
        raise LibraryError(f"{what}: not a PNG file (no PNG signature)")
    return data


def _skeleton_record(skeleton: Skeleton) -> dict:
    return {"names": list(skeleton.names), "parents": [int(p) for p in skeleton.parents]}


def _topology_only(record) -> Skeleton:
    """A Skeleton with the recorded names and parents (rest pose zero), for comparing
    topologies; SkeletonError/TypeError/KeyError when the record is malformed."""
    names, parents = record["names"], record["parents"]
    j = len(names)
    return Skeleton(names, parents, np.zeros((j, 3)), np.tile(quat.IDENTITY, (j, 1)))


# --------------------------------------------------------------------------- library


class Library:
    """A library folder. Create with :meth:`open`.

    root: the library folder (absolute).
    stage_hook: test-only; when set, called with each name in :data:`CAPTURE_STAGES` /
        :data:`SUBJECT_STAGES` as a write passes it (the crash-safety tests pause there
        and SIGKILL the writer). None in normal use.
    """

    def __init__(self, root: Path, *, stage_hook: Callable[[str], None] | None = None):
        self.root = Path(root).absolute()
        self.stage_hook = stage_hook

    def __repr__(self) -> str:
        return f"Library({str(self.root)!r})"

    # -- opening ----------------------------------------------------------------

    @classmethod
    def open(cls, root=None, create: bool = False, *,
             stage_hook: Callable[[str], None] | None = None) -> Library:
        """Open the library at ``root`` (default :func:`default_root`).

        create: make the folder and ``library.json`` when absent (an existing folder
            must then be empty or already a library).
        Raises LibraryError naming the path when it is missing, not a library, or of an
        unknown format.
        """
        lib = cls(default_root() if root is None else Path(root), stage_hook=stage_hook)
        marker = lib.root / LIBRARY_FILE
        if not marker.exists():
            if not create:
                if not lib.root.exists():
                    raise LibraryError(f"library {str(lib.root)!r} does not exist "
                                       f"(it is created when the first capture is added)")
                raise LibraryError(f"{str(lib.root)!r} is not an avatar library "
                                   f"({LIBRARY_FILE} is missing)")
            lib._create()
        lib._check_format()
        return lib

    def _refuse_foreign_folder(self) -> None:
        """LibraryError when the root holds anything besides the library's own files
        (never turn a folder of other things into a library)."""
        others = {p.name for p in self.root.iterdir()} - {LOCK_FILE, TMP_DIR, SUBJECTS_DIR}
        if others and not (self.root / LIBRARY_FILE).exists():
            raise LibraryError(
                f"{str(self.root)!r} is not empty and has no {LIBRARY_FILE}; refusing to "
                f"make a library there (found {', '.join(sorted(others)[:3])})")

    def _create(self) -> None:
        if self.root.exists():
            self._refuse_foreign_folder()
        self.root.mkdir(parents=True, exist_ok=True)
        with self._lock():
            if (self.root / LIBRARY_FILE).exists():
                return
            self._refuse_foreign_folder()
            (self.root / SUBJECTS_DIR).mkdir(exist_ok=True)
            staging = self._new_staging()
            _write_file(staging / LIBRARY_FILE, _json_bytes({"format": FORMAT}, LIBRARY_FILE))
            os.rename(staging / LIBRARY_FILE, self.root / LIBRARY_FILE)
            _fsync_dir(self.root)
            staging.rmdir()

    # -- settings ---------------------------------------------------------------

    @property
    def compression(self) -> str | None:
        """How new captures' ``avatar.glb`` is compressed: None (plain glTF), or
        "meshopt" (lossless, about 0.4 of the size: :func:`avatars.gltf.write`). A
        setting in ``library.json``; captures already written keep theirs."""
        try:
            value = _read_json(self.root / LIBRARY_FILE).get("compress")
        except (OSError, ValueError) as exc:
            raise LibraryError(f"{self.root / LIBRARY_FILE}: {_describe(exc)}") from None
        if value not in (None, "meshopt"):
            raise LibraryError(f"{self.root / LIBRARY_FILE}: compress {value!r} is not meshopt")
        return value

    def set_compression(self, compress: str | None) -> None:
        """Compress the captures added from now on (``"meshopt"``) or not (None); the
        setting goes into ``library.json`` atomically, under the writers' lock. Refused
        when meshopt cannot be written here (the ``meshopt`` extra is missing)."""
        from . import gltf

        if compress not in gltf.COMPRESSIONS:
            raise LibraryError(f"compress: expected None or 'meshopt', got {compress!r}")
        if compress == "meshopt":
            try:
                import meshoptimizer  # noqa: F401
            except ImportError:
                raise LibraryError("compress 'meshopt' needs meshoptimizer "
                                   "(pip install 'rapid-avatar[meshopt]')") from None
        with self._lock():
            record = _read_json(self.root / LIBRARY_FILE)
            record.pop("compress", None)
            if compress is not None:
                record["compress"] = compress
            staging = self._new_staging()
            _write_file(staging / LIBRARY_FILE, _json_bytes(record, LIBRARY_FILE))
            os.replace(staging / LIBRARY_FILE, self.root / LIBRARY_FILE)
            _fsync_dir(self.root)
            staging.rmdir()

    def _check_format(self) -> None:
        path = self.root / LIBRARY_FILE
        try:
            fmt = _read_json(path).get("format")
        except (OSError, ValueError) as exc:
            raise LibraryError(f"{path}: {_describe(exc)}") from None
        if fmt != FORMAT:
            raise LibraryError(f"{path}: library format {fmt!r} is not supported "
                               f"(this version reads format {FORMAT})")

    # -- paths ------------------------------------------------------------------

    def subject_path(self, subject_id: str) -> Path:
        """The folder of a subject (validated id; may not exist)."""
        return self.root / SUBJECTS_DIR / validate_subject_id(subject_id)

    def capture_path(self, subject_id: str, capture_id: str) -> Path:
        """The folder of a capture (validated ids; may not exist)."""
        return self.subject_path(subject_id) / CAPTURES_DIR / validate_capture_id(capture_id)

    def _existing_subject(self, subject_id: str) -> Path:
        path = self.subject_path(subject_id)
        if not path.is_dir():
            raise UnknownSubject(f"subject {subject_id!r} is not in the library {str(self.root)!r}")
        return path

    # -- subjects ---------------------------------------------------------------

    def subjects(self) -> list[Subject]:
        """All subjects, sorted by id. Folders whose names are not subject ids are
        ignored; a damaged subject.json gives a Subject with ``error`` set."""
        folder = self.root / SUBJECTS_DIR
        try:
            names = [e.name for e in os.scandir(folder) if e.is_dir()]
        except FileNotFoundError:
            return []
        return [self._read_subject(n) for n in sorted(names)
                if re.fullmatch(SUBJECT_ID_RULE, n)]

    def subject(self, subject_id: str) -> Subject:
        """One subject (UnknownSubject when absent)."""
        self._existing_subject(subject_id)
        return self._read_subject(subject_id)

    def _read_subject(self, subject_id: str) -> Subject:
        path = self.root / SUBJECTS_DIR / subject_id
        file = path / SUBJECT_FILE
        try:
            data = _read_json(file)
            if data.get("id") != subject_id:
                raise ValueError(f"records id {data.get('id')!r}, but the folder is "
                                 f"{subject_id!r}")
            created = parse_time(data["created"], "created")
            name, notes = data.get("display_name") or subject_id, data.get("notes", "")
            if not isinstance(name, str) or not isinstance(notes, str):
                raise ValueError("display_name and notes must be strings")
        except (OSError, ValueError, KeyError, TypeError) as exc:
            reason = f"no field {exc}" if isinstance(exc, KeyError) else _describe(exc)
            return Subject(subject_id, subject_id, None, "", path,
                           error=f"subject {subject_id!r}: {file}: {reason}")
        return Subject(subject_id, name, created, notes, path)

    def add_subject(self, subject_id: str, display_name: str | None = None,
                    notes: str = "") -> Subject:
        """Create a subject; SubjectExists when the id is taken. The folder appears
        complete (subject.json and an empty captures/) in one rename."""
        validate_subject_id(subject_id)
        where = f"subject {subject_id!r}"
        if display_name is not None:
            _check_text(display_name, "display_name", where, one_line=True)
        _check_text(notes, "notes", where, one_line=False)
        record = {"format": SUBJECT_FORMAT, "id": subject_id,
                  "display_name": display_name or subject_id, "created": _iso(_now()),
                  "notes": notes}
        target = self.subject_path(subject_id)
        with self._lock():
            self._stage("subject-locked")
            self._clean_staging()
            if target.exists():
                raise SubjectExists(f"subject {subject_id!r} already exists in {str(self.root)!r}")
            staging = self._new_staging()
            (staging / CAPTURES_DIR).mkdir()
            _write_file(staging / SUBJECT_FILE, _json_bytes(record, SUBJECT_FILE))
            _fsync_dir(staging / CAPTURES_DIR)
            _fsync_dir(staging)
            self._stage("subject-staged")
            if not target.parent.is_dir():
                target.parent.mkdir()
                _fsync_dir(self.root)
            os.rename(staging, target)
            self._stage("subject-after-rename")
            _fsync_dir(target.parent)
        return self._read_subject(subject_id)

    def update_subject(self, subject_id: str, display_name: str | None = None,
                       notes: str | None = None) -> Subject:
        """Change a subject's display name and/or notes (None: keep). subject.json is
        replaced in one rename under the lock; its other fields, and every capture, are
        kept. Refused when subject.json is damaged (the message names the problem)."""
        where = f"subject {subject_id!r}"
        validate_subject_id(subject_id)
        if display_name is not None:
            _check_text(display_name, "display_name", where, one_line=True)
            if not display_name.strip():
                raise LibraryError(f"{where}: display_name is empty")
        if notes is not None:
            _check_text(notes, "notes", where, one_line=False)
        with self._lock():
            self._stage("edit-locked")
            self._clean_staging()
            path = self._existing_subject(subject_id)
            current = self._read_subject(subject_id)
            if current.error is not None:
                raise LibraryError(f"cannot edit: {current.error}")
            record = _read_json(path / SUBJECT_FILE)
            if display_name is not None:
                record["display_name"] = display_name
            if notes is not None:
                record["notes"] = notes
            staging = self._new_staging()
            _write_file(staging / SUBJECT_FILE, _json_bytes(record, SUBJECT_FILE))
            self._stage("edit-staged")
            os.replace(staging / SUBJECT_FILE, path / SUBJECT_FILE)
            self._stage("edit-after-replace")
            _fsync_dir(path)
            staging.rmdir()
        return self._read_subject(subject_id)

    def remove_subject(self, subject_id: str) -> Subject:
        """Remove a subject and every capture of it (a person who asks to be erased):
        the folder leaves the listing in one rename, then its files are deleted.
        Returns the subject as it was listed."""
        validate_subject_id(subject_id)
        with self._lock():
            self._stage("remove-locked")
            self._clean_staging()
            path = self._existing_subject(subject_id)
            removed = self._read_subject(subject_id)
            self._discard(path)
        return removed

    def remove_capture(self, subject_id: str, capture_id: str) -> Capture:
        """Remove one capture (a failed scan, a capture added by mistake), damaged or
        not: its folder leaves the listing in one rename, then its files (and the
        runtime's caches in it) are deleted. The subject and its other captures are
        untouched. Returns the capture as it was listed."""
        path = self.capture_path(subject_id, capture_id)
        with self._lock():
            self._stage("remove-locked")
            self._clean_staging()
            removed = self.capture(subject_id, capture_id)
            self._discard(path)
        return removed

    def _discard(self, path: Path) -> None:
        """Rename ``path`` into ``.tmp`` (gone from every listing in one step), fsync its
        old parent, then delete it (call with the lock held)."""
        tmp = self.root / TMP_DIR
        if not tmp.is_dir():
            tmp.mkdir()
            _fsync_dir(self.root)
        grave = tmp / uuid.uuid4().hex
        os.rename(path, grave)
        self._stage("remove-after-rename")
        _fsync_dir(path.parent)
        shutil.rmtree(grave)
        self._stage("remove-done")

    # -- captures ---------------------------------------------------------------

    def captures(self, subject_id: str) -> list[Capture]:
        """The subject's captures, oldest first (by capture time, then id). A damaged
        capture.json, or an avatar.glb missing or of the wrong size, gives a Capture with
        ``error`` set; staging folders of unfinished writes are never listed."""
        folder = self._existing_subject(subject_id) / CAPTURES_DIR
        try:
            names = [e.name for e in os.scandir(folder) if e.is_dir()]
        except FileNotFoundError:
            return []
        found = [self._read_capture(subject_id, n) for n in names
                 if re.fullmatch(CAPTURE_ID_RULE, n)]
        return sorted(found, key=lambda c: c.sort_key)

    def capture(self, subject_id: str, capture_id: str) -> Capture:
        """One capture (UnknownCapture when absent; ``error`` set when damaged)."""
        path = self.capture_path(subject_id, capture_id)
        self._existing_subject(subject_id)
        if not path.is_dir():
            raise UnknownCapture(f"subject {subject_id!r} has no capture {capture_id!r}")
        return self._read_capture(subject_id, capture_id)

    def latest(self, subject_id: str) -> Capture:
        """The newest capture without an error; NoCapture when there is none."""
        all_ = self.captures(subject_id)
        good = [c for c in all_ if c.error is None]
        if not good:
            damaged = f" ({len(all_)} damaged: {all_[-1].error})" if all_ else ""
            raise NoCapture(f"subject {subject_id!r} has no readable capture{damaged}")
        return good[-1]

    def _read_capture(self, subject_id: str, capture_id: str) -> Capture:
        path = self.root / SUBJECTS_DIR / subject_id / CAPTURES_DIR / capture_id
        file = path / CAPTURE_FILE
        try:
            fallback_time = _time_of_capture_id(capture_id)
        except ValueError:
            fallback_time = datetime.min.replace(tzinfo=UTC)
        where = f"capture {subject_id}/{capture_id}"
        try:
            data = _read_json(file)
            fields = self._capture_fields(data, subject_id, capture_id)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            reason = f"no field {exc}" if isinstance(exc, KeyError) else _describe(exc)
            return Capture(subject_id, capture_id, fallback_time, path,
                           error=f"{where}: {file}: {reason}")
        capture = Capture(subject_id, capture_id, path=path, **fields)
        problem = self._avatar_file_problem(capture)
        if problem:
            return Capture(subject_id, capture_id, path=path, **fields,
                           error=f"{where}: {problem}")
        return capture

    @staticmethod
    def _capture_fields(data: dict, subject_id: str, capture_id: str) -> dict:
        """Capture fields from capture.json's object; ValueError/KeyError when it does
        not describe this capture."""
        if data.get("format") != CAPTURE_FORMAT:
            raise ValueError(f"capture format {data.get('format')!r} is not supported "
                             f"(this version reads format {CAPTURE_FORMAT})")
        if data.get("subject") != subject_id or data.get("id") != capture_id:
            raise ValueError(f"records {data.get('subject')!r}/{data.get('id')!r}, but the "
                             f"folder is {subject_id!r}/{capture_id!r}")
        files = data["files"]
        entry = files.get(AVATAR_FILE) if isinstance(files, dict) else None
        if not isinstance(entry, dict) or not isinstance(entry.get("bytes"), int) \
                or not isinstance(entry.get("sha256"), str):
            raise ValueError(f"files[{AVATAR_FILE!r}] needs 'bytes' and 'sha256'")
        captured_at = parse_time(data["captured_at"])
        if captured_at.strftime(CAPTURE_TIME_FORMAT) != capture_id.partition("Z")[0] + "Z":
            raise ValueError(f"captured_at {data['captured_at']!r} does not match the folder "
                             f"name {capture_id!r}")
        written = data.get("written_at")
        return {
            "captured_at": captured_at,
            "meta": dict(data.get("meta") or {}),
            "measurements": dict(data.get("measurements") or {}),
            "files": dict(files),
            "skeleton": data.get("skeleton"),
            "written_at": parse_time(written, "written_at") if written else None,
            "pipeline_version": data.get("pipeline_version"),
        }

    @staticmethod
    def _avatar_file_problem(capture: Capture) -> str | None:
        """None when avatar.glb has the size capture.json records (one stat; the sha256
        is checked by :meth:`load`), else the problem."""
        path = capture.path / AVATAR_FILE
        expected = capture.files[AVATAR_FILE]
        try:
            size = path.stat().st_size
        except OSError as exc:
            return f"{path}: {_describe(exc)}"
        if size != expected["bytes"]:
            kind = "truncated" if size < expected["bytes"] else "wrong size"
            return f"{path}: {kind}: expected {expected['bytes']} bytes, found {size}"
        return None

    # -- writing ------------------------------------------------------------------

    def add_capture(self, subject_id: str, avatar: Avatar, captured_at, preview=None,
                    scans=None, meta: Mapping[str, Any] | None = None, clips=()) -> Capture:
        """Add a dated capture of an existing subject, atomically.

        avatar: the rigged avatar; its skeleton must have the same joint names and
            parents as the subject's earlier captures (else TopologyMismatch).
        captured_at: timezone-aware datetime or ISO-8601 string with an offset. The
            capture id is its UTC time (``2026-12-13T101500Z``), with ``-1``, ``-2``, ...
            appended when that second is already taken.
        preview: PNG bytes, a path to a PNG, or an (H, W, 3|4) uint8 image; optional.
        scans: a folder copied into the capture's ``scans/``; optional.
        meta: JSON-ready dict merged (shallowly) over ``avatar.meta``; the keys in
            :data:`LIBRARY_META_KEYS` are the library's own (recorded in capture.json's
            top level, stamped into avatar.glb and into loaded avatars) and are dropped.
        clips: motions.Clip objects on ``avatar.skeleton``, written into avatar.glb as
            glTF animations (e.g. the default motion set retargeted by a build).
        Returns the Capture as listed afterwards.
        """
        validate_subject_id(subject_id)
        if not isinstance(avatar, Avatar):
            raise LibraryError(f"subject {subject_id!r}: avatar must be an avatars.Avatar, got "
                               f"{type(avatar).__name__}")
        when = parse_time(captured_at)
        if meta is not None and not isinstance(meta, Mapping):
            raise LibraryError(f"subject {subject_id!r}: meta must be a dict, got "
                               f"{type(meta).__name__}")
        merged = {k: v for k, v in {**dict(avatar.meta), **dict(meta or {})}.items()
                  if k not in LIBRARY_META_KEYS}
        _json_bytes(merged, f"subject {subject_id!r}: meta")
        preview_png = None if preview is None else _preview_bytes(preview)
        clips = tuple(clips)
        scans_dir = None if scans is None else self._scans_source(scans)
        measurements = measure(avatar)
        with self._lock():
            self._stage("locked")
            self._existing_subject(subject_id)
            self._clean_staging()
            self._check_topology(subject_id, avatar.skeleton)
            capture_id = self._free_capture_id(subject_id, when)
            record = {
                "format": CAPTURE_FORMAT, "subject": subject_id, "id": capture_id,
                "captured_at": _iso(when), "written_at": None,
                "pipeline_version": _pipeline_version(), "files": {},
                "skeleton": _skeleton_record(avatar.skeleton),
                "measurements": measurements, "meta": merged,
            }
            stamped = avatar.with_meta(**{**merged, "subject": subject_id,
                                          "capture": capture_id, "captured_at": _iso(when)})
            self._write_capture(subject_id, capture_id, stamped, record, preview_png,
                                scans_dir, clips)
        return self._read_capture(subject_id, capture_id)

    def _write_capture(self, subject_id: str, capture_id: str, avatar: Avatar, record: dict,
                       preview_png: bytes | None, scans_dir: Path | None, clips=()) -> None:
        """Stage the capture's files, fsync them, rename the folder into place (under
        the lock). A Python error on the way removes the staging folder; a crash leaves
        it for the next writer to remove."""
        def fill(staging: Path) -> None:
            self._stage("staging-created")
            self._stage_files(staging, avatar, record, preview_png, scans_dir, clips)

        self._place_capture(subject_id, capture_id, fill, "before-rename", "after-rename")
        self._stage("done")

    def _place_capture(self, subject_id: str, capture_id: str, fill: Callable[[Path], None],
                       ready: str, placed: str) -> None:
        """``fill`` a new staging folder, then rename it into place as the capture
        (with the lock held), passing the stages ``ready`` and ``placed``. A Python
        error on the way (disk full, a bad avatar) removes the staging folder; a crash
        leaves it for the next writer to remove."""
        staging = self._new_staging()
        renamed = False
        try:
            fill(staging)
            self._stage(ready)
            captures_dir = self.subject_path(subject_id) / CAPTURES_DIR
            if not captures_dir.is_dir():
                captures_dir.mkdir()
                _fsync_dir(captures_dir.parent)
            os.rename(staging, captures_dir / capture_id)
            renamed = True
        finally:
            if not renamed:
                shutil.rmtree(staging, ignore_errors=True)
        self._stage(placed)
        _fsync_dir(captures_dir)

    def _stage_files(self, staging: Path, avatar: Avatar, record: dict,
                     preview_png: bytes | None, scans_dir: Path | None, clips=()) -> None:
        """Write and fsync every file of the capture into ``staging``, capture.json last
        (it records the others' sizes and sha256), then fsync the folder."""
        from . import gltf

        files = record["files"]
        files[AVATAR_FILE] = _write_file(staging / AVATAR_FILE,
                                         gltf.to_glb_bytes(avatar, clips, compress=self.compression))
        self._stage("glb-written")
        if preview_png is not None:
            files[PREVIEW_FILE] = _write_file(staging / PREVIEW_FILE, preview_png)
        self._stage("preview-written")
        if scans_dir is not None:
            files.update(_copy_scans(scans_dir, staging / SCANS_DIR))
        self._stage("scans-written")
        record["written_at"] = _iso(_now())
        _write_file(staging / CAPTURE_FILE, _json_bytes(record, CAPTURE_FILE))
        self._stage("capture-json-written")
        _fsync_dir(staging)

    def import_from(self, other: Library, subject_ids=None,
                    progress: Callable[[Imported], None] | None = None) -> list[Imported]:
        """Copy the captures of ``other`` (of ``subject_ids``, default every subject) into
        this library: two capture stations' libraries merged, or a backup restored.

        A capture is copied as it is (its files byte for byte, checked against the
        sha256 its capture.json records as they are copied; capture.json gains
        ``imported_from``), atomically like :meth:`add_capture`. A subject new here is
        created with its display name and notes. Captures already here with the same
        files are skipped; a different capture under the same id is copied under the
        next free id (``-1``, ...); a damaged capture, or one whose skeleton differs
        from the subject's captures here, is not copied. Nothing here is changed but
        what is added. Returns one :class:`Imported` per capture, ``progress`` is called
        with each. LibraryError when ``other`` is this library; UnknownSubject for an id
        not in ``other``."""
        if not isinstance(other, Library):
            raise LibraryError(f"import: expected a Library, got {type(other).__name__}")
        if other.root.resolve() == self.root.resolve():
            raise LibraryError(f"import: {str(other.root)!r} is this library")
        ids = [s.id for s in other.subjects()] if subject_ids is None else list(subject_ids)
        for subject_id in ids:
            other._existing_subject(subject_id)
        out: list[Imported] = []
        for subject_id in ids:
            source = other._read_subject(subject_id)
            if not self.subject_path(subject_id).is_dir():
                try:
                    self.add_subject(subject_id, source.display_name, source.notes)
                except SubjectExists:       # another writer made it meanwhile
                    pass
            for capture in other.captures(subject_id):
                item = self._import_capture(other, capture)
                out.append(item)
                if progress is not None:
                    progress(item)
        return out

    def _import_capture(self, other: Library, capture: Capture) -> Imported:
        subject_id = capture.subject_id
        if capture.error is not None:
            return Imported(subject_id, capture.id, "damaged", problem=capture.error)
        with self._lock():
            self._stage("import-locked")
            self._clean_staging()
            for mine in self.captures(subject_id):       # already here, maybe renamed
                if mine.error is None and mine.captured_at == capture.captured_at \
                        and mine.files == capture.files:
                    return Imported(subject_id, capture.id, "identical", mine.id)
            try:
                self._check_topology(subject_id, _topology_only(capture.skeleton))
            except TopologyMismatch as exc:
                return Imported(subject_id, capture.id, "refused", problem=str(exc))
            except (ValueError, TypeError, KeyError) as exc:
                return Imported(subject_id, capture.id, "refused",
                                problem=f"capture {subject_id}/{capture.id}: its skeleton record is "
                                        f"malformed ({exc})")
            taken = (self.subject_path(subject_id) / CAPTURES_DIR / capture.id).exists()
            capture_id = self._free_capture_id(subject_id, capture.captured_at) if taken else capture.id
            record = _read_json(capture.path / CAPTURE_FILE)
            record["id"] = capture_id
            record["imported_from"] = {"library": str(other.root), "capture": capture.id,
                                       "at": _iso(_now())}
            try:
                self._copy_capture(capture, capture_id, record)
            except DamagedCapture as exc:
                return Imported(subject_id, capture.id, "damaged", problem=str(exc))
        status = "copied" if capture_id == capture.id else "renamed"
        return Imported(subject_id, capture.id, status, capture_id)

    def _copy_capture(self, capture: Capture, capture_id: str, record: dict) -> None:
        """Stage ``capture``'s recorded files and ``record`` as capture.json, then rename
        into place as ``capture_id`` (with the lock held)."""
        where = f"capture {capture.subject_id}/{capture.id}"

        def fill(staging: Path) -> None:
            for rel, expected in sorted(capture.files.items()):
                problem = _outside_problem(capture.path, rel)
                if problem is None:        # checked on the copy, so the source is read once
                    target = staging / rel
                    target.parent.mkdir(parents=True, exist_ok=True)
                    try:
                        shutil.copyfile(capture.path / rel, target)
                    except OSError as exc:
                        raise DamagedCapture(f"{where}: {capture.path / rel}: {_describe(exc)}") from None
                    copied = _hash_file(target, sync=True)
                    problem = _recorded_file_problem(capture.path, rel, expected, copied)
                if problem is not None:
                    raise DamagedCapture(f"{where}: {problem}")
            _write_file(staging / CAPTURE_FILE, _json_bytes(record, CAPTURE_FILE))
            for folder, _dirs, _names in os.walk(staging):
                _fsync_dir(Path(folder))

        self._place_capture(capture.subject_id, capture_id, fill, "import-staged", "import-after-rename")

    @staticmethod
    def _scans_source(scans) -> Path:
        if not isinstance(scans, (str, os.PathLike)):
            raise LibraryError(f"scans: expected a path to a folder, got {type(scans).__name__}")
        path = Path(scans)
        if not path.is_dir():
            raise LibraryError(f"scans {str(path)!r}: not a folder")
        return path

    def _check_topology(self, subject_id: str, skeleton: Skeleton) -> None:
        """TopologyMismatch when ``skeleton`` differs in names/parents from the newest
        readable capture's recorded skeleton (nothing to compare with: accepted)."""
        for capture in reversed(self.captures(subject_id)):
            if capture.error is not None:
                continue
            try:
                reference = _topology_only(capture.skeleton)
            except (ValueError, TypeError, KeyError):
                continue
            difference = skeleton.topology_difference(reference)
            if difference:
                raise TopologyMismatch(
                    f"subject {subject_id!r}: the new avatar's skeleton (this one) differs from "
                    f"that of capture {capture.id} (the other): {difference}; all "
                    f"captures of a subject must share joint names and parents")
            return

    def _free_capture_id(self, subject_id: str, when: datetime) -> str:
        base = when.strftime(CAPTURE_TIME_FORMAT)
        folder = self.subject_path(subject_id) / CAPTURES_DIR
        candidate, n = base, 0
        while (folder / candidate).exists():
            n += 1
            candidate = f"{base}-{n}"
        return validate_capture_id(candidate)

    # -- loading ------------------------------------------------------------------

    def load(self, capture: Capture | tuple[str, str] | str, capture_id: str | None = None
             ) -> Avatar:
        """The avatar of a capture: ``load(capture)``, ``load((subject_id, capture_id))``
        or ``load(subject_id, capture_id)``.

        capture.json is re-read and avatar.glb checked against its recorded size and
        sha256 before parsing. Raises DamagedCapture naming the file and the problem
        (missing, truncated: expected N bytes, found M; checksum mismatch; glTF parse
        error), UnknownCapture/UnknownSubject/Invalid*Id for bad names.
        """
        return self.load_animated(capture, capture_id)[0]

    def load_animated(self, capture: Capture | tuple[str, str] | str, capture_id: str | None = None
                      ) -> tuple[Avatar, list]:
        """:meth:`load`, with the motion clips stored in avatar.glb (a build stores the
        default motion set retargeted onto the avatar): ``(avatar, clips)``."""
        subject_id, capture_id = self._capture_ref(capture, capture_id)
        record = self.capture(subject_id, capture_id)
        if record.error is not None:
            raise DamagedCapture(record.error)
        data = self._verified_avatar_bytes(record)
        from . import gltf

        path = record.path / AVATAR_FILE
        try:
            avatar, clips = gltf.read_bytes(data, str(path))
        except ValueError as exc:
            raise DamagedCapture(f"capture {subject_id}/{capture_id}: {path} does not parse "
                                 f"as glTF: {exc}") from None
        return avatar.with_meta(**{**record.meta, "subject": subject_id, "capture": capture_id,
                                   "captured_at": _iso(record.captured_at)}), clips

    @staticmethod
    def _capture_ref(capture, capture_id) -> tuple[str, str]:
        if isinstance(capture, Capture):
            return capture.subject_id, capture.id
        if isinstance(capture, tuple) and len(capture) == 2 and capture_id is None:
            return capture
        if isinstance(capture, str) and capture_id is not None:
            return capture, capture_id
        raise LibraryError(f"load: expected a Capture, (subject_id, capture_id) or "
                           f"subject_id, capture_id; got {capture!r}")

    def _verified_avatar_bytes(self, capture: Capture) -> bytes:
        path = capture.path / AVATAR_FILE
        where = f"capture {capture.subject_id}/{capture.id}"
        expected = capture.files[AVATAR_FILE]
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise DamagedCapture(f"{where}: {path}: {_describe(exc)}") from None
        if len(data) != expected["bytes"]:
            kind = "truncated" if len(data) < expected["bytes"] else "wrong size"
            raise DamagedCapture(f"{where}: {path}: {kind}: expected {expected['bytes']} "
                                 f"bytes, found {len(data)}")
        digest = hashlib.sha256(data).hexdigest()
        if digest != expected["sha256"]:
            raise DamagedCapture(f"{where}: {path}: checksum mismatch: sha256 is "
                                 f"{digest[:16]}..., {CAPTURE_FILE} records "
                                 f"{expected['sha256'][:16]}...")
        return data

    def verify(self, capture: Capture | tuple[str, str] | str,
               capture_id: str | None = None) -> None:
        """Check every file recorded in capture.json (size and sha256) without parsing;
        raises DamagedCapture naming the first bad file."""
        subject_id, capture_id = self._capture_ref(capture, capture_id)
        record = self.capture(subject_id, capture_id)
        if record.error is not None:
            raise DamagedCapture(record.error)
        problem = self._check_capture(record, parse=False).problem
        if problem is not None:
            raise DamagedCapture(problem)

    def check(self, subject_ids=None, parse: bool = False,
              progress: Callable[[Checked], None] | None = None) -> list[Checked]:
        """Read back every file of every capture (of ``subject_ids``, default all) and
        compare it with the size and sha256 its capture.json records, as ``git fsck``
        does; parse: also read each avatar.glb as glTF. One :class:`Checked` per capture,
        plus one per subject whose subject.json is damaged; ``progress`` is called with
        each as it is done. Only reads; UnknownSubject for an id not in the library."""
        ids = [s.id for s in self.subjects()] if subject_ids is None else list(subject_ids)
        for subject_id in ids:
            self._existing_subject(subject_id)
        out: list[Checked] = []

        def done(item: Checked) -> None:
            out.append(item)
            if progress is not None:
                progress(item)

        for subject_id in ids:
            subject = self._read_subject(subject_id)
            if subject.error is not None:
                done(Checked(subject_id, None, subject.error))
            for capture in self.captures(subject_id):
                done(self._check_capture(capture, parse))
        return out

    def _check_capture(self, capture: Capture, parse: bool) -> Checked:
        where = f"capture {capture.subject_id}/{capture.id}"
        if capture.error is not None:
            return Checked(capture.subject_id, capture.id, capture.error)
        count = size = 0
        for rel, expected in sorted(capture.files.items()):
            problem = _recorded_file_problem(capture.path, rel, expected)
            if problem is not None:
                return Checked(capture.subject_id, capture.id, f"{where}: {problem}", count, size)
            count, size = count + 1, size + expected["bytes"]
        if parse:
            from . import gltf

            path = capture.path / AVATAR_FILE
            try:
                gltf.read_bytes(path.read_bytes(), str(path))
            except (ValueError, OSError) as exc:
                return Checked(capture.subject_id, capture.id,
                               f"{where}: {path} does not parse as glTF: {exc}", count, size)
        return Checked(capture.subject_id, capture.id, None, count, size)

    def unfinished_writes(self) -> int:
        """How many entries crashed writers (or removals) left in ``.tmp``; the next
        writer deletes them."""
        try:
            return sum(1 for _ in os.scandir(self.root / TMP_DIR))
        except FileNotFoundError:
            return 0

    # -- timeline -----------------------------------------------------------------

    def timeline(self, subject_id: str) -> list[dict]:
        """One JSON-ready row per capture, oldest first: ``capture``, ``captured_at``
        (ISO UTC), ``error`` (None, or the problem of a damaged capture), every body
        measurement (``height_m``, ``arm_span_m``, ``inseam_m``, the girths,
        ``surface_area_m2``, ``volume_m3``, ``bone_lengths_m``; None where absent), the
        change of each since the previous readable capture and the preview's path: the
        rows of :func:`avatars.timeline.timeline_report`."""
        from .timeline import timeline_report

        return timeline_report(self, subject_id).to_json()

    # -- writer plumbing ------------------------------------------------------------

    def _lock(self):
        from filelock import FileLock, Timeout

        lock = FileLock(self.root / LOCK_FILE, timeout=LOCK_TIMEOUT_S)
        try:
            return lock.acquire()
        except Timeout:
            raise LibraryError(f"{self.root / LOCK_FILE}: another writer has held the library "
                               f"lock for more than {LOCK_TIMEOUT_S:g} s") from None

    def _stage(self, name: str) -> None:
        if self.stage_hook is not None:
            self.stage_hook(name)

    def _new_staging(self) -> Path:
        tmp = self.root / TMP_DIR
        if not tmp.is_dir():
            tmp.mkdir()
            _fsync_dir(self.root)
        path = tmp / uuid.uuid4().hex
        path.mkdir()
        return path

    def _clean_staging(self) -> None:
        """Remove what crashed writers left in .tmp (call with the lock held)."""
        tmp = self.root / TMP_DIR
        try:
            entries = list(os.scandir(tmp))
        except FileNotFoundError:
            return
        for entry in entries:
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path)
            else:
                os.unlink(entry.path)


def _copy_scans(source: Path, target: Path) -> dict:
    """Copy the folder ``source`` to ``target``, fsyncing every file and folder; returns
    {"scans/<relative path>": {"bytes", "sha256"}}."""
    shutil.copytree(source, target)
    files = {}
    for folder, _dirs, names in os.walk(target):
        for name in sorted(names):
            path = Path(folder) / name
            rel = path.relative_to(target).as_posix()
            files[f"{SCANS_DIR}/{rel}"] = _hash_file(path, sync=True)
        _fsync_dir(Path(folder))
    return files
