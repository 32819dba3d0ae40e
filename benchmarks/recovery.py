"""Normal-map recovery on the brick wall: accuracy against wall time, per method.

Set-up: the 128 x 128 brick map (``maps.brick_wall(128)``, OpenGL), its albedo known, an
orthographic view of the normal-mapped quad (``tangentnormalmap`` around ``blinnphong``
``ks = 0.3, p = 32``, or around ``diffuse``), 6 point lights at 45 degrees elevation, 128 x 128
images rendered by Mitsuba's ``direct`` integrator (``--data-spp`` samples per pixel: the data
carry Monte Carlo noise) from the true map; the recovery starts from a flat placeholder.

Methods, each on the same images, each timed from its call (set-up of the problem excluded,
the first kernel compilation included):

* ``ps``, ``ps_robust``: Lambertian photometric stereo, plain and robust (highlight and shadow
  rejection);
* ``search``: the per-texel grid search with the scene's own BSDF (the default start);
* ``gd_flat``: gradient descent from the flat map, one resolution;
* ``gd_flat_multires``: the same with the coarse-to-fine schedule (32, 64, 128);
* ``gd_ps``: gradient descent from robust photometric stereo;
* ``gd_search``: gradient descent from the search (+ neighbour-aware refinement):
  ``recover_normal_map``'s default on glossy data (``init="auto"`` picks ``gd_ps`` on
  diffuse data).

Then the cost of one iteration with 6 lights at 4 spp: the naive loop (one ``prb`` render and
one backward pass per light, ``mi.render(seed=, seed_grad=)``) against ``render_lights`` (the
primal pass for the loss plus the differentiated pass), medians over ``--rounds`` iterations
in the same process.

Prints a table (and the targets met or not), writes ``docs/img/recovery.csv`` (every method's
error against time) and ``docs/img/recovery.png`` (the chart), and with ``--pictures`` the
truth / start / result / error pictures of the docs page. Run:
``python benchmarks/recovery.py`` (about 10 minutes on 2 free cores); ``--quick`` for a smoke
run. Report the load (printed) beside the figures. ``--stranger``: the same methods' figures on
data the recovery was not tuned on (a noise height map in the DirectX convention, random
albedo, 6 scattered lights, plain ``direct``); ``--failure-modes``: few, grazing lights and
noisy data.
"""
from __future__ import annotations

import argparse
import csv
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
METHODS = ["ps", "ps_robust", "search", "gd_flat", "gd_flat_multires", "gd_ps", "gd_search"]


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores"


def setup(material: str, data_spp: int, lights=None, seed: int = 0):
    from mi_normalmap import textures as maps
    from mi_normalmap.recover import make_problem, synthetic as syn

    wall = maps.brick_wall(128)
    truth = wall.normal_rgb("opengl")
    lights = lights or syn.ring_lights(6, elevation_deg=45.0)
    kw = dict(albedo=wall.diffuse, material=material, size=128)
    targets = syn.render_direct(syn.quad_scene_dict(truth, **kw), lights, spp=data_spp,
                                seed=seed)
    scene = syn.load(syn.quad_scene_dict(syn.flat_rgb((128, 128)), **kw))
    return make_problem(scene, lights, targets), truth


def run_method(name: str, problem, truth, budget: float):
    """``(rgb, start rgb, seconds, history [(t, mean, p95)], note)`` of one method (``note``:
    the parametrisation ``auto`` chose, and the first iteration's seconds)."""
    from mi_normalmap.recover import (angular_error_deg, photometric_stereo,
                                      recover_normal_map, search_normals)

    t0 = time.monotonic()
    if name in ("ps", "ps_robust", "search"):
        if name == "search":
            rgb = search_normals(problem)
        else:
            rgb, _ = photometric_stereo(problem, robust=name == "ps_robust")
        dt = time.monotonic() - t0
        e = angular_error_deg(rgb, truth)
        return rgb, problem.initial_rgb, dt, [(dt, float(e.mean()), float(np.percentile(e, 95)))], ""
    init = {"gd_flat": "flat", "gd_flat_multires": "flat", "gd_ps": "photometric",
            "gd_search": "search"}[name]
    levels = [(128, 128)] if name == "gd_flat" else None
    result = recover_normal_map(problem, init=init, truth=truth, levels=levels,
                                iterations=(60, 60, 2000), patience=10 ** 9,
                                time_limit=budget)
    dt = time.monotonic() - t0
    init_s = result.timings["init_s"]
    e0 = angular_error_deg(result.initial_rgb, truth)
    hist = [(init_s, float(e0.mean()), float(np.percentile(e0, 95)))]
    hist += [(h["time_s"], h["mean_deg"], h["p95_deg"]) for h in result.history]
    e = angular_error_deg(result.rgb, truth)
    hist.append((dt, float(e.mean()), float(np.percentile(e, 95))))
    note = f"  {result.parametrisation}"
    if result.non_integrability is not None:
        note += f" (non-integrability {result.non_integrability:.3f})"
    note += (f", first iteration {result.timings['first_iteration_s']:.2f} s (its primal "
             f"{result.timings['first_primal_s']:.2f} s)")
    return result.rgb, result.initial_rgb, dt, hist, note


