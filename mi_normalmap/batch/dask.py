"""Sweeps on a Dask ``distributed`` cluster (docs/batch.md, "On a cluster").

The client (:func:`mi_normalmap.batch.render_sweep` with ``executor=``) normalises the
jobs, holds the folder's lock, skips complete jobs, submits the rest one task per job and
appends each finished job's manifest row. A task runs :func:`render_task` in a worker
process: the first task sets the variant, registers our plugins and loads the scene; the
loaded :class:`~mi_normalmap.batch.session.SceneSession` is cached in the worker process
(module state, one scene at a time), so later tasks only update parameters and render.
With ``outputs="shared"`` (the default) the files go straight from the workers to
``out_dir``, which must be the same path on every host (shared storage), with the same
atomic writes as a local sweep. With ``outputs="client"`` (clusters without shared storage)
a task returns its image (float32, H x W x C) and render time instead; the client writes the
EXR (and PNG) atomically as each task finishes, then its manifest row, so ``out_dir`` need
exist on the client's host only (the scene and its files still on every worker's).

If a worker dies, the scheduler runs its task again on another worker (Dask's
``allowed_failures``); a half-written file of the dead worker is a hidden temporary that the
client removes at the end; the manifest gets one row per job, written by the client.

``distributed`` is imported here only, when a Dask sweep runs.
"""
from __future__ import annotations

import threading
import uuid
from pathlib import Path
from typing import Mapping

import numpy as np

from .jobs import SweepJob, scene_content_hash
from .frames import _row, render_frame, render_job, write_frame
from .session import SceneSession

__all__ = ["OUTPUTS", "local_cluster", "render_task", "run_on_dask"]

#: Where a Dask sweep's files are written: by the workers into the shared ``out_dir``, or
#: by the client from the pixels the workers return.
OUTPUTS = ("shared", "client")

_SESSIONS: dict = {}           # per worker process: cache key -> SceneSession
_LOCK = threading.Lock()       # a worker with several threads renders one job at a time


def _session(scene: str, load_params: Mapping, variant: str, scene_hash: str) -> SceneSession:
    key = (variant, scene, tuple(sorted(load_params.items())), scene_hash)
    session = _SESSIONS.get(key)
    if session is None:
        from ..plugins import register
        from ..variant import set_variant

        set_variant(variant)
        register()
        _SESSIONS.clear()
        session = _SESSIONS[key] = SceneSession(scene, load_params)
    return session


def render_task(scene: str, load_params: Mapping, variant: str, scene_hash: str, job: dict,
                key: str, out_dir: str | None, ctx: Mapping, reference=None, swept=(),
                files: Mapping | None = None, freeze: bool | str = "auto"):
    """One job in a worker process (the cached scene, loaded on first use).

    With ``out_dir`` the worker writes the job's files there and returns its manifest row;
    with ``out_dir=None`` it writes nothing and returns ``(image, render seconds, error vs
    reference, worker)`` for the client to write. ``swept``: every update key of the sweep,
    made opaque before the first render so that no later job compiles a kernel; ``files``:
    ``preview`` / ``compression`` of :func:`~mi_normalmap.batch.frames.write_frame`;
    ``freeze``: the sweep's (:class:`~mi_normalmap.batch.session.SceneSession`)."""
    import os
    import socket

    with _LOCK:
        session = _session(scene, load_params, variant, scene_hash)
        sweep_job = SweepJob.from_dict(job)
        session.freeze = freeze
        session.prepare(list(swept) + list(sweep_job.updates))
        if out_dir is None:
            image, seconds, error = render_frame(session, sweep_job, reference)
            return image, seconds, error, f"{socket.gethostname()}:{os.getpid()}"
        return render_job(session, sweep_job, key, out_dir, ctx, reference, **(files or {}))


def local_cluster(n_workers: int = 2, threads_per_worker: int = 1):
    """A ``distributed.LocalCluster`` on loopback (``127.0.0.1``, no dashboard) and its
    ``Client``: ``n_workers`` processes of ``threads_per_worker`` threads."""
    import distributed

    cluster = distributed.LocalCluster(n_workers=n_workers, threads_per_worker=threads_per_worker,
                                       processes=True, host="127.0.0.1",
                                       dashboard_address=None)
    return distributed.Client(cluster), cluster


def _client(executor):
    try:
        import distributed
    except ImportError as exc:  # pragma: no cover - a dependency of the package
        raise ImportError("render_sweep: executor= needs Dask's distributed "
                          "(pip install distributed)") from exc
    if isinstance(executor, distributed.Client):
        return executor, None
    if executor == "dask":
        client, cluster = local_cluster()
        return client, cluster
    if isinstance(executor, str) and "://" in executor:
        return distributed.Client(executor), None
    raise TypeError(f"render_sweep: executor={executor!r}; accepted: None, a "
                    "distributed.Client, 'dask' (a local cluster) or a scheduler address "
                    "such as 'tcp://HOST:8786'")


def run_on_dask(executor, scene: Path, load_params: Mapping, variant: str, todo, out_dir,
                reference, keep_going: bool, files: Mapping | None = None,
                outputs: str = "shared", freeze: bool | str = "auto"):
    """Yield the rows of ``todo`` (``(SweepJob, key, context)``) as the cluster finishes them
    (``outputs``: one of :data:`OUTPUTS`, module docstring; ``freeze``: the workers'
    sessions' frozen renders, :class:`~mi_normalmap.batch.session.SceneSession`)."""
    import distributed

    from .._util import one_line

    client, cluster = _client(executor)
    owned = executor is not client
    try:
        if not todo:
            return
        ref = reference
        if isinstance(reference, np.ndarray):
            ref = client.scatter(reference, broadcast=True)
        base_hash = scene_content_hash(scene, load_params)
        token = uuid.uuid4().hex[:8]
        futures = {}
        swept = sorted({k for job, _, _ in todo for k in job.updates})
        for job, key, ctx in todo:
            target = str(out_dir) if outputs == "shared" else None
            fut = client.submit(render_task, str(scene), dict(load_params), variant, base_hash,
                                job.as_dict(), key, target, dict(ctx), ref, swept,
                                dict(files or {}), freeze,
                                key=f"mi-normalmap-render-{job.name}-{token}", pure=False)
            futures[fut] = (job, key, ctx)
        pending = distributed.as_completed(list(futures))
        for fut in pending:
            job, key, ctx = futures[fut]
            try:
                row = fut.result()
                if outputs == "client":
                    image, seconds, error, worker = row
                    row = write_frame(out_dir, job, key, ctx, image, seconds, error,
                                      **(files or {}))
                    row["worker"] = worker
            except Exception as exc:
                yield _row(job, "failed", key, ctx, failure=one_line(exc, with_type=True))
                if not keep_going:
                    client.cancel(list(futures))
                    raise
                continue
            yield row
    finally:
        if owned:
            client.close()
            if cluster is not None:
                cluster.close()
