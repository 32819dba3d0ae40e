"""Blinn-Phong shading math as pure Dr.Jit functions, wrapped by :mod:`.plugins.blinnphong`.

Conventions
-----------
* Every direction is a unit vector in the **local shading frame** (z = shading normal, the
  frame of ``si.sh_frame``; inside Mitsuba's ``normalmap`` that is the perturbed frame), given as
  the active variant's ``mi.Vector3f`` (one direction in ``scalar_*``, a batch of N in JIT
  variants). ``wi`` points towards the viewer, ``wo`` towards the light (Mitsuba's naming).
* Reflectances ``kd`` and ``ks`` are the variant's ``mi.Spectrum`` (``mi.Color3f`` in ``*_rgb``),
  linear, unitless, in [0, 1]. The exponent ``p`` is a ``mi.Float`` (or float), ``p >= 0``.
* The functions are evaluated in float32 (the variant's precision) and are finite for *every*
  input direction, including grazing ones and ``wi == -wo`` (where ``wi + wo = 0``); values,
  densities and their derivatives are exactly zero where the BSDF is undefined. Nothing here
  has state or side effects. The samplers build the *active* variant's ``mi.Vector3f``.

The model
---------
``h = normalize(wi + wo)`` and, when ``cos_theta(wi) > 0`` and ``cos_theta(wo) > 0``::

    f(wi, wo) = kd / pi + ks * (p + 8) / (8 pi) * max(0, cos_theta(h)) ** p

else ``f = 0``. ``(p + 8) / (8 pi)`` is the usual energy normalisation of the Blinn lobe.

Sampling (see :func:`sample_blinnphong`) is a two-lobe mixture: with probability
``1 - q`` a cosine-weighted hemisphere, with probability ``q`` the Blinn half-vector
distribution ``D(h) = (p + 1) / (2 pi) cos_theta(h) ** p`` (a density over the solid angle of
``h``), reflected about ``h``. The solid-angle density of ``wo`` is then
``D(h) / (4 dot(wo, h))`` and the mixture density is
``(1 - q) * cos_theta(wo) / pi + q * D(h) / (4 dot(wo, h))``. The lobe probability ``q`` is
``mean(ks) / (mean(kd) + mean(ks))`` (means over colour channels): the normalised Blinn lobe has
an albedo close to ``ks`` and the Lambertian lobe exactly ``kd``, so ``q`` is the share of
reflected energy carried by the specular lobe.
"""
from __future__ import annotations

import math

import drjit as dr

__all__ = [
    "half_vector_cos2",
    "blinn_lobe",
    "blinnphong_f",
    "blinnphong_eval",
    "blinn_half_vector_pdf",
    "specular_probability",
    "blinnphong_pdf",
    "blinnphong_eval_pdf",
    "sample_blinn_half_vector",
    "sample_blinnphong_direction",
    "sample_blinnphong",
]

_INV_PI = 1.0 / math.pi
_INV_2PI = 0.5 / math.pi
_INV_8PI = 0.125 / math.pi


def _log1m(x):
    """``log(1 - x)`` for ``0 <= x < 1``, accurate to a few ulps *relative* also for tiny ``x``.

    ``u = 1 - x`` is rounded; its rounding error ``e = -x - (u - 1)`` is exact in floating point
    (Fast2Sum: ``|1| >= |x|``), and ``log(1 - x) = log(u + e) ~ log(u) + e / u``, where
    ``e / u`` may be replaced by ``e``: ``e`` is 0 for ``x >= 0.5`` (``1 - x`` is then exact)
    and otherwise ``u > 0.5``, so the replacement costs at most ``|e| x / u < 1.2e-7 |x|``.
    (Dr.Jit has no ``log1p``; this avoids the division of Goldberg's formulation.) Used in
    scalar variants; JIT variants use :func:`_log_unit`.
    """
    u = 1.0 - x
    return dr.log(u) - (x + (u - 1.0))


