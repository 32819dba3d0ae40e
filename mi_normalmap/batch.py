"""Batches and parameter sweeps of XML scenes: resumable, with atomic outputs.

A batch is a list of :class:`Job` (scene, ``$parameters``, output EXR, spp, seed).
:func:`run_batch` renders them in order with :func:`mi_normalmap.render.render_to_files`
(EXR + PNG preview) and writes a summary table (CSV). Both kinds of file are written
atomically (a temporary file renamed into place), so an interrupted batch (an exception,
Ctrl-C, a killed process) leaves every output either complete or absent, never half-written.
An exception or Ctrl-C removes the temporary file; a process killed outright (SIGKILL, power
loss) can leave one behind, hidden (``.NAME.<hex>.tmp``) and ignored by the resume.

Resuming
--------
Run the same batch again: a job whose output is *complete* is skipped. Complete means: the
file is a readable OpenEXR (:func:`mi_normalmap.io.exr.read_exr`) whose metadata says it was
rendered from the same job: ``scene`` (the absolute path of the XML), ``params``
(``name=value;...``), ``spp`` (when the job fixes it) and ``seed``. A file that is truncated,
not an EXR, or from another job (e.g. rendered with other spp) is rendered again and replaced.
What is *not* detected: an edited scene file or texture (same path, new content). Delete the
outputs, or pass ``force=True``, after editing a scene. A missing PNG preview of a complete
EXR is remade from the EXR without rendering.

The summary CSV (one row per job, in job order) is rewritten atomically after every job, so
it is valid at any moment; its columns are :data:`SUMMARY_COLUMNS`.

Execution is a plain loop in the calling process, in the active Mitsuba variant (Dask or
another scheduler is deliberately not used: a Mitsuba variant and its registered plugins are
per-process state, so distributing jobs means one process per worker, each calling
:func:`run_batch` on its share of the jobs; the skip logic makes overlapping shares safe to
rerun).

The CLI verb ``mi-normalmap sweep`` maps onto :func:`sweep` (values parsed by
:func:`parse_values`).
"""
from __future__ import annotations

import csv
import io
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from ._util import atomic_write, one_line
from .images import write_png_preview
from .io.exr import read_exr

__all__ = [
    "SUMMARY_COLUMNS",
    "STATUSES",
    "Job",
    "JobResult",
    "BatchReport",
    "is_complete",
    "run_batch",
    "sweep_jobs",
    "sweep",
    "parse_values",
    "write_csv",
]

#: Columns of the summary CSV, in order.
SUMMARY_COLUMNS = ("index", "scene", "params", "output", "status", "spp", "seed",
                   "render_time_s", "error")
#: ``JobResult.status`` values: rendered now, skipped (complete output found), failed.
STATUSES = ("rendered", "skipped", "failed")


def _params_string(params: Mapping[str, str]) -> str:
    """``name=value;...`` exactly as :func:`mi_normalmap.render.render_to_files` records it."""
    from .render import _param_strings

    return ";".join(f"{k}={v}" for k, v in _param_strings(params).items())


@dataclass(frozen=True)
class Job:
    """One render of an XML scene.

    Attributes:
        scene: the XML file (stored as an absolute path, so a batch resumes from any
            working directory).
        output: the ``.exr`` to write (its ``.png`` preview goes beside it).
        params: XML ``$name`` parameters (values str, int, float or bool), as for
            :func:`mi_normalmap.render.load_scene`.
        spp: samples per pixel; ``None`` uses the scene's ``sample_count``.
        seed: sampler seed (``>= 0``).

    Raises:
        ValueError: ``output`` does not end in ``.exr``, ``spp``/``seed`` out of range, or a
            malformed parameter name.
        TypeError: a parameter value of an unsupported type.
    """

    scene: Path
    output: Path
    params: Mapping[str, str] = field(default_factory=dict)
    spp: int | None = None
    seed: int = 0

    def __post_init__(self):
        object.__setattr__(self, "scene", Path(self.scene).expanduser().resolve())
        object.__setattr__(self, "output", Path(self.output))
        if self.output.suffix.lower() != ".exr":
            raise ValueError(f"Job: output={str(self.output)!r} must end in .exr")
        for name, value, low in (("spp", self.spp, 1), ("seed", self.seed, 0)):
            if value is None and name == "spp":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"Job: {name}={value!r} is invalid; accepted: an integer "
                                 f">= {low}{' or None' if name == 'spp' else ''}")
            object.__setattr__(self, name, int(value))
        object.__setattr__(self, "params", dict(self.params))
        _params_string(self.params)  # validates names and value types

    @property
    def params_string(self) -> str:
        """The parameters as recorded in the EXR metadata (``name=value;...``)."""
        return _params_string(self.params)


