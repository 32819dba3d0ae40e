"""Recovery options measured: the normals' parametrisation, and the joint unknowns.

Set-up as ``benchmarks/recovery.py``: the 128 x 128 brick map (``maps.brick_wall(128)``,
OpenGL) on Mitsuba's ``rectangle``, an orthographic 128 x 128 view, 6 point lights at 45
degrees elevation, images by Mitsuba's ``direct`` at ``--data-spp`` (64) from the true map.

1. **Parametrisations** (``slopes``, ``vector``, ``height``; :mod:`mi_normalmap.recover.normals`),
   each for ``--budget`` seconds of gradient descent at the map's resolution:
   diffuse data from the flat map; Blinn-Phong data (``ks 0.3, p 32``) from one shared start,
   the per-texel grid search (:func:`~mi_normalmap.recover.search_normals`, computed once,
   its time not counted). Error (mean / p95 degrees) against wall time.
2. **Joint unknowns** on Blinn-Phong data whose albedo is the brick texture: the scene starts
   from a grey albedo (0.5), ``ks = 0.15`` and ``p = 16``; the search start (made with those
   wrong values) then ``--joint-iterations`` (100) iterations with
   ``unknowns=("albedo", "specular", "exponent")``, against the same recovery told the true
   values; on diffuse data ``unknowns=("albedo",)`` from robust photometric stereo. An
   iteration budget, not a time budget: on a loaded machine a time budget gives unequal work.

Prints every figure, writes ``docs/img/recovery_params.csv`` / ``.png`` (error against time
per parametrisation) and ``docs/img/recovery_joint.png`` (truth / recovered albedo). Run:
``python benchmarks/recovery_unknowns.py`` (about 6 minutes on 2 free cores; ``--only
params`` or ``--only joint``; ``--quick`` for a smoke run). Report the load (printed).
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
PARAMS = ["slopes", "vector", "height"]


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores"


def setup(material: str, data_spp: int, *, albedo=None, start=None):
    """``(problem, truth, true albedo)``: data from the truth map (and the true nested
    parameters); the problem's scene from a flat map and ``start`` (its nested values)."""
    from mi_normalmap import textures as maps
    from mi_normalmap.recover import make_problem, synthetic as syn

    wall = maps.brick_wall(128)
    truth = wall.normal_rgb("opengl")
    lights = syn.ring_lights(6, elevation_deg=45.0)
    kd = wall.diffuse if albedo is None else albedo
    targets = syn.render_direct(syn.quad_scene_dict(truth, albedo=kd, material=material,
                                                    size=128), lights, spp=data_spp)
    kw = dict(albedo=kd, material=material, size=128)
    kw.update(start or {})
    scene = syn.load(syn.quad_scene_dict(syn.flat_rgb((128, 128)), **kw))
    return make_problem(scene, lights, targets), truth, kd


def _curve(result, truth):
    from mi_normalmap.recover import angular_error_deg

    e0 = angular_error_deg(result.initial_rgb, truth)
    pts = [(result.timings["init_s"], float(e0.mean()), float(np.percentile(e0, 95)))]
    pts += [(h["time_s"], h["mean_deg"], h["p95_deg"]) for h in result.history]
    return pts


