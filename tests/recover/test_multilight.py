"""render_lights: K point-light images in one pass equal Mitsuba's direct/prb renders, in
expectation and in gradients, and its AD gradients equal central differences."""
from __future__ import annotations

import drjit as dr
import numpy as np
import pytest

from tests.support import TOL

SIZE = 32


def _scene_and_lights(mi, material="blinnphong", seed=3, emitters=()):
    from mi_normalmap.recover import synthetic as syn
    from mi_normalmap.recover.multilight import PointLight

    rng = np.random.default_rng(seed)
    n = rng.normal(size=(SIZE, SIZE, 3)) * [0.4, 0.4, 0.0] + [0, 0, 1]
    rgb = (n / np.linalg.norm(n, axis=2, keepdims=True) * 0.5 + 0.5).astype(np.float32)
    albedo = rng.uniform(0.2, 0.8, size=(SIZE, SIZE, 3)).astype(np.float32)
    # not a symmetric ring: two lights at different heights, distances and colours
    lights = [PointLight((1.8, 0.4, 2.1), (9.0, 7.0, 5.0)),
              PointLight((-0.7, -1.9, 1.2), (4.0, 5.0, 6.0))]
    d = syn.quad_scene_dict(rgb, albedo=albedo, material=material, size=SIZE, spp=4,
                            emitters=emitters)
    return d, lights, rgb


def _direct(mi, d, light, spp, seed, integrator="direct"):
    from mi_normalmap.recover import synthetic as syn

    d = dict(d)
    d["light_0"] = light.emitter_dict()
    scene = syn.load(d)
    return np.array(mi.render(scene, integrator=mi.load_dict({"type": integrator}), spp=spp,
                              seed=seed))


@pytest.mark.parametrize("material", ["blinnphong", "diffuse"])
@pytest.mark.parametrize("integrator", ["direct", "prb"])
def test_same_expected_image_as_mitsuba(llvm, material, integrator):
    """ours (seed a) vs Mitsuba (seed b) differ by noise alone: the ratio of that difference
    to Mitsuba vs Mitsuba (seeds b, c) is ~1, per light."""
    import mitsuba as mi

    from mi_normalmap.recover import render_lights, split_images, synthetic as syn

    d, lights, _ = _scene_and_lights(mi, material)
    scene = syn.load(d)
    ours = split_images(render_lights(scene, lights, spp=32, seed=11))
    for k, light in enumerate(lights):
        a = _direct(mi, d, light, 32, 100 + k, integrator)
        c = _direct(mi, d, light, 32, 200 + k, integrator)
        diff = np.sqrt(np.mean((ours[k] - a) ** 2))
        noise = np.sqrt(np.mean((c - a) ** 2))
        assert noise > 0
        assert diff / noise < TOL.multilight_noise_ratio, (k, diff, noise)
        assert abs(_mean_z(ours[k], a, c)) < TOL.render_mean_z


def _mean_z(x, a, c):
    """z-score of mean(x - a), the noise of one difference measured by c - a (same scene as
    a, another seed): ~N(0, 1) when x and a have the same expected image."""
    return float(np.mean(x - a) / (np.std(c - a) / np.sqrt(a.size)))


def test_detects_a_wrong_light(llvm):
    """The tests above can fail: a light 5 % further away (10 % dimmer) is far outside."""
    import mitsuba as mi

    from mi_normalmap.recover import PointLight, render_lights, split_images, synthetic as syn

    d, lights, _ = _scene_and_lights(mi)
    scene = syn.load(d)
    moved = PointLight(tuple(1.05 * np.array(lights[0].position)), lights[0].intensity)
    ours = split_images(render_lights(scene, [moved], spp=32, seed=11))[0]
    a = _direct(mi, d, lights[0], 32, 100)
    c = _direct(mi, d, lights[0], 32, 200)
    assert abs(_mean_z(ours, a, c)) > 4 * TOL.render_mean_z


