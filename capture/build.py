"""The build pipeline: a recorded session (or an already reconstructed mesh) becomes a
rigged, animated avatar in the library, as one dated capture.

Stages, each timed, each named in the error when it fails (:data:`BUILD_STAGES`):

1. ``input``: the source, the subject id, the capture date and the library are checked
   before any work is done.
2. ``reconstruct``: :func:`capture.reconstruct.reconstruct` (fusion, ground removal,
   contour-coherence registration, Poisson surface and colour) into a temporary folder;
   skipped when the source is a mesh file (.ply, .obj, .glb, ...).
3. ``rig``: :func:`capture.rigging.rig_mesh` (voxels, skeleton fit, skinning weights).
4. ``retarget``: the default motion set (:func:`motions.defaults.default_clips`) onto the
   avatar's skeleton; the clips go into ``avatar.glb`` as glTF animations.
5. ``preview``: a rendered front view by the ``preview`` callable the caller passes
   (``capture`` does not import ``runtime``; the command line passes
   :func:`runtime.preview.render_preview`). ``None`` builds without a preview.
6. ``library``: :meth:`avatars.Library.add_capture`, atomic. The subject is created
   here, if new, so a failure in any earlier stage leaves the library exactly as it was.

``capture.json`` (the capture's meta) gets ``build``: stage timings and the total,
``quality``: registration residuals, turns, watertightness, rig confidence and checks,
retargeting foot sliding; ``source``: the session's sensor and protocol. The library
adds the body measurements.

:func:`build_batch` builds many sessions with the same :func:`build` function, in this
process or as Ray tasks (local or on a cluster); see :mod:`capture.batch`.
"""
from __future__ import annotations

import json
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path

from avatars import Avatar
from avatars.library import Library, SubjectExists, parse_time, validate_subject_id

from .reconstruct import ReconstructError, ReconstructSettings, reconstruct
from .rigging import RigSettings, rig_mesh

BUILD_STAGES = ("input", "reconstruct", "rig", "retarget", "preview", "library")

#: Mesh files accepted in place of a session folder.
MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".stl", ".off")

#: progress(stage, message): called when a stage starts (message "") and when it ends
#: ("12.3 s"), for a command line to show.
Progress = Callable[[str, str], None]


class BuildError(ValueError):
    """A build stage failed. ``stage`` is one of :data:`BUILD_STAGES`; ``reason`` is the
    underlying message (which names the file, frame or pose where there is one)."""

    def __init__(self, stage: str, reason: str, source: str = ""):
        self.stage, self.reason, self.source = stage, reason, source
        where = f" ({source})" if source else ""
        super().__init__(f"build failed in stage '{stage}'{where}: {reason}")

    def __reduce__(self):  # picklable, so a Ray task's failure arrives intact
        return (BuildError, (self.stage, self.reason, self.source))


@dataclass(frozen=True)
class BuildSettings:
    """Settings of :func:`build`.

    reconstruct, rig: the stages' own settings. motions: retarget the default motion set
    and store it in avatar.glb. keep_scans: copy the reconstructed mesh and its report
    into the capture's ``scans/``. preview_size: (width, height) pixels.
    progress: print each stage's start and time on stderr when no progress callback is
    given.
    """

    reconstruct: ReconstructSettings = field(default_factory=ReconstructSettings)
    rig: RigSettings = field(default_factory=RigSettings)
    motions: bool = True
    keep_scans: bool = False
    preview_size: tuple[int, int] = (384, 512)
    progress: bool = True
    deterministic: bool = True

    @classmethod
    def fast(cls, **kw) -> BuildSettings:
        """The reduced configuration for tests and the demo: :meth:`ReconstructSettings.fast`."""
        return cls(**({"reconstruct": ReconstructSettings.fast(), "progress": False} | kw))

    def to_json(self) -> dict:
        return {"reconstruct": self.reconstruct.to_json(), "rig": self.rig.to_json(),
                "motions": self.motions, "keep_scans": self.keep_scans,
                "preview_size": list(self.preview_size), "deterministic": self.deterministic}

    def reconstruct_settings(self) -> ReconstructSettings:
        """The reconstruction settings a build runs with (see ``deterministic``)."""
        rs = self.reconstruct
        return replace(rs, surface=replace(rs.surface, threads=1)) if self.deterministic else rs


