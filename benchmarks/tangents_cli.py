"""Where the wall time of ``mi-normalmap tangents`` and ``convert`` goes on a 1M-triangle mesh.

Usage::

    .venv/bin/python benchmarks/tangents_cli.py            # 1M-triangle torus (1000 x 500)
    .venv/bin/python benchmarks/tangents_cli.py --quick    # 10k triangles
    .venv/bin/python benchmarks/tangents_cli.py --repeats 3
    .venv/bin/python benchmarks/tangents_cli.py --split-only   # split_vertices, in-process
    .venv/bin/python benchmarks/tangents_cli.py --parse-only   # OBJ parse, one run vs threads
    .venv/bin/python benchmarks/tangents_cli.py --parse-only --before /tmp/before  # + new processes
    .venv/bin/python benchmarks/tangents_cli.py --before /tmp/before   # an older tree, same rounds

The torus of ``benchmarks/tangents.py`` (seam-duplicated vertices, analytic normals) is
written once as an OBJ (``v``/``vt``/``vn``, ``f a/a/a``, ``%.9g``, with an MTL whose
material has a normal map, so that ``convert`` computes tangents) and as a binary PLY, into
a cache folder (``--cache``, default ``/tmp/mi_normalmap_bench``). Each command then runs in a
new process, as a user runs it, ``--repeats`` times (median), with ``--timings``:

* ``tangents torus.obj -o out.ply`` and ``tangents torus.ply -o out.ply``;
* ``tangents torus_blender.obj -o out.ply``: the same torus as Blender's exporter writes it
  (``o``/``s`` lines, ``%.6f``, quads whose ``v``/``vt``/``vn`` indices differ);
* ``convert torus.obj -o scene.xml``.

Printed per command: the whole command's wall time (process start to exit), and the stages
it reports: *parse* (reading the mesh; OBJ: the MTL too), *tangents* (``corner_tangents``,
MikkTSpace topology included), *split* (``split_vertices``; ``convert``: the parts' compact
meshes too), *write* (PLY / XML), *other* (within the command: argument checks, the rest)
and *startup* (the rest of the wall time: Python, imports of numpy / Dr.Jit, argument
parsing). The first stage that runs compiled code (OBJ: parse, PLY: tangents) also pays
Numba's start (its import and the load of the cached kernels). Target: the whole command <=
2x the tangent time, i.e. parsing must not dominate.

"The tangent time" must not depend on which stage pays that start, so it is measured apart,
in a new process per round that reads the mesh and calls ``corner_tangents`` as the command
does: its first call (the fixed start included) and, once the compiled code is loaded, calls
on new meshes (positions scaled: the same welds, not the cache's key). Printed ratios: wall /
(new-mesh time + fixed start), the target's; wall / new-mesh time; and wall / the command's
own tangents stage (the ratio printed before, for comparison). The first call reads the
backend probe's verdict from disk where one is kept, as the commands do (the tangent calls'
backend choice reads it); ``/probed`` is the ratio to the first call with a probe child, the
denominator before the verdict was kept, printed for comparison. Each command gets a verdict
(MET when wall <= 2x its first call). ``--before TREE`` (a source tree of an earlier version
with its kernels built, e.g. ``git archive`` of main plus its ``mi_normalmap/_built``) runs
that tree's commands in the same rounds, interleaved, and prints both side by side.

Before the rounds, the package's bytecode is compiled in each tree (``python -m compileall``, as
``pip install`` and ``make setup`` do: an editable install under ``$PYTHONDONTWRITEBYTECODE``
would compile every module from source in every process, ~0.1 s), and a line says whether
the commands read the backend probe's verdict from disk (``mi_normalmap.variant``, "A
verdict kept on disk"; the first warm-up run writes it) or start its child each time.

Then, where the start-up goes (one more process per command, ``python -X importtime``):
the import time by top-level package (self times summed), and, in a separate process,
Numba's start: ``import numba`` and the first call of a cached kernel (its compiler
context and the cache load), which the command pays in its first compiled stage. Then the
OBJ parse in-process, the scan as one run against runs on threads (identical arrays
checked). Last, ``split_vertices`` in-process, compiled against the numpy version it replaced (kept as the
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


def _write_obj_blender(path: Path, nu: int, nv: int, R: float = 1.0, r: float = 0.35) -> None:
    """The same torus as Blender's OBJ exporter writes a smooth-shaded quad mesh: a header
    comment, ``mtllib``, ``o``, ``v`` and ``vt`` with ``%.6f``, ``vn`` with ``%.4f``, ``s 1``,
    ``usemtl``, quads ``f v/vt/vn`` whose three indices differ (positions welded across
    the seam, UVs not; one normal per position)."""
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")          # (nu, nv)
    ph, th = 2 * np.pi * i / nu, 2 * np.pi * j / nv
    ring = R + r * np.cos(th)
    P = np.stack([ring * np.cos(ph), ring * np.sin(ph), r * np.sin(th)], -1).reshape(-1, 3)
    N = np.stack([np.cos(th) * np.cos(ph), np.cos(th) * np.sin(ph), np.sin(th)],
                 -1).reshape(-1, 3)
    iu, jv = np.meshgrid(np.arange(nu + 1), np.arange(nv + 1), indexing="ij")
    UV = np.stack([iu / nu, jv / nv], -1).reshape(-1, 2)
    pos = lambda a, b: (a % nu) * nv + (b % nv) + 1                      # noqa: E731
    tex = lambda a, b: a * (nv + 1) + b + 1                              # noqa: E731
    quads = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)]
    cols = [x.reshape(-1) for a, b in quads for x in (pos(a, b), tex(a, b), pos(a, b))]
    with open(path, "w") as f:
        f.write("# Blender 4.1.1\n# www.blender.org\nmtllib torus.mtl\no Torus\n")
        np.savetxt(f, P, fmt="v %.6f %.6f %.6f")
        np.savetxt(f, N, fmt="vn %.4f %.4f %.4f")
        np.savetxt(f, UV, fmt="vt %.6f %.6f")
        f.write("s 1\nusemtl bumpy\n")
        np.savetxt(f, np.stack(cols, 1), fmt="f " + " ".join(["%d/%d/%d"] * 4))


def make_files(cache: Path, torus_size) -> tuple[Path, Path, Path, int]:
    nu, nv = torus_size
    folder = cache / f"torus_{nu}x{nv}"
    folder.mkdir(parents=True, exist_ok=True)
    obj, ply = folder / "torus.obj", folder / "torus.ply"
    blender = folder / "torus_blender.obj"
    P, UV, F, N = bench.as_inputs(bench.torus(nu, nv))
    if not (obj.exists() and ply.exists()):
        print(f"writing {obj} and {ply} (once) ...", flush=True)
        _write_obj(obj, P, UV, N, F)
        from mi_normalmap import meshes

        meshes.write_ply(ply, meshes.TriMesh(P, F, UV, N))
    if not blender.exists():
        print(f"writing {blender} (once) ...", flush=True)
        _write_obj_blender(blender, nu, nv)
    return obj, ply, blender, len(F)


def run(args: list[str], root: Path = ROOT) -> tuple[float, dict, str]:
    """Wall time of one CLI process and the stages its ``--timings`` line reports
    (``root``: the source tree whose ``mi_normalmap`` runs, first on ``sys.path``)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", CLI, *map(str, args), "--timings"],
                         capture_output=True, text=True, cwd=root)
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


