"""Sweeps on a loaded scene: overhead, kernel reuse, frames per second, and error vs spp vs time.

    python benchmarks/batch.py [--frames 100] [--res 256] [--spp 16] [--rounds 20]
                               [--block 20] [--options] [--out out/bench_batch] [--no-dask]
                               [--no-chart] [--only-chart] [--only-bookkeeping]

1. Overhead (llvm_ad_rgb): ``--frames`` jobs of ``scenes/rotating.xml`` (the brick quad under
   ``tangentnormalmap``) at ``--res``, once a light sweep (``light.position``) and once a
   rotation sweep (``quad.rotate``), on one loaded :class:`~mi_normalmap.batch.SceneSession`.
   Paired blocks: each of ``--rounds`` rounds takes the next ``--block`` jobs and runs them as
   the hand loop a user writes for the same images (:func:`hand_loop`: the update as a
   Mitsuba value, ``params.update()``, ``mi.render``, the image as numpy; no files), the
   hand loop again (the control: an A/A comparison), and one
   :func:`mi_normalmap.batch.render_sweep` per arm into a new folder: "default" as a user
   calls it (EXR without compression + manifest row per job; on LLVM variants the inline
   writer: frame ``k``'s files written while frame ``k + 1``'s kernels run, the EXRs fsynced as
   a group at the manifest's sync), "no files" (the writing of its files taken out),
   "traced" (the default with ``freeze=False``: no frozen render, the default before session
   7; the default, ``freeze="auto"``, renders these sweeps frozen: recorded on the session
   once and replayed in every later block); with ``--options`` also "frozen"
   (``freeze=True``, which renders these sweeps as the default does), "before" (the
   default before session 5: a writer thread, each EXR fsynced before its rename), the writer
   thread with the group sync, a writer process, ZIP / RLE, the PNG preview, preview + ZIP and
   the default without any ``fsync``. Arms in a shuffled order per round. Per arm: the median over rounds of the
   ratio to the round's hand loops (the control to the first, a sweep to the mean of both)
   with a distribution-free 95 % interval, in wall time (the target) and in process CPU
   time; a HEADLINE line per sweep with the verdict against 5 % (:func:`verdict`). Beside
   it: the hand loop's image against the sweep's EXR of the same job, the sweeps' fixed
   cost per call, each file's cost alone, kernels compiled after the first job (Dr.Jit's
   kernel history over all sweep blocks), and the old way: the XML reloaded with ``$angle``
   for every frame.
2. Frames per second: a fresh sweep (scene load and first compile included), the warm sweep
   of 1., and a ``distributed.LocalCluster`` of 2 worker processes (1 thread each) on loopback,
   cold (workers load the scene and compile) and warm (scenes cached in the workers).
3. Error vs spp vs time: rotating.xml at 30 degrees (the brick quad) against the analytic
   reference (:mod:`mi_normalmap.reference`, 32 x 32 samples per pixel) over the pixels the quad
   fully covers, spp 1 to 1024 in ``llvm_ad_rgb`` at 64 x 64, and 1 to 256 in ``scalar_rgb`` at
   16 x 16 (our Python BSDFs run per sample in scalar variants: a 64 x 64 scalar frame at 1024
   spp would take hours here). Writes ``docs/img/spp_error_time.png`` and ``.csv``.
4. ``--only-bookkeeping``: a sweep of ``--noop-jobs`` jobs whose renderer does nothing, per
   job (files, header, manifest row), its resume, and one manifest append.
"""
from __future__ import annotations

import argparse
import gc
import os
import shutil
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SCENE = REPO / "scenes" / "rotating.xml"


def load_line() -> str:
    return f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs"


def light_jobs(n):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return [{"light.position": [float(0.8 * np.cos(a)), float(0.8 * np.sin(a)), 1.2]}
            for a in t]


def rotation_jobs(n, axis):
    return [{"quad.rotate": [*axis, float(a)]} for a in np.linspace(0, 360, n, endpoint=False)]


# ---------------------------------------------------------------------------------------
# 1. Overhead and kernels
# ---------------------------------------------------------------------------------------
def hand_loop(session, jobs, spp):
    """What a user writes for the same images without the sweep, on the session's loaded
    scene: :func:`hand_step` with the session's loaded transforms. Returns
    ``step(job) -> image``."""
    return hand_step(session.params, session.scene, spp, loaded_transforms(session.originals))


def hand_step(params, scene, spp, loaded):
    """``step(job) -> image``, the loop body a user writes: per job the same update as a
    Mitsuba value (``mi.Point3f`` for a light position; for ``SHAPE.rotate`` the rotation
    times ``loaded[SHAPE.to_world]``, the loaded transform), ``params.update()``,
    ``mi.render`` with the sweep's seed (0), and the image as a numpy array."""
    import mitsuba as mi

    def step(job):
        for key, value in job.items():
            if key.endswith(".rotate"):
                target = key[: -len(".rotate")] + ".to_world"
                *axis, angle = value
                params[target] = mi.ScalarTransform4f().rotate(axis, angle) @ loaded[target]
            else:
                params[key] = mi.Point3f(*value)
        params.update()
        return np.array(mi.render(scene, spp=spp, seed=0))

    return step


