"""High-poly geometry vs a normal-mapped quad: image error against render time and memory.

Usage::

    .venv/bin/python benchmarks/highpoly_vs_normalmap.py [--quick] [--variant llvm_ad_rgb]
                                                        [--out DIR] [--res 256] [--spp 64]

The chapter closes with Cignoni et al.'s comparison: a normal map baked from a detailed
model makes a coarse one look almost as detailed for a fraction of the geometry. Here:

* the surface: :meth:`mi_normalmap.bake.HeightField.bumps` (48 Gaussian bumps and dents,
  up to 3 cm on a 2 m square, slopes up to 26 degrees);
* **reference**: the surface as a ``--ref``-cell-per-side displaced grid (default 2000: 8 M
  triangles; not a power of two, so that no texel centre of a power-of-two map falls on one of
  its vertices and the bake below really interpolates), rendered at the same spp and seed as
  every candidate (same sample positions, so the Monte Carlo noise largely cancels in the
  differences);
* **high-poly** candidates: grids of ``--levels`` cells per side;
* **normal-map** candidates: the two-triangle quad (at the surface's mean height) with an
  8-bit OpenGL normal map of ``--maps`` texels per side, **baked by ray casting** against the
  reference mesh in Mitsuba (:func:`mi_normalmap.bake.bake_raycast`), inside our
  ``tangentnormalmap``; the bake is checked against the analytic gradient normals (columns
  ``bake_mean_deg``, ``bake_max_deg``);
* the flat quad without a map (what the normal map starts from); the reference grid
  *flattened* onto the quad's plane but keeping its exact normals (``flattened``: in the fair
  view the best any normal map can do, so its error is the price of the missing geometry,
  i.e. parallax; in the grazing view normals facing away from the camera make it a rough
  guide only); and the Monte Carlo noise of one render (``noise``: the reference against
  itself rendered with another seed; the candidates share the reference's sample positions,
  so their errors can fall below it).

Both views of :data:`mi_normalmap.bake.VIEWS`: ``fair`` (near the normal, high light: no
silhouette, no shadows) and ``grazing`` (low camera, low light: silhouette, parallax, shadows).

Columns: ``rel_rmse`` = RMS(image - reference) / RMS(reference) over the film; ``render_s`` =
the fastest of ``--repeats`` timed renders after a warm-up (``dr.sync_thread()`` around each;
kernels cached); ``load_s`` = ``mi.load_dict`` (builds the acceleration structure);
``counted_mb`` = mesh buffers (float32 positions, normals, UVs, uint32 faces) + texture texels
as Mitsuba holds an 8-bit PNG (uint8, 3 per texel); ``rss_mb`` = measured growth of the
resident memory of a fresh process while it builds and loads the scene (mesh and texture
buffers, Mitsuba's copies, Embree's acceleration structure), one process per configuration
(noisy below ~1 MB).

Writes ``OUT/highpoly_vs_normalmap.csv``, the chart ``OUT/highpoly_vs_normalmap.png``
(matplotlib, Agg) and ``OUT/highpoly_vs_normalmap_renders.png`` (reference, normal map near
256^2, grid near 32^2 and flat quad in both views), and prints the table. ``--quick``: a small
run (levels 8 32 128, maps 64 256, reference 500, 128 px, 16 spp) that checks the machinery
in well under a minute, written to ``out/`` unless ``--out`` says otherwise.
"""
from __future__ import annotations

import argparse
import csv
import gc
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent

FULL = dict(levels=(8, 16, 32, 64, 128, 256, 512), maps=(64, 128, 256, 512, 1024), ref=2000,
            res=256, spp=64, repeats=5)
QUICK = dict(levels=(8, 32, 128), maps=(64, 256), ref=500, res=128, spp=16, repeats=1)

