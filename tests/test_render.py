"""Tests of mi_normalmap.render: scene loading errors, multi-pass rendering, files written."""
from __future__ import annotations

import io
import re
import sys

import numpy as np
import pytest
from PIL import Image

from mi_normalmap import render as R
from mi_normalmap.images import to_srgb8
from mi_normalmap.io.exr import read_exr
from mi_normalmap.render import (SceneError, SceneNotFoundError, load_scene, render,
                                 render_to_files)

from tests.support import TOL


def _scene_dict(width: int = 32, spp: int = 4) -> dict:
    """A diffuse floor seen from above under a constant sky, a point light and an occluder:
    every pixel is noisy (sky sampling), box filter, ``direct`` integrator."""
    import mitsuba as mi

    T = mi.ScalarTransform4f
    return {
        "type": "scene",
        "integrator": {"type": "direct"},
        "sensor": {
            "type": "perspective", "fov": 40,
            "to_world": T().look_at(origin=[0, 0, 2], target=[0, 0, 0], up=[0, 1, 0]),
            "sampler": {"type": "independent", "sample_count": spp},
            "film": {"type": "hdrfilm", "width": width, "height": width,
                     "rfilter": {"type": "box"}},
        },
        "floor": {"type": "rectangle",
                  "bsdf": {"type": "diffuse",
                           "reflectance": {"type": "rgb", "value": [0.6, 0.5, 0.4]}}},
        "occluder": {"type": "rectangle", "to_world": T().translate([0.3, 0.2, 0.6]).scale(0.5),
                     "bsdf": {"type": "diffuse"}},
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": [0.5, 0.5, 0.5]}},
        "lamp": {"type": "point", "position": [-0.6, 0.3, 0.8],
                 "intensity": {"type": "rgb", "value": [0.5, 0.5, 0.5]}},
    }


GOOD_XML = """<scene version="3.0.0">
    <default name="refl" value="0.2"/>
    <integrator type="direct"/>
    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world"><lookat origin="0, 0, 2" target="0, 0, 0" up="0, 1, 0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="4"/></sampler>
        <film type="hdrfilm">
            <integer name="width" value="16"/><integer name="height" value="16"/>
            <rfilter type="box"/>
        </film>
    </sensor>
    <shape type="rectangle">
        <bsdf type="diffuse"><rgb name="reflectance" value="$refl"/></bsdf>
    </shape>
    <emitter type="constant"><rgb name="radiance" value="0.5"/></emitter>
    <emitter type="point"><point name="position" x="0" y="0" z="1"/><rgb name="intensity" value="1"/></emitter>
</scene>
"""

TEXTURED = '<texture type="bitmap" name="reflectance"><string name="filename" value="{}"/></texture>'


@pytest.fixture
def good_xml(tmp_path):
    path = tmp_path / "good.xml"
    path.write_text(GOOD_XML)
    return path


# ---------------------------------------------------------------------------------------
# Loading and its errors
# ---------------------------------------------------------------------------------------
def test_params_substitute_xml_parameters(good_xml, llvm):
    """-D parameters reach the XML: doubling the diffuse reflectance doubles a direct-only
    render sample for sample (same seed)."""
    one = render(good_xml, 4, seed=5, params={"refl": "0.2"}, progress=False)
    two = render(good_xml, 4, seed=5, params={"refl": 0.4}, progress=False)
    assert one.max() > 0
    np.testing.assert_allclose(two, 2 * one, rtol=TOL.f32, atol=0)


