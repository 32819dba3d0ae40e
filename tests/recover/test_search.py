"""recover.search: the batched neighbour-aware refinement against the per-candidate one."""
from __future__ import annotations

import numpy as np
import pytest

from tests.support import TOL

SIZE = 12
#: a small candidate set for the per-candidate comparison (1 + 6 grid + 8 local tilts)
FEW = dict(max_angle_deg=20.0, step_deg=20.0)


def _smooth_map():
    """Bumps a few texels wide (tilts up to ~35 degrees), OpenGL RGB, SIZE x SIZE."""
    from mi_normalmap.textures import height_to_normal

    y, x = np.mgrid[0:SIZE, 0:SIZE] + 0.5
    height = np.sin(2 * np.pi * x / 6) * np.cos(2 * np.pi * y / 4)
    return height_to_normal(height, strength=1.0, wrap="repeat") * 0.5 + 0.5


def _problem(filter_type="bilinear", rfilter="box"):
    from mi_normalmap.recover import make_problem, synthetic as syn

    truth = _smooth_map().astype(np.float32)
    lights = syn.ring_lights(5, elevation_deg=40, phase_deg=17)
    kw = dict(albedo=0.5, material="blinnphong", size=SIZE, filter_type=filter_type)
    targets = syn.render_direct(syn.quad_scene_dict(truth, **kw), lights, spp=16, seed=3)
    d = syn.quad_scene_dict(syn.flat_rgb((SIZE, SIZE)), **kw)
    d["sensor"]["film"]["rfilter"] = {"type": rfilter}
    return make_problem(syn.load(d), lights, targets), truth


def _charged(problem, geo, rgb, owner, pattern):
    """Per-texel residual of ``rgb`` charged to ``owner``, through render_lights."""
    import mitsuba as mi

    from mi_normalmap.recover import render_lights

    problem.params["normalmap.data"] = mi.TensorXf(rgb)
    problem.params.update()
    w, h = problem.film_size
    img = np.array(render_lights(problem.scene, problem.lights, spp=len(pattern),
                                 bsdf=problem.bsdf, pattern=pattern), np.float64)
    err = np.sum((img.reshape(h * w, -1) - problem.stacked_targets().reshape(h * w, -1)) ** 2,
                 axis=1)
    acc = np.zeros(SIZE * SIZE)
    np.add.at(acc, owner[geo.valid], err[geo.valid])
    return acc


@pytest.mark.parametrize("filter_type,samples", [("bilinear", 2), ("bilinear", 3),
                                                  ("nearest", 2)])
def test_batched_model_equals_render_lights(llvm, filter_type, samples):
    """The one-kernel model of a group's candidates gives, per texel, the residual that
    render_lights with the same quadrature gives for the map with the group's texels set
    to that candidate (the current map, and a map whose group texels all tilt)."""
    import drjit as dr
    import mitsuba as mi

    from mi_normalmap.recover.maps import rgb_from_slopes, slopes_from_rgb
    from mi_normalmap.recover.photometric import pixel_geometry
    from mi_normalmap.recover.search import (_neighbour_model, _owners, _texel_index,
                                             quadrature, search_normals)

    problem, _ = _problem(filter_type)
    geo = pixel_geometry(problem)
    pattern = quadrature(samples)
    model = _neighbour_model(mi, dr, problem, geo, pattern)
    assert model is not None
    rgb = search_normals(problem, geometry=geo, coarse_step_deg=10.0)
    texel = _texel_index(geo, geo.valid, (SIZE, SIZE))
    owner = _owners(texel, geo.valid, (SIZE, SIZE), 1, 2)
    yy, xx = np.mgrid[0:SIZE, 0:SIZE]
    member = ((yy % 3 == 1) & (xx % 3 == 2)).ravel()
    slopes = slopes_from_rgb(rgb).reshape(-1, 2)
    trial = rgb_from_slopes(np.where(member[:, None], np.array([0.3, -0.2]), slopes)
                            .reshape(SIZE, SIZE, 2))
    got = model.errors(rgb, np.stack([rgb.reshape(-1, 3), trial.reshape(-1, 3)]), member, 2,
                       owner[model.pixels])
    for row, m in zip(got, (rgb, trial)):
        want = _charged(problem, geo, m, owner, pattern)
        assert np.abs(row - want).max() <= TOL.refine_model_rel * want.max(), \
            (np.abs(row - want).max(), want.max())
    # the pixels' selection evaluates the same numbers where it is asked to
    sel = np.arange(0, len(model.pixels), 3)
    part = model.errors(rgb, trial[None], member, 1, owner[model.pixels], sel)[0]
    only = np.zeros(SIZE * SIZE)
    rows = np.zeros(SIZE * SIZE)
    np.add.at(only, owner[model.pixels][sel], 1)
    np.add.at(rows, owner[model.pixels], 1)
    full = only == rows                      # texels whose pixels were all selected
    assert full.any()
    np.testing.assert_allclose(part[full], got[1][full], rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("fraction", [None, 0.3])
def test_batched_refinement_equals_per_candidate_renders(llvm, fraction):
    """refine_with_neighbours chooses the same candidates batched and with one
    render_lights call per candidate (the map agrees to 1e-3 degrees: no decision differs),
    and never raises its own quadrature residual."""
    import mitsuba as mi

    from mi_normalmap.recover import angular_error_deg, render_lights, search_normals
    from mi_normalmap.recover.search import QUADRATURE, refine_with_neighbours

    problem, _ = _problem()
    start = search_normals(problem, coarse_step_deg=10.0)
    fast = refine_with_neighbours(problem, start, batched=True, fraction=fraction, **FEW)
    slow = refine_with_neighbours(problem, start, batched=False, fraction=fraction, **FEW)
    assert angular_error_deg(fast, slow).max() < 1e-3
    assert np.abs(fast - start).max() > 1e-3

    def residual(rgb):
        problem.params["normalmap.data"] = mi.TensorXf(rgb)
        problem.params.update()
        img = np.array(render_lights(problem.scene, problem.lights, spp=len(QUADRATURE),
                                     bsdf=problem.bsdf, pattern=QUADRATURE), np.float64)
        return float(np.sum((img - problem.stacked_targets()) ** 2))

    assert residual(fast) <= residual(start) * (1 + 1e-6)


def test_non_box_film_falls_back(llvm):
    """A Gaussian pixel filter spreads samples over neighbouring pixels: the batched model
    (a box pixel) is refused and the refinement renders each candidate instead."""
    import drjit as dr
    import mitsuba as mi

    from mi_normalmap.recover.photometric import pixel_geometry
    from mi_normalmap.recover.search import QUADRATURE, _neighbour_model, refine_with_neighbours

    problem, _ = _problem(rfilter="gaussian")
    geo = pixel_geometry(problem)
    assert _neighbour_model(mi, dr, problem, geo, QUADRATURE) is None
    out = refine_with_neighbours(problem, problem.initial_rgb, geometry=geo, sweeps=1,
                                 fraction=0.1, **FEW)
    assert out.shape == (SIZE, SIZE, 3) and np.isfinite(out).all()