#: float32 bit pattern of sqrt(1/2): the mantissa reduction of :func:`_log_unit` maps its
#: argument to [sqrt(1/2), sqrt(2)).
_SQRT_HALF_BITS = 0x3F3504F3
_LN2 = math.log(2.0)
#: Cody-Waite split of ln 2 for :func:`_exp_nonpositive`: the high part has 12 significant
#: bits, so ``n * _LN2_HI`` is exact for ``|n| < 2^12``.
_LN2_HI = 0.693145751953125
_LN2_LO = _LN2 - _LN2_HI
_LOG2E = 1.0 / _LN2
_FLT_MIN = 2.0 ** -126


def _log_unit(u, x=None):
    """``log(u)`` for ``0 < u <= 1`` (JIT arrays), ~30 IR operations instead of ``dr.log``'s 68.

    ``u = m 2^e`` with ``m`` in ``[sqrt(1/2), sqrt(2))`` (``e`` from the float's bits; ``m`` is
    ``u`` times the power of two ``2^-e``, so AD sees ``dm/du = 2^-e``), then
    ``log(u) = e ln 2 + 2 atanh(t)``, ``t = (m - 1) / (m + 1)``, ``|t| <= 0.1716``, with the
    atanh series to ``t^9`` (truncation below 2e-9 relative). Where ``u = 1 - x`` was rounded,
    pass ``x``: for ``e = 0`` the numerator is then ``-x`` and the denominator ``2 - x``,
    exact to rounding, so ``log(1 - x)`` keeps a few ulps *relative* accuracy for tiny ``x``
    (as :func:`_log1m`). ``u`` below the smallest normal float is read as that float.
    No special values: the callers mask ``u = 0``.
    """
    Float = type(u)
    t, e = _reduce_unit(u, x, clamp=True)
    t2 = t * t
    series = dr.fma(t2, dr.fma(t2, dr.fma(t2, dr.fma(t2, 1.0 / 9.0, 1.0 / 7.0), 1.0 / 5.0),
                               1.0 / 3.0), 1.0)
    return dr.fma(Float(e), _LN2, 2.0 * t * series)


def _exp_nonpositive(y):
    """``exp(y)`` for ``y <= 0`` (JIT arrays), ~20 IR operations instead of ``dr.exp``'s 40.

    ``y = n ln 2 + r`` with ``n = round(y / ln 2)`` and ``r`` in ``[-0.347, 0.347]`` by
    Cody-Waite (two-part ``ln 2``: ``r`` is as accurate as ``y``), ``exp(r)`` by its Taylor
    polynomial of degree 7 (truncation below 6e-9 relative), times ``2^n`` built from bits
    (AD sees ``d/dy = exp(y)``). Results below the smallest normal float (``y < -87.3``) are 0.
    """
    Float = type(y)
    Int = dr.int32_array_t(Float)
    n = dr.detach(dr.round(y * _LOG2E))
    low = n < -126.0
    r = dr.fma(n, -_LN2_LO, dr.fma(n, -_LN2_HI, y))
    poly = dr.fma(r, dr.fma(r, dr.fma(r, dr.fma(r, dr.fma(r, dr.fma(r, dr.fma(
        r, 1.0 / 5040.0, 1.0 / 720.0), 1.0 / 120.0), 1.0 / 24.0), 1.0 / 6.0), 0.5), 1.0), 1.0)
    k = Int(dr.select(low, 0.0, n))
    scale = dr.reinterpret_array(Float, (k + 127) << 23)  # 2^n, exact
    return dr.select(low, 0.0, poly * scale)


#: ``P(t^2) ~ (2 / ln 2) atanh(t) / t`` on ``|t| <= 3 - 2 sqrt(2)`` (the range of
#: :func:`_log2_unit`): a least-squares fit in float64 at Chebyshev nodes, coefficients rounded
#: to float32; relative error 1.3e-8 (the atanh series needs one more term for that).
_LOG2_P = (2.885390043258667, 0.9617988467216492, 0.5767150521278381, 0.4317205548286438)
#: ``2^r ~ 1 + r Q(r)`` on ``|r| <= 1/2`` (the range of :func:`_exp2_nonpositive`): fitted as
#: ``_LOG2_P``, relative error 1.6e-8 (Taylor needs degree 7 for that); exactly 1 at ``r = 0``.
_EXP2_Q = (0.6931471824645996, 0.24022647738456726, 0.05550329014658928, 0.009618373587727547,
           0.0013399848248809576, 0.00015370704932138324)