def kept_verdict() -> None:
    """Say whether the commands read the backend probe's verdict from disk (no child
    process per command; mi_normalmap.variant), as after ``make setup`` or a first run."""
    from mi_normalmap.variant import probe_cache_dir

    folder = probe_cache_dir()
    kept = sorted(Path(folder).glob("backend-probe-*.json")) if folder else []
    print("backend probe: " + (f"verdict kept in {folder} ({len(kept)} file(s)): the "
                               "commands start no probe child" if kept else
                               "no verdict kept on disk: each command probes in a child"),
          flush=True)


def compile_bytecode(root: Path) -> None:
    """Compile ``root``'s package to bytecode (``python -m compileall``), as ``pip install``
    and ``make setup`` do. Without it an editable install under ``$PYTHONDONTWRITEBYTECODE``
    (set on the machines these figures come from) compiles every module of the package from
    source in every process: ~0.1 s a command that no installed copy pays."""
    subprocess.run([sys.executable, "-m", "compileall", "-q", "mi_normalmap"], cwd=root,
                   check=True, stdout=subprocess.DEVNULL)
    print(f"bytecode of {root}/mi_normalmap compiled (python -m compileall; "
          f"PYTHONDONTWRITEBYTECODE={os.environ.get('PYTHONDONTWRITEBYTECODE', '')!r})",
          flush=True)


