"""The ``blinnphong`` BSDF (mi_normalmap.plugins.blinnphong) and its math (mi_normalmap.shading).

Properties proved here: ``eval`` is the documented formula (against the float64 numpy reference,
pointwise, in scalar and LLVM variants); ``sample`` draws from the density ``pdf`` reports
(Pearson chi-square with ``mitsuba.chi2``) and its weight is ``eval / pdf``; the BRDF is
reciprocal and its sampled albedo is unbiased; every parameter is exposed by ``mi.traverse``
with AD gradients equal to finite differences; the plugin nests in Mitsuba's ``normalmap``
from XML and from dicts; nothing returns NaN/Inf; bad properties are rejected by name.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from tests.support import TOL, assert_bsdf_outputs_finite, use_variant
from hypothesis import example, given, settings
from hypothesis import strategies as st

from mi_normalmap import reference

# (kd, ks, p): default-like, coloured with a sharp lobe, p = 0 (lobe is a constant),
# a pure (kd = 0) very sharp lobe.
MATERIALS = {
    "default": (0.5, 0.04, 32.0),
    "sharp-rgb": ((0.6, 0.3, 0.1), (0.3, 0.5, 0.9), 200.0),
    "flat-lobe": (0.3, 0.7, 0.0),
    "pure-specular": (0.0, 1.0, 1000.0),
}


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------
def _rgb(value):
    """A reflectance as a load_dict value: float as is, triple as an ``rgb`` spectrum."""
    if isinstance(value, tuple):
        return {"type": "rgb", "value": list(value)}
    return value


def _bsdf_dict(kd=0.5, ks=0.04, p=32.0, **extra):
    d = {"type": "blinnphong", "diffuse_reflectance": _rgb(kd),
         "specular_reflectance": _rgb(ks), "exponent": float(p)}
    d.update(extra)
    return d


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def direction_pairs(n, seed=0):
    """(n, 3) float32 ``wi``, ``wo`` covering the cases that matter, local frame.

    60 % independent in the upper hemisphere, 15 % near the mirror direction (the peak of a
    sharp lobe), 15 % on the whole sphere (horizon masking), and the degenerate rest: grazing
    (z = 1e-4), exactly on the horizon, and ``wo == -wi`` (``wi + wo = 0``).
    """
    rng = np.random.default_rng(seed)
    sphere = _unit(rng.normal(size=(2, n, 3)))
    wi, wo = sphere[0].copy(), sphere[1].copy()
    a, b, c = int(0.6 * n), int(0.75 * n), int(0.9 * n)
    wi[:b, 2] = np.abs(wi[:b, 2])
    wo[:a, 2] = np.abs(wo[:a, 2])
    mirror = wi[a:b] * np.array([-1.0, -1.0, 1.0])
    wo[a:b] = _unit(mirror + rng.normal(scale=0.02, size=mirror.shape) * rng.random((b - a, 1)))
    wo[a:b, 2] = np.abs(wo[a:b, 2])
    rest = n - c
    wi[c:], wo[c:] = _unit(np.abs(wi[c:])), _unit(np.abs(wo[c:]))
    third = rest // 3
    wo[c:c + third, 2] = 1e-4
    wi[c + third:c + 2 * third, 2] = 0.0
    wo[c + 2 * third:] = -wi[c + 2 * third:]
    wi, wo = _unit(wi), _unit(wo)
    return wi.astype(np.float32), wo.astype(np.float32)


def _interactions(mi, dr, wi, uv=None):
    """A SurfaceInteraction3f batch (JIT) with local ``wi`` (n, 3) and optional ``uv`` (n, 2)."""
    si = dr.zeros(mi.SurfaceInteraction3f, len(wi))
    si.wi = mi.Vector3f(np.ascontiguousarray(wi.T))
    if uv is not None:
        si.uv = mi.Point2f(np.ascontiguousarray(uv.T))
    return si


def eval_many(bsdf, wi, wo, ctx=None):
    """``bsdf.eval`` at (n, 3) direction pairs -> (n, 3) float64, in any variant.

    JIT variants evaluate the batch at once; scalar variants loop (the plugin is Python, so a
    scalar call costs ~20 us and 10,000 pairs stay well under a second).
    """
    import drjit as dr
    import mitsuba as mi

    ctx = ctx or mi.BSDFContext()
    if dr.is_jit_v(mi.Float):
        return np.array(bsdf.eval(ctx, _interactions(mi, dr, wi), mi.Vector3f(wo.T))).T
    si = dr.zeros(mi.SurfaceInteraction3f)
    out = np.empty((len(wi), 3))
    for k in range(len(wi)):
        si.wi = mi.Vector3f(wi[k])
        out[k] = bsdf.eval(ctx, si, mi.Vector3f(wo[k]))
    return out


def reference_eval(wi, wo, kd, ks, p):
    """The float64 reference ``f * cos_theta(wo)`` as (n, 3)."""
    kd, ks = np.broadcast_to(kd, 3), np.broadcast_to(ks, 3)
    return reference.blinnphong_eval(wi.astype(np.float64), wo.astype(np.float64), kd, ks, p)


def assert_matches_reference(got, wi, wo, kd, ks, p):
    """``got`` (n, 3) equals the reference to TOL.blinnphong_eval relative, exact zeros where
    a direction is below the horizon.

    For ``kd = 0`` the far tail of a sharp lobe is ``exp(-x)`` with x up to ~700 (p = 1000),
    whose float32 value carries ``x * eps`` relative error or underflows: there an absolute
    floor of TOL.blinnphong_tail times the lobe's peak value applies.
    """
    want = reference_eval(wi, wo, kd, ks, p)
    assert np.all(got[want == 0] == 0), "must be exactly 0 where a direction is below the horizon"
    peak = np.max(np.broadcast_to(ks, 3)) * (p + 8) / (8 * np.pi)
    atol = TOL.blinnphong_tail * peak if np.max(kd) == 0 else 0.0
    np.testing.assert_allclose(got, want, rtol=TOL.blinnphong_eval, atol=atol)


# ---------------------------------------------------------------------------------------
# the formula
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("material", MATERIALS)
def test_eval_matches_reference(variant, material):
    """eval == reference.blinnphong_eval at 10,000 direction pairs, to 1e-5 relative.

    All 10,000 pairs in every variant (a scalar call costs ~20 us). Zeros (a direction at or
    below the horizon) must be exact; see :func:`assert_matches_reference` for ``kd = 0``.
    """
    import mitsuba as mi

    kd, ks, p = MATERIALS[material]
    bsdf = mi.load_dict(_bsdf_dict(kd, ks, p))
    wi, wo = direction_pairs(10_000, seed=1)
    assert_matches_reference(eval_many(bsdf, wi, wo), wi, wo, kd, ks, p)


def test_defaults_are_the_documented_ones(llvm):
    """A bare ``{"type": "blinnphong"}`` evaluates as kd = 0.5, ks = 0.04, p = 32."""
    import mitsuba as mi

    wi, wo = direction_pairs(1000, seed=2)
    got = eval_many(mi.load_dict({"type": "blinnphong"}), wi, wo)
    assert_matches_reference(got, wi, wo, 0.5, 0.04, 32.0)


def test_reciprocity(llvm):
    """f(wi, wo) == f(wo, wi): eval(wi, wo) / cos(wo) equals eval(wo, wi) / cos(wi)."""
    import mitsuba as mi

    kd, ks, p = MATERIALS["sharp-rgb"]
    bsdf = mi.load_dict(_bsdf_dict(kd, ks, p))
    wi, wo = direction_pairs(5000, seed=3)
    keep = (wi[:, 2] > 1e-3) & (wo[:, 2] > 1e-3)
    wi, wo = wi[keep], wo[keep]
    forward = eval_many(bsdf, wi, wo) / wo[:, 2:3]
    backward = eval_many(bsdf, wo, wi) / wi[:, 2:3]
    np.testing.assert_allclose(forward, backward, rtol=TOL.f32)


@pytest.mark.parametrize("component, lobe", [(0, "diffuse"), (1, "specular")])
def test_component_selection(llvm, component, lobe):
    """A BSDFContext selecting component 0 (diffuse) or 1 (glossy) evaluates that lobe only."""
    import mitsuba as mi

    kd, ks, p = MATERIALS["sharp-rgb"]
    bsdf = mi.load_dict(_bsdf_dict(kd, ks, p))
    ctx = mi.BSDFContext()
    ctx.component = component
    wi, wo = direction_pairs(2000, seed=4)
    assert_matches_reference(eval_many(bsdf, wi, wo, ctx), wi, wo,
                             kd if lobe == "diffuse" else 0.0,
                             ks if lobe == "specular" else 0.0, p)


def test_diffuse_reflectance_query(variant):
    """eval_diffuse_reflectance (used for albedo AOVs) returns kd at the interaction."""
    import drjit as dr
    import mitsuba as mi

    bsdf = mi.load_dict(_bsdf_dict((0.6, 0.3, 0.1), 0.2, 10.0))
    kd = bsdf.eval_diffuse_reflectance(dr.zeros(mi.SurfaceInteraction3f))
    np.testing.assert_allclose(np.ravel(kd), [0.6, 0.3, 0.1], rtol=TOL.f32)


def test_flags_and_components(variant):
    """Front-side diffuse + glossy reflection, two components in that order, nothing else."""
    import mitsuba as mi

    bsdf = mi.load_dict({"type": "blinnphong"})
    F = mi.BSDFFlags
    assert bsdf.component_count() == 2
    assert mi.has_flag(bsdf.flags(0), F.DiffuseReflection)
    assert mi.has_flag(bsdf.flags(1), F.GlossyReflection)
    expected = F.DiffuseReflection | F.GlossyReflection | F.FrontSide
    assert int(bsdf.flags()) == int(expected)


# ---------------------------------------------------------------------------------------
# sampling
# ---------------------------------------------------------------------------------------
def _wi(theta_deg):
    t = math.radians(theta_deg)
    return [math.sin(t), 0.0, math.cos(t)]


# (kd, ks, p, theta_i in degrees)
CHI2_CASES = {
    "default-30deg": (0.5, 0.04, 32.0, 30.0),
    "sharp-p200-45deg": (0.2, 0.8, 200.0, 45.0),
    "grazing-87deg": (0.5, 0.5, 10.0, 87.0),
    "pure-specular-60deg": (0.0, 1.0, 5.0, 60.0),
    "pure-diffuse-normal": (0.7, 0.0, 32.0, 0.0),
}


def _chi2(mi, bsdf_dict, theta, pdf_dict=None):
    from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain

    wi = mi.ScalarVector3f(_wi(theta))
    sample_func, pdf_func = BSDFAdapter("blinnphong", bsdf_dict, wi=wi)
    if pdf_dict is not None:
        _, pdf_func = BSDFAdapter("blinnphong", pdf_dict, wi=wi)
    test = ChiSquareTest(domain=SphericalDomain(), sample_func=sample_func, pdf_func=pdf_func,
                         sample_dim=3, res=201, sample_count=TOL.chi2_samples)
    return test


@pytest.mark.parametrize("case", CHI2_CASES)
def test_sampling_chi2(llvm, case):
    """sample() draws wo with exactly the density pdf() reports (Pearson chi-square, 1 %)."""
    import mitsuba as mi

    kd, ks, p, theta = CHI2_CASES[case]
    test = _chi2(mi, _bsdf_dict(kd, ks, p), theta)
    assert test.run(TOL.chi2_significance, test_count=len(CHI2_CASES), quiet=True), test.messages


def test_chi2_detects_a_wrong_density(llvm):
    """The chi-square set-up has power: a pdf for p = 240 is rejected for samples with p = 200."""
    import mitsuba as mi

    test = _chi2(mi, _bsdf_dict(0.2, 0.8, 200.0), 45.0, pdf_dict=_bsdf_dict(0.2, 0.8, 240.0))
    assert not test.run(TOL.chi2_significance, quiet=True)


@pytest.mark.parametrize("p", [0.0, 5.0, 200.0])
def test_half_vector_warp_chi2(llvm, p):
    """shading.sample_blinn_half_vector draws h with density shading.blinn_half_vector_pdf.

    The p = 200 lobe sits on the pole, where one 201-row cell is as wide as the lobe, so the
    pdf is integrated per cell with 16 x 16 points (ires) instead of mitsuba.chi2's 4 x 4
    (which misintegrates it by 3.7 % and rejects a correct warp).
    """
    from mitsuba.chi2 import ChiSquareTest, SphericalDomain

    from mi_normalmap.plugins import shading

    test = ChiSquareTest(domain=SphericalDomain(),
                         sample_func=lambda u: shading.sample_blinn_half_vector(u, p),
                         pdf_func=lambda h: shading.blinn_half_vector_pdf(h, p),
                         sample_dim=2, res=201, ires=16, sample_count=TOL.chi2_samples)
    assert test.run(TOL.chi2_significance, test_count=3, quiet=True), test.messages


def sample_many(bsdf, wi, u):
    """Call ``bsdf.sample`` for (n, 3) local ``wi`` and (n, 3) uniform ``u`` in any variant.

    Returns a dict of numpy arrays: ``wo`` (n, 3), ``pdf`` (n,), ``weight`` (n, 3),
    ``component`` (n,), ``eta`` (n,), and at the sampled ``wo``: ``eval`` (n, 3), ``pdf_at``
    (n,) from ``pdf`` and ``eval_pdf`` as ``ep_eval`` (n, 3), ``ep_pdf`` (n,).
    """
    import drjit as dr
    import mitsuba as mi

    ctx = mi.BSDFContext()
    if dr.is_jit_v(mi.Float):
        si = _interactions(mi, dr, wi)
        bs, weight = bsdf.sample(ctx, si, mi.Float(u[:, 0]), mi.Point2f(u[:, 1:].T))
        ep_eval, ep_pdf = bsdf.eval_pdf(ctx, si, bs.wo)
        rows = [bs.wo, bs.pdf, weight, bs.sampled_component, bs.eta, bsdf.eval(ctx, si, bs.wo),
                bsdf.pdf(ctx, si, bs.wo), ep_eval, ep_pdf]
        n = len(wi)  # literals (e.g. eta = 1) come back with width 1: broadcast them
        out = [np.broadcast_to(np.array(x).T, (n,) + np.array(x).T.shape[1:]) for x in rows]
    else:
        si = dr.zeros(mi.SurfaceInteraction3f)
        columns = []
        for k in range(len(wi)):
            si.wi = mi.Vector3f(wi[k])
            bs, weight = bsdf.sample(ctx, si, float(u[k, 0]), mi.Point2f(u[k, 1], u[k, 2]))
            ep_eval, ep_pdf = bsdf.eval_pdf(ctx, si, bs.wo)
            columns.append([bs.wo, bs.pdf, weight, bs.sampled_component, bs.eta,
                            bsdf.eval(ctx, si, bs.wo), bsdf.pdf(ctx, si, bs.wo), ep_eval,
                            ep_pdf])
        out = [np.array([np.array(c[j], dtype=np.float64) for c in columns])
               for j in range(len(columns[0]))]
    names = ["wo", "pdf", "weight", "component", "eta", "eval", "pdf_at", "ep_eval", "ep_pdf"]
    return dict(zip(names, out))


def _uniform(n, seed):
    return np.random.default_rng(seed).random((n, 3)).astype(np.float32)


@pytest.mark.parametrize("material", MATERIALS)
def test_sample_pdf_eval_agree(variant, material):
    """weight == eval(wo) / pdf(wo) and bs.pdf == pdf(wo) for sampled wo; eval_pdf == (eval, pdf).

    Also: eta is 1, the reported component is 0 (diffuse) or 1 (glossy) and only a lobe that
    exists is reported, and invalid samples (wi or wo below the horizon) carry zero weight and
    zero pdf. 20,000 samples in JIT variants, 1,000 in scalar (a Python loop).
    """
    import drjit as dr
    import mitsuba as mi

    kd, ks, p = MATERIALS[material]
    bsdf = mi.load_dict(_bsdf_dict(kd, ks, p))
    n = 20_000 if dr.is_jit_v(mi.Float) else 1_000
    wi = direction_pairs(n, seed=5)[0]
    s = sample_many(bsdf, wi, _uniform(n, seed=5))
    ok = s["pdf"] > 0
    assert ok.mean() > 0.25, "too few valid samples for the test to mean anything"
    np.testing.assert_allclose(s["pdf"], s["pdf_at"], rtol=TOL.f32)
    np.testing.assert_allclose(s["ep_eval"], s["eval"], rtol=TOL.f32)
    np.testing.assert_allclose(s["ep_pdf"], s["pdf_at"], rtol=TOL.f32)
    np.testing.assert_allclose(s["weight"][ok] * s["pdf"][ok, None], s["eval"][ok],
                               rtol=TOL.sample_weight)
    assert np.all(s["weight"][~ok] == 0)
    assert np.all(s["eta"][ok] == 1.0)
    lobes = set(np.unique(s["component"][ok]))
    assert lobes <= {0, 1}
    if np.max(ks) == 0:
        assert lobes == {0}
    if np.max(kd) == 0:
        assert lobes == {1}


def test_wi_below_horizon_gives_zero(variant):
    """From below the surface (one-sided BSDF) eval, pdf and the sample weight are all 0."""
    import drjit as dr
    import mitsuba as mi

    bsdf = mi.load_dict(_bsdf_dict(*MATERIALS["default"]))
    ctx = mi.BSDFContext()
    si = dr.zeros(mi.SurfaceInteraction3f)
    si.wi = dr.normalize(mi.Vector3f(0.3, 0.2, -0.7))
    wo = dr.normalize(mi.Vector3f(-0.1, 0.4, 0.8))
    assert dr.all(bsdf.eval(ctx, si, wo) == 0)
    assert dr.all(bsdf.pdf(ctx, si, wo) == 0)
    for u1 in (0.01, 0.99):
        bs, weight = bsdf.sample(ctx, si, u1, mi.Point2f(0.3, 0.6))
        assert dr.all(weight == 0) and dr.all(bs.pdf == 0)


@pytest.mark.parametrize("material", ["default", "sharp-rgb", "pure-specular"])
def test_sampled_albedo_is_unbiased(llvm, material):
    """The mean sample weight (MC albedo) equals a quadrature of eval over the hemisphere.

    This ties sample() to eval() globally (no lost or double-counted energy), within 4
    standard errors of the Monte Carlo mean plus the quadrature's own error.
    """
    import mitsuba as mi

    kd, ks, p = MATERIALS[material]
    bsdf = mi.load_dict(_bsdf_dict(kd, ks, p))
    theta = 40.0
    n = 400_000
    wi = np.tile(np.array(_wi(theta), dtype=np.float32), (n, 1))
    w = sample_many(bsdf, wi, _uniform(n, seed=6))["weight"][:, 0]
    mc, err = w.mean(), w.std() / math.sqrt(n)
    # midpoint quadrature on (theta, phi), 1000 x 2000 cells
    m = 1000
    t = (np.arange(m) + 0.5) / m * (np.pi / 2)
    f = (np.arange(2 * m) + 0.5) / (2 * m) * (2 * np.pi)
    T, P = (x.ravel() for x in np.meshgrid(t, f, indexing="ij"))
    wo = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1)
    value = eval_many(bsdf, np.tile(wi[:1], (len(wo), 1)), wo.astype(np.float32))[:, 0]
    quad = np.sum(value * np.sin(T)) * (np.pi / 2 / m) * (np.pi / m)
    assert abs(mc - quad) <= 4 * err + TOL.quadrature * quad, (mc, quad, err)


def test_diffuse_only_is_a_white_furnace(llvm):
    """With ks = 0 every valid sample weight is exactly kd (cosine sampling is perfect)."""
    import mitsuba as mi

    bsdf = mi.load_dict(_bsdf_dict((0.9, 0.5, 0.2), 0.0, 32.0))
    n = 10_000
    s = sample_many(bsdf, direction_pairs(n, seed=7)[0], _uniform(n, seed=7))
    w = s["weight"][s["pdf"] > 0]
    assert len(w) > n // 2
    np.testing.assert_allclose(w, np.broadcast_to([0.9, 0.5, 0.2], w.shape), rtol=TOL.f32)


# ---------------------------------------------------------------------------------------
# finiteness
# ---------------------------------------------------------------------------------------
_component = st.floats(-1.0, 1.0, allow_nan=False)
_special = st.sampled_from([(0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0),
                            (1.0, 0.0, 1e-7), (1e-7, 0.0, 1.0), (0.6, 0.8, 0.0)])
_directions = st.one_of(_special, st.tuples(_component, _component, _component))


@settings(max_examples=300, deadline=None)
@example(wi=(0.0, 1.0, 7.03e-43), wo=(0.0, 0.0, 1.0), flip=False, p=0.0,
         u=(0.0, 0.5, 7.03e-43))   # a denormal cos theta: the density underflowed, weight was inf
@given(wi=_directions, wo=_directions, flip=st.booleans(),
       p=st.one_of(st.just(0.0), st.floats(0.0, 1e4)),
       u=st.tuples(st.floats(0.0, 1.0 - 2**-24), st.floats(0.0, 1.0 - 2**-24),
                   st.floats(0.0, 1.0 - 2**-24)))
def test_finite_for_any_direction(wi, wo, flip, p, u):
    """eval, pdf, eval_pdf and sample are finite and >= 0 for any input (scalar_rgb).

    Includes grazing and horizon directions, ``wo == -wi`` (``flip``), exponents 0..1e4 and
    sample values at 0 and just below 1.
    """
    use_variant("scalar_rgb")
    import drjit as dr
    import mitsuba as mi

    import mi_normalmap

    mi_normalmap.register()
    wi = np.array(wi) if np.linalg.norm(wi) > 1e-6 else np.array([0.0, 0.0, 1.0])
    wo = -wi if flip else (np.array(wo) if np.linalg.norm(wo) > 1e-6 else np.array([0, 0, 1.0]))
    bsdf = mi.load_dict(_bsdf_dict(0.5, 0.5, p))
    si = dr.zeros(mi.SurfaceInteraction3f)
    si.wi = dr.normalize(mi.Vector3f(wi))
    assert_bsdf_outputs_finite(bsdf, si, dr.normalize(mi.Vector3f(wo)), u)


def test_gradients_finite_at_degenerate_directions(llvm):
    """AD gradients w.r.t. every parameter are finite where the BSDF is 0 or undefined."""
    import drjit as dr
    import mitsuba as mi

    bsdf = mi.load_dict(_bsdf_dict(0.5, 0.5, 32.0))
    params = mi.traverse(bsdf)
    keys = list(params.keys())
    for k in keys:
        dr.enable_grad(params[k])
    params.update()
    wi = np.array([[0, 0, 1], [0.6, 0, 0.8], [1, 0, 0], [0.6, 0, 0.8], [0, 0, -1]], np.float32)
    wo = np.array([[0, 0, -1], [-0.6, 0, -0.8], [0, 1, 0], [0.6, 0, 1e-7], [0, 0, 1]],
                  np.float32)
    ctx = mi.BSDFContext()
    si = _interactions(mi, dr, wi)
    value, pdf = bsdf.eval_pdf(ctx, si, mi.Vector3f(wo.T))
    bs, weight = bsdf.sample(ctx, si, mi.Float(0.2), mi.Point2f(0.0, 0.5))
    dr.backward(dr.sum(value + weight, axis=None) + dr.sum(pdf + bs.pdf, axis=None))
    for k in keys:
        assert np.all(np.isfinite(np.array(dr.grad(params[k])))), k


# ---------------------------------------------------------------------------------------
# parameters and gradients
# ---------------------------------------------------------------------------------------
def test_traverse_lists_every_parameter(variant):
    """mi.traverse exposes the three parameters (constants as ``.value``) as differentiable."""
    import mitsuba as mi

    params = mi.traverse(mi.load_dict({"type": "blinnphong"}))
    assert set(params.keys()) == {"diffuse_reflectance.value", "specular_reflectance.value",
                                  "exponent.value"}
    for key in params.keys():
        assert not params.flags(key) & int(mi.ParamFlags.NonDifferentiable), key


def test_update_through_traverse_changes_eval(llvm):
    """Values written through mi.traverse + update() are the ones eval then uses."""
    import mitsuba as mi

    bsdf = mi.load_dict({"type": "blinnphong"})
    params = mi.traverse(bsdf)
    params["diffuse_reflectance.value"] = 0.2
    params["specular_reflectance.value"] = 0.6
    params["exponent.value"] = 90.0
    params.update()
    wi, wo = direction_pairs(2000, seed=8)
    assert_matches_reference(eval_many(bsdf, wi, wo), wi, wo, 0.2, 0.6, 90.0)


def _fd_directions(n=4000, seed=9):
    wi, wo = direction_pairs(n, seed)
    keep = (wi[:, 2] > 0) & (wo[:, 2] > 0)
    return wi[keep], wo[keep]


def test_exponent_gradient_matches_finite_differences(llvm):
    """d(sum eval)/d exponent by AD (through mi.traverse) == central finite difference.

    Also per direction: forward-mode AD equals the derivative of the float64 reference (a
    check of the *true* derivative, not only of AD's consistency with the float32 primal).
    """
    import drjit as dr
    import mitsuba as mi

    p0, h = 32.0, TOL.fd_step_exponent
    bsdf = mi.load_dict(_bsdf_dict(0.3, 0.6, p0))
    params = mi.traverse(bsdf)
    wi, wo = _fd_directions()
    si, wo_v = _interactions(mi, dr, wi), mi.Vector3f(wo.T)
    ctx = mi.BSDFContext()

    def loss(p):
        params["exponent.value"] = p
        params.update()
        return float(dr.sum(bsdf.eval(ctx, si, wo_v)[0], axis=None)[0])

    fd = (loss(p0 + h) - loss(p0 - h)) / (2 * h)
    params["exponent.value"] = p0
    dr.enable_grad(params["exponent.value"])
    params.update()
    value = bsdf.eval(ctx, si, wo_v)[0]
    dr.backward(dr.sum(value, axis=None))
    ad = float(dr.grad(params["exponent.value"])[0])
    assert abs(ad - fd) <= TOL.fd_gradient * abs(fd), (ad, fd)

    # per direction, against the derivative of the float64 reference
    g = TOL.fd_step_f64
    want = (reference_eval(wi, wo, 0.3, 0.6, p0 + g) - reference_eval(wi, wo, 0.3, 0.6, p0 - g))
    want = want[:, 0] / (2 * g)
    p = mi.Float(p0)
    dr.enable_grad(p)
    params["exponent.value"] = p
    params.update()
    value = bsdf.eval(ctx, si, wo_v)[0]
    dr.set_grad(p, 1.0)
    got = np.array(dr.forward_to(value))
    np.testing.assert_allclose(got, want, rtol=0, atol=TOL.ad_vs_reference * np.abs(want).max())


def test_texel_gradient_matches_finite_differences(llvm):
    """d(sum eval)/d(one diffuse texel) by AD == central finite difference (bilinear bitmap)."""
    import drjit as dr
    import mitsuba as mi

    rng = np.random.default_rng(10)
    texels = rng.uniform(0.2, 0.8, size=(4, 4, 3)).astype(np.float32)
    bsdf = mi.load_dict(_bsdf_dict(0.0, 0.3, 20.0) | {
        "diffuse_reflectance": {"type": "bitmap", "bitmap": mi.Bitmap(texels), "raw": True}})
    params = mi.traverse(bsdf)
    assert "diffuse_reflectance.data" in params.keys()
    wi, wo = _fd_directions()
    uv = rng.random((len(wi), 2)).astype(np.float32)
    si, wo_v = _interactions(mi, dr, wi, uv), mi.Vector3f(wo.T)
    ctx = mi.BSDFContext()
    index = (1 * 4 + 2) * 3 + 1  # texel (row 1, column 2), green channel
    base = np.array(params["diffuse_reflectance.data"]).ravel()
    h = TOL.fd_step_linear

    def loss(delta):
        data = base.copy()
        data[index] += delta
        params["diffuse_reflectance.data"] = mi.TensorXf(data, shape=texels.shape)
        params.update()
        return float(dr.sum(bsdf.eval(ctx, si, wo_v)[1], axis=None)[0])

    fd = (loss(h) - loss(-h)) / (2 * h)
    params["diffuse_reflectance.data"] = mi.TensorXf(base, shape=texels.shape)
    dr.enable_grad(params["diffuse_reflectance.data"])
    params.update()
    dr.backward(dr.sum(bsdf.eval(ctx, si, wo_v)[1], axis=None))
    grad = np.array(dr.grad(params["diffuse_reflectance.data"])).ravel()
    assert fd > 0
    assert abs(grad[index] - fd) <= TOL.fd_gradient * abs(fd), (grad[index], fd)
    others = np.delete(np.arange(grad.size), np.arange(1, grad.size, 3))  # red/blue channels
    assert np.all(grad[others] == 0), "the green loss must not depend on red/blue texels"


# ---------------------------------------------------------------------------------------
# inside Mitsuba's normalmap
# ---------------------------------------------------------------------------------------
def _normal_map(size=16):
    """Tangent-space normals of a sine bump field, encoded n*0.5+0.5, float32 (size, size, 3)."""
    t = (np.arange(size) + 0.5) / size
    u, v = np.meshgrid(t, t)
    n = np.stack([0.4 * np.cos(2 * np.pi * u), 0.4 * np.sin(2 * np.pi * v), np.ones_like(u)], -1)
    return (_unit(n) * 0.5 + 0.5).astype(np.float32)


_SCENE_XML = """<scene version="3.0.0">
    <integrator type="direct"/>
    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world">
            <lookat origin="0, -0.5, 3" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent"><integer name="sample_count" value="4"/></sampler>
        <film type="hdrfilm"><integer name="width" value="16"/><integer name="height" value="16"/>
            <rfilter type="box"/></film>
    </sensor>
    <shape type="rectangle">
        <bsdf type="normalmap">
            <texture name="normalmap" type="bitmap">
                <string name="filename" value="{filename}"/>
                <boolean name="raw" value="true"/>
            </texture>
            <bsdf type="blinnphong">
                <rgb name="diffuse_reflectance" value="0.6, 0.4, 0.3"/>
                <float name="specular_reflectance" value="0.3"/>
                <float name="exponent" value="40"/>
            </bsdf>
        </bsdf>
    </shape>
    <emitter type="point">
        <point name="position" x="0.5" y="0.5" z="1.5"/>
        <rgb name="intensity" value="3"/>
    </emitter>
</scene>
"""


def _scene_dict(mi, bsdf):
    T = mi.ScalarTransform4f
    return {
        "type": "scene",
        "integrator": {"type": "direct"},
        "sensor": {"type": "perspective", "fov": 40.0,
                   "to_world": T().look_at(origin=[0, -0.5, 3], target=[0, 0, 0], up=[0, 1, 0]),
                   "sampler": {"type": "independent", "sample_count": 4},
                   "film": {"type": "hdrfilm", "width": 16, "height": 16,
                            "rfilter": {"type": "box"}}},
        "shape": {"type": "rectangle", "bsdf": bsdf},
        "light": {"type": "point", "position": [0.5, 0.5, 1.5],
                  "intensity": {"type": "rgb", "value": [3.0, 3.0, 3.0]}},
    }


def _wrapped(mi, normal_map, inner):
    return {"type": "normalmap",
            "normalmap": {"type": "bitmap", "bitmap": mi.Bitmap(normal_map), "raw": True},
            "bsdf": inner}


_INNER = _bsdf_dict((0.6, 0.4, 0.3), 0.3, 40.0)


def test_nested_in_normalmap_xml_equals_dict(variant, tmp_path):
    """normalmap(blinnphong) loads from XML and from a dict; both render the same finite image.

    The normal map also has to matter: the image differs from the flat (unmapped) one.
    """
    import mitsuba as mi

    normal_map = _normal_map()
    path = tmp_path / "normals.exr"
    mi.Bitmap(normal_map).write(str(path))
    from_xml = mi.load_string(_SCENE_XML.format(filename=path.as_posix()))
    from_dict = mi.load_dict(_scene_dict(mi, _wrapped(mi, normal_map, _INNER)))
    flat = mi.load_dict(_scene_dict(mi, _INNER))
    img_xml, img_dict, img_flat = (np.array(mi.render(s, seed=1)) for s in
                                   (from_xml, from_dict, flat))
    assert np.all(np.isfinite(img_xml)) and img_xml.max() > 0
    np.testing.assert_allclose(img_xml, img_dict, rtol=TOL.f32, atol=TOL.f32)
    assert np.abs(img_xml - img_flat).max() > 10 * TOL.f32 * img_flat.max()


def test_flat_normal_map_reproduces_the_bare_bsdf(variant):
    """normalmap with a constant (0, 0, 1) map renders exactly what bare blinnphong renders."""
    import mitsuba as mi

    flat_map = np.tile(np.array([0.5, 0.5, 1.0], np.float32), (4, 4, 1))
    wrapped = mi.load_dict(_scene_dict(mi, _wrapped(mi, flat_map, _INNER)))
    bare = mi.load_dict(_scene_dict(mi, _INNER))
    a, b = (np.array(mi.render(s, seed=2)) for s in (wrapped, bare))
    assert a.max() > 0
    np.testing.assert_allclose(a, b, rtol=TOL.f32_pipeline, atol=TOL.f32)


@pytest.mark.parametrize("name, value, step", [
    ("exponent", 40.0, TOL.fd_step_exponent), ("specular_reflectance", 0.3, TOL.fd_step_linear)])
def test_render_gradient_through_normalmap(llvm, name, value, step):
    """d(mean image)/d parameter of blinnphong nested in normalmap: prb's AD == central FD.

    The FD renders use the seed of AD's differential phase (``seed_grad``), so both see the
    same samples and agree to TOL.fd_gradient rather than to Monte Carlo noise.
    """
    import drjit as dr
    import mitsuba as mi

    d = _scene_dict(mi, _wrapped(mi, _normal_map(), _INNER))
    d["integrator"] = {"type": "prb"}
    scene = mi.load_dict(d)
    params = mi.traverse(scene)
    key = f"shape.bsdf.nested_bsdf.{name}.value"

    def mean_image(v):
        params[key] = v
        params.update()
        return float(dr.mean(mi.render(scene, params, seed=7), axis=None).array[0])

    fd = (mean_image(value + step) - mean_image(value - step)) / (2 * step)
    params[key] = mi.Float(value)
    dr.enable_grad(params[key])
    params.update()
    dr.backward(dr.mean(mi.render(scene, params, seed=3, seed_grad=7), axis=None))
    ad = float(dr.grad(params[key])[0])
    assert fd != 0
    assert abs(ad - fd) <= TOL.fd_gradient * abs(fd), (ad, fd)


# ---------------------------------------------------------------------------------------
# bad properties and documentation
# ---------------------------------------------------------------------------------------
BAD = [
    ("exponent", -1.0, r"exponent=-1 is out of range; accepted: a finite float >= 0"),
    ("exponent", math.inf, r"exponent=inf is out of range"),
    ("diffuse_reflectance", 1.5,
     r"diffuse_reflectance=1\.5 is out of range; accepted: a value in \[0, 1\]"),
    ("specular_reflectance", -0.1, r"specular_reflectance=-0\.1 is out of range"),
    ("diffuse_reflectance", {"type": "rgb", "value": [0.2, 1.2, 0.3]},
     r"diffuse_reflectance=\[0\.2, 1\.2, 0\.3\] is out of range"),
]


@pytest.mark.parametrize("name, value, message", BAD, ids=[f"{b[0]}={b[1]}" for b in BAD])
def test_bad_properties_are_rejected(variant, name, value, message):
    """Out-of-range constants raise ValueError naming the property, the value and the range.

    Constructed directly the error is a ValueError; through mi.load_dict Mitsuba re-raises it
    as a RuntimeError whose message still carries the ValueError's text.
    """
    import mitsuba as mi

    from mi_normalmap.plugins import blinnphong

    d = {"type": "blinnphong", name: value}
    with pytest.raises(RuntimeError, match=message):
        mi.load_dict(d)
    props = mi.Properties("blinnphong")
    props[name] = value if not isinstance(value, dict) else mi.ScalarColor3f(value["value"])
    with pytest.raises(ValueError, match=message):
        blinnphong.plugin_class()(props)


def test_bad_property_in_xml_names_it(llvm, tmp_path):
    """From XML, nested in normalmap, the error still names the property and the value."""
    import mitsuba as mi

    path = tmp_path / "normals.exr"
    mi.Bitmap(_normal_map()).write(str(path))
    xml = _SCENE_XML.format(filename=path.as_posix()).replace(
        '<float name="exponent" value="40"/>', '<float name="exponent" value="-3"/>')
    with pytest.raises(RuntimeError, match=r"exponent=-3 is out of range"):
        mi.load_string(xml)


def test_unknown_property_is_rejected(llvm):
    """A misspelt parameter is an error that names it (Mitsuba's unreferenced-property check)."""
    import mitsuba as mi

    with pytest.raises(RuntimeError, match="exponnet"):
        mi.load_dict({"type": "blinnphong", "exponnet": 3.0})


def test_energy_gain_warns(llvm):
    """Constant kd + ks > 1 loads but warns that the surface may gain energy."""
    import mitsuba as mi

    with pytest.warns(RuntimeWarning, match=r"diffuse_reflectance \+ specular_reflectance = 1\.2"):
        mi.load_dict(_bsdf_dict(0.7, 0.5, 10.0))


def test_docstring_is_the_user_documentation(llvm, tmp_path):
    """The class docstring (== module docstring) has the formula, every parameter with its
    default, an XML and a dict example; both examples load (XML with stand-in textures)."""
    import ast
    import re

    import mitsuba as mi

    from mi_normalmap.plugins import blinnphong

    doc = blinnphong.plugin_class().__doc__
    assert doc == blinnphong.__doc__
    assert "f(wi, wo) = kd / pi + ks * (p + 8) / (8 pi) * max(0, cos_theta(h)) ** p" in doc
    for name, default in [("diffuse_reflectance", "0.5"), ("specular_reflectance", "0.04"),
                          ("exponent", "32")]:
        assert re.search(rf"``{name}``\s+\S+\s+{re.escape(default)}\s", doc), name
    example = re.search(r"\(``mi.load_dict``\)::\s*\n(.*?\n    \})", doc, re.S).group(1)
    assert mi.load_dict(ast.literal_eval(example.strip())) is not None
    xml = re.search(r"(<bsdf type=\"normalmap\">.*?\n    </bsdf>)", doc, re.S).group(1)
    texture = tmp_path / "texture.exr"
    mi.Bitmap(_normal_map()).write(str(texture))
    xml = re.sub(r'value="textures/[^"]+"', f'value="{texture.as_posix()}"', xml)
    xml = xml.replace('<bsdf type="normalmap">', '<bsdf version="3.0.0" type="normalmap">', 1)
    assert "nested_bsdf = BlinnPhong[" in str(mi.load_string(xml))


def test_parameter_update_compiles_no_kernel(llvm):
    """Re-rendering after changing each parameter through mi.traverse reuses every kernel."""
    import drjit as dr
    import mitsuba as mi

    scene = mi.load_dict(_scene_dict(mi, _wrapped(mi, _normal_map(), _INNER)))
    params = mi.traverse(scene)
    dr.eval(mi.render(scene, seed=1))
    for key in [k for k in params.keys() if k.startswith("shape.bsdf.nested_bsdf.")]:
        params[key] = params[key] * 0.9
        params.update()
        dr.kernel_history_clear()
        with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
            dr.eval(mi.render(scene, seed=2))
            dr.sync_thread()
            history = dr.kernel_history([dr.KernelType.JIT])
        assert history, "the render launched no kernel: nothing was measured"
        assert all(h["cache_hit"] for h in history), key

