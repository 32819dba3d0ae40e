"""recover: joint unknowns (albedo, specular reflectance, exponent) and the normals'
parametrisations (slopes, unnormalised vector, height)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from tests.support import TOL

SIZE = 24


def _height():
    y, x = np.mgrid[0:SIZE, 0:SIZE] + 0.5
    return np.sin(2 * np.pi * x / 12) * np.cos(2 * np.pi * y / 8) \
        + 0.5 * np.sin(2 * np.pi * (x + y) / 24)


def _smooth_map(convention="opengl"):
    from mi_normalmap.textures import height_to_normal

    n = height_to_normal(_height(), strength=2.0, wrap="repeat", convention=convention)
    return (n * 0.5 + 0.5).astype(np.float32)


def _albedo():
    """A known albedo texture (linear RGB, every channel varying differently)."""
    y, x = np.mgrid[0:SIZE, 0:SIZE] + 0.5
    return np.stack([0.3 + 0.4 * x / SIZE, 0.5 + 0.2 * np.sin(2 * np.pi * y / SIZE),
                     np.full_like(x, 0.4)], axis=2).astype(np.float32)


TRUE_KS, TRUE_P = 0.3, 32.0
START_KS, START_P, START_ALBEDO = 0.15, 16.0, 0.5


def _joint_problem(spp=64):
    """Blinn-Phong data by Mitsuba's ``direct`` (known albedo texture, ks 0.3, p 32); the
    problem's scene starts from a flat map, a grey albedo bitmap, ks 0.15 and p 16."""
    from mi_normalmap.recover import make_problem, synthetic as syn

    truth = _smooth_map()
    lights = syn.ring_lights(6, elevation_deg=40, phase_deg=17)
    targets = syn.render_direct(
        syn.quad_scene_dict(truth, albedo=_albedo(), specular=TRUE_KS, exponent=TRUE_P,
                            size=SIZE), lights, spp=spp, seed=3)
    start = syn.quad_scene_dict(syn.flat_rgb((SIZE, SIZE)),
                                albedo=np.full((SIZE, SIZE, 3), START_ALBEDO, np.float32),
                                specular=START_KS, exponent=START_P, size=SIZE)
    return make_problem(syn.load(start), lights, targets), truth


def test_joint_recovery_gets_albedo_specular_and_exponent(llvm):
    """From a flat map, a grey albedo, ks = 0.15 and p = 16, 80 joint iterations on
    plain-Mitsuba data recover ks to 10 %, p to 15 % and the albedo texture to a median error
    below 0.06 and 0.4 x the start's (measured: ks 0.290, p 29.9, albedo median 0.035 from
    0.1, normals 6.3 degrees mean from 38.8); the values stay valid (albedo in (0, 1), ks and p > 0) at every iteration; the scene
    is left holding the result."""
    import mitsuba as mi

    from mi_normalmap.recover import recover_normal_map

    problem, truth = _joint_problem()
    result = recover_normal_map(problem, init="flat", truth=truth, levels=[(SIZE, SIZE)],
                                iterations=80, patience=10 ** 9, lr=0.08, lr_decay=0.3,
                                unknowns_lr=0.1, unknowns=("albedo", "specular", "exponent"))
    assert abs(float(result.specular[0]) - TRUE_KS) < TOL.joint_specular_rel * TRUE_KS, \
        result.specular
    assert abs(result.exponent - TRUE_P) < TOL.joint_exponent_rel * TRUE_P, result.exponent
    err = np.abs(result.albedo - _albedo())
    assert result.albedo.shape == (SIZE, SIZE, 3)
    assert np.median(err) < TOL.joint_albedo_median, np.median(err)
    assert np.median(err) < 0.4 * np.median(np.abs(START_ALBEDO - _albedo()))
    assert 0 < result.albedo.min() and result.albedo.max() < 1
    assert all(h["specular"][0] > 0 and h["exponent"] > 0 for h in result.history)
    assert result.error_deg(truth).mean() < 10.0
    params = problem.params
    np.testing.assert_allclose(np.array(params["nested_bsdf.exponent.value"])[0],
                               result.exponent, rtol=1e-5)
    np.testing.assert_allclose(np.array(params["nested_bsdf.diffuse_reflectance.data"]),
                               result.albedo, atol=1e-5)
    assert isinstance(params["nested_bsdf.diffuse_reflectance.data"], mi.TensorXf)


