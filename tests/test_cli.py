"""The ``mi-normalmap`` command line: verbs work, user mistakes are one line + exit 2."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mi_normalmap import cli


from mi_normalmap.io import exr
from tests.support import TOL

SCENE = """<scene version="3.0.0">
    <default name="spp" value="4"/>
    <default name="res" value="24"/>
    <integrator type="direct"/>
    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world"><lookat origin="0,0,3" target="0,0,0" up="0,1,0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm"><integer name="width" value="$res"/><integer name="height" value="$res"/>
            <rfilter type="box"/><string name="pixel_format" value="rgb"/></film>
    </sensor>
    <shape type="rectangle">
        <bsdf type="blinnphong">{extra}</bsdf>
    </shape>
    <emitter type="point"><point name="position" x="0.5" y="0.5" z="2"/>
        <rgb name="intensity" value="5"/></emitter>
</scene>
"""


@pytest.fixture
def scene_file(tmp_path: Path) -> Path:
    p = tmp_path / "quad.xml"
    p.write_text(SCENE.format(extra=""))
    return p


def _run(argv, capsys):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _assert_user_error(code, err, *needles):
    assert code == cli.EXIT_USAGE
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("mi-normalmap")
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


def test_render_writes_exr_with_metadata_and_preview(scene_file, tmp_path, capsys):
    """render: EXR at the requested resolution (-D res=...), spp recorded, PNG beside it."""
    out = tmp_path / "o" / "quad.exr"
    code, stdout, err = _run(["render", scene_file, "-o", out, "--spp", 2, "-D", "res=16",
                              "--variant", "scalar_rgb", "-q"], capsys)
    assert code == 0, err
    image, meta = exr.read_exr(out)
    assert image.shape == (16, 16, 3) and np.isfinite(image).all() and image.max() > 0
    assert meta["spp"] == 2 and meta["variant"] == "scalar_rgb"
    assert out.with_suffix(".png").is_file()
    assert str(out) in stdout


def test_compare_prints_metrics_and_writes_error_map(tmp_path, capsys):
    """compare: metrics against the second image; -o writes EXR + PNG error maps."""
    a = np.full((8, 8, 3), 1.0, np.float32)
    b = np.full((8, 8, 3), 1.0, np.float32)
    a[0, 0] = 2.0
    exr.write_exr(tmp_path / "a.exr", a)
    exr.write_exr(tmp_path / "b.exr", b)
    code, stdout, err = _run(["compare", tmp_path / "a.exr", tmp_path / "b.exr",
                              "-o", tmp_path / "err.exr"], capsys)
    assert code == 0, err
    assert "max_abs=1" in stdout and "rmse=" in stdout
    assert (tmp_path / "err.exr").is_file() and (tmp_path / "err.png").is_file()


@pytest.mark.parametrize("case", ["missing", "malformed", "unknown_param", "bad_texture",
                                  "bad_define", "bad_variant", "bad_output", "bad_spp"])
def test_render_user_mistakes_are_one_line(case, scene_file, tmp_path, capsys):
    """Each kind of user mistake: one line on stderr naming the problem, exit status 2."""
    out = tmp_path / "x.exr"
    args = ["render", scene_file, "-o", out, "--variant", "scalar_rgb", "-q"]
    needles: tuple[str, ...] = ()
    if case == "missing":
        args[1] = tmp_path / "nope.xml"
        needles = ("nope.xml",)
    elif case == "malformed":
        scene_file.write_text("<scene version='3.0.0'><shape type='rectangle'></scene>")
        needles = ("quad.xml",)
    elif case == "unknown_param":
        scene_file.write_text(SCENE.format(extra='<float name="exponant" value="3"/>'))
        needles = ("exponant",)
    elif case == "bad_texture":
        (tmp_path / "broken.png").write_bytes(b"not a png")
        scene_file.write_text(SCENE.format(
            extra='<texture type="bitmap" name="diffuse_reflectance">'
                  f'<string name="filename" value="{tmp_path / "broken.png"}"/></texture>'))
        needles = ("broken.png",)
    elif case == "bad_define":
        args += ["-D", "res"]
        needles = ("-D", "name=value")
    elif case == "bad_variant":
        args[args.index("scalar_rgb")] = "gpu_fast"
        needles = ("gpu_fast",)
    elif case == "bad_output":
        args[3] = tmp_path / "x.png"
        needles = ("x.png", ".exr")
    elif case == "bad_spp":
        args += ["--spp", "0"]
        needles = ("--spp",)
    code, _, err = _run(args, capsys)
    _assert_user_error(code, err, *needles)
    assert not out.exists()


def test_compare_missing_file(tmp_path, capsys):
    """compare with a missing input names the file."""
    code, _, err = _run(["compare", tmp_path / "a.exr", tmp_path / "b.exr"], capsys)
    _assert_user_error(code, err, "a.exr")


def test_usage_error_is_one_line(capsys):
    """argparse usage errors are one line too (not usage + error)."""
    with pytest.raises(SystemExit) as info:
        cli.main(["render"])
    assert info.value.code == cli.EXIT_USAGE
    _assert_user_error(cli.EXIT_USAGE, capsys.readouterr().err, "required")


def test_console_script_exit_status(tmp_path):
    """The installed entry point itself: exit 2, one stderr line, no traceback."""
    proc = subprocess.run([sys.executable, "-m", "mi_normalmap.cli", "render",
                           str(tmp_path / "missing.xml"), "-o", str(tmp_path / "o.exr")],
                          capture_output=True, text=True, timeout=120)
    _assert_user_error(proc.returncode, proc.stderr, "missing.xml")


QUAD_OBJ = """v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
f 1/1 2/2 3/3 4/4
"""


def test_tangents_verb_writes_npz_and_rejects_obj_output(tmp_path, capsys):
    """tangents: an OBJ quad gets unit tangents along +u; OBJ output (no place for tangents)
    and a missing input are one-line errors naming the path."""
    src = tmp_path / "quad.obj"
    src.write_text(QUAD_OBJ)
    code, _, err = _run(["tangents", src, "-o", tmp_path / "quad.npz"], capsys)
    assert code == 0, err
    tangents = np.load(tmp_path / "quad.npz")["tangents"]
    assert tangents.shape == (2, 3, 4)
    np.testing.assert_allclose(tangents[..., :3], np.broadcast_to([1, 0, 0], (2, 3, 3)), atol=1e-6)
    # Mitsuba flips an OBJ's v on load (so do we, by default): the bitangent runs along -y.
    assert (tangents[..., 3] == -1).all()
    code, _, err = _run(["tangents", src, "-o", tmp_path / "out.obj"], capsys)
    _assert_user_error(code, err, "out.obj")
    code, _, err = _run(["tangents", tmp_path / "none.obj", "-o", tmp_path / "o.npz"], capsys)
    _assert_user_error(code, err, "none.obj")


def test_tangents_timings_name_every_stage(tmp_path, capsys):
    """--timings: one line with parse, tangents, split and write, which add up to no more
    than the total."""
    src = tmp_path / "quad.obj"
    src.write_text(QUAD_OBJ)
    code, out, err = _run(["tangents", src, "-o", tmp_path / "quad.ply", "--timings"], capsys)
    assert code == 0, err
    line = next(x for x in out.splitlines() if x.startswith("timings: "))
    parts = dict(p.split()[:2] for p in line.removeprefix("timings: ").split(", ")
                 if not p.startswith("other"))
    assert set(parts) == {"parse", "tangents", "split", "write"}
    total = float(line.rsplit("(total ", 1)[1].split()[0])
    # every figure is printed rounded to 1 ms: the printed parts and total may each be off
    # by half of it, so their sum may exceed the total by (parts + 1) / 2 ms at most
    assert sum(float(v) for v in parts.values()) <= total + (len(parts) + 1) * 0.5e-3


def test_sweep_verb_renders_each_value_and_resumes(scene_file, tmp_path, capsys):
    """sweep: one EXR per value of $res (an XML parameter: a reload per job), a manifest and
    a summary table; a second run keeps complete outputs; malformed or unbounded --values is
    a one-line error."""
    out = tmp_path / "sweep"
    args = ["sweep", scene_file, "-o", out, "--param", "res", "--values", "8,12",
            "--spp", 1, "--variant", "scalar_rgb"]
    code, stdout, err = _run(args, capsys)
    assert code == 0, err
    assert "2 rendered" in stdout and (out / "manifest.jsonl").is_file()
    assert "frame_0001  rendered" in stdout  # the table
    assert [exr.read_exr(out / f"frame_{k:04d}.exr")[0].shape[0] for k in (0, 1)] == [8, 12]
    code, stdout, err = _run(args, capsys)
    assert code == 0 and "0 rendered, 2 skipped" in stdout, (stdout, err)
    for values in ("1:x:2", "0:360:1000000000"):
        code, _, err = _run(args[:7] + [values] + args[8:], capsys)
        _assert_user_error(code, err, values)


def test_sweep_verb_job_files_and_traverse_names(tmp_path, capsys):
    """sweep --jobs (JSON and CSV) sets traverse names in place; --param with a traverse name
    parses vectors; an unknown name, two job sources, or a folder another sweep holds are
    one-line errors."""
    import json

    from mi_normalmap.batch.manifest import FolderLock
    from tests.batch.helpers import write_scene

    scene = write_scene(tmp_path)
    (tmp_path / "jobs.json").write_text(json.dumps([
        {"name": "dim", "light.intensity.value": 0.5}, {"light.position": [0, 0.2, 1]}]))
    (tmp_path / "jobs.csv").write_text("name,light.intensity.value\ndim,0.5\n")
    base = ["--spp", 2, "--variant", "scalar_rgb", "-q"]
    code, stdout, err = _run(["sweep", scene, "-o", tmp_path / "a", "--jobs",
                              tmp_path / "jobs.json", *base], capsys)
    assert code == 0 and "2 rendered" in stdout, err
    code, stdout, err = _run(["sweep", scene, "-o", tmp_path / "b", "--jobs",
                              tmp_path / "jobs.csv", *base], capsys)
    assert code == 0, err
    np.testing.assert_array_equal(exr.read_exr(tmp_path / "a" / "dim.exr")[0],
                                  exr.read_exr(tmp_path / "b" / "dim.exr")[0])
    code, stdout, err = _run(["sweep", scene, "-o", tmp_path / "c", "--param",
                              "light.position", "--values", "0 0.2 1,0.3 0.2 1", *base], capsys)
    assert code == 0 and "2 rendered" in stdout, err
    np.testing.assert_array_equal(exr.read_exr(tmp_path / "c" / "frame_0000.exr")[0],
                                  exr.read_exr(tmp_path / "a" / "frame_0001.exr")[0])
    code, _, err = _run(["sweep", scene, "-o", tmp_path / "d", "--param", "light.positon",
                         "--values", "0 0 1", *base], capsys)
    _assert_user_error(code, err, "light.positon", "light.position")
    code, _, err = _run(["sweep", scene, "-o", tmp_path / "d", "--param", "res", "--values",
                         "4", "--jobs", tmp_path / "jobs.json", *base], capsys)
    _assert_user_error(code, err, "--jobs")
    with FolderLock(tmp_path / "a"):
        code, _, err = _run(["sweep", scene, "-o", tmp_path / "a", "--jobs",
                             tmp_path / "jobs.json", "--seed", 1, *base], capsys)
    _assert_user_error(code, err, "in use by another sweep")


def test_sweep_verb_preview_and_exr_compression(tmp_path, capsys):
    """sweep writes EXRs without compression and no PNG by default; --preview adds the PNG
    previews and --exr-compression the EXR's compression (same pixels); an unknown
    compression is a one-line error."""
    import OpenEXR

    from tests.batch.helpers import write_scene

    scene = write_scene(tmp_path)
    base = ["sweep", scene, "--param", "light.intensity.value", "--values", "1,2", "--spp", 2,
            "--variant", "scalar_rgb", "-q"]
    code, _, err = _run(base + ["-o", tmp_path / "a"], capsys)
    assert code == 0, err
    assert not list((tmp_path / "a").glob("*.png"))
    code, _, err = _run(base + ["-o", tmp_path / "b", "--preview", "--exr-compression", "zip"],
                        capsys)
    assert code == 0, err
    for name in ("frame_0000", "frame_0001"):
        a, b = tmp_path / "a" / f"{name}.exr", tmp_path / "b" / f"{name}.exr"
        assert (tmp_path / "b" / f"{name}.png").is_file()
        assert OpenEXR.File(str(a)).header()["compression"] == OpenEXR.NO_COMPRESSION
        assert OpenEXR.File(str(b)).header()["compression"] == OpenEXR.ZIP_COMPRESSION
        np.testing.assert_array_equal(exr.read_exr(a)[0], exr.read_exr(b)[0])
    with pytest.raises(SystemExit) as info:
        _run(base + ["-o", tmp_path / "c", "--exr-compression", "lzma"], capsys)
    _assert_user_error(info.value.code, capsys.readouterr().err, "lzma", "none")


def test_sweep_verb_writer(tmp_path, capsys):
    """--writer process and --writer thread write the same EXRs; another value is a one-line
    error."""
    from tests.batch.helpers import write_scene

    scene = write_scene(tmp_path)
    base = ["sweep", scene, "--param", "light.intensity.value", "--values", "1,2", "--spp", 2,
            "--variant", "scalar_rgb", "-q"]
    for kind in ("process", "thread", "inline"):
        code, _, err = _run(base + ["-o", tmp_path / kind, "--writer", kind], capsys)
        assert code == 0, err
    for name in ("frame_0000", "frame_0001"):
        for kind in ("process", "inline"):
            np.testing.assert_array_equal(exr.read_exr(tmp_path / kind / f"{name}.exr")[0],
                                          exr.read_exr(tmp_path / "thread" / f"{name}.exr")[0])
    with pytest.raises(SystemExit) as info:
        _run(base + ["-o", tmp_path / "c", "--writer", "fork"], capsys)
    _assert_user_error(info.value.code, capsys.readouterr().err, "fork", "thread")


def test_sweep_verb_freeze(tmp_path, capsys):
    """The default (frozen where safe), --freeze and --no-freeze write the same images of a
    light sweep (TOL.f32); a parameter a frozen render may not follow renders traced by
    default and is a one-line error naming it with --freeze, exit 2."""
    from mi_normalmap.scenes.chapter import SCENE_FILES

    scene = SCENE_FILES["rotating"]
    base = ["sweep", scene, "--param", "light.position", "--values", "0 1 1,0.5 1 1,1 0 1",
            "--spp", 2, "-D", "width=8", "-D", "height=8", "--variant", "llvm_ad_rgb", "-q"]
    for flags, out in (([], "auto"), (["--freeze"], "frozen"), (["--no-freeze"], "traced")):
        code, _, err = _run(base + flags + ["-o", tmp_path / out], capsys)
        assert code == 0 and "Warning" not in err, err
    for k in range(3):
        name = f"frame_{k:04d}.exr"
        traced = exr.read_exr(tmp_path / "traced" / name)[0]
        for out in ("auto", "frozen"):
            np.testing.assert_allclose(exr.read_exr(tmp_path / out / name)[0], traced,
                                       rtol=0, atol=TOL.f32, err_msg=out)
    fov = ["sweep", scene, "--param", "camera.x_fov", "--values", "40,50", "--spp", 2,
           "-D", "width=8", "-D", "height=8", "--variant", "llvm_ad_rgb", "-q"]
    code, _, err = _run(fov + ["-o", tmp_path / "fov"], capsys)
    assert code == 0, err
    code, _, err = _run(fov + ["--freeze", "-o", tmp_path / "fov_frozen"], capsys)
    _assert_user_error(code, err, "camera.x_fov", "FREEZE_SAFE")


def test_convert_verb_writes_a_renderable_scene(tmp_path, capsys):
    """convert: the shipped barrel (OBJ + MTL with normal maps) becomes an XML scene with one
    PLY per material, which the render verb renders; a non-.xml output is refused."""
    from mi_normalmap.scenes import brickwall as scenes

    obj = scenes.SCENES_DIR / "models" / "barrel.obj"
    xml = tmp_path / "barrel.xml"
    code, stdout, err = _run(["convert", obj, "-o", xml, "--width", 16, "--height", 16,
                              "--spp", 1, "--variant", "llvm_ad_rgb"], capsys)
    assert code == 0, err
    assert "2 shape(s)" in stdout and len(list(tmp_path.glob("*.ply"))) == 2
    code, _, err = _run(["render", xml, "-o", tmp_path / "b.exr", "--variant", "llvm_ad_rgb",
                         "-q"], capsys)
    assert code == 0, err
    image, _ = exr.read_exr(tmp_path / "b.exr")
    assert image.shape == (16, 16, 3) and np.isfinite(image).all() and image.max() > 0
    code, _, err = _run(["convert", obj, "-o", tmp_path / "b.obj"], capsys)
    _assert_user_error(code, err, "b.obj", ".xml")


def test_convert_without_a_variant_writes_what_a_variant_writes(tmp_path):
    """convert without --variant imports no Mitsuba (its files need none) and writes the
    same PLY bytes as with the LLVM variant active: the tangents run on the same backend."""
    from mi_normalmap.scenes import brickwall as scenes

    obj = scenes.SCENES_DIR / "models" / "barrel.obj"
    code = ("import sys; from mi_normalmap.cli import main; rc = main(sys.argv[1:]); "
            "print('mitsuba imported:', 'mitsuba' in sys.modules); sys.exit(rc)")
    env = {k: v for k, v in __import__("os").environ.items() if k != "MI_NORMALMAP_VARIANT"}
    outs = {}
    for name, extra in (("plain", []), ("llvm", ["--variant", "llvm_ad_rgb"])):
        folder = tmp_path / name
        folder.mkdir()
        res = subprocess.run([sys.executable, "-c", code, "convert", str(obj), "-o",
                              str(folder / "barrel.xml"), *extra], capture_output=True,
                             text=True, env=env)
        assert res.returncode == 0, res.stderr
        assert f"mitsuba imported: {name == 'llvm'}" in res.stdout
        outs[name] = {p.name: p.read_bytes() for p in sorted(folder.glob("*.ply"))}
    assert outs["plain"] and outs["plain"] == outs["llvm"]


def test_building_the_parser_imports_no_format_module():
    """`tangents` and `convert` write no EXR: building the parser does not import the EXR
    module (--exr-compression's choices are read on use), and the choices still work."""
    code = ("import sys; from mi_normalmap.cli import build_parser; p = build_parser(); "
            "print('mi_normalmap.io.exr' in sys.modules); "
            "a = p.parse_args(['sweep', 's.xml', '-o', 'd', '--param', 'x', '--values', '1', "
            "'--exr-compression', 'piz']); print(a.exr_compression)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "piz"]
