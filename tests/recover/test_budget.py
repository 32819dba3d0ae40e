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


def test_a_slow_first_primal_stops_the_loop_before_its_backward_pass(llvm, monkeypatch):
    """The first iteration's primal pass is timed: when the rest of the iteration
    (``BACKWARD_OVER_PRIMAL`` times it) would not fit before the limit, the call stops there
    and returns in time, with the start map and no iteration; with time to spare it goes on."""
    from mi_normalmap.recover import make_problem, recover_normal_map, synthetic as syn
    from mi_normalmap.recover import optimize

    n = 16
    lights = syn.ring_lights(4, elevation_deg=45.0)
    y, x = np.mgrid[0:n, 0:n] + 0.5
    from mi_normalmap.textures import height_to_normal

    truth = (height_to_normal(np.sin(x / 3) * np.cos(y / 4), wrap="repeat") * 0.5
             + 0.5).astype(np.float32)
    kw = dict(albedo=0.5, material="diffuse", size=n)
    targets = syn.render_direct(syn.quad_scene_dict(truth, **kw), lights, spp=16)
    problem = make_problem(syn.load(syn.quad_scene_dict(syn.flat_rgb((n, n)), **kw)),
                           lights, targets)
    fast, calls = optimize.render_lights, []

    def slow_first(*a, **k):
        calls.append(1)
        if len(calls) == 1:
            time.sleep(3.0)
        return fast(*a, **k)

    monkeypatch.setattr(optimize, "render_lights", slow_first)
    t0 = time.monotonic()
    res = recover_normal_map(problem, init="flat", levels=[(n, n)], iterations=50,
                             time_limit=8.0)
    assert time.monotonic() - t0 < 8.0
    assert res.stopped == "time_limit" and res.timings["iterations"] == 0
    assert res.timings["first_primal_s"] >= 3.0 and len(calls) == 1
    assert np.array_equal(res.rgb, res.initial_rgb)
    res = recover_normal_map(problem, init="flat", levels=[(n, n)], iterations=3,
                             time_limit=60.0)
    assert res.timings["iterations"] == 3
    assert res.timings["first_iteration_s"] >= res.timings["first_primal_s"] > 0
