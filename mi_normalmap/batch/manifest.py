"""The bookkeeping of a sweep folder: its lock, its manifest (JSON Lines), the returned table.

* ``<out_dir>/.sweep.lock``: held (``fcntl.flock``) by the one sweep writing the folder; a
  second sweep into the same folder is refused with :class:`FolderInUseError` naming the
  holder. The kernel drops the lock when its process dies, so a killed sweep leaves no stale
  lock. (``flock`` is per host: on shared storage, one client per folder.)
* ``<out_dir>/manifest.jsonl``: one JSON object per line, *appended* (never rewritten) after
  a job's EXR is in place and synced (:class:`ManifestWriter`), so a row never exists without
  its file. A line cut short by a kill is ignored on reading. Columns: :data:`ROW_FIELDS`.
"""
from __future__ import annotations

import json
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

__all__ = ["FolderInUseError", "FolderLock", "LOCK_NAME", "MANIFEST_NAME", "Manifest",
           "ManifestWriter", "ROW_FIELDS", "STATUSES", "read_manifest"]

MANIFEST_NAME = "manifest.jsonl"
LOCK_NAME = ".sweep.lock"
#: ``status`` of a row: rendered now, skipped (its complete EXR was found), failed.
STATUSES = ("rendered", "skipped", "failed")
#: Fields of a manifest row.
ROW_FIELDS = ("index", "name", "file", "status", "params", "xml_params", "spp", "seed",
              "variant", "render_time_s", "error_vs_reference", "failure", "key",
              "scene_hash", "worker")


class FolderInUseError(ValueError):
    """Another sweep holds the output folder's lock."""


class FolderLock:
    """Exclusive ownership of a sweep folder for the duration of a ``with`` block."""

    def __init__(self, out_dir):
        self.path = Path(out_dir) / LOCK_NAME
        self._fd = None

    def __enter__(self) -> "FolderLock":
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 400, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise FolderInUseError(f"{self.path.parent}: the folder is in use by another sweep "
                                   f"({holder}); wait for it or choose another folder") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()} since "
                      f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode(), 0)
        self._fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            os.close(self._fd)  # releases the flock
            self._fd = None


def read_manifest(path) -> list[dict]:
    """The rows of a manifest file, in file order; a missing file gives ``[]``; unreadable
    lines (cut short by a kill) are skipped."""
    path = Path(path)
    if not path.is_file():
        return []
    rows = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(row, dict) and "name" in row:
                rows.append(row)
    return rows


class ManifestWriter:
    """Appends rows to a manifest, durably and in order with the files they name.

    Rows are kept in memory and written as a group at each *sync*: at most every
    ``sync_every_s`` seconds (due at an :meth:`append`) and on :meth:`close`. A sync, in this
    order:

    1. ``fsync``-s every file given to :meth:`append` as ``unsynced`` since the last sync (a
       local sweep renames its EXRs into place without an ``fsync`` each: one group here);
    2. ``fsync``-s the folder (the renames that put those files in place);
    3. writes the rows, flushes and ``fsync``-s the manifest.

    So a row reaches the manifest file only after its file's bytes and name are on disk: no
    row is ever durable, nor even in the page cache, before its EXR's bytes are durable. A
    killed *process* loses the rows of its last seconds, a lost machine also their files'
    bytes (a renamed, unsynced EXR can come back empty, cut short or with a zeroed tail); a
    resume finds every complete EXR by reading it, its key and its pixels' CRC
    (:func:`~mi_normalmap.batch.frames.is_complete`), records the lost rows again
    (``skipped``) and renders the torn ones again.

    With ``background=True`` (a sweep's) the syncs run on one helper thread, one after the
    other in order, so the sweep's thread never waits for the disk (an ``fsync`` releases the
    GIL and uses no CPU while it waits) except at :meth:`close`, which waits for them all. A
    sync that fails raises at the next :meth:`append` or at :meth:`close`.
    """

    def __init__(self, path, sync_every_s: float = 0.5, *, background: bool = False):
        self.path = Path(path)
        needs_newline = self.path.is_file() and self.path.stat().st_size > 0 and \
            self.path.read_bytes()[-1:] != b"\n"
        self._f = open(self.path, "a", encoding="utf-8")
        if needs_newline:
            self._f.write("\n")
        try:
            self._dir = os.open(self.path.parent, os.O_RDONLY)
        except OSError:  # a platform without directory descriptors
            self._dir = None
        self._sync_every = sync_every_s
        self._last_sync = time.monotonic()
        self._rows: list[str] = []
        self._unsynced: list[Path] = []
        self._pool = None
        self._syncs: list = []  # futures of the background syncs not yet checked
        if background:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sweep-sync")

    def append(self, row: dict, unsynced: Iterable = ()) -> None:
        """Add ``row``; ``unsynced``: files it names that are not ``fsync``-ed yet (synced
        before the row is written)."""
        self._check()
        self._rows.append(json.dumps(row, sort_keys=False, separators=(",", ":")) + "\n")
        self._unsynced.extend(unsynced)
        if time.monotonic() - self._last_sync > self._sync_every:
            self._start_sync()

    def _check(self, wait: bool = False) -> None:
        """Raise the error of a finished background sync (``wait``: wait for all first)."""
        while self._syncs and (wait or self._syncs[0].done()):
            self._syncs.pop(0).result()

    def _start_sync(self) -> None:
        rows, files = self._rows, self._unsynced
        self._rows, self._unsynced = [], []
        self._last_sync = time.monotonic()
        if self._pool is None:
            self._sync(rows, files)
        else:
            self._syncs.append(self._pool.submit(self._sync, rows, files))

    def _sync(self, rows: list[str], files: list[Path]) -> None:
        for path in files:
            try:
                fd = os.open(path, os.O_RDONLY)
            except FileNotFoundError:  # removed since (not by a sweep)
                continue
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        if self._dir is not None:
            try:
                os.fsync(self._dir)
            except OSError:  # a file system that cannot sync a directory
                pass
        if rows:
            self._f.write("".join(rows))
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        """Sync what is pending (files, folder, rows), wait for the syncs, close."""
        if self._f.closed:
            return
        try:
            self._start_sync()
            self._check(wait=True)
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=True)
            self._f.close()
            if self._dir is not None:
                os.close(self._dir)
                self._dir = None