def iteration_cost(problem, rounds: int, spp: int = 4):
    """Median seconds per iteration: naive (prb, one render + backward per light) and ours."""
    import drjit as dr
    import mitsuba as mi

    from mi_normalmap import textures as maps
    from mi_normalmap.recover import render_lights, synthetic as syn

    wall = maps.brick_wall(128)
    target = problem.stacked_targets()
    # naive: one scene per light, the light its only emitter, prb, mi.render + backward
    scenes = []
    for light in problem.lights:
        d = syn.quad_scene_dict(syn.flat_rgb((128, 128)), albedo=wall.diffuse,
                                material="blinnphong", size=128, emitters=[light.emitter_dict()])
        scenes.append(syn.load(d))
    prb = mi.load_dict({"type": "prb"})
    naive, ours = [], []
    key = "surface.bsdf.normalmap.data"
    for r in range(rounds + 2):
        t = time.monotonic()
        for k, scene in enumerate(scenes):
            params = mi.traverse(scene)
            dr.enable_grad(params[key])
            params.update()
            img = mi.render(scene, params, integrator=prb, spp=spp, seed=2 * r, seed_grad=2 * r + 1)
            tk = mi.TensorXf(np.ascontiguousarray(target[:, :, 3 * k:3 * k + 3]))
            dr.backward(dr.mean(dr.square(img - tk), axis=None))
            g = dr.grad(params[key])
            dr.eval(g)
            dr.sync_thread()
        if r >= 2:
            naive.append(time.monotonic() - t)
        params = problem.params
        t = time.monotonic()
        x = mi.TensorXf(np.array(params["normalmap.data"]))
        dr.enable_grad(x)
        params["normalmap.data"] = x
        params.update()
        with dr.suspend_grad():
            primal = render_lights(problem.scene, problem.lights, spp=spp, seed=2 * r,
                                   bsdf=problem.bsdf)
            gimg = (2.0 / target.size) * (primal - mi.TensorXf(target))
        img = render_lights(problem.scene, problem.lights, spp=spp, seed=2 * r + 1,
                            bsdf=problem.bsdf)
        dr.backward(dr.sum(img.array * gimg.array))
        g = dr.grad(x)
        dr.eval(g)
        dr.sync_thread()
        if r >= 2:
            ours.append(time.monotonic() - t)
    return statistics.median(naive), statistics.median(ours)


def write_chart(rows, path_png: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, data in zip(axes, ["diffuse", "blinnphong"]):
        for method in METHODS:
            pts = [(r[2], r[3]) for r in rows if r[0] == data and r[1] == method]
            if not pts:
                continue
            t, e = zip(*pts)
            if len(pts) == 1:
                ax.plot(t, e, "o", label=method)
            else:
                ax.plot(t, e, "-", label=method)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlim(left=0.1)
        ax.set_xlabel("wall time (s)")
        ax.set_title(f"{data} data")
        ax.grid(True, which="both", alpha=0.3)
        ax.axhline(2.0 if data == "blinnphong" else 1.0, color="k", lw=0.8, ls="--")
    axes[0].set_ylabel("mean angular error (deg)")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path_png, dpi=110)


def pictures(problem, truth, rgb_start, rgb_result, outdir: Path, tag: str):
    """truth / start / result / error-map PNGs for the docs."""
    from mi_normalmap import textures as maps
    from mi_normalmap.recover import angular_error_deg

    maps.write_texture_png(outdir / f"recovery_{tag}_truth.png", truth, srgb=False)
    maps.write_texture_png(outdir / f"recovery_{tag}_start.png", np.clip(rgb_start, 0, 1), srgb=False)
    maps.write_texture_png(outdir / f"recovery_{tag}_result.png", np.clip(rgb_result, 0, 1), srgb=False)
    err = angular_error_deg(rgb_result, truth)
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import cm

    rgba = cm.magma(np.clip(err / 10.0, 0, 1))[..., :3]
    maps.write_texture_png(outdir / f"recovery_{tag}_error.png", rgba.astype(np.float32), srgb=False)


