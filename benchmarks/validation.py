"""What the checks before rendering cost, and what the fixed traps saved.

Prints one table:

1. ``check_scene_file`` on a scene with a large binary PLY, against ``mi.load_file`` of the
   same scene (both cold: first call in a fresh child process; the check's page cache is warm
   from writing the file, as is Mitsuba's).
2. The preview of a 4096^2 RGB float32 render: peak Python-allocated memory of ``to_srgb8``
   against the former whole-image float64 version (reproduced here), by tracemalloc.
3. A render's peak resident memory per pixel (``VmHWM`` of a child process rendering a W x W
   film at 1 spp through ``render_to_files``, less the same child at 16 x 16; ``ru_maxrss``
   would carry the parent's peak over the fork), against
   ``scene_checks.bytes_per_pixel`` (the estimate the film check uses).
4. A prime spp: wall time of ``render`` with the automatic plan against the former plan (one
   pass per sample), same scene, same machine, one after the other.

Usage: ``python benchmarks/validation.py [--faces 2000000] [--film 2048] [--spp 1031]``
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import tracemalloc
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SCENE = """<scene version="3.0.0">
    <integrator type="direct"/>
    <sensor type="perspective"><float name="fov" value="40"/>
        <transform name="to_world"><lookat origin="0,0,3" target="0,0,0" up="0,1,0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="1"/></sampler>
        <film type="hdrfilm"><integer name="width" value="{w}"/><integer name="height" value="{w}"/>
            <rfilter type="box"/></film></sensor>
    {shape}
    <emitter type="constant"/>
