"""Normal-map recovery on a curved mesh: the torus, through per-vertex and per-face frames.

Set-up (:mod:`mi_normalmap.recover.mesh`): the chapter's low-poly torus (24 x 10 quads, the
map tiled 4 x 1) built in memory with per-vertex MikkTSpace tangents as ``vertex_tangent`` /
``vertex_tsign``, which ``tangentnormalmap`` (``tangents="auto"``) reads; a 45-degree
perspective camera from above and in front, ``--size`` (128) pixels square; 6 point lights
scattered above (irregular azimuths, elevations 35 to 65 degrees); the truth is the 32 x 32
brick map (``maps.brick_wall(32)``, OpenGL) around ``diffuse`` (albedo 0.5) or
``blinnphong`` (``ks 0.3, p 32``). Images by Mitsuba's ``direct`` at ``--data-spp`` (64),
always with the per-vertex frames.

Each method is run on the same images twice: with the problem's scene read through the
per-vertex frames (right) and through per-face frames (``tangents="face"``: the wrong
geometry), to show that the frames matter. Methods: ``ps``, ``ps_robust`` (photometric
stereo in texture space), ``gd`` (``recover_normal_map``'s default, ``init="auto"``: photometric stereo on
diffuse data, the search on glossy data, then ``--iterations`` (80) iterations, after an
untimed 2-iteration warm-up call on the same problem that compiles the loop's kernels; an
iteration budget, not a time budget, so that both frames get the same work on a loaded
machine: the first glossy run's time includes the search's kernel compilation). Errors: mean / median / p95 degrees over the texels
some pixel sees.

Prints the table, writes ``docs/img/recovery_mesh.csv`` and ``docs/img/recovery_mesh.png``
(an image, the truth, the results and their error maps). Run:
``python benchmarks/recovery_mesh.py`` (about 5 minutes on 2 free cores; ``--quick`` for a
smoke run). Report the load (printed).
"""
from __future__ import annotations

import argparse
import csv
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores"


def run(method, problem, truth, seen, iterations):
    from mi_normalmap.recover import angular_error_deg, photometric_stereo, recover_normal_map

    t = time.monotonic()
    if method in ("ps", "ps_robust"):
        rgb, _ = photometric_stereo(problem, robust=method == "ps_robust")
        iters = 0
    else:
        recover_normal_map(problem, init="flat", levels=[problem.map_size], iterations=2)
        t = time.monotonic()
        result = recover_normal_map(problem, truth=truth, iterations=iterations,
                                    patience=10 ** 9)
        rgb, iters = result.rgb, result.timings["iterations"]
    dt = time.monotonic() - t
    e = angular_error_deg(rgb, truth)[seen]
    return rgb, dt, iters, float(e.mean()), float(np.median(e)), float(np.percentile(e, 95))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=128, help="film width and height (default 128)")
    ap.add_argument("--map", type=int, default=32, help="map width and height (default 32: "
                    "about 2 pixels per texel where the torus faces the camera)")
    ap.add_argument("--segments", type=int, default=24, help="torus quads around (24)")
    ap.add_argument("--sides", type=int, default=10, help="torus quads around the tube (10)")
    ap.add_argument("--data-spp", type=int, default=64)
    ap.add_argument("--iterations", type=int, default=80,
                    help="gd iterations after its start (default 80)")
    ap.add_argument("--data", default="diffuse,blinnphong")
    ap.add_argument("--quick", action="store_true", help="small and short, for a smoke run")
    ap.add_argument("--out", default=str(ROOT / "docs" / "img"))
    args = ap.parse_args(argv)
    if args.quick:
        args.size, args.map, args.data_spp, args.iterations = 64, 16, 16, 10
    import mi_normalmap

    mi_normalmap.set_variant("llvm_ad_rgb")
    mi_normalmap.register()
    from mi_normalmap import textures as maps
    from mi_normalmap.recover.mesh import seen_texels, torus_problem

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    truth = maps.brick_wall(args.map).normal_rgb("opengl")
    print(f"# torus {args.segments} x {args.sides} quads, {args.size}^2 images, {args.map}^2 "
          f"map, 6 lights; {load()}", flush=True)
    print(f"{'data':10s} {'frames':7s} {'method':10s} {'wall s':>7s} {'iters':>5s} "
          f"{'mean':>6s} {'median':>6s} {'p95':>6s}  (deg, over the texels seen)", flush=True)
    rows, shown = [], {}
    t0 = time.monotonic()
    for data in args.data.split(","):
        t = time.monotonic()
        geo = dict(segments=args.segments, sides=args.sides)
        right, targets = torus_problem(truth, size=args.size, material=data,
                                       data_spp=args.data_spp, **geo)
        print(f"# {data}: data rendered by direct in {time.monotonic() - t:.1f} s", flush=True)
        seen = seen_texels(right)
        print(f"# texels seen: {seen.mean() * 100:.1f} %", flush=True)
        for frames in ("vertex", "face"):
            problem = right if frames == "vertex" else torus_problem(
                truth, size=args.size, material=data, tangents="face", targets=targets,
                **geo)[0]
            for method in ("ps", "ps_robust", "gd"):
                rgb, dt, iters, mean, med, p95 = run(method, problem, truth, seen, args.iterations)
                print(f"{data:10s} {frames:7s} {method:10s} {dt:7.2f} {iters:5d} {mean:6.2f} "
                      f"{med:6.2f} {p95:6.2f}   ({load()})", flush=True)
                rows.append((data, frames, method, dt, iters, mean, med, p95))
                if method == "gd":
                    shown[(data, frames)] = rgb
        shown[(data, "image")] = targets[0]
    with open(out / "recovery_mesh.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["data", "frames", "method", "wall_s", "iterations", "mean_deg",
                    "median_deg", "p95_deg"])
        w.writerows(rows)
    _figure(shown, truth, seen, out / "recovery_mesh.png", args.data.split(","))
    print(f"# total {time.monotonic() - t0:.0f} s ({load()})", flush=True)
    return 0


def _figure(shown, truth, seen, path, datas):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mi_normalmap.images import srgb_encode
    from mi_normalmap.recover import angular_error_deg

    fig, axes = plt.subplots(len(datas), 6, figsize=(16, 2.9 * len(datas)), squeeze=False)
    for row, data in zip(axes, datas):
        img = shown[(data, "image")]
        row[0].imshow(np.clip(srgb_encode(img / max(np.percentile(img, 99.5), 1e-6)), 0, 1))
        row[0].set_title(f"{data}: one of 6 images")
        row[1].imshow(truth)
        row[1].set_title("true map")
        for k, frames in enumerate(("vertex", "face")):
            rgb = shown[(data, frames)]
            row[2 + 2 * k].imshow(np.clip(rgb, 0, 1))
            row[2 + 2 * k].set_title(f"gd, {frames} frames")
            err = np.where(seen, angular_error_deg(rgb, truth), np.nan)
            im = row[3 + 2 * k].imshow(err, vmin=0, vmax=20, cmap="magma")
            row[3 + 2 * k].set_title(f"error ({frames}), 0-20 deg")
        fig.colorbar(im, ax=row[5], fraction=0.046)
        for a in row:
            a.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


if __name__ == "__main__":
    sys.exit(main())
