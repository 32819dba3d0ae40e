"""Wall time per named stage of a command (parse, tangents, split, write): a tiny recorder.

``with stage("parse"): ...`` adds the block's wall time to the current recording, if one is
open (``with recording() as times: ...``), and costs nothing measurable otherwise. The CLI's
``--timings`` prints what a command recorded (docs/measurements.md).

Final home: ``mi_normalmap/_util.py``.
"""
from __future__ import annotations

import time
from contextlib import contextmanager

__all__ = ["format_times", "recording", "stage"]

_ACTIVE: list[dict] = []


@contextmanager
def recording():
    """Record the stages run inside the block into the yielded dict (name -> seconds)."""
    times: dict[str, float] = {}
    _ACTIVE.append(times)
    try:
        yield times
    finally:
        _ACTIVE.remove(times)


@contextmanager
def stage(name: str):
    """Add the block's wall time to stage ``name`` of every open recording."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        dt = time.perf_counter() - t0
        for times in _ACTIVE:
            times[name] = times.get(name, 0.0) + dt


def format_times(times: dict, total: float | None = None) -> str:
    """``"parse 1.23 s, tangents 0.25 s, ... (total 2.0 s)"``."""
    parts = [f"{k} {v:.3f} s" for k, v in times.items()]
    if total is not None:
        parts.append(f"other {max(total - sum(times.values()), 0.0):.3f} s")
        return ", ".join(parts) + f" (total {total:.3f} s)"
    return ", ".join(parts)
