"""The timing harness shared by ``render_speed.py`` and ``normalmap_speed.py``.

Method: each benchmarked configuration runs in its own worker process (Mitsuba dispatches BSDF
calls over every BSDF instance alive in a process, so scenes loaded side by side would share
one kernel and hide both the compile time and the single-instance fast path). A worker is the
benchmark script itself, started with ``--worker NAME``; it serves commands read from stdin,
one JSON reply line on stdout per command (:func:`serve`). The parent (:func:`interleaved`)
asks every worker for its first render (tracing and compiling, not timed), then for the timed
renders, one configuration at a time, round after round, so that the drift of a shared
machine affects all configurations alike; the order of the configurations is shuffled every
round (a fixed seed), so that none always runs after the same neighbour. A render is timed as
``mi.render`` + ``dr.eval`` + ``dr.sync_thread()`` (:func:`render_once`), both in wall time and
in the worker's process CPU time (``time.process_time``: every thread of the process, so Dr.Jit's
worker threads too; on a shared machine it does not count the time the process waits for a
core, which wall time does). Every render of every configuration uses the same seeds.

:func:`ratio_ci` compares two configurations by the per-round ratios: their median with a
distribution-free 95 % confidence interval from order statistics (:func:`median_ci`): with
``n`` rounds, the interval between the ``j``-th smallest and the ``j``-th largest ratio covers
the true median with probability ``1 - 2 P(Binomial(n, 1/2) < j)`` >= 95 %, whatever the
distribution of the noise (it assumes only that rounds are independent). :func:`ratio` keeps the
older three figures (ratio of medians, median of per-round ratios, ratio of minima).

The scripts import this module as ``_harness`` (``python benchmarks/X.py`` puts the scripts'
folder first on ``sys.path``). Importing it does no work: Mitsuba is imported by the workers.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import random
import statistics
import subprocess
import sys
import time
from typing import Callable, Iterable, Iterator

__all__ = [
    "MIN_ROUNDS",
    "parser",
    "parse",
    "start_mitsuba",
    "render_once",
    "render_times",
    "fixed_cost",
    "compiled_kernels",
    "counted_render",
    "serve",
    "Worker",
    "workers",
    "interleaved",
    "ratio",
    "median_ci",
    "ratio_ci",
    "format_ci",
    "machine_line",
    "time_header",
    "time_row",
]

#: The fewest timed renders per configuration that make a median.
MIN_ROUNDS = 5


# ---------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------
def parser(doc: str, configurations: Iterable[str], *, spp: int,
           res: int, rounds: int = 9) -> argparse.ArgumentParser:
    """The options of every benchmark: ``--rounds``, ``--spp``, ``--res`` and the hidden
    ``--worker NAME`` (``NAME`` one of ``configurations``); ``spp``, ``res`` and ``rounds``
    are the defaults. The description is the first paragraph of ``doc``."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=rounds,
                    help=f"timed renders per configuration (default {rounds}, at least "
                         f"{MIN_ROUNDS})")
    ap.add_argument("--spp", type=int, default=spp, help=f"samples per pixel (default {spp})")
    ap.add_argument("--res", type=int, default=res,
                    help=f"film width = height (default {res})")
    ap.add_argument("--worker", choices=list(configurations), help=argparse.SUPPRESS)
    return ap


def parse(ap: argparse.ArgumentParser, argv) -> argparse.Namespace:
    """``ap.parse_args(argv)``; exits with a usage error if ``--rounds`` < :data:`MIN_ROUNDS`."""
    args = ap.parse_args(argv)
    if args.rounds < MIN_ROUNDS:
        ap.error(f"--rounds={args.rounds}: need at least {MIN_ROUNDS} for a median")
    return args


# ---------------------------------------------------------------------------------------
# Worker side
# ---------------------------------------------------------------------------------------
def start_mitsuba(variant: str = "llvm_ad_rgb"):
    """Set ``variant`` and register our plugins; returns the modules ``(mi, dr)``."""
    import drjit as dr
    import mitsuba as mi

    import mi_normalmap

    mi_normalmap.set_variant(variant)
    mi_normalmap.register()
    return mi, dr


def render_once(mi, dr, scene, spp: int, seed: int) -> float:
    """Seconds for one render, synchronised before and after."""
    return render_times(mi, dr, scene, spp, seed)["seconds"]


def render_times(mi, dr, scene, spp: int, seed: int) -> dict[str, float]:
    """One render, synchronised before and after: ``{"seconds": wall, "cpu": process CPU}``.

    ``cpu`` is ``time.process_time()`` across the render: the CPU seconds of every thread of
    this process (the Python thread tracing the kernel and Dr.Jit's worker threads running it).
    ``trace`` is the wall time until ``mi.render`` returns: tracing the Python and C++ code
    into a kernel and launching it (the LLVM backend runs launched kernels asynchronously).
    """
    dr.sync_thread()
    c0, t0 = time.process_time(), time.perf_counter()
    img = mi.render(scene, spp=spp, seed=seed)
    t1 = time.perf_counter()
    dr.eval(img)
    dr.sync_thread()
    return {"seconds": time.perf_counter() - t0, "cpu": time.process_time() - c0,
            "trace": t1 - t0}


