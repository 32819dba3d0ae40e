"""Render speed of the Python ``tangentnormalmap`` against Mitsuba's C++ ``normalmap``.

Usage::

    .venv/bin/python benchmarks/normalmap_speed.py [--rounds 41] [--spp 16] [--res 256]
                                                   [--grid 64]

Two surfaces, each filling most of a perspective view, lit by a point light and a constant
environment (so that both light sampling, ``eval_pdf``, and BSDF sampling, ``sample``, run),
rendered by the ``direct`` integrator in ``llvm_ad_rgb``; the nested BSDF is ``roughplastic``
in every configuration and the normal map a 256 x 256 bump field made here (raw):

* ``rectangle``: Mitsuba's analytic rectangle;
* ``mesh``: a curved ``--grid`` x ``--grid`` quad mesh (2 grid^2 triangles) with non-affine UVs
  and MikkTSpace ``vertex_tangent`` / ``vertex_tsign`` (``mi_normalmap.meshes.to_mitsuba``).

Configurations: the built-in ``normalmap`` on both; ``tangentnormalmap(tangents="face")`` on
both (per-face frames, the built-in's work plus the handedness); ``tangentnormalmap`` with
``tangents="auto"`` on the mesh (reads and orthogonalises the tangent attributes).

The printed table has each configuration's median render time (wall and process CPU) and the
ratios to the built-in on the same surface: the median of the per-round ratios of CPU time and
of wall time, each with its distribution-free 95 % confidence interval, and the wall-time
ratio of minima, with the targets: per-face frames within 1.2x; tangent attributes within
1.4x, stretch 1.1x. A last table repeats the ratios with each configuration's fixed
per-render CPU cost (tracing, cache lookup, launch; measured on a 4 x 4 film at 1 spp)
subtracted: the per-sample cost, what a large render sees. Then, for ``tangentnormalmap auto``:
how its renders read the tangent attributes (traced reads of the face table / of the vertex
gathers; ``llvm_*`` variants read the table), the table's build time, and a re-render after
the tangents are turned by 90 degrees about the normals through ``mi.traverse`` (JIT kernels
compiled, expected 0, and how much the image changed: the new tangents must be seen).

Method (``benchmarks/_harness.py``, shared with ``render_speed.py``): each configuration runs in its own worker process
(Mitsuba dispatches BSDF calls over every BSDF instance alive in a process, so scenes loaded
side by side would share one kernel); the first render of each (tracing and compiling) is not
timed; the parent then interleaves the timed renders, one configuration at a time, round after
round (in an order shuffled every round), so that the drift of a shared machine affects all
alike. A render is timed as ``mi.render`` + ``dr.eval`` + ``dr.sync_thread()``. All
configurations use the same seeds.
"""
from __future__ import annotations

import os
import sys

# The shared harness sits beside this script (already on sys.path when run as a script).
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _harness as harness

#: name -> (surface, BSDF kind, tangents option); table order.
CONFIGURATIONS = {
    "normalmap, rectangle": ("rectangle", "normalmap", None),
    "tangentnormalmap face, rectangle": ("rectangle", "tangentnormalmap", "face"),
    "normalmap, mesh": ("mesh", "normalmap", None),
    "tangentnormalmap face, mesh": ("mesh", "tangentnormalmap", "face"),
    "tangentnormalmap auto, mesh": ("mesh", "tangentnormalmap", "auto"),
}

#: The configuration that reads the tangent attributes.
AUTO = "tangentnormalmap auto, mesh"

#: (configuration, baseline, target ratio)
RATIOS = [
    ("tangentnormalmap face, rectangle", "normalmap, rectangle", "<= 1.2"),
    ("tangentnormalmap face, mesh", "normalmap, mesh", "<= 1.2"),
    ("tangentnormalmap auto, mesh", "normalmap, mesh", "<= 1.1"),
]


def _parse(argv):
    ap = harness.parser(__doc__, CONFIGURATIONS, spp=16, res=256, rounds=41)
    ap.add_argument("--grid", type=int, default=64,
                    help="quads per side of the mesh (default 64)")
    args = harness.parse(ap, argv)
    if args.grid < 1:
        ap.error(f"--grid={args.grid}: need at least 1")
    return args


