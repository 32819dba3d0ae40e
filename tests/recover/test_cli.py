"""mi-normalmap recover: the file contract, one-line errors (exit 2), and a small run."""
from __future__ import annotations

import json

import numpy as np
import pytest

SIZE = 16


@pytest.fixture
def dataset(llvm, tmp_path):
    """SCENE.xml (flat placeholder map, DirectX convention), lights.json, images/ rendered
    by plain Mitsuba (direct) from a map the recovery never sees, and that map (truth.png)."""
    from mi_normalmap import textures as maps
    from mi_normalmap.io.exr import write_exr
    from mi_normalmap.recover import PointLight, synthetic as syn

    y, x = np.mgrid[0:SIZE, 0:SIZE] + 0.5
    height = np.sin(2 * np.pi * x / 8) * np.cos(2 * np.pi * y / 16)
    n = maps.height_to_normal(height, strength=1.0, wrap="repeat", convention="directx")
    truth = (n * 0.5 + 0.5).astype(np.float32)
    maps.write_texture_png(tmp_path / "truth.png", truth, srgb=False)
    maps.write_texture_png(tmp_path / "flat.png", syn.flat_rgb((SIZE, SIZE)), srgb=False)
    lights = [PointLight((1.5, 0.3, 2.0), (8, 8, 8)), PointLight((-1.0, 1.2, 1.7), (6, 6, 6)),
              PointLight((0.2, -1.8, 2.4), (9, 9, 9)), PointLight((-1.4, -0.9, 2.9), (10, 10, 10))]
    (tmp_path / "lights.json").write_text(json.dumps(
        [{"position": list(l.position), "intensity": l.intensity[0]} for l in lights]))
    d = syn.quad_scene_dict(truth, albedo=0.5, material="diffuse", size=SIZE,
                            convention="directx")
    images = syn.render_direct(d, lights, spp=64)
    (tmp_path / "images").mkdir()
    for i, img in enumerate(images):
        write_exr(tmp_path / "images" / f"light_{i:02d}.exr", img)
    (tmp_path / "scene.xml").write_text(f"""<scene version="3.0.0">
    <sensor type="orthographic">
        <transform name="to_world"><lookat origin="0, 0, 3" target="0, 0, 0" up="0, 1, 0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="4"/></sampler>
        <film type="hdrfilm"><integer name="width" value="{SIZE}"/><integer name="height" value="{SIZE}"/>
            <rfilter type="box"/></film>
    </sensor>
    <emitter type="point"><point name="position" value="0, 0, 5"/><rgb name="intensity" value="1"/></emitter>
    <shape type="rectangle">
        <bsdf type="tangentnormalmap">
            <texture name="normalmap" type="bitmap">
                <string name="filename" value="flat.png"/><boolean name="raw" value="true"/>
                <string name="wrap_mode" value="repeat"/>
            </texture>
            <string name="convention" value="directx"/>
            <bsdf type="diffuse"><rgb name="reflectance" value="0.5"/></bsdf>
        </bsdf>
    </shape>
</scene>
""")
    return tmp_path


def _run(capsys, *argv):
    from mi_normalmap.cli import main

    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _args(d, *extra):
    return (["recover", str(d / "scene.xml"), "--images", str(d / "images"), "--lights",
             str(d / "lights.json"), "-o", str(d / "map.exr"), "-q", "--variant", "llvm_ad_rgb"]
            + list(extra))


def test_recover_end_to_end(dataset, capsys):
    """Plain Mitsuba data in the DirectX convention: the map comes back (EXR + PNG), in the
    scene's convention, closer to the truth than the flat placeholder."""
    from mi_normalmap.io.exr import read_exr
    from mi_normalmap.recover import angular_error_deg, read_map

    code, out, err = _run(capsys, *_args(dataset, "--truth", str(dataset / "truth.png")))
    assert code == 0, err
    assert "angular error mean" in out
    rgb, meta = read_exr(dataset / "map.exr")
    assert meta["convention"] == "directx"
    truth = read_map(dataset / "truth.png")
    flat = read_map(dataset / "flat.png")
    assert (dataset / "map.png").exists()
    assert angular_error_deg(rgb, truth).mean() < 0.5 * angular_error_deg(flat, truth).mean()