@dataclass(frozen=True)
class BuildResult:
    """What :func:`build` added: the capture's id and date, seconds per stage, the
    quality figures and the library's body measurements."""

    subject: str
    capture_id: str
    captured_at: str
    library: str
    source: str
    stages: dict
    quality: dict
    measurements: dict
    joint_names: tuple[str, ...]

    @property
    def total_s(self) -> float:
        return float(sum(self.stages.values()))

    def to_json(self) -> dict:
        return {"subject": self.subject, "capture": self.capture_id, "captured_at": self.captured_at,
                "library": self.library, "source": self.source, "stages_s": dict(self.stages),
                "total_s": self.total_s, "quality": self.quality, "measurements": self.measurements,
                "joints": list(self.joint_names)}


class _Stages:
    """Runs stages: times each, reports progress, turns errors into BuildError."""

    def __init__(self, source: str, progress: Progress | None):
        self.source, self.progress = source, progress
        self.times: dict[str, float] = {}

    def run(self, name: str, fn, *args, **kw):
        if self.progress is not None:
            self.progress(name, "")
        t0 = time.perf_counter()
        try:
            out = fn(*args, **kw)
        except BuildError:
            raise
        except ReconstructError as exc:  # its message names the reconstruction's own stage
            raise BuildError(name, str(exc), self.source) from exc
        except (ValueError, OSError, KeyError, RuntimeError) as exc:
            raise BuildError(name, str(exc) or type(exc).__name__, self.source) from exc
        self.times[name] = round(time.perf_counter() - t0, 4)
        if self.progress is not None:
            self.progress(name, f"{self.times[name]:.2f} s")
        return out


def print_progress(stage: str, message: str) -> None:
    """Default progress: one line per finished stage on stderr."""
    if message:
        print(f"  [build] {stage:<12} {message}", file=sys.stderr, flush=True)


def is_session(path: Path) -> bool:
    """A recorded session folder (``session.json`` or ``frames.jsonl`` inside)."""
    return path.is_dir() and ((path / "session.json").is_file() or (path / "frames.jsonl").is_file())


def session_time(path: Path) -> str | None:
    """The session's recording time (``created`` of session.json), or None."""
    try:
        created = json.loads((path / "session.json").read_text(encoding="utf-8")).get("created")
    except (OSError, ValueError, AttributeError):
        return None
    return created if isinstance(created, str) else None