def bump_map(np, size: int = 256, bumps: int = 6):
    """(size, size, 3) float32 raw OpenGL normal map of a sine bump field (encoding module)."""
    from mi_normalmap.textures import encoding, heightmaps

    t = np.arange(size) / size * 2 * np.pi * bumps
    v, u = np.meshgrid(t, t, indexing="ij")
    height = np.sin(u) * np.sin(v)
    return encoding.encode_normals(heightmaps.height_to_normal(height, strength=size / 40.0))


def bent_mesh(mi, np, grid: int):
    """A curved grid mesh over [-1.6, 1.6]^2 with non-affine UVs and MikkTSpace tangents."""
    from mi_normalmap import meshes, tangents

    xs, ys = np.meshgrid(np.linspace(-1.6, 1.6, grid + 1), np.linspace(-1.6, 1.6, grid + 1))
    x, y = xs.ravel(), ys.ravel()
    a, b = (x + 1.6) / 3.2, (1.6 - y) / 3.2
    uv = np.stack([a + 0.1 * np.sin(np.pi * b), b + 0.1 * np.sin(np.pi * a)], 1)
    positions = np.stack([x, y, 0.15 * (x * x + y * y)], 1)
    i, j = np.meshgrid(np.arange(grid), np.arange(grid))
    p = (j * (grid + 1) + i).ravel()
    faces = np.concatenate([np.stack([p, p + 1, p + grid + 2], 1),
                            np.stack([p, p + grid + 2, p + grid + 1], 1)])
    mesh = meshes.TriMesh(positions, faces, uv)
    corner = tangents.corner_tangents(mesh.positions, mesh.uvs, mesh.faces, method="mikktspace")
    split, t, w = meshes.split_vertices(mesh, corner)
    return meshes.to_mitsuba(split, t, w, name="bent")


def sensor_dict(mi, res: int) -> dict:
    """The camera, with a ``res`` x ``res`` film."""
    T = mi.ScalarTransform4f
    return {"type": "perspective", "fov": 40.0,
            "to_world": T().look_at(origin=[0, -1.0, 3.0], target=[0, 0, 0], up=[0, 1, 0]),
            "sampler": {"type": "independent"},
            "film": {"type": "hdrfilm", "width": res, "height": res, "pixel_format": "rgb",
                     "rfilter": {"type": "box"}}}


def scene_dict(mi, np, name: str, res: int, grid: int) -> dict:
    """The scene of configuration ``name``."""
    surface, kind, tangent_mode = CONFIGURATIONS[name]
    T = mi.ScalarTransform4f
    bsdf = {"type": kind,
            "normalmap": {"type": "bitmap", "bitmap": mi.Bitmap(bump_map(np)), "raw": True},
            "bsdf": {"type": "roughplastic", "alpha": 0.2,
                     "diffuse_reflectance": {"type": "rgb", "value": [0.6, 0.35, 0.25]}}}
    if tangent_mode is not None:
        bsdf["tangents"] = tangent_mode
    if surface == "rectangle":
        shape = {"type": "rectangle", "to_world": T().scale([1.6, 1.6, 1.0]), "bsdf": bsdf}
    else:
        shape = bent_mesh(mi, np, grid)
        shape.set_bsdf(mi.load_dict(bsdf))
    return {
        "type": "scene",
        "integrator": {"type": "direct"},
        "sensor": sensor_dict(mi, res),
        "surface": shape,
        "light": {"type": "point", "position": [0.8, 0.6, 1.5],
                  "intensity": {"type": "uniform", "value": 6.0}},
        "sky": {"type": "constant", "radiance": {"type": "uniform", "value": 0.3}},
    }


def _worker(name: str, res: int, spp: int, grid: int) -> int:
    """Serve one configuration (see :func:`_harness.serve`): ``first``, ``render SEED``,
    ``quit``."""
    import numpy as np

    mi, dr = harness.start_mitsuba("llvm_ad_rgb")
    reads = _count_attribute_reads()
    scene = mi.load_dict(scene_dict(mi, np, name, res, grid))

    def render(seed):
        return harness.render_times(mi, dr, scene, spp, seed)

    def fixed(_):
        return harness.fixed_cost(mi, dr, scene, mi.load_dict(sensor_dict(mi, 4)))

    def update(_):
        """Turn the tangents by 90 degrees about the normals via mi.traverse, re-render."""
        before = np.array(mi.render(scene, spp=spp, seed=7))
        params = mi.traverse(scene)
        key = next(k for k in params.keys() if k.endswith(".vertex_tangent"))
        tangent = np.array(params[key]).reshape(-1, 3)
        normal = np.array(params[key.replace("vertex_tangent", "vertex_normals")]).reshape(-1, 3)
        params[key] = mi.Float(np.cross(normal, tangent).ravel())
        params.update()
        dr.kernel_history_clear()
        with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
            after = np.array(mi.render(scene, spp=spp, seed=7))
            counts = harness.compiled_kernels(dr, dr.kernel_history())
        change = float(np.abs(after - before).mean() / np.abs(before).mean())
        return {**counts, "change": change, **reads}

    return harness.serve({"first": lambda _: render(0),
                          "render": lambda rest: render(int(rest[0])), "fixed": fixed,
                          "reads": lambda _: dict(reads), "update": update})