@dataclass(frozen=True)
class JobResult:
    """The outcome of one job.

    Attributes:
        job: the job.
        status: one of :data:`STATUSES`.
        spp: samples per pixel of the output (``None`` if it failed before rendering).
        render_time_s: render time of this run, or of the earlier run for a skipped job
            (from the file's metadata); ``None`` if unknown.
        error: one-line message of the exception for a failed job, else ``None``.
    """

    job: Job
    status: str
    spp: int | None = None
    render_time_s: float | None = None
    error: str | None = None


@dataclass(frozen=True)
class BatchReport:
    """What :func:`run_batch` did: one :class:`JobResult` per job, in job order."""

    results: tuple[JobResult, ...]
    summary_csv: Path | None

    def count(self, status: str) -> int:
        """Number of jobs with ``status`` (one of :data:`STATUSES`)."""
        if status not in STATUSES:
            raise ValueError(f"BatchReport.count: status={status!r}; accepted: {STATUSES}")
        return sum(r.status == status for r in self.results)

    @property
    def ok(self) -> bool:
        """No job failed."""
        return self.count("failed") == 0


# ---------------------------------------------------------------------------------------
# Completeness
# ---------------------------------------------------------------------------------------
def _read_metadata(path: Path) -> dict | None:
    """The EXR metadata of ``path``, or ``None`` if it is missing or not a readable EXR."""

    if not path.is_file():
        return None
    try:
        return read_exr(path)[1]
    except ValueError:
        return None


def _matches(job: Job, meta: Mapping) -> bool:
    if meta.get("scene") != str(job.scene) or meta.get("seed") != job.seed:
        return False
    if meta.get("params", "") != job.params_string:
        return False
    if job.spp is not None and meta.get("spp") != job.spp:
        return False
    return isinstance(meta.get("spp"), int)


def is_complete(job: Job) -> bool:
    """Whether ``job.output`` is a readable EXR rendered from this job (module docstring)."""
    meta = _read_metadata(job.output)
    return meta is not None and _matches(job, meta)


# ---------------------------------------------------------------------------------------
# Summary table
# ---------------------------------------------------------------------------------------
def write_csv(path, columns: Sequence[str], rows) -> Path:
    """Write a CSV table (header ``columns``, then ``rows``) to ``path`` atomically.

    The text goes to a hidden temporary file in the same folder, which is renamed over
    ``path`` when complete; on any exception it is removed and ``path`` is untouched.
    """
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows(rows)
    data = buffer.getvalue().encode("utf-8")
    return atomic_write(path, lambda f: f.write(data))


def _summary_rows(jobs: Sequence[Job], results: Sequence[JobResult | None]) -> list[list]:
    rows = []
    for i, (job, res) in enumerate(zip(jobs, results)):
        status = "pending" if res is None else res.status
        spp = job.spp if res is None or res.spp is None else res.spp
        seconds = None if res is None else res.render_time_s
        rows.append([i, str(job.scene), job.params_string, str(job.output), status,
                     "" if spp is None else spp, job.seed,
                     "" if seconds is None else f"{seconds:.6g}",
                     "" if res is None or res.error is None else res.error])
    return rows