def _one_line_error(code, err, *needles):
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mi-normalmap: error: "), err
    for n in needles:
        assert n in lines[0], (n, lines[0])


def test_mismatched_image_size(dataset, capsys):
    from mi_normalmap.io.exr import write_exr

    write_exr(dataset / "images" / "light_01.exr", np.zeros((SIZE, SIZE + 2, 3), np.float32))
    code, _, err = _run(capsys, *_args(dataset))
    _one_line_error(code, err, "light_01.exr", f"{SIZE + 2}x{SIZE}", f"{SIZE}x{SIZE}")


def test_nan_pixels(dataset, capsys):
    from mi_normalmap.io.exr import read_exr, write_exr

    img, _ = read_exr(dataset / "images" / "light_02.exr")
    img[3, 5, 1] = np.nan
    write_exr(dataset / "images" / "light_02.exr", img)
    code, _, err = _run(capsys, *_args(dataset))
    _one_line_error(code, err, "light_02.exr", "NaN", "x=5, y=3")


def test_missing_lights_file(dataset, capsys):
    (dataset / "lights.json").unlink()
    code, _, err = _run(capsys, *_args(dataset))
    _one_line_error(code, err, "lights.json")


def test_fewer_lights_than_images(dataset, capsys):
    data = json.loads((dataset / "lights.json").read_text())
    (dataset / "lights.json").write_text(json.dumps(data[:3]))
    code, _, err = _run(capsys, *_args(dataset))
    _one_line_error(code, err, "4 .exr image(s) for 3 light(s)")


@pytest.mark.parametrize("bad, needle", [
    ('[{"position": [1, 2], "intensity": 3}]', "position"),
    ('[{"position": [1, 2, 3], "intensity": -1}]', "intensity"),
    ('{"position": [1, 2, 3]}', "list"),
    ("not json", "not valid JSON"),
])
def test_malformed_lights(dataset, capsys, bad, needle):
    (dataset / "lights.json").write_text(bad)
    code, _, err = _run(capsys, *_args(dataset))
    _one_line_error(code, err, "lights.json", needle)


def test_truth_of_the_wrong_size(dataset, capsys):
    from mi_normalmap import textures as maps

    maps.write_texture_png(dataset / "truth.png", np.full((8, 8, 3), 0.5, np.float32), srgb=False)
    code, _, err = _run(capsys, *_args(dataset, "--truth", str(dataset / "truth.png")))
    _one_line_error(code, err, "--truth", "8x8")


def test_time_limit_bounds_the_command(dataset, capsys):
    """--time-limit S: start to exit within S seconds, a map written."""
    import time

    t = time.monotonic()
    code, out, err = _run(capsys, *_args(dataset, "--time-limit", "6", "--init", "flat"))
    assert code == 0, err
    assert time.monotonic() - t < 6.0
    assert (dataset / "map.exr").exists()


@pytest.mark.parametrize("names, needles", [
    ("albedo,colour", ["--recover albedo,colour", "'colour' is not a recoverable parameter",
                       "accepted: albedo, specular, exponent"]),
    ("specular", ["--recover specular", "no specular_reflectance parameter",
                  "accepted for this scene: none"]),
    ("albedo", ["'albedo' is per texel", "constant; accepted: a bitmap"]),
])
def test_recover_unknowns_refused(dataset, capsys, names, needles):
    """An unknown name, or one the scene's BSDF does not have (its diffuse reflectance is a
    constant, it has no specular reflectance): one line, exit 2, before any work."""
    code, _, err = _run(capsys, *_args(dataset, "--recover", names))
    _one_line_error(code, err, *needles)
    assert not (dataset / "map.exr").exists()


