"""IR operation counts of the BSDF kernels: our ``blinnphong`` and ``tangentnormalmap`` against
the C++ lobes and Mitsuba's ``normalmap``, and of ``cos^p`` variants with their accuracy.

Usage::

    .venv/bin/python benchmarks/bsdf_ops.py

A count is deterministic (no timing noise): it is the ``operation_count`` Dr.Jit reports for
the one JIT kernel that evaluates a BSDF method on a batch of surface interactions whose
fields were evaluated beforehand (so the kernel holds the method's work only: texture lookups,
attribute reads, the frame, the lobe). What a method's count means for a render depends on
what the render kernel shares with it, so it ranks the work, it does not predict times; the
render ratios are measured by ``render_speed.py`` / ``normalmap_speed.py``.

Printed:

1. per configuration (each lobe bare, inside ``normalmap`` and inside ``tangentnormalmap``
   with per-face frames on a rectangle; the ``roughplastic`` wrappers also on a curved mesh
   with MikkTSpace tangents: ``normalmap``, ``tangentnormalmap`` face and auto): the ops of
   ``eval``, ``pdf``, ``eval_pdf`` and ``sample``;
2. ``cos^p`` variants: ops of one kernel computing the power from ``sin^2`` and their largest
   relative error against float64 over a sweep of angles and exponents.
"""
from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _harness as harness  # noqa: E402

#: Lanes of the batch (any width gives the same counts).
LANES = 4096


def _kernel_ops(dr, fn) -> int:
    """Operation count of the last JIT kernel launched by evaluating ``fn()``'s outputs."""
    dr.kernel_history_clear()
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        out = fn()
        dr.eval(out)
        dr.sync_thread()
        ops = [k["operation_count"] for k in dr.kernel_history()
               if k["type"] == dr.KernelType.JIT]
    return ops[-1] if ops else 0


def _interactions(mi, dr, np, scene):
    """Surface interactions of a grid of camera-like rays on the scene's one shape, evaluated,
    and a batch of unit ``wo`` (local frame) and samples."""
    rng = np.random.default_rng(7)
    x, y = rng.uniform(-0.9, 0.9, LANES), rng.uniform(-0.9, 0.9, LANES)
    o = mi.Point3f(0.0, -1.0, 3.0)
    d = dr.normalize(mi.Vector3f(mi.Float(x), mi.Float(y), 0.0) - o)
    si = scene.ray_intersect(mi.Ray3f(o, d))
    w = rng.normal(size=(3, LANES))
    w /= np.linalg.norm(w, axis=0)
    w[2] = np.abs(w[2])
    wo = mi.Vector3f(*[mi.Float(c.astype(np.float32)) for c in w])
    s1 = mi.Float(rng.uniform(size=LANES).astype(np.float32))
    s2 = mi.Point2f(*[mi.Float(rng.uniform(size=LANES).astype(np.float32)) for _ in range(2)])
    dr.make_opaque(si, wo, s1, s2)
    dr.eval(si, wo, s1, s2)
    return si, wo, s1, s2


def method_ops(mi, dr, np, scene) -> dict[str, int]:
    """``{"eval": n, "pdf": n, "eval_pdf": n, "sample": n}`` of the scene's one BSDF."""
    bsdf = scene.shapes()[0].bsdf()
    ctx = mi.BSDFContext()
    si, wo, s1, s2 = _interactions(mi, dr, np, scene)
    return {
        "eval": _kernel_ops(dr, lambda: bsdf.eval(ctx, si, wo)),
        "pdf": _kernel_ops(dr, lambda: bsdf.pdf(ctx, si, wo)),
        "eval_pdf": _kernel_ops(dr, lambda: bsdf.eval_pdf(ctx, si, wo)),
        "sample": _kernel_ops(dr, lambda: bsdf.sample(ctx, si, s1, s2)),
    }


def configurations(mi, np):
    """name -> a function making the scene dict: ``render_speed.py``'s configurations and
    ``normalmap_speed.py``'s mesh ones. Made one at a time (a mesh scene dict holds a loaded
    BSDF and shape, and a call through a shape pointer is traced for every shape alive)."""
    import normalmap_speed
    import render_speed

    normal_map = render_speed.bump_normal_map(np)
    out = {name: (lambda bsdf=bsdf: render_speed.scene_dict(mi, bsdf, normal_map, 8))
           for name, bsdf in render_speed.configurations(mi, normal_map).items()}
    for name in ("normalmap, mesh", "tangentnormalmap face, mesh", "tangentnormalmap auto, mesh"):
        out[name + " (roughplastic)"] = (
            lambda name=name: normalmap_speed.scene_dict(mi, np, name, 8, 16))
    return out


