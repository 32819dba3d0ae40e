"""recover: photometric stereo on analytic data, the optimisation loop, checkpoints and the
time limit."""
from __future__ import annotations

import time

import numpy as np
import pytest

from tests.support import REPO, TOL

SIZE = 24


def _tilted_map(seed=0, tilt=0.35):
    """Unit normals tilted by up to ``atan(tilt * 2)`` from +z, random azimuth, (S, S, 3)."""
    rng = np.random.default_rng(seed)
    theta = np.arctan(rng.uniform(0, 2 * tilt, (SIZE, SIZE)))
    phi = rng.uniform(0, 2 * np.pi, (SIZE, SIZE))
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)],
                    axis=2)


def test_photometric_stereo_exact_on_analytic_lambertian_data(llvm):
    """Images computed analytically (numpy, float64) for a Lambertian quad seen by an
    orthographic camera at pixel centres, 6 near lights not on a ring: plain photometric
    stereo recovers every texel's normal to float precision (the model is exact)."""
    from mi_normalmap.recover import PointLight, angular_error_deg, make_problem, \
        photometric_stereo, synthetic as syn

    n = _tilted_map(tilt=0.2)
    rgb_truth = n * 0.5 + 0.5
    # Mitsuba's rectangle: uv = ((x + 1) / 2, (y + 1) / 2), and a bitmap's v = 0 is the top
    # row of the file, so texel row i lies at world y = -1 + (i + 0.5) / SIZE * 2 (the file
    # appears upside down) and an OpenGL texel's +y (towards the file's top row) is world -y.
    world = n * [1.0, -1.0, 1.0]
    lights = [PointLight((2.0, 0.5, 2.5), (10, 10, 10)), PointLight((-1.5, 1.0, 2.0), (8, 8, 8)),
              PointLight((0.3, -2.2, 1.8), (9, 9, 9)), PointLight((1.1, 1.9, 3.0), (12, 12, 12)),
              PointLight((-2.0, -1.2, 2.2), (7, 7, 7)), PointLight((0.0, 0.2, 3.5), (11, 11, 11))]
    ys, xs = np.mgrid[0:SIZE, 0:SIZE]
    p = np.stack([(xs + 0.5) / SIZE * 2 - 1, (ys + 0.5) / SIZE * 2 - 1, np.zeros_like(xs, float)],
                 axis=2)                                   # per texel (row i = file row)
    kd = 0.6
    images = []
    for light in lights:
        d = np.array(light.position) - p
        dist2 = np.sum(d * d, axis=2)
        cos = np.sum(world * d, axis=2) / np.sqrt(dist2)
        assert cos.min() > 0.05                    # every texel lit: the linear model holds
        rad = kd / np.pi * cos * light.intensity[0] / dist2
        images.append(np.repeat(rad[::-1, :, None], 3, axis=2))   # pixel row 0: top, y = +1
    d = syn.quad_scene_dict(syn.flat_rgb((SIZE, SIZE)), albedo=kd, material="diffuse",
                            size=SIZE)
    problem = make_problem(syn.load(d), lights, np.stack(images))
    rgb, albedo = photometric_stereo(problem)
    err = angular_error_deg(rgb, rgb_truth)
    assert err.max() < TOL.ps_analytic_deg, err.max()
    np.testing.assert_allclose(albedo, kd, rtol=1e-4)
    rgb_r, _ = photometric_stereo(problem, robust=True)
    assert angular_error_deg(rgb_r, rgb_truth).max() < TOL.ps_analytic_deg