def _count_attribute_reads() -> dict:
    """Count (in this worker) how often the plugin traces each direct attribute read, and
    time the face tables it builds: ``{"table": n, "gathers": n, "build_ms": [..]}``."""
    import time

    from mi_normalmap.plugins import mesh_attributes

    reads = {"table": 0, "gathers": 0, "build_ms": []}

    def counted(key, fn):
        def wrapped(*args, **kwargs):
            reads[key] += 1
            return fn(*args, **kwargs)
        return wrapped

    def timed(fn):
        def wrapped(*args, **kwargs):
            t0 = time.perf_counter()
            out = fn(*args, **kwargs)
            reads["build_ms"].append(1e3 * (time.perf_counter() - t0))
            return out
        return wrapped

    mesh_attributes.interpolate_face_table = counted(
        "table", mesh_attributes.interpolate_face_table)
    mesh_attributes.interpolate_vertex_attributes = counted(
        "gathers", mesh_attributes.interpolate_vertex_attributes)
    mesh_attributes._build_face_table = timed(mesh_attributes._build_face_table)
    return reads


def main(argv=None) -> int:
    args = _parse(argv)
    if args.worker:
        return _worker(args.worker, args.res, args.spp, args.grid)
    load_before = os.getloadavg()[0]
    names = list(CONFIGURATIONS)
    options = ["--res", str(args.res), "--spp", str(args.spp), "--grid", str(args.grid)]
    cpu, trace = {}, {}
    with harness.workers(__file__, names, options) as started:
        first, times = harness.interleaved(started, args.rounds, cpu=cpu, trace=trace)
        fixed = {name: w.ask("fixed") for name, w in started.items()}
        reads = started[AUTO].ask("reads")
        update = started[AUTO].ask("update")

    print(f"llvm_ad_rgb, {args.res}x{args.res}, {args.spp} spp, direct integrator, point light "
          f"+ constant environment, nested roughplastic; mesh: {2 * args.grid ** 2} triangles; "
          f"{args.rounds} rounds of interleaved renders (shuffled order, same seeds), one "
          f"process per configuration")
    print(harness.machine_line(load_before))
    print(harness.time_header(36, cpu=True) + f"{'fixed CPU [ms]':>16}")
    for name in names:
        print(harness.time_row(name, times[name], first[name]["seconds"], 36, cpu=cpu[name],
                               trace=trace[name]) + f"{1e3 * fixed[name]['cpu']:>16.2f}")
    print()
    print(harness.ratio_header(58))
    for a, b, target in RATIOS:
        print(harness.ratio_row(f"{a} / {b}", times, cpu, a, b, target, 58))
    print()
    print("per-sample cost: CPU time minus the fixed per-render CPU cost (4 x 4 film, 1 spp)")
    per_sample = {name: [c - fixed[name]["cpu"] for c in cpu[name]] for name in names}
    for a, b, target in RATIOS:
        print(f"{a + ' / ' + b:<58}{harness.format_ci(harness.ratio_ci(per_sample, a, b)):>26}"
              f"{target:>9}")
    print()
    builds = ", ".join(f"{ms:.1f}" for ms in reads["build_ms"]) or "none"
    print(f"{AUTO}: attribute reads traced over all renders: face table {reads['table']}, "
          f"vertex gathers {reads['gathers']}; face tables built [ms]: {builds}")
    print(f"  re-render after turning vertex_tangent by 90 degrees via mi.traverse: JIT kernels "
          f"compiled / from disk cache / in-memory hits {update['compiled']} / "
          f"{update['disk']} / {update['hits']} (expected 0 compiled), mean image change "
          f"{100 * update['change']:.1f} % (expected > 0), tables built since: "
          f"{len(update['build_ms']) - len(reads['build_ms'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