def test_lights_are_independent_of_the_batch(llvm):
    """Rendering lights together or one at a time (same seed) gives the same images."""
    import mitsuba as mi

    from mi_normalmap.recover import render_lights, split_images, synthetic as syn

    d, lights, _ = _scene_and_lights(mi)
    scene = syn.load(d)
    both = split_images(render_lights(scene, lights, spp=4, seed=5))
    for k in range(len(lights)):
        one = split_images(render_lights(scene, lights[k:k + 1], spp=4, seed=5))[0]
        np.testing.assert_allclose(one, both[k], atol=TOL.multilight_same_seed, rtol=0)


def _loss(mi, img, weights):
    return dr.sum(img.array * weights)


def _fd_case(mi, name):
    """(params key, step, direction maker) for a differentiable parameter."""
    return {
        "texels": ("normalmap.data", TOL.multilight_fd_step_texel),
        "strength": ("strength", TOL.tnm_fd_step),
        "exponent": ("nested_bsdf.exponent.value", TOL.fd_step_exponent),
        "specular": ("nested_bsdf.specular_reflectance.value", TOL.fd_step_linear),
        "albedo": ("nested_bsdf.diffuse_reflectance.data", TOL.fd_step_linear),
    }[name]


@pytest.mark.parametrize("name", ["texels", "strength", "exponent", "specular", "albedo"])
def test_gradients_match_central_differences(llvm, name):
    """Reverse- and forward-mode derivatives of sum(W * images) along a random direction of
    a parameter equal the central difference (same seed: the same samples)."""
    import mitsuba as mi

    from mi_normalmap.recover import render_lights, synthetic as syn

    d, lights, _ = _scene_and_lights(mi)
    scene = syn.load(d)
    bsdf = scene.shapes()[0].bsdf()
    params = mi.traverse(bsdf)
    key, step = _fd_case(mi, name)
    rng = np.random.default_rng(7)
    h, w = SIZE, SIZE
    weights = mi.Float(rng.uniform(0.5, 1.5, h * w * 3 * len(lights)).astype(np.float32))
    w64 = np.array(weights, dtype=np.float64)
    base = np.array(params[key], dtype=np.float64)
    direction = rng.normal(size=base.shape)
    direction /= np.linalg.norm(direction)
    typ = type(params[key])

    def value_at(t):
        params[key] = typ((base + t * direction).astype(np.float32))
        params.update()
        img = np.array(render_lights(scene, lights, spp=2, seed=9, bsdf=bsdf), np.float64)
        return float(np.sum(img.ravel() * w64))       # float64 sum: no cancellation

    fd = (value_at(step) - value_at(-step)) / (2 * step)
    # reverse mode
    x = typ(base.astype(np.float32))
    dr.enable_grad(x)
    params[key] = x
    params.update()
    dr.backward(_loss(mi, render_lights(scene, lights, spp=2, seed=9, bsdf=bsdf), weights))
    g = np.array(dr.grad(x), dtype=np.float64)
    assert np.all(np.isfinite(g))
    reverse = float(np.sum(g * direction))
    # forward mode
    x = typ(base.astype(np.float32))
    dr.enable_grad(x)
    params[key] = x
    params.update()
    dr.set_grad(x, typ(direction.astype(np.float32)))
    loss = _loss(mi, render_lights(scene, lights, spp=2, seed=9, bsdf=bsdf), weights)
    dr.forward_to(loss)
    forward = float(dr.grad(loss)[0])
    scale = max(abs(fd), 1e-8)
    assert abs(reverse - fd) < TOL.tnm_fd_gradient * scale, (reverse, fd)
    assert abs(forward - fd) < TOL.tnm_fd_gradient * scale, (forward, fd)