def loaded_transforms(values) -> dict:
    """``{name: mi.ScalarTransform4f}`` of the ``.to_world`` entries of ``values`` (traverse
    name -> loaded value), as :func:`hand_step` composes rotations with them."""
    import mitsuba as mi

    return {k: mi.ScalarTransform4f(np.array(v.matrix, dtype=np.float64).reshape(4, 4))
            for k, v in values.items() if k.endswith(".to_world")}


def _mitsuba_values(session, jobs):
    """Each job's updates as the Mitsuba values of the sweep's own conversion (for
    ``batch_writer.py``)."""
    return [{k if not k.endswith(".rotate") else k[:-7] + ".to_world": session._convert(k, v)
             for k, v in j.updates.items()} for j in jobs]


def bare_block(session, jobs, spp) -> tuple[float, float, np.ndarray]:
    """Wall and CPU seconds per frame of :func:`hand_loop` over ``jobs`` (the first image)."""
    import drjit as dr

    step = hand_loop(session, jobs, spp)
    dr.sync_thread()
    start, cpu = time.perf_counter(), _cpu()
    first = None
    for job in jobs:
        image = step(job)
        first = image if first is None else first
    wall, used = time.perf_counter() - start, _cpu() - cpu
    _restore(session)
    return wall / len(jobs), used / len(jobs), first


def _restore(session) -> None:
    """The swept parameters back to their loaded values (after a hand loop; not timed)."""
    from mi_normalmap.batch.session import _copy

    for target, value in session.originals.items():
        session.params[target] = _copy(value)
    session.params.update()
    session._touched = set()


#: The arms of the overhead comparison: name -> keywords of render_sweep; ``None`` = the
#: same sweep with the writing of its files taken out. :data:`ALWAYS` always run; the others
#: with ``--options``.
OPTIONS = {
    "default": {},
    "no files": None,
    "traced": {"freeze": False},  # the default before session 7: never frozen
    "frozen": {"freeze": True},  # these sweeps render frozen by default (freeze="auto") too
    # the sweep's default before the group sync: a writer thread, each EXR fsynced before its
    # rename (local.SYNC_EACH_FRAME)
    "before": {"writer": "thread", "_frame_fsync": True},
    "thread": {"writer": "thread"},
    "process": {"writer": "process"},
    "zip": {"compression": "zip"},
    "rle": {"compression": "rle"},
    "preview": {"preview": True},
    "preview+zip": {"preview": True, "compression": "zip"},
    "no fsync": {"_no_fsync": True},  # the patch reaches this process only
    "no crc": {"_no_crc": True},  # the header's pixels_crc32 not computed (this process only)
    "no fadvise": {"_no_fadvise": True},  # no early write-back request per EXR (same)
}
#: Arms that always run (the others with ``--options``).
ALWAYS = ("default", "no files", "traced")
#: The control arm: the hand loop run a second time in the same round (an A/A comparison:
#: its ratio to the first must be 1 within the interval, else the run cannot resolve 5 %).
CONTROL = "bare again"


def _cpu() -> float:
    """CPU seconds of this process (all its threads) and of its reaped children (a writer
    process is reaped before render_sweep returns)."""
    t = os.times()
    return time.process_time() + t.children_user + t.children_system


def _timed_sweep(option, jobs, folder, args, session):
    """One render_sweep of ``jobs`` into a new ``folder`` with the keywords of ``option``:
    wall and CPU seconds per frame, and the bytes written per frame."""
    from mi_normalmap import _util, batch
    from mi_normalmap.batch import frames, local

    kw = dict(OPTIONS[option] or {})
    real_write, real_fsync, real_each = local.write_frame, _util.os.fsync, local.SYNC_EACH_FRAME
    if OPTIONS[option] is None:  # updates, keys, manifest rows only (the default's writer)
        local.write_frame = lambda out_dir, job, key, ctx, *rest, **kw: frames._row(
            job, "rendered", key, ctx)
    if kw.pop("_no_fsync", False):
        _util.os.fsync = lambda fd: None
    real_crc, real_exr_file = frames.pixels_crc32, frames._write_exr_file
    if kw.pop("_no_crc", False):
        frames.pixels_crc32 = lambda image: "00000000"
    if kw.pop("_no_fadvise", False):
        frames._write_exr_file = lambda f, data, sync: f.write(data)
    local.SYNC_EACH_FRAME = kw.pop("_frame_fsync", False)
    shutil.rmtree(folder, ignore_errors=True)  # a user's sweep into a new folder
    try:
        start, cpu0 = time.perf_counter(), _cpu()
        manifest = batch.render_sweep(SCENE, jobs, folder, spp=args.spp, session=session,
                                      progress=False, params=session.load_params, **kw)
        wall, used = time.perf_counter() - start, _cpu() - cpu0
    finally:
        local.write_frame, _util.os.fsync = real_write, real_fsync
        local.SYNC_EACH_FRAME, frames.pixels_crc32 = real_each, real_crc
        frames._write_exr_file = real_exr_file
    assert manifest.ok and manifest.count("rendered") == len(jobs)
    size = sum(p.stat().st_size for p in folder.iterdir() if p.suffix in (".exr", ".png"))
    return wall / len(jobs), used / len(jobs), size / len(jobs)


