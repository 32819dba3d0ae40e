"""Speed and accuracy of the tangent methods of ``mi_normalmap.tangents``, charted.

Usage::

    .venv/bin/python benchmarks/tangents.py            # full run (1M-triangle torus, 8..1024)
    .venv/bin/python benchmarks/tangents.py --quick    # small run (seconds), output to a tmp dir
    .venv/bin/python benchmarks/tangents.py --out DIR --repeats 9
    .venv/bin/python benchmarks/tangents.py --replot   # redraw the PNG from the CSV

What is measured and printed (three tables), and written as ``tangents_speed_accuracy.csv`` +
``tangents_speed_accuracy.png`` into ``--out`` (default ``docs/img``; ``--quick``: a
temporary directory unless ``--out`` is given):

0. **End to end** (the headline; ``--first-call-only`` runs just this): the call a user
   writes, ``corner_tangents(P, UV, F, normals=N)`` (``mikktspace``, topology built inside),
   on tori of 10k, 100k and 1M triangles (``--quick``: 10k, 100k), interleaved rounds
   (median) of: *new mesh* (topology cache cleared before each call, the compiled builder's
   scratch buffers kept from the call before), *new mesh, cold scratch* (those freed too),
   *cached* (the same arrays again: a content-keyed cache hit), *caller-held*
   (``topology=``), *numpy topology* (the call as it was before the compiled builder:
   ``MI_NORMALMAP_TOPOLOGY=numpy``) and *numpy* (the numpy baseline, ``backend="numpy"``,
   numpy builder), each also as process CPU time; every result is compared with the
   caller-held one (identical arrays; numpy: identical ``w``). At 1M (and with ``--quick``)
   also the peak-RSS growth of a fresh process over two new-mesh calls (Numba's own import
   excluded), and the first call in a fresh Python process (Numba's import and cache load
   measured apart). Targets: new mesh <= 250 ms and >= 8x numpy at 1M; cached <= 35 ms.
   Then the repeated calls (*cached*, *caller-held*) at 1M kernel by kernel (Dr.Jit's kernel
   history: size, IR operations, minimum and median time). ``--before CHECKOUT`` adds the
   repeated calls of another checkout's package (e.g. ``/work/main``, copied beside this one
   and imported in the same process) to the same interleaved rounds (right after this
   checkout's repeated calls), each with its deviation from this checkout's result, and
   prints this version's times as a ratio of those (the first run compiles that copy's Numba
   functions).

1. **Speed** on a torus of ``1000 x 500`` quads = 1,000,000 triangles (``--quick``:
   ``100 x 50``), in ``llvm_ad_rgb``, for every method of ``tangents.METHODS``:

   * *prep*: ``TangentTopology.build`` (compiled: welding, orientation, MikkTSpace groups) and
     its ``sum_plan()`` (the gather tables of the Dr.Jit sums), median of the repeats; it is
     cached per mesh (``topology=``) and only ``mikktspace`` uses it, so it is reported
     apart;
   * *first call*: the first ``corner_tangents(..., topology=topo)`` of the method with an
     empty, temporary Dr.Jit kernel cache (``DRJIT_CACHE_DIR``): tracing + LLVM compilation,
     and *compile*: the LLVM compilation time alone (``backend_time`` of Dr.Jit's kernel
     history);
   * *warm*: median of ``--repeats`` calls after ``WARMUP`` = 3 warm-up calls (which compile
     nothing: a warm call launches only cached kernels, ``tests/tangents/test_kernels.py``);
     numpy in, numpy out, so each includes the input checks on the host, the
     host/device transfers and a synchronisation;
   * *kernels*: where a warm call's time goes, kernel by kernel (Dr.Jit's kernel history:
     size, IR operation count, median execution time over the repeats), and the rest of the
     call (host: input checks, tracing, launch, waiting);
   * *device*: the same computation through ``corner_tangents_dr`` on inputs already held in
     Dr.Jit arrays (``validate=False``, as in an optimisation loop), evaluated and
     synchronised: the kernels without the numpy conversions and input checks;
   * triangles per second (from *warm*), speed-up over the numpy baseline, and *peak memory*:
     how much the peak resident set size of a fresh child process grows over two end-to-end
     calls (topology built inside the call) after it has loaded the torus. The peak is
     ``VmHWM`` from ``/proc/self/status``, not ``getrusage(RUSAGE_SELF).ru_maxrss``, which on
     Linux a child inherits from its (here much bigger) parent across fork + exec; on systems
     without ``/proc`` the latter is the fallback. For the numpy baseline also the peak of
     Python-traced allocations over one end-to-end call (``tracemalloc``, which sees numpy's
     buffers);
   * the numpy baseline, ``corner_tangents(..., method="mikktspace", backend="numpy")`` (the
     straightforward numpy implementation of the same MikkTSpace result in
     ``mi_normalmap.tangents.numpy_baseline``) with the same cached topology, median of
     ``max(3, repeats // 3)`` calls, and its agreement with the Dr.Jit ``mikktspace`` (max
     angle, identical ``w``);
   * ``meshes.split_vertices`` on the ``mikktspace`` result (what writing a PLY or building a
     ``mi.Mesh`` with tangents costs on top).

   Targets: ``mikktspace`` warm <= 60 ms and >= 20x faster than numpy.

2. **Accuracy** against the analytic tangent ``normalize(dp/du)`` of a UV sphere
   (``n`` segments around, ``n / 2`` rings; poles as one vertex per segment with
   ``u = (i + 1/2) / n``, the fan triangles of Blender's UV sphere) and a torus (``n`` x ``n/2``
   quads, R = 1, r = 0.35), ``n`` = 8 ... 1024 (``--quick``: 8 ... 64). Both meshes carry their
   analytic unit normals (as an exported asset would) and duplicate the vertices on the UV
   seam (u = 0 / 1; torus also v = 0 / 1). Per method: angular error (degrees) of every
   corner's tangent, mean and max, for interior corners, seam corners (on a seam vertex) and
   pole corners (sphere pole vertices, error against the limit of dp/du along the corner's
   meridian), the fraction of corners whose sign ``w`` differs from the analytic
   ``sign(dot(cross(n, dp/du), dp/dv))``, and the time of one end-to-end ``corner_tangents``
   call (topology included; median of 5 after 3 warm-up calls, ``--quick``: 3).
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FULL_TORUS = (1000, 500)
QUICK_TORUS = (100, 50)
FULL_SEGMENTS = (8, 16, 32, 64, 128, 256, 512, 1024)
QUICK_SEGMENTS = (8, 16, 32, 64)
#: Untimed calls before the timed ones (the first one is also timed, as "first call").
WARMUP = 3
CSV_FIELDS = ["section", "mesh", "segments", "triangles", "method", "time_ms", "device_ms",
              "first_call_ms", "compile_ms", "kernel", "kernel_size", "kernel_ops",
              "prep_ms", "triangles_per_s", "speedup_vs_numpy", "peak_mem_mb", "mem_kind",
              "err_mean_deg", "err_max_deg", "interior_mean_deg", "interior_max_deg",
              "seam_mean_deg", "seam_max_deg", "pole_mean_deg", "pole_max_deg", "w_wrong_frac",
              "note"]


# ---------------------------------------------------------------------------------------
# Meshes with analytic tangents
# ---------------------------------------------------------------------------------------
def _outward(faces: np.ndarray, positions: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Faces re-wound so that their geometric normal agrees with the analytic normal."""
    p = positions[faces].astype(np.float64)
    ng = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    flip = np.einsum("ij,ij->i", ng, normals[faces].mean(axis=1)) < 0
    faces = faces.copy()
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return faces