def _horner(x, coefficients):
    """``c0 + c1 x + c2 x^2 + ...`` by Horner's rule (fused multiply-adds)."""
    out = coefficients[-1]
    for c in reversed(coefficients[:-1]):
        out = dr.fma(x, out, c)
    return out


def _log2_unit(u, x=None, normal=False):
    """``log2(u)`` for ``0 < u <= 1`` (JIT arrays): :func:`_log_unit`'s reduction in base 2.

    ``u = m 2^e`` with ``m`` in ``[sqrt(1/2), sqrt(2))``, ``t = (m - 1) / (m + 1)`` and
    ``log2(u) = e + t P(t^2)`` (``P``: :data:`_LOG2_P`, the ``ln 2`` folded in), one
    multiply-add for ``e`` instead of two multiplies and a multiply-add. ``x`` as in
    :func:`_log_unit` (``u = 1 - x`` rounded: a few ulps relative accuracy for tiny ``x``).
    ``normal=True`` promises ``u >= 2^-126`` (e.g. ``u = 1 - x`` with float ``x < 1``, which is
    at least ``2^-24``) and skips the clamp. No special values: the callers mask ``u = 0``.
    """
    t, e = _reduce_unit(u, x, clamp=not normal)
    return dr.fma(t, _horner(t * t, _LOG2_P), type(u)(e))


def _reduce_unit(u, x, clamp):
    """``(t, e)`` of ``u = m 2^e``, ``m`` in ``[sqrt(1/2), sqrt(2))``, ``t = (m - 1) / (m + 1)``
    (``e`` an int32 array): the reduction :func:`_log_unit` and :func:`_log2_unit` share, with
    their ``x`` (``u = 1 - x`` rounded) and, with ``clamp``, ``u`` read as at least the smallest
    normal float."""
    Float = type(u)
    Int = dr.int32_array_t(Float)
    if clamp:
        u = dr.maximum(u, _FLT_MIN)
    bits = dr.reinterpret_array(Int, dr.detach(u))
    e = (bits - _SQRT_HALF_BITS) >> 23
    scale = dr.reinterpret_array(Float, (127 - e) << 23)  # 2^-e, exact
    m = u * scale
    if x is None:
        num, den = m - 1.0, m + 1.0
    else:
        near = e == 0
        num = dr.select(near, -x, m - 1.0)
        den = dr.select(near, 2.0 - x, m + 1.0)
    return num / den, e


def _exp2_nonpositive(y):
    """``2^y`` for ``y <= 0`` (JIT arrays): ``y = n + r``, ``n = round(y)`` (``r = y - n`` is
    exact, ``|r| <= 1/2``), ``2^r = 1 + r Q(r)`` (:data:`_EXP2_Q`, degree 6), times ``2^n``
    from bits; no Cody-Waite split and no ``1 / ln 2`` multiply, unlike
    :func:`_exp_nonpositive`. Exactly 1 at ``y = 0``; 0 below ``2^-126`` (``y < -126.5``).
    AD sees the polynomial's derivative (``2^y ln 2`` to float precision)."""
    Float = type(y)
    Int = dr.int32_array_t(Float)
    n = dr.detach(dr.round(y))
    low = n < -126.0
    r = y - n
    poly = dr.fma(r, _horner(r, _EXP2_Q), 1.0)
    k = Int(dr.select(low, 0.0, n))
    scale = dr.reinterpret_array(Float, (k + 127) << 23)  # 2^n, exact
    return dr.select(low, 0.0, poly * scale)


def _upper_hemisphere(wi, wo):
    """Mask: both directions strictly above the local horizon (``cos_theta > 0``)."""
    return (wi.z > 0.0) & (wo.z > 0.0)


