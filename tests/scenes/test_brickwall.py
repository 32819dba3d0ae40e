"""Scene assembly (mi_normalmap.scenes) and scenes/brickwall.xml.

The dictionary built from a description loads into Mitsuba with exactly the description's
parameters; the XML demo and :func:`brickwall_description` are the same scene (same
parameters, same pixels for the same seed); the demo renders what the reference computes.
"""
from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from tests.support import TOL, traversed_arrays
from mi_normalmap import reference as R
from mi_normalmap.scenes import brickwall as scenes


def small_scene(material: str = "blinnphong", camera: str = "perspective",
                normal_map: bool = True, flip: bool = False, shadowing: bool = True,
                steep: bool = False) -> R.QuadScene:
    """A tilted, scaled quad with array textures (no files), in any of the supported forms."""
    rng = np.random.default_rng(5)
    quad = np.diag([1.5, 0.8, 1.0, 1.0])
    quad[:3, 3] = [0.1, -0.2, 0.3]
    to_world = R.look_at([0.3, 0.4, 3.0], [0.0, 0.0, 0.3], [0.0, 1.0, 0.0])
    if camera == "perspective":
        cam = R.PerspectiveCamera(to_world, 24, 16, fov=48.0)
    else:
        cam = R.OrthographicCamera(to_world @ np.diag([1.6, 1.6, 1.0, 1.0]), 24, 16)
    kd = R.ImageTexture(rng.random((6, 5, 3)), filter_type="nearest", wrap_mode="mirror")
    if material == "blinnphong":
        mat = R.BlinnPhong(kd, ks=[0.1, 0.2, 0.05], exponent=12.0)
    else:
        mat = R.Lambertian(kd)
    nm = None
    if normal_map:
        texels = rng.normal(scale=1.0 if steep else 0.3, size=(8, 8, 3)) + [0.0, 0.0, 1.0]
        texels /= np.linalg.norm(texels, axis=-1, keepdims=True)
        nm = R.NormalMap(R.ImageTexture(texels * 0.5 + 0.5, wrap_mode="clamp"),
                         flip_invalid_normals=flip, use_shadowing_function=shadowing)
    return R.QuadScene(quad, cam, R.PointLight([0.5, 1.0, 2.0], [2.0, 3.0, 4.0]), mat, nm)


def f32(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32).astype(np.float64)


@pytest.mark.parametrize("material,camera,normal_map", [
    ("blinnphong", "perspective", True),
    ("diffuse", "orthographic", True),
    ("blinnphong", "perspective", False),
])
def test_scene_dict_carries_the_description(variant, material, camera, normal_map):
    """Every parameter of the description arrives in the loaded Mitsuba scene: transforms,
    field of view, film, light, material constants and the textures' texels (as float32)."""
    import mitsuba as mi

    desc = small_scene(material, camera, normal_map)
    scene = mi.load_dict(scenes.scene_dict(desc, spp=3, seed=2))
    p = traversed_arrays(mi.traverse(scene))
    np.testing.assert_allclose(p["quad.to_world"], desc.to_world, atol=TOL.f32)
    np.testing.assert_allclose(p["camera.to_world"], desc.camera.to_world, atol=TOL.f32)
    assert list(p["camera.film.size"]) == [desc.camera.width, desc.camera.height]
    if camera == "perspective":
        assert p["camera.x_fov"] == pytest.approx(desc.camera.fov)
    np.testing.assert_allclose(p["light.position"], desc.light.position, atol=TOL.f32)
    np.testing.assert_allclose(p["light.intensity.value"], desc.light.intensity)
    bsdf = "quad.bsdf.nested_bsdf." if normal_map else "quad.bsdf."
    if material == "blinnphong":
        np.testing.assert_array_equal(p[bsdf + "diffuse_reflectance.data"], f32(desc.material.kd.data))
        np.testing.assert_allclose(p[bsdf + "specular_reflectance.value"],
                                   desc.material.ks, atol=TOL.f32)
        assert p[bsdf + "exponent.value"] == desc.material.exponent
    else:
        np.testing.assert_array_equal(p[bsdf + "reflectance.data"], f32(desc.material.kd.data))
    if normal_map:
        np.testing.assert_array_equal(p["quad.bsdf.normalmap.data"],
                                      f32(desc.normal_map.texture.data))
    sensor = scene.sensors()[0]
    assert sensor.sampler().sample_count() == 3
    film = sensor.film()
    assert str(film.rfilter()).startswith("BoxFilter") and film.rfilter().radius() == 0.5
    assert "pixel_format = rgb" in str(film) and "component_format = float32" in str(film)