</scene>"""


def _child(code: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True, timeout=1200)
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_check(folder: Path, faces: int) -> tuple[float, float]:
    from mi_normalmap.io.ply import write_ply_arrays

    n = int(np.sqrt(faces / 2)) + 1
    u, v = np.meshgrid(np.linspace(-1, 1, n, dtype=np.float32), np.linspace(-1, 1, n,
                                                                            dtype=np.float32))
    i = np.arange(n * n).reshape(n, n)
    quads = np.stack([i[:-1, :-1], i[:-1, 1:], i[1:, 1:], i[1:, :-1]], -1).reshape(-1, 4)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    write_ply_arrays(folder / "big.ply", {"x": u.ravel(), "y": v.ravel(),
                                          "z": np.zeros(n * n, np.float32)}, tris)
    scene = folder / "big.xml"
    scene.write_text(SCENE.format(w=16, shape='<shape type="ply"><string name="filename" '
                                               'value="big.ply"/></shape>'))
    check = _child(f"import time; from mi_normalmap.scene_checks import check_scene_file\n"
                   f"t=time.perf_counter(); check_scene_file({str(scene)!r})\n"
                   f"import json; print(json.dumps({{'s': time.perf_counter()-t}}))")["s"]
    load = _child(f"import time, mitsuba as mi; mi.set_variant('scalar_rgb')\n"
                  f"t=time.perf_counter(); mi.load_file({str(scene)!r})\n"
                  f"import json; print(json.dumps({{'s': time.perf_counter()-t}}))")["s"]
    return check, load, len(tris)


def _old_preview(image, exposure=0.0):
    """The former to_srgb8: the whole image in float64 at once."""
    from mi_normalmap.images import srgb_encode

    arr = np.asarray(image).astype(np.float64)
    colour = srgb_encode(arr[:, :, :3] * 2.0 ** exposure)
    return np.rint(np.clip(np.nan_to_num(colour, nan=0.0), 0.0, 1.0) * 255.0).astype(np.uint8)


def bench_preview(size: int = 4096) -> tuple[int, int, int]:
    from mi_normalmap.images import to_srgb8

    img = np.random.default_rng(0).random((size, size, 3), dtype=np.float32)
    peaks = []
    for f in (to_srgb8, _old_preview):
        tracemalloc.start()
        out = f(img)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        del out
    np.testing.assert_array_equal(to_srgb8(img), _old_preview(img))
    return peaks[0], peaks[1], img.nbytes


def bench_render_memory(folder: Path, width: int) -> tuple[float, int]:
    rss = {}
    for w in (16, width):
        scene = folder / f"film{w}.xml"
        scene.write_text(SCENE.format(w=w, shape='<shape type="rectangle"/>'))
        rss[w] = _child(
            "import mi_normalmap as m; m.set_variant('llvm_ad_rgb'); m.register()\n"
            "from mi_normalmap.render import render_to_files\n"
            f"render_to_files({str(scene)!r}, {str(folder / 'o.exr')!r}, progress=False)\n"
            "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0]\n"
            "import json; print(json.dumps({'kb': int(hwm.split()[1])}))")["kb"] * 1024
    print(f"  (peak RSS: {rss[16] / 2**20:.0f} MiB at 16^2, {rss[width] / 2**20:.0f} MiB at "
          f"{width}^2)")
    from mi_normalmap.scene_checks import bytes_per_pixel

    return (rss[width] - rss[16]) / (width * width - 256), bytes_per_pixel(3, 1)


def bench_prime_spp(folder: Path, spp: int) -> dict:
    """Cold render times (each configuration in a fresh child: compiling included)."""
    scene = folder / "prime.xml"
    scene.write_text(SCENE.format(w=128, shape='<shape type="rectangle"/>'))
    out = {}
    for name, count, passes in (("prime", spp, None), ("prime_old", spp, spp),
                                ("neighbour", spp + 1, None)):
        code = ("import time, mi_normalmap as m; m.set_variant('llvm_ad_rgb'); m.register()\n"
                "import mi_normalmap.render as R, drjit as dr\n"
                f"s = R.load_scene({str(scene)!r}); dr.sync_thread()\n"
                "t = time.perf_counter()\n"
                f"R.render(s, {count}, passes={passes}, progress=False); dr.sync_thread()\n"
                f"print('{{\"s\": %f, \"n\": %d}}' % (time.perf_counter() - t, "
                f"len(R._pass_plan({count}, 128 * 128, {passes}))))")
        out[name] = _child(code)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--faces", type=int, default=2_000_000)
    p.add_argument("--film", type=int, default=2048)
    p.add_argument("--spp", type=int, default=1031, help="a prime (default 1031)")
    args = p.parse_args()
    print(f"load: {os.getloadavg()[0]:.1f} (1-min average, {os.cpu_count()} CPUs)")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        check, load, tris = bench_check(folder, args.faces)
        print(f"scene check, {tris} triangles PLY: {check:.3f} s; mi.load_file (scalar_rgb): "
              f"{load:.3f} s; check / load = {check / load:.2f}")
        new, old, size = bench_preview()
        print(f"preview 4096^2 RGB float32 ({size / 2**20:.0f} MiB in): peak allocated "
              f"{new / 2**20:.0f} MiB chunked vs {old / 2**20:.0f} MiB whole-image float64 "
              f"(ratio {old / new:.1f}x)")
        per_px, estimate = bench_render_memory(folder, args.film)
        print(f"render {args.film}^2 RGB, 1 spp (llvm_ad_rgb): peak RSS {per_px:.0f} B/pixel "
              f"above a 16^2 render; film check estimate {estimate} B/pixel")
        r = bench_prime_spp(folder, args.spp)
        p, o, nb = r["prime"], r["prime_old"], r["neighbour"]
        print(f"spp={args.spp} (prime) at 128^2, cold: automatic plan ({p['n']} passes) "
              f"{p['s']:.2f} s; one pass per sample ({o['n']} passes, the former plan) "
              f"{o['s']:.2f} s ({o['s'] / p['s']:.1f}x slower); spp={args.spp + 1} "
              f"({nb['n']} passes) {nb['s']:.2f} s (prime / neighbour {p['s'] / nb['s']:.2f})")


if __name__ == "__main__":
    main()