def _ci(values):
    """(median, low, high) of ``values`` with the distribution-free interval of _harness."""
    from _harness import median_ci

    return median_ci(values)


def overhead(kind, jobs, args, session, options):
    """Paired blocks: per round, ``--block`` consecutive jobs of ``jobs`` (the next block
    every round, cycling), run as the hand loop, as the hand loop again (the control), and
    as one render_sweep per entry of ``options`` (each into a new folder), in a shuffled
    order (fixed seed). Per arm the per-round ratios (wall and CPU time) to the round's hand
    loops (the control: to the first; a sweep: to the mean of the two), their median and a
    distribution-free 95 % interval."""
    import random

    import drjit as dr
    from mi_normalmap import batch

    sweep_jobs = batch.normalize_jobs(jobs, spp=args.spp)
    session.prepare({k for j in sweep_jobs for k in j.updates})
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    session.render(sweep_jobs[0])  # compile (or load from the disk cache)
    session.reset()
    first = {k["hash"] for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT}
    out = Path(args.out) / kind
    shutil.rmtree(out, ignore_errors=True)
    arms = ["bare", CONTROL, *options]
    wall = {a: [] for a in arms}
    cpu = {a: [] for a in arms}
    sizes = {o: 0.0 for o in options}
    history = {o: [] for o in options}
    rng = random.Random(1)
    block = min(args.block, len(jobs))
    check = None
    for r in range(args.rounds):
        lo = (r * block) % len(jobs)
        part = [jobs[(lo + i) % len(jobs)] for i in range(block)]
        order = arms[:]
        rng.shuffle(order)
        for name in order:
            gc.collect()  # no collection of an earlier block's garbage inside this one
            if name in ("bare", CONTROL):
                w, c, image = bare_block(session, part, args.spp)
                check = (image, r) if name == "bare" else check
            else:
                dr.kernel_history()
                folder = out / name.replace(" ", "_").replace("+", "_")
                w, c, sizes[name] = _timed_sweep(name, part, folder, args, session)
                history[name] += [k for k in dr.kernel_history()
                                  if k["type"] == dr.KernelType.JIT]
            wall[name].append(w)
            cpu[name].append(c)
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    # fairness: the hand loop's image of the last round's first job against the sweep's EXR
    from mi_normalmap.io.exr import read_exr

    diff = {o: float(np.max(np.abs(read_exr(out / o / "frame_0000.exr")[0] - check[0])))
            for o in ("default", "traced", "frozen") if o in options}
    rows = {}
    # the control against the first hand loop; the sweeps against the mean of the round's two
    # hand loops (half the variance of one)
    base_w = [(a + b) / 2 for a, b in zip(wall["bare"], wall[CONTROL])]
    base_c = [(a + b) / 2 for a, b in zip(cpu["bare"], cpu[CONTROL])]
    for o in [CONTROL, *options]:
        bw, bc = (wall["bare"], cpu["bare"]) if o == CONTROL else (base_w, base_c)
        rw = _ci([a / b - 1 for a, b in zip(wall[o], bw)])
        rc = _ci([a / b - 1 for a, b in zip(cpu[o], bc)])
        rows[o] = {"ms": statistics.median(wall[o]) * 1e3,
                   "cpu_ms": statistics.median(cpu[o]) * 1e3, "wall": rw, "cpu": rc,
                   "bytes": sizes.get(o, 0.0), "fps": 1 / statistics.median(wall[o])}
    # the change against the way before, paired per round (default / before - 1)
    vs_before = (_ci([a / b - 1 for a, b in zip(wall["default"], wall["before"])])
                 if "default" in wall and "before" in wall else None)
    return {"kind": kind, "bare_ms": statistics.median(wall["bare"]) * 1e3, "options": rows,
            "vs_before": vs_before,
            "bare_cpu_ms": statistics.median(cpu["bare"]) * 1e3, "block": block,
            "rounds": args.rounds, "image_diff": diff,
            "kernels": {o: {"compiled": sum(not k["cache_hit"] for k in h),
                            "new": len({k["hash"] for k in h} - first), "launches": len(h)}
                        for o, h in history.items() if o in ("default", "traced", "frozen")}}


def verdict(r, target=0.05) -> str:
    """The HEADLINE verdict of one sweep kind against ``target`` (wall time)."""
    med, lo, hi = r["options"]["default"]["wall"]
    _, clo, chi = r["options"][CONTROL]["wall"]
    if not (clo <= 0 <= chi) or chi - clo > target:
        return (f"NOT RESOLVED (the control's interval [{100 * clo:+.1f}, {100 * chi:+.1f}] % "
                "does not hold 0 or is wider than the target: too noisy; more --rounds or a "
                "quieter machine)")
    if hi <= target:
        return f"MET (the interval's upper end {100 * hi:+.1f} % <= {100 * target:.0f} %)"
    if lo > target:
        return f"NOT MET (the interval's lower end {100 * lo:+.1f} % > {100 * target:.0f} %)"
    return (f"UNDECIDED (the interval [{100 * lo:+.1f}, {100 * hi:+.1f}] % holds "
            f"{100 * target:.0f} %)")


