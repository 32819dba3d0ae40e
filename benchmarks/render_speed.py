"""Render speed of the Python ``blinnphong`` BSDF against Mitsuba's C++ ``diffuse``,
``plastic`` and ``roughplastic``, each inside the C++ ``normalmap`` and our ``tangentnormalmap``.

Usage::

    .venv/bin/python benchmarks/render_speed.py [--rounds 41] [--spp 32] [--res 256]
                                                [--keep-disk-cache]

The scene: a normal-mapped ``rectangle`` facing a perspective camera, lit by one point light,
rendered by the ``direct`` integrator into a box-filtered ``hdrfilm`` in ``llvm_ad_rgb``. The
normal map is a sine bump field made in this script (tangent space, ``raw=True``).

What is printed:

1. per configuration (every lobe, ``blinnphong``, ``diffuse``, ``plastic``, ``roughplastic``
   (Beckmann, alpha 0.2 ~ exponent 48), inside ``normalmap`` and inside ``tangentnormalmap``
   (``tangents="face"``), and bare ``blinnphong`` and ``diffuse``): median, minimum and maximum
   wall time of the timed renders, the median process CPU time, the median time until
   ``mi.render`` returned (tracing), the first render (tracing + kernel compilation; by default
   each configuration gets an empty, temporary Dr.Jit kernel cache, ``DRJIT_CACHE_DIR``, so that
   this is a cold compile; ``--keep-disk-cache`` uses the user's cache instead), the kernels it
   compiled and the fixed per-render CPU cost (a 4 x 4 film at 1 spp);
2. the ratios, each as the median of the per-round ratios with its 95 % confidence interval
   (order statistics, see ``_harness.median_ci``), of CPU time and of wall time, and the
   wall-time ratio of minima: ``normalmap(blinnphong)`` over ``normalmap(diffuse)`` (target
   <= 1.10x) and over the C++ glossy lobes (keep < 1 against ``roughplastic``), each
   ``tangentnormalmap(x)`` over ``normalmap(x)``, and the normal-map overhead
   (``normalmap(x)`` over bare ``x``);
3. the same CPU ratios with each configuration's fixed per-render cost subtracted (the
   per-sample cost, which is what a large render sees);
4. kernels compiled by a re-render after changing each BSDF parameter through
   ``mi.traverse`` (expected 0), counted with ``dr.JitFlag.KernelHistory``: a launched JIT
   kernel that was neither in the in-memory nor in the on-disk cache was compiled.

Method (``benchmarks/_harness.py``, shared with ``normalmap_speed.py``): each configuration
runs in its own worker process (Mitsuba dispatches BSDF calls over every BSDF instance alive
in a process, so scenes loaded side by side would share one kernel). After each worker's
first render and one untimed warm-up render, the parent runs ``--rounds`` rounds, each one
render of every configuration in a freshly shuffled order (one process busy at a time), all
with the same seeds, so that drift of a shared machine affects all configurations alike. CPU
time (``time.process_time`` of the worker: all its threads) does not count the time a worker
waits for a core on a loaded machine, so its per-round ratios scatter less than wall time's;
on an idle machine the two agree up to the single-threaded tracing share.

With a point light the BSDF-sampled ray can never reach an emitter, so Dr.Jit removes the
BSDF-sampling branch from the kernel as dead code (checked: replacing ``blinnphong.sample`` by
zeros leaves the render kernel's operation count unchanged): these timings measure
``eval_pdf`` (the light-sampling path) and the ``normalmap`` wrapper, not ``sample``
(``normalmap_speed.py`` adds an environment light, so both run there). Operation counts of
each method: ``benchmarks/bsdf_ops.py``.
"""
from __future__ import annotations

import os
import sys
import tempfile

# The shared harness sits beside this script (already on sys.path when run as a script).
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _harness as harness


def _parse(argv):
    ap = harness.parser(__doc__, CONFIGURATIONS, spp=32, res=256, rounds=41)
    ap.add_argument("--keep-disk-cache", action="store_true",
                    help="use the user's Dr.Jit kernel cache (first render is then not cold)")
    return harness.parse(ap, argv)