def failure_modes(args) -> int:
    """ps_robust and the default recovery on harder variants of the set-up."""
    from mi_normalmap.recover import synthetic as syn

    cases = {
        "3 lights": dict(lights=syn.ring_lights(3, elevation_deg=45.0, phase_deg=20.0)),
        "grazing (15 deg)": dict(lights=syn.ring_lights(6, elevation_deg=15.0)),
        "noisy data (4 spp)": dict(data_spp=4),
    }
    for data in args.data.split(","):
        default = "gd_search" if data == "blinnphong" else "gd_ps"
        for name, case in cases.items():
            for method in ("ps_robust", default):
                problem, truth = setup(data, case.get("data_spp", args.data_spp),
                                       lights=case.get("lights"))
                _, _, dt, hist, note = run_method(method, problem, truth, 30.0)
                e = hist[-1]
                print(f"{data:10s} {name:20s} {method:10s} {dt:6.1f} s  mean {e[1]:6.2f} deg  "
                      f"p95 {e[2]:6.2f} deg{note}   ({load()})", flush=True)
    return 0


def stranger_field(size: int = 128):
    """``(height, albedo, lights)`` of :func:`stranger_problem`: a smoothed random height
    field (periodic, sd 2.5 texels, rms slope 0.35), a random albedo texture, 6 scattered
    point lights of different intensities."""
    from mi_normalmap.recover import PointLight

    rng = np.random.default_rng(2027)
    # smoothed white noise (Gaussian low-pass in Fourier space, periodic, sd 2.5 texels),
    # scaled to an rms slope of 0.35 (tilts mostly below 40 degrees)
    f = np.fft.fftfreq(size)
    g = np.exp(-(f[:, None] ** 2 + f[None, :] ** 2) * (2 * np.pi * 2.5) ** 2 / 2)

    def field():
        return np.real(np.fft.ifft2(np.fft.fft2(rng.normal(size=(size, size))) * g))

    height = field()
    gy, gx = np.gradient(height)
    height *= 0.35 / np.sqrt(np.mean(gx ** 2 + gy ** 2))
    a = field()
    grey = np.clip(0.45 + 0.15 * a / a.std(), 0.15, 0.8)
    albedo = (grey[..., None] * np.array([1.0, 0.9, 0.8])).astype(np.float32)
    positions = [(2.6, 0.4, 1.9), (-1.1, 2.3, 2.8), (-2.4, -0.9, 1.4), (0.7, -2.8, 2.2),
                 (1.5, 1.6, 3.4), (-0.3, -0.6, 3.9)]
    intensities = [14.0, 22.0, 11.0, 18.0, 25.0, 30.0]
    lights = [PointLight(p, (v, v * 0.95, v * 1.05)) for p, v in zip(positions, intensities)]
    return height, albedo, lights


def stranger_problem(material: str, data_spp: int, size: int = 128):
    """Data the recovery was never tuned on: a height-derived noise map (smoothed random
    field, DirectX convention), a random albedo texture, 6 point lights at scattered
    positions, heights and intensities (not a ring), rendered by plain Mitsuba ``direct``."""
    from mi_normalmap import textures as maps
    from mi_normalmap.recover import make_problem, synthetic as syn

    height, albedo, lights = stranger_field(size)
    truth = maps.height_to_normal(height, strength=1.0, wrap="repeat",
                                  convention="directx") * 0.5 + 0.5
    kw = dict(albedo=albedo, material=material, size=size, convention="directx")
    targets = syn.render_direct(syn.quad_scene_dict(truth.astype(np.float32), **kw), lights,
                                spp=data_spp, seed=11)
    scene = syn.load(syn.quad_scene_dict(syn.flat_rgb((size, size)), **kw))
    return make_problem(scene, lights, targets), truth.astype(np.float32)