@pytest.mark.parametrize("flip", [True, False])
@pytest.mark.parametrize("shadowing", [True, False])
def test_scene_dict_passes_normalmap_options(llvm, flip, shadowing):
    """flip_invalid_normals and use_shadowing_function reach Mitsuba's normalmap (which does
    not expose them to mi.traverse): the loaded quad's BSDF evaluates as the reference with
    the same options, and measurably unlike it with either option toggled."""
    import dataclasses

    import drjit as dr
    import mitsuba as mi

    desc = small_scene(flip=flip, shadowing=shadowing, steep=True)
    bsdf = mi.load_dict(scenes.scene_dict(desc)).shapes()[0].bsdf()
    rng = np.random.default_rng(6)
    n = 5000
    tbn = R.quad_frame(desc.to_world)
    uv = rng.random((n, 2))
    wi, wo = (rng.normal(size=(n, 3)) for _ in range(2))
    wi, wo = (w / np.linalg.norm(w, axis=1, keepdims=True) for w in (wi, wo))
    wi[:, 2], wo[:, 2] = np.abs(wi[:, 2]), np.abs(wo[:, 2])  # local: above the horizon
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.sh_frame = mi.Frame3f(*(mi.Vector3f(*np.tile(tbn[:, k], (n, 1)).T) for k in range(3)))
    si.uv = mi.Point2f(*uv.T)
    si.wi = mi.Vector3f(*wi.T)
    theirs = np.array(bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(*wo.T))).T

    def ref(nm):
        return R.bsdf_eval(desc.material, nm, tbn, uv, wi @ tbn.T, wo @ tbn.T)

    scale = np.abs(ref(desc.normal_map)).max()
    np.testing.assert_allclose(theirs, ref(desc.normal_map), rtol=TOL.ref_pointwise,
                               atol=TOL.ref_pointwise * scale)
    for option in ("flip_invalid_normals", "use_shadowing_function"):
        toggled = dataclasses.replace(desc.normal_map,
                                      **{option: not getattr(desc.normal_map, option)})
        assert np.abs(theirs - ref(toggled)).max() > 100 * TOL.ref_pointwise * scale, option


def test_texture_dict_hands_over_files_or_arrays(scalar, tmp_path):
    """A texture loaded from a file goes to Mitsuba as that file, with its raw flag; an array
    goes as a float32 bitmap used raw; filter and wrap mode are passed either way."""
    from PIL import Image

    Image.fromarray(np.zeros((2, 3, 3), dtype=np.uint8)).save(tmp_path / "a.png")
    loaded = R.load_texture(tmp_path / "a.png", raw=False, filter_type="nearest",
                            wrap_mode="clamp")
    d = scenes.texture_dict(loaded)
    assert (d["filename"], d["raw"], d["filter_type"], d["wrap_mode"]) == \
        (str(tmp_path / "a.png"), False, "nearest", "clamp")
    array = scenes.texture_dict(R.ImageTexture(np.full((2, 3, 3), 0.25), wrap_mode="mirror"))
    assert "filename" not in array and array["raw"] is True and array["wrap_mode"] == "mirror"
    np.testing.assert_array_equal(np.array(array["bitmap"]), np.full((2, 3, 3), 0.25))


def test_scene_dict_rejects_bad_arguments():
    """Wrong scene type, spp or seed: errors naming the argument and what is accepted."""
    desc = small_scene()
    with pytest.raises(TypeError, match=r"scene must be a QuadScene, got dict"):
        scenes.scene_dict({})
    with pytest.raises(ValueError, match=r"spp must be an integer >= 1; got 0"):
        scenes.scene_dict(desc, spp=0)
    with pytest.raises(ValueError, match=r"seed must be an integer >= 0; got -1"):
        scenes.scene_dict(desc, seed=-1)


# ---------------------------------------------------------------------------------------
# The brick-wall demo
# ---------------------------------------------------------------------------------------
def synthetic_brick_textures(folder) -> None:
    """Stand-ins for the demo's PNGs (8-bit sRGB colour, 8-bit raw DirectX normal map)."""
    from PIL import Image

    rng = np.random.default_rng(11)
    folder.mkdir(parents=True, exist_ok=True)
    colour = rng.integers(30, 220, size=(16, 24, 3), dtype=np.uint8)
    n = rng.normal(scale=0.3, size=(16, 24, 3)) + [0.0, 0.0, 1.0]
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    normal = np.round((n * 0.5 + 0.5) * 255).astype(np.uint8)
    Image.fromarray(colour).save(folder / scenes.BRICKWALL_TEXTURES["diffuse"])
    Image.fromarray(normal).save(folder / scenes.BRICKWALL_TEXTURES["normal"])


