"""The teaching-aid BSDF ``worldspacenormalmap`` (the chapter's mistake) does what it documents.

``eval`` is the documented formula (texel taken as a world-space normal, the nested BSDF in
that frame, the same-side mask) against a float64 numpy restatement, in scalar and LLVM;
``sample``'s weight is ``eval / pdf``; a zero texel gives 0, never NaN; its parameters are
exposed; bad properties are refused.
"""
from __future__ import annotations

import numpy as np
import pytest

from tests.support import TOL

KD = 0.5


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def cases(n=24, seed=7):
    """``n`` (texel, shading frame columns s t n, dp_du, wi_local, wo_local) float32 cases
    (``wo`` below the horizon in 10 %)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        q = q * np.sign(np.diag(r))
        q[:, 2] = np.cross(q[:, 0], q[:, 1])                     # right-handed s, t, n
        # every other texel a world vector near the shading normal (a lit case), else anything
        near = unit(q[:, 2] + 0.6 * rng.normal(size=3)) * 0.5 + 0.5
        texel = near if k % 2 == 0 else rng.uniform(0.0, 1.0, 3)
        dp_du = q[:, 0] * rng.uniform(0.5, 2.0) + 0.3 * q[:, 2] * rng.normal()
        wi, wo = unit(rng.normal(size=3)), unit(rng.normal(size=3))
        wi[2], wo[2] = abs(wi[2]), abs(wo[2]) * (1 if rng.random() < 0.9 else -1)
        out.append(tuple(np.float32(x) for x in (texel, q, dp_du, wi, wo)))
    return out


def expected(texel, frame, dp_du, wi, wo):
    """float64: ``kd / pi * max(0, n'.wo_w)`` if ``n'.wi_w > 0``, ``n'.wo_w > 0`` and ``wo``
    above the geometric shading frame; ``n' = normalize(2 texel - 1)`` in *world* space."""
    texel, frame, wi, wo = (np.asarray(x, np.float64) for x in (texel, frame, wi, wo))
    n = unit(2.0 * texel - 1.0)
    wi_w, wo_w = frame @ wi, frame @ wo
    ok = (n @ wi_w > 0) and (n @ wo_w > 0) and (wo[2] > 0)
    return KD / np.pi * (n @ wo_w) if ok else 0.0


def bsdf_and_si(mi, texel, frame, dp_du, wi):
    import drjit as dr

    bsdf = mi.load_dict({"type": "worldspacenormalmap",
                         "normalmap": {"type": "bitmap", "raw": True, "filter_type": "nearest",
                                       "bitmap": mi.Bitmap(np.tile(texel, (1, 1, 1)))},
                         "bsdf": {"type": "diffuse", "reflectance": KD}})
    si = dr.zeros(mi.SurfaceInteraction3f)
    si.sh_frame = mi.Frame3f(*(vec(mi, frame[:, k]) for k in range(3)))
    si.n = si.sh_frame.n
    si.dp_du = vec(mi, dp_du)
    si.uv = mi.Point2f(0.5, 0.5)
    si.wi = vec(mi, wi)
    return bsdf, si


def vec(mi, v):
    return mi.Vector3f(*(float(x) for x in v))


def test_eval_is_the_documented_mistake(variant):
    """eval (and eval_pdf's value) equal the float64 restatement of the documented math."""
    import mitsuba as mi

    for texel, frame, dp_du, wi, wo in cases():
        bsdf, si = bsdf_and_si(mi, texel, frame, dp_du, wi)
        ctx = mi.BSDFContext()
        value = np.array(bsdf.eval(ctx, si, vec(mi, wo))).ravel()
        pair = np.array(bsdf.eval_pdf(ctx, si, vec(mi, wo))[0]).ravel()
        want = expected(texel, frame, dp_du, wi, wo)
        np.testing.assert_allclose(value, want, atol=TOL.f32_pipeline)
        np.testing.assert_allclose(pair, value, atol=TOL.f32)


def test_sample_weight_is_eval_over_pdf(variant):
    """A sampled direction's weight is eval / pdf of that direction (and 0 where eval is)."""
    import mitsuba as mi

    rng = np.random.default_rng(3)
    for texel, frame, dp_du, wi, _ in cases(12):
        bsdf, si = bsdf_and_si(mi, texel, frame, dp_du, wi)
        ctx = mi.BSDFContext()
        for _ in range(4):
            u1, u2, u3 = (float(x) for x in rng.random(3))
            bs, weight = bsdf.sample(ctx, si, u1, mi.Point2f(u2, u3))
            weight = np.array(weight).ravel()
            value = np.array(bsdf.eval(ctx, si, bs.wo)).ravel()
            pdf = float(np.array(bs.pdf).ravel()[0])
            if pdf > 0:
                np.testing.assert_allclose(weight * pdf, value, rtol=TOL.sample_weight,
                                           atol=TOL.f32)
            else:
                assert not weight.any()


def test_zero_texel_is_black_not_nan(variant):
    """rgb = (0.5, 0.5, 0.5) has no direction: eval, pdf and the sample weight are 0."""
    import mitsuba as mi

    _, frame, dp_du, wi, wo = cases(1)[0]
    bsdf, si = bsdf_and_si(mi, np.full(3, 0.5, np.float32), frame, dp_du, np.abs(wi))
    ctx = mi.BSDFContext()
    outputs = [bsdf.eval(ctx, si, vec(mi, np.abs(wo))), bsdf.pdf(ctx, si, vec(mi, wo)),
               bsdf.sample(ctx, si, 0.3, mi.Point2f(0.4, 0.6))[1]]
    for out in outputs:
        assert np.array_equal(np.array(out).ravel(), np.zeros_like(np.array(out).ravel()))


def test_parameters_are_exposed(scalar):
    """mi.traverse shows the normal map's texels and the nested BSDF's parameters."""
    import mitsuba as mi

    bsdf, _ = bsdf_and_si(mi, *cases(1)[0][:4])
    keys = set(mi.traverse(bsdf).keys())
    assert {"normalmap.data", "nested_bsdf.reflectance.value"} <= keys


@pytest.mark.parametrize("props,match", [
    ({"bsdf": {"type": "diffuse"}}, "'normalmap' is required"),
    ({"normalmap": {"type": "bitmap", "raw": True, "bitmap": None}}, "nested bsdf"),
])
def test_bad_properties_are_refused(scalar, props, match):
    """A missing normal map or nested BSDF is refused with a message naming it."""
    import mitsuba as mi

    if "normalmap" in props:
        props = {"normalmap": {"type": "bitmap", "raw": True,
                               "bitmap": mi.Bitmap(np.full((1, 1, 3), 0.5, np.float32))}}
    with pytest.raises(RuntimeError, match=match):
        mi.load_dict({"type": "worldspacenormalmap", **props})