def fixed_cost(mi, dr, scene, sensor, repeats: int = 9) -> dict[str, float]:
    """The per-render cost that does not grow with the film: the median wall and CPU seconds of
    ``repeats`` renders of ``scene`` through ``sensor`` (a 4 x 4 film, 1 spp), after one
    untimed render that compiles its kernel: tracing the integrator and the BSDFs (Python ones
    are run by the tracer), the kernel-cache lookup and the launch."""
    def once(seed):
        dr.sync_thread()
        c0, t0 = time.process_time(), time.perf_counter()
        dr.eval(mi.render(scene, sensor=sensor, spp=1, seed=seed))
        dr.sync_thread()
        return time.perf_counter() - t0, time.process_time() - c0

    once(0)
    walls, cpus = zip(*(once(seed) for seed in range(1, repeats + 1)))
    return {"seconds": statistics.median(walls), "cpu": statistics.median(cpus)}


def compiled_kernels(dr, history) -> dict[str, int]:
    """Count the JIT kernels of a kernel history: compiled, loaded from disk, in-memory hits.

    A launched JIT kernel that was neither in the in-memory nor in the on-disk cache was
    compiled.
    """
    jit = [h for h in history if h.get("type") == dr.KernelType.JIT]
    return {
        "compiled": sum(1 for h in jit if not h.get("cache_hit") and not h.get("cache_disk")),
        "disk": sum(1 for h in jit if not h.get("cache_hit") and h.get("cache_disk")),
        "hits": sum(1 for h in jit if h.get("cache_hit")),
    }


def counted_render(mi, dr, scene, spp: int, seed: int) -> tuple[float, dict[str, int]]:
    """:func:`render_once` under ``dr.JitFlag.KernelHistory``: (seconds, kernel counts)."""
    dr.kernel_history_clear()
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        seconds = render_once(mi, dr, scene, spp, seed)
        return seconds, compiled_kernels(dr, dr.kernel_history())


def serve(handlers: dict[str, Callable[[list[str]], dict]]) -> int:
    """Answer commands from stdin until ``quit`` (or end of input); returns the exit code 0.

    Each line is ``COMMAND ARG...``; ``handlers[COMMAND](args)`` returns the reply, written
    to stdout as one JSON line.

    Raises:
        ValueError: a command that is neither ``quit`` nor a key of ``handlers``.
    """
    for line in sys.stdin:
        cmd, *rest = line.split()
        if cmd == "quit":
            return 0
        if cmd not in handlers:
            raise ValueError(f"worker: unknown command {cmd!r}; accepted: "
                             f"{sorted(handlers) + ['quit']}")
        print(json.dumps(handlers[cmd](rest)), flush=True)
    return 0


# ---------------------------------------------------------------------------------------
# Parent side
# ---------------------------------------------------------------------------------------
class Worker:
    """A child process: ``script --worker name *options``, serving :func:`serve`."""

    def __init__(self, script: str, name: str, options: list[str], env=None):
        cmd = [sys.executable, os.path.abspath(script), "--worker", name, *options]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, env=env)

    def ask(self, command: str) -> dict:
        """Send one command line; returns the worker's JSON reply."""
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"benchmark worker died (exit code {self.proc.wait()})")
        return json.loads(line)

    def close(self):
        """Ask the worker to quit (if it still runs) and wait for it."""
        if self.proc.poll() is None:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.close()
        self.proc.wait()


@contextlib.contextmanager
def workers(script: str, names: Iterable[str], options: list[str],
            env: Callable[[str], dict] | None = None) -> Iterator[dict[str, Worker]]:
    """One :class:`Worker` per configuration name (``env(name)`` its environment, if given),
    all closed on exit, also when starting one of them fails."""
    started = {}
    try:
        for name in names:
            started[name] = Worker(script, name, options, None if env is None else env(name))
        yield started
    finally:
        for w in started.values():
            w.close()


def interleaved(started: dict[str, Worker], rounds: int, *, key: str = "seconds",
                warmup: int = 1, order_seed: int = 2024,
                cpu: dict[str, list[float]] | None = None,
                trace: dict[str, list[float]] | None = None
                ) -> tuple[dict[str, dict], dict[str, list[float]]]:
    """The first render of each worker, ``warmup`` untimed renders, then ``rounds`` rounds of
    one timed render per worker, in an order shuffled every round (``order_seed``).

    ``render R`` uses seed ``R`` (1 .. rounds) in every configuration (the first render seed
    0, the warm-up renders seeds ``rounds + 1, ...``). Returns
    ``(first, times)``: name -> the worker's reply to ``first``, and name -> the ``key``
    figure of its timed renders, in round order. Where ``cpu`` / ``trace`` is a dict it is
    filled with name -> the ``"cpu"`` / ``"trace"`` figure of the same renders (NaN where a
    worker does not report it).
    """
    first = {name: w.ask("first") for name, w in started.items()}
    for i in range(warmup):
        for w in started.values():
            w.ask(f"render {rounds + 1 + i}")
    times = {name: [] for name in started}
    extra = {field: out for field, out in (("cpu", cpu), ("trace", trace)) if out is not None}
    for out in extra.values():
        out.update({name: [] for name in started})
    order = list(started)
    shuffle = random.Random(order_seed)
    for r in range(rounds):
        shuffle.shuffle(order)
        for name in order:
            reply = started[name].ask(f"render {r + 1}")
            times[name].append(reply[key])
            for field, out in extra.items():
                out[name].append(reply.get(field, math.nan))
    return first, times


