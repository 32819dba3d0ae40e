"""A wall-clock budget that holds: the best map so far, and a watchdog that acts on it.

:func:`~.optimize.recover_normal_map` stops *between* iterations when its ``deadline`` is
near; it cannot stop *inside* one, and a new light set's first iteration traces and compiles
the renderer's kernels (seconds on a quiet machine, tens of seconds on a loaded one). A caller
that must end by a given time (the ``recover`` command's ``--time-limit``) passes a
:class:`BestSoFar` as ``best=``: the loop publishes its start map and every new best iterate
to it, and :meth:`BestSoFar.watchdog` runs a function on the latest snapshot at a fixed
time, from a timer thread, whatever the loop is doing at that moment (Dr.Jit releases the
interpreter lock while it compiles and runs kernels, so the timer thread runs on time).

:data:`WRITE_LOCK` is held by the loop while it writes its checkpoint and by a watchdog
while it writes its result, so neither is cut off halfway by the other.
"""
from __future__ import annotations

import threading
import time

__all__ = ["BestSoFar", "WRITE_LOCK"]

#: Held while the loop writes a checkpoint and while a watchdog writes its output.
WRITE_LOCK = threading.Lock()


class BestSoFar:
    """The latest best map of a running recovery, safe to read from another thread.

    ``snapshot()`` is ``None`` until the start map exists, then a dict: ``rgb`` (raw map
    ``(H, W, 3)``), ``loss`` (``inf`` for the start), ``unknowns`` (``{name: array}`` of the
    joint unknowns at that iterate), ``iteration`` (``-1`` for the start), ``stage``
    (``"start"`` or ``"descent"``), ``parametrisation``.
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._snap = None
        self._timer = None

    def publish(self, rgb, loss: float, unknowns: dict, iteration: int, stage: str,
                parametrisation: str | None = None) -> None:
        snap = {"rgb": rgb, "loss": float(loss), "unknowns": dict(unknowns),
                "iteration": int(iteration), "stage": stage,
                "parametrisation": parametrisation}
        with self._lock:
            self._snap = snap

    def snapshot(self) -> dict | None:
        with self._lock:
            return self._snap

    def watchdog(self, at: float, action) -> threading.Timer:
        """Call ``action(snapshot)`` (the snapshot may be ``None``) in a daemon timer thread at
        ``time.monotonic() == at`` (at once if that is past) unless :meth:`cancel` came first."""
        timer = threading.Timer(max(0.0, at - time.monotonic()),
                                lambda: action(self.snapshot()))
        timer.daemon = True
        self._timer = timer
        timer.start()
        return timer

    def cancel(self) -> None:
        """Stop the watchdog (the caller finished in time)."""
        if self._timer is not None:
            self._timer.cancel()
