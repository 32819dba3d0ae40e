"""The measuring instruments of the chapter tests (mi_normalmap.measure) measure what they claim.

* the noise ratio is ~1 for an image that differs from its reference by the stated noise, and
  grows with a bias; the pair version likewise without a reference;
* the BSDF probe recovers a known perturbed normal exactly and refuses BSDFs it would misread;
* edge samples straddle exactly the edges shared by index, and jumps vanish where the
  shading is smooth.
"""
from __future__ import annotations

import numpy as np
import pytest

from tests.support import TOL
from mi_normalmap.reference import measure


# ---------------------------------------------------------------------------------------
# Noise ratios
# ---------------------------------------------------------------------------------------
def noisy(rng, reference, variance, spp, bias=0.0):
    return reference + bias + rng.normal(size=reference.shape) * np.sqrt(variance / spp)


@pytest.mark.parametrize("spp", [4, 64])
def test_noise_ratio_is_one_for_pure_noise_and_grows_with_bias(spp):
    """An image whose error is exactly the predicted Gaussian noise measures ratio ~1 (to the
    precision of a 3 x 64 x 64 RMSE, ~2%); adding a bias of one noise sd raises it to ~sqrt(2)."""
    rng = np.random.default_rng(1)
    ref = rng.uniform(0.2, 1.0, size=(64, 64, 3))
    var = rng.uniform(0.01, 0.1, size=ref.shape)
    result = measure.noise_ratio(noisy(rng, ref, var, spp), ref, var, spp)
    assert result.ratio == pytest.approx(1.0, abs=0.05) and result.n_pixels == 64 * 64
    sd = np.sqrt(var.mean() / spp)
    biased = measure.noise_ratio(noisy(rng, ref, var, spp, bias=sd), ref, var, spp)
    assert biased.ratio == pytest.approx(np.sqrt(2.0), rel=0.05)


def test_noise_ratio_uses_only_the_masked_pixels():
    """Pixels outside the mask (here: garbage) do not enter the measurement."""
    rng = np.random.default_rng(2)
    ref = np.full((32, 32, 3), 0.5)
    var = np.full(ref.shape, 0.04)
    image = noisy(rng, ref, var, 16)
    mask = np.zeros((32, 32), bool)
    mask[:, :16] = True
    image[:, 16:] = 1e6
    result = measure.noise_ratio(image, ref, var, 16, mask)
    assert result.n_pixels == 512 and result.ratio == pytest.approx(1.0, abs=0.1)


def test_pair_noise_ratio_calibrates_itself():
    """Two independent noisy images of one expectation measure ~1 against a third; an image
    of another expectation measures far more."""
    rng = np.random.default_rng(3)
    ref = rng.uniform(0.2, 1.0, size=(64, 64, 3))
    var = np.full(ref.shape, 0.05)
    a, b, c = (noisy(rng, ref, var, 16) for _ in range(3))
    assert measure.pair_noise_ratio(a, b, c).ratio == pytest.approx(1.0, abs=0.05)
    other = noisy(rng, ref * 1.3, var, 16)
    assert measure.pair_noise_ratio(a, other, c).ratio > 2.0


@pytest.mark.parametrize("call,match", [
    (lambda z: measure.noise_ratio(z, z[:2], z, 4), "one shape"),
    (lambda z: measure.noise_ratio(z + 1, z + 1, z, 0), "spp must be an integer >= 1; got 0"),
    (lambda z: measure.noise_ratio(z, z, z, 4), "zero over the mask"),
    (lambda z: measure.noise_ratio(z + 1, z + 1, z, 4, np.zeros((4, 4), bool)), "no pixels"),
    (lambda z: measure.noise_ratio(z + 1, z + 1, z, 4, np.ones((3, 4), bool)), "mask must"),
    (lambda z: measure.pair_noise_ratio(z, z, z), "zero over the mask"),
])
def test_noise_ratios_refuse_bad_input(call, match):
    """Mismatched shapes, bad spp, empty or mis-shaped masks and an all-zero reference raise
    ValueError saying so."""
    with pytest.raises(ValueError, match=match):
        call(np.zeros((4, 4, 3)))