def _write_bad(tmp_path, kind) -> tuple:
    """A broken variant of GOOD_XML: returns (path, params, [expected substrings])."""
    xml, params = GOOD_XML, {}
    if kind == "malformed":
        xml = xml.replace('<integrator type="direct"/>', '<integrator type="direct"')
        expect = ["Error parsing"]
    elif kind == "unknown property":
        xml = xml.replace('name="fov"', 'name="fovv"')
        expect = ['"fovv"', "unreferenced property"]
    elif kind == "missing texture":
        xml = xml.replace('<rgb name="reflectance" value="$refl"/>', TEXTURED.format("nope.png"))
        expect = ["nope.png", "bitmap", "No such file"]
    elif kind == "corrupt texture":
        (tmp_path / "junk.png").write_bytes(b"this is not a png")
        xml = xml.replace('<rgb name="reflectance" value="$refl"/>', TEXTURED.format("junk.png"))
        expect = ["junk.png", "bitmap"]
    elif kind == "unknown plugin":
        xml = xml.replace('type="direct"', 'type="directt"')
        expect = ['"directt" not found']
    elif kind == "unused -D parameter":
        params = {"reffl": "0.3"}
        expect = ["$reffl=0.3", "unused parameters"]
    elif kind == "undefined parameter":
        xml = xml.replace('<default name="refl" value="0.2"/>', "")
        expect = ["undefined parameter: $refl"]
    else:
        raise AssertionError(kind)
    path = tmp_path / "bad scene.xml"
    path.write_text(xml)
    return path, params, expect


@pytest.mark.parametrize("kind", ["malformed", "unknown property", "missing texture",
                                  "corrupt texture", "unknown plugin", "unused -D parameter",
                                  "undefined parameter"])
def test_load_errors_are_one_line_naming_file_and_problem(tmp_path, llvm, kind):
    """Each way a user can break a scene gives a SceneError (a ValueError) whose text is one
    line, ``FILE:LINE:COL: problem`` naming the offending item, without Mitsuba's
    source-location tags; the full message stays available as .detail."""
    path, params, expect = _write_bad(tmp_path, kind)
    with pytest.raises(SceneError) as info:
        load_scene(path, params)
    msg = str(info.value)
    assert isinstance(info.value, ValueError)
    assert "\n" not in msg and "[parser.cpp" not in msg and "[FileStream]" not in msg
    assert msg.startswith(str(path)), msg
    if kind != "unused -D parameter":  # Mitsuba locates all but this one: FILE:LINE:COL:
        assert re.match(re.escape(str(path)) + r":\d+:\d+: \S", msg), msg
    for token in expect:
        assert token in msg, msg
    assert info.value.detail and info.value.path == str(path)


def test_plugin_exception_is_reduced_to_its_message(tmp_path, llvm):
    """An exception raised inside a Python plugin's constructor reaches the user as its own
    last line ("ValueError: ..."), not as an embedded traceback."""
    import mitsuba as mi

    class Refusing(mi.BSDF):
        def __init__(self, props):
            super().__init__(props)
            raise ValueError("refusing: exponent=-1.0 is negative; accepted: >= 0")

    mi.register_bsdf("test_render_refusing", lambda props: Refusing(props))
    path = tmp_path / "plugin.xml"
    path.write_text(GOOD_XML.replace('type="diffuse"', 'type="test_render_refusing"'))
    with pytest.raises(SceneError) as info:
        load_scene(path)
    msg = str(info.value)
    assert "\n" not in msg and "Traceback" not in msg
    assert msg.endswith("ValueError: refusing: exponent=-1.0 is negative; accepted: >= 0")


def test_missing_scene_file_is_a_file_not_found_scene_error(tmp_path, llvm):
    """A missing scene file raises SceneNotFoundError: both a FileNotFoundError carrying the
    path and a SceneError, with a one-line message naming it."""
    missing = tmp_path / "absent.xml"
    with pytest.raises(FileNotFoundError) as info:
        load_scene(missing)
    err = info.value
    assert isinstance(err, SceneNotFoundError) and isinstance(err, SceneError)
    assert err.filename == str(missing) and str(missing) in str(err) and "\n" not in str(err)