def test_photometric_stereo_robust_rejects_a_highlight(llvm):
    """A highlight added to one of six measurements ruins plain least squares but not the
    robust variant."""
    from mi_normalmap.recover import angular_error_deg, make_problem, photometric_stereo, \
        synthetic as syn

    lights = syn.ring_lights(6, elevation_deg=50, phase_deg=10)
    n = _tilted_map(1, 0.2)
    d = syn.quad_scene_dict(n * 0.5 + 0.5, albedo=0.5, material="diffuse", size=SIZE)
    d["surface"]["bsdf"]["use_shadowing_function"] = False
    from mi_normalmap.recover import render_lights

    images = np.array(render_lights(syn.load(d), lights, spp=1, centers=True))
    images = np.stack([images[:, :, 3 * k:3 * k + 3] for k in range(6)])
    spiky = images.copy()
    spiky[2] *= 2.5                                  # one light: a strong glossy excess
    flat = syn.flat_rgb((SIZE, SIZE))
    problem = make_problem(syn.load(syn.quad_scene_dict(flat, albedo=0.5, material="diffuse",
                                                        size=SIZE)), lights, spiky)
    plain, _ = photometric_stereo(problem)
    robust, _ = photometric_stereo(problem, robust=True)
    truth = (n * 0.5 + 0.5).astype(np.float32)
    assert angular_error_deg(plain, truth).mean() > 5.0
    assert angular_error_deg(robust, truth).mean() < 0.5


def _smooth_map():
    """A smooth relief (bumps a few texels wide, tilts up to ~35 degrees), OpenGL RGB."""
    from mi_normalmap.textures import height_to_normal

    y, x = np.mgrid[0:SIZE, 0:SIZE] + 0.5
    height = np.sin(2 * np.pi * x / 12) * np.cos(2 * np.pi * y / 8) \
        + 0.5 * np.sin(2 * np.pi * (x + y) / 24)
    return height_to_normal(height, strength=2.0, wrap="repeat") * 0.5 + 0.5


def _small_problem(material="blinnphong", spp=64):
    from mi_normalmap.recover import make_problem, synthetic as syn

    truth = _smooth_map().astype(np.float32)
    lights = syn.ring_lights(5, elevation_deg=40, phase_deg=17)
    kw = dict(albedo=0.5, material=material, size=SIZE)
    targets = syn.render_direct(syn.quad_scene_dict(truth, **kw), lights, spp=spp, seed=3)
    problem = make_problem(syn.load(syn.quad_scene_dict(syn.flat_rgb((SIZE, SIZE)), **kw)),
                           lights, targets)
    return problem, truth


def test_recovery_reduces_the_error(llvm):
    """From a flat start on diffuse data, 40 iterations cut the mean error (measured: 38.8 to
    4.3 degrees) by more than 5x; the history and the scene hold the result."""
    import mitsuba as mi

    from mi_normalmap.recover import angular_error_deg, recover_normal_map

    problem, truth = _small_problem("diffuse")
    start = angular_error_deg(np.asarray(problem.initial_rgb), truth).mean()
    result = recover_normal_map(problem, init="flat", truth=truth, levels=[(SIZE, SIZE)],
                                iterations=40, lr=0.1)
    assert start > 30
    assert result.error_deg(truth).mean() < start / 5
    assert len(result.history) == result.timings["iterations"] <= 40
    assert result.history[-1]["mean_deg"] < result.history[0]["mean_deg"]
    np.testing.assert_allclose(np.array(problem.params["normalmap.data"])[..., :3],
                               result.rgb, atol=1e-6)
    assert mi.variant() == "llvm_ad_rgb"


def test_search_initialiser_on_glossy_data(llvm):
    """The grid search with the scene's own BSDF starts closer than Lambertian photometric
    stereo on Blinn-Phong data (measured 4.8 vs 7.5 degrees mean, from 38.8 flat)."""
    from mi_normalmap.recover import angular_error_deg, photometric_stereo, search_normals

    problem, truth = _small_problem("blinnphong")
    searched = search_normals(problem)
    ps, _ = photometric_stereo(problem)
    e_search = angular_error_deg(searched, truth).mean()
    e_ps = angular_error_deg(ps, truth).mean()
    assert e_search < 6.0 and e_search < 0.8 * e_ps, (e_search, e_ps)


