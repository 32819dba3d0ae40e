"""The timing harness shared by ``render_speed.py`` and ``normalmap_speed.py``.

Method: each benchmarked configuration runs in its own worker process (Mitsuba dispatches BSDF
calls over every BSDF instance alive in a process, so scenes loaded side by side would share
one kernel and hide both the compile time and the single-instance fast path). A worker is the
benchmark script itself, started with ``--worker NAME``; it serves commands read from stdin,
one JSON reply line on stdout per command (:func:`serve`). The parent (:func:`interleaved`)
asks every worker for its first render (tracing and compiling, not timed), then for the timed
renders, one configuration at a time, round after round, so that the drift of a shared
machine affects all configurations alike. A render is timed as ``mi.render`` + ``dr.eval`` +
``dr.sync_thread()`` (:func:`render_once`); :func:`ratio` compares two configurations as the
ratio of medians, the median of per-round ratios and the ratio of minima.

The scripts import this module as ``_harness`` (``python benchmarks/X.py`` puts the scripts'
folder first on ``sys.path``). Importing it does no work: Mitsuba is imported by the workers.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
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
    "compiled_kernels",
    "counted_render",
    "serve",
    "Worker",
    "workers",
    "interleaved",
    "ratio",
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
           res: int) -> argparse.ArgumentParser:
    """The options of every benchmark: ``--rounds``, ``--spp``, ``--res`` and the hidden
    ``--worker NAME`` (``NAME`` one of ``configurations``); ``spp`` and ``res`` are the
    defaults. The description is the first paragraph of ``doc``."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=9,
                    help=f"timed renders per configuration (default 9, at least {MIN_ROUNDS})")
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
    dr.sync_thread()
    t0 = time.perf_counter()
    img = mi.render(scene, spp=spp, seed=seed)
    dr.eval(img)
    dr.sync_thread()
    return time.perf_counter() - t0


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


def interleaved(started: dict[str, Worker],
                rounds: int) -> tuple[dict[str, dict], dict[str, list[float]]]:
    """The first render of each worker, then ``rounds`` interleaved timed renders.

    ``render R`` uses seed ``R`` (1 .. rounds) in every configuration; the first render uses
    seed 0. Returns ``(first, times)``: name -> the worker's reply to ``first``, and
    name -> the seconds of its timed renders in round order.
    """
    first = {name: w.ask("first") for name, w in started.items()}
    times = {name: [] for name in started}
    for r in range(rounds):
        for name, w in started.items():
            times[name].append(w.ask(f"render {r + 1}")["seconds"])
    return first, times


def ratio(times: dict[str, list[float]], a: str, b: str) -> tuple[float, float, float]:
    """Configuration ``a`` over ``b``: (ratio of the medians, median of the per-round ratios,
    ratio of the minima). The minimum is the least disturbed render of each configuration:
    on a shared machine its ratio is the most repeatable estimate of the intrinsic ratio."""
    paired = statistics.median(x / y for x, y in zip(times[a], times[b]))
    return (statistics.median(times[a]) / statistics.median(times[b]), paired,
            min(times[a]) / min(times[b]))


# ---------------------------------------------------------------------------------------
# Printing
# ---------------------------------------------------------------------------------------
def machine_line(load_before: float) -> str:
    """CPU threads and the 1-minute load average before (``load_before``) and now."""
    return (f"{os.cpu_count()} CPU threads; 1-minute load average {load_before:.1f} before the "
            f"run, {os.getloadavg()[0]:.1f} after")


def time_header(name_width: int) -> str:
    """Header of the per-configuration time table (see :func:`time_row`)."""
    return (f"{'configuration':<{name_width}}{'median [s]':>11}{'min [s]':>9}{'max [s]':>9}"
            f"{'first render [s]':>18}")


def time_row(name: str, seconds: list[float], first_seconds: float, name_width: int) -> str:
    """One row: median, minimum and maximum of the timed renders, and the first render."""
    return (f"{name:<{name_width}}{statistics.median(seconds):>11.3f}{min(seconds):>9.3f}"
            f"{max(seconds):>9.3f}{first_seconds:>18.2f}")
