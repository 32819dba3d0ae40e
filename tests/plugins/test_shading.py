"""The Blinn-Phong math of the JIT path (mi_normalmap.plugins.shading) against float64.

Proved here: the range-reduced ``log`` and ``exp`` kernels that ``cos^p`` and the Blinn warp
use in JIT variants match float64 over their whole domain, derivatives included (forward AD);
the fused evaluation that ``eval``, ``pdf``, ``eval_pdf`` and ``sample`` share gives the
float64 value and density (the plugin-level properties are in ``test_blinnphong.py``).
"""
from __future__ import annotations

import numpy as np
import pytest
from tests.plugins.test_blinnphong import MATERIALS, assert_matches_reference, direction_pairs
from tests.support import TOL


def test_log_and_exp_kernels_match_float64(llvm):
    """``_log_unit`` (plain and the ``log(1 - x)`` form), ``_exp_nonpositive``: within
    TOL.f32 relative of float64 over their whole domain (log-spaced sweeps down to 1e-30 /
    1e-12, exp down to its underflow), exact at 0, 0 below the smallest normal float, and
    forward-AD derivatives ``1 / u``, ``-1 / (1 - x)``, ``exp(y)`` within TOL.f32 relative."""
    import drjit as dr
    import mitsuba as mi

    from mi_normalmap.plugins import shading

    u = np.geomspace(1e-30, 1.0, 20001).astype(np.float32)
    du = mi.Float(u)
    dr.enable_grad(du)
    got = shading._log_unit(du)
    dr.forward(du)
    u64 = u.astype(np.float64)
    keep = u < 1
    np.testing.assert_allclose(np.array(got)[keep], np.log(u64[keep]), rtol=TOL.f32)
    assert np.array(got)[-1] == 0.0
    np.testing.assert_allclose(np.array(dr.grad(got)), 1.0 / u64, rtol=TOL.f32)

    x = np.concatenate([np.geomspace(1e-12, 0.999, 20001), [0.0]]).astype(np.float32)
    dx = mi.Float(x)
    dr.enable_grad(dx)
    got = shading._log_unit(1.0 - dx, dx)
    dr.forward(dx)
    x64 = x.astype(np.float64)
    np.testing.assert_allclose(np.array(got)[:-1], np.log1p(-x64[:-1]), rtol=TOL.f32)
    assert np.array(got)[-1] == 0.0
    np.testing.assert_allclose(np.array(dr.grad(got)), -1.0 / (1.0 - x64), rtol=TOL.f32)

    y = np.concatenate([-np.geomspace(1e-9, 87.3, 20001), [0.0, -87.5, -1e4, -1e30]])
    y = y.astype(np.float32)
    dy = mi.Float(y)
    dr.enable_grad(dy)
    got = shading._exp_nonpositive(dy)
    dr.forward(dy)
    want = np.exp(y.astype(np.float64))
    normal = want >= 2.0 ** -126
    np.testing.assert_allclose(np.array(got)[normal], want[normal], rtol=TOL.f32)
    np.testing.assert_allclose(np.array(dr.grad(got))[normal], want[normal], rtol=TOL.f32)
    assert np.array(got)[-4] == 1.0
    assert np.all(np.array(got)[-3:] == 0.0)


def reference_pdf(wi, wo, kd, ks, p):
    """The float64 mixture density of the module docstring, (n,): ``(1 - q) cos_theta(wo) / pi
    + q D(h) / (4 dot(wo, h))``, 0 unless both directions are above the horizon."""
    wi, wo = wi.astype(np.float64), wo.astype(np.float64)
    kd_m, ks_m = float(np.mean(kd)), float(np.mean(ks))
    q = ks_m / (kd_m + ks_m) if kd_m + ks_m > 0 else 0.5
    s = wi + wo
    length = np.linalg.norm(s, axis=1)
    h = s / np.where(length > 0, length, 1.0)[:, None]
    wo_dot_h = np.sum(wo * h, axis=1)
    d = (p + 1) / (2 * np.pi) * np.maximum(h[:, 2], 0.0) ** p
    lobe = np.where(wo_dot_h > 2.0 ** -60, d / (4 * np.where(wo_dot_h > 0, wo_dot_h, 1.0)), 0.0)
    up = (wi[:, 2] > 0) & (wo[:, 2] > 0)
    return np.where(up, (1 - q) * wo[:, 2] / np.pi + q * lobe, 0.0)


@pytest.mark.parametrize("material", MATERIALS)
def test_fused_eval_pdf_matches_the_references(llvm, material):
    """``shading.blinnphong_eval_pdf`` (what eval, pdf, eval_pdf and sample use) against the
    float64 formulas on the direction pairs of the formula test (grazing, horizon, ``wo = -wi``
    included): the value as :func:`assert_matches_reference`; the density within
    TOL.blinnphong_eval relative (for ``kd = 0`` plus the TOL.blinnphong_tail floor of the far
    tail), exactly 0 where the reference is."""
    import mitsuba as mi

    from mi_normalmap.plugins import shading

    kd, ks, p = MATERIALS[material]
    kd3 = mi.Color3f(*[float(c) for c in np.broadcast_to(kd, 3)])
    ks3 = mi.Color3f(*[float(c) for c in np.broadcast_to(ks, 3)])
    wi, wo = direction_pairs(10_000, seed=11)
    q = shading.specular_probability(kd3, ks3)
    value, pdf = shading.blinnphong_eval_pdf(mi.Vector3f(wi.T), mi.Vector3f(wo.T), kd3, ks3,
                                             mi.Float(p), q)
    assert_matches_reference(np.array(value, dtype=np.float64).T, wi, wo, kd, ks, p)
    want = reference_pdf(wi, wo, np.broadcast_to(kd, 3), np.broadcast_to(ks, 3), p)
    got = np.array(pdf, dtype=np.float64)
    assert np.all(got[want == 0] == 0)
    peak = (p + 1) / (8 * np.pi)
    atol = TOL.blinnphong_tail * peak if np.max(kd) == 0 else 0.0
    np.testing.assert_allclose(got, want, rtol=TOL.blinnphong_eval, atol=atol)
