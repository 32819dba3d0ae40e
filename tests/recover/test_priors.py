"""recover: the default prior (parametrisation="auto") chosen from the start map's
integrability, never from the truth."""
from __future__ import annotations

import numpy as np
import pytest

SIZE = 32


def _height_map(convention="opengl"):
    from mi_normalmap.textures import height_to_normal

    y, x = np.mgrid[0:SIZE, 0:SIZE] + 0.5
    h = np.sin(2 * np.pi * x / 16) * np.cos(2 * np.pi * y / 8) \
        + 0.5 * np.sin(2 * np.pi * (x + y) / 32)
    return (height_to_normal(h, strength=1.5, wrap="repeat", convention=convention) * 0.5
            + 0.5).astype(np.float32)


def _curl_slopes(amount=0.35):
    y, x = (np.mgrid[0:SIZE, 0:SIZE] + 0.5) / SIZE * 2 * np.pi * 2
    return np.stack([amount * np.sin(y), -amount * np.sin(x)], -1)


def _curl_map(amount=0.35):
    from mi_normalmap.recover.maps import rgb_from_slopes

    return rgb_from_slopes(_curl_slopes(amount))


@pytest.mark.parametrize("convention", ["opengl", "directx"])
def test_a_height_field_is_integrable_a_curl_field_is_not(convention):
    """A height field's map (either convention: the fit uses its sign of y) measures near 0
    (the corner stencil is not the central difference it was made with: measured 0.02);
    the same map read in the other convention is no height field of that one, nor is a
    curl field (near 1: on this small grid 0.83, the border lets a height fit a little); the
    rule picks accordingly."""
    from mi_normalmap.recover.normals import (INTEGRABLE_BELOW, choose_parametrisation,
                                              non_integrability)

    other = "directx" if convention == "opengl" else "opengl"
    hmap = _height_map(convention)
    assert non_integrability(hmap, convention) < 0.05
    assert non_integrability(hmap, other) > 0.5
    assert non_integrability(_curl_map(), convention) > 0.75      # measured 0.83
    assert choose_parametrisation(hmap, convention)[0] == "height+slopes"
    assert choose_parametrisation(hmap, other)[0] == "slopes"
    assert choose_parametrisation(_curl_map(), convention)[0] == "slopes"
    assert 0.05 < INTEGRABLE_BELOW < 0.9


def test_speckle_does_not_hide_a_height_field_and_flat_is_not_judged():
    """A glossy start's outliers (5 % of the texels tilted 20 degrees at random) leave a
    height field's measure below the threshold (energy ratio, not per-texel); a flat map
    has nothing to judge (nan) and gets the slopes; a half-and-half mixture of a height
    field and a curl field lands between the two (where the threshold decides)."""
    from mi_normalmap.recover.maps import rgb_from_slopes, slopes_from_rgb
    from mi_normalmap.recover.normals import (INTEGRABLE_BELOW, choose_parametrisation,
                                              non_integrability)

    s = slopes_from_rgb(_height_map()).astype(np.float64)
    rng = np.random.default_rng(5)
    speck = rng.random((SIZE, SIZE)) < 0.05
    ang = rng.uniform(0, 2 * np.pi, (SIZE, SIZE))
    noisy = s.copy()
    noisy[speck] += np.tan(np.radians(20)) * np.stack([np.cos(ang), np.sin(ang)], -1)[speck]
    r = non_integrability(rgb_from_slopes(noisy), "opengl")
    assert 0.05 < r < INTEGRABLE_BELOW, r
    flat = np.full((SIZE, SIZE, 3), 0.5, np.float32)
    flat[..., 2] = 1.0
    name, ratio = choose_parametrisation(flat, "opengl")
    assert name == "slopes" and np.isnan(ratio)
    scale = np.sqrt(np.mean(np.sum(s * s, -1)) / np.mean(np.sum(_curl_slopes() ** 2, -1)))
    mixed = non_integrability(rgb_from_slopes(s + scale * _curl_slopes()), "opengl")
    assert 0.4 < mixed < 0.9, mixed


def _problem(truth):
    from mi_normalmap.recover import make_problem, synthetic as syn

    lights = syn.ring_lights(5, elevation_deg=40, phase_deg=17)
    kw = dict(albedo=0.5, material="diffuse", size=SIZE)
    targets = syn.render_direct(syn.quad_scene_dict(truth, **kw), lights, spp=16, seed=3)
    return make_problem(syn.load(syn.quad_scene_dict(syn.flat_rgb((SIZE, SIZE)), **kw)),
                        lights, targets)


def test_auto_chooses_from_the_start_not_the_truth(llvm):
    """The default recovery (robust photometric stereo start, diffuse data by ``direct``):
    height+slopes on a height field's images, slopes on a curl field's; the choice and its
    measure are in the result, and a flat start gets the slopes."""
    from mi_normalmap.recover import recover_normal_map
    from mi_normalmap.recover.normals import INTEGRABLE_BELOW

    for truth, expect in ((_height_map(), "height+slopes"), (_curl_map(), "slopes")):
        res = recover_normal_map(_problem(truth), iterations=3)
        assert res.parametrisation == expect
        assert (res.non_integrability < INTEGRABLE_BELOW) == (expect == "height+slopes")
    res = recover_normal_map(_problem(_height_map()), init="flat", levels=[(SIZE, SIZE)],
                             iterations=3)
    assert res.parametrisation == "slopes" and np.isnan(res.non_integrability)
    res = recover_normal_map(_problem(_height_map()), iterations=3, parametrisation="slopes")
    assert res.parametrisation == "slopes" and res.non_integrability is None
    with pytest.raises(ValueError, match="parametrisation='heights'; accepted: auto, slopes"):
        recover_normal_map(_problem(_height_map()), parametrisation="heights")
