"""Where the wall time of ``mi-normalmap tangents`` and ``convert`` goes on a 1M-triangle mesh.

Usage::

    .venv/bin/python benchmarks/tangents_cli.py            # 1M-triangle torus (1000 x 500)
    .venv/bin/python benchmarks/tangents_cli.py --quick    # 10k triangles
    .venv/bin/python benchmarks/tangents_cli.py --repeats 3
    .venv/bin/python benchmarks/tangents_cli.py --split-only   # split_vertices, in-process

The torus of ``benchmarks/tangents.py`` (seam-duplicated vertices, analytic normals) is
written once as an OBJ (``v``/``vt``/``vn``, ``f a/a/a``, ``%.9g``, with an MTL whose
material has a normal map, so that ``convert`` computes tangents) and as a binary PLY, into
a cache folder (``--cache``, default ``/tmp/mi_normalmap_bench``). Each command then runs in a
new process, as a user runs it, ``--repeats`` times (median), with ``--timings``:

* ``tangents torus.obj -o out.ply`` and ``tangents torus.ply -o out.ply``;
* ``convert torus.obj -o scene.xml``.

Printed per command: the whole command's wall time (process start to exit), and the stages
it reports: *parse* (reading the mesh; OBJ: the MTL too), *tangents* (``corner_tangents``,
MikkTSpace topology included), *split* (``split_vertices``; ``convert``: the parts' compact
meshes too), *write* (PLY / XML), *other* (within the command: argument checks, the rest)
and *startup* (the rest of the wall time: Python, imports of numpy / Dr.Jit, argument
parsing). The first stage that runs compiled code (OBJ: parse, PLY: tangents) also pays
Numba's start (its import and the load of the cached kernels). Target: the whole command <=
2x the tangent time, i.e. parsing must not dominate.

Then, where the start-up goes (one more process per command, ``python -X importtime``):
the import time by top-level package (self times summed), and, in a separate process,
Numba's start: ``import numba`` and the first call of a cached kernel (its compiler
context and the cache load), which the command pays in its first compiled stage. Last,
``split_vertices`` in-process, compiled against the numpy version it replaced (kept as the
reference), with a check that both give identical arrays.
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import tangents as bench  # noqa: E402  (the torus)

ROOT = Path(__file__).resolve().parents[1]
CLI = "import sys; from mi_normalmap.cli import main; sys.exit(main(sys.argv[1:]))"


def _write_obj(path: Path, P, UV, N, F) -> None:
    """OBJ as exporters write it: ``%.9g`` numbers, ``f a/a/a`` corners, one material."""
    def rows(prefix, a):
        return "\n".join(prefix + " ".join(f"{x:.9g}" for x in r) for r in a.tolist())
    f = F.astype(np.int64) + 1
    faces = "\n".join(f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in f.tolist())
    text = "\n".join(["mtllib torus.mtl", rows("v ", P), rows("vt ", UV), rows("vn ", N),
                      "usemtl bumpy", faces, ""])
    path.write_text(text)
    (path.parent / "torus.mtl").write_text("newmtl bumpy\nKd 0.6 0.6 0.6\nmap_Bump normal.png\n")
    from PIL import Image

    Image.fromarray(np.full((16, 16, 3), (128, 128, 255), np.uint8)).save(path.parent /
                                                                         "normal.png")


def make_files(cache: Path, torus_size) -> tuple[Path, Path, int]:
    nu, nv = torus_size
    folder = cache / f"torus_{nu}x{nv}"
    folder.mkdir(parents=True, exist_ok=True)
    obj, ply = folder / "torus.obj", folder / "torus.ply"
    P, UV, F, N = bench.as_inputs(bench.torus(nu, nv))
    if not (obj.exists() and ply.exists()):
        print(f"writing {obj} and {ply} (once) ...", flush=True)
        _write_obj(obj, P, UV, N, F)
        from mi_normalmap import meshes

        meshes.write_ply(ply, meshes.TriMesh(P, F, UV, N))
    return obj, ply, len(F)


def run(args: list[str]) -> tuple[float, dict, str]:
    """Wall time of one CLI process and the stages its ``--timings`` line reports."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", CLI, *map(str, args), "--timings"],
                         capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, args))} failed:\n{res.stderr}")
    line = next(x for x in res.stdout.splitlines() if x.startswith("timings: "))
    body, total = line.removeprefix("timings: ").rsplit(" (total ", 1)
    stages = {p.split()[0]: float(p.split()[1]) for p in body.split(", ")}
    stages["command"] = float(total.split()[0])
    # CPU seconds of the process and its children (the backend probe), all threads
    stages["cpu"] = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    return wall, stages, res.stdout


