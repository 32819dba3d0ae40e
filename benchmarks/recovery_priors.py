"""Priors in the normals' parametrisation: where an integrable (height) prior helps and hurts.

The brick wall (``maps.brick_wall(128)``, a map made from heights: integrable) and a map that
no height field has (slopes ``(0.35 sin y, -0.35 sin x)``: non-zero curl), 6 ring lights at
45 degrees, 128 x 128 images by Mitsuba ``direct`` at 64 spp; ``recover_normal_map`` with the
start the default picks (``search`` on Blinn-Phong data, ``photometric`` on diffuse data) and
each parametrisation (``slopes``, ``height``, ``height+slopes``), the same time limit.
Prints mean / p95 angular error per row. Run: ``python benchmarks/recovery_priors.py``
(about 10 minutes on 2 free cores; ``--quick`` for 5 s budgets).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def curl_problem(material: str, n: int = 128):
    from mi_normalmap.recover import make_problem, synthetic as syn
    from mi_normalmap.recover.maps import rgb_from_slopes

    y, x = (np.mgrid[0:n, 0:n] + 0.5) / n * 2 * np.pi * 3
    truth = rgb_from_slopes(np.stack([0.35 * np.sin(y), -0.35 * np.sin(x)], -1))
    albedo = (0.35 + 0.3 * np.random.default_rng(3).random((n, n, 3))).astype(np.float32)
    lights = syn.ring_lights(6, elevation_deg=45.0)
    kw = dict(albedo=albedo, material=material, size=n)
    targets = syn.render_direct(syn.quad_scene_dict(truth, **kw), lights, spp=64, seed=0)
    scene = syn.load(syn.quad_scene_dict(syn.flat_rgb((n, n)), **kw))
    return make_problem(scene, lights, targets), truth


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--parametrisations", default="slopes,height,height+slopes")
    args = ap.parse_args(argv)

    import mi_normalmap
    mi_normalmap.set_variant("llvm_ad_rgb")
    mi_normalmap.register()
    from mi_normalmap.recover import angular_error_deg, recover_normal_map

    from recovery import setup       # the brick-wall problem of benchmarks/recovery.py

    cases = [("brick (integrable)", "blinnphong", lambda: setup("blinnphong", 64), "search", 60),
             ("curl (not integrable)", "blinnphong", lambda: curl_problem("blinnphong"),
              "search", 60),
             ("curl (not integrable)", "diffuse", lambda: curl_problem("diffuse"),
              "photometric", 30)]
    print(f"# load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    for label, material, make, init, budget in cases:
        budget = 5 if args.quick else budget
        problem, truth = make()
        for par in args.parametrisations.split(","):
            t0 = time.monotonic()
            res = recover_normal_map(problem, init=init, truth=truth, iterations=(60, 60, 2000),
                                     patience=10 ** 9, time_limit=budget, parametrisation=par)
            e = angular_error_deg(res.rgb, truth)
            print(f"{label:22s} {material:10s} {init:11s} {par:14s} {time.monotonic() - t0:5.1f} s"
                  f"  mean {e.mean():6.2f}  p95 {np.percentile(e, 95):6.2f} deg"
                  f"  (load {os.getloadavg()[0]:.2f})", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