def test_unknowns_are_checked_against_the_scene(llvm):
    """An unknown name, a parameter the nested BSDF lacks, a constant albedo and a textured
    exponent are one-line ValueErrors naming the parameter and what is accepted."""
    from mi_normalmap.recover import make_problem, recover_normal_map, synthetic as syn
    from mi_normalmap.recover.unknowns import parse_unknowns, resolve_unknowns

    with pytest.raises(ValueError, match="'colour' is not a recoverable parameter; accepted: "
                                         "albedo, specular, exponent"):
        parse_unknowns("albedo,colour")
    assert parse_unknowns("exponent, albedo") == ("albedo", "exponent")
    assert parse_unknowns(None) == () == parse_unknowns("")
    lights = syn.ring_lights(4)
    images = np.zeros((4, 8, 8, 3), np.float32)

    def problem(**kw):
        return make_problem(syn.load(syn.quad_scene_dict(syn.flat_rgb((8, 8)), size=8, **kw)),
                            lights, images)

    diffuse = problem(material="diffuse", albedo=np.full((8, 8, 3), 0.5, np.float32))
    with pytest.raises(ValueError, match="no specular_reflectance parameter; accepted for "
                                         "this scene: albedo$"):
        recover_normal_map(diffuse, unknowns=["specular"], iterations=1)
    assert [u.name for u in resolve_unknowns(diffuse.params, "albedo")] == ["albedo"]
    constant = problem(material="blinnphong", albedo=0.5)
    with pytest.raises(ValueError, match="'albedo' is per texel.*constant; accepted: a bitmap"):
        resolve_unknowns(constant.params, "albedo")
    textured = syn.quad_scene_dict(syn.flat_rgb((8, 8)), size=8)
    textured["surface"]["bsdf"]["bsdf"]["exponent"] = {
        "type": "bitmap", "data": np.full((4, 4, 1), 8.0, np.float32), "raw": True}
    tex = make_problem(syn.load(textured), lights, images)
    with pytest.raises(ValueError, match="'exponent' is a global value.*texture; accepted: a "
                                         "constant"):
        resolve_unknowns(tex.params, "exponent")


@pytest.mark.parametrize("transform", ["sigmoid", "softplus", "exp"])
def test_transforms_are_valid_and_invert(transform):
    """value(z) lies in the valid range for any z (also extreme ones), and z_of inverts it."""
    from mi_normalmap.recover.unknowns import Unknown

    u = Unknown("x", "k", transform, (5,), "float")
    z = np.array([-60.0, -3.0, 0.0, 2.5, 60.0])
    v = u.value_of(z)
    assert np.all(np.isfinite(v)) and np.all(v >= 0)
    if transform == "sigmoid":
        assert np.all(v <= 1)
    inside = np.array([0.05, 0.3, 0.7, 0.95]) if transform == "sigmoid" \
        else np.array([0.05, 0.3, 4.0, 32.0])
    np.testing.assert_allclose(u.value_of(u.z_of(inside)), inside, rtol=1e-5)


def test_result_writes_albedo_and_scalars(tmp_path):
    """Result.write: the albedo as a linear EXR and an 8-bit sRGB PNG, the scalars in the map
    EXR's header and in a JSON beside it, all atomically (no temporaries left)."""
    from mi_normalmap.images import srgb_encode
    from mi_normalmap.io.exr import read_exr
    from mi_normalmap.io.png import read_png
    from mi_normalmap.recover import Result
    from mi_normalmap.recover.synthetic import flat_rgb

    albedo = _albedo()[:8, :8]
    result = Result(rgb=flat_rgb((8, 8)), convention="directx", initial_rgb=flat_rgb((8, 8)),
                    albedo=albedo, specular=np.array([0.25], np.float32), exponent=40.5)
    paths = result.write(tmp_path / "map.exr")
    assert [p.name for p in paths] == ["map.exr", "map.png", "map_albedo.exr",
                                       "map_albedo.png", "map.json"]
    a, meta = read_exr(tmp_path / "map_albedo.exr")
    np.testing.assert_allclose(a, albedo, atol=1e-7)
    codes, bits = read_png(tmp_path / "map_albedo.png")
    assert bits == 8
    np.testing.assert_allclose(codes / 255.0, srgb_encode(albedo), atol=0.5 / 255 + 1e-6)
    _, meta = read_exr(tmp_path / "map.exr")
    assert json.loads(meta["exponent"]) == 40.5 and meta["convention"] == "directx"
    side = json.loads((tmp_path / "map.json").read_text())
    assert side["specular_reflectance"] == [0.25] and side["exponent"] == 40.5
    assert side["albedo"]["exr"] == "map_albedo.exr" and side["albedo"]["png_encoding"] \
        .startswith("sRGB")
    assert not list(tmp_path.glob(".*tmp"))
    plain = Result(rgb=flat_rgb((8, 8)), convention="opengl", initial_rgb=flat_rgb((8, 8)))
    assert len(plain.write(tmp_path / "plain.exr")) == 2             # no extras: no JSON


