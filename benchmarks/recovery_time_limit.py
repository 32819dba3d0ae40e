"""``mi-normalmap recover --time-limit S``: process start to exit, measured from outside.

Writes the brick-wall Blinn-Phong set-up of ``benchmarks/recovery.py`` to disk as a user would
have it (SCENE.xml with a flat placeholder map and the albedo texture as files, lights.json,
one EXR per light rendered by Mitsuba ``direct`` at 64 spp, truth.png), then runs the command
in a fresh process per case and prints the wall time from ``subprocess`` start to exit
against ``S``, and the command's own line (iterations, how it stopped, the error):

* ``--time-limit 60`` and ``20``: the default recovery;
* ``--time-limit 30`` with an injected first gradient iteration that sleeps 10 minutes (a
  stand-in for a compile that overruns any estimate): the watchdog's hard stop.

Run: ``python benchmarks/recovery_time_limit.py`` (about 2.5 minutes plus the data: ~3 min).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SLOW = """
import sys, time
import mi_normalmap.recover.optimize as o
fast = o.render_lights
def slow(*a, **k):
    time.sleep(600)
    return fast(*a, **k)
o.render_lights = slow
o._FIRST_ITERATION_S[0] = 0.0
from mi_normalmap.cli import main
sys.exit(main())
"""
PLAIN = "import sys\nfrom mi_normalmap.cli import main\nsys.exit(main())\n"


def write_dataset(d: Path) -> None:
    import mi_normalmap
    mi_normalmap.set_variant("llvm_ad_rgb")
    mi_normalmap.register()
    from mi_normalmap import textures as maps
    from mi_normalmap.io.exr import write_exr
    from mi_normalmap.recover import synthetic as syn

    wall = maps.brick_wall(128)
    truth = wall.normal_rgb("opengl")
    lights = syn.ring_lights(6, elevation_deg=45.0)
    maps.write_texture_png(d / "truth.png", truth, srgb=False)
    maps.write_texture_png(d / "flat.png", syn.flat_rgb((128, 128)), srgb=False)
    write_exr(d / "albedo.exr", np.asarray(wall.diffuse, np.float32))
    (d / "lights.json").write_text(json.dumps(
        [{"position": list(l.position), "intensity": list(l.intensity)} for l in lights]))
    images = syn.render_direct(syn.quad_scene_dict(truth, albedo=wall.diffuse, size=128),
                               lights, spp=64)
    (d / "images").mkdir()
    for i, img in enumerate(images):
        write_exr(d / "images" / f"light_{i:02d}.exr", img)
    (d / "scene.xml").write_text("""<scene version="3.0.0">
    <sensor type="orthographic">
        <transform name="to_world"><lookat origin="0, 0, 3" target="0, 0, 0" up="0, 1, 0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="4"/></sampler>
        <film type="hdrfilm"><integer name="width" value="128"/><integer name="height" value="128"/>
            <rfilter type="box"/></film>
    </sensor>
    <shape type="rectangle">
        <bsdf type="tangentnormalmap">
            <texture name="normalmap" type="bitmap">
                <string name="filename" value="flat.png"/><boolean name="raw" value="true"/>
                <string name="wrap_mode" value="repeat"/>
            </texture>
            <bsdf type="blinnphong">
                <texture name="diffuse_reflectance" type="bitmap">
                    <string name="filename" value="albedo.exr"/><boolean name="raw" value="true"/>
                </texture>
                <float name="specular_reflectance" value="0.3"/>
                <float name="exponent" value="32"/>
            </bsdf>
        </bsdf>
    </shape>
</scene>
""")


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        t = time.monotonic()
        write_dataset(d)
        print(f"# data written in {time.monotonic() - t:.1f} s; load average "
              f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores", flush=True)
        for limit, code, label in ((60, PLAIN, "default"), (20, PLAIN, "default"),
                                   (30, SLOW, "first iteration sleeps 600 s")):
            argv = ["recover", str(d / "scene.xml"), "--images", str(d / "images"),
                    "--lights", str(d / "lights.json"), "-o", str(d / "map.exr"),
                    "--truth", str(d / "truth.png"), "--time-limit", str(limit), "-q",
                    "--variant", "llvm_ad_rgb"]
            t = time.monotonic()
            proc = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True,
                                  text=True, timeout=limit + 300)
            wall = time.monotonic() - t
            line = (proc.stdout.strip().splitlines() or [proc.stderr.strip()])[-1]
            print(f"--time-limit {limit:3d} ({label}): process {wall:6.2f} s "
                  f"(over the limit by {wall - limit:+.2f} s), exit {proc.returncode}; "
                  f"{line.replace(str(d) + '/', '')}  (load {os.getloadavg()[0]:.2f})",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