def test_checkpoint_resumes(llvm, tmp_path):
    """A run stopped after some iterations resumes from its checkpoint: the iteration count
    continues, fresh seeds continue, and the resumed run equals an uninterrupted one."""
    from mi_normalmap.recover import recover_normal_map

    problem, truth = _small_problem("diffuse", spp=16)
    kw = dict(init="flat", truth=truth, levels=[(12, 12), (SIZE, SIZE)], iterations=(6, 8),
              patience=1000)
    full = recover_normal_map(problem, **kw)
    ckpt = tmp_path / "state.npz"
    # "kill" the first run after 9 iterations (the callback raises), checkpoint every 3
    class Kill(Exception):
        pass

    def killer(i, rgb, record):
        if i == 8:
            raise Kill

    with pytest.raises(Kill):
        recover_normal_map(problem, checkpoint=ckpt, checkpoint_every=3, callback=killer, **kw)
    assert ckpt.exists() and not list(tmp_path.glob(".*tmp"))
    resumed = recover_normal_map(problem, checkpoint=ckpt, checkpoint_every=3, **kw)
    assert [h["iteration"] for h in resumed.history] == list(range(14))
    np.testing.assert_allclose(resumed.rgb, full.rgb, atol=1e-5)
    again = recover_normal_map(problem, checkpoint=ckpt, **kw)       # finished: no work
    assert again.timings["iterations"] == 0
    np.testing.assert_allclose(again.rgb, resumed.rgb)


def test_checkpoint_of_another_problem_is_refused(llvm, tmp_path):
    from mi_normalmap.recover import recover_normal_map

    problem, truth = _small_problem("diffuse", spp=16)
    ckpt = tmp_path / "state.npz"
    recover_normal_map(problem, init="flat", levels=[(SIZE, SIZE)], iterations=2,
                       checkpoint=ckpt)
    problem.targets = problem.targets * 1.01
    with pytest.raises(ValueError, match="another problem"):
        recover_normal_map(problem, init="flat", levels=[(SIZE, SIZE)], iterations=2,
                           checkpoint=ckpt)


def test_time_limit_is_kept(llvm):
    """With a time limit the call returns by then, with the best map so far."""
    from mi_normalmap.recover import recover_normal_map

    problem, truth = _small_problem("diffuse", spp=16)
    recover_normal_map(problem, init="flat", levels=[(SIZE, SIZE)], iterations=3)  # compile
    t = time.monotonic()
    result = recover_normal_map(problem, init="flat", levels=[(SIZE, SIZE)],
                                iterations=100000, patience=10 ** 9, time_limit=3.0)
    assert time.monotonic() - t < 3.0
    assert result.stopped == "time_limit"
    assert result.timings["iterations"] > 3


@pytest.mark.parametrize("filter_type", ["bilinear", "nearest"])
@pytest.mark.parametrize("wrap", ["repeat", "clamp", "mirror"])
def test_8bit_map_becomes_a_float_texture_that_reads_the_same(llvm, tmp_path, filter_type, wrap):
    """A raw 8-bit PNG map (stored by Mitsuba as uint8, not differentiable) is replaced by a
    float32 bitmap that evaluates the same everywhere (filter and wrap mode kept)."""
    import drjit as dr
    import mitsuba as mi

    from mi_normalmap import textures as maps
    from mi_normalmap.recover.problem import _probe, make_differentiable

    rgb = np.random.default_rng(1).uniform(0, 1, (8, 8, 3)).astype(np.float32)
    maps.write_texture_png(tmp_path / "m.png", rgb, srgb=False)
    bsdf = mi.load_dict({"type": "tangentnormalmap", "bsdf": {"type": "diffuse"},
                         "normalmap": {"type": "bitmap", "filename": str(tmp_path / "m.png"),
                                       "raw": True, "filter_type": filter_type,
                                       "wrap_mode": wrap}})
    pts = np.random.default_rng(2).uniform(-1.3, 2.1, (200, 2))
    before = _probe(mi, dr, bsdf.m_normalmap, pts)
    make_differentiable(bsdf)
    assert isinstance(mi.traverse(bsdf)["normalmap.data"], mi.TensorXf)
    np.testing.assert_allclose(_probe(mi, dr, bsdf.m_normalmap, pts), before,
                               atol=TOL.f32_pipeline)


