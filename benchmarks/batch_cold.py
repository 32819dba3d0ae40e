"""The sweep from a cold process, as a user runs it: a new Python process per run.

    python benchmarks/batch_cold.py [--rounds 8] [--frames 100] [--res 256] [--spp 16]
                                    [--kind light|rotation]      # ~1 min per round, quiet

Each round starts, in a shuffled order (fixed seed), one new process per arm and times it
from its start to its exit (the parent's clock: interpreter start, imports, variant, plugin
registration, scene load, every kernel traced or compiled or read from Dr.Jit's on-disk
cache, the frames, and for the sweeps their files):

* ``sweep``: ``render_sweep("scenes/rotating.xml", jobs, a new folder, spp=..., params=...)``
  as a user calls it, the default settings (``freeze="auto"``: these sweeps render frozen);
* ``traced``: the same with ``freeze=False`` (the default before session 7);
* ``hand``: the loop a user writes instead, in the same process kind: ``load_scene`` of the
  same XML and parameters, ``mi.traverse``, and per job ``batch.hand_step`` (the update as a
  Mitsuba value, ``params.update()``, ``np.array(mi.render(scene, spp=..., seed=0))``);
  nothing written.

The jobs are those of ``benchmarks/batch.py`` (``light_jobs``: the light on a circle;
``rotation_jobs``: the quad about the scene's axis). Prints, per arm, the median process time
and per sweep arm the median over rounds of ``arm / hand - 1`` with a distribution-free 95 %
interval (``_harness.median_ci``; 8 rounds give a 93-97 % interval from the 2nd smallest to
the 2nd largest), and the same for the time the child measures itself after its imports
(``work``: the scene load and the frames). Dr.Jit's on-disk kernel cache is the user's: warm
after the first run, as it is for anyone who rendered the scene before; the first round's
first process may compile (reported separately, not in the medians).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _harness

REPO = Path(__file__).resolve().parent.parent
ARMS = ("sweep", "traced", "hand")


def child(arm: str, kind: str, frames: int, res: int, spp: int, out: str) -> dict:
    """One arm in this (new) process; returns the seconds after the imports."""
    import batch as B  # benchmarks/batch.py: the jobs and the hand loop's body

    import mi_normalmap

    mi_normalmap.set_variant("llvm_ad_rgb")
    mi_normalmap.register()
    import mitsuba as mi

    from mi_normalmap import batch
    from mi_normalmap.render import load_scene
    from mi_normalmap.scenes.chapter import ROTATION_AXIS

    jobs = (B.light_jobs(frames) if kind == "light"
            else B.rotation_jobs(frames, ROTATION_AXIS))
    params = {"width": res, "height": res}
    start = time.perf_counter()
    if arm in ("sweep", "traced"):
        extra = {} if arm == "sweep" else {"freeze": False}
        m = batch.render_sweep(B.SCENE, jobs, out, spp=spp, params=params, progress=False,
                               **extra)
        assert m.ok
    else:
        scene = load_scene(B.SCENE, params)
        p = mi.traverse(scene)
        step = B.hand_step(p, scene, spp, B.loaded_transforms({"quad.to_world":
                                                               p["quad.to_world"]}))
        for job in jobs:
            step(job)
    return {"work_s": time.perf_counter() - start}


def run_arm(arm: str, args) -> dict:
    out = tempfile.mkdtemp(prefix=f"cold_{arm}_")
    cmd = [sys.executable, __file__, "--child", arm, "--kind", args.kind,
           "--frames", str(args.frames), "--res", str(args.res), "--spp", str(args.spp),
           "--out", out]
    start = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    total = time.perf_counter() - start
    shutil.rmtree(out, ignore_errors=True)
    if done.returncode != 0:
        raise SystemExit(f"batch_cold: the {arm} process failed:\n{done.stderr[-3000:]}")
    reply = json.loads(done.stdout.strip().splitlines()[-1])
    return {"total_s": total, "work_s": reply["work_s"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="benchmarks/batch_cold.py",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--kind", choices=("light", "rotation"), default="light")
    ap.add_argument("--child", choices=ARMS, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.kind, args.frames, args.res, args.spp,
                               args.out)))
        return 0

    print(_harness.machine_line(os.getloadavg()[0]))
    print(f"{args.rounds} rounds of {args.frames} {args.kind} jobs of rotating.xml at "
          f"{args.res}x{args.res}, {args.spp} spp, llvm_ad_rgb, one new process per arm")
    rng = random.Random(7)
    first = {a: run_arm(a, args) for a in ARMS}  # warms Dr.Jit's disk cache; not counted
    print("first processes (kernel cache possibly cold), not counted: "
          + ", ".join(f"{a} {first[a]['total_s']:.2f} s" for a in ARMS))
    results = {a: [] for a in ARMS}
    for _ in range(args.rounds):
        order = list(ARMS)
        rng.shuffle(order)
        for a in order:
            results[a].append(run_arm(a, args))
    for a in ARMS:
        t = [r["total_s"] for r in results[a]]
        w = [r["work_s"] for r in results[a]]
        print(f"{a:7} process {statistics.median(t):6.2f} s (work after imports "
              f"{statistics.median(w):6.2f} s, {args.frames / statistics.median(w):6.2f} "
              "frames/s)")
    for a in ("sweep", "traced"):
        for key, label in (("total_s", "process"), ("work_s", "work")):
            ratios = [x[key] / h[key] - 1 for x, h in zip(results[a], results["hand"])]
            med, lo, hi = _harness.median_ci(ratios)
            print(f"COLD {args.kind} {a} vs hand, {label}: {100 * med:+.1f} % "
                  f"[{100 * lo:+.1f}, {100 * hi:+.1f}] ({args.rounds} rounds)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
