"""One job to files: render it, write its PNG then its EXR (with the header), check completeness.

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
import json
import os
import socket
import time
from pathlib import Path
from typing import Mapping

import numpy as np

from ..images import write_png_preview
from ..io.exr import read_exr, write_exr
from .jobs import SweepJob
from .session import SceneSession

__all__ = ["HEADER_FIELDS", "is_complete", "render_frame", "render_job", "scene_label",
           "write_frame"]

#: EXR header attributes a sweep writes.
HEADER_FIELDS = ("job", "params", "xml_params", "spp", "seed", "variant", "scene",
                 "scene_hash", "job_key", "png_sha256", "render_time_s", "mitsuba_version",
                 "drjit_version", "mi_normalmap_version")

#: zlib level of the previews: fast (the sweep's files are written while the next job renders,
#: on the same CPUs).
_PNG_LEVEL = 1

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