def ratio(times: dict[str, list[float]], a: str, b: str) -> tuple[float, float, float]:
    """Configuration ``a`` over ``b``: (ratio of the medians, median of the per-round ratios,
    ratio of the minima). The minimum is the least disturbed render of each configuration:
    on a shared machine its ratio is the most repeatable estimate of the intrinsic ratio."""
    paired = statistics.median(x / y for x, y in zip(times[a], times[b]))
    return (statistics.median(times[a]) / statistics.median(times[b]), paired,
            min(times[a]) / min(times[b]))


def median_ci(values: Iterable[float], level: float = 0.95) -> tuple[float, float, float]:
    """``(median, low, high)``: the sample median and a distribution-free confidence interval
    for the population median from order statistics.

    With ``n`` sorted values ``x_1 <= ... <= x_n``, ``[x_j, x_{n+1-j}]`` covers the median
    with probability ``1 - 2 P(B < j)``, ``B ~ Binomial(n, 1/2)``; ``j`` is the largest index
    for which that is ``>= level``. Needs ``n >= 6`` for 95 % (``(nan, nan)`` bounds below).
    """
    xs = sorted(values)
    n = len(xs)
    med = statistics.median(xs) if xs else math.nan
    alpha = 1.0 - level
    tail, j = 0.0, 0  # tail = P(B < j + 1) after each step
    while j < n // 2:
        nxt = tail + math.comb(n, j) / 2.0 ** n
        if 2.0 * nxt > alpha:
            break
        tail, j = nxt, j + 1
    if j == 0:
        return med, math.nan, math.nan
    return med, xs[j - 1], xs[n - j]


def ratio_ci(times: dict[str, list[float]], a: str, b: str,
             level: float = 0.95) -> tuple[float, float, float]:
    """Configuration ``a`` over ``b`` by rounds: :func:`median_ci` of the per-round ratios."""
    return median_ci([x / y for x, y in zip(times[a], times[b])], level)


def format_ci(figure: tuple[float, float, float]) -> str:
    """``1.023x [0.991, 1.050]``: a :func:`median_ci` triple as printed in the tables."""
    med, low, high = figure
    return f"{med:.3f}x [{low:.3f}, {high:.3f}]"


# ---------------------------------------------------------------------------------------
# Printing
# ---------------------------------------------------------------------------------------
def machine_line(load_before: float) -> str:
    """CPU threads and the 1-minute load average before (``load_before``) and now."""
    return (f"{os.cpu_count()} CPU threads; 1-minute load average {load_before:.1f} before the "
            f"run, {os.getloadavg()[0]:.1f} after")


def time_header(name_width: int, cpu: bool = False) -> str:
    """Header of the per-configuration time table (see :func:`time_row`)."""
    more = f"{'CPU med [s]':>12}{'trace [s]':>10}" if cpu else ""
    return (f"{'configuration':<{name_width}}{'median [s]':>11}{'min [s]':>9}{'max [s]':>9}"
            f"{more}{'first render [s]':>18}")


def time_row(name: str, seconds: list[float], first_seconds: float, name_width: int,
             cpu: list[float] | None = None, trace: list[float] | None = None) -> str:
    """One row: median, minimum and maximum wall time of the timed renders, (with ``cpu``) the
    median process CPU time and the median time until ``mi.render`` returned, and the first
    render (tracing + compiling)."""
    more = ""
    if cpu is not None:
        more = (f"{statistics.median(cpu):>12.3f}"
                f"{statistics.median(trace) if trace else math.nan:>10.3f}")
    return (f"{name:<{name_width}}{statistics.median(seconds):>11.3f}{min(seconds):>9.3f}"
            f"{max(seconds):>9.3f}{more}{first_seconds:>18.2f}")


def ratio_header(name_width: int) -> str:
    """Header of the ratio table (see :func:`ratio_row`)."""
    return (f"{'ratio (median of per-round ratios [95% CI])':<{name_width}}"
            f"{'CPU time':>26}{'wall time':>26}{'wall, of minima':>16}{'target':>9}")


def ratio_row(label: str, times: dict[str, list[float]], cpu: dict[str, list[float]],
              a: str, b: str, note: str, name_width: int) -> str:
    """One ratio, ``a`` over ``b``: :func:`ratio_ci` of the CPU and of the wall times, the
    wall-time ratio of minima, and the target ``note``."""
    return (f"{label:<{name_width}}{format_ci(ratio_ci(cpu, a, b)):>26}"
            f"{format_ci(ratio_ci(times, a, b)):>26}{ratio(times, a, b)[2]:>15.3f}x"
            f"{note:>9}")