# ---------------------------------------------------------------------------------------
# The BSDF probe
# ---------------------------------------------------------------------------------------
def test_hemisphere_directions_are_unit_and_above_the_horizon():
    """Probe directions are unit vectors with 0.05 <= z <= 0.99, spread in azimuth."""
    d = measure.hemisphere_directions(64)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert d[:, 2].min() >= 0.05 and d[:, 2].max() <= 0.99
    assert np.linalg.norm(d[:, :2].mean(0)) < 0.05
    with pytest.raises(ValueError, match="count=2"):
        measure.hemisphere_directions(2)


def quad_scene(mi):
    """A unit rectangle rotated so that its frame is not the world axes."""
    return mi.load_dict({"type": "scene", "quad": {
        "type": "rectangle",
        "to_world": mi.ScalarTransform4f().rotate([1.0, 2.0, 0.5] / np.linalg.norm([1, 2, 0.5]),
                                                  50.0)}})


def quad_hits(mi, scene, n=200):
    rng = np.random.default_rng(4)
    to_world = np.array(mi.traverse(scene)["quad.to_world"].matrix, np.float64).reshape(4, 4)
    local = np.c_[rng.uniform(-0.9, 0.9, size=(n, 2)), np.zeros(n), np.ones(n)]
    points = (local @ to_world.T)[:, :3]
    normal = to_world[:3, 2] / np.linalg.norm(to_world[:3, 2])
    towards = normal + 0.5 * rng.uniform(-1, 1, size=(n, 3))
    si, prim = measure.surface_interactions(scene, points, towards)
    assert (prim >= 0).all()
    return si, to_world


def test_probe_recovers_a_known_perturbed_normal(llvm):
    """Around ``diffuse``: the bare BSDF gives the shading normal; Mitsuba's normalmap with a
    constant texel gives that texel's direction in the rectangle's frame (s = dp_du, t, n),
    to float32 precision, at every point and from every viewing direction."""
    import mitsuba as mi

    scene = quad_scene(mi)
    si, to_world = quad_hits(mi, scene)
    frame = np.stack([to_world[:3, 0], to_world[:3, 1], to_world[:3, 2]], 1)
    frame /= np.linalg.norm(frame, axis=0)
    flat, valid = measure.shading_normals(mi.load_dict({"type": "diffuse"}), si)
    assert valid.all()
    assert measure.angle_deg(flat, frame[:, 2]).max() < TOL.f32_angle_deg
    texel = np.array([0.3, 0.2, 0.9])
    n_tangent = (2 * texel - 1) / np.linalg.norm(2 * texel - 1)
    bsdf = mi.load_dict({"type": "normalmap", "use_shadowing_function": False,
                         "normalmap": {"type": "bitmap", "raw": True,
                                       "bitmap": mi.Bitmap(np.tile(texel, (2, 2, 1))
                                                           .astype(np.float32))},
                         "bsdf": {"type": "diffuse"}})
    normals, valid = measure.shading_normals(bsdf, si)
    assert valid.all()
    assert measure.angle_deg(normals, frame @ n_tangent).max() < 10 * TOL.f32_angle_deg


@pytest.mark.parametrize("bsdf", [
    {"type": "normalmap", "use_shadowing_function": True, "bsdf": {"type": "diffuse"}},
    {"type": "plastic"},
])
def test_probe_refuses_bsdfs_it_would_misread(llvm, bsdf):
    """A shadowing term or a glossy lobe makes eval non-linear in wo: refused, not misread."""
    import mitsuba as mi

    if bsdf["type"] == "normalmap":
        texel = np.array([0.85, 0.5, 0.6], np.float32)  # a steep normal: shadowing matters
        bsdf = dict(bsdf, normalmap={"type": "bitmap", "raw": True,
                                     "bitmap": mi.Bitmap(np.tile(texel, (2, 2, 1)))})
    scene = quad_scene(mi)
    si, _ = quad_hits(mi, scene, n=20)
    with pytest.raises(ValueError, match="not linear in wo"):
        measure.shading_normals(mi.load_dict(bsdf), si)