def fixed_costs(args, session, reps: int = 9) -> dict:
    """The sweep's bookkeeping without render and files (render_frame returns the last
    image, write_frame only makes the row): seconds per render_sweep call of 1 job and of
    ``--block`` jobs, medians of ``reps``; their difference gives the cost per job, the rest
    the fixed cost per call (lock, keys, scene hash, manifest, scans of the folder)."""
    from mi_normalmap.batch import frames, local

    image = np.zeros((args.res, args.res, 3), np.float32)
    real_render, real_write = local.render_frame, local.write_frame
    real_launch = local.launch_frame
    local.render_frame = lambda session, job, reference=None: (image, 0.0, None)
    local.launch_frame = lambda session, job: (lambda: image)  # the inline writer's render
    local.write_frame = lambda out_dir, job, key, ctx, *rest, **kw: frames._row(
        job, "rendered", key, ctx)
    from mi_normalmap import batch

    times = {}
    try:
        for n in (1, args.block):
            jobs = light_jobs(n)
            t = []
            for k in range(reps + 1):  # the first call warms up, not counted
                folder = Path(args.out) / "fixed"
                shutil.rmtree(folder, ignore_errors=True)
                start = time.perf_counter()
                batch.render_sweep(SCENE, jobs, folder, spp=args.spp, session=session,
                                   progress=False, params=session.load_params)
                t.append(time.perf_counter() - start)
            times[n] = statistics.median(t[1:])
    finally:
        local.render_frame, local.write_frame = real_render, real_write
        local.launch_frame = real_launch
    per_job = (times[args.block] - times[1]) / max(args.block - 1, 1)
    return {"call_1": times[1], "call_block": times[args.block], "per_job": per_job,
            "fixed": times[1] - per_job}