def cos_power_variants(dr, Float, shading):
    """name -> ``f(sin2, cos2, p)`` computing ``cos^p`` (``cos2 = 1 - sin2``)."""
    return {
        "exp(0.5 p log1m(sin2)) (the lobe's)": lambda s, c, p: dr.exp(0.5 * p * shading._log1m(s)),
        "exp2((0.5 p) log2(cos2))": lambda s, c, p: dr.exp2((0.5 * p) * dr.log2(c)),
        "dr.power(cos2, 0.5 p)": lambda s, c, p: dr.power(c, 0.5 * p),
        "exp_nonpositive(0.5 p log_unit(1 - sin2, sin2))":
            lambda s, c, p: shading._exp_nonpositive(0.5 * p * shading._log_unit(1.0 - s, s)),
        "exp2_nonpositive((0.5 p) log2_unit(1 - sin2, sin2))":
            lambda s, c, p: shading._exp2_nonpositive(
                (0.5 * p) * shading._log2_unit(1.0 - s, s, normal=True)),
        "shading._cos_power (masks included)":
            lambda s, c, p: shading._cos_power(s, c, True, p),
    }


def cos_power_table(dr, np) -> list[tuple[str, int, float]]:
    """``(name, ops, max relative error)`` of each :func:`cos_power_variants` entry over
    ``theta_h`` in [1e-4, 1.5] rad (log-spaced, 4000 values) x ``p`` in {1, 8, 48, 200, 1000,
    10000}, against float64 ``cos(theta)**p``, where that reference is above 1e-30."""
    from drjit.llvm import Float

    from mi_normalmap.plugins import shading

    theta = np.geomspace(1e-4, 1.5, 4000)
    ps = np.array([1.0, 8.0, 48.0, 200.0, 1000.0, 10000.0])
    th, pp = np.meshgrid(theta, ps)
    sin2 = (np.sin(th) ** 2).astype(np.float32).ravel()
    cos2 = (np.cos(th) ** 2).astype(np.float32).ravel()
    ref = np.cos(th).ravel() ** pp.ravel()
    keep = ref > 1e-30
    out = []
    for name, fn in cos_power_variants(dr, Float, shading).items():
        s, c, p = Float(sin2), Float(cos2), Float(pp.ravel().astype(np.float32))
        dr.make_opaque(s, c, p)
        ops = _kernel_ops(dr, lambda: fn(s, c, p))
        got = np.asarray(fn(s, c, p), dtype=np.float64)
        err = float(np.max(np.abs(got[keep] - ref[keep]) / ref[keep]))
        out.append((name, ops, err))
    return out


def main(argv=None) -> int:
    import argparse

    import numpy as np

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default="",
                    help="only the configurations whose name contains this text (no cos^p table)")
    args = ap.parse_args(argv)
    mi, dr = harness.start_mitsuba("llvm_ad_rgb")
    print("IR operations of one JIT kernel per BSDF method (llvm_ad_rgb; the surface "
          "interaction evaluated beforehand, so only the method's own work is counted)")
    print(f"{'configuration':<46}{'eval':>7}{'pdf':>7}{'eval_pdf':>10}{'sample':>8}")
    import gc

    for name, make in configurations(mi, np).items():
        if args.only not in name:
            continue
        ops = method_ops(mi, dr, np, mi.load_dict(make()))
        gc.collect()
        print(f"{name:<46}{ops['eval']:>7d}{ops['pdf']:>7d}{ops['eval_pdf']:>10d}"
              f"{ops['sample']:>8d}")
    if args.only:
        return 0
    print()
    print("cos^p from sin^2 (theta_h in [1e-4, 1.5] rad x p in {1, 8, 48, 200, 1000, 1e4}; "
          "relative error vs float64 where cos^p > 1e-30):")
    print(f"{'variant':<50}{'ops':>6}{'max rel. error':>16}")
    for name, ops, err in cos_power_table(dr, np):
        print(f"{name:<50}{ops:>6d}{err:>16.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