@dataclass(frozen=True)
class Manifest:
    """What :func:`mi_normalmap.batch.render_sweep` did: one row per job, in job order.

    Attributes:
        out_dir: the sweep folder.
        path: its manifest file (``manifest.jsonl``).
        rows: dicts with :data:`ROW_FIELDS`, in job order.
    """

    out_dir: Path
    path: Path
    rows: tuple

    @property
    def paths(self) -> list[Path]:
        """The EXR of every job, in job order (a failed job's does not exist)."""
        return [self.out_dir / r["file"] for r in self.rows]

    def count(self, status: str) -> int:
        """Number of jobs with ``status`` (one of :data:`STATUSES`)."""
        if status not in STATUSES:
            raise ValueError(f"Manifest.count: status={status!r}; accepted: {STATUSES}")
        return sum(r["status"] == status for r in self.rows)

    @property
    def ok(self) -> bool:
        """No job failed."""
        return self.count("failed") == 0

    def summary(self) -> str:
        """One line: jobs, counts by status, mean render time of the rendered ones."""
        times = [r["render_time_s"] for r in self.rows
                 if r["status"] == "rendered" and r["render_time_s"] is not None]
        mean = f"; {sum(times) / len(times) * 1e3:.1f} ms per rendered frame" if times else ""
        counts = ", ".join(f"{self.count(s)} {s}" for s in STATUSES)
        return f"{self.out_dir}: {len(self.rows)} jobs ({counts}){mean}; manifest {self.path}"

    def table(self, max_rows: int = 20) -> str:
        """A fixed-width table of the rows (the first and last ``max_rows // 2`` when longer)."""
        cols = ("name", "status", "spp", "seed", "render_time_s", "error_vs_reference", "params")
        rows = list(self.rows)
        if len(rows) > max_rows:
            rows = rows[: max_rows // 2] + [None] + rows[-(max_rows // 2):]

        def cell(r, c):
            v = r.get(c)
            if c == "params":
                v = json.dumps({**r.get("params", {}), **{"$" + k: x for k, x in
                                                       r.get("xml_params", {}).items()}})
                return v if len(v) <= 48 else v[:45] + "..."
            if isinstance(v, float):
                return f"{v:.4g}"
            return "" if v is None else str(v)

        body = [[cell(r, c) for c in cols] if r is not None else ["..."] + [""] * 6
                for r in rows]
        widths = [max(len(c), *(len(b[i]) for b in body)) for i, c in enumerate(cols)]
        lines = ["  ".join(c.ljust(w) for c, w in zip(cols, widths))]
        lines += ["  ".join(v.ljust(w) for v, w in zip(b, widths)) for b in body]
        return "\n".join(lines)

    def write_csv(self, path) -> Path:
        """The rows as a CSV table (:data:`ROW_FIELDS`; dict fields as JSON), atomically."""
        from .jobs import write_csv

        return write_csv(path, ROW_FIELDS, [
            [json.dumps(r.get(c)) if isinstance(r.get(c), dict) else
             ("" if r.get(c) is None else r.get(c)) for c in ROW_FIELDS] for r in self.rows])


def rows_by_name(rows: Iterable[dict]) -> dict[str, dict]:
    """The last row of each name."""
    return {r["name"]: r for r in rows}

