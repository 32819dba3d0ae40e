"""Render one job to files, and :func:`render_sweep`: the sweep, in this process or on Dask.

Files of a job ``NAME`` (both atomic: a hidden temporary file renamed into place):

1. ``NAME.png``, the 8-bit sRGB preview, written *first*;
2. ``NAME.exr``, float32, whose header records the job (see :data:`HEADER_FIELDS`), the
   SHA-256 of the PNG beside it and the job's resume key.

A job is *complete* when its EXR reads and its ``job_key`` equals the job's key (the job's
updates with keys sorted, spp, seed, variant, the scene's content hash, the XML parameters;
:func:`mi_normalmap.batch.jobs.job_key`). A kill between the two renames leaves a new PNG
beside an old (or no) EXR: the EXR does not match the job, so the job renders again. A
skipped job whose PNG does not hash to the EXR's ``png_sha256`` gets its preview remade from
the EXR.
"""
from __future__ import annotations

import hashlib
import os
import re
import socket
import sys
import time
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from ..images import write_png_preview
from ..io.exr import read_exr, write_exr
from .jobs import SweepJob, _file_hash, job_key, normalize_jobs, scene_content_hash
from .manifest import (MANIFEST_NAME, FolderLock, Manifest, ManifestWriter, read_manifest,
                       rows_by_name)
from .session import SceneSession

__all__ = ["HEADER_FIELDS", "is_complete", "render_frame", "render_job", "render_sweep",
           "scene_label", "write_frame"]

#: EXR header attributes a sweep writes.
HEADER_FIELDS = ("job", "params", "xml_params", "spp", "seed", "variant", "scene",
                 "scene_hash", "job_key", "png_sha256", "render_time_s", "mitsuba_version",
                 "drjit_version", "mi_normalmap_version")

#: zlib level of the previews: fast (the sweep's files are written while the next job renders,
#: on the same CPUs).
_PNG_LEVEL = 1

_TMP = re.compile(r"^\..+\.(exr|png)\.[0-9a-f]{12}\.tmp$")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mi-normalmap")
    except PackageNotFoundError:  # pragma: no cover - running from a bare checkout
        return "unknown"


def scene_label(scene) -> str:
    """How the header names the scene: the XML's absolute path, ``<dict>`` or ``<mi.Scene>``."""
    if isinstance(scene, (str, os.PathLike)):
        return str(Path(scene).resolve())
    return "<dict>" if isinstance(scene, Mapping) else "<mi.Scene>"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _rel_rmse(image: np.ndarray, ref: np.ndarray) -> float:
    ref = np.asarray(ref, dtype=np.float64)
    img = np.asarray(image, dtype=np.float64)[..., : ref.shape[-1] if ref.ndim == 3 else None]
    if img.shape != ref.shape:
        raise ValueError(f"reference has shape {ref.shape}; the render {img.shape}")
    return float(np.sqrt(np.mean((img - ref) ** 2)) / max(np.sqrt(np.mean(ref ** 2)), 1e-30))


def _reference_error(reference, job: SweepJob, image: np.ndarray):
    """Relative RMSE of ``image`` against the reference (``None`` when there is none)."""
    if reference is None:
        return None
    ref = reference(job.as_dict()) if callable(reference) else reference
    return _rel_rmse(image, ref)


def _row(job: SweepJob, status: str, key: str, ctx: Mapping, *, seconds=None, error=None,
         failure=None, worker=None) -> dict:
    return {"index": job.index, "name": job.name, "file": f"{job.name}.exr", "status": status,
            "params": job.updates, "xml_params": job.xml_params, "spp": job.spp,
            "seed": job.seed, "variant": ctx["variant"], "render_time_s": seconds,
            "error_vs_reference": error, "failure": failure, "key": key,
            "scene_hash": ctx["scene_hash"], "worker": worker}


def render_frame(session: SceneSession, job: SweepJob, reference=None):
    """Apply ``job`` and render it: ``(image, render seconds, error vs reference or None)``."""
    import drjit as dr

    dr.sync_thread()
    start = time.perf_counter()
    image = session.render(job)
    seconds = time.perf_counter() - start
    return image, seconds, _reference_error(reference, job, image)


