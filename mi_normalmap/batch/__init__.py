"""Sweeps: many renders of one scene, loaded once and changed in place, here or on Dask.

:func:`render_sweep` is the API (the CLI verb ``mi-normalmap sweep`` calls it); the rooms:

* :mod:`~mi_normalmap.batch.jobs`: jobs as data (names, seeds, aliases, canonical values,
  resume keys, the scene's content hash, ``--values`` and job files);
* :mod:`~mi_normalmap.batch.session`: the loaded scene and its in-place updates;
* :mod:`~mi_normalmap.batch.local`: one job to files (PNG, then EXR with its header) and
  the sweep itself;
* :mod:`~mi_normalmap.batch.writer`: the writer process that encodes and writes a long
  sweep's files, so that the encoding never holds the sweep's GIL;
* :mod:`~mi_normalmap.batch.manifest`: the folder's lock, the JSON Lines manifest, the
  returned :class:`Manifest`;
* :mod:`~mi_normalmap.batch.dask`: the ``distributed`` executor (imported when used).

Why and how: docs/batch.md.
"""
from __future__ import annotations

from .jobs import (ALIASES, MAX_JOBS, SweepJob, job_key, load_job_file, normalize_jobs,
                   parse_values, scene_content_hash, values_to_jobs, write_csv)
from .frames import HEADER_FIELDS, is_complete, render_job
from .local import render_sweep
from .manifest import (LOCK_NAME, MANIFEST_NAME, ROW_FIELDS, STATUSES, FolderInUseError,
                       Manifest, read_manifest)
from .session import SceneSession

__all__ = ["ALIASES", "FolderInUseError", "HEADER_FIELDS", "LOCK_NAME", "MANIFEST_NAME",
           "MAX_JOBS", "Manifest", "ROW_FIELDS", "STATUSES", "SceneSession", "SweepJob",
           "is_complete", "job_key", "load_job_file", "normalize_jobs", "parse_values",
           "read_manifest", "render_job", "render_sweep", "scene_content_hash",
           "values_to_jobs", "write_csv"]
