"""Batch builds: many sessions into one library with the same :func:`capture.build.build`,
run in this process (one after another), on a local Ray (``ray.init()``) or on an existing
Ray cluster given its address.

Every mode runs :func:`run_job` on each :class:`BuildJob`; a job's date comes from its
session (or the job), never from when or where it ran, so every mode writes the same
library content. Concurrent writers (Ray workers, or other processes) are serialised by
the library's own lock file; the library folder must be reachable at the same path from
every worker (a shared filesystem on a cluster).

Ray is optional (``pip install '.[dist]'``); it is imported only when asked for.
"""
from __future__ import annotations

import glob
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from avatars.library import validate_subject_id

from .build import BuildError, BuildResult, BuildSettings, build, is_session

#: How a batch runs: in this process, a local Ray started for it, or a Ray address.
INLINE, LOCAL = "inline", "local"


class BatchError(ValueError):
    """The batch could not start (no sessions matched, Ray missing or unreachable)."""


@dataclass(frozen=True)
class BuildJob:
    """One session to build: its folder, the subject id, an optional capture date."""

    source: str
    subject: str
    captured_at: str | None = None


@dataclass(frozen=True)
class JobOutcome:
    """A job and either its result or the error that stopped it."""

    job: BuildJob
    result: BuildResult | None
    error: BuildError | None
    seconds: float

    @property
    def ok(self) -> bool:
        return self.error is None


_SUFFIX = re.compile(r"[@.].*$")


def subject_from_dir(path) -> str:
    """The subject id of a session folder: its name up to the first ``@`` or ``.``,
    lower-cased (``ada@2026-12-01`` -> ``ada``, ``Ben.visit2`` -> ``ben``)."""
    name = Path(path).name
    subject = _SUFFIX.sub("", name).lower()
    try:
        return validate_subject_id(subject)
    except ValueError as exc:
        raise BatchError(f"{path}: cannot take a subject id from the folder name {name!r} ({exc})") from None


def jobs_from_glob(pattern: str, *, subject: str | None = None, captured_at: str | None = None,
                   ) -> list[BuildJob]:
    """Jobs for the session folders matching ``pattern`` (sorted). ``subject`` None takes
    each subject id from its folder name (:func:`subject_from_dir`)."""
    paths = sorted(Path(p) for p in glob.glob(pattern))
    sessions = [p for p in paths if is_session(p)]
    if not sessions:
        extra = f" ({len(paths)} paths matched, none a session folder)" if paths else ""
        raise BatchError(f"--batch {pattern!r}: no recorded session matches{extra}")
    return [BuildJob(str(p), subject or subject_from_dir(p), captured_at) for p in sessions]


def run_job(job: BuildJob, library: str, settings: BuildSettings, preview=None, progress=None) -> JobOutcome:
    """Build one job into the library at ``library``; a BuildError is returned, not
    raised, so the other jobs of a batch go on."""
    t0 = time.perf_counter()
    try:
        result = build(job.source, job.subject, library, captured_at=job.captured_at, settings=settings,
                       preview=preview, progress=progress)
        return JobOutcome(job, result, None, time.perf_counter() - t0)
    except BuildError as exc:
        return JobOutcome(job, None, exc, time.perf_counter() - t0)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise BatchError("--ray needs Ray, an optional extra: pip install 'rapid-avatar[dist]' "
                         "(or, from a checkout, pip install '.[dist]')") from None
    return ray


def run_batch(jobs: list[BuildJob], library, settings: BuildSettings | None = None, *,
              preview: Callable | None = None, ray: str | None = None, workers: int | None = None,
              report: Callable[[JobOutcome, int, int], None] | None = None) -> list[JobOutcome]:
    """Build every job into ``library`` (a folder). ``ray``: None for this process,
    ``"local"`` for a local Ray with ``workers`` CPUs (default all), or a cluster address
    (``ray://host:10001``, ``host:6379``, ``auto``). ``report(outcome, done, total)`` is
    called as each job finishes. Returns the outcomes in job order."""
    library = str(Path(library).resolve())
    settings = settings if settings is not None else BuildSettings()
    if ray is None:
        out = []
        for k, job in enumerate(jobs):
            outcome = run_job(job, library, settings, preview)
            out.append(outcome)
            if report is not None:
                report(outcome, k + 1, len(jobs))
        return out
    return _run_on_ray(jobs, library, settings, preview, ray, workers, report)


def _run_on_ray(jobs, library, settings, preview, address, workers, report) -> list[JobOutcome]:
    ray = _import_ray()
    # Ray supplies the parallelism: one process per job, no process pool inside it.
    task_settings = replace(settings, reconstruct=replace(settings.reconstruct, workers=1), progress=False)
    started = False
    try:
        if not ray.is_initialized():
            if address == LOCAL:
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
            started = True
    except Exception as exc:  # Ray raises ConnectionError, RuntimeError, ValueError, ...
        raise BatchError(f"--ray {address}: could not start or reach Ray ({type(exc).__name__}: {exc})") \
            from None
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(run_job)
        refs = [task.remote(job, library, task_settings, preview) for job in jobs]
        index = {ref: k for k, ref in enumerate(refs)}
        out: list[JobOutcome | None] = [None] * len(jobs)
        pending, done = list(refs), 0
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                k = index[ref]
                try:
                    out[k] = ray.get(ref)
                except Exception as exc:  # the worker died (out of memory, killed)
                    err = BuildError("worker", f"the Ray task failed: {type(exc).__name__}: {exc}",
                                     jobs[k].source)
                    out[k] = JobOutcome(jobs[k], None, err, 0.0)
                done += 1
                if report is not None:
                    report(out[k], done, len(jobs))
        return [o for o in out if o is not None]
    finally:
        if started:
            ray.shutdown()


def print_outcome(outcome: JobOutcome, done: int, total: int) -> None:
    """Default per-job line for a command line."""
    if outcome.ok:
        r = outcome.result
        print(f"[{done}/{total}] {r.subject} {r.capture_id}: {r.total_s:.1f} s "
              f"(height {r.measurements.get('height_m', float('nan')):.3f} m)", flush=True)
    else:
        print(f"[{done}/{total}] {outcome.job.subject} FAILED: {outcome.error}", file=sys.stderr, flush=True)