def half_vector_cos2(wi, wo):
    """``sin^2`` and ``cos^2`` of the half vector's polar angle, ``h = normalize(wi + wo)``.

    Args:
        wi, wo: ``mi.Vector3f``, local frame, unit length.

    Returns:
        ``(sin2, cos2, valid)``: ``mi.Float`` each in [0, 1] and a ``mi.Bool`` that is false
        where ``wi + wo`` is (numerically) zero, where both are returned as 0.

    ``sin2`` is computed from the tangential components, so it is accurate to a few ulps
    *relative* even when ``h`` is within a hair of the normal; :func:`blinn_lobe` raises the
    cosine to high powers through it.
    """
    s = wi + wo
    tangential = s.x * s.x + s.y * s.y
    length2 = tangential + s.z * s.z
    valid = length2 > 0.0
    inv = 1.0 / dr.select(valid, length2, 1.0)
    sin2 = dr.select(valid, dr.minimum(tangential * inv, 1.0), 0.0)
    cos2 = dr.select(valid, dr.minimum(s.z * s.z * inv, 1.0), 0.0)
    return sin2, cos2, valid


def _cos_power(sin2, cos2, valid, p):
    """``cos_theta(h) ** p`` from :func:`half_vector_cos2`'s output, as ``exp(p/2 log(1 - sin2))``.

    Exactly 1 for ``p = 0`` (also at ``cos = 0``), exactly 0 where ``cos2 = 0`` and ``p > 0``;
    never NaN, and its derivative w.r.t. ``p`` is finite everywhere.
    """
    # sin2 == 1 (to rounding) means cos2 ~ 0: treat as 0 so that log(0) never reaches AD.
    return _cos_power_sin2(sin2, valid & (cos2 > 0.0) & (sin2 < 1.0), p)


def _cos_power_sin2(sin2, positive, p):
    """``(1 - sin2) ** (p / 2)`` where ``positive`` (which must imply ``sin2 < 1``), else 1 for
    ``p = 0`` and 0 for ``p > 0``. JIT variants: ``2^((p / 2) log2(1 - sin2))`` by
    :func:`_log2_unit` and :func:`_exp2_nonpositive` (the same accuracy as ``dr.log`` /
    ``dr.exp`` here, fewer operations); scalar variants: ``dr.exp`` of :func:`_log1m`."""
    x = dr.select(positive, sin2, 0.0)
    if dr.is_jit_v(x):
        # x < 1 (a float), so 1 - x >= 2^-24 is a normal float.
        value = _exp2_nonpositive((0.5 * p) * _log2_unit(1.0 - x, x, normal=True))
    else:
        value = dr.exp(0.5 * p * _log1m(x))
    return dr.select(positive, value, dr.select(p == 0.0, 1.0, 0.0))


def blinn_lobe(wi, wo, p):
    """The normalised Blinn lobe ``(p + 8) / (8 pi) * max(0, cos_theta(h)) ** p`` (``mi.Float``).

    Args:
        wi, wo: ``mi.Vector3f``, local frame, unit length.
        p: exponent (``mi.Float`` or float), ``p >= 0``.

    Not masked by the horizon (:func:`blinnphong_f` does that). For a half vector below the
    horizon (``h.z <= 0``) the lobe is 0.
    """
    sin2, cos2, valid = half_vector_cos2(wi, wo)
    below = (wi + wo).z <= 0.0
    lobe = (p + 8.0) * _INV_8PI * _cos_power(sin2, cos2, valid, p)
    return dr.select(below, 0.0, lobe)


def blinnphong_f(wi, wo, kd, ks, p, diffuse=True, specular=True):
    """The Blinn-Phong BRDF ``f(wi, wo)`` (without the cosine factor).

    Args:
        wi, wo: ``mi.Vector3f``, local frame, unit length.
        kd, ks: ``mi.Spectrum`` diffuse and specular reflectance (linear).
        p: exponent (``mi.Float`` or float), ``p >= 0``.
        diffuse, specular: Python bools; a disabled lobe contributes 0 (Mitsuba's
            ``BSDFContext`` component selection).

    Returns:
        ``mi.Spectrum``, 1/sr; 0 unless both directions are above the horizon.
    """
    if diffuse and specular:
        value = kd * _INV_PI + ks * blinn_lobe(wi, wo, p)
    elif diffuse:
        value = kd * _INV_PI
    elif specular:
        value = ks * blinn_lobe(wi, wo, p)
    else:
        value = kd * 0.0
    return dr.select(_upper_hemisphere(wi, wo), value, 0.0)