def test_light_intensity_gradient(llvm):
    """The images are linear in each light's intensity: AD equals the image itself."""
    import mitsuba as mi

    from mi_normalmap.recover import PointLight, render_lights, synthetic as syn

    d, lights, _ = _scene_and_lights(mi)
    scene = syn.load(d)
    inten = mi.Color3f(*lights[0].intensity)
    dr.enable_grad(inten)
    light = PointLight(lights[0].position, inten)
    img = render_lights(scene, [light], spp=2, seed=1)
    dr.backward(dr.sum(img.array))
    grad = np.array(dr.grad(inten)).ravel()
    per_channel = np.array(img).reshape(-1, 3).sum(axis=0) / np.array(lights[0].intensity)
    np.testing.assert_allclose(grad, per_channel, rtol=TOL.f32_pipeline * 10)


def test_gradients_match_prb_in_expectation(llvm):
    """The texel gradient of sum(W * images) from ours and from prb (one render per light,
    independent seeds) agree to their Monte Carlo noise."""
    import mitsuba as mi

    from mi_normalmap.recover import render_lights, synthetic as syn

    d, lights, _ = _scene_and_lights(mi)
    rng = np.random.default_rng(2)
    weights = rng.uniform(0.5, 1.5, (SIZE, SIZE, 3 * len(lights))).astype(np.float32)

    def ours(seed):
        scene = syn.load(d)
        bsdf = scene.shapes()[0].bsdf()
        params = mi.traverse(bsdf)
        dr.enable_grad(params["normalmap.data"])
        params.update()
        img = render_lights(scene, lights, spp=64, seed=seed, bsdf=bsdf)
        dr.backward(dr.sum(img.array * mi.Float(weights.ravel())))
        return np.array(dr.grad(params["normalmap.data"])).ravel()

    def prb(seed):
        total = 0
        for k, light in enumerate(lights):
            dk = dict(d)
            dk["light_0"] = light.emitter_dict()
            scene = syn.load(dk)
            params = mi.traverse(scene)
            key = "surface.bsdf.normalmap.data"
            dr.enable_grad(params[key])
            params.update()
            img = mi.render(scene, params, integrator=mi.load_dict({"type": "prb"}), spp=64,
                            seed=seed + k, seed_grad=seed + 1000 + k)
            wk = mi.TensorXf(np.ascontiguousarray(weights[:, :, 3 * k:3 * k + 3]))
            dr.backward(dr.sum((img * wk).array))
            total = total + np.array(dr.grad(params[key])).ravel()
        return total

    a, b, c = ours(1), prb(10), prb(20)
    ratio = np.linalg.norm(a - b) / np.linalg.norm(c - b)
    assert np.linalg.norm(b) > 3 * np.linalg.norm(c - b)       # a signal above the noise
    assert ratio < TOL.multilight_grad_ratio, ratio


@pytest.mark.parametrize("case", ["zero", "grazing", "flipped"])
def test_no_nan_gradients(llvm, case):
    """Zero-length texels, texels in the tangent plane and flipped (z < 0) texels give
    finite gradients everywhere."""
    import mitsuba as mi

    from mi_normalmap.recover import render_lights, synthetic as syn

    d, lights, rgb = _scene_and_lights(mi)
    bad = rgb.copy()
    sl = np.s_[::3, ::2]
    if case == "zero":
        bad[sl] = 0.5
    elif case == "grazing":
        bad[sl] = [1.0, 0.5, 0.5]
    else:
        bad[sl] = [0.6, 0.4, 0.1]
    d["surface"]["bsdf"]["normalmap"]["data"] = bad
    scene = syn.load(d)
    bsdf = scene.shapes()[0].bsdf()
    params = mi.traverse(bsdf)
    for key in ("normalmap.data", "strength", "nested_bsdf.exponent.value"):
        dr.enable_grad(params[key])
    params.update()
    img = render_lights(scene, lights, spp=2, seed=3, bsdf=bsdf)
    assert np.all(np.isfinite(np.array(img)))
    dr.backward(dr.sum(img.array))
    for key in ("normalmap.data", "strength", "nested_bsdf.exponent.value"):
        assert np.all(np.isfinite(np.array(dr.grad(params[key])))), key