@pytest.fixture
def brickwall_copy(tmp_path):
    """scenes/brickwall.xml copied next to synthetic textures: (xml path, textures folder)."""
    xml = tmp_path / "brickwall.xml"
    shutil.copy(scenes.BRICKWALL_XML, xml)
    synthetic_brick_textures(tmp_path / "textures")
    return xml, tmp_path / "textures"


def test_brickwall_xml_is_the_description(llvm, brickwall_copy):
    """mi.load_file(brickwall.xml) and mi.load_dict(scene_dict(brickwall_description())) give
    the same parameters (every mi.traverse key and value) and the same pixels for one seed."""
    import mitsuba as mi

    xml, textures = brickwall_copy
    from_xml = mi.load_file(str(xml), spp=4, width=40, height=24)
    desc = scenes.brickwall_description(textures, width=40, height=24)
    from_dict = mi.load_dict(scenes.scene_dict(desc, spp=4))
    a, b = traversed_arrays(mi.traverse(from_xml)), traversed_arrays(mi.traverse(from_dict))
    assert sorted(a) == sorted(b)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    np.testing.assert_array_equal(np.array(mi.render(from_xml, seed=3)),
                                  np.array(mi.render(from_dict, seed=3)))


def test_brickwall_xml_defaults(scalar, brickwall_copy):
    """Without parameters the XML renders 512 x 512 at 64 spp; $spp/$width/$height override."""
    import mitsuba as mi

    xml, _ = brickwall_copy
    default = mi.load_file(str(xml)).sensors()[0]
    assert list(default.film().size()) == [512, 512]
    assert default.sampler().sample_count() == 64
    custom = mi.load_file(str(xml), spp=5, width=33, height=17).sensors()[0]
    assert list(custom.film().size()) == [33, 17] and custom.sampler().sample_count() == 5


def test_brickwall_without_normal_map_keeps_everything_else(brickwall_copy):
    """normal_map=False drops only the normalmap wrapper (the demo's "before" picture)."""
    _, textures = brickwall_copy
    with_map = scenes.brickwall_description(textures, width=8, height=8)
    without = scenes.brickwall_description(textures, width=8, height=8, normal_map=False)
    assert without.normal_map is None and with_map.normal_map is not None
    assert with_map.normal_map.texture.raw and not with_map.material.kd.raw
    np.testing.assert_array_equal(without.material.kd.data, with_map.material.kd.data)
    np.testing.assert_array_equal(without.camera.to_world, with_map.camera.to_world)


def test_brickwall_missing_textures_say_how_to_make_them(tmp_path):
    """An empty textures folder: FileNotFoundError naming the file and the generator command."""
    with pytest.raises(FileNotFoundError,
                       match=r"brick_diffuse.png.*mi-normalmap textures scenes/textures"):
        scenes.brickwall_description(tmp_path)


DEMO_TEXTURES = [scenes.SCENES_DIR / "textures" / f for f in scenes.BRICKWALL_TEXTURES.values()]


@pytest.mark.skipif(not all(p.is_file() for p in DEMO_TEXTURES),
                    reason="demo textures not generated (mi-normalmap textures scenes/textures)")
def test_brickwall_demo_converges_to_the_reference(llvm, artifacts_dir):
    """The shipped demo (scenes/brickwall.xml, its real textures) differs from the reference by
    exactly the Monte Carlo noise the reference predicts (pixel-area variance / spp), at
    every spp: no bias at all. A wrong green convention or v flip adds a bias that pushes the
    measured/predicted ratio far above 1 (checked by the last assertion)."""
    import mitsuba as mi

    from mi_normalmap import images


    from mi_normalmap.reference import measure

    desc = scenes.brickwall_description(width=64, height=64)
    reference, variance = R.render(desc, 16, return_variance=True)
    covered = R.pixel_coverage(desc)
    scene = mi.load_file(str(scenes.BRICKWALL_XML), width=64, height=64)
    for spp in (64, 256):
        image = np.array(mi.render(scene, spp=spp, seed=1), dtype=np.float64)
        result = measure.noise_ratio(image, reference, variance, spp, mask=covered)
        if not result.agrees(measure.NOISE_RATIO):
            images.write_error_map(artifacts_dir / f"brickwall-error-{spp}", image, reference)
        assert result.agrees(measure.NOISE_RATIO), (spp, result)
    flipped = dataclasses.replace(desc, normal_map=R.NormalMap(
        R.ImageTexture(desc.normal_map.texture.data[::-1])))
    wrong = measure.noise_ratio(image, R.render(flipped, 4), variance, 256, mask=covered)
    assert wrong.ratio > 2 * measure.NOISE_RATIO[1], wrong