def import_times(args: list[str]) -> dict[str, float]:
    """Seconds of import by top-level package (self times of ``-X importtime``) for one run
    of the command, and the process's wall time."""
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-X", "importtime", "-c", CLI, *map(str, args)],
                         capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, args))} failed:\n{res.stderr}")
    out: dict[str, float] = {}
    for line in res.stderr.splitlines():
        if not line.startswith("import time:") or "[us]" in line:
            continue
        self_us, _, name = line.removeprefix("import time:").split("|")
        root = name.strip().split(".")[0]
        out[root] = out.get(root, 0.0) + int(self_us) * 1e-6
    out["(wall)"] = wall
    return out


_NUMBA_START = """
import time
t0 = time.perf_counter()
import numpy as np
t1 = time.perf_counter()
import numba
t2 = time.perf_counter()
from mi_normalmap.meshes import TriMesh, split_vertices
t3 = time.perf_counter()
split_vertices(TriMesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], None, [[0, 0, 1]] * 3),
               np.r_[1.0, 0, 0, 1] * np.ones((1, 3, 4)))
t4 = time.perf_counter()
print(t1 - t0, t2 - t1, t4 - t3)
"""


def numba_start() -> tuple[float, float, float]:
    """(numpy import, ``import numba``, first call of a cached kernel) in a new process."""
    res = subprocess.run([sys.executable, "-c", _NUMBA_START], capture_output=True,
                         text=True, cwd=ROOT, check=True)
    return tuple(float(x) for x in res.stdout.split())