def test_checkpoint_resumes_the_joint_unknowns(llvm, tmp_path):
    """A killed joint run resumes from its checkpoint (the unknowns' variables and Adam
    moments included) and ends where an uninterrupted run ends; a checkpoint written without
    the unknowns is refused."""
    from mi_normalmap.recover import recover_normal_map

    problem, truth = _joint_problem(spp=16)
    kw = dict(init="flat", levels=[(SIZE, SIZE)], iterations=12, patience=1000,
              unknowns="albedo,specular,exponent")
    full = recover_normal_map(problem, **kw)
    ckpt = tmp_path / "state.npz"

    class Kill(Exception):
        pass

    def killer(i, rgb, record):
        if i == 6:
            raise Kill

    problem, _ = _joint_problem(spp=16)                          # the scene at its start again
    with pytest.raises(Kill):
        recover_normal_map(problem, checkpoint=ckpt, checkpoint_every=3, callback=killer, **kw)
    problem, _ = _joint_problem(spp=16)
    resumed = recover_normal_map(problem, checkpoint=ckpt, checkpoint_every=3, **kw)
    assert [h["iteration"] for h in resumed.history] == list(range(12))
    np.testing.assert_allclose(resumed.rgb, full.rgb, atol=1e-5)
    np.testing.assert_allclose(resumed.albedo, full.albedo, atol=1e-5)
    np.testing.assert_allclose(resumed.specular, full.specular, rtol=1e-5)
    np.testing.assert_allclose(resumed.exponent, full.exponent, rtol=1e-5)
    assert abs(full.exponent - START_P) > 0.5                    # they did move
    with pytest.raises(ValueError, match="another problem"):
        recover_normal_map(problem, checkpoint=ckpt, init="flat", levels=[(SIZE, SIZE)],
                           iterations=12)


# ---------------------------------------------------------------------------------------
# parametrisations
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("convention", ["opengl", "directx"])
def test_parametrisations_represent_a_map(convention):
    """slopes and vector round-trip any front-facing map to float precision; the height
    (corner grid) represents a height field's map to ~1 degree (its stencil is not the
    central difference the map was made with: measured 1.14 mean, 2.2 max), and only with
    the convention's sign of y (the other sign: > 20 degrees)."""
    from mi_normalmap.recover import angular_error_deg
    from mi_normalmap.recover.normals import parametrisation

    truth = _smooth_map(convention)
    for name in ("slopes", "vector"):
        p = parametrisation(name, convention)
        x = p.from_rgb(truth)
        assert x.shape == (SIZE, SIZE, p.channels)
        assert angular_error_deg(p.to_rgb(x), truth).max() < 1e-3
    h = parametrisation("height", convention)
    x = h.from_rgb(truth)
    assert x.shape == (SIZE + 1, SIZE + 1, 1)
    err = angular_error_deg(h.to_rgb(x), truth)
    assert err.mean() < 1.5 and err.max() < 3.0, (err.mean(), err.max())
    other = parametrisation("height", "directx" if convention == "opengl" else "opengl")
    assert angular_error_deg(other.to_rgb(other.from_rgb(truth)), truth).mean() > 20
    with pytest.raises(ValueError, match="parametrisation='normal'; accepted: slopes, vector"):
        parametrisation("normal", convention)


def test_height_plus_slopes_represents_any_map_and_starts_from_its_integrable_part():
    """``height+slopes`` round-trips any map, a non-integrable one (slopes with curl) too, to
    float precision; its optimiser start is the height's projection of the map (the same
    map as ``height`` gives, 1e-3 deg), which on the curl map is far off (> 5 deg mean)."""
    from mi_normalmap.recover import angular_error_deg
    from mi_normalmap.recover.maps import rgb_from_slopes
    from mi_normalmap.recover.normals import parametrisation

    y, x = (np.mgrid[0:SIZE, 0:SIZE] + 0.5) / SIZE * 2 * np.pi * 2
    curl = rgb_from_slopes(np.stack([0.35 * np.sin(y), -0.35 * np.sin(x)], -1))
    for truth in (_smooth_map(), curl):
        hs = parametrisation("height+slopes", "opengl")
        x0 = hs.from_rgb(truth)
        assert x0.shape == (SIZE + 1, SIZE + 1, 3)
        assert angular_error_deg(hs.to_rgb(x0), truth).max() < 1e-3
        h = parametrisation("height", "opengl")
        projected = h.to_rgb(h.from_rgb(truth))
        assert angular_error_deg(hs.to_rgb(hs.start(truth)), projected).max() < 1e-3
    assert angular_error_deg(projected, curl).mean() > 5.0


@pytest.mark.parametrize("name", ["slopes", "vector", "height", "height+slopes"])
def test_every_parametrisation_recovers(llvm, name):
    """Each parametrisation, from a flat start on diffuse data, 40 iterations: the error
    falls by more than 3x (measured 38.8 to 3.4 slopes, 2.3 vector, 8.3 height); the result
    is a unit map."""
    from mi_normalmap.recover import make_problem, recover_normal_map, synthetic as syn

    truth = _smooth_map()
    lights = syn.ring_lights(5, elevation_deg=40, phase_deg=17)
    kw = dict(albedo=0.5, material="diffuse", size=SIZE)
    targets = syn.render_direct(syn.quad_scene_dict(truth, **kw), lights, spp=64, seed=3)
    problem = make_problem(syn.load(syn.quad_scene_dict(syn.flat_rgb((SIZE, SIZE)), **kw)),
                           lights, targets)
    result = recover_normal_map(problem, init="flat", truth=truth, levels=[(SIZE, SIZE)],
                                iterations=40, lr=0.1, parametrisation=name)
    start = result.history[0]["mean_deg"]
    assert result.error_deg(truth).mean() < start / 3, (result.error_deg(truth).mean(), start)
    n = result.rgb * 2 - 1
    np.testing.assert_allclose(np.linalg.norm(n, axis=2), 1.0, atol=1e-5)
    assert result.parametrisation == name