def blinnphong_eval(wi, wo, kd, ks, p, diffuse=True, specular=True):
    """What Mitsuba's ``BSDF.eval`` returns: ``f(wi, wo) * cos_theta(wo)`` (``mi.Spectrum``).

    Arguments as :func:`blinnphong_f`.
    """
    f = blinnphong_f(wi, wo, kd, ks, p, diffuse, specular)
    return f * dr.maximum(wo.z, 0.0)


def blinn_half_vector_pdf(h, p):
    """Density ``D(h) = (p + 1) / (2 pi) * cos_theta(h) ** p`` of the Blinn half-vector warp.

    Args:
        h: ``mi.Vector3f``, local frame, unit length.
        p: exponent, ``p >= 0``.

    Returns:
        ``mi.Float``, per steradian of ``h`` (integrates to 1 over the upper hemisphere);
        0 for ``h.z <= 0``.
    """
    up = h.z > 0.0
    return _blinn_d(h.x * h.x + h.y * h.y, h.z * h.z, up, p)


def _blinn_d(sin2, cos2, valid, p):
    """``D(h)`` from :func:`half_vector_cos2`'s output (0 where not ``valid``)."""
    return dr.select(valid, (p + 1.0) * _INV_2PI * _cos_power(sin2, cos2, valid, p), 0.0)


def specular_probability(kd, ks, diffuse=True, specular=True):
    """Probability ``q`` of sampling the Blinn lobe: ``mean(ks) / (mean(kd) + mean(ks))``.

    Args:
        kd, ks: ``mi.Spectrum`` reflectances (means are taken over colour channels).
        diffuse, specular: Python bools; with one lobe disabled ``q`` is 0 or 1.

    Returns:
        ``mi.Float`` in [0, 1]; 0.5 where both means are zero (the BSDF is then black).
    """
    if not specular:
        return dr.mean(kd, axis=0) * 0.0
    if not diffuse:
        return dr.mean(ks, axis=0) * 0.0 + 1.0
    # The means' common 1 / channels cancels in the ratio: sums.
    kd_sum = dr.maximum(dr.sum(kd, axis=0), 0.0)
    ks_sum = dr.maximum(dr.sum(ks, axis=0), 0.0)
    total = kd_sum + ks_sum
    return dr.select(total > 0.0, ks_sum / dr.select(total > 0.0, total, 1.0), 0.5)


#: ``dot(wo, h)`` at or below this gives the Blinn lobe no density: the half-vector Jacobian
#: ``1 / (4 dot(wo, h))`` overflows float32 for a denormal ``dot(wo, h)`` (``wi.z = 7e-43`` and
#: ``wo`` nearly ``-wi``, found by hypothesis: the pdf was inf). Such ``wo`` have measure ~0; at
#: the bound ``D(h) / (4 * 2^-60) < 1e24`` even at ``p = 1e4``, far from float32's 3.4e38.
_MIN_WO_DOT_H = 2.0 ** -60


def blinnphong_pdf(wi, wo, p, q):
    """Solid-angle density of :func:`sample_blinnphong` choosing ``wo``.

    Args:
        wi, wo: ``mi.Vector3f``, local frame, unit length.
        p: exponent, ``p >= 0``.
        q: probability of the Blinn lobe (:func:`specular_probability`).

    Returns:
        ``mi.Float``, per steradian of ``wo``; 0 unless both directions are above the horizon.
    """
    valid = _upper_hemisphere(wi, wo)
    sin2, cos2, h_ok = half_vector_cos2(wi, wo)
    s = wi + wo
    inv_len = dr.rsqrt(dr.select(h_ok, dr.squared_norm(s), 1.0))
    wo_dot_h = dr.dot(wo, s) * inv_len
    d_h = _blinn_d(sin2, cos2, h_ok, p)
    usable = wo_dot_h > _MIN_WO_DOT_H
    jacobian = 0.25 / dr.select(usable, wo_dot_h, 1.0)
    specular = dr.select(h_ok & usable, d_h * jacobian, 0.0)
    diffuse = dr.maximum(wo.z, 0.0) * _INV_PI
    return dr.select(valid, (1.0 - q) * diffuse + q * specular, 0.0)