# ---------------------------------------------------------------------------------------
# Running
# ---------------------------------------------------------------------------------------
def _skip(job: Job, meta: Mapping) -> JobResult:
    """A complete output: remake a missing preview, report the earlier render."""
    png = job.output.with_suffix(".png")
    if not png.is_file():

        write_png_preview(png, read_exr(job.output)[0])
    seconds = meta.get("render_time_s")
    return JobResult(job, "skipped", spp=meta["spp"],
                     render_time_s=float(seconds) if isinstance(seconds, float) else None)


def _check_jobs(jobs) -> list[Job]:
    jobs = list(jobs)
    for i, job in enumerate(jobs):
        if not isinstance(job, Job):
            raise TypeError(f"run_batch: jobs[{i}] is a {type(job).__name__}; accepted: Job")
    seen: dict[Path, int] = {}
    for i, job in enumerate(jobs):
        key = job.output.expanduser().resolve()
        if key in seen:
            raise ValueError(f"run_batch: jobs[{seen[key]}] and jobs[{i}] write the same output "
                             f"{str(job.output)!r}")
        seen[key] = i
    return jobs


def run_batch(jobs: Sequence[Job], *, summary_csv=None, force: bool = False,
              keep_going: bool = False, progress: bool = True,
              render_fn: Callable | None = None) -> BatchReport:
    """Render ``jobs`` in order, skipping complete outputs (see the module docstring).

    Args:
        jobs: the jobs; no two may write the same output.
        summary_csv: path of the summary table (:data:`SUMMARY_COLUMNS`), rewritten
            atomically after every job; ``None`` for none. Rows of jobs not reached yet say
            ``pending``.
        force: render every job even if its output is complete.
        keep_going: on a failing job, record it (status ``failed``, the message in ``error``)
            and continue; by default the exception propagates after the summary is written.
            ``KeyboardInterrupt`` always propagates.
        progress: a tqdm bar over jobs on stderr (only when stderr is a terminal).
        render_fn: the renderer, ``render_fn(scene, out_exr, spp=, seed=, params=,
            progress=)`` returning an object with ``spp`` and ``render_time_s``; default
            :func:`mi_normalmap.render.render_to_files` (needs an active Mitsuba variant and,
            for our plugins, :func:`mi_normalmap.register`).

    Returns:
        :class:`BatchReport`.

    Raises:
        TypeError / ValueError: a malformed job list (before anything is rendered).
        Whatever a job raises, unless ``keep_going``.
    """
    from tqdm import tqdm

    jobs = _check_jobs(jobs)
    if render_fn is None:
        from .render import render_to_files as render_fn
    summary = None if summary_csv is None else Path(summary_csv)
    if summary is not None:
        summary.parent.mkdir(parents=True, exist_ok=True)
    results: list[JobResult | None] = [None] * len(jobs)

    def write_summary():
        if summary is not None:
            write_csv(summary, SUMMARY_COLUMNS, _summary_rows(jobs, results))

    isatty = getattr(sys.stderr, "isatty", None)
    bar = tqdm(total=len(jobs), unit="job", desc="batch", file=sys.stderr, leave=False,
               disable=not (progress and callable(isatty) and isatty()))
    try:
        write_summary()
        for i, job in enumerate(jobs):
            meta = None if force else _read_metadata(job.output)
            if meta is not None and _matches(job, meta):
                results[i] = _skip(job, meta)
            else:
                try:
                    job.output.parent.mkdir(parents=True, exist_ok=True)
                    done = render_fn(job.scene, job.output, spp=job.spp, seed=job.seed,
                                     params=job.params or None, progress=False)
                    results[i] = JobResult(job, "rendered", spp=int(done.spp),
                                           render_time_s=float(done.render_time_s))
                except Exception as exc:
                    results[i] = JobResult(job, "failed", error=one_line(exc, with_type=True))
                    if not keep_going:
                        write_summary()
                        raise
            write_summary()
            bar.update(1)
    finally:
        bar.close()
    return BatchReport(tuple(results), summary)


