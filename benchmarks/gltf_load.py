"""How long ``mi.load_dict(mi_normalmap.load_gltf(path))`` takes on a 1M-triangle GLB.

Usage::

    .venv/bin/python benchmarks/gltf_load.py               # 1,001,112 triangles, 3 rounds
    .venv/bin/python benchmarks/gltf_load.py --quick       # 20k triangles (seconds)
    .venv/bin/python benchmarks/gltf_load.py --repeats 5

The asset: a wavy 708 x 707-quad sheet (1,001,112 triangles, 502,359 vertices) whose right half
re-uses the left half's UVs mirrored, with NORMAL, TEXCOORD_0, uint32 indices and a material
with a 256 x 256 PNG normal texture, written twice with pygltflib: with ``TANGENT`` (our
MikkTSpace, split per vertex; 508k vertices) and without it. Targets: <= 1 s with TANGENT,
<= 1.5 s without (MikkTSpace computed), on 2 cores.

What is printed:

* **floor**: Mitsuba's own C++ ``ply`` plugin loading the same mesh (with its tangent
  attributes) into a scene, cold: what any loader pays for Mitsuba's scene build.
* **cold** (the headline, per file): each run is a fresh Python process with an empty Dr.Jit
  kernel cache (``DRJIT_CACHE_DIR`` a new temporary folder) that imports mitsuba, sets
  ``llvm_ad_rgb`` and registers our plugins (*setup*, reported apart), then times the call a
  user writes: ``mi.load_dict(mn.load_gltf(path))`` + ``dr.sync_thread()``, with everything
  that first call imports (pygltflib, our assets modules, Numba without TANGENT; our
  bytecode is compiled first, as an installed package's is). Median and
  min over ``--repeats`` rounds; a round runs floor, with and without TANGENT one after the
  other, so that the ratios to the floor come from the same minute. Wall time and the
  process's CPU time (all threads) are printed: on a shared machine CPU time moves less.
* **warm**: the same call again in that process (file in the page cache, kernels compiled,
  without TANGENT the MikkTSpace topology cached).
* **stages** (a further fresh process per file, cold): the imports, then the stages that
  ``load_gltf`` records (:func:`mi_normalmap._util.stage`): ``read`` (``read_gltf``: GLB
  chunks, pygltflib's JSON mapping, accessor views and checks), ``tangents``
  (``corner_tangents``, MikkTSpace, only without TANGENT), ``split`` (``split_vertices``),
  ``material`` (the PNG decoded, the BSDF instantiated), ``mesh`` (``to_mitsuba``), the rest
  of ``load_gltf`` (``TriMesh`` checks, signs, framing), then ``mi.load_dict`` (Mitsuba's
  scene build: the acceleration structure).

* **kernels on Numba's JIT** (``--no-jit`` drops it): the file without TANGENT once more with
  ``MI_NORMALMAP_AOT=0``, i.e. the compiled kernels on Numba's JIT (import, compiler start,
  cache loads in the call) instead of the extensions ``make setup`` builds ahead of time; and
  the **fixed start** alone: a fresh process's first topology, sum plan and split of a
  2-face quad, both ways (see docs/tangents.md).

The machine's load average is printed beside the figures: these machines are shared.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
JIT_ROW = "without TANGENT, kernels on Numba's JIT"

CHILD = r"""
import json, os, sys, time
t0 = time.perf_counter()
import numpy as np
import drjit as dr
import mitsuba as mi
import mi_normalmap as mn
mn.set_variant("llvm_ad_rgb"); mn.register()
setup = time.perf_counter() - t0
path, mode = sys.argv[1], sys.argv[2]
out = {"setup": setup}
W, C = time.perf_counter, time.process_time
if mode == "call":
    for key in ("cold", "warm"):
        t, c = W(), C()
        d = mn.load_gltf(path)
        dr.sync_thread()
        t1 = W()
        scene = mi.load_dict(d)
        dr.sync_thread()
        out[key], out[key + "_cpu"], out[key + "_dict"] = W() - t, C() - c, t1 - t
        del scene, d
elif mode == "ply":
    for key in ("cold", "warm"):
        t, c = W(), C()
        scene = mi.load_dict({"type": "scene", "s": {"type": "ply", "filename": path}})
        dr.sync_thread()
        out[key], out[key + "_cpu"] = W() - t, C() - c
        del scene