COLUMNS = ("view", "kind", "size", "triangles", "counted_mb", "rss_mb", "load_s", "render_s",
           "rel_rmse", "bake_mean_deg", "bake_max_deg")


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small, fast run")
    ap.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (llvm_ad_rgb)")
    ap.add_argument("--out", default=None,
                    help="folder for CSV + PNGs (default docs/img; with --quick: out/)")
    ap.add_argument("--levels", type=int, nargs="+", help="grid cells per side")
    ap.add_argument("--maps", type=int, nargs="+", help="normal-map texels per side")
    ap.add_argument("--ref", type=int, help="reference grid cells per side")
    ap.add_argument("--res", type=int, help="film width = height")
    ap.add_argument("--spp", type=int, help="samples per pixel")
    ap.add_argument("--repeats", type=int, help="timed renders per configuration")
    ap.add_argument("--memory-worker", nargs="+", metavar="FILE", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    base = QUICK if args.quick else FULL
    for key, value in base.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.out is None:        # a quick run never replaces the charts in the docs
        args.out = str(Path("out") if args.quick else REPO / "docs" / "img")
    return args


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _memory_worker(args) -> int:
    """In a fresh process: resident-memory growth of building and loading one scene."""
    import drjit as dr
    import mitsuba as mi

    import mi_normalmap
    from mi_normalmap import bake
    from mi_normalmap.meshes import read_npz

    mi_normalmap.set_variant(args.variant)
    mi_normalmap.register()
    mesh = read_npz(args.memory_worker[0])
    normal_map = np.load(args.memory_worker[1]) if len(args.memory_worker) > 1 else None
    view = bake.VIEWS["fair"]
    # Warm up everything that is not the scene itself (plugin classes, a tiny scene).
    warm = mi.load_dict(bake.comparison_scene(bake.quad_mesh(), view, width=2, height=2,
                                              normal_map=None if normal_map is None
                                              else np.zeros((2, 2, 3), np.uint8)))
    del warm
    gc.collect()
    dr.sync_thread()
    rss0 = _rss_bytes()
    scene = mi.load_dict(bake.comparison_scene(mesh, view, normal_map=normal_map,
                                               width=2, height=2))
    dr.sync_thread()
    print(_rss_bytes() - rss0)
    del scene
    return 0


def measure_rss(args, mesh, normal_map=None) -> int:
    """:func:`_memory_worker` in a subprocess; the mesh (and map) travel through files."""
    import subprocess
    import tempfile

    from mi_normalmap.meshes import write_npz

    with tempfile.TemporaryDirectory() as tmp:
        files = [write_npz(Path(tmp) / "mesh.npz", mesh)]
        if normal_map is not None:
            files.append(Path(tmp) / "map.npy")
            np.save(files[-1], normal_map)
        out = subprocess.run([sys.executable, __file__, "--variant", args.variant,
                              "--memory-worker", *map(str, files)],
                             capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1])


class Bench:
    """Loads, times and scores scenes against the reference of one view."""

    def __init__(self, args, mi, dr, bake):
        self.args, self.mi, self.dr, self.bake = args, mi, dr, bake
        self.reference = None

    def _clean(self):
        gc.collect()
        self.dr.flush_malloc_cache()

    def run(self, mesh, view, normal_map=None, seed=0):
        """(image, load_s, render_s) of one configuration."""
        mi, dr, a = self.mi, self.dr, self.args
        self._clean()
        t0 = time.perf_counter()
        scene_dict = self.bake.comparison_scene(mesh, view, normal_map=normal_map,
                                                width=a.res, height=a.res, spp=a.spp, seed=seed)
        scene = mi.load_dict(scene_dict)
        dr.sync_thread()
        load_s = time.perf_counter() - t0
        image = np.asarray(mi.render(scene, seed=seed))          # warm-up: compiles kernels
        times = []
        for _ in range(a.repeats):
            dr.sync_thread()
            t0 = time.perf_counter()
            image = mi.render(scene, seed=seed)
            dr.eval(image)
            dr.sync_thread()
            times.append(time.perf_counter() - t0)
        image = np.asarray(image)
        del scene, scene_dict
        self._clean()
        return image, load_s, min(times)

    def error(self, image) -> float:
        ref = self.reference
        return float(np.sqrt(np.mean((image - ref) ** 2) / np.mean(ref ** 2)))