# ---------------------------------------------------------------------------------------
# Sweeps
# ---------------------------------------------------------------------------------------
def parse_values(text: str) -> list[str]:
    """Parse a sweep's values: ``"a,b,c"`` (listed) or ``"start:stop:count"`` (evenly spaced).

    ``start:stop:count`` gives ``count`` numbers from ``start`` to ``stop`` *exclusive*, as
    ``numpy.linspace(start, stop, count, endpoint=False)`` (so ``0:360:12`` is a full turn in
    30 degree steps without repeating 0 = 360). Numbers are formatted with ``repr`` of the
    float (round-trip exact) or as integers when integral.

    Raises:
        ValueError: an empty list, a malformed range, ``count < 1``.
    """
    if not isinstance(text, str):
        raise TypeError(f"parse_values: text must be a str, got {type(text).__name__}")
    if ":" in text:
        parts = text.split(":")
        try:
            start, stop, count = float(parts[0]), float(parts[1]), int(parts[2])
            if len(parts) != 3:
                raise IndexError
        except (ValueError, IndexError):
            raise ValueError(f"parse_values: {text!r} is not start:stop:count (e.g. 0:360:12)"
                             ) from None
        if count < 1 or not (math.isfinite(start) and math.isfinite(stop)):
            raise ValueError(f"parse_values: {text!r}: need finite start/stop and count >= 1")
        values = np.linspace(start, stop, count, endpoint=False)
        return [str(int(v)) if float(v).is_integer() else repr(float(v)) for v in values]
    values = [v.strip() for v in text.split(",")]
    if not values or any(not v for v in values):
        raise ValueError(f"parse_values: {text!r} has an empty value; accepted: a,b,c or "
                         "start:stop:count")
    return values


def sweep_jobs(scene, out_dir, param: str, values: Sequence, *, spp: int | None = None,
               seed: int = 0, params: Mapping[str, str] | None = None,
               stem: str | None = None) -> list[Job]:
    """One job per value of the XML parameter ``param``.

    Output ``k`` is ``out_dir / f"{stem}_{k:04d}.exr"`` (``stem`` defaults to the scene's
    file name without ``.xml``); the other ``params`` are the same for every job.

    Raises:
        ValueError: ``values`` is empty, or ``params`` also sets ``param``.
    """
    values = list(values)
    if not values:
        raise ValueError("sweep_jobs: values is empty; give at least one value")
    fixed = dict(params or {})
    if param in fixed:
        raise ValueError(f"sweep_jobs: params also sets the swept parameter {param!r}")
    scene = Path(scene)
    stem = scene.stem if stem is None else stem
    return [Job(scene, Path(out_dir) / f"{stem}_{k:04d}.exr", {**fixed, param: v},
                spp=spp, seed=seed) for k, v in enumerate(values)]


def sweep(scene, out_dir, param: str, values: Sequence, *, spp: int | None = None,
          seed: int = 0, params: Mapping[str, str] | None = None, force: bool = False,
          keep_going: bool = False, progress: bool = True) -> BatchReport:
    """Render ``scene`` once per value of ``param`` into ``out_dir``; resumable.

    :func:`sweep_jobs` + :func:`run_batch` with the summary in ``out_dir / "summary.csv"``.
    What the CLI verb ``mi-normalmap sweep SCENE.xml -o OUT_DIR --param NAME --values
    VALUES [--spp N] [--seed S] [-D name=value ...] [--force] [--keep-going]`` calls (after
    choosing the variant and registering the plugins), with ``values=parse_values(VALUES)``.
    """
    out = Path(out_dir)
    jobs = sweep_jobs(scene, out, param, values, spp=spp, seed=seed, params=params)
    return run_batch(jobs, summary_csv=out / "summary.csv", force=force,
                     keep_going=keep_going, progress=progress)