def write_frame(out_dir, job: SweepJob, key: str, ctx: Mapping, image, seconds: float,
                error) -> dict:
    """Write ``job``'s PNG, then its EXR (module docstring); return its manifest row.
    ``ctx``: ``variant``, ``scene``, ``scene_hash``."""
    import drjit as dr
    import mitsuba as mi

    out = Path(out_dir)
    png = write_png_preview(out / f"{job.name}.png", image, compress_level=_PNG_LEVEL)
    meta = {"job": job.name, "params": _json(job.updates), "xml_params": _json(job.xml_params),
            "spp": job.spp, "seed": str(job.seed), "variant": ctx["variant"],
            "scene": ctx["scene"], "scene_hash": ctx["scene_hash"], "job_key": key,
            "png_sha256": _sha256(png), "render_time_s": float(seconds),
            "mitsuba_version": mi.__version__, "drjit_version": dr.__version__,
            "mi_normalmap_version": _version()}
    write_exr(out / f"{job.name}.exr", image, metadata=meta)
    return _row(job, "rendered", key, ctx, seconds=float(seconds), error=error,
                worker=f"{socket.gethostname()}:{os.getpid()}")


def render_job(session: SceneSession, job: SweepJob, key: str, out_dir, ctx: Mapping,
               reference=None) -> dict:
    """:func:`render_frame` then :func:`write_frame`: one job to files; its manifest row."""
    image, seconds, error = render_frame(session, job, reference)
    return write_frame(out_dir, job, key, ctx, image, seconds, error)


def _json(value) -> str:
    import json

    return json.dumps(value, sort_keys=True, separators=(",", ":"))


def is_complete(out_dir, name: str, key: str) -> dict | None:
    """The EXR header of ``<out_dir>/<name>.exr`` if it is a complete render with resume key
    ``key`` (the PNG preview remade from it when missing or not its own), else ``None``."""
    exr = Path(out_dir) / f"{name}.exr"
    if not exr.is_file():
        return None
    try:
        image, meta = read_exr(exr)
    except ValueError:
        return None
    if meta.get("job_key") != key:
        return None
    png = exr.with_suffix(".png")
    if not png.is_file() or _sha256(png) != meta.get("png_sha256"):
        write_png_preview(png, image, compress_level=_PNG_LEVEL)
    meta["_image"] = image
    return meta


def _clean_temporaries(out: Path) -> None:
    """Remove temporary files of atomic writes left by killed processes (we hold the lock)."""
    for p in out.iterdir():
        if _TMP.match(p.name):
            p.unlink(missing_ok=True)


def _bar(total: int, initial: int, progress: bool):
    from tqdm import tqdm

    isatty = getattr(sys.stderr, "isatty", None)
    return tqdm(total=total, initial=initial, unit="frame", desc="sweep", file=sys.stderr,
                dynamic_ncols=True, disable=not (progress and callable(isatty) and isatty()))