# ---------------------------------------------------------------------------------------
# Edges
# ---------------------------------------------------------------------------------------
def test_edge_samples_straddle_shared_edges_only():
    """Two triangles sharing an edge by index give one sample pair, each point inside its own
    face at the requested fraction of the way to the apex; the same two triangles with the
    edge's vertices duplicated (a split) give none."""
    positions = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    s = measure.edge_samples(positions, faces, 0.1)
    assert s.faces.tolist() == [[0, 1]]
    mid = np.array([0.5, 0.5, 0.0])
    np.testing.assert_allclose(s.points[0, 0], mid + 0.1 * (positions[0] - mid))
    np.testing.assert_allclose(s.points[0, 1], mid + 0.1 * (positions[3] - mid))
    np.testing.assert_allclose(s.normals[0], [[0, 0, 1], [0, 0, 1]])
    split = measure.edge_samples(np.r_[positions, positions[[1, 2]]],
                                 np.array([[0, 1, 2], [4, 3, 5]]), 0.1)
    assert split.faces.shape == (0, 2)
    with pytest.raises(ValueError, match="eps=0.7"):
        measure.edge_samples(positions, faces, 0.7)


def test_edge_jumps_vanish_on_a_smooth_surface(llvm, tmp_path):
    """On a flat grid (one UV island of the mirrored plane) with a constant normal map, where
    the per-face frames are all equal, the shading normal does not jump at any edge: every
    edge measures float32 noise only."""
    import mitsuba as mi

    from mi_normalmap.scenes.meshes import mirrored_plane
    from mi_normalmap.meshes import TriMesh, write_ply

    grid = mirrored_plane()
    faces = grid.faces[grid.positions[grid.faces].mean(1)[:, 0] < 0]  # the left half
    path = write_ply(tmp_path / "grid.ply", TriMesh(grid.positions, faces, grid.uvs,
                                                    grid.normals))
    scene = mi.load_dict({"type": "scene", "m": {"type": "ply", "filename": str(path)}})
    texel = np.array([0.7, 0.4, 0.8], np.float32)
    bsdf = mi.load_dict({"type": "normalmap", "use_shadowing_function": False,
                         "normalmap": {"type": "bitmap", "raw": True,
                                       "bitmap": mi.Bitmap(np.tile(texel, (2, 2, 1)))},
                         "bsdf": {"type": "diffuse"}})
    samples = measure.edge_samples(grid.positions, faces, 1e-3)
    assert len(samples.faces) > 20
    jumps = measure.edge_jumps(scene, bsdf, samples)
    assert np.isfinite(jumps).all() and jumps.max() < 10 * TOL.f32_angle_deg


def test_probes_need_a_jit_variant(scalar):
    """In a scalar variant the vectorised probes refuse clearly instead of failing deep inside."""
    with pytest.raises(RuntimeError, match="needs a JIT variant"):
        measure.surface_interactions(None, np.zeros((1, 3)), np.ones((1, 3)))
    with pytest.raises(RuntimeError, match="needs a JIT variant"):
        measure.shading_normals(None, None)


def test_angle_deg_is_accurate_near_zero():
    """The atan2 form resolves angles far below what acos of a dot product can (1e-6 deg)."""
    a = np.array([1.0, 0.0, 0.0])
    b = np.array([np.cos(np.radians(1e-6)), np.sin(np.radians(1e-6)), 0.0])
    assert measure.angle_deg(a, b) == pytest.approx(1e-6, rel=1e-6)
    assert measure.angle_deg(a, -a) == pytest.approx(180.0)
