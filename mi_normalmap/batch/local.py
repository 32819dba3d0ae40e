"""The sweep itself: :func:`render_sweep`, in this process or on Dask (docs/batch.md).

The sweep normalises the jobs, takes the folder's lock, computes each job's resume key,
skips complete jobs (:func:`mi_normalmap.batch.frames.is_complete`), renders the rest
(:mod:`~mi_normalmap.batch.frames`) here or on a cluster (:mod:`~mi_normalmap.batch.dask`)
and appends one manifest row per finished job.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Iterable, Mapping

from .._util import clean_stale_temporaries_in
from ..io.exr import COMPRESSIONS, read_exr
from .frames import (DEFAULT_COMPRESSION, _reference_error, _row, is_complete, render_frame,
                     scene_label, write_frame)
from .jobs import _file_hash, job_key, normalize_jobs, scene_content_hash
from .manifest import (MANIFEST_NAME, FolderLock, Manifest, ManifestWriter, read_manifest,
                       rows_by_name)
from .session import SceneSession, check_freeze
from . import writer as _writer
from .writer import WRITERS, WriterProcess

__all__ = ["render_sweep"]


def _clean_temporaries(out: Path) -> None:
    """Remove the temporaries of atomic writes left in ``out`` by killed processes (their
    writer's pid is gone, or they are a day old; :func:`clean_stale_temporaries_in`): once
    before the first job and once after the last, while the sweep holds the folder's lock.
    The files of a sweep are written without a scan per file."""
    clean_stale_temporaries_in(out)


def _bar(total: int, initial: int, progress: bool):
    from tqdm import tqdm

    isatty = getattr(sys.stderr, "isatty", None)
    return tqdm(total=total, initial=initial, unit="frame", desc="sweep", file=sys.stderr,
                dynamic_ncols=True, disable=not (progress and callable(isatty) and isatty()))


#: With ``freeze="auto"``, a local sweep with fewer jobs than this to render renders traced:
#: recording costs about one traced frame more (twice: the first job, and again at Dr.Jit's
#: auto_opaque), which fewer jobs do not win back (session 7, scratch short_sweeps.py,
#: sphere.xml at 128 x 128: 1 job +25 %, 2 jobs +8 %, 3 jobs -3 %, 20 jobs -10 % per frame;
#: rotating.xml at 256 x 256: +2 %, -1 %, -5 %, -7 %).
AUTO_FREEZE_MIN_JOBS = 3


def render_sweep(scene, jobs: Iterable[Mapping], out_dir, *, spp: int, seed: int = 0,
                 reference=None, executor=None, progress: bool = True,
                 params: Mapping[str, str] | None = None, variant: str | None = None,
                 force: bool = False, keep_going: bool = False,
                 session: SceneSession | None = None, preview: bool = False,
                 compression: str = DEFAULT_COMPRESSION, outputs: str = "shared",
                 writer: str = "auto", freeze: bool | str = "auto") -> Manifest:
    """Render one image per job of ``scene`` into ``out_dir``; resumable. See docs/batch.md.

    Args:
        scene: an XML path, a scene dict or a loaded ``mi.Scene`` (changed in place during
            the sweep, back to its loaded values afterwards). With an executor: an XML path.
        jobs: dicts of updates (:mod:`mi_normalmap.batch.jobs`): traverse names, aliases
            (``SHAPE.rotate``, ``TEXTURE.filename``), XML ``$parameters``, and optional
            ``name``, ``seed``, ``spp``. Each job starts from the scene as loaded.
        out_dir: the folder (created); ``<name>.exr`` per job (+ ``<name>.png`` with
            ``preview``) and ``manifest.jsonl``. Locked for the sweep
            (:class:`FolderInUseError`).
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
        preview: also write an 8-bit sRGB PNG preview per job (off by default: ~22 ms of
            CPU per 256 x 256 frame, 5x its uncompressed EXR; see docs/batch.md, "Speed").
            A resume with ``preview`` makes the missing ones from the EXRs.
        compression: the EXRs' (lossless) compression, one of
            :data:`mi_normalmap.io.exr.COMPRESSIONS`; default ``"none"``
            (:data:`~mi_normalmap.batch.frames.DEFAULT_COMPRESSION`). Not part of the
            resume key: a rerun with another compression keeps the files it finds.
        outputs: with an executor, who writes the files: ``"shared"`` (the workers, into
            ``out_dir`` on storage every host sees) or ``"client"`` (the workers return the
            pixels and this process writes them: clusters without shared storage).
        writer: locally, who encodes and writes the files while the next jobs render:
            ``"inline"`` (this thread, while the next job's kernels run),
            ``"process"`` (a child process, :mod:`~mi_normalmap.batch.writer`: the EXR
            encoding then never holds this process's GIL, which the render loop needs),
            ``"thread"`` (a thread of this process), ``"auto"`` (the default: a process in
            GPU variants for :data:`~mi_normalmap.batch.writer.MIN_JOBS` jobs to render or
            more, inline in LLVM variants, else a thread:
            :func:`~mi_normalmap.batch.writer.auto_writer`).
            Not used with an executor (the workers write, or this process with
            ``outputs="client"``).
        freeze: render one-pass jobs frozen in JIT variants (Dr.Jit's ``dr.freeze``: the
            kernels recorded once, replayed without tracing; ~5 % faster per frame here;
            docs/batch.md, "Frozen renders"). Only the parameters of
            :data:`~mi_normalmap.batch.session.FREEZE_SAFE` are known to replay exactly:
            ``"auto"`` (default) freezes a sweep of those only, from
            :data:`AUTO_FREEZE_MIN_JOBS` jobs to render on, and renders any other sweep
            traced; ``True`` refuses any other (``ValueError`` before anything renders);
            ``False`` never freezes. A scene Dr.Jit refuses to record renders traced (with
            a ``RuntimeWarning`` for ``True``). With ``session``, set on it for this sweep.

    Returns:
        :class:`Manifest`, rows in job order.

    Raises:
        FolderInUseError: another sweep holds ``out_dir``.
        TypeError / ValueError / KeyError: malformed jobs or unknown parameter names (before
            anything renders, locally).
    """
    import mitsuba as mi

    if compression not in COMPRESSIONS:
        raise ValueError(f"render_sweep: compression={compression!r}; accepted: "
                         f"{', '.join(COMPRESSIONS)}")
    if outputs not in ("shared", "client"):
        raise ValueError(f"render_sweep: outputs={outputs!r}; accepted: 'shared', 'client'")
    if writer not in WRITERS:
        raise ValueError(f"render_sweep: writer={writer!r}; accepted: "
                         f"{', '.join(map(repr, WRITERS))}")
    if not isinstance(preview, bool):
        raise TypeError(f"render_sweep: preview={preview!r}; accepted: True or False")
    check_freeze(freeze)
    jobs = normalize_jobs(jobs, spp=spp, seed=seed)
    out = Path(out_dir)
    writing = {"preview": preview, "compression": compression}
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
        given_freeze, session.freeze = session.freeze, freeze
        session.drop_recording()  # a change made by hand since the last sweep is seen
        variant = mi.variant()
        try:
            session.prepare({k for j in jobs for k in j.updates})
            session.frozen()  # freeze=True: refuse a parameter a replay may not follow, up front
        except BaseException:
            session.freeze = given_freeze  # a caller's session keeps its own setting
            raise
    base = Path(scene).resolve().parent if isinstance(scene, (str, os.PathLike)) else Path.cwd()
    ctx = {"variant": variant, "scene": scene_label(scene)}
    out.mkdir(parents=True, exist_ok=True)
    with FolderLock(out):
        _clean_temporaries(out)
        hashes: dict = {}
        keys, contexts = [], []
        for job in jobs:
            xml = {**load_params, **job.xml_params}
            hkey = tuple(sorted(xml.items()))
            if hkey not in hashes:
                hashes[hkey] = scene_content_hash(scene, xml)
            files = {k: _file_hash(Path(v) if Path(v).is_absolute() else base / v)
                     for k, v in job.updates.items() if k.endswith(".filename")}
            keys.append(job_key(job, variant=variant, scene_hash=hashes[hkey],
                                load_params=load_params, files=files))
            contexts.append({**ctx, "scene_hash": hashes[hkey]})
        rows: list = [None] * len(jobs)
        previous = rows_by_name(read_manifest(out / MANIFEST_NAME))
        rows_out = ManifestWriter(out / MANIFEST_NAME, background=True)
        todo = []
        try:
            for job, key, jctx in zip(jobs, keys, contexts):
                meta = None if force else is_complete(out, job.name, key, preview=preview)
                if meta is None:
                    todo.append((job, key, jctx))
                    continue
                seconds = meta.get("render_time_s")
                err = _reference_error(reference, job, meta["_image"])
                rows[job.index] = _row(job, "skipped", key, jctx, error=err, seconds=(
                    seconds if isinstance(seconds, float) else None))
                if previous.get(job.name, {}).get("key") != key:
                    rows_out.append(rows[job.index])  # rendered, but its row was lost
            bar = _bar(len(jobs), len(jobs) - len(todo), progress)
            finished = []
            try:
                if todo and remote:
                    from .dask import run_on_dask

                    finished = run_on_dask(executor, scene, load_params, variant, todo, out,
                                           reference, keep_going, writing, outputs, freeze)
                elif todo:
                    if freeze == "auto" and len(todo) < AUTO_FREEZE_MIN_JOBS:
                        session.freeze = False  # a recording would not pay for itself
                    finished = _run_here(session, todo, out, reference, keep_going, writing,
                                         writer)
                for row in finished:
                    rows[row["index"]] = row
                    # a local sweep's EXRs are renamed into place unsynced: the manifest
                    # syncs them as a group before their rows (ManifestWriter)
                    rows_out.append(row, unsynced=(out / row["file"],) if not remote and
                                    row["status"] == "rendered" else ())
                    bar.update(1)
            finally:
                bar.close()
                if hasattr(finished, "close"):  # a generator: its writer stops before the lock
                    finished.close()
        finally:
            rows_out.close()
            if not remote and session is not None:
                session.reset()
                session.freeze = given_freeze
            _clean_temporaries(out)
    return Manifest(out, out / MANIFEST_NAME, tuple(rows))


#: Jobs whose files may wait to be written while later jobs render (bounds the memory: one
#: image each). More than one lets a slow write overlap several renders. (Writer thread and
#: process only; the inline writer keeps one frame.)
WRITE_QUEUE = 4
#: ``fsync`` each EXR before its rename (the sweep's way before the group sync of
#: :class:`~mi_normalmap.batch.manifest.ManifestWriter`; ``benchmarks/batch_ab.py`` sets it
#: for its "before" arm). ``False``: the manifest's sync fsyncs them as a group.
SYNC_EACH_FRAME = False


def _start_writer(requested: str):
    """The writer process (``None``: write in this process's thread instead); ``requested``:
    the sweep's ``writer=`` (``"process"``: fail rather than fall back to the thread)."""
    try:
        return WriterProcess(wait_ready=requested == "process")
    except (OSError, ValueError) as exc:  # no interpreter to run, no fd passing
        if requested == "process":
            raise
        import warnings

        warnings.warn(f"render_sweep: no writer process ({exc}); the files are written by a "
                      "thread", RuntimeWarning, stacklevel=3)
        return None


def _run_here(session, todo, out, reference, keep_going, files, writer="thread"):
    """Yield the rows of ``todo`` rendered in this process, in order.

    ``writer`` (``"auto"``: :func:`~mi_normalmap.batch.writer.auto_writer`):

    * ``"inline"``: this thread writes job ``k``'s files after it has launched job
      ``k + 1``'s kernels, while they run (:meth:`SceneSession.launch`); no other thread.
    * ``"thread"``: one background thread writes them while the next jobs render, at most
      :data:`WRITE_QUEUE` jobs pending;
    * ``"process"``: that thread hands them to a writer process
      (:mod:`~mi_normalmap.batch.writer`; started here, in the sweep's thread, so that its
      parent-death signal follows this thread).

    A job's row is yielded once its EXR is in place (renamed; synced later by the manifest
    unless :data:`SYNC_EACH_FRAME`). Dr.Jit's kernels release the GIL, so do the socket,
    ``fsync`` and file writes; OpenEXR's encoding holds it in part.
    ``files``: ``preview`` and ``compression`` of :func:`write_frame`.
    """
    import mitsuba as mi

    chosen = _writer.auto_writer(mi.variant() or "", len(todo)) if writer == "auto" else writer
    files = {**files, "sync": SYNC_EACH_FRAME}
    if chosen == "inline":
        yield from _render_inline(session, todo, out, reference, keep_going, files)
        return
    proc = _start_writer(writer) if chosen == "process" else None
    if proc is not None:
        files = {**files, "writer": proc}
    try:
        yield from _render_and_write(session, todo, out, reference, keep_going, files)
    finally:
        if proc is not None:
            proc.close()


def _render_inline(session, todo, out, reference, keep_going, files):
    """The ``"inline"`` writer: per job, launch its render, write the previous job's files
    (and yield its row) while the kernels run, then wait for the image."""
    from .._util import one_line

    held = None  # (job, key, ctx, image, seconds, error): rendered, files not yet written

    def write_held():
        job, key, ctx, image, seconds, error = held
        try:
            return write_frame(out, job, key, ctx, image, seconds, error, **files), None
        except Exception as exc:
            return _row(job, "failed", key, ctx, failure=one_line(exc, with_type=True)), exc

    for job, key, ctx in todo:
        start = time.perf_counter()
        try:
            finish, failure = launch_frame(session, job), None
        except Exception as exc:
            finish, failure = None, exc
        writing = 0.0
        if held is not None:
            w0 = time.perf_counter()
            row, err = write_held()
            held = None
            writing = time.perf_counter() - w0
            yield row
            if err is not None and not keep_going:
                raise err
        if failure is None:
            try:
                image = finish()
                seconds = time.perf_counter() - start - writing
                held = (job, key, ctx, image, seconds, _reference_error(reference, job, image))
            except Exception as exc:
                failure = exc
        if failure is not None:
            yield _row(job, "failed", key, ctx, failure=one_line(failure, with_type=True))
            if not keep_going:
                raise failure
    if held is not None:
        row, err = write_held()
        yield row
        if err is not None and not keep_going:
            raise err


def launch_frame(session: SceneSession, job):
    """Start ``job``'s render (:meth:`SceneSession.launch`); a function returning its image.
    (Module level so that tests can count or fail the renders of the inline writer.)"""
    import drjit as dr

    dr.sync_thread()
    return session.launch(job)


def _render_and_write(session, todo, out, reference, keep_going, files):
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    from .._util import one_line

    pending: deque = deque()  # (job, key, ctx, future of its row), in job order
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="sweep-writer") as pool:
        def settle():
            job, key, ctx, fut = pending.popleft()
            try:
                return fut.result(), None
            except Exception as exc:
                return _row(job, "failed", key, ctx, failure=one_line(exc, with_type=True)), exc

        def drain(limit):
            while len(pending) > limit or (pending and pending[0][3].done()):
                row, err = settle()
                yield row
                if err is not None and not keep_going:
                    for *_, fut in pending:
                        fut.cancel()
                    raise err

        try:
            for job, key, ctx in todo:
                try:
                    frame, failure = render_frame(session, job, reference), None
                except Exception as exc:
                    frame, failure = None, exc
                if failure is not None:
                    yield from drain(0)
                    yield _row(job, "failed", key, ctx,
                               failure=one_line(failure, with_type=True))
                    if not keep_going:
                        raise failure
                    continue
                pending.append((job, key, ctx, pool.submit(write_frame, out, job, key, ctx,
                                                           *frame, **files)))
                yield from drain(WRITE_QUEUE - 1)
            yield from drain(0)
        finally:
            for *_, fut in pending:
                fut.cancel()