def bump_normal_map(np, size: int = 256, bumps: int = 8, amplitude: float = 0.04):
    """Tangent-space normal map of ``h(u, v) = a sin(2 pi k u) sin(2 pi k v)`` (size, size, 3).

    float32 RGB in [0, 1] (``n * 0.5 + 0.5``); row 0 is v = 0 (Mitsuba's bitmap convention), so
    +G is +v. The bumps are on a unit (u, v) square: ``n = normalize(-dh/du, -dh/dv, 1)``.
    """
    t = (np.arange(size) + 0.5) / size
    u, v = np.meshgrid(t, t, indexing="xy")  # u along columns, v along rows
    w = 2 * np.pi * bumps
    dh_du = amplitude * w * np.cos(w * u) * np.sin(w * v)
    dh_dv = amplitude * w * np.sin(w * u) * np.cos(w * v)
    n = np.stack([-dh_du, -dh_dv, np.ones_like(u)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return (n * 0.5 + 0.5).astype(np.float32)


def scene_dict(mi, bsdf: dict, normal_map, res: int) -> dict:
    """The benchmark scene with ``bsdf`` on the rectangle."""
    T = mi.ScalarTransform4f
    return {
        "type": "scene",
        "integrator": {"type": "direct"},
        "sensor": {
            "type": "perspective",
            "fov": 40.0,
            "to_world": T().look_at(origin=[0, -1.0, 3.0], target=[0, 0, 0], up=[0, 1, 0]),
            "sampler": {"type": "independent"},
            "film": {"type": "hdrfilm", "width": res, "height": res,
                     "pixel_format": "rgb", "rfilter": {"type": "box"}},
        },
        "wall": {"type": "rectangle", "to_world": T().scale([1.6, 1.6, 1.0]), "bsdf": bsdf},
        "light": {"type": "point", "position": [0.8, 0.6, 1.5],
                  "intensity": {"type": "uniform", "value": 6.0}},
    }


#: The nested BSDFs: ours (``blinnphong``) and the C++ lobes a user would pick instead.
LOBES = ("blinnphong", "diffuse", "plastic", "roughplastic")
#: The benchmarked configurations, in table order: each lobe inside Mitsuba's C++
#: ``normalmap`` and inside our ``tangentnormalmap`` (per-face frames on the rectangle), and
#: the two bare lobes of the normal-map overhead.
CONFIGURATIONS = tuple(f"normalmap({b})" for b in LOBES) + tuple(
    f"tangentnormalmap({b})" for b in LOBES) + ("blinnphong", "diffuse")


def lobes() -> dict[str, dict]:
    """The nested BSDF dicts, matched: the same diffuse albedo; the glossy lobes' specular
    weight 0.2 (``plastic``/``roughplastic``: their Fresnel-weighted coating at the default
    IOR 1.49 instead) and a comparable width (Blinn-Phong exponent 48 ~ Beckmann alpha
    sqrt(2 / (48 + 2)) = 0.2)."""
    albedo = {"type": "rgb", "value": [0.6, 0.35, 0.25]}
    return {
        "blinnphong": {"type": "blinnphong", "diffuse_reflectance": albedo,
                       "specular_reflectance": 0.2, "exponent": 48.0},
        "diffuse": {"type": "diffuse", "reflectance": albedo},
        "plastic": {"type": "plastic", "diffuse_reflectance": albedo},
        "roughplastic": {"type": "roughplastic", "distribution": "beckmann", "alpha": 0.2,
                         "diffuse_reflectance": albedo},
    }


def configurations(mi, normal_map) -> dict[str, dict]:
    """name (one of :data:`CONFIGURATIONS`) -> BSDF dict of the rectangle."""
    def wrapped(kind, inner):
        extra = {"tangents": "face"} if kind == "tangentnormalmap" else {}
        return {"type": kind,
                "normalmap": {"type": "bitmap", "bitmap": mi.Bitmap(normal_map), "raw": True},
                "bsdf": inner, **extra}

    inner = lobes()
    out = {f"{kind}({b})": wrapped(kind, inner[b]) for kind in ("normalmap", "tangentnormalmap")
           for b in LOBES}
    out.update(blinnphong=inner["blinnphong"], diffuse=inner["diffuse"])
    return out


def _worker(name: str, res: int, spp: int) -> int:
    """Serve one configuration (see :func:`_harness.serve`), one JSON line per command.

    Commands: ``first`` (first render, with kernel counts), ``render SEED``, ``update``
    (change each BSDF parameter via ``mi.traverse``, re-render, count kernels), ``quit``.
    """
    import numpy as np

    mi, dr = harness.start_mitsuba("llvm_ad_rgb")
    normal_map = bump_normal_map(np)
    scene = mi.load_dict(scene_dict(mi, configurations(mi, normal_map)[name], normal_map, res))

    def first(_):
        seconds, counts = harness.counted_render(mi, dr, scene, spp, 0)
        return {"seconds": seconds, **counts}

    def render(rest):
        return harness.render_times(mi, dr, scene, spp, int(rest[0]))

    def fixed(_):
        small = scene_dict(mi, {"type": "diffuse"}, normal_map, 4)["sensor"]
        return harness.fixed_cost(mi, dr, scene, mi.load_dict(small))

    def update(_):
        params = mi.traverse(scene)
        keys = [k for k in params.keys() if k.startswith("wall.bsdf.")
                and not k.startswith("wall.bsdf.normalmap.")]
        reply = {}
        for key in keys:
            params[key] = params[key] * 0.9
            params.update()
            reply[key.removeprefix("wall.bsdf.")] = harness.counted_render(
                mi, dr, scene, spp, 12345)[1]
        return reply

    return harness.serve({"first": first, "render": render, "update": update, "fixed": fixed})


def _cache_env(name: str) -> dict:
    """The environment of worker ``name``: an empty Dr.Jit kernel cache (a cold first render)."""
    return dict(os.environ, DRJIT_CACHE_DIR=tempfile.mkdtemp(prefix="drjit-cache-"))


#: (label, configuration, baseline, note) of the printed ratios.
RATIOS = [
    ("normalmap(blinnphong) / normalmap(diffuse)", "normalmap(blinnphong)",
     "normalmap(diffuse)", "<= 1.10"),
    ("normalmap(blinnphong) / normalmap(plastic)", "normalmap(blinnphong)",
     "normalmap(plastic)", ""),
    ("normalmap(blinnphong) / normalmap(roughplastic)", "normalmap(blinnphong)",
     "normalmap(roughplastic)", "< 1"),
    ("normalmap(plastic) / normalmap(diffuse)", "normalmap(plastic)",
     "normalmap(diffuse)", ""),
    ("normalmap(roughplastic) / normalmap(diffuse)", "normalmap(roughplastic)",
     "normalmap(diffuse)", ""),
    *[(f"tangentnormalmap({b}) / normalmap({b})", f"tangentnormalmap({b})",
       f"normalmap({b})", "") for b in LOBES],
    ("tangentnormalmap(bp) / normalmap(roughplastic)", "tangentnormalmap(blinnphong)",
     "normalmap(roughplastic)", "< 1"),
    ("normal-map overhead: normalmap(bp) / bp", "normalmap(blinnphong)", "blinnphong", ""),
    ("  for comparison: normalmap(diffuse) / diffuse", "normalmap(diffuse)", "diffuse", ""),
]


def main(argv=None) -> int:
    args = _parse(argv)
    if args.worker:
        return _worker(args.worker, args.res, args.spp)
    load_before = os.getloadavg()[0]
    names = list(CONFIGURATIONS)
    options = ["--res", str(args.res), "--spp", str(args.spp)]
    cpu, trace = {}, {}
    with harness.workers(__file__, names, options,
                         env=None if args.keep_disk_cache else _cache_env) as started:
        first, times = harness.interleaved(started, args.rounds, cpu=cpu, trace=trace)
        fixed = {name: w.ask("fixed") for name, w in started.items()}
        updates = {name: started[name].ask("update")
                   for name in ("normalmap(blinnphong)", "normalmap(diffuse)")}

    cache = "user's" if args.keep_disk_cache else "empty temporary"
    print(f"llvm_ad_rgb, {args.res}x{args.res}, {args.spp} spp, direct integrator, box filter; "
          f"{args.rounds} rounds of interleaved renders (shuffled order, same seeds), one "
          f"process per configuration; Dr.Jit disk cache: {cache}")
    print(harness.machine_line(load_before))
    print(harness.time_header(30, cpu=True) + f"{'kernels compiled':>18}"
          f"{'fixed CPU [ms]':>16}")
    for name in names:
        print(harness.time_row(name, times[name], first[name]["seconds"], 30, cpu=cpu[name],
                               trace=trace[name])
              + f"{first[name]['compiled']:>18d}{1e3 * fixed[name]['cpu']:>16.2f}")
    print()
    print(harness.ratio_header(52))
    for label, a, b, note in RATIOS:
        print(harness.ratio_row(label, times, cpu, a, b, note, 52))
    print()
    print("per-sample cost: CPU time minus the fixed per-render CPU cost (4 x 4 film, 1 spp) of "
          "each configuration")
    per_sample = {name: [c - fixed[name]["cpu"] for c in cpu[name]] for name in names}
    for label, a, b, note in RATIOS:
        print(f"{label:<52}{harness.format_ci(harness.ratio_ci(per_sample, a, b)):>26}"
              f"{note:>9}")
    print()
    print("re-render after scaling one parameter by 0.9 via mi.traverse "
          "(JIT kernels compiled / from disk cache / in-memory hits; expected 0 compiled):")
    for name, per_key in updates.items():
        for key, c in per_key.items():
            print(f"  {name:<24}{key:<40}{c['compiled']:>3d} / {c['disk']:d} / {c['hits']:d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