elif mode == "start":         # the compiled kernels' fixed start: first use on a 2-face quad
    t = W()
    from mi_normalmap.meshes import TriMesh, split_vertices
    from mi_normalmap.tangents import topology as TT
    P = np.float32([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    F = np.int32([[0, 1, 2], [0, 2, 3]])
    N = np.tile(np.float32([0, 0, 1]), (4, 1))
    topo = TT.build_topology(P, P[:, :2].copy(), F, N, impl="numba")
    TT.sum_plan(topo, impl="numba")
    split_vertices(TriMesh(P, F, P[:, :2], N), np.tile(np.float32([1, 0, 0, 1]), (2, 3, 1)))
    out["start"] = W() - t
else:
    from mi_normalmap._util import recording
    t = W(); import pygltflib; out["import pygltflib"] = W() - t
    t = W(); import mi_normalmap.assets.gltf; out["import assets.gltf (ours)"] = W() - t
    t = W()
    with recording() as times:
        d = mn.load_gltf(path)
        dr.sync_thread()
    total = W() - t
    out.update(times)
    out["rest of load_gltf"] = total - sum(times.values())
    t = W(); scene = mi.load_dict(d); dr.sync_thread(); out["mi.load_dict"] = W() - t
from mi_normalmap import _aot
out["kernels"] = ",".join(_aot.status(m) for m in _aot.KERNEL_MODULES)
out["numba imported"] = "numba" in sys.modules
out["load"] = os.getloadavg()[0]
print("RESULT " + json.dumps(out))
"""


def make_sheet(nx: int, ny: int):
    """Positions, normals, UVs (right half mirrored), faces of a wavy sheet."""
    x, y = np.meshgrid(np.linspace(0, 2, nx + 1), np.linspace(0, 1, ny + 1))
    z = 0.05 * np.sin(9 * x) * np.cos(7 * y)
    dzdx = 0.45 * np.cos(9 * x) * np.cos(7 * y)
    dzdy = -0.35 * np.sin(9 * x) * np.sin(7 * y)
    n = np.stack([-dzdx, -dzdy, np.ones_like(x)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    u = np.where(x <= 1, x, 2 - x)
    idx = np.arange((nx + 1) * (ny + 1), dtype=np.uint32).reshape(ny + 1, nx + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([a, c, d], -1).reshape(-1, 3)])
    return (np.stack([x, y, z], -1).reshape(-1, 3).astype(np.float32),
            n.reshape(-1, 3).astype(np.float32),
            np.stack([u, 1 - y], -1).reshape(-1, 2).astype(np.float32), faces)


def write_glb(path: Path, P, N, UV, F, T, png: bytes) -> None:
    import pygltflib as G

    chunks, views, accessors = [], [], []
    off = 0

    def add(raw: bytes, ctype=None, count=None, kind=None, **kw):
        nonlocal off
        views.append(G.BufferView(buffer=0, byteOffset=off, byteLength=len(raw)))
        chunks.append(raw + b"\0" * (-len(raw) % 4))
        off += len(chunks[-1])
        if ctype is not None:
            accessors.append(G.Accessor(bufferView=len(views) - 1, componentType=ctype,
                                        count=count, type=kind, **kw))
            return len(accessors) - 1
        return len(views) - 1

    attrs = {"POSITION": add(P.tobytes(), G.FLOAT, len(P), G.VEC3, min=P.min(0).tolist(),
                             max=P.max(0).tolist()),
             "NORMAL": add(N.tobytes(), G.FLOAT, len(N), G.VEC3),
             "TEXCOORD_0": add(UV.tobytes(), G.FLOAT, len(UV), G.VEC2)}
    if T is not None:
        attrs["TANGENT"] = add(T.tobytes(), G.FLOAT, len(T), G.VEC4)
    indices = add(F.astype(np.uint32).tobytes(), G.UNSIGNED_INT, F.size, G.SCALAR)
    image = add(png)
    gltf = G.GLTF2(asset=G.Asset(version="2.0"), scene=0, scenes=[G.Scene(nodes=[0])],
                   nodes=[G.Node(mesh=0, name="sheet")],
                   meshes=[G.Mesh(primitives=[G.Primitive(attributes=G.Attributes(**attrs),
                                                          indices=indices, material=0)])],
                   materials=[G.Material(normalTexture=G.NormalMaterialTexture(index=0),
                                         pbrMetallicRoughness=G.PbrMetallicRoughness(
                                             metallicFactor=0.0))],
                   textures=[G.Texture(source=0)],
                   images=[G.Image(bufferView=image, mimeType="image/png")],
                   accessors=accessors, bufferViews=views, buffers=[G.Buffer(byteLength=off)])
    gltf.set_binary_blob(b"".join(chunks))
    gltf.save_binary(str(path))


def make_assets(folder: Path, nx: int, ny: int) -> dict[str, Path]:
    import io

    from PIL import Image

    sys.path.insert(0, str(ROOT))
    from mi_normalmap.meshes import TriMesh, split_vertices
    from mi_normalmap.tangents import corner_tangents

    P, N, UV, F = make_sheet(nx, ny)
    r = np.linspace(0, 1, 256)
    rgb = np.stack(np.broadcast_arrays(0.5 + 0.3 * np.sin(20 * r)[None, :],
                                       0.5 + 0.3 * np.cos(15 * r)[:, None],
                                       np.full((256, 256), 0.9)), -1)
    buf = io.BytesIO()
    Image.fromarray((rgb * 255).astype(np.uint8)).save(buf, format="PNG")
    png = buf.getvalue()
    mesh = TriMesh(P, F, UV, N)
    split, t, w = split_vertices(mesh, corner_tangents(P, UV, F, N))
    T = np.concatenate([t, -w[:, None]], 1).astype(np.float32)       # glTF w = -tsign
    from mi_normalmap.meshes import write_ply

    write_ply(folder / "sheet.ply", split, t, w)      # Mitsuba's own loader, for the floor
    out = {"with TANGENT": folder / "sheet_tangent.glb",
           "without TANGENT": folder / "sheet_notangent.glb"}
    write_glb(out["with TANGENT"], split.positions, split.normals, split.uvs, split.faces, T,
              png)
    write_glb(out["without TANGENT"], P, N, UV, F, None, png)
    return out


def child(path: Path, mode: str, jit: bool = False) -> dict:
    """``jit``: the kernels on Numba's JIT (``MI_NORMALMAP_AOT=0``), not built ahead of time."""
    with tempfile.TemporaryDirectory(prefix="drjit_cache_") as cache:
        env = dict(os.environ, DRJIT_CACHE_DIR=cache, PYTHONPATH=str(ROOT))
        env.pop("MI_NORMALMAP_AOT", None)
        if jit:
            env["MI_NORMALMAP_AOT"] = "0"
        proc = subprocess.run([sys.executable, "-c", CHILD, str(path), mode], env=env,
                              capture_output=True, text=True, check=False)
    line = next((s for s in proc.stdout.splitlines() if s.startswith("RESULT ")), None)
    if proc.returncode != 0 or line is None:
        raise SystemExit(f"child failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    return json.loads(line[7:])


def _med(runs, key):
    return statistics.median(r[key] for r in runs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="100 x 100 quads instead of 708 x 707")
    ap.add_argument("--repeats", type=int, default=3, help="cold rounds (default 3)")
    ap.add_argument("--no-jit", action="store_true",
                    help="skip the row with the kernels on Numba's JIT (MI_NORMALMAP_AOT=0)")
    args = ap.parse_args(argv)
    nx, ny = (100, 100) if args.quick else (708, 707)
    targets = {"with TANGENT": 1.0, "without TANGENT": 1.5, JIT_ROW: 1.5}
    # An installed package has its bytecode compiled (pip does it at install), and so do
    # mitsuba and pygltflib here; this environment sets PYTHONDONTWRITEBYTECODE=1, so without
    # this every fresh process would compile our modules from source inside the timed call.
    import compileall

    compileall.compile_dir(str(ROOT / "mi_normalmap"), quiet=1)
    with tempfile.TemporaryDirectory(prefix="gltf_bench_") as tmp:
        files = make_assets(Path(tmp), nx, ny)
        if not args.no_jit:                          # the same file, kernels on the JIT
            files[JIT_ROW] = files["without TANGENT"]
        print(f"asset: {2 * nx * ny:,} triangles; cores: {os.cpu_count()}; "
              f"load average before: {os.getloadavg()[0]:.2f}; mi_normalmap bytecode "
              f"compiled beforehand (as installed)")
        runs: dict[str, list] = {"floor": [], **{name: [] for name in files}}
        starts: dict[str, list] = {"ahead of time": [], "Numba's JIT": []}
        for _ in range(args.repeats):                  # interleaved: ratios from one minute
            runs["floor"].append(child(Path(tmp) / "sheet.ply", "ply"))
            if not args.no_jit:
                for key in starts:
                    starts[key].append(child(Path(tmp) / "sheet.ply", "start",
                                             jit=key != "ahead of time"))
            for name, path in files.items():
                runs[name].append(child(path, "call", jit=name == JIT_ROW))
        ply = runs["floor"]
        floor = _med(ply, "cold")
        print(f"\nfloor: Mitsuba's own ply plugin, the same mesh (with tangent attributes) "
              f"into a scene, cold:\n  median {floor:.3f} s wall ({_med(ply, 'cold_cpu'):.3f} s "
              f"CPU), min {min(r['cold'] for r in ply):.3f} s; warm {_med(ply, 'warm'):.3f} s "
              f"(mostly the BVH build)")
        verdicts = []
        for name, path in files.items():
            rs = runs[name]
            med = _med(rs, "cold")
            verdict = "MET" if med <= targets[name] else "NOT met"
            verdicts.append(f"{name}: cold median {med:.3f} s vs target {targets[name]:.1f} s "
                            f"-> {verdict} ({med / floor:.2f}x the floor)")
            print(f"\n{name} ({path.stat().st_size / 2**20:.1f} MiB GLB):")
            print(f"  cold  mi.load_dict(load_gltf(path)): median {med:.3f} s wall "
                  f"({_med(rs, 'cold_cpu'):.3f} s CPU), min {min(r['cold'] for r in rs):.3f} s "
                  f"over {len(rs)} fresh processes; {med / floor:.2f}x the floor")
            print(f"        of which load_gltf (to the dict): median {_med(rs, 'cold_dict'):.3f} s")
            print(f"  warm  same call again in-process:     median {_med(rs, 'warm'):.3f} s wall "
                  f"({_med(rs, 'warm_cpu'):.3f} s CPU), min {min(r['warm'] for r in rs):.3f} s "
                  f"(load_gltf: {_med(rs, 'warm_dict'):.3f} s)")
            print(f"  setup (import mitsuba, set_variant, register; not in the above): median "
                  f"{_med(rs, 'setup'):.3f} s")
            stages = child(path, "stages", jit=name == JIT_ROW)
            print(f"  kernels (topology, split, OBJ scan): {rs[0]['kernels']}; Numba imported: "
                  f"{rs[0]['numba imported']}")
            print("  stages (one fresh process, cold, wall):")
            for key, value in stages.items():
                if key not in ("setup", "load", "kernels", "numba imported", "start"):
                    print(f"    {key:<28s} {value:7.3f} s")
        if starts["ahead of time"]:
            print("\nfixed start of the compiled kernels in a fresh process (after set-up): "
                  "first topology + sum plan + split_vertices on a 2-face quad, median:")
            for key, rs in starts.items():
                print(f"  kernels {key + ':':<15s} {_med(rs, 'start'):.3f} s "
                      f"(kernels {rs[0]['kernels']}; Numba imported: {rs[0]['numba imported']})")
        if JIT_ROW in runs:
            a, j = _med(runs["without TANGENT"], "cold"), _med(runs[JIT_ROW], "cold")
            print(f"\nwithout TANGENT, kernels built ahead of time vs on Numba's JIT: cold "
                  f"median {a:.3f} vs {j:.3f} s: {j - a:+.3f} s saved, {j / a:.2f}x")
        print("\ntargets (cold median, 2 cores):")
        for line in verdicts:
            print("  " + line)
        loads = [r["load"] for rs in runs.values() for r in rs]
        print(f"\nload average: during {min(loads):.2f}..{max(loads):.2f}, after "
              f"{os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