@pytest.mark.parametrize("params, error, match", [
    ({"1x": "1"}, ValueError, "not a valid XML"),
    ({"a-b": "1"}, ValueError, "not a valid XML"),
    ({"x": [1]}, TypeError, "accepted: str, int, float, bool"),
])
def test_bad_parameter_names_and_values(good_xml, llvm, params, error, match):
    """-D names must be XML parameter names and values scalars; the message names them."""
    with pytest.raises(error, match=match):
        load_scene(good_xml, params)


# ---------------------------------------------------------------------------------------
# Rendering in passes
# ---------------------------------------------------------------------------------------
def test_single_pass_is_mi_render(variant):
    """With one pass, render() returns exactly mi.render(scene, spp, seed) as float32."""
    import mitsuba as mi

    scene = mi.load_dict(_scene_dict(16))
    ours = render(scene, 8, seed=3, passes=1, progress=False)
    theirs = np.array(mi.render(scene, spp=8, seed=3))
    assert ours.dtype == np.float32 and ours.shape == (16, 16, 3)
    np.testing.assert_array_equal(ours, theirs)


def test_passes_are_equally_weighted_seeded_renders(llvm):
    """k passes are the equal-weight mean of mi.render with spp/k samples and seeds
    seed*k + i (the documented seed sequence), exactly."""
    import mitsuba as mi

    scene = mi.load_dict(_scene_dict(16))
    k, seed = 3, 2
    ours = render(scene, 6, seed=seed, passes=k, progress=False)
    parts = [np.array(mi.render(scene, spp=2, seed=seed * k + i), dtype=np.float64)
             for i in range(k)]
    np.testing.assert_array_equal(ours, (sum(parts) / k).astype(np.float32))


def test_render_is_deterministic_per_seed(variant):
    """The same seed reproduces the image bit for bit; another seed changes it."""
    import mitsuba as mi

    scene = mi.load_dict(_scene_dict(16))
    a = render(scene, 4, seed=11, passes=2, progress=False)
    b = render(scene, 4, seed=11, passes=2, progress=False)
    c = render(scene, 4, seed=12, passes=2, progress=False)
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)


def test_mean_of_passes_is_distributed_like_one_render(llvm):
    """Box filter: the mean of 4 passes of N spp and a render of 4N spp estimate the same
    image (their difference has zero mean) with the same noise (its energy matches that of
    the difference of two independent 4N-spp renders)."""
    import mitsuba as mi

    scene = mi.load_dict(_scene_dict(64))
    n = 4
    mean4 = render(scene, 4 * n, seed=0, passes=4, progress=False)
    single = [render(scene, 4 * n, seed=s, passes=1, progress=False) for s in (101, 102, 103)]

    def per_pixel(x, y):
        return (x.astype(np.float64) - y).sum(axis=-1)

    d = per_pixel(mean4, single[0])          # passes vs single
    d_ref = per_pixel(single[1], single[2])  # single vs single
    z = d.sum() / np.sqrt((d ** 2).sum())
    log_ratio = np.log((d ** 2).sum() / (d_ref ** 2).sum())
    assert abs(z) < TOL.render_mean_z, z
    assert abs(log_ratio) < TOL.render_log_var_ratio, log_ratio


def test_spp_none_uses_the_scene_sample_count(llvm):
    """spp=None renders the sampler's sample_count from the scene."""
    import mitsuba as mi

    scene = mi.load_dict(_scene_dict(16, spp=4))
    np.testing.assert_array_equal(render(scene, None, seed=1, progress=False),
                                  render(scene, 4, seed=1, progress=False))


def test_automatic_passes_bound_samples_per_launch(llvm, monkeypatch, tmp_path):
    """passes=None picks the fewest passes dividing spp that keep W*H*spp/passes within
    MAX_SAMPLES_PER_PASS."""
    import mitsuba as mi

    scene = mi.load_dict(_scene_dict(16))
    monkeypatch.setattr(R, "MAX_SAMPLES_PER_PASS", 16 * 16 * 4)
    res = render_to_files(scene, tmp_path / "a.exr", spp=12, progress=False)
    assert (res.spp, res.passes) == (12, 3)  # 1 or 2 passes exceed 4 spp/pixel; 3 is the first
    np.testing.assert_array_equal(res.image, render(scene, 12, passes=3, progress=False))