def parametrisations(args, out: Path) -> list:
    from mi_normalmap.recover import angular_error_deg, recover_normal_map, search_normals

    rows, histories = [], {}
    print(f"# parametrisations, {args.budget:.0f} s of gradient descent each", flush=True)
    print(f"{'data':10s} {'param':7s} {'start':>9s} {'iters':>6s} {'s/iter':>7s} "
          f"{'mean':>6s} {'p95':>6s}  (deg)", flush=True)
    for data in ("diffuse", "blinnphong"):
        problem, truth, _ = setup(data, args.data_spp)
        if data == "diffuse":
            init, label = "flat", "flat"
        else:
            t = time.monotonic()
            init = search_normals(problem)
            e = angular_error_deg(init, truth)
            label = "search"
            print(f"{data:10s} (shared start: search_normals {time.monotonic() - t:.1f} s, "
                  f"mean {e.mean():.2f} p95 {np.percentile(e, 95):.2f})", flush=True)
        for name in PARAMS:
            result = recover_normal_map(problem, init=init, truth=truth,
                                        levels=[problem.map_size], iterations=10 ** 6,
                                        patience=10 ** 9, time_limit=args.budget,
                                        parametrisation=name)
            curve = _curve(result, truth)
            e = angular_error_deg(result.rgb, truth)
            print(f"{data:10s} {name:7s} {label:>9s} {result.timings['iterations']:6d} "
                  f"{result.timings['per_iteration_s']:7.3f} {e.mean():6.2f} "
                  f"{np.percentile(e, 95):6.2f}   ({load()})", flush=True)
            rows += [(data, name, t, m, p) for t, m, p in curve]
            histories[(data, name)] = result.history
        # time budgets on a loaded machine give unequal iteration counts: compare at the
        # smallest count too (an iteration costs the same in every parametrisation)
        k = min(len(histories[(data, n)]) for n in PARAMS)
        if k:
            line = ", ".join(f"{n} {histories[(data, n)][k - 1]['mean_deg']:.2f} / "
                             f"{histories[(data, n)][k - 1]['p95_deg']:.2f}" for n in PARAMS)
            print(f"{data:10s} at iteration {k}: {line} (mean / p95 deg)", flush=True)
    with open(out / "recovery_params.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["data", "parametrisation", "time_s", "mean_deg", "p95_deg"])
        w.writerows(rows)
    _chart(rows, out / "recovery_params.png")
    return rows


def _chart(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, data in zip(axes, ("diffuse", "blinnphong")):
        for name in PARAMS:
            pts = [(r[2], r[3]) for r in rows if r[0] == data and r[1] == name]
            if pts:
                t, e = zip(*pts)
                ax.plot(t, e, "-", label=name)
        ax.set_yscale("log")
        ax.set_xlabel("wall time of gradient descent (s)")
        ax.set_title(f"{data} data ({'flat' if data == 'diffuse' else 'search'} start)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("mean angular error (deg)")
    axes[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def joint(args, out: Path):
    from mi_normalmap.recover import angular_error_deg, recover_normal_map, search_normals

    n_it = args.joint_iterations
    print(f"# joint unknowns ({n_it} iterations after the start; true ks 0.3, p 32, the brick "
          f"albedo)", flush=True)
    cases = [
        ("blinnphong", "known", (), None),
        ("blinnphong", "joint", ("albedo", "specular", "exponent"),
         dict(specular=0.15, exponent=16.0)),
        ("diffuse", "known", (), None),
        ("diffuse", "joint", ("albedo",), {}),
    ]
    pictures = {}
    if args.skip_known:
        cases = [c for c in cases if c[1] != "known"]
    for data, label, unknowns, start in cases:
        grey = None if start is None else np.full((128, 128, 3), 0.5, np.float32)
        problem, truth, kd = setup(data, args.data_spp,
                                   start=None if start is None else {**start, "albedo": grey})
        t = time.monotonic()
        # the start: the search with the scene's (for "joint": wrong) parameters on glossy
        # data, robust photometric stereo on diffuse data (as init="auto"), then a fixed
        # iteration budget: time budgets on a loaded machine would give unequal work
        init = search_normals(problem) if data == "blinnphong" else "photometric"
        result = recover_normal_map(problem, init=init, truth=truth, iterations=n_it,
                                    patience=10 ** 9, unknowns=unknowns)
        dt = time.monotonic() - t
        e = angular_error_deg(result.rgb, truth)
        line = (f"{data:10s} {label:6s} {dt:6.1f} s  {result.timings['iterations']:4d} it  "
                f"normals mean {e.mean():5.2f} p95 {np.percentile(e, 95):6.2f} deg")
        if result.albedo is not None:
            err = np.abs(result.albedo - kd)
            start_err = np.abs(0.5 - kd)
            line += (f"  albedo |err| mean {err.mean():.4f} median {np.median(err):.4f} "
                     f"p95 {np.percentile(err, 95):.4f} (start mean {start_err.mean():.4f})")
            pictures[data] = (kd, result.albedo)
        if result.specular is not None:
            line += f"  ks {float(result.specular[0]):.4f} (0.3, from 0.15)"
        if result.exponent is not None:
            line += f"  p {result.exponent:.2f} (32, from 16)"
        print(line + f"   ({load()})", flush=True)
    if pictures:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from mi_normalmap.images import srgb_encode

        fig, axes = plt.subplots(len(pictures), 3, figsize=(9, 3 * len(pictures)),
                                 squeeze=False)
        for row, (data, (true_kd, got)) in zip(axes, pictures.items()):
            row[0].imshow(np.clip(srgb_encode(true_kd), 0, 1))
            row[0].set_title(f"{data}: true albedo")
            row[1].imshow(np.clip(srgb_encode(got), 0, 1))
            row[1].set_title("recovered (from grey 0.5)")
            im = row[2].imshow(np.abs(got - true_kd).mean(axis=2), vmin=0, vmax=0.1,
                               cmap="magma")
            row[2].set_title("|error| (0 to 0.1)")
            fig.colorbar(im, ax=row[2], fraction=0.046)
            for a in row:
                a.axis("off")
        fig.tight_layout()
        fig.savefig(out / "recovery_joint.png", dpi=100)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--budget", type=float, default=30.0,
                    help="seconds of gradient descent per parametrisation (default 30)")
    ap.add_argument("--joint-iterations", dest="joint_iterations", type=int, default=100,
                    help="iterations of each joint-unknowns run after its start (100)")
    ap.add_argument("--data-spp", type=int, default=64)
    ap.add_argument("--skip-known", dest="skip_known", action="store_true",
                    help="joint part: only the runs with unknowns")
    ap.add_argument("--only", choices=["params", "joint"], default=None)
    ap.add_argument("--quick", action="store_true", help="5 s budgets, for a smoke run")
    ap.add_argument("--out", default=str(ROOT / "docs" / "img"))
    args = ap.parse_args(argv)
    if args.quick:
        args.budget, args.joint_iterations, args.data_spp = 12.0, 5, 16
    import mi_normalmap

    mi_normalmap.set_variant("llvm_ad_rgb")
    mi_normalmap.register()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"# {load()}", flush=True)
    t0 = time.monotonic()
    if args.only in (None, "params"):
        parametrisations(args, out)
    if args.only in (None, "joint"):
        joint(args, out)
    print(f"# total {time.monotonic() - t0:.0f} s ({load()})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
