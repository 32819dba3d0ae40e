"""The best-so-far holder and its watchdog (no renderer needed)."""
from __future__ import annotations

import threading
import time

import numpy as np


def test_watchdog_fires_on_time_with_the_latest_snapshot():
    from mi_normalmap.recover.budget import BestSoFar

    best, got = BestSoFar(), []
    fired = threading.Event()
    best.publish(np.zeros((2, 2, 3)), float("inf"), {}, -1, "start")
    t0 = time.monotonic()
    best.watchdog(t0 + 0.3, lambda snap: (got.append((time.monotonic() - t0, snap)),
                                          fired.set()))
    best.publish(np.ones((2, 2, 3)), 0.5, {"exponent": np.array([3.0])}, 7, "descent", "slopes")
    assert fired.wait(5.0)
    when, snap = got[0]
    assert 0.29 <= when < 1.0
    assert snap["stage"] == "descent" and snap["iteration"] == 7 and snap["loss"] == 0.5
    assert np.all(snap["rgb"] == 1.0) and snap["parametrisation"] == "slopes"


def test_cancelled_watchdog_does_nothing():
    from mi_normalmap.recover.budget import BestSoFar

    best, got = BestSoFar(), []
    assert best.snapshot() is None
    best.watchdog(time.monotonic() + 0.2, got.append)
    best.cancel()
    time.sleep(0.4)
    assert got == []


def test_first_iteration_budget_grows_with_the_load(monkeypatch):
    """The loop's guess for a first iteration (trace + compile) is the idle figure times the
    load per core, never less than the idle figure."""
    import os

    from mi_normalmap.recover import optimize

    monkeypatch.setattr(optimize, "_FIRST_ITERATION_S", [4.0])
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    monkeypatch.setattr(os, "getloadavg", lambda: (13.0, 13.0, 13.0))
    assert optimize._first_iteration_estimate() == 4.0 * 6.5
    monkeypatch.setattr(os, "getloadavg", lambda: (0.5, 0.5, 0.5))
    assert optimize._first_iteration_estimate() == 4.0