def render_sweep(scene, jobs: Iterable[Mapping], out_dir, *, spp: int, seed: int = 0,
                 reference=None, executor=None, progress: bool = True,
                 params: Mapping[str, str] | None = None, variant: str | None = None,
                 force: bool = False, keep_going: bool = False,
                 session: SceneSession | None = None) -> Manifest:
    """Render one image per job of ``scene`` into ``out_dir``; resumable. See docs/batch.md.

    Args:
        scene: an XML path, a scene dict or a loaded ``mi.Scene`` (changed in place during
            the sweep, back to its loaded values afterwards). With an executor: an XML path.
        jobs: dicts of updates (:mod:`mi_normalmap.batch.jobs`): traverse names, aliases
            (``SHAPE.rotate``, ``TEXTURE.filename``), XML ``$parameters``, and optional
            ``name``, ``seed``, ``spp``. Each job starts from the scene as loaded.
        out_dir: the folder (created); ``<name>.exr`` + ``<name>.png`` per job and
            ``manifest.jsonl``. Locked for the sweep (:class:`FolderInUseError`).
        spp, seed: samples per pixel and seed of jobs that do not name their own.
        reference: ``None``, an image (array or EXR path) or ``callable(job_dict) -> image``;
            each row then has ``error_vs_reference``, the relative RMSE
            ``sqrt(mean((x - ref)^2)) / sqrt(mean(ref^2))``.
        executor: ``None`` (this process, the active variant), a ``distributed.Client``, or
            ``"dask"`` (a 2-worker ``LocalCluster`` on loopback, closed afterwards).
        progress: a tqdm bar with ETA on stderr (when it is a terminal).
        params: XML ``$parameters`` to load the scene with (XML path only).
        variant: the workers' variant with an executor (default: the active one).
        force: render complete jobs again.
        keep_going: record a failing job and continue (else it raises after its row).
        session: reuse an already loaded :class:`SceneSession` of ``scene`` (local only).

    Returns:
        :class:`Manifest`, rows in job order.

    Raises:
        FolderInUseError: another sweep holds ``out_dir``.
        TypeError / ValueError / KeyError: malformed jobs or unknown parameter names (before
            anything renders, locally).
    """
    import mitsuba as mi

    jobs = normalize_jobs(jobs, spp=spp, seed=seed)
    out = Path(out_dir)
    load_params = {k: str(v) for k, v in (params or {}).items()}
    if isinstance(reference, (str, os.PathLike)):
        reference = read_exr(reference)[0]
    remote = executor is not None
    if remote:
        if not isinstance(scene, (str, os.PathLike)):
            raise TypeError("render_sweep: with an executor the scene must be an XML path "
                            f"(the workers load it); got {type(scene).__name__}")
        scene = Path(scene).resolve()
        if not scene.is_file():
            raise FileNotFoundError(f"render_sweep: scene file not found: {scene}")
        variant = variant or mi.variant()
        if not variant:
            raise ValueError("render_sweep: give variant= (or activate one) for the workers")
    else:
        if session is None:
            session = SceneSession(scene, load_params)
        variant = mi.variant()
        session.prepare({k for j in jobs for k in j.updates})
    base = Path(scene).resolve().parent if isinstance(scene, (str, os.PathLike)) else Path.cwd()
    ctx = {"variant": variant, "scene": scene_label(scene)}
    out.mkdir(parents=True, exist_ok=True)
    with FolderLock(out):
        _clean_temporaries(out)
        hashes: dict = {}
        keys = []
        for job in jobs:
            xml = {**load_params, **job.xml_params}
            hkey = tuple(sorted(xml.items()))
            if hkey not in hashes:
                hashes[hkey] = scene_content_hash(scene, xml)
            files = {k: _file_hash(Path(v) if Path(v).is_absolute() else base / v)
                     for k, v in job.updates.items() if k.endswith(".filename")}
            keys.append(job_key(job, variant=variant, scene_hash=hashes[hkey],
                                load_params=load_params, files=files))
        ctx["scene_hash"] = next(iter(hashes.values())) if len(hashes) == 1 else "per-job"
        rows: list = [None] * len(jobs)
        previous = rows_by_name(read_manifest(out / MANIFEST_NAME))
        writer = ManifestWriter(out / MANIFEST_NAME)
        todo = []
        try:
            for job, key in zip(jobs, keys):
                meta = None if force else is_complete(out, job.name, key)
                if meta is None:
                    todo.append((job, key))
                    continue
                seconds = meta.get("render_time_s")
                err = _reference_error(reference, job, meta["_image"])
                rows[job.index] = _row(job, "skipped", key, ctx, error=err, seconds=(
                    seconds if isinstance(seconds, float) else None))
                if previous.get(job.name, {}).get("key") != key:
                    writer.append(rows[job.index])  # rendered, but its row was lost
            bar = _bar(len(jobs), len(jobs) - len(todo), progress)
            try:
                if not todo:
                    finished = []
                elif remote:
                    from .dask import run_on_dask

                    finished = run_on_dask(executor, scene, load_params, variant, todo, out,
                                           ctx, reference, keep_going)
                else:
                    finished = _run_here(session, todo, out, ctx, reference, keep_going)
                for row in finished:
                    rows[row["index"]] = row
                    writer.append(row)
                    bar.update(1)
            finally:
                bar.close()
        finally:
            writer.close()
            if not remote and session is not None:
                session.reset()
        _clean_temporaries(out)
    return Manifest(out, out / MANIFEST_NAME, tuple(rows))


def _run_here(session, todo, out, ctx, reference, keep_going):
    """Yield the rows of ``todo`` rendered in this process, in order.

    Job ``k``'s files are written by one background thread while job ``k + 1`` renders
    (compression and ``fsync`` release the GIL, as do Dr.Jit's kernels), so the files cost
    little time beyond the renders; at most one job's files are pending at any time.
    """
    from concurrent.futures import ThreadPoolExecutor

    from .._util import one_line

    pending = None  # (job, key, future of its row)
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="sweep-writer") as pool:
        def settle():
            nonlocal pending
            job, key, fut = pending
            pending = None
            try:
                return fut.result(), None
            except Exception as exc:
                return _row(job, "failed", key, ctx, failure=one_line(exc, with_type=True)), exc

        for job, key in todo:
            try:
                frame, failure = render_frame(session, job, reference), None
            except Exception as exc:
                frame, failure = None, exc
            if pending is not None:
                row, err = settle()
                yield row
                if err is not None and not keep_going:
                    raise err
            if failure is not None:
                yield _row(job, "failed", key, ctx, failure=one_line(failure, with_type=True))
                if not keep_going:
                    raise failure
                continue
            pending = (job, key, pool.submit(write_frame, out, job, key, ctx, *frame))
        if pending is not None:
            row, err = settle()
            yield row
            if err is not None and not keep_going:
                raise err