def test_recover_albedo_writes_it_beside_the_map(dataset, capsys):
    """With a float bitmap reflectance, ``--recover albedo`` writes map_albedo.exr (linear),
    map_albedo.png (sRGB) and map.json; the data's albedo (0.5) stays within 0.1."""
    from mi_normalmap.io.exr import read_exr, write_exr

    write_exr(dataset / "grey.exr", np.full((SIZE, SIZE, 3), 0.5, np.float32))
    xml = (dataset / "scene.xml").read_text().replace(
        '<rgb name="reflectance" value="0.5"/>',
        '<texture name="reflectance" type="bitmap"><string name="filename" value="grey.exr"/>'
        '<boolean name="raw" value="true"/></texture>')
    (dataset / "scene.xml").write_text(xml)
    code, out, err = _run(capsys, *_args(dataset, "--recover", "albedo", "--time-limit", "12"))
    assert code == 0, err
    assert "map_albedo.exr" in out
    albedo, _ = read_exr(dataset / "map_albedo.exr")
    assert albedo.shape == (SIZE, SIZE, 3) and np.abs(np.median(albedo) - 0.5) < 0.1
    assert (dataset / "map_albedo.png").exists()
    side = json.loads((dataset / "map.json").read_text())
    assert side["albedo"]["exr"] == "map_albedo.exr" and side["convention"] == "directx"


# ---- --time-limit holds for the whole process, even when an iteration overruns ----------
#: Process start to exit may exceed S by the interpreter's start before the command's clock
#: starts (imports of the CLI module: 0.1-0.3 s measured) and the hard stop's own write.
TIME_LIMIT_MARGIN_S = 1.0

_SLOW_ITERATION = """
import sys, time
import mi_normalmap.recover.optimize as o
fast = o.render_lights
def slow(*a, **k):              # an iteration that overruns any budget (a stuck compile)
    time.sleep(120)
    return fast(*a, **k)
o.render_lights = slow
o._FIRST_ITERATION_S[0] = 0.0   # and the loop's guess of its cost is wrong: it starts it
from mi_normalmap.cli import main
sys.exit(main())     # no argv: the console script's call
"""
_PLAIN = "import sys\nfrom mi_normalmap.cli import main\nsys.exit(main())\n"


def _process(code, argv, limit):
    import subprocess
    import sys
    import time

    t = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True,
                          timeout=limit + 120)
    return proc, time.monotonic() - t


def test_time_limit_holds_when_an_iteration_overruns(dataset):
    """A real process whose first gradient iteration sleeps 120 s: the watchdog ends it
    within S (+ margin), exit 0, and the map written is the best so far, i.e. the robust
    photometric-stereo start, bit for bit through the EXR."""
    from mi_normalmap.io.exr import read_exr
    from mi_normalmap.recover import load_problem, photometric_stereo

    limit = 15.0
    proc, wall = _process(_SLOW_ITERATION, _args(dataset, "--time-limit", str(limit),
                                                 "--init", "photometric"), limit)
    assert proc.returncode == 0, proc.stderr
    assert wall < limit + TIME_LIMIT_MARGIN_S, (wall, proc.stdout)
    assert "hard stop" in proc.stdout and "the start map" in proc.stdout, proc.stdout
    start, _ = photometric_stereo(load_problem(dataset / "scene.xml", dataset / "images",
                                               dataset / "lights.json"), robust=True)
    written = read_exr(dataset / "map.exr")[0][..., :3]
    assert np.max(np.abs(written - np.clip(start, 0, 1))) < 1e-3     # EXR half precision
    assert (dataset / "map.png").exists()
    assert not list(dataset.glob(".map*.tmp"))                       # atomic: no temporaries


def test_time_limit_bounds_the_whole_process(dataset):
    """A real process, the default recovery, a short limit: start to exit within S
    (+ margin), the loop itself stopping on time (no hard stop needed)."""
    limit = 12.0
    proc, wall = _process(_PLAIN, _args(dataset, "--time-limit", str(limit)), limit)
    assert proc.returncode == 0, proc.stderr
    assert wall < limit + TIME_LIMIT_MARGIN_S, (wall, proc.stdout)
    assert (dataset / "map.exr").exists() and (dataset / "map.png").exists()
