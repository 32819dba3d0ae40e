"""Threads for the compiled topology builder (:mod:`.topology`): how many, and running
compiled functions that release the GIL on several threads at once, each on its own range.
"""
from __future__ import annotations

import os
import threading

__all__ = ["PARALLEL_MIN_FACES", "parallel", "ranges", "threads"]


#: Below this many faces the compiled builder runs on one thread (threads cost ~0.1 ms).
PARALLEL_MIN_FACES = 1 << 16


def threads(n_faces: int, requested: int | None = None) -> int:
    """Threads of the compiled builder for ``n_faces`` faces: ``requested`` if given, else
    ``MI_NORMALMAP_TOPOLOGY_THREADS`` if set, else the usable cores (at most 4), and one
    below :data:`PARALLEL_MIN_FACES`."""
    if requested is None:
        env = os.environ.get("MI_NORMALMAP_TOPOLOGY_THREADS", "").strip()
        if env:
            requested = int(env)
        elif n_faces < PARALLEL_MIN_FACES:
            return 1
        else:
            try:
                requested = len(os.sched_getaffinity(0))
            except AttributeError:                  # (not on Linux)
                requested = os.cpu_count() or 1
            requested = min(requested, 4)
    return max(1, int(requested))


def parallel(fn, arg_lists) -> list:
    """``[fn(*args) for args in arg_lists]``, the first on this thread and the others on
    threads of their own at the same time (the compiled functions release the GIL)."""
    if len(arg_lists) == 1:
        return [fn(*arg_lists[0])]
    out = [None] * len(arg_lists)
    errors = []

    def run(i):
        try:
            out[i] = fn(*arg_lists[i])
        except BaseException as e:          # noqa: BLE001  (re-raised on the caller's thread)
            errors.append(e)

    workers = [threading.Thread(target=run, args=(i,)) for i in range(1, len(arg_lists))]
    for w in workers:
        w.start()
    try:
        run(0)
    finally:
        for w in workers:
            w.join()
    if errors:
        raise errors[0]
    return out


def ranges(n: int, parts: int) -> list:
    """``parts`` contiguous (lo, hi) ranges covering ``0..n``."""
    cuts = [n * i // parts for i in range(parts + 1)]
    return list(zip(cuts[:-1], cuts[1:]))