def blinnphong_eval_pdf(wi, wo, kd, ks, p, q, diffuse=True, specular=True, active=None):
    """:func:`blinnphong_eval` and :func:`blinnphong_pdf` in one pass: ``(value, pdf)``.

    The same values as the two functions (tested to float precision), with the work they
    share done once and the guards that the horizon mask makes redundant left out: where both
    directions are above the horizon, ``wi + wo`` has a positive ``z``, so the half vector
    exists and lies above the horizon; its length is taken once (``rsqrt``) and ``cos^p``
    is evaluated once for the lobe and for ``D(h)``. A JIT kernel that uses only one output
    keeps only its share of the work (dead code is removed), so ``eval`` and ``pdf`` alone
    call this too.

    Args:
        wi, wo, kd, ks, p, diffuse, specular: as :func:`blinnphong_f`.
        q: probability of the Blinn lobe (:func:`specular_probability`).
        active: optional ``mi.Bool``; lanes where it is false get 0 in both outputs (one
            mask with the horizon test instead of a second select in the caller).

    Returns:
        ``(mi.Spectrum, mi.Float)``: ``f(wi, wo) cos_theta(wo)`` and the solid-angle density of
        :func:`sample_blinnphong` choosing ``wo``; both 0 unless both directions are above the
        horizon (and ``active``).
    """
    up = _upper_hemisphere(wi, wo)
    if active is not None:
        up = up & active
    s = wi + wo
    tangential = dr.fma(s.x, s.x, s.y * s.y)
    length2 = dr.fma(s.z, s.z, tangential)
    inv_len = dr.rsqrt(dr.select(up, length2, 1.0))
    sin2 = dr.minimum(tangential * (inv_len * inv_len), 1.0)
    # sin2 rounds to 1 only where cos2 is ~0 (below 1e-7): the power is 0 there (1 for p = 0).
    # Lanes outside `up` are finite here and masked below.
    cos_p = _cos_power_sin2(sin2, sin2 < 1.0, p)
    cos_wo = wo.z  # > 0 wherever `up` holds (the only lanes kept)
    diffuse_cos = cos_wo * _INV_PI
    if diffuse and specular:
        value = dr.fma(ks, ((p + 8.0) * _INV_8PI) * (cos_p * cos_wo), kd * diffuse_cos)
    elif diffuse:
        value = kd * diffuse_cos
    elif specular:
        value = ks * (((p + 8.0) * _INV_8PI) * (cos_p * cos_wo))
    else:
        value = kd * 0.0
    value = dr.select(up, value, 0.0)
    wo_dot_h = dr.dot(wo, s) * inv_len
    usable = wo_dot_h > _MIN_WO_DOT_H
    # D(h) / (4 dot(wo, h)) with D(h) = (p + 1) / (2 pi) cos^p.
    lobe_pdf = dr.select(usable, (p + 1.0) * (0.125 * _INV_PI) * cos_p
                         / dr.select(usable, wo_dot_h, 1.0), 0.0)
    # (1 - q) diffuse + q lobe with one multiply-add (not d + q (lobe - d), which loses the
    # lobe's tail to cancellation where q = 1).
    pdf = dr.select(up, dr.fma(q, lobe_pdf, (1.0 - q) * diffuse_cos), 0.0)
    return value, pdf


