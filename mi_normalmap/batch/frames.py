"""One job to files: render it, write its EXR (with the header) and, on request, its PNG
preview first; check completeness.

Files of a job ``NAME`` (each atomic: a hidden temporary file renamed into place):

1. with ``preview=True`` only: ``NAME.png``, the 8-bit sRGB preview, written *first*;
   without it, a ``NAME.png`` left from an earlier render is removed first;
2. ``NAME.exr``, float32 (compression :data:`DEFAULT_COMPRESSION` unless asked), whose
   header records the job (see :data:`HEADER_FIELDS`), the SHA-256 of its PNG preview
   (``""`` when written without one) and the job's resume key.

A job is *complete* when its EXR reads, its ``job_key`` equals the job's key (the job's
updates with keys sorted, spp, seed, variant, the scene's content hash, the XML parameters;
:func:`mi_normalmap.batch.jobs.job_key`) and its pixels match the header's ``pixels_crc32``
(:func:`pixels_crc32`; files written before that field existed are not checked): an EXR
renamed into place but not yet synced when the machine lost power can come back empty, cut
short or with a zeroed tail, and renders again. A kill between the PNG step and the EXR rename
leaves a new (or no) PNG beside an old (or no) EXR: the EXR does not match the job, so the
job renders again. For a skipped job, a PNG that does not hash to the EXR's ``png_sha256``
is not that EXR's preview: with ``preview=True`` it is remade from the EXR (also when the EXR
was written without a preview), without it is removed. So a PNG beside an EXR is always the
preview of that EXR.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import socket
import time
import zlib
from pathlib import Path
from typing import Mapping

import numpy as np

from .._util import atomic_write
from ..images import write_png_preview
from ..io.exr import encode_exr, read_exr
from .jobs import SweepJob
from .session import SceneSession

__all__ = ["DEFAULT_COMPRESSION", "HEADER_FIELDS", "frame_header", "is_complete",
           "pixels_crc32", "render_frame", "render_job", "scene_label", "write_frame", "write_frame_files"]

#: EXR header attributes a sweep writes.
HEADER_FIELDS = ("job", "params", "xml_params", "spp", "seed", "variant", "scene",
                 "scene_hash", "job_key", "png_sha256", "pixels_crc32", "render_time_s",
                 "mitsuba_version", "drjit_version", "mi_normalmap_version")

#: zlib level of the previews: fast (the sweep's files are written while the next job renders,
#: on the same CPUs).
_PNG_LEVEL = 1
#: EXR compression of a sweep's frames unless asked otherwise: none. A rendered frame is
#: noise down to the last bits, so ZIP shrinks it by only ~35 % (256 x 256 x RGB: 514 KB vs
#: 791 KB) for ~3x the CPU time of the whole write (docs/batch.md, "Speed").
DEFAULT_COMPRESSION = "none"

@functools.lru_cache(maxsize=None)
def _version() -> str:
    """This package's installed version (cached: reading it costs ~1 ms, once per frame
    before)."""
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


def frame_header(job: SweepJob, key: str, ctx: Mapping, seconds: float) -> dict:
    """The EXR header of ``job``'s frame (:data:`HEADER_FIELDS`; ``png_sha256`` is set by
    :func:`write_frame_files`). ``ctx``: ``variant``, ``scene``, ``scene_hash``."""
    import drjit as dr
    import mitsuba as mi

    return {"job": job.name, "params": _json(job.updates),
            "xml_params": _json(job.xml_params), "spp": job.spp, "seed": str(job.seed),
            "variant": ctx["variant"], "scene": ctx["scene"], "scene_hash": ctx["scene_hash"],
            "job_key": key, "png_sha256": "", "render_time_s": float(seconds),
            "mitsuba_version": mi.__version__, "drjit_version": dr.__version__,
            "mi_normalmap_version": _version()}


def write_frame_files(out_dir, name: str, image, meta: Mapping, *, preview: bool = False,
                      compression: str = DEFAULT_COMPRESSION, sync: bool = True) -> dict:
    """Write job ``name``'s PNG (with ``preview``; else remove a left-over one), then its EXR
    with header ``meta`` (module docstring); return the header written. Numpy and OpenEXR
    only (no Mitsuba): the writer process (:mod:`~mi_normalmap.batch.writer`) runs it.

    The EXR is encoded in memory by OpenEXR (:func:`~mi_normalmap.io.exr.encode_exr`),
    written to its temporary file with one system call, ``fsync``-ed (unless ``sync=False``) and renamed into place. The folder is
    not scanned for stale temporaries per file (``clean_stale=False``): the sweep that owns
    the folder removes them once, before its first job and after its last
    (:func:`mi_normalmap._util.clean_stale_temporaries_in`).

    ``sync=False``: the EXR is not ``fsync``-ed before its rename; the caller syncs it later
    with others (a local sweep: its :class:`~mi_normalmap.batch.manifest.ManifestWriter`,
    before the rows that name them). The optional PNG is always synced (it is written rarely,
    and a torn one is remade from its EXR anyway)."""
    out = Path(out_dir)
    png = out / f"{name}.png"
    if preview:
        png_hash = _sha256(write_png_preview(png, image, compress_level=_PNG_LEVEL))
    else:
        png.unlink(missing_ok=True)  # an old render's preview must not outlive its EXR
        png_hash = ""
    meta = {**meta, "png_sha256": png_hash, "pixels_crc32": pixels_crc32(image)}
    data = encode_exr(image, metadata=meta, compression=compression)
    atomic_write(out / f"{name}.exr", lambda f: _write_exr_file(f, data, sync),
                 clean_stale=False, sync=sync)
    return meta


def _write_exr_file(f, data, sync: bool) -> None:
    """The EXR's bytes into its temporary file ``f``; unsynced (``sync=False``), the kernel
    is asked to start writing them to the disk now (``posix_fadvise(DONTNEED)`` starts the
    write-back of the file's dirty pages without waiting; Linux), so that the group
    ``fsync`` later finds them written and waits less."""
    f.write(data)
    if not sync and hasattr(os, "posix_fadvise"):
        f.flush()
        try:
            os.posix_fadvise(f.fileno(), 0, 0, os.POSIX_FADV_DONTNEED)
        except OSError:  # a file system that does not take the advice
            pass


def pixels_crc32(image) -> str:
    """CRC-32 of an image's float32 pixels in C order, as 8 hex digits (the EXR header's
    ``pixels_crc32``: a resume checks the pixels it reads against it, so a file whose bytes
    did not all reach the disk before a power loss is rendered again, even one whose size is
    right and whose lost tail reads as zeros; ~0.2 ms per 256 x 256 RGB frame)."""
    arr = np.ascontiguousarray(image, dtype=np.float32)
    return f"{zlib.crc32(memoryview(arr).cast('B')):08x}"


def write_frame(out_dir, job: SweepJob, key: str, ctx: Mapping, image, seconds: float,
                error, *, preview: bool = False,
                compression: str = DEFAULT_COMPRESSION, writer=None, sync: bool = True) -> dict:
    """Write ``job``'s files (:func:`write_frame_files`, ``sync`` there); return its
    manifest row.

    ``ctx``: ``variant``, ``scene``, ``scene_hash``; ``compression``: as
    :func:`mi_normalmap.io.exr.write_exr`; ``writer``: a started
    :class:`~mi_normalmap.batch.writer.WriterProcess` to write them
    (:meth:`~mi_normalmap.batch.writer.WriterProcess.try_write`; before it is ready and after
    it died, the files are written here)."""
    meta = frame_header(job, key, ctx, seconds)
    if writer is None or not writer.try_write(out_dir, job.name, image, meta,
                                              preview=preview, compression=compression):
        write_frame_files(out_dir, job.name, image, meta, preview=preview,
                          compression=compression, sync=sync)
    return _row(job, "rendered", key, ctx, seconds=float(seconds), error=error,
                worker=f"{socket.gethostname()}:{os.getpid()}")


def render_job(session: SceneSession, job: SweepJob, key: str, out_dir, ctx: Mapping,
               reference=None, *, preview: bool = False,
               compression: str = DEFAULT_COMPRESSION) -> dict:
    """:func:`render_frame` then :func:`write_frame`: one job to files; its manifest row."""
    image, seconds, error = render_frame(session, job, reference)
    return write_frame(out_dir, job, key, ctx, image, seconds, error, preview=preview,
                       compression=compression)


def _json(value) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


def is_complete(out_dir, name: str, key: str, *, preview: bool = False) -> dict | None:
    """The EXR header of ``<out_dir>/<name>.exr`` if it is a complete render with resume key
    ``key``, else ``None``. A PNG beside it that is not its own preview (module docstring)
    is remade from it with ``preview``, removed without; with ``preview`` a missing one is
    made."""
    exr = Path(out_dir) / f"{name}.exr"
    if not exr.is_file():
        return None
    try:
        image, meta = read_exr(exr)
    except ValueError:
        return None
    if meta.get("job_key") != key:
        return None
    if "pixels_crc32" in meta and meta["pixels_crc32"] != pixels_crc32(image):
        return None  # torn: its bytes did not all reach the disk (a power loss)
    png = exr.with_suffix(".png")
    own = png.is_file() and bool(meta.get("png_sha256")) and \
        _sha256(png) == meta.get("png_sha256")
    if preview and not own:
        write_png_preview(png, image, compress_level=_PNG_LEVEL)
    elif not preview and not own:
        png.unlink(missing_ok=True)
    meta["_image"] = image
    return meta
