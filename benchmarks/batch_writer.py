"""Why the rotation sweep's files cost 20 %: what a writer thread does to the render loop.

The rotation sweep of ``benchmarks/batch.py`` (rotating.xml, 256 x 256, 16 spp, 40 frames,
``quad.to_world`` updated in place), with a background thread that gets each frame's pixels:
``bare`` (no thread), ``exr`` (our ``write_exr``, OpenEXR, no compression), ``raw`` (the bytes
+ fsync, nothing that holds the GIL long), ``gil`` (a 3 ms pure-Python busy loop: holds the
GIL), ``mitsuba`` (``mi.Bitmap.write``), ``process`` (the thread hands the pixels to the
sweep's writer process, :class:`mi_normalmap.batch.writer.WriterProcess`, which runs our
``write_exr``; started and ready before the clock starts; its CPU time is added to this
process's). Prints per-frame wall and CPU ms, medians of 3 interleaved rounds, and the ratio
to ``bare`` of the same round. Run: ``python benchmarks/batch_writer.py bare,exr,raw,gil``
(~1.5 min), ``python benchmarks/batch_writer.py bare,exr,process`` (~1 min).
"""
import sys, time, os, threading, queue
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parent)); sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import numpy as np
import mi_normalmap; mi_normalmap.set_variant("llvm_ad_rgb"); mi_normalmap.register()
import drjit as dr, mitsuba as mi
import batch as B
from mi_normalmap import batch
from mi_normalmap.io.exr import write_exr
from mi_normalmap.batch.writer import WriterProcess
session = batch.SceneSession(B.SCENE, {"width": 256, "height": 256, "angle": 0})
from mi_normalmap.scenes.chapter import ROTATION_AXIS
jobs = B.rotation_jobs(40, ROTATION_AXIS)

sweep_jobs = batch.normalize_jobs(jobs, spp=16)
session.prepare({k for j in sweep_jobs for k in j.updates})
vals = B._mitsuba_values(session, sweep_jobs)
params = session.params
import tempfile
OUT = tempfile.mkdtemp(prefix="batch_writer_")
def child_cpu(pid):
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
def loop(mode):
    q = queue.Queue(4); th = None
    proc = None
    if mode == "process":
        proc = WriterProcess(wait_ready=True); proc.ready(wait=True); c_child = child_cpu(proc.pid)
    def worker():
        while True:
            item = q.get()
            if item is None: return
            i, img = item
            if mode == "exr": write_exr(f"{OUT}/f{i}.exr", img, metadata={"a": "b"}, compression="none")
            elif mode == "raw":
                with open(f"{OUT}/f{i}.raw", "wb") as f:
                    f.write(img.tobytes()); f.flush(); os.fsync(f.fileno())
            elif mode == "mitsuba":
                b = mi.Bitmap(img)
                b.write(f"{OUT}/m{i}.exr", mi.Bitmap.FileFormat.OpenEXR, 0)
            elif mode == "gil":
                t = time.perf_counter()
                while time.perf_counter() - t < 0.003:
                    pass
            elif mode == "process":
                proc.write(OUT, f"p{i}", img, {"a": "b"}, preview=False, compression="none")
            elif mode == "exr_nofsync":
                write_exr(f"{OUT}/f{i}.exr", img, metadata={"a": "b"}, compression="none")
    if mode != "bare":
        th = threading.Thread(target=worker); th.start()
    dr.sync_thread(); t0 = time.perf_counter(); c0 = time.process_time()
    for i, v in enumerate(vals):
        for k, x in v.items(): params[k] = x
        params.update()
        img = mi.render(session.scene, spp=16, seed=0)
        if mode == "bare":
            dr.eval(img); dr.sync_thread()
        else:
            q.put((i, np.array(img)))
    if th: q.put(None); th.join()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if proc is not None:
        cpu += child_cpu(proc.pid) - c_child; proc.close()
    return wall / len(vals) * 1e3, cpu / len(vals) * 1e3
loop("bare"); loop("exr")
res = {m: [] for m in (sys.argv[1] if len(sys.argv) > 1 else "bare,exr,raw,gil").split(",")}
for r in range(3):
    for m in res:
        res[m].append(loop(m if m != "numpy" else "numpy"))
for m, v in res.items():
    ratio = ""
    if "bare" in res and m != "bare":
        ratio = f"  wall vs bare (median of rounds) {100 * (np.median([a / b[0] for (a, _), b in zip(v, res['bare'])]) - 1):+.1f} %"
    print(f"{m:8s}", "wall ms", np.median([a for a, b in v]).round(1), "cpu ms", np.median([b for a, b in v]).round(1), ratio, "load", os.getloadavg()[0])
