"""Priors in the normals' parametrisation, and the default's choice between them.

``recover_normal_map(parametrisation="auto")`` (the default) chooses ``height+slopes`` when the
start map is close to a height field (``normals.non_integrability`` below
``normals.INTEGRABLE_BELOW``) and ``slopes`` otherwise. This measures, per case, the start's
non-integrability, what ``auto`` picks, and both parametrisations from that *same* start with
the same time limit, so the pick can be checked against the better of the two.

Cases (128 x 128 maps and images, Mitsuba ``direct`` at 64 spp, Blinn-Phong ``ks 0.3, p 32``
with a 60 s limit from the search start, diffuse with a 30 s limit from robust photometric
stereo, as ``recover_normal_map``'s defaults):

* ``brick``: ``maps.brick_wall(128)`` (made from heights), OpenGL, 6 ring lights at 45 deg;
* ``curl``: slopes ``(0.35 sin y, -0.35 sin x)`` (no height has them), ring lights;
* ``noise``: a smoothed random height field (``recovery.py --stranger``'s map), DirectX,
  random albedo, 6 scattered lights of different intensities (not a ring);
* ``noise-rotated``: that field's gradient rotated by 90 degrees (divergence-free: no height
  has it), the same convention, albedo and lights;
* ``brick+curl A``: the brick's slopes plus ``A`` times the curl field (partly integrable: the
  failure mode of a threshold), ring lights.

Prints one line per case and parametrisation (mean / p95 angular error) with the load. Run:
``python benchmarks/recovery_priors.py`` (every case; about 13 minutes on 2 free cores),
``--cases brick:blinnphong,curl:blinnphong`` for a subset, ``--quick`` for 5 s budgets.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

CASES = ("brick:blinnphong,brick:diffuse,curl:blinnphong,curl:diffuse,noise:blinnphong,"
         "noise:diffuse,noise-rotated:blinnphong,noise-rotated:diffuse,"
         "brick+curl 0.5:blinnphong,brick+curl 1:blinnphong")


def _curl_slopes(n: int = 128) -> np.ndarray:
    y, x = (np.mgrid[0:n, 0:n] + 0.5) / n * 2 * np.pi * 3
    return np.stack([0.35 * np.sin(y), -0.35 * np.sin(x)], -1)


def _problem(truth, albedo, lights, material, convention="opengl", seed=0):
    from mi_normalmap.recover import make_problem, synthetic as syn

    n = truth.shape[0]
    kw = dict(albedo=albedo, material=material, size=n, convention=convention)
    targets = syn.render_direct(syn.quad_scene_dict(truth, **kw), lights, spp=64, seed=seed)
    scene = syn.load(syn.quad_scene_dict(syn.flat_rgb((n, n)), **kw))
    return make_problem(scene, lights, targets), truth


def curl_problem(material: str, n: int = 128):
    from mi_normalmap.recover import synthetic as syn
    from mi_normalmap.recover.maps import rgb_from_slopes

    albedo = (0.35 + 0.3 * np.random.default_rng(3).random((n, n, 3))).astype(np.float32)
    return _problem(rgb_from_slopes(_curl_slopes(n)), albedo,
                    syn.ring_lights(6, elevation_deg=45.0), material)


def brick_curl_problem(material: str, amount: float):
    from mi_normalmap import textures as maps
    from mi_normalmap.recover import synthetic as syn
    from mi_normalmap.recover.maps import rgb_from_slopes, slopes_from_rgb

    wall = maps.brick_wall(128)
    s = slopes_from_rgb(wall.normal_rgb("opengl")).astype(np.float64)
    return _problem(rgb_from_slopes(s + amount * _curl_slopes(128)), wall.diffuse,
                    syn.ring_lights(6, elevation_deg=45.0), material)


def noise_rotated_problem(material: str, n: int = 128):
    """``recovery.stranger_problem``'s height field, its gradient rotated by 90 degrees."""
    from mi_normalmap.recover.maps import rgb_from_slopes
    from recovery import stranger_field

    height, albedo, lights = stranger_field(n)
    gy, gx = np.gradient(height)
    s = np.stack([gx, gy], -1)
    s *= 0.35 / np.sqrt(np.mean(np.sum(s * s, -1)))
    return _problem(rgb_from_slopes(np.stack([-s[..., 1], s[..., 0]], -1)), albedo, lights,
                    material, convention="directx", seed=11)


def make_case(name: str, material: str):
    from recovery import setup, stranger_problem

    if name == "brick":
        return setup(material, 64)
    if name == "curl":
        return curl_problem(material)
    if name == "noise":
        return stranger_problem(material, 64)
    if name == "noise-rotated":
        return noise_rotated_problem(material)
    if name.startswith("brick+curl "):
        return brick_curl_problem(material, float(name.split()[1]))
    raise SystemExit(f"recovery_priors.py: unknown case {name!r}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--cases", default=CASES, help=f"name:material, comma-separated "
                                                   f"(default: {CASES})")
    ap.add_argument("--parametrisations", default="slopes,height+slopes")
    args = ap.parse_args(argv)

    import mi_normalmap
    mi_normalmap.set_variant("llvm_ad_rgb")
    mi_normalmap.register()
    from mi_normalmap.recover import angular_error_deg, photometric_stereo, recover_normal_map
    from mi_normalmap.recover.normals import INTEGRABLE_BELOW, choose_parametrisation
    from mi_normalmap.recover.photometric import pixel_geometry
    from mi_normalmap.recover.search import refine_with_neighbours, search_normals

    print(f"# load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; auto picks "
          f"height+slopes below non-integrability {INTEGRABLE_BELOW}", flush=True)
    for case in args.cases.split(","):
        name, material = case.rsplit(":", 1)
        budget = 5.0 if args.quick else (60.0 if material == "blinnphong" else 30.0)
        problem, truth = make_case(name, material)
        # the start recover_normal_map(init="auto") makes, once, shared by every row
        t0 = time.monotonic()
        if material == "blinnphong":
            geo = pixel_geometry(problem)
            until = t0 + budget * 2.0 / 3.0
            start = search_normals(problem, geometry=geo, deadline=until)
            start = refine_with_neighbours(problem, start, geometry=geo, deadline=until)
        else:
            start, _ = photometric_stereo(problem, robust=True)
        start_s = time.monotonic() - t0
        pick, ratio = choose_parametrisation(start, problem.convention)
        e0 = angular_error_deg(start, truth)
        print(f"{name:15s} {material:10s} start {start_s:5.1f} s {e0.mean():5.2f} / "
              f"{np.percentile(e0, 95):5.2f} deg; non-integrability {ratio:.3f} -> auto "
              f"picks {pick}", flush=True)
        for par in args.parametrisations.split(","):
            t1 = time.monotonic()
            res = recover_normal_map(problem, init=start, truth=truth, iterations=2000,
                                     patience=10 ** 9, time_limit=budget - start_s,
                                     parametrisation=par)
            e = angular_error_deg(res.rgb, truth)
            loss = min((h["loss"] for h in res.history), default=float("nan"))
            mark = "  <- auto" if par == pick else ""
            print(f"{name:15s} {material:10s} {par:14s} {start_s + time.monotonic() - t1:5.1f} s"
                  f"  mean {e.mean():6.2f}  p95 {np.percentile(e, 95):6.2f} deg  "
                  f"{res.timings['iterations']:4d} it  best loss {loss:.4g}{mark}"
                  f"  (load {os.getloadavg()[0]:.2f})", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
