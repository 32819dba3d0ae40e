"""The repeated MikkTSpace call, this checkout against another, alternated in one process.

Usage::

    .venv/bin/python benchmarks/tangents_ab.py --before CHECKOUT            # 1M torus, 40 rounds
    .venv/bin/python benchmarks/tangents_ab.py --before CHECKOUT --torus 100x50 --rounds 60

``corner_tangents(P, UV, F, normals=N)`` on a torus of ``benchmarks/tangents.py`` (default
1000 x 500 quads, 1M triangles) as a *cached* call (the content-keyed topology cache hits)
and a *caller-held* one (``topology=``), for this checkout and for the package of
``CHECKOUT`` (copied beside this one, as ``tangents.py --before`` does), called in turn
within every round, each call recorded in Dr.Jit's kernel history. Printed per call: the
minimum and median wall and process CPU time, each kernel's IR operation count and minimum
execution time, and the median over the rounds of this checkout's time divided by the other
one's in the same round (the figure that survives a busy machine: the load hits both
alike). Takes ~20 s at 1M on a quiet machine.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import tangents as bench  # noqa: E402  (the torus, the --before import, _kernels)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--before", type=Path, required=True, metavar="CHECKOUT")
    ap.add_argument("--torus", default="1000x500", help="quads around x along (default 1000x500)")
    ap.add_argument("--rounds", type=int, default=40)
    args = ap.parse_args(argv)
    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    from mi_normalmap import tangents

    nu, nv = (int(x) for x in args.torus.split("x"))
    inputs = bench.as_inputs(bench.torus(nu, nv))
    before = bench._import_before(args.before)
    topo, topo_b = tangents.TangentTopology.build(*inputs), before.TangentTopology.build(*inputs)
    calls = {"cached": lambda: tangents.corner_tangents(*inputs),
             "caller-held": lambda: tangents.corner_tangents(*inputs, topology=topo),
             "cached, before": lambda: before.corner_tangents(*inputs),
             "caller-held, before": lambda: before.corner_tangents(*inputs, topology=topo_b)}
    for call in calls.values():                       # warm-up: kernels, caches
        call()
    wall, cpu, hist = ({k: [] for k in calls} for _ in range(3))
    load0 = Path("/proc/loadavg").read_text().split()[0] if Path("/proc/loadavg").exists() else "?"
    for _ in range(args.rounds):
        for name, call in calls.items():
            dr.sync_thread()
            c0, t0 = time.process_time(), time.perf_counter()
            hist[name].append(bench._kernels(call)[1])
            wall[name].append(1e3 * (time.perf_counter() - t0))
            cpu[name].append(1e3 * (time.process_time() - c0))
    load1 = Path("/proc/loadavg").read_text().split()[0] if Path("/proc/loadavg").exists() else "?"
    print(f"== corner_tangents mikktspace, torus {2 * nu * nv:,} triangles, {args.rounds} rounds, "
          f"this checkout vs {args.before} ==")
    for name in calls:
        ks = hist[name]
        kern = "  ".join(f"k{i + 1} [{ks[0][i]['operation_count']} ops] "
                         f"{min(r[i]['execution_time'] for r in ks):.2f}"
                         for i in range(len(ks[0])))
        print(f"{name:<20} wall min {min(wall[name]):7.2f} med {statistics.median(wall[name]):7.2f}"
              f"  CPU min {min(cpu[name]):7.2f} med {statistics.median(cpu[name]):7.2f} ms | "
              f"kernel minima (ms): {kern}")
    for name in ("cached", "caller-held"):
        other = name + ", before"
        w = statistics.median(a / b for a, b in zip(wall[name], wall[other]))
        c = statistics.median(a / b for a, b in zip(cpu[name], cpu[other]))
        print(f"{name}: this / before, median of the per-round ratios: wall {w:.3f}x, "
              f"CPU {c:.3f}x")
    print(f"load average {load0} before / {load1} after")
    return 0


if __name__ == "__main__":
    sys.exit(main())