def import_times(args: list[str]) -> dict[str, float]:
    """Seconds of import by top-level package (self times of ``-X importtime``) for one run
    of the command, and the process's wall time."""
    t0 = time.perf_counter()
    # Without the probe's kept verdict: with it the probe thread imports Dr.Jit while the
    # main thread imports the rest, and -X importtime's self times are not kept per thread.
    env = dict(os.environ, MI_NORMALMAP_CACHE_DIR="")
    res = subprocess.run([sys.executable, "-X", "importtime", "-c", CLI, *map(str, args)],
                         capture_output=True, text=True, cwd=ROOT, env=env)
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


_TANGENT_TIME = """
import sys, time
import numpy as np
from mi_normalmap.meshes import read_mesh
from mi_normalmap.tangents import corner_tangents
mesh = read_mesh(sys.argv[1])
compiled_before = "numba" in sys.modules
def call(scale):
    P = mesh.positions if scale == 1 else mesh.positions * np.float32(scale)
    t0 = time.perf_counter()
    np.asarray(corner_tangents(P, mesh.uvs, mesh.faces, mesh.normals, method="mikktspace"),
               dtype=np.float32)
    return time.perf_counter() - t0
first = call(1)
# new meshes (scaled positions: the same welds, another cache key), compiled code loaded
warm = sorted(call(1 + 1e-6 * k) for k in range(1, 4))
print(first, warm[1], int(compiled_before))
"""


def tangent_time(mesh: Path, kept: bool = True) -> tuple[float, float, bool]:
    """In a new process that reads ``mesh`` as the command does: (the first
    ``corner_tangents`` call, as the command makes it; the median of three calls on new
    meshes once the compiled code is loaded; whether reading the mesh had loaded it).
    ``kept``: the backend probe's verdict read from disk where one is kept, as the commands
    do (False: ``MI_NORMALMAP_CACHE_DIR`` empty, a probe child in the call, as before)."""
    env = None if kept else dict(os.environ, MI_NORMALMAP_CACHE_DIR="")
    res = subprocess.run([sys.executable, "-c", _TANGENT_TIME, str(mesh)], capture_output=True,
                         text=True, cwd=ROOT, check=True, env=env)
    first, warm, before = res.stdout.split()
    return float(first), float(warm), before == "1"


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