def stranger(args) -> int:
    """ps_robust, the search and the default recovery on :func:`stranger_problem` data."""
    for data in args.data.split(","):
        budget = args.budget_glossy if data == "blinnphong" else args.budget_diffuse
        default = "gd_search" if data == "blinnphong" else "gd_ps"
        for method in ("ps_robust", "search", default):
            problem, truth = stranger_problem(data, args.data_spp)
            _, _, dt, hist, note = run_method(method, problem, truth, budget)
            e = hist[-1]
            start_txt = "" if len(hist) < 2 else \
                f"  [start {hist[0][0]:5.1f} s {hist[0][1]:5.2f}/{hist[0][2]:5.2f}]"
            print(f"stranger {data:10s} {method:10s} {dt:6.1f} s  mean {e[1]:6.2f} deg  "
                  f"p95 {e[2]:6.2f} deg{start_txt}{note}   ({load()})", flush=True)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--budget-glossy", type=float, default=60.0,
                    help="seconds per gradient-descent method on Blinn-Phong data (default 60)")
    ap.add_argument("--budget-diffuse", type=float, default=30.0,
                    help="seconds per gradient-descent method on diffuse data (default 30)")
    ap.add_argument("--data-spp", type=int, default=64, help="spp of the data (default 64)")
    ap.add_argument("--rounds", type=int, default=5, help="timed iterations (default 5)")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--data", default="diffuse,blinnphong")
    ap.add_argument("--quick", action="store_true", help="5 s budgets, for a smoke run")
    ap.add_argument("--pictures", action="store_true", help="write the docs' pictures")
    ap.add_argument("--out", default=str(ROOT / "docs" / "img"))
    ap.add_argument("--chart-only", dest="chart_only", action="store_true",
                    help="redraw recovery.png from recovery.csv")
    ap.add_argument("--failure-modes", dest="failure_modes", action="store_true",
                    help="only the hard cases: 3 lights, grazing lights (15 deg), noisy data "
                         "(4 spp), each with ps_robust and the default (30 s budget)")
    ap.add_argument("--stranger", action="store_true",
                    help="only data the recovery was not tuned on: a noise height map in the "
                         "DirectX convention, a random albedo, 6 scattered lights (not a ring), "
                         "plain Mitsuba direct; ps_robust, search and the default")
    args = ap.parse_args(argv)
    if args.quick:
        args.budget_glossy = args.budget_diffuse = 5.0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    if args.chart_only:
        with open(out / "recovery.csv") as f:
            rows = [(r["data"], r["method"], float(r["time_s"]), float(r["mean_deg"]),
                     float(r["p95_deg"])) for r in csv.DictReader(f)]
        write_chart(rows, out / "recovery.png")
        return 0
    import mi_normalmap

    mi_normalmap.set_variant("llvm_ad_rgb")
    mi_normalmap.register()
    print(f"# recovery benchmark, llvm_ad_rgb; start: {load()}")
    if args.failure_modes:
        return failure_modes(args)
    if args.stranger:
        return stranger(args)
    rows, table = [], []
    for data in args.data.split(","):
        budget = args.budget_glossy if data == "blinnphong" else args.budget_diffuse
        for method in args.methods.split(","):
            problem, truth = setup(data, args.data_spp)
            rgb, start, dt, hist, note = run_method(method, problem, truth, budget)
            for t, m, p in hist:
                rows.append((data, method, t, m, p))
            e = hist[-1]
            table.append((data, method, dt, e[1], e[2]))
            start_txt = "" if len(hist) < 2 else \
                f"  [start {hist[0][0]:5.1f} s {hist[0][1]:5.2f}/{hist[0][2]:5.2f}, " \
                f"{len(hist) - 2} iterations]"
            print(f"{data:10s} {method:17s} {dt:7.2f} s  mean {e[1]:6.2f} deg  "
                  f"p95 {e[2]:6.2f} deg{start_txt}{note}   ({load()})", flush=True)
            if args.pictures and method == ("gd_search" if data == "blinnphong" else "gd_ps"):
                pictures(problem, truth, start, rgb, out, data)
    problem, _ = setup("blinnphong", args.data_spp)
    naive, ours = iteration_cost(problem, args.rounds)
    print(f"\nper iteration, 6 lights, 4 spp, 128x128: naive prb {naive:.3f} s, "
          f"render_lights {ours:.3f} s, speed-up {naive / ours:.1f}x   ({load()})")
    with open(out / "recovery.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["data", "method", "time_s", "mean_deg", "p95_deg"])
        w.writerows(rows)
    write_chart(rows, out / "recovery.png")
    print("\ntargets:")
    default = {"blinnphong": "gd_search", "diffuse": "gd_ps"}     # what init="auto" picks
    for data, method, dt, mean, p95 in table:
        if method != default.get(data):
            continue
        if data == "blinnphong":
            ok = mean <= 2.0 and p95 <= 6.0 and dt <= args.budget_glossy + 1
            print(f"  Blinn-Phong, no initial map: mean {mean:.2f} <= 2.0, p95 {p95:.2f} <= 6, "
                  f"{dt:.1f} s <= 60: {'MET' if ok else 'NOT MET'}")
        else:
            ok = mean <= 1.0 and dt <= args.budget_diffuse + 1
            print(f"  diffuse ({method}): mean {mean:.2f} <= 1.0 within {dt:.1f} s <= 30: "
                  f"{'MET' if ok else 'NOT MET'}")
    print(f"  per iteration {ours:.3f} s <= 0.25 s: {'MET' if ours <= 0.25 else 'NOT MET'}")
    print(f"# end: {load()}; wrote {out / 'recovery.csv'}, {out / 'recovery.png'}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    raise SystemExit(main())