def split_speed(ply: Path, repeats: int) -> None:
    """``split_vertices`` in this process, compiled vs the numpy version it replaced (kept as
    the reference), interleaved, on the torus (MikkTSpace tangents: no vertex splits, the
    CLI's case) and on the torus with a random tangent per face (every corner its own
    vertex: the worst case). Checks that both give identical arrays."""
    from mi_normalmap import meshes
    from mi_normalmap.meshes import trimesh

    mesh = meshes.read_ply(ply)
    from mi_normalmap.tangents import corner_tangents

    corner = np.asarray(corner_tangents(
        mesh.positions, mesh.uvs, mesh.faces, mesh.normals, method="mikktspace"), np.float32)
    rng = np.random.default_rng(0)
    worst = np.ones_like(corner)
    worst[..., :3] = rng.normal(size=(corner.shape[0], 1, 3))
    print(f"\n== split_vertices in-process, {mesh.face_count:,} triangles, median of "
          f"{repeats} interleaved rounds (first compiled call excluded) ==")
    for label, ct in (("torus, MikkTSpace tangents (no split)", corner),
                      ("torus, one random tangent per face (all split)", worst)):
        new = meshes.split_vertices(mesh, ct, return_source=True)
        ref = trimesh._split_vertices_numpy(mesh, ct, return_source=True)
        same = all(np.array_equal(a, b) for a, b in
                   zip((new[0].positions, new[0].faces, new[0].uvs, new[0].normals, *new[1:]),
                       (ref[0].positions, ref[0].faces, ref[0].uvs, ref[0].normals, *ref[1:])))
        times = {"compiled": [], "numpy": []}
        for _ in range(repeats):
            for name, fn in (("compiled", meshes.split_vertices),
                             ("numpy", trimesh._split_vertices_numpy)):
                t0 = time.perf_counter()
                fn(mesh, ct)
                times[name].append(time.perf_counter() - t0)
        c, n = (statistics.median(times[k]) for k in ("compiled", "numpy"))
        print(f"{label:<48} compiled {c * 1e3:7.0f} ms   numpy {n * 1e3:7.0f} ms   "
              f"{n / c:5.1f}x   vertices {mesh.vertex_count:,} -> {new[0].vertex_count:,}"
              f"   identical: {same}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="10k triangles")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/mi_normalmap_bench"))
    ap.add_argument("--split-only", action="store_true",
                    help="only the in-process split_vertices comparison")
    args = ap.parse_args(argv)
    obj, ply, tris = make_files(args.cache, (100, 50) if args.quick else bench.FULL_TORUS)
    if args.split_only:
        split_speed(ply, args.repeats)
        return 0
    out = obj.parent / "out"
    out.mkdir(exist_ok=True)
    commands = {
        "tangents OBJ -> PLY": ["tangents", obj, "-o", out / "from_obj.ply"],
        "tangents PLY -> PLY": ["tangents", ply, "-o", out / "from_ply.ply"],
        "convert OBJ -> XML": ["convert", obj, "-o", out / "scene.xml"],
    }
    load = os.getloadavg()[0]
    run(commands["tangents PLY -> PLY"])          # warm: Numba and Dr.Jit caches on disk
    results = {name: [] for name in commands}
    for _ in range(args.repeats):                  # interleaved rounds
        for name, cmd in commands.items():
            results[name].append(run(cmd)[:2])
    print(f"\n== mi-normalmap on a {tris:,}-triangle torus ({obj.stat().st_size / 1e6:.0f} MB "
          f"OBJ, {ply.stat().st_size / 1e6:.0f} MB PLY), median of {args.repeats} runs, "
          f"one process each ==")
    keys = ["parse", "tangents", "split", "write", "other"]
    head = (f"{'command':<22} {'wall s':>7} " + " ".join(f"{k:>9}" for k in keys)
            + f" {'startup':>8} {'wall/tangents':>14} {'cpu s':>7}")
    print(head)
    print("-" * len(head))
    for name, runs in results.items():
        wall = statistics.median(w for w, _ in runs)
        med = {k: statistics.median(s.get(k, 0.0) for _, s in runs)
               for k in keys + ["command", "cpu"]}
        startup = wall - med["command"]
        ratio = wall / med["tangents"] if med["tangents"] else float("nan")
        print(f"{name:<22} {wall:>7.2f} " + " ".join(f"{med[k]:>9.3f}" for k in keys)
              + f" {startup:>8.2f} {ratio:>13.1f}x {med['cpu']:>7.2f}")
    print("stages in seconds (the command's --timings); startup = wall - the command's own "
          "time (interpreter, imports); cpu s = CPU time of the process and its children, "
          "all threads (less sensitive to a loaded machine than wall times)")
    print(f"target: whole command <= 2x the tangent time; load average {load:.2f} before / "
          f"{os.getloadavg()[0]:.2f} after, {os.cpu_count()} CPUs (shared machine)")

    print("\n== start-up: import seconds by top-level package (-X importtime self times, "
          "one run each) ==")
    roots = ["numpy", "drjit", "numba", "llvmlite", "mitsuba", "mi_normalmap"]
    imports = {name: import_times(cmd) for name, cmd in commands.items()}
    print(f"{'command':<22} " + " ".join(f"{r:>12}" for r in roots)
          + f" {'other':>8} {'all':>7}")
    for name, t in imports.items():
        total = sum(v for k, v in t.items() if k != "(wall)")
        other = total - sum(t.get(r, 0.0) for r in roots)
        print(f"{name:<22} " + " ".join(f"{t.get(r, 0.0):>12.3f}" for r in roots)
              + f" {other:>8.3f} {total:>7.3f}")
    starts = [numba_start() for _ in range(max(args.repeats, 1))]
    med = [statistics.median(x[i] for x in starts) for i in range(3)]
    print(f"Numba's start in a new process (median of {len(starts)}): import numpy "
          f"{med[0]:.3f} s, import numba {med[1]:.3f} s, first call of a cached kernel "
          f"(compiler context + cache load) {med[2]:.3f} s")
    print("(mitsuba is imported only when a variant is asked for: convert --variant, "
          "$MI_NORMALMAP_VARIANT)")
    split_speed(ply, args.repeats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