def parse_speed(files: list[Path], repeats: int) -> None:
    """``parse_obj`` in this process (compiled code loaded), the scan as one run against the
    default runs on threads (``$MI_NORMALMAP_OBJ_THREADS``), interleaved: median wall and
    CPU seconds (all threads), and whether both give identical arrays."""
    from mi_normalmap.io import _obj_scan
    from mi_normalmap.io import obj as objio

    runs = max(2, _obj_scan.default_runs(max(f.stat().st_size for f in files)))
    print(f"\n== OBJ parse in-process, median of {repeats} interleaved rounds: one run vs "
          f"{runs} runs on threads ({os.cpu_count()} CPUs) ==")
    old = os.environ.get("MI_NORMALMAP_OBJ_THREADS")
    try:
        for f in files:
            objio.parse_obj(f)                     # load the compiled code
            times: dict[int, list] = {1: [], runs: []}
            out = {}
            for _ in range(repeats):
                for k in times:
                    os.environ["MI_NORMALMAP_OBJ_THREADS"] = str(k)
                    t0, c0 = time.perf_counter(), time.process_time()
                    out[k] = objio.parse_obj(f, flip_v=True)
                    times[k].append((time.perf_counter() - t0, time.process_time() - c0))
            a, b = out[1], out[runs]
            same = all(np.array_equal(getattr(a, n), getattr(b, n)) for n in
                       ("positions", "faces", "uvs", "normals", "vertex_source", "polygon"))
            row = "   ".join(f"{k} run{'s' if k > 1 else ''}: wall "
                           f"{statistics.median(t[0] for t in v):.3f} s, cpu "
                           f"{statistics.median(t[1] for t in v):.3f} s"
                           for k, v in times.items())
            print(f"{f.name:<20} {f.stat().st_size / 1e6:5.0f} MB   {row}   identical: {same}")
    finally:
        if old is None:
            os.environ.pop("MI_NORMALMAP_OBJ_THREADS", None)
        else:
            os.environ["MI_NORMALMAP_OBJ_THREADS"] = old


_PARSE_CHILD = """
import os, sys, time, resource
from mi_normalmap.io import obj as objio
def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime, r.ru_stime
path, runs, repeats = sys.argv[1], sys.argv[2], int(sys.argv[3])
os.environ["MI_NORMALMAP_OBJ_THREADS"] = runs
t0, (c0, s0) = time.perf_counter(), cpu()
objio.parse_obj(path, flip_v=True)                 # the first parse of a new process
first = (time.perf_counter() - t0, cpu()[0] - c0, cpu()[1] - s0)
rows = []
for _ in range(repeats):
    t0, (c0, s0) = time.perf_counter(), cpu()
    objio.parse_obj(path, flip_v=True)
    c1, s1 = cpu()
    rows.append((time.perf_counter() - t0, c1 - c0, s1 - s0))
rows.sort()
print(*first, *rows[len(rows) // 2])
"""