def main(argv=None) -> int:
    args = _parse(argv)
    if args.memory_worker:
        return _memory_worker(args)
    import drjit as dr
    import mitsuba as mi

    import mi_normalmap
    from mi_normalmap import bake, encoding
    from mi_normalmap.meshes import TriMesh

    mi_normalmap.set_variant(args.variant)
    mi_normalmap.register()
    field = bake.HeightField.bumps()
    print(f"variant {mi.variant()}; film {args.res}x{args.res}, {args.spp} spp; reference "
          f"grid {args.ref}^2 ({2 * args.ref ** 2:,} triangles)", flush=True)
    t0 = time.perf_counter()
    reference_mesh = bake.displaced_grid(field, args.ref)
    print(f"  reference mesh built in {time.perf_counter() - t0:.1f} s", flush=True)
    x, y = bake.texel_centres(64)
    z0 = float(field.height(x, y).mean())          # the quad sits at the mean height
    quad = bake.quad_mesh(z0)
    flattened = TriMesh(np.column_stack([reference_mesh.positions[:, :2],
                                         np.full(reference_mesh.vertex_count, z0)]),
                        reference_mesh.faces, reference_mesh.uvs, reference_mesh.normals)

    maps = {}
    for res in args.maps:
        t0 = time.perf_counter()
        baked = bake.bake_raycast(reference_mesh, res)
        angle = np.degrees(encoding.angle_between(baked.normals, bake.bake_analytic(field, res)))
        if baked.misses:
            print(f"  warning: {baked.misses} rays missed in the {res}^2 bake", file=sys.stderr)
        image = encoding.quantize(encoding.encode_normals(baked.normals, "opengl"), 8)
        maps[res] = (image, float(angle.mean()), float(angle.max()))
        print(f"  baked {res}^2 by ray casting in {time.perf_counter() - t0:.1f} s: "
              f"vs analytic mean {angle.mean():.4f} deg, max {angle.max():.3f} deg", flush=True)

    configs = [("reference", args.ref, reference_mesh, None), ("flat", 1, quad, None),
               ("flattened", args.ref, flattened, None)]
    configs += [("highpoly", n, bake.displaced_grid(field, n), None) for n in args.levels]
    configs += [("normalmap", r, quad, maps[r][0]) for r in args.maps]
    print("  measuring scene memory (one process per configuration)", flush=True)
    rss = {(kind, size): measure_rss(args, mesh, nmap) for kind, size, mesh, nmap in configs}

    rows = []
    pictures, labels = [], []
    shown = {("reference", args.ref), ("flat", 1), ("highpoly", min(args.levels, key=lambda n:
             abs(n - 32))), ("normalmap", min(args.maps, key=lambda r: abs(r - 256)))}
    bench = Bench(args, mi, dr, bake)
    for view in bake.VIEWS.values():
        for kind, size, mesh, nmap in configs:
            if kind == "reference":
                img, load_s, render_s = bench.run(mesh, view)
                bench.reference = img
            else:
                img, load_s, render_s = bench.run(mesh, view, normal_map=nmap)
            if (kind, size) in shown:
                pictures.append(img)
                labels.append(f"{view.name}: {kind} {size}" if kind != "flat"
                              else f"{view.name}: flat quad")
            counted = bake.mesh_bytes(mesh) + (0 if nmap is None else nmap.size)
            bake_mean, bake_max = maps[size][1:] if kind == "normalmap" else ("", "")
            rows.append(dict(view=view.name, kind=kind, size=size, triangles=mesh.face_count,
                             counted_mb=counted / 1e6, rss_mb=rss[kind, size] / 1e6,
                             load_s=load_s, render_s=render_s, rel_rmse=bench.error(img),
                             bake_mean_deg=bake_mean, bake_max_deg=bake_max))
            if kind == "reference":
                noise = bench.run(mesh, view, seed=1)[0]
                rows.append(dict(rows[-1], kind="noise", rel_rmse=bench.error(noise)))
            r = rows[-1]
            print(f"  {view.name:8s} {r['kind']:10s} {size:5d}  err {r['rel_rmse']:.4f}  "
                  f"{r['counted_mb']:9.3f} MB counted  {r['rss_mb']:9.1f} MB rss  "
                  f"load {load_s:6.2f} s  render {render_s:6.3f} s", flush=True)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _write_csv(out / "highpoly_vs_normalmap.csv", rows)
    _print_table(rows)
    _chart(out / "highpoly_vs_normalmap.png", rows, args, mi.variant())
    from mi_normalmap import exr

    per_view = len(shown)
    strips = [exr.side_by_side(pictures[i:i + per_view], labels=labels[i:i + per_view])
              for i in range(0, len(pictures), per_view)]
    gap = np.zeros((4,) + strips[0].shape[1:], strips[0].dtype)
    exr.write_png(out / "highpoly_vs_normalmap_renders.png",
                  np.concatenate([x for strip in strips for x in (strip, gap)][:-1]))
    print(f"wrote {out / 'highpoly_vs_normalmap.csv'}, {out / 'highpoly_vs_normalmap.png'} and "
          f"{out / 'highpoly_vs_normalmap_renders.png'}")
    return 0


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def _write_csv(path: Path, rows) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r[k]) for k in COLUMNS})