def _torus_problem(tangents: str, data_tangents: str = "auto"):
    """The chapter's low-poly torus (MikkTSpace tangents in the PLY), a constant tilted map
    (16 x 16), a Lambertian nested BSDF without the shadowing term, 6 lights above; data
    rendered at pixel centres with ``data_tangents``, the problem's scene with ``tangents``."""

    import mitsuba as mi

    from mi_normalmap.recover import PointLight, make_problem, render_lights, synthetic as syn

    root = REPO
    n0 = np.array([0.3, -0.25, 1.0])
    n0 /= np.linalg.norm(n0)
    truth = np.broadcast_to(n0 * 0.5 + 0.5, (16, 16, 3)).astype(np.float32)

    def scene(rgb, mode):
        return syn.load({
            "type": "scene",
            "sensor": {"type": "perspective", "fov": 45, "fov_axis": "x",
                       "to_world": mi.ScalarTransform4f().look_at(origin=[0, 2.4, 2.8],
                                                                  target=[0, -0.1, 0],
                                                                  up=[0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": 48, "height": 48,
                                "rfilter": {"type": "box"}},
                       "sampler": {"type": "independent", "sample_count": 1}},
            "mesh": {"type": "ply", "filename": str(root / "scenes/meshes/torus.ply"),
                     "bsdf": {"type": "tangentnormalmap", "tangents": mode,
                              "use_shadowing_function": False,
                              "normalmap": {"type": "bitmap", "data": rgb, "raw": True,
                                            "wrap_mode": "repeat"},
                              "bsdf": {"type": "diffuse", "reflectance": 0.6}}}})

    lights = [PointLight((3 * np.cos(a), 3.0, 3 * np.sin(a)), (15, 15, 15))
              for a in np.linspace(0.3, 2 * np.pi + 0.3, 6, endpoint=False)]
    img = np.array(render_lights(scene(truth, data_tangents), lights, spp=1, centers=True))
    images = np.stack([img[:, :, 3 * k:3 * k + 3] for k in range(6)])
    return make_problem(scene(syn.flat_rgb((16, 16)), tangents), lights, images), truth


def test_photometric_stereo_on_a_curved_mesh_needs_the_right_frames(llvm):
    """On the torus with MikkTSpace tangents, texture-space photometric stereo recovers a
    constant tilted map (the world normals go back through the plugin's own per-vertex
    frames); the same data read through per-face frames come out wrong."""
    from mi_normalmap.recover import angular_error_deg, photometric_stereo
    from mi_normalmap.recover.photometric import pixel_geometry

    problem, truth = _torus_problem("auto")
    rgb, _ = photometric_stereo(problem, robust=True)
    err = angular_error_deg(rgb, truth)
    assert np.median(err) < 0.5, np.median(err)
    assert pixel_geometry(problem).valid.mean() > 0.2            # the torus fills the view
    wrong, _ = _torus_problem("face")
    err_wrong = angular_error_deg(photometric_stereo(wrong, robust=True)[0], truth)
    assert np.median(err_wrong) > 5 * max(np.median(err), 0.05), np.median(err_wrong)


def test_neighbour_refinement_never_raises_its_residual(llvm):
    """refine_with_neighbours is a coordinate descent: each group's texels own disjoint
    pixel neighbourhoods, so the summed residual of its quadrature model cannot grow; and it
    moves the map (the search's start is not already optimal)."""
    import mitsuba as mi

    from mi_normalmap.recover import render_lights, search_normals
    from mi_normalmap.recover.search import QUADRATURE, refine_with_neighbours

    problem, truth = _small_problem("blinnphong")
    target = problem.stacked_targets()

    def residual(rgb):
        problem.params["normalmap.data"] = mi.TensorXf(rgb)
        problem.params.update()
        img = np.array(render_lights(problem.scene, problem.lights, spp=len(QUADRATURE),
                                     bsdf=problem.bsdf, pattern=QUADRATURE), np.float64)
        return float(np.sum((img - target) ** 2))

    start = search_normals(problem)
    refined = refine_with_neighbours(problem, start)
    before, after = residual(start), residual(refined)
    assert after <= before * (1 + 1e-6), (before, after)
    assert np.abs(refined - start).max() > 1e-3