def parse_before_now(files: list[Path], before: Path, repeats: int) -> None:
    """``parse_obj`` of ``before`` (an earlier tree) against this tree, in new processes
    (one per tree, file and thread count, interleaved rounds): the first parse of the
    process (as a command pays it) and the median of three more, wall / CPU / system
    seconds."""
    print(f"\n== OBJ parse, {before} (before) against this tree: new processes, interleaved, "
          f"median of {repeats} rounds; first parse of the process, then warm (median of 3) ==")
    print(f"{'file':<20} {'runs':>4}  {'first: wall before/now':>24} {'cpu before/now':>16} "
          f"{'sys before/now':>16}  {'warm: wall before/now':>23} {'cpu before/now':>16}")
    runs = max(2, min(os.cpu_count() or 1, 4))
    for f in files:
        for k in (1, runs):
            got: dict[str, list] = {"before": [], "now": []}
            for _ in range(repeats):
                for name, root in (("before", before), ("now", ROOT)):
                    env = dict(os.environ, PYTHONPATH=str(root))
                    res = subprocess.run([sys.executable, "-c", _PARSE_CHILD, str(f), str(k),
                                          "3"], capture_output=True, text=True, cwd=root,
                                         env=env, check=True)
                    got[name].append([float(x) for x in res.stdout.split()])
            med = {n: [statistics.median(r[i] for r in v) for i in range(6)]
                   for n, v in got.items()}
            b, n = med["before"], med["now"]
            print(f"{f.name:<20} {k:>4}  {b[0]:>11.3f}/{n[0]:<12.3f} {b[1]:>7.3f}/{n[1]:<8.3f} "
                  f"{b[2]:>7.3f}/{n[2]:<8.3f}  {b[3]:>10.3f}/{n[3]:<12.3f} "
                  f"{b[4]:>7.3f}/{n[4]:<8.3f}")
    print(f"(load average {os.getloadavg()[0]:.2f}; {os.cpu_count()} CPUs, shared: the CPU "
          "seconds are the steadier figure)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="10k triangles")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/mi_normalmap_bench"))
    ap.add_argument("--split-only", action="store_true",
                    help="only the in-process split_vertices comparison")
    ap.add_argument("--parse-only", action="store_true",
                    help="only the in-process OBJ parse comparison (one run vs threads)")
    ap.add_argument("--before", type=Path, default=None,
                    help="a source tree of an earlier version (e.g. `git worktree add` or "
                         "`git archive` of main, with its kernels built in "
                         "mi_normalmap/_built): its commands run in the same rounds, "
                         "interleaved, and a table compares the two")
    args = ap.parse_args(argv)
    obj, ply, blender, tris = make_files(args.cache,
                                         (100, 50) if args.quick else bench.FULL_TORUS)
    if args.split_only:
        split_speed(ply, args.repeats)
        return 0
    if args.parse_only:
        parse_speed([obj, blender], args.repeats)
        if args.before is not None:
            parse_before_now([obj, blender], args.before, args.repeats)
        return 0
    out = obj.parent / "out"
    out.mkdir(exist_ok=True)
    commands = {
        "tangents OBJ -> PLY": ["tangents", obj, "-o", out / "from_obj.ply"],
        "tangents PLY -> PLY": ["tangents", ply, "-o", out / "from_ply.ply"],
        "tangents Blender OBJ": ["tangents", blender, "-o", out / "from_blender.ply"],
        "convert OBJ -> XML": ["convert", obj, "-o", out / "scene.xml"],
    }
    mesh_of = {"tangents Blender OBJ": blender}      # (the others: the torus of the PLY)
    load = os.getloadavg()[0]
    for tree in (ROOT, args.before):
        if tree is not None:
            compile_bytecode(tree)
    run(commands["tangents PLY -> PLY"])          # warm: Numba and Dr.Jit caches on disk
    kept_verdict()
    results = {name: [] for name in commands}
    earlier = {name: [] for name in commands}
    if args.before is not None:
        run(commands["tangents PLY -> PLY"], args.before)
    times = {ply: [], blender: []}
    probed = []                                    # first call with a probe child (as before)
    for _ in range(args.repeats):                  # interleaved rounds
        for name, cmd in commands.items():
            results[name].append(run(cmd)[:2])
            if args.before is not None:
                earlier[name].append(run(cmd, args.before)[:2])
        for mesh in times:
            times[mesh].append(tangent_time(mesh))
        probed.append(tangent_time(ply, kept=False))
    tt = {m: (statistics.median(t[0] for t in v), statistics.median(t[1] for t in v))
          for m, v in times.items()}
    start = tt[ply][0] - tt[ply][1]                # the tangents' fixed start (first - warm)
    first_probed = statistics.median(t[0] for t in probed)
    print(f"\n== mi-normalmap on a {tris:,}-triangle torus ({obj.stat().st_size / 1e6:.0f} MB "
          f"OBJ, {ply.stat().st_size / 1e6:.0f} MB PLY, Blender-style quad OBJ "
          f"{blender.stat().st_size / 1e6:.0f} MB), median of {args.repeats} runs, one "
          f"process each ==")
    print(f"tangent time, in a new process reading the PLY (median of {args.repeats}): first "
          f"corner_tangents call {tt[ply][0]:.3f} s = new mesh with the compiled code loaded "
          f"{tt[ply][1]:.3f} s + fixed start {start:.3f} s (Numba's import and cache load, "
          f"Dr.Jit's first kernels); Blender-style mesh: new mesh {tt[blender][1]:.3f} s")
    print(f"  (the backend probe's verdict read from disk where kept, as the commands read it; "
          f"the same first call with a probe child, as before the verdict was kept: "
          f"{first_probed:.3f} s; the ratios below use the first, the last column the second)")
    keys = ["parse", "tangents", "split", "write", "other"]
    head = (f"{'command':<22} {'wall s':>7} " + " ".join(f"{k:>9}" for k in keys)
            + f" {'startup':>8} {'cpu s':>7} {'/first call':>12} {'/new mesh':>10}"
            + f" {'/stage':>7} {'/probed':>8}  verdict (wall <= 2x first call)")
    print(head)
    print("-" * len(head))
    verdicts = {}
    for name, runs in results.items():
        wall = statistics.median(w for w, _ in runs)
        med = {k: statistics.median(s.get(k, 0.0) for _, s in runs)
               for k in keys + ["command", "cpu"]}
        startup = wall - med["command"]
        warm = tt[mesh_of.get(name, ply)][1]
        stage = wall / med["tangents"] if med["tangents"] else float("nan")
        ratio = wall / (warm + start)
        verdicts[name] = (ratio, wall, 2.0 * (warm + start))
        print(f"{name:<22} {wall:>7.2f} " + " ".join(f"{med[k]:>9.3f}" for k in keys)
              + f" {startup:>8.2f} {med['cpu']:>7.2f} {ratio:>11.2f}x"
              + f" {wall / warm:>9.2f}x {stage:>6.2f}x {wall / first_probed:>7.2f}x"
              + f"  {'MET' if ratio <= 2.0 else 'NOT met'}")
    print("stages in seconds (the command's --timings); startup = wall - the command's own "
          "time (interpreter, imports); cpu s = CPU time of the process and its children, "
          "all threads (less sensitive to a loaded machine than wall times).\n"
          "The first compiled stage pays the fixed start: for PLY the tangents, for OBJ the "
          "parse. So the ratio is taken against a tangent time measured apart, the same for "
          "every command: /first call = wall / (new-mesh time of the command's mesh + the "
          "fixed start), i.e. the first corner_tangents call of a new process (the target's "
          "ratio); /new mesh = wall / the new-mesh time alone (the fixed start counted as "
          "overhead); /stage = wall / the command's own tangents stage (the old ratio: it "
          "depends on which stage paid the start); /probed = wall / the first call with a "
          "probe child (the denominator before the verdict was kept, for comparison only: the "
          "commands themselves read the kept verdict).")
    print(f"target: whole command <= 2x the tangent time; load average {load:.2f} before / "
          f"{os.getloadavg()[0]:.2f} after, {os.cpu_count()} CPUs (shared machine)")
    if args.before is not None:
        print(f"\n== the same rounds, interleaved: {args.before} (before) against this tree "
              f"(medians of {args.repeats}) ==")
        print(f"{'command':<22} {'wall before':>12} {'wall now':>9} {'ratio':>6} "
              f"{'cpu before':>11} {'cpu now':>8} " + " ".join(f"{k + ' b/n':>15}" for k in keys[:4]))
        for name in commands:
            med = lambda rows, k: statistics.median(  # noqa: E731
                (w if k == "wall" else s.get(k, 0.0)) for w, s in rows)
            b, n = earlier[name], results[name]
            print(f"{name:<22} {med(b, 'wall'):>12.2f} {med(n, 'wall'):>9.2f} "
                  f"{med(n, 'wall') / med(b, 'wall'):>5.2f}x {med(b, 'cpu'):>11.2f} "
                  f"{med(n, 'cpu'):>8.2f} " + " ".join(
                      f"{med(b, k):>7.3f}/{med(n, k):<7.3f}" for k in keys[:4]))
    print("verdict per command: " + "; ".join(
        f"{name}: {'MET' if r <= 2.0 else 'NOT met'} ({r:.2f}x, {w:.2f} s against "
        f"{budget:.2f} s)" for name, (r, w, budget) in verdicts.items()))

    print("\n== start-up: import seconds by top-level package (-X importtime self times, "
          "one run each, the backend probe's verdict not read from disk) ==")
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
    parse_speed([obj, blender], args.repeats)
    if args.before is not None:
        parse_before_now([obj, blender], args.before, args.repeats)
    split_speed(ply, args.repeats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