def _polar_direction(cos_theta, phi_u):
    """Unit ``mi.Vector3f`` with the given ``cos_theta`` (in [0, 1]) and azimuth ``2 pi phi_u``."""
    import mitsuba as mi

    sin_theta = dr.safe_sqrt(1.0 - cos_theta * cos_theta)
    sin_phi, cos_phi = dr.sincos(2.0 * math.pi * phi_u)
    return mi.Vector3f(sin_theta * cos_phi, sin_theta * sin_phi, cos_theta)


def _blinn_cos_theta(ux, p):
    """``ux ** (1 / (p + 1))``: the polar cosine of the Blinn warp (0 for ``ux <= 0``)."""
    positive = ux > 0.0
    u = dr.select(positive, ux, 1.0)
    if dr.is_jit_v(u):
        value = _exp2_nonpositive(_log2_unit(dr.minimum(u, 1.0)) / (p + 1.0))
    else:
        value = dr.exp(dr.log(u) / (p + 1.0))
    return dr.select(positive, value, 0.0)


def sample_blinn_half_vector(u, p):
    """Sample ``h`` from ``D(h) = (p + 1) / (2 pi) cos_theta(h) ** p``.

    Args:
        u: ``mi.Point2f`` uniform in [0, 1)^2.
        p: exponent, ``p >= 0``.

    Returns:
        ``mi.Vector3f``, unit length, local frame, ``h.z >= 0``: ``cos_theta = u.x ** (1/(p+1))``,
        azimuth ``2 pi u.y``.
    """
    return _polar_direction(_blinn_cos_theta(u.x, p), u.y)


def sample_blinnphong_direction(wi, u1, u2, p, q):
    """The direction drawn by :func:`sample_blinnphong`, without its density.

    Returns:
        ``(wo, specular, valid)`` as :func:`sample_blinnphong` (``valid`` here does not yet
        include ``pdf > 0``).
    """
    specular = u1 < q
    cos_theta = dr.select(specular, _blinn_cos_theta(u2.x, p), dr.safe_sqrt(1.0 - u2.x))
    d = _polar_direction(cos_theta, u2.y)  # h (Blinn lobe) or wo itself (diffuse lobe)
    wi_dot_h = dr.dot(wi, d)
    wo = dr.select(specular, 2.0 * wi_dot_h * d - wi, d)
    # (u1 >= q) rather than ~specular: in scalar variants these are Python bools.
    valid = (wi.z > 0.0) & (wo.z > 0.0) & ((u1 >= q) | (wi_dot_h > 0.0))
    return wo, specular, valid


def sample_blinnphong(wi, u1, u2, p, q):
    """Sample ``wo`` from the two-lobe mixture described in the module docstring.

    Both lobes are polar warps sharing the azimuth ``2 pi u2.y``: the diffuse one has
    ``cos_theta(wo) = sqrt(1 - u2.x)`` (Malley's method: density ``cos_theta / pi``), the Blinn
    one ``cos_theta(h) = u2.x ** (1 / (p + 1))``, so one direction is built per sample.

    Args:
        wi: ``mi.Vector3f``, local frame, unit length, ``wi.z > 0`` for a useful sample.
        u1: ``mi.Float`` uniform in [0, 1): picks the Blinn lobe when ``u1 < q``.
        u2: ``mi.Point2f`` uniform in [0, 1)^2: the direction within the chosen lobe.
        p: exponent, ``p >= 0``.
        q: probability of the Blinn lobe (:func:`specular_probability`).

    Returns:
        ``(wo, pdf, specular, valid)``: ``wo`` (``mi.Vector3f``, local frame), its mixture density
        :func:`blinnphong_pdf` (per steradian), ``specular`` (``mi.Bool``, the Blinn lobe was
        chosen) and ``valid`` (``mi.Bool``): false where ``wi`` or the reflected ``wo`` is at or
        below the horizon, or ``dot(wi, h) <= 0``; ``pdf`` is 0 there.
    """
    wo, specular, valid = sample_blinnphong_direction(wi, u1, u2, p, q)
    pdf = dr.select(valid, blinnphong_pdf(wi, wo, p, q), 0.0)
    return wo, pdf, specular, valid & (pdf > 0.0)