def session_source(path: Path) -> dict:
    """What the capture.json records about the session: folder name, sensor, protocol."""
    try:
        info = json.loads((path / "session.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {"session": path.name}
    sensor = info.get("sensor") or {}
    settings = info.get("settings") or {}
    return {"session": path.name, "recorded_at": info.get("created"),
            "sensor": {k: sensor.get(k) for k in ("kind", "name") if k in sensor},
            "frames_per_pose": settings.get("frames_per_pose"), "poses": settings.get("poses")}


def _check_inputs(source: Path, subject_id: str, captured_at, library) -> tuple[str, datetime, Library]:
    if not source.exists():
        raise ValueError(f"{source}: no such session folder or mesh file")
    if source.is_dir():
        if not is_session(source):
            raise ValueError(f"{source}: not a recorded session (no session.json or frames.jsonl)")
        kind = "session"
    elif source.suffix.lower() in MESH_SUFFIXES:
        kind = "mesh"
    else:
        raise ValueError(f"{source}: expected a session folder or a mesh file "
                         f"({', '.join(MESH_SUFFIXES)})")
    validate_subject_id(subject_id)
    if captured_at is None:
        captured_at = (session_time(source) if kind == "session" else None) or datetime.now(UTC)
    when = parse_time(captured_at, "capture date")
    lib = library if isinstance(library, Library) else Library.open(library, create=True)
    return kind, when, lib


def build(source, subject_id: str, library, *, captured_at=None,
          settings: BuildSettings = BuildSettings(),
          preview: Callable[[Avatar, tuple[int, int]], object] | None = None,
          progress: Progress | None = None, display_name: str | None = None,
          clips: dict | None = None) -> BuildResult:
    """Build ``source`` (a session folder or a mesh file) into a new dated capture of
    ``subject_id`` in ``library`` (a :class:`avatars.Library` or a folder, created when
    absent). See the module doc for the stages.

    captured_at: ISO-8601 string or aware datetime; default the session's recording time
        (a mesh file: now). preview: ``preview(avatar, (width, height)) -> image`` (an
        (H, W, 3|4) uint8 array or PNG bytes); None for no preview. clips: {name: Clip}
        to retarget instead of the default motion set.
    Raises :class:`BuildError` naming the stage; the library is then unchanged.
    """
    source = Path(source)
    progress = progress if progress is not None else (print_progress if settings.progress else None)
    st = _Stages(str(source), progress)
    kind, when, lib = st.run("input", _check_inputs, source, subject_id, captured_at, library)
    work = Path(tempfile.mkdtemp(prefix="avatar-build-"))
    try:
        quality: dict = {}
        origin: dict = {"file": source.name} if kind == "mesh" else session_source(source)
        if kind == "session":
            report = st.run("reconstruct", reconstruct, source, work / "scans" / "mesh.ply",
                            settings.reconstruct_settings(), work / "scans" / "reconstruction.json")
            quality["reconstruction"] = reconstruction_quality(report)
            mesh_path = work / "scans" / "mesh.ply"
        else:
            mesh_path = source
        avatar, rig_report = st.run("rig", rig_mesh, mesh_path, settings=settings.rig)
        quality["rig"] = {"confidence": round(float(rig_report.confidence), 4),
                          "checks": {k: round(float(v), 4) for k, v in rig_report.checks.items()},
                          "weights": rig_report.weights_method, "voxel_size_m": rig_report.voxel_size,
                          "stages_s": {k: round(v, 4) for k, v in rig_report.timings.items()}}
        retargeted = []
        if settings.motions:
            retargeted, motion_quality = st.run("retarget", _retarget, avatar, clips)
            quality["motions"] = motion_quality
        image = None
        if preview is not None:
            image = st.run("preview", preview, avatar, tuple(settings.preview_size))
        scans = work / "scans" if (settings.keep_scans and kind == "session") else None
        meta = {"source": origin, "quality": quality, "build": {"settings": settings.to_json()}}

        def add():
            created = False
            if subject_id not in {s.id for s in lib.subjects()}:
                try:
                    lib.add_subject(subject_id, display_name)
                    created = True
                except SubjectExists:  # another writer (a parallel build) made it meanwhile
                    pass
            try:
                return lib.add_capture(subject_id, avatar, when, preview=image, scans=scans,
                                       meta={**meta, "build": {**meta["build"], "stages_s": dict(st.times)}},
                                       clips=retargeted)
            except BaseException:
                if created and not lib.captures(subject_id):  # leave no empty subject behind
                    shutil.rmtree(lib.subject_path(subject_id), ignore_errors=True)
                raise

        capture = st.run("library", add)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return BuildResult(subject_id, capture.id, capture.captured_at.isoformat(), str(lib.root), str(source),
                       dict(st.times), quality, dict(capture.measurements or {}),
                       tuple(avatar.skeleton.names))


def reconstruction_quality(report) -> dict:
    """The reconstruction figures a capture keeps: registration residuals (rigid and
    piecewise, metres), turns between key poses (degrees), frames fused per pose, the
    mesh's vertex count and watertightness, the reconstruction's stage times."""
    reg = report.registration
    piece = reg.get("piecewise", {})
    return {"rigid_residual_m": reg.get("rigid", {}).get("residual_m"),
            "rigid_converged": reg.get("rigid", {}).get("converged"),
            "piecewise_residual_m": piece.get("residual_m") if piece.get("applied") else None,
            "turns_deg": {k: round(float(v), 3) for k, v in report.turns_deg.items()},
            "frames_used": dict(report.frames_used), "vertex_count": int(report.vertex_count),
            "watertight": bool(report.watertight),
            "stages_s": {k: round(float(v), 4) for k, v in report.stages.items()}}


def _retarget(avatar: Avatar, clips: dict | None):
    from avatars.animation import motion_set_onto

    return motion_set_onto(avatar, clips)


__all__ = ["BUILD_STAGES", "BuildError", "BuildResult", "BuildSettings", "build", "is_session",
           "session_time"]