def writer_start(reps: int = 5) -> dict:
    """The sweep's writer process: wall time from start to ready (its imports), its CPU time
    then (from /proc), and the time to stop and reap it; medians of ``reps``."""
    from mi_normalmap.batch.writer import WriterProcess

    ready, cpu, stop = [], [], []
    for _ in range(reps):
        t = time.perf_counter()
        proc = WriterProcess()
        proc.ready(wait=True)
        ready.append(time.perf_counter() - t)
        f = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        cpu.append((int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK"))
        t = time.perf_counter()
        proc.close()
        stop.append(time.perf_counter() - t)
    return {"ready_ms": statistics.median(ready) * 1e3, "cpu_ms": statistics.median(cpu) * 1e3,
            "stop_ms": statistics.median(stop) * 1e3}


def file_costs(session, job, args, reps: int = 20) -> list[dict]:
    """CPU time (this thread) and size of each file a frame can have, for one rendered frame
    of the sweep: the PNG preview, the EXR under each compression, without fsync, the way
    it was written before (streamed into a Python file object, a scan of the folder per
    file), and the sweep's own write of a frame (header included)."""
    from mi_normalmap import _util
    from mi_normalmap.batch import frames
    from mi_normalmap.images import write_png_preview
    from mi_normalmap.io import exr
    from mi_normalmap.io.exr import COMPRESSIONS, write_exr

    image = session.render(job)
    session.reset()
    out = Path(args.out) / "files"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    for k in range(args.frames):  # a sweep folder's worth of files for the per-file scan
        (out / f"frame_{k:04d}.exr").write_bytes(b"")
    meta = {f: "x" * 64 for f in frames.HEADER_FIELDS if f != "render_time_s"}
    meta["render_time_s"] = 0.05

    def cost(write, path):
        write(path)  # warm
        cpu, wall = time.thread_time(), time.perf_counter()
        for _ in range(reps):
            write(path)
        return {"cpu_ms": (time.thread_time() - cpu) / reps * 1e3,
                "wall_ms": (time.perf_counter() - wall) / reps * 1e3,
                "bytes": path.stat().st_size}

    def streamed(p):
        f, _ = exr._exr_file(image, meta, None, "none", "write_exr")
        _util.atomic_write(p, f.write)

    rows = [{"file": "PNG preview (zlib level 1)",
             **cost(lambda p: write_png_preview(p, image, compress_level=1), out / "f.png")}]
    for c in ("none", *[c for c in COMPRESSIONS if c != "none"]):
        rows.append({"file": f"EXR {c}",
                     **cost(lambda p: write_exr(p, image, compression=c), out / f"{c}.exr")})
    rows.append({"file": "EXR none, streamed (before)", **cost(streamed, out / "s.exr")})
    def openexr_frame(p):  # the sweep's frame before: OpenEXR's encoding, fsync per frame
        data = exr._encoded(exr._exr_file(image, {**meta, "png_sha256": ""}, None, "none",
                                          "t")[0])
        _util.atomic_write(p, lambda f: f.write(data), clean_stale=False)

    rows.append({"file": "sweep frame before (OpenEXR, fsync)", **cost(openexr_frame,
                                                                         out / "o.exr")})
    rows.append({"file": "sweep frame (header, EXR, fsync)", **cost(
        lambda p: frames.write_frame_files(p.parent, p.stem, image, meta), out / "w.exr")})
    rows.append({"file": "sweep frame as swept (group sync)", **cost(
        lambda p: frames.write_frame_files(p.parent, p.stem, image, meta, sync=False),
        out / "g.exr")})
    real = _util.os.fsync
    _util.os.fsync = lambda fd: None
    try:
        rows.append({"file": "sweep frame, no fsync", **cost(
            lambda p: frames.write_frame_files(p.parent, p.stem, image, meta), out / "n.exr")})
    finally:
        _util.os.fsync = real
    return rows


def reload_per_frame(args, n) -> float:
    """Seconds per frame of the old way: the XML loaded with $angle for every frame."""
    from mi_normalmap import batch

    out = Path(args.out) / "reload"
    shutil.rmtree(out, ignore_errors=True)
    jobs = [{"angle": float(a)} for a in np.linspace(0, 360, n, endpoint=False)]
    start = time.perf_counter()
    batch.render_sweep(SCENE, jobs, out, spp=args.spp, progress=False,
                       params={"width": args.res, "height": args.res})
    return (time.perf_counter() - start) / n


# ---------------------------------------------------------------------------------------
# 2. Frames per second
# ---------------------------------------------------------------------------------------
def fresh_local(args, jobs, freeze="auto") -> float:
    from mi_normalmap import batch

    out = Path(args.out) / "fresh"
    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    batch.render_sweep(SCENE, jobs, out, spp=args.spp, progress=False, freeze=freeze,
                       params={"width": args.res, "height": args.res, "angle": 0})
    return len(jobs) / (time.perf_counter() - start)


def fresh_hand(args, jobs) -> float:
    """Frames per second of a hand loop written from scratch: the XML loaded (the same
    parameters as :func:`fresh_local`), ``mi.traverse``, then :func:`hand_step` per job
    (light jobs); the scene load included."""
    import mitsuba as mi

    from mi_normalmap.render import load_scene

    start = time.perf_counter()
    scene = load_scene(SCENE, {"width": args.res, "height": args.res, "angle": 0})
    step = hand_step(mi.traverse(scene), scene, args.spp, {})
    for job in jobs:
        step(job)
    return len(jobs) / (time.perf_counter() - start)


def fresh_pairs(args, jobs, reps: int = 3) -> dict:
    """:func:`fresh_local` against :func:`fresh_hand`, alternating ``reps`` times: the call a
    user writes (the XML path, a new folder, the scene loaded by the call) against the loop
    a user writes, setup included in both; medians and the median per-pair ratio - 1."""
    sweep, hand = [], []
    for _ in range(reps):
        gc.collect()
        sweep.append(fresh_local(args, jobs))
        gc.collect()
        hand.append(fresh_hand(args, jobs))
    return {"sweep_fps": statistics.median(sweep), "hand_fps": statistics.median(hand),
            "overhead": statistics.median(h / s - 1 for s, h in zip(sweep, hand)),
            "reps": reps}


def on_dask(args, jobs) -> dict:
    from mi_normalmap import batch
    from mi_normalmap.batch.dask import local_cluster

    out = Path(args.out) / "dask"
    shutil.rmtree(out, ignore_errors=True)
    params = {"width": args.res, "height": args.res, "angle": 0}
    start = time.perf_counter()
    client, cluster = local_cluster(n_workers=2, threads_per_worker=1)
    started = time.perf_counter() - start
    try:
        t0 = time.perf_counter()
        m = batch.render_sweep(SCENE, jobs, out, spp=args.spp, progress=False, params=params,
                               executor=client)
        cold = time.perf_counter() - t0
        assert m.ok
        t0 = time.perf_counter()
        batch.render_sweep(SCENE, jobs, out, spp=args.spp, progress=False, params=params,
                           executor=client, force=True)
        warm = time.perf_counter() - t0
    finally:
        client.close()
        cluster.close()
    return {"start_s": started, "cold_fps": len(jobs) / (started + cold),
            "warm_fps": len(jobs) / warm}


# ---------------------------------------------------------------------------------------
# 3. Error vs spp vs time
# ---------------------------------------------------------------------------------------
def error_curve(variant, res, spp_levels, out_dir) -> list[dict]:
    import mi_normalmap
    from mi_normalmap import batch, reference
    from mi_normalmap.io import exr
    from mi_normalmap.scenes.chapter import rotating_description

    mi_normalmap.set_variant(variant)
    mi_normalmap.register()
    desc = rotating_description(30.0, width=res, height=res)
    ref, var = reference.render(desc, samples_per_axis=32, return_variance=True)
    mask = reference.pixel_coverage(desc)
    out = Path(out_dir) / f"spp_{variant}"
    shutil.rmtree(out, ignore_errors=True)
    jobs = [{"name": "warmup", "spp": 1}] + [{"name": f"spp_{s:04d}", "spp": s}
                                             for s in spp_levels]
    manifest = batch.render_sweep(SCENE, jobs, out, spp=1, progress=False,
                                  params={"width": res, "height": res, "angle": 30})
    rms_ref = float(np.sqrt(np.mean(ref[mask] ** 2)))
    rows = []
    for row, path in zip(manifest.rows[1:], manifest.paths[1:]):
        image = exr.read_exr(path)[0].astype(np.float64)
        err = float(np.sqrt(np.mean((image[mask] - ref[mask]) ** 2))) / rms_ref
        predicted = float(np.sqrt(np.mean(var[mask]) / row["spp"])) / rms_ref
        rows.append({"variant": variant, "width": res, "height": res, "spp": row["spp"],
                     "render_time_s": row["render_time_s"], "rel_rmse": err,
                     "predicted_rel_rmse": predicted})
    return rows


def chart(rows, png: Path, csv_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mi_normalmap.batch import write_csv

    cols = list(rows[0])
    write_csv(csv_path, cols, [[r[c] for c in cols] for r in rows])
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    for variant, marker in (("llvm_ad_rgb", "o"), ("scalar_rgb", "s")):
        rs = [r for r in rows if r["variant"] == variant]
        if not rs:
            continue
        spp = np.array([r["spp"] for r in rs], float)
        err = np.array([r["rel_rmse"] for r in rs])
        label = f"{variant} ({rs[0]['width']}x{rs[0]['height']})"
        a.loglog(spp, err, marker + "-", label=label)
        a.loglog(spp, err[0] / np.sqrt(spp), "k:", lw=1)
        a.loglog(spp, [r["predicted_rel_rmse"] for r in rs], "--", lw=1,
                 label=f"{variant}: predicted sqrt(var/spp)")
        b.loglog([r["render_time_s"] for r in rs], err, marker + "-", label=label)
    a.plot([], [], "k:", lw=1, label="1/sqrt(spp) from spp=1")
    a.set_xlabel("samples per pixel")
    a.set_ylabel("relative RMSE vs analytic reference")
    a.legend(fontsize=7)
    a.grid(True, which="both", alpha=0.3)
    b.set_xlabel("render time per frame (s)")
    b.set_ylabel("relative RMSE")
    b.legend(fontsize=7)
    b.grid(True, which="both", alpha=0.3)
    fig.suptitle("brick quad (rotating.xml, 30 deg): error vs spp vs time")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)


# ---------------------------------------------------------------------------------------
# 4. Bookkeeping
# ---------------------------------------------------------------------------------------
def bookkeeping(args) -> dict:
    """Seconds per job of a sweep whose renderer does nothing (an 8 x 8 image): the files,
    the header, the manifest row; and the manifest appends alone."""
    from mi_normalmap import batch
    from mi_normalmap.batch import local
    from mi_normalmap.batch.manifest import ManifestWriter

    n = args.noop_jobs
    out = Path(args.out) / "noop"
    shutil.rmtree(out, ignore_errors=True)
    image = np.full((8, 8, 3), 0.5, np.float32)
    real, real_launch = local.render_frame, local.launch_frame
    local.render_frame = lambda session, job, reference=None: (image, 0.0, None)
    local.launch_frame = lambda session, job: (lambda: image)  # the inline writer's render
    try:
        start = time.perf_counter()
        m = batch.render_sweep(SCENE, [{"light.position": [0, 0, float(k)]} for k in range(n)],
                               out, spp=1, progress=False, params={"width": 8, "height": 8})
        sweep_s = time.perf_counter() - start
        start = time.perf_counter()
        again = batch.render_sweep(SCENE, [{"light.position": [0, 0, float(k)]}
                                           for k in range(n)], out, spp=1, progress=False,
                                   params={"width": 8, "height": 8})
        resume_s = time.perf_counter() - start
    finally:
        local.render_frame, local.launch_frame = real, real_launch
    assert m.count("rendered") == n and again.count("skipped") == n
    writer = ManifestWriter(out / "appends.jsonl")
    start = time.perf_counter()
    for row in m.rows * (4000 // n + 1):
        writer.append(row)
    writer.close()
    appends = (time.perf_counter() - start) / (len(m.rows) * (4000 // n + 1))
    return {"jobs": n, "per_job_ms": sweep_s / n * 1e3, "resume_per_job_ms": resume_s / n * 1e3,
            "append_us": appends * 1e6}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="benchmarks/batch.py", description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=20,
                    help="paired blocks per sweep kind (default 20: on 2 shared cores its control "
                         "is 10-13 %% wide; 200 with --block 10 resolves 1-2 %%: 19 min quiet "
                         "with 5 arms (the hand loop twice, default, no files, traced), about "
                         "24 min")
    ap.add_argument("--block", type=int, default=20,
                    help="jobs per block: each arm renders this many per round (default 20)")
    ap.add_argument("--options", action="store_true",
                    help="also measure the other file options (zip, rle, preview, no fsync)")
    ap.add_argument("--noop-jobs", dest="noop_jobs", type=int, default=1000)
    ap.add_argument("--only-bookkeeping", dest="only_bookkeeping", action="store_true")
    ap.add_argument("--reload-frames", dest="reload_frames", type=int, default=10)
    ap.add_argument("--out", default="out/bench_batch")
    ap.add_argument("--no-dask", dest="dask", action="store_false")
    ap.add_argument("--no-chart", dest="chart", action="store_false")
    ap.add_argument("--only-chart", dest="only_chart", action="store_true")
    ap.add_argument("--llvm-max-spp", dest="llvm_max", type=int, default=1024)
    ap.add_argument("--scalar-max-spp", dest="scalar_max", type=int, default=256)
    args = ap.parse_args(argv)

    import mi_normalmap
    from mi_normalmap import batch
    from mi_normalmap.scenes.chapter import ROTATION_AXIS

    print(load_line())
    if args.only_bookkeeping:
        mi_normalmap.set_variant("llvm_ad_rgb")
        mi_normalmap.register()
        b = bookkeeping(args)
        print(f"\n4. bookkeeping, {b['jobs']} jobs with a no-op renderer (8 x 8 images): "
              f"{b['per_job_ms']:.2f} ms per job (EXR renamed into place, synced as a group "
              f"by the manifest, + manifest row); resume of the finished sweep {b['resume_per_job_ms']:.2f}"
              f" ms per job; a manifest append alone {b['append_us']:.1f} us")
        print(load_line())
        return 0
    if not args.only_chart:
        mi_normalmap.set_variant("llvm_ad_rgb")
        mi_normalmap.register()
        params = {"width": args.res, "height": args.res, "angle": 0}
        n = args.frames
        print(f"\n1. {n} frames of rotating.xml at {args.res}x{args.res}, {args.spp} spp, "
              "llvm_ad_rgb")
        session = batch.SceneSession(SCENE, params)
        options = list(ALWAYS) + (
            [o for o in OPTIONS if o not in ALWAYS] if args.options else [])
        results = [overhead("light", light_jobs(n), args, session, options),
                   overhead("rotation", rotation_jobs(n, ROTATION_AXIS), args, session,
                            options)]
        block = results[0]["block"]
        print(f"{args.rounds} rounds per sweep; each round takes the next {block} of the {n} "
              f"jobs and runs them as: the hand loop (per job: the update as a Mitsuba value, "
              f"params.update(), mi.render, the image as numpy), the hand loop again "
              f"('{CONTROL}', the control), and one render_sweep of those {block} jobs per "
              "arm into a new folder, in a shuffled order. default = render_sweep as a user "
              "calls it (EXR without compression + manifest row per job, no PNG preview, "
              "inline writer: frame k written while frame k+1's kernels run, EXRs fsynced as "
              "a group at the manifest's sync); no files = the same with the files' writing "
              "taken out; the default renders these sweeps frozen (freeze='auto': Dr.Jit's "
              "frozen render, recorded on the session once, replayed in the later blocks); "
              "traced = the default with freeze=False (the default before session 7); "
              "frozen (with --options) = freeze=True; before (with "
              "--options) = the default before session 5 (writer thread, fsync per EXR before "
              "its rename).")
        print("overhead = median over rounds of (arm / hand loop of the same round) - 1 (a "
              "sweep: over the mean of the round's two hand loops), "
              "[distribution-free 95 % interval of that median]; wall time (the target) and "
              "CPU time of this process, all threads (+ a writer process where one runs)")
        print(f"{'sweep':9} {'arm':12} {'ms/frame':>9} {'wall overhead [95% CI]':>26} "
              f"{'CPU ms':>7} {'CPU overhead [95% CI]':>26} {'KB/frame':>9}")

        def pct(t):
            return f"{100 * t[0]:+6.1f}% [{100 * t[1]:+5.1f}, {100 * t[2]:+5.1f}]"

        for r in results:
            print(f"{r['kind']:9} {'hand loop':12} {r['bare_ms']:9.1f} {'':26} "
                  f"{r['bare_cpu_ms']:7.1f}")
            for o, x in r["options"].items():
                print(f"{'':9} {o:12} {x['ms']:9.1f} {pct(x['wall']):>26} {x['cpu_ms']:7.1f} "
                      f"{pct(x['cpu']):>26} {x['bytes'] / 1024:9.0f}")
        for r in results:
            print(f"{r['kind']} fairness: the hand loop's image vs the sweep's EXR of the same "
                  "job: max |difference| " + ", ".join(f"{o} {d:.3g}"
                                                       for o, d in r["image_diff"].items()))
        fc = fixed_costs(args, session)
        print(f"sweep bookkeeping without render or files: {1e3 * fc['fixed']:.1f} ms per "
              f"render_sweep call + {1e3 * fc['per_job']:.2f} ms per job (calls of 1 and "
              f"{block} jobs: {1e3 * fc['call_1']:.1f} / {1e3 * fc['call_block']:.1f} ms); the "
              f"fixed part is in every {block}-job block above, i.e. "
              f"{100 * fc['fixed'] / block / (results[0]['bare_ms'] / 1e3):.1f} % of a light "
              f"frame there, {100 * fc['fixed'] / n / (results[0]['bare_ms'] / 1e3):.1f} % in "
              f"one {n}-job sweep")
        print(f"\nper-frame files of one {args.res}x{args.res} frame, written alone "
              "(CPU time of the writing thread, wall time, size):")
        for f in file_costs(session, batch.normalize_jobs(light_jobs(1), spp=args.spp)[0], args):
            print(f"  {f['file']:30} CPU {f['cpu_ms']:6.2f} ms  wall {f['wall_ms']:6.2f} ms  "
                  f"{f['bytes'] / 1024:7.0f} KB")
        if args.options:
            w = writer_start()
            print(f"writer process: start to ready {w['ready_ms']:.0f} ms wall, "
                  f"{w['cpu_ms']:.0f} ms CPU (its imports; overlapped with the first renders), "
                  f"stop {w['stop_ms']:.1f} ms")
        for r in results:
            for o, k in r["kernels"].items():
                print(f"{r['kind']} sweeps, {o}: kernels compiled after the first job "
                      f"{k['compiled']}, kernel hashes the first job did not launch {k['new']} "
                      f"({k['launches']} launches)")
        for r in results:
            d, c = r["options"]["default"], r["options"][CONTROL]
            nf = r["options"]["no files"]
            b = r["options"].get("before")
            before = (f"; before (writer thread, fsync per EXR) {pct(b['wall'])}, default vs "
                      f"before {pct(r['vs_before'])}" if b else "")
            z = r["options"].get("traced")
            before += f"; traced (freeze=False) {pct(z['wall'])}" if z else ""
            print(f"HEADLINE {r['kind']} sweep (EXR + manifest row per frame) vs the hand loop: "
                  f"overhead {pct(d['wall'])} wall, {pct(d['cpu'])} CPU ({r['rounds']} paired "
                  f"blocks of {r['block']} frames); control {pct(c['wall'])}; no files "
                  f"{pct(nf['wall'])}{before}; target <= 5 %: {verdict(r)}")
        reload_s = reload_per_frame(args, args.reload_frames)
        rot = results[1]["options"]["default"]["ms"] / 1e3
        print(f"old way, XML reloaded per frame ($angle, {args.reload_frames} frames): "
              f"{reload_s * 1e3:.1f} ms per frame = {reload_s / rot:.2f}x the rotation sweep")
        print(load_line())

        print(f"\n2. frames per second ({n} frames, light sweep)")
        fp = fresh_pairs(args, light_jobs(n))
        print(f"local, fresh sweep (render_sweep(XML path, ...): the scene loaded by the "
              f"call): {fp['sweep_fps']:7.2f} frames/s; a hand loop that loads the XML itself: "
              f"{fp['hand_fps']:7.2f} frames/s; per-frame overhead of the sweep, setup in "
              f"both, median of {fp['reps']} alternating pairs: {100 * fp['overhead']:+.1f} %")
        fresh = fresh_local(args, light_jobs(n), freeze=False)
        print(f"local, fresh sweep, freeze=False (traced, the default before session 7): "
              f"{fresh:7.2f} frames/s")
        warm = results[0]["options"]["default"]["fps"]
        print(f"local, warm (1. above):                       {warm:7.2f} frames/s")
        if args.dask:
            d = on_dask(args, light_jobs(n))
            print(f"LocalCluster 2 workers x 1 thread, cold (cluster start {d['start_s']:.1f} s,"
                  f" worker loads, compiles): {d['cold_fps']:7.2f} frames/s")
            print(f"LocalCluster 2 workers x 1 thread, warm (scenes cached):"
                  f"                  {d['warm_fps']:7.2f} frames/s")
        print(load_line())

    if args.chart:
        levels = [2 ** k for k in range(11) if 2 ** k <= args.llvm_max]
        rows = error_curve("llvm_ad_rgb", 64, levels, args.out)
        rows += error_curve("scalar_rgb", 16, [s for s in levels if s <= args.scalar_max],
                            args.out)
        print("\n3. error vs spp vs time (relative RMSE over fully covered pixels)")
        print(f"{'variant':12} {'res':>5} {'spp':>5} {'time s':>9} {'rel_rmse':>9} "
              f"{'predicted':>9} {'ratio':>6}")
        for r in rows:
            print(f"{r['variant']:12} {r['width']:5d} {r['spp']:5d} {r['render_time_s']:9.4f} "
                  f"{r['rel_rmse']:9.4g} {r['predicted_rel_rmse']:9.4g} "
                  f"{r['rel_rmse'] / r['predicted_rel_rmse']:6.3f}")
        png = REPO / "docs" / "img" / "spp_error_time.png"
        chart(rows, png, png.with_suffix(".csv"))
        print(f"chart {png.relative_to(REPO)}, table {png.with_suffix('.csv').relative_to(REPO)}")
        print(load_line())
    return 0


if __name__ == "__main__":
    sys.exit(main())
