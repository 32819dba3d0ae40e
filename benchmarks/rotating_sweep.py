"""The rotating quad against the analytic reference, frame by frame (docs/scenes.md).

    python benchmarks/rotating_sweep.py [OUT_DIR] [--frames 12] [--variant V]

Renders ``scenes/rotating.xml`` at :func:`mi_normalmap.scenes.chapter.frame_angles` (resumable:
complete frames are kept), compares each frame with the reference over the pixels the quad
fully covers, prints the noise ratio per frame and writes ``rotating_report.csv``. Exit status
1 when a frame disagrees (noise ratio outside ``mi_normalmap.reference.measure.NOISE_RATIO``).
"""
from __future__ import annotations

import argparse
import sys

import mi_normalmap
from mi_normalmap.scenes.chapter import rotating_sweep


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="benchmarks/rotating_sweep.py", description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default="out/rotating", help="output folder (out/rotating)")
    ap.add_argument("--frames", type=int, default=12, help="frames (12)")
    ap.add_argument("--variant", default=None, help="Mitsuba variant (default: automatic)")
    args = ap.parse_args(argv)
    print(f"variant {mi_normalmap.set_variant(args.variant)}")
    mi_normalmap.register()
    rows = rotating_sweep(args.out, args.frames)
    print(f"{'frame':>5} {'angle':>7} {'pixels':>6} {'rel_rmse':>9} {'ratio':>6}")
    for r in rows:
        a = r.agreement
        print(f"{r.frame:5d} {r.angle:7.1f} {a.n_pixels:6d} {a.rel_rmse:9.4g} "
              f"{a.ratio:6.3f} {'ok' if r.agrees else 'DISAGREES'}")
    return 0 if all(r.agrees for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