@pytest.mark.parametrize("kwargs, error, match", [
    ({"spp": 6, "passes": 4}, ValueError, "not divisible by passes=4"),
    ({"spp": 0}, ValueError, "spp must be an integer >= 1; got 0"),
    ({"spp": 2.5}, ValueError, "spp must be an integer >= 1; got 2.5"),
    ({"spp": 4, "passes": 0}, ValueError, "passes must be an integer >= 1; got 0"),
    ({"spp": 4, "seed": -1}, ValueError, "seed must be a non-negative int"),
    ({"spp": 4, "seed": 2 ** 31, "passes": 2}, ValueError, "32-bit seeds"),
    ({"spp": 4, "sensor": 1}, ValueError, "sensor=1"),
])
def test_bad_render_arguments(llvm, kwargs, error, match):
    """Invalid spp / passes / seed / sensor are refused by name before rendering."""
    with pytest.raises(error, match=match):
        render(_scene_dict(8), progress=False, **kwargs)


def test_bad_scene_argument(llvm):
    """Only mi.Scene, dicts and paths are scenes; params need a path."""
    with pytest.raises(TypeError, match="got int"):
        render(42, 4)
    with pytest.raises(ValueError, match="params apply to an XML file"):
        render(_scene_dict(8), 4, params={"a": "1"})


class _Terminal(io.StringIO):
    def isatty(self):
        return True


@pytest.mark.parametrize("progress, tty, shown", [(True, True, True), (False, True, False),
                                                  (True, False, False)])
def test_progress_bar_only_on_a_terminal(llvm, monkeypatch, progress, tty, shown):
    """A tqdm bar over passes goes to stderr when progress=True and stderr is a terminal,
    and nothing is written otherwise."""
    import mitsuba as mi

    scene = mi.load_dict(_scene_dict(8))
    err = _Terminal() if tty else io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    render(scene, 4, passes=2, progress=progress)
    assert ("render 4 spp" in err.getvalue() and "/2 [" in err.getvalue()) is shown
    if not shown:
        assert err.getvalue() == ""


# ---------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------
def test_render_to_files_writes_exr_png_and_metadata(good_xml, tmp_path, llvm):
    """render_to_files writes the render as EXR (typed metadata describing the run) and its
    sRGB preview as a PNG with the same stem; the image equals render() with the seed."""
    import mitsuba as mi

    out = tmp_path / "sub" / "wall.exr"
    res = render_to_files(good_xml, out, spp=4, seed=7, params={"refl": "0.3"},
                          exposure=1.0, passes=2, progress=False)
    assert res.exr_path == out and res.png_path == out.with_suffix(".png")
    image, meta = read_exr(out)
    np.testing.assert_array_equal(image, res.image)
    np.testing.assert_array_equal(image, render(good_xml, 4, seed=7, passes=2, progress=False,
                                                params={"refl": "0.3"}))
    expected = {"scene": str(good_xml), "spp": 4, "seed": 7, "passes": 2, "params": "refl=0.3",
                "variant": "llvm_ad_rgb", "mitsuba_version": mi.__version__}
    assert {k: meta[k] for k in expected} == expected
    assert isinstance(meta["render_time_s"], float) and meta["render_time_s"] > 0
    with Image.open(res.png_path) as png:
        np.testing.assert_array_equal(np.asarray(png), to_srgb8(image, 1.0))


def test_render_to_files_refuses_non_exr_names(good_xml, tmp_path, llvm):
    """The output must be named *.exr (the preview takes the .png beside it)."""
    with pytest.raises(ValueError, match="must end in .exr"):
        render_to_files(good_xml, tmp_path / "out.png", spp=4)
    assert list(tmp_path.iterdir()) == [good_xml]
