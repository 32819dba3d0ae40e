"""Accuracy of the Blinn-Phong kernel against another version of it, over many directions.

Usage::

    git show REV:mi_normalmap/plugins/shading.py > /tmp/shading_old.py
    .venv/bin/python benchmarks/blinnphong_accuracy.py /tmp/shading_old.py [--pairs 1000000]

Evaluates ``shading.blinnphong_eval_pdf`` (what ``blinnphong``'s ``eval``, ``pdf``,
``eval_pdf`` and ``sample`` use) of this checkout and of the given file (any earlier version of
``mi_normalmap/plugins/shading.py``) in ``llvm_ad_rgb`` on the same ``--pairs`` random
direction pairs (``wi`` and ``wo`` uniform on the upper hemisphere; half of the ``wo`` within
about 1 degree of the mirror direction, where the lobe peaks) for five materials, and prints
the largest absolute and relative difference of the value (``f cos``) and of the density. Both
are float32 kernels; their float64 references are checked by ``tests/plugins/test_shading.py``.
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import sys

MATERIALS = ((0.5, 0.04, 32.0), (0.6, 0.2, 48.0), (0.0, 1.0, 1000.0), (0.3, 0.5, 1.0),
             (0.2, 0.3, 10000.0))


def _load(path: str, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _directions(np, rng, n):
    w = rng.normal(size=(3, n))
    w /= np.linalg.norm(w, axis=0)
    w[2] = np.abs(w[2])
    return w


def _largest_difference(np, a, b):
    """(max |a - b|, max |a - b| / |a| over |a| >= 1e-30)."""
    diff = np.abs(a - b)
    big = np.abs(a) >= 1e-30
    return float(diff.max()), float((diff[big] / np.abs(a[big])).max()) if big.any() else 0.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("against", help="another version of mi_normalmap/plugins/shading.py")
    ap.add_argument("--pairs", type=int, default=1_000_000, help="direction pairs (1e6)")
    args = ap.parse_args(argv)
    if not os.path.isfile(args.against):
        ap.error(f"against={args.against!r} is not a file; accepted: a shading.py")
    import drjit as dr
    import mitsuba as mi
    import numpy as np

    mi.set_variant("llvm_ad_rgb")
    here = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "mi_normalmap",
                        "plugins", "shading.py")
    new, old = _load(here, "shading_this"), _load(args.against, "shading_other")
    rng = np.random.default_rng(1)
    n = args.pairs
    wi, wo = _directions(np, rng, n), _directions(np, rng, n)
    m = n // 2
    mirror = np.stack([-wi[0, :m], -wi[1, :m], wi[2, :m]]) + rng.normal(scale=0.02, size=(3, m))
    mirror /= np.linalg.norm(mirror, axis=0)
    mirror[2] = np.abs(mirror[2])
    wo[:, :m] = mirror
    Wi, Wo = mi.Vector3f(wi.astype(np.float32)), mi.Vector3f(wo.astype(np.float32))
    print(f"{n} direction pairs; this checkout vs {args.against}")
    print(f"{'kd, ks, p':<22}{'value max abs':>15}{'max rel':>11}{'pdf max abs':>14}{'max rel':>11}")
    for kd, ks, p in MATERIALS:
        KD, KS = mi.Color3f(kd), mi.Color3f(ks)
        P = mi.Float(np.full(n, p, np.float32))
        out = []
        for module in (old, new):
            q = module.specular_probability(KD, KS)
            value, pdf = module.blinnphong_eval_pdf(Wi, Wo, KD, KS, P, q)
            dr.eval(value, pdf)
            out.append((np.array(value[0], np.float64), np.array(pdf, np.float64)))
        va, vr = _largest_difference(np, out[0][0], out[1][0])
        pa, pr = _largest_difference(np, out[0][1], out[1][1])
        print(f"{f'{kd}, {ks}, {p:g}':<22}{va:>15.2e}{vr:>11.2e}{pa:>14.2e}{pr:>11.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