def _print_table(rows) -> None:
    head = (f"{'view':8s} {'kind':10s} {'size':>5s} {'triangles':>10s} {'counted MB':>11s} "
            f"{'rss MB':>8s} {'load s':>7s} {'render s':>9s} {'rel RMSE':>9s} "
            f"{'bake deg mean/max':>18s}")
    print("\n" + head + "\n" + "-" * len(head))
    for r in rows:
        bake = (f"{r['bake_mean_deg']:.5f}/{r['bake_max_deg']:.4f}"
                if r["bake_mean_deg"] != "" else "")
        print(f"{r['view']:8s} {r['kind']:10s} {r['size']:5d} {r['triangles']:10d} "
              f"{r['counted_mb']:11.3f} {r['rss_mb']:8.1f} {r['load_s']:7.2f} "
              f"{r['render_s']:9.3f} {r['rel_rmse']:9.4f} {bake:>18s}")


def _chart(path: Path, rows, args, variant: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views = list(dict.fromkeys(r["view"] for r in rows))
    fig, axes = plt.subplots(len(views), 2, figsize=(11, 4.2 * len(views)), squeeze=False)
    styles = {"highpoly": dict(marker="o", color="tab:blue", label="high-poly grid (cells/side)"),
              "normalmap": dict(marker="s", color="tab:red",
                                label="2-triangle quad + baked normal map (texels/side)")}
    for i, view in enumerate(views):
        sub = [r for r in rows if r["view"] == view]
        flat = next(r for r in sub if r["kind"] == "flat")
        flattened = next(r for r in sub if r["kind"] == "flattened")
        noise = next(r for r in sub if r["kind"] == "noise")
        for j, (xkey, xlabel) in enumerate((("counted_mb", "memory: mesh + texture (MB)"),
                                            ("render_s", "render time (s)"))):
            ax = axes[i][j]
            for kind, style in styles.items():
                pts = [r for r in sub if r["kind"] == kind]
                xs = [max(r[xkey], 1e-6) for r in pts]
                ys = [r["rel_rmse"] for r in pts]
                ax.plot(xs, ys, **style)
                for r, xv, yv in zip(pts, xs, ys):
                    ax.annotate(str(r["size"]), (xv, yv), textcoords="offset points",
                                xytext=(4, 4), fontsize=7, color=style["color"])
            ax.axhline(flat["rel_rmse"], color="grey", ls="--", lw=1,
                       label="flat quad, no map")
            ax.axhline(flattened["rel_rmse"], color="tab:red", ls="--", lw=1, alpha=0.6,
                       label="reference normals on flat geometry")
            ax.axhline(max(noise["rel_rmse"], 1e-6), color="black", ls=":", lw=1,
                       label="Monte Carlo noise (reference vs another seed)")
            if xkey == "counted_mb":
                ax.set_xscale("log")
            else:
                ax.set_xlim(left=0)
            ax.set_yscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel("relative RMSE vs reference")
            ax.set_title(f"{view}: {xlabel.split(':')[0].split(' (')[0]}")
            ax.grid(True, which="both", alpha=0.3)
            if i == 0 and j == 0:
                ax.legend(fontsize=7, loc="lower left")
    fig.suptitle(f"High-poly vs normal map (reference: {args.ref}^2 grid; "
                 f"{args.res}x{args.res}, {args.spp} spp, {variant})",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