def _rows(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Grids of x, y, z -> (N, 3) rows."""
    return np.stack([x, y, z], -1).reshape(-1, 3)


def _quads(idx: np.ndarray) -> np.ndarray:
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def torus(n_major: int, n_minor: int, R: float = 1.0, r: float = 0.35) -> dict:
    """Torus with seam-duplicated vertices, analytic normals, tangents and signs.

    Returns a dict of numpy arrays: ``positions`` (V, 3), ``uvs`` (V, 2) (u = phi / 2pi,
    v = theta / 2pi), ``faces`` (F, 3), ``normals`` (V, 3) and per vertex ``tangent`` (V, 3)
    = normalize(dp/du), ``w`` (V,) = sign(dot(cross(n, dp/du), dp/dv)), ``seam`` (V,) bool,
    ``pole`` (V,) bool (all False).
    """
    phi = 2 * np.pi * np.arange(n_major + 1) / n_major
    theta = 2 * np.pi * np.arange(n_minor + 1) / n_minor
    th, ph = np.meshgrid(theta, phi, indexing="ij")                     # (n_minor+1, n_major+1)
    ring = R + r * np.cos(th)
    pos = _rows(ring * np.cos(ph), ring * np.sin(ph), r * np.sin(th))
    nrm = _rows(np.cos(th) * np.cos(ph), np.cos(th) * np.sin(ph), np.sin(th))
    dpdu = _rows(-np.sin(ph), np.cos(ph), np.zeros_like(ph))
    dpdv = _rows(-np.sin(th) * np.cos(ph), -np.sin(th) * np.sin(ph), np.cos(th))
    uvs = np.stack([ph / (2 * np.pi), th / (2 * np.pi)], -1).reshape(-1, 2)
    idx = np.arange(pos.shape[0]).reshape(n_minor + 1, n_major + 1)
    faces = _outward(_quads(idx), pos, nrm)
    seam = np.zeros(idx.shape, bool)
    seam[:, [0, -1]] = True
    seam[[0, -1], :] = True
    w = np.sign(np.einsum("ij,ij->i", np.cross(nrm, dpdu), dpdv))
    return dict(positions=pos, uvs=uvs, faces=faces, normals=nrm, tangent=dpdu, w=w,
                seam=seam.reshape(-1), pole=np.zeros(pos.shape[0], bool))


def uv_sphere(n: int) -> dict:
    """Unit UV sphere: ``n`` segments around, ``n // 2`` rings, Mitsuba's ``sphere`` UVs.

    u = phi / 2pi, v = theta / pi (theta from +z, so v = 0 is the north pole and the top row of
    an image); pole vertices are one per segment at u = (i + 1/2) / n. Same keys as
    :func:`torus`; ``tangent`` at a pole vertex is the limit of normalize(dp/du) along its
    meridian.
    """
    m = max(n // 2, 2)
    theta = np.pi * np.arange(m + 1) / m
    phi_grid = 2 * np.pi * np.arange(n + 1) / n
    th, ph = np.meshgrid(theta, phi_grid, indexing="ij")                # (m+1, n+1)
    ph = ph.copy()
    ph[[0, -1], :-1] += np.pi / n                                       # pole: mid-segment
    pos = _rows(np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th))
    pos[np.abs(pos) < 1e-15] = 0.0
    nrm = pos.copy()
    nrm[:n + 1] = [0, 0, 1]
    nrm[-(n + 1):] = [0, 0, -1]
    dpdu = _rows(-np.sin(ph), np.cos(ph), np.zeros_like(ph))
    dpdv = _rows(np.cos(th) * np.cos(ph), np.cos(th) * np.sin(ph), -np.sin(th))
    uvs = np.stack([ph / (2 * np.pi), th / np.pi], -1).reshape(-1, 2)
    idx = np.arange(pos.shape[0]).reshape(m + 1, n + 1)
    quads = _quads(idx[1:-1])
    i = np.arange(n)
    top = np.stack([idx[0, i], idx[1, i], idx[1, i + 1]], 1)
    bottom = np.stack([idx[-1, i], idx[-2, i + 1], idx[-2, i]], 1)
    faces = _outward(np.concatenate([top, quads, bottom]), pos, nrm)
    seam = np.zeros(idx.shape, bool)
    seam[:, [0, -1]] = True
    pole = np.zeros(idx.shape, bool)
    pole[[0, -1], :] = True
    # At the poles dp/dv = (+-cos phi, +-sin phi, 0), n = +-z: the sign is that of the rest.
    w = np.sign(np.einsum("ij,ij->i", np.cross(nrm, dpdu), dpdv))
    used = np.zeros(pos.shape[0], bool)
    used[faces.reshape(-1)] = True
    keep = np.flatnonzero(used)                     # drops the unused u = 1 pole copies
    remap = np.full(pos.shape[0], -1)
    remap[keep] = np.arange(keep.size)
    return dict(positions=pos[keep], uvs=uvs[keep], faces=remap[faces], normals=nrm[keep],
                tangent=dpdu[keep], w=w[keep], seam=(seam.reshape(-1) & ~pole.reshape(-1))[keep],
                pole=pole.reshape(-1)[keep])


def as_inputs(mesh: dict) -> tuple:
    """(positions, uvs, faces, normals) as the float32 / uint32 arrays a file would hold."""
    return (mesh["positions"].astype(np.float32), mesh["uvs"].astype(np.float32),
            mesh["faces"].astype(np.uint32), mesh["normals"].astype(np.float32))


# ---------------------------------------------------------------------------------------
# Measurements
# ---------------------------------------------------------------------------------------
def _time(fn, repeats: int) -> tuple[float, object]:
    """Median wall time (s) of ``repeats`` calls of ``fn`` and the last result."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between rows of ``a`` and ``b`` (stable for tiny angles)."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(2 * np.arcsin(np.clip(np.linalg.norm(a - b, axis=-1) / 2, 0, 1)))


def accuracy(mesh: dict, corner: np.ndarray) -> dict:
    """Error statistics of (F, 3, 4) corner frames against the analytic ones of ``mesh``."""
    v = mesh["faces"].reshape(-1)
    err = angle_deg(corner[..., :3].reshape(-1, 3).astype(np.float64), mesh["tangent"][v])
    w_wrong = corner[..., 3].reshape(-1) != mesh["w"][v]
    groups = {"interior": ~(mesh["seam"][v] | mesh["pole"][v]), "seam": mesh["seam"][v],
              "pole": mesh["pole"][v]}
    out = {"err_mean_deg": float(err.mean()), "err_max_deg": float(err.max()),
           "w_wrong_frac": float(w_wrong.mean())}
    for name, mask in groups.items():
        out[f"{name}_mean_deg"] = float(err[mask].mean()) if mask.any() else float("nan")
        out[f"{name}_max_deg"] = float(err[mask].max()) if mask.any() else float("nan")
    return out


def _peak_rss_mb() -> float:
    """Peak resident set size of this process in MB.

    ``VmHWM`` of ``/proc/self/status`` where it exists (Linux): it belongs to the process's
    own address space. ``getrusage(RUSAGE_SELF).ru_maxrss`` is the fallback, but on Linux it
    survives ``fork`` + ``exec``, so a child of a big parent would report the parent's peak.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _child_rss(inputs_path: Path, method: str) -> float:
    """Peak-RSS increase (MB) of a fresh process over two end-to-end calls of ``method``.

    The child loads the torus from ``inputs_path``, reads its peak RSS (:func:`_peak_rss_mb`),
    calls ``corner_tangents`` twice (``method == "numpy"``: the numpy baseline of
    ``mikktspace``; topology built inside the call) and reports how much the peak grew.
    """
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_memory-child", method,
           "--_inputs", str(inputs_path)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT)
    return json.loads(res.stdout.strip().splitlines()[-1])["delta_mb"]


def _memory_child(method: str, inputs_path: str) -> None:
    import mi_normalmap
    from mi_normalmap import tangents

    mi_normalmap.set_variant("llvm_ad_rgb")
    with np.load(inputs_path) as z:
        inputs = tuple(z[k] for k in ("positions", "uvs", "faces", "normals"))
    if method in ("numpy", "mikktspace-numpy-topology"):
        os.environ["MI_NORMALMAP_TOPOLOGY"] = "numpy"
    kwargs = (dict(method="mikktspace", backend="numpy") if method == "numpy"
              else dict(method="mikktspace") if method == "mikktspace-numpy-topology"
              else dict(method=method))
    from mi_normalmap.tangents import topology as TT

    TT.numba_available()                          # Numba's own memory is not the call's
    before = _peak_rss_mb()
    for _ in range(2):
        tangents.clear_topology_cache()           # a new mesh each time
        tangents.corner_tangents(*inputs, **kwargs)
    print(json.dumps({"delta_mb": _peak_rss_mb() - before}))


def _device_inputs(inputs) -> tuple:
    """The torus as Dr.Jit LLVM arrays (Array3f positions / normals, Array2f uvs, UInt32)."""
    import drjit as dr
    from drjit.llvm.ad import Array2f, Array3f, UInt32

    positions, uvs, faces, normals = inputs
    out = (Array3f(positions.T), Array2f(uvs.T), UInt32(faces.reshape(-1)), Array3f(normals.T))
    dr.eval(out)
    return out


def _device_time(tangents, dev_inputs, kwargs: dict, repeats: int) -> float:
    """Median time (s) of ``corner_tangents_dr`` on inputs already in Dr.Jit arrays, with
    ``validate=False`` (an optimisation loop's call), evaluated and synchronised."""
    import drjit as dr

    def call():
        out = tangents.corner_tangents_dr(*dev_inputs, validate=False, **kwargs)
        dr.eval(out)
        dr.sync_thread()
        return out

    for _ in range(WARMUP):
        call()
    return _time(call, repeats)[0]


def _kernels(fn):
    """(result, JIT kernels ``fn`` launched: dicts of Dr.Jit's kernel history)."""
    import drjit as dr

    dr.sync_thread()
    dr.kernel_history_clear()
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory):
        out = fn()
        dr.sync_thread()
        hist = dr.kernel_history()
    return out, [k for k in hist if k["type"] == dr.KernelType.JIT]


#: What each kernel of a warm call (given normals) does, in launch order (docs/tangents.md).
KERNEL_NAMES = {
    "per_face": ["vertices: normals, input checks", "corners: face frame, GS, output"],
    "mitsuba": ["vertices: normals, input checks", "corners: dp_du, GS, output"],
    "average": ["vertices: normals, input checks", "faces: scatter-add dp/du, dp/dv",
                "vertices: GS, sign", "corners: output rows"],
    "mikktspace": ["faces: equal to the topology's?", "vertices: packed p, n, uv; checks",
                   "faces: projected, weighted tangents", "pairs: group sums (gathers), GS",
                   "corners: output rows"],
}


def _kernel_label(method: str, i: int, n: int, size: int, V: int, F: int) -> str:
    names = KERNEL_NAMES.get(method, [])
    if len(names) == n:
        return names[i]
    return {V: "vertices", F: "faces", 3 * F: "corners"}.get(size, "groups/pairs")


def kernel_profile(call, repeats: int, V: int, F: int, method: str) -> list[dict]:
    """Rows of the kernels a warm ``call`` launches, median execution time per kernel over
    ``repeats`` calls, and a last row with the rest (host checks, tracing, launches,
    waiting): the median wall time of as many plain calls, interleaved with the recorded
    ones (recording the history has a cost of its own), minus the kernels' medians."""
    runs, walls = [], []
    for _ in range(repeats):
        runs.append(_kernels(call)[1])
        t0 = time.perf_counter()
        call()
        walls.append(1e3 * (time.perf_counter() - t0))
    n = min(len(r) for r in runs)
    rows = []
    for i in range(n):
        k = runs[0][i]
        rows.append(dict(section="kernels", mesh="torus", triangles=F, method=method,
                         kernel=f"{i + 1}: {_kernel_label(method, i, n, k['size'], V, F)}",
                         kernel_size=k["size"], kernel_ops=k["operation_count"],
                         time_ms=statistics.median(r[i]["execution_time"] for r in runs)))
    rest = statistics.median(walls) - sum(r["time_ms"] for r in rows)
    rows.append(dict(section="kernels", mesh="torus", triangles=F, method=method,
                     kernel="rest: host checks, tracing, launches, waiting", time_ms=rest))
    return rows


#: Torus sizes of the end-to-end first-call section: 10k, 100k and 1M triangles.
FIRST_CALL_TORI = ((100, 50), (250, 200), (1000, 500))
QUICK_FIRST_CALL_TORI = ((100, 50), (250, 200))
#: The configurations of the first-call section, in the order they are timed each round.
FIRST_CALL_CONFIGS = {
    "new mesh": "corner_tangents(P, UV, F, normals=N) on a mesh it has not seen "
                "(topology cache cleared; the builder's scratch buffers kept)",
    "new mesh, cold scratch": "the same with the scratch buffers freed too (every buffer "
                              "first-touched, as in a fresh process)",
    "new mesh, 1 thread": "new mesh with the compiled builder on one thread "
                          "(MI_NORMALMAP_TOPOLOGY_THREADS=1): what its threads gain",
    "cached": "the same call again on the same arrays (topology from the content-keyed cache)",
    "caller-held": "corner_tangents(..., topology=topo) with a TangentTopology built before",
    "numpy topology": "the call before the compiled builder: topology by the numpy builder "
                      "(MI_NORMALMAP_TOPOLOGY=numpy), math in Dr.Jit",
    "numpy": "the numpy baseline: backend='numpy' with the numpy builder, end to end",
    "cached, before": "(--before only) 'cached' with the package of the --before checkout",
    "caller-held, before": "(--before only) 'caller-held' with the --before checkout's package",
}


def first_call(args: argparse.Namespace) -> list[dict]:
    """Section 0: the call a user writes on a new mesh, end to end (module docstring)."""
    from mi_normalmap.tangents import topology as TT
    from mi_normalmap import tangents

    if not TT.numba_available():
        print("\n(first-call section skipped: Numba not importable)")
        return []
    rows, kernel_rows = [], []
    before = _import_before(args.before) if args.before else None
    for nu, nv in (QUICK_FIRST_CALL_TORI if args.quick else FIRST_CALL_TORI):
        inputs = as_inputs(torus(nu, nv))
        tris = inputs[2].shape[0]
        topo = tangents.TangentTopology.build(*inputs)
        ref = tangents.corner_tangents(*inputs, topology=topo)

        def new(cold=False):
            if cold:
                tangents.clear_topology_cache()
            else:
                TT._CACHE.clear()
            return tangents.corner_tangents(*inputs)

        def one_thread():
            os.environ["MI_NORMALMAP_TOPOLOGY_THREADS"] = "1"
            try:
                return new()
            finally:
                del os.environ["MI_NORMALMAP_TOPOLOGY_THREADS"]

        def numpy_topology(backend=None):
            TT._CACHE.clear()
            os.environ["MI_NORMALMAP_TOPOLOGY"] = "numpy"
            try:
                return tangents.corner_tangents(*inputs, backend=backend)
            finally:
                del os.environ["MI_NORMALMAP_TOPOLOGY"]

        calls = {"new mesh": new, "new mesh, cold scratch": lambda: new(cold=True),
                 "new mesh, 1 thread": one_thread,
                 "cached": lambda: tangents.corner_tangents(*inputs),
                 "caller-held": lambda: tangents.corner_tangents(*inputs, topology=topo),
                 "numpy topology": numpy_topology,
                 "numpy": lambda: numpy_topology("numpy")}
        if before is not None:                          # the other checkout, same rounds
            topo_before = before.TangentTopology.build(*inputs)
            # right after this checkout's repeated calls, not after the numpy baseline: a
            # call that follows the numpy baseline's runs measured slower (10k: 6.4 against
            # 2.5 ms minimum), which had counted against the other checkout's rows alone
            order = list(calls)
            at = order.index("caller-held") + 1
            extra = {"cached, before": lambda: before.corner_tangents(*inputs),
                     "caller-held, before": lambda: before.corner_tangents(
                         *inputs, topology=topo_before)}
            calls = {k: ({**calls, **extra})[k] for k in order[:at] + list(extra) + order[at:]}
        notes = {}
        for name, call in calls.items():               # warm-up: kernels, Numba, caches
            out = call()
            same_w = bool(np.array_equal(out[..., 3], ref[..., 3]))
            if name == "numpy":
                notes[name] = f"same w as Dr.Jit: {same_w}"
            elif name.endswith(", before"):            # today's results against that checkout's
                dev = angle_deg(*(x[..., :3].astype(np.float64) for x in (out, ref))).max()
                notes[name] = (f"differs from the caller-held result by <= {dev:.1e} deg; "
                               f"same w: {same_w}")
            else:
                notes[name] = ("identical to the caller-held result"
                               if np.array_equal(out, ref) else "DIFFERS")
        rounds = max(3, args.repeats // (3 if tris >= 10**6 else 1))
        times = {name: [] for name in calls}
        cpu = {name: [] for name in calls}
        for _ in range(rounds):                         # interleaved: the load hits all alike
            for name, call in calls.items():
                if name in ("numpy topology", "numpy") and tris >= 10**6 and len(times[name]) >= 3:
                    continue                            # seconds each: three suffice
                if name == "cached":
                    new()                               # a hit on the mesh just built
                c0, t0 = time.process_time(), time.perf_counter()
                call()
                times[name].append(time.perf_counter() - t0)
                cpu[name].append(time.process_time() - c0)
        numpy_ms = 1e3 * statistics.median(times["numpy"])
        for name in calls:
            ms = 1e3 * statistics.median(times[name])
            rows.append(dict(section="first_call", mesh="torus", segments=nu, triangles=tris,
                             method=name, time_ms=ms, speedup_vs_numpy=numpy_ms / ms,
                             device_ms=1e3 * statistics.median(cpu[name]),
                             note=notes[name]))
        path = Path(tempfile.mkdtemp(prefix="tangents_bench_")) / "torus.npz"
        np.savez(path, **dict(zip(("positions", "uvs", "faces", "normals"), inputs)))
        if tris >= 10**6 or args.quick:
            for r in rows[-len(calls):]:
                kind = {"new mesh": "mikktspace", "numpy topology": "mikktspace-numpy-topology",
                        "numpy": "numpy"}.get(r["method"])
                if kind:
                    r["peak_mem_mb"] = _child_rss(path, kind)
                    r["mem_kind"] = "peak RSS (VmHWM) growth, fresh process, 2 calls"
        for jit in (False, True):       # kernels built ahead of time, then on Numba's JIT
            fresh = _fresh_process(path, jit)
            numba = (f"Numba loaded by the call (import + cache load alone: "
                     f"{fresh['numba_ms']:.0f} ms)" if fresh["numba_loaded"] else
                     f"Numba not loaded (loading it alone: {fresh['numba_ms']:.0f} ms)")
            rows.append(dict(section="first_call", mesh="torus", segments=nu, triangles=tris,
                             method="fresh process, JIT" if jit else "fresh process",
                             time_ms=fresh["first_ms"],
                             speedup_vs_numpy=numpy_ms / fresh["first_ms"],
                             note=f"first call in a new Python process; topology kernels: "
                                  f"{fresh['kernels']}; {numba}; the next new "
                                  f"mesh there {fresh['second_ms']:.0f} ms; imports + "
                                  f"set_variant before it: {fresh['import_ms']:.0f} ms"))
        if tris >= 10**6 or args.quick:
            kernel_rows += repeated_kernels(calls, args.repeats, tris, inputs)
    _print_first_call(rows)
    _print_repeated_kernels(kernel_rows)
    return rows


def _import_before(checkout: Path):
    """``mi_normalmap.tangents`` of another checkout (e.g. ``/work/main``), imported beside
    this one: its package copied to a temporary directory as ``mi_normalmap_before`` (the
    package imports itself relatively), so both run in this process, interleaved."""
    import importlib
    import shutil

    src = Path(checkout) / "mi_normalmap"
    if not (src / "tangents" / "api.py").is_file():
        raise SystemExit(f"--before {checkout}: no mi_normalmap/tangents/api.py there")
    import hashlib

    # a fixed directory per checkout: Numba's on-disk cache (keyed on the copied files'
    # path and time stamps, which copytree keeps) serves the next run too
    tag = hashlib.sha1(str(src.resolve()).encode()).hexdigest()[:12]
    root = Path(tempfile.gettempdir()) / f"tangents_before_{tag}"
    shutil.copytree(src, root / "mi_normalmap_before", dirs_exist_ok=True,
                    ignore=shutil.ignore_patterns("__pycache__"))
    sys.path.insert(0, str(root))
    mod = importlib.import_module("mi_normalmap_before.tangents")
    # the copy has no ahead-of-time build (its name differs), so below the lazy-load size it
    # would key its cache by BLAKE2b (~2 / 24 ms at 10k / 100k triangles) where this checkout
    # hashes with its compiled kernels: load the copy's (Numba's JIT) so both hash alike
    topology = importlib.import_module("mi_normalmap_before.tangents.topology")
    if hasattr(topology, "_kernels"):
        topology._kernels(load=True)
    return mod


def repeated_kernels(calls: dict, repeats: int, tris: int, inputs) -> list[dict]:
    """The kernels of the repeated calls ("cached", "caller-held"), interleaved: per kernel
    (in launch order) its size, IR operations and the minimum and median execution time
    (Dr.Jit's kernel history) over ``repeats`` calls, the wall time of the call, and the
    cache key of ``inputs`` alone (``topology_key``, the hash the cached call computes)."""
    import drjit as dr

    from mi_normalmap.tangents.inputs import check_arrays
    from mi_normalmap.tangents.topology import topology_key

    arrays = check_arrays(*inputs, where="benchmark", finite=False, face_range=False)
    calls = dict(calls, key=lambda: topology_key(*arrays))

    names = [n for n in ("cached", "caller-held", "key") if n in calls]
    runs = {n: [] for n in names}
    walls = {n: [] for n in names}
    for n in names:                  # the rounds before ended with the cache cleared (numpy)
        calls[n]()
    for _ in range(repeats):
        for n in names:
            dr.sync_thread()
            t0 = time.perf_counter()
            runs[n].append(_kernels(calls[n])[1])
            walls[n].append(1e3 * (time.perf_counter() - t0))
    rows = []
    for n in names:
        k = len(runs[n][0]) if n != "key" else 0
        if any(len(r) != k for r in runs[n]) and n != "key":
            raise RuntimeError(f"{n}: the repeated calls launched different kernels")
        for i in range(k):
            t = [r[i]["execution_time"] for r in runs[n]]
            rows.append(dict(call=n, triangles=tris, kernel=i + 1, size=runs[n][0][i]["size"],
                             ops=runs[n][0][i]["operation_count"], min_ms=min(t),
                             median_ms=statistics.median(t)))
        rows.append(dict(call=n, triangles=tris, kernel="call", size=None, ops=None,
                         min_ms=min(walls[n]), median_ms=statistics.median(walls[n])))
    return rows


def _print_repeated_kernels(rows):
    if not rows:
        return
    print("\n== Repeated calls, kernel by kernel (Dr.Jit kernel history; min / median ms; "
          "'call': the whole call's wall time while recording) ==")
    for r in rows:
        what = (f"kernel {r['kernel']}: size {r['size']:>9,} ops {r['ops']:>4}"
                if r["size"] is not None else
                f"{'topology_key alone' if r['call'] == 'key' else 'whole call':<33}")
        print(f"{r['triangles']:>10,} {r['call']:<12} {what}  {r['min_ms']:7.2f} / "
              f"{r['median_ms']:7.2f}")


def _fresh_process(inputs_path: Path, jit: bool = False) -> dict:
    """Times, in a new Python process: imports + set_variant, the Numba import and cache
    load, and the first ``corner_tangents`` call on the mesh of ``inputs_path``; ``jit``:
    the compiled kernels on Numba's JIT (``MI_NORMALMAP_AOT=0``), not built ahead of time."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_fresh-child",
           "--_inputs", str(inputs_path)]
    env = {k: v for k, v in os.environ.items() if k != "MI_NORMALMAP_AOT"}
    if jit:
        env["MI_NORMALMAP_AOT"] = "0"
    res = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT, env=env)
    return json.loads(res.stdout.strip().splitlines()[-1])


def _fresh_child(inputs_path: str) -> None:
    t0 = time.perf_counter()
    import mi_normalmap
    from mi_normalmap import tangents

    mi_normalmap.set_variant("llvm_ad_rgb")
    import_ms = 1e3 * (time.perf_counter() - t0)
    with np.load(inputs_path) as z:
        inputs = tuple(z[k] for k in ("positions", "uvs", "faces", "normals"))
    t0 = time.perf_counter()
    tangents.corner_tangents(*inputs)
    first_ms = 1e3 * (time.perf_counter() - t0)
    numba_loaded = "numba" in sys.modules
    from mi_normalmap import _aot

    kernels = _aot.status(_aot.KERNEL_MODULES[0])
    tangents.clear_topology_cache()
    t0 = time.perf_counter()
    tangents.corner_tangents(*inputs)                 # a new mesh in the same process
    second_ms = 1e3 * (time.perf_counter() - t0)
    # Numba's import and cache load alone, measured in a third process
    code = ("import os, time; os.environ['MI_NORMALMAP_AOT'] = '0'; "
            "t=time.perf_counter(); import numba; "
            "from mi_normalmap.tangents import topology_kernels as k; "
            "k.weld, k.tri_flags, k.pair_edges, k.group_roots, k.outputs; "
            "print(1e3*(time.perf_counter()-t))")
    numba_ms = float(subprocess.run([sys.executable, "-c", code], capture_output=True,
                                    text=True, check=True).stdout.split()[-1])
    print(json.dumps({"import_ms": import_ms, "first_ms": first_ms, "numba_ms": numba_ms,
                      "second_ms": second_ms, "numba_loaded": numba_loaded,
                      "kernels": kernels}))


def _print_first_call(rows):
    print("\n== End to end: corner_tangents(P, UV, F, normals=N, method='mikktspace') on a "
          "torus, llvm_ad_rgb ==")
    head = (f"{'triangles':>10} {'call':<24} {'median ms':>10} {'vs numpy':>9} "
            f"{'CPU ms':>8} {'peak MB':>8}  note")
    print(head)
    print("-" * len(head))
    for r in rows:
        mem = f"{r['peak_mem_mb']:.0f}" if "peak_mem_mb" in r else ""
        cpu = f"{r['device_ms']:.1f}" if "device_ms" in r else ""
        print(f"{r['triangles']:>10,} {r['method']:<24} {r['time_ms']:>10.1f} "
              f"{r['speedup_vs_numpy']:>8.1f}x {cpu:>8} {mem:>8}  {r['note']}")
    print("  CPU ms: process CPU time per call (all threads; Dr.Jit runs 2), median: what the "
          "call costs whatever the machine's load")
    for name, what in FIRST_CALL_CONFIGS.items():
        print(f"  {name}: {what}")
    big = [r for r in rows if r["triangles"] >= 10**6]
    if big:
        get = {r["method"]: r for r in big}
        new, cached = get["new mesh"], get["cached"]
        print(f"targets (1M): new mesh <= 250 ms: {'PASS' if new['time_ms'] <= 250 else 'FAIL'}"
              f" ({new['time_ms']:.0f} ms); >= 8x numpy: "
              f"{'PASS' if new['speedup_vs_numpy'] >= 8 else 'FAIL'} "
              f"({new['speedup_vs_numpy']:.1f}x); cached <= 35 ms: "
              f"{'PASS' if cached['time_ms'] <= 35 else 'FAIL'} ({cached['time_ms']:.1f} ms); "
              f"caller-held <= 35 ms: {'PASS' if get['caller-held']['time_ms'] <= 35 else 'FAIL'}"
              f" ({get['caller-held']['time_ms']:.1f} ms)")
    for size in sorted({r["triangles"] for r in rows}):
        get = {r["method"]: r for r in rows if r["triangles"] == size}
        if "cached, before" in get:
            print(f"same run, {size:,} triangles: cached {get['cached']['time_ms']:.1f} ms = "
                  f"{get['cached']['time_ms'] / get['cached, before']['time_ms']:.3f}x the "
                  f"--before checkout's ({get['cached, before']['time_ms']:.1f} ms); "
                  f"caller-held {get['caller-held']['time_ms']:.1f} ms = "
                  f"{get['caller-held']['time_ms'] / get['caller-held, before']['time_ms']:.3f}x "
                  f"({get['caller-held, before']['time_ms']:.1f} ms)")


def speed(args: argparse.Namespace) -> list[dict]:
    """Section 1: the big torus (see the module docstring)."""
    import drjit as dr  # noqa: F401  (imported after DRJIT_CACHE_DIR is set)

    from mi_normalmap import meshes, tangents

    nu, nv = args.torus
    mesh = torus(nu, nv)
    inputs = as_inputs(mesh)
    tris = inputs[2].shape[0]
    def build():
        topo = tangents.TangentTopology.build(*inputs)
        topo.sum_plan()                   # the gather plan of the Dr.Jit sums (lazy otherwise)
        return topo

    prep, topo = _time(build, max(1, args.repeats // 3))
    inputs_path = Path(tempfile.mkdtemp(prefix="tangents_bench_")) / "torus.npz"
    np.savez(inputs_path, **dict(zip(("positions", "uvs", "faces", "normals"), inputs)))
    dev_inputs = _device_inputs(inputs)
    rows, results, kernel_rows = [], {}, []
    V = inputs[0].shape[0]
    for method in tangents.METHODS:
        kwargs = dict(method=method, topology=topo if method == "mikktspace" else None)
        call = lambda: tangents.corner_tangents(*inputs, **kwargs)  # noqa: E731
        t0 = time.perf_counter()
        _, launched = _kernels(call)
        first = time.perf_counter() - t0
        compile_ms = sum(k.get("backend_time", 0.0) for k in launched if not k["cache_hit"])
        for _ in range(WARMUP - 1):
            call()
        warm, results[method] = _time(call, args.repeats)
        kernel_rows += kernel_profile(call, args.repeats, V, tris, method)
        device = _device_time(tangents, dev_inputs, kwargs, args.repeats)
        rows.append(dict(section="speed", mesh="torus", segments=nu, triangles=tris,
                         method=method, time_ms=1e3 * warm, device_ms=1e3 * device,
                         first_call_ms=1e3 * first, compile_ms=compile_ms,
                         prep_ms=1e3 * prep if method == "mikktspace" else 0.0,
                         triangles_per_s=tris / warm, peak_mem_mb=_child_rss(inputs_path, method),
                         mem_kind="peak RSS (VmHWM)", **accuracy(mesh, results[method])))
    numpy_call = lambda: tangents.corner_tangents(*inputs, method="mikktspace",  # noqa: E731
                                                  topology=topo, backend="numpy")
    np_time, np_out = _time(numpy_call, max(3, args.repeats // 3))
    tracemalloc.start()
    tangents.corner_tangents(*inputs, method="mikktspace", backend="numpy")
    np_peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    np_rss = _child_rss(inputs_path, "numpy")
    rows.append(dict(section="speed", mesh="torus", segments=nu, triangles=tris, method="numpy",
                     time_ms=1e3 * np_time, first_call_ms=float("nan"), prep_ms=1e3 * prep,
                     triangles_per_s=tris / np_time, peak_mem_mb=np_rss,
                     mem_kind=f"peak RSS (VmHWM); tracemalloc {np_peak:.0f} MB",
                     **accuracy(mesh, np_out)))
    for row in rows:
        row["speedup_vs_numpy"] = np_time / (row["time_ms"] / 1e3)
    mk = results["mikktspace"]
    agree_deg = float(angle_deg(mk[..., :3].reshape(-1, 3).astype(np.float64),
                                np_out[..., :3].reshape(-1, 3).astype(np.float64)).max())
    same_w = bool(np.array_equal(mk[..., 3], np_out[..., 3]))
    positions, uvs, faces, normals = inputs
    tri_mesh = meshes.TriMesh(positions, faces, uvs, normals)
    split_time, split = _time(lambda: meshes.split_vertices(tri_mesh, mk),
                              max(1, args.repeats // 3))
    _print_speed(rows, prep, agree_deg, same_w, split_time, split[0].vertex_count, inputs)
    _print_kernels(kernel_rows)
    return rows + kernel_rows


def _print_speed(rows, prep, agree_deg, same_w, split_time, split_vertices, inputs):
    tris = inputs[2].shape[0]
    print(f"\n== Speed: torus, {tris:,} triangles, {inputs[0].shape[0]:,} vertices, llvm_ad_rgb ==")
    print(f"topology (TangentTopology.build + sum_plan, compiled builder, held per mesh): "
          f"{1e3 * prep:.0f} ms")
    head = (f"{'method':<11} {'warm ms':>9} {'device ms':>10} {'first ms':>9} "
            f"{'compile':>8} {'Mtri/s':>8} {'vs numpy':>9}  peak memory")
    print(head)
    print("-" * len(head))
    for r in rows:
        first = "" if r["method"] == "numpy" else f"{r['first_call_ms']:.0f}"
        device = "" if r["method"] == "numpy" else f"{r['device_ms']:.1f}"
        comp = "" if r["method"] == "numpy" else f"{r['compile_ms']:.0f}"
        print(f"{r['method']:<11} {r['time_ms']:>9.1f} {device:>10} {first:>9} {comp:>8} "
              f"{r['triangles_per_s'] / 1e6:>8.1f} {r['speedup_vs_numpy']:>8.1f}x  "
              f"{r['peak_mem_mb']:.0f} MB ({r['mem_kind']})")
    print("warm: corner_tangents, numpy in/out; device: corner_tangents_dr on Dr.Jit arrays "
          "(validate=False); first: first call, cold kernel cache; compile: its LLVM "
          "compilation (ms)")
    mk = next(r for r in rows if r["method"] == "mikktspace")
    print(f"mikktspace vs numpy baseline: max angle {agree_deg:.2e} deg, identical w: {same_w}")
    print(f"targets: mikktspace <= 60 ms: {'PASS' if mk['time_ms'] <= 60 else 'FAIL'} "
          f"({mk['time_ms']:.1f} ms); >= 20x numpy: "
          f"{'PASS' if mk['speedup_vs_numpy'] >= 20 else 'FAIL'} ({mk['speedup_vs_numpy']:.0f}x)")
    print(f"split_vertices on the mikktspace result: {split_time:.2f} s "
          f"({inputs[0].shape[0]:,} -> {split_vertices:,} vertices)")


def _print_kernels(rows):
    print("\n== Where a warm corner_tangents call's time goes (kernel history, median ms) ==")
    head = f"{'method':<11} {'kernel':<48} {'size':>9} {'IR ops':>7} {'ms':>7}"
    print(head)
    print("-" * len(head))
    for r in rows:
        size = f"{r['kernel_size']:,}" if "kernel_size" in r else ""
        ops = r.get("kernel_ops", "")
        print(f"{r['method']:<11} {r['kernel']:<48} {size:>9} {ops:>7} {r['time_ms']:>7.1f}")


def accuracy_sweep(args: argparse.Namespace) -> list[dict]:
    """Section 2: UV sphere and torus against their analytic tangents."""
    from mi_normalmap import tangents

    rows = []
    for name, build in (("sphere", uv_sphere), ("torus", lambda n: torus(n, max(n // 2, 2)))):
        for n in args.segments:
            mesh = build(n)
            inputs = as_inputs(mesh)
            for method in tangents.METHODS:
                call = lambda: tangents.corner_tangents(*inputs, method=method)  # noqa: E731
                for _ in range(WARMUP):
                    call()
                t, corner = _time(call, 3 if args.quick else 5)
                rows.append(dict(section="accuracy", mesh=name, segments=n,
                                 triangles=inputs[2].shape[0], method=method, time_ms=1e3 * t,
                                 **accuracy(mesh, corner)))
    _print_accuracy(rows)
    return rows


def _print_accuracy(rows):
    print("\n== Accuracy vs analytic normalize(dp/du): angular error in degrees "
          "(all / interior / seam / pole corners); w: fraction of wrong signs ==")
    head = (f"{'mesh':<7}{'n':>5} {'tris':>8} {'method':<11}{'ms':>8} {'mean':>8} {'max':>8} "
            f"{'int max':>8} {'seam mean':>10} {'seam max':>9} {'pole mean':>10} {'pole max':>9} "
            f"{'w wrong':>8}")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['mesh']:<7}{r['segments']:>5} {r['triangles']:>8} {r['method']:<11}"
              f"{r['time_ms']:>8.1f} {r['err_mean_deg']:>8.3f} {r['err_max_deg']:>8.3f} "
              f"{r['interior_max_deg']:>8.3f} {r['seam_mean_deg']:>10.3f} "
              f"{r['seam_max_deg']:>9.3f} {r['pole_mean_deg']:>10.3f} {r['pole_max_deg']:>9.3f} "
              f"{r['w_wrong_frac']:>8.3f}")


# ---------------------------------------------------------------------------------------
# Output
# ---------------------------------------------------------------------------------------
def write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS, restval="")
        writer.writeheader()
        for r in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def read_csv(path: Path) -> list[dict]:
    def parse(v):
        try:
            return float(v)
        except ValueError:
            return v
    with open(path, newline="") as f:
        return [{k: parse(v) for k, v in r.items()} for r in csv.DictReader(f)]


def plot(rows: list[dict], path: Path) -> None:
    """The chart, drawn from ``rows`` as read back from the CSV (so it is reproducible)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    speed_rows = [r for r in rows if r["section"] == "speed"]
    acc = [r for r in rows if r["section"] == "accuracy"]
    methods = list(dict.fromkeys(r["method"] for r in acc))
    colors = dict(zip(methods + ["numpy"], plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    kernel_rows = [r for r in rows if r["section"] == "kernels"]
    meta = [r for r in rows if r["section"] == "meta"]
    first_rows = [r for r in rows if r["section"] == "first_call"]
    fig, axes = plt.subplots(2, 4, figsize=(24, 9.5))
    _plot_first_call(axes[0, 0], first_rows)
    _plot_first_call_table(axes[1, 0], first_rows)
    axes = np.concatenate([axes[:, 1:3], axes[:, 3:]], axis=1)    # the panels as before

    ax = axes[0, 0]
    names = [r["method"] for r in speed_rows]
    x = np.arange(len(names))
    warm = ax.bar(x - 0.2, [r["time_ms"] for r in speed_rows], 0.4,
                  color=[colors.get(n, "gray") for n in names], label="numpy in/out")
    device = [r["device_ms"] if isinstance(r["device_ms"], float) else np.nan for r in speed_rows]
    ax.bar(x + 0.2, device, 0.4, color=[colors.get(n, "gray") for n in names], alpha=0.45,
           hatch="//", label="Dr.Jit in/out (corner_tangents_dr)")
    for b, r in zip(warm, speed_rows):
        ax.annotate(f"{r['time_ms']:.0f} ms\n{r['speedup_vs_numpy']:.0f}x",
                    (b.get_x() + b.get_width() / 2, b.get_height()), ha="center", va="bottom",
                    fontsize=8)
    ax.axhline(60, color="k", ls=":", lw=1, label="target 60 ms")
    ax.set_xticks(x, names)
    ax.set_yscale("log")
    ax.set_ylim(top=4 * max(r["time_ms"] for r in speed_rows))     # room for the labels
    ax.set_ylabel("time per call (ms, warm median, log)")
    tris = int(speed_rows[0]["triangles"]) if speed_rows else 0
    ax.set_title(f"Speed: torus, {tris:,} triangles, llvm_ad_rgb (labels: x faster than numpy)",
                 fontsize=10)
    ax.legend(loc="upper left", fontsize=8)

    _plot_kernels(axes[0, 1], kernel_rows, methods, plt)

    for ax, mesh in ((axes[1, 0], "sphere"), (axes[1, 1], "torus")):
        for m in methods:
            rs = sorted((r for r in acc if r["mesh"] == mesh and r["method"] == m),
                        key=lambda r: r["segments"])
            t = [r["time_ms"] for r in rs]
            mean = [max(r["interior_mean_deg"], 1e-6) for r in rs]
            ax.plot(t, mean, "o-", color=colors[m], label=f"{m} mean")
            ax.plot(t, [max(r["interior_max_deg"], 1e-6) for r in rs], "s--", color=colors[m],
                    alpha=0.6, label=f"{m} max")
            for r, y in list(zip(rs, mean))[:: max(1, len(rs) // 4)]:
                ax.annotate(str(int(r["segments"])), (r["time_ms"], y), fontsize=7,
                            xytext=(2, 2), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("time per corner_tangents call (ms, end to end, log)")
        ax.set_ylabel("interior-corner error vs analytic dp/du (deg, log)")
        ax.set_title(f"Accuracy: UV {mesh}, interior corners (labels: segments)")
        ax.legend(fontsize=7, ncol=2)

    ax = axes[0, 2]
    for mesh, marker in (("sphere", "o"), ("torus", "^")):
        for m in methods:
            rs = sorted((r for r in acc if r["mesh"] == mesh and r["method"] == m),
                        key=lambda r: r["segments"])
            n = [r["segments"] for r in rs]
            ax.plot(n, [max(r["seam_max_deg"], 1e-6) for r in rs], marker + "-",
                    color=colors[m], label=f"{mesh} seam, {m}")
            if mesh == "sphere":
                ax.plot(n, [max(r["pole_max_deg"], 1e-6) for r in rs], marker + ":",
                        color=colors[m], alpha=0.6, label=f"sphere pole, {m}")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("segments")
    ax.set_ylabel("max angular error (deg, log)")
    ax.set_title("Seam and pole corners (max error)")
    ax.legend(fontsize=6, ncol=2)
    _plot_summary(axes[1, 2], speed_rows, meta)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_first_call(ax, rows):
    """The headline: the end-to-end first call on a new mesh, per size, against numpy."""
    if not rows:
        ax.axis("off")
        return
    shown = ["new mesh", "cached", "caller-held", "numpy topology", "numpy"]
    sizes = sorted({int(r["triangles"]) for r in rows})
    width = 0.8 / len(shown)
    cmap = ["tab:red", "tab:orange", "tab:olive", "tab:gray", "tab:blue"]
    for j, name in enumerate(shown):
        ys = []
        for n in sizes:
            r = next((r for r in rows if int(r["triangles"]) == n and r["method"] == name), None)
            ys.append(r["time_ms"] if r else np.nan)
        bars = ax.bar(np.arange(len(sizes)) + (j - len(shown) / 2 + 0.5) * width, ys, width,
                      color=cmap[j], label=name)
        for b, n in zip(bars, sizes):
            r = next((r for r in rows if int(r["triangles"]) == n and r["method"] == name), None)
            if r and name in ("new mesh", "cached"):
                ax.annotate(f"{r['time_ms']:.0f}\n{r['speedup_vs_numpy']:.0f}x",
                            (b.get_x() + b.get_width() / 2, b.get_height()), ha="center",
                            va="bottom", fontsize=7)
    ax.axhline(250, color="k", ls=":", lw=1, label="target 250 ms (1M, new mesh)")
    ax.axhline(35, color="k", ls="--", lw=0.8, label="target 35 ms (1M, cached)")
    ax.set_xticks(range(len(sizes)), [f"{n:,}" for n in sizes])
    ax.set_xlabel("triangles (torus)")
    ax.set_yscale("log")
    ax.set_ylabel("ms per call, end to end (median, log)")
    ax.set_title("corner_tangents(P, UV, F, normals=N), mikktspace: first call on a new mesh\n"
                 "(labels: ms, x faster than the numpy baseline in the same run)", fontsize=10)
    ax.legend(fontsize=7, loc="upper left")


def _plot_first_call_table(ax, rows):
    ax.axis("off")
    lines = ["End to end, mikktspace (median ms, x numpy, peak MB)", ""]
    for r in rows:
        mem = r.get("peak_mem_mb")
        mem = f" {mem:.0f} MB" if isinstance(mem, float) and mem == mem else ""
        lines.append(f"{int(r['triangles']):>9,} {r['method']:<22} {r['time_ms']:8.1f} "
                     f"{r['speedup_vs_numpy']:6.1f}x{mem}")
    ax.text(0, 1, "\n".join(lines), va="top", family="monospace", fontsize=7.5)


def _plot_kernels(ax, kernel_rows, methods, plt):
    """Stacked horizontal bars: a warm call of each method, kernel by kernel, plus the rest."""
    shades = plt.get_cmap("tab20c").colors
    for y, m in enumerate(methods):
        left = 0.0
        rs = [r for r in kernel_rows if r["method"] == m]
        for i, r in enumerate(rs):
            rest = str(r["kernel"]).startswith("rest")
            w = max(float(r["time_ms"]), 0.0)
            ax.barh(y, w, left=left, color="lightgray" if rest else shades[i % 4],
                    edgecolor="k", lw=0.5)
            if w > 3:
                label = "host" if rest else str(r["kernel"]).split(":")[1].strip()
                ax.text(left + w / 2, y, f"{label}\n{w:.0f}", ha="center", va="center",
                        fontsize=7)
            left += w
    ax.axvline(60, color="k", ls=":", lw=1, label="target 60 ms")
    ax.set_yticks(range(len(methods)), methods)
    ax.invert_yaxis()
    ax.set_xlabel("ms per warm corner_tangents call (medians; host = wall - kernels)")
    ax.set_title("Where the time goes: kernels (vertex / face / group-pair / corner) + host",
                 fontsize=10)
    ax.legend(loc="lower right", fontsize=8)


def _plot_summary(ax, speed_rows, meta):
    ax.axis("off")
    tris = int(speed_rows[0]["triangles"]) if speed_rows else 0
    lines = [f"Speed summary (torus, {tris:,} triangles, llvm_ad_rgb)", ""]
    for r in speed_rows:
        dev = "" if r["method"] == "numpy" else f", Dr.Jit in/out {r['device_ms']:.0f} ms"
        lines.append(f"{r['method']:<11} {r['time_ms']:7.1f} ms numpy in/out{dev}, "
                     f"{r['speedup_vs_numpy']:.0f}x numpy")
    mk = next((r for r in speed_rows if r["method"] == "mikktspace"), None)
    if mk is not None:
        lines += ["", f"topology (cached per mesh): {mk['prep_ms']:.0f} ms",
                  f"first call incl. compilation: {mk['first_call_ms']:.0f} ms "
                  f"(LLVM {mk['compile_ms']:.0f} ms)"]
    lines += [""] + [str(r["note"]) for r in meta]
    ax.text(0, 1, "\n".join(lines), va="top", family="monospace", fontsize=8.5)


def _parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small meshes, few repeats")
    ap.add_argument("--out", type=Path, default=None,
                    help="output directory (default docs/img; --quick: a temporary directory)")
    ap.add_argument("--repeats", type=int, default=None,
                    help="timed calls per method after warm-up (default 15; --quick 5)")
    ap.add_argument("--replot", action="store_true",
                    help="only redraw the PNG from the CSV already in --out (no measurements)")
    ap.add_argument("--_memory-child", dest="memory_child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_inputs", dest="inputs", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--_fresh-child", dest="fresh_child", action="store_true",
                    help=argparse.SUPPRESS)
    ap.add_argument("--first-call-only", action="store_true",
                    help="only the end-to-end first-call section (printed, no CSV/PNG)")
    ap.add_argument("--before", type=Path, default=None, metavar="CHECKOUT",
                    help="also time the repeated calls with the mi_normalmap package of "
                         "another checkout (e.g. /work/main), interleaved in the same rounds")
    args = ap.parse_args(argv)
    args.repeats = args.repeats or (5 if args.quick else 15)
    if args.repeats < 3:
        ap.error(f"--repeats={args.repeats}: need at least 3 for a median")
    args.torus = QUICK_TORUS if args.quick else FULL_TORUS
    args.segments = QUICK_SEGMENTS if args.quick else FULL_SEGMENTS
    return args


def main(argv=None) -> int:
    args = _parse(argv)
    if args.memory_child is not None:
        _memory_child(args.memory_child, args.inputs)
        return 0
    if args.fresh_child:
        _fresh_child(args.inputs)
        return 0
    out = args.out or (Path(tempfile.mkdtemp(prefix="tangents_bench_")) if args.quick
                       else ROOT / "docs" / "img")
    out.mkdir(parents=True, exist_ok=True)
    csv_path, png_path = out / "tangents_speed_accuracy.csv", out / "tangents_speed_accuracy.png"
    if args.replot:
        plot(read_csv(csv_path), png_path)
        print(f"wrote {png_path}")
        return 0
    # A cold kernel cache, so that "first call" is tracing + compilation (before drjit loads).
    os.environ["DRJIT_CACHE_DIR"] = tempfile.mkdtemp(prefix="drjit_cache_")
    import mi_normalmap

    mi_normalmap.set_variant("llvm_ad_rgb")
    load = os.getloadavg()[0]
    if args.first_call_only:
        first_call(args)
        print(f"load average {load:.2f} before / {os.getloadavg()[0]:.2f} after, "
              f"{os.cpu_count()} CPUs (shared machine)")
        return 0
    rows = first_call(args)
    rows += speed(args)
    rows.append(dict(section="meta", note=f"load average {load:.2f} before / "
                     f"{os.getloadavg()[0]:.2f} after the speed runs, {os.cpu_count()} CPUs "
                     f"(shared machine)"))
    rows += accuracy_sweep(args)
    write_csv(csv_path, rows)
    plot(read_csv(csv_path), png_path)
    print(f"\nwrote {csv_path}\nwrote {png_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
