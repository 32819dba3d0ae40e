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
    "sample_blinn_half_vector",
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
    (Dr.Jit has no ``log1p``; this avoids the division of Goldberg's formulation.)
    """
    u = 1.0 - x
    return dr.log(u) - (x + (u - 1.0))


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
    positive = valid & (cos2 > 0.0) & (sin2 < 1.0)
    log_cos2 = _log1m(dr.select(positive, sin2, 0.0))
    value = dr.exp(0.5 * p * log_cos2)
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
    kd_mean = dr.maximum(dr.mean(kd, axis=0), 0.0)
    ks_mean = dr.maximum(dr.mean(ks, axis=0), 0.0)
    total = kd_mean + ks_mean
    return dr.select(total > 0.0, ks_mean / dr.select(total > 0.0, total, 1.0), 0.5)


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


def _polar_direction(cos_theta, phi_u):
    """Unit ``mi.Vector3f`` with the given ``cos_theta`` (in [0, 1]) and azimuth ``2 pi phi_u``."""
    import mitsuba as mi

    sin_theta = dr.safe_sqrt(1.0 - cos_theta * cos_theta)
    sin_phi, cos_phi = dr.sincos(2.0 * math.pi * phi_u)
    return mi.Vector3f(sin_theta * cos_phi, sin_theta * sin_phi, cos_theta)


def _blinn_cos_theta(ux, p):
    """``ux ** (1 / (p + 1))``: the polar cosine of the Blinn warp (0 for ``ux <= 0``)."""
    positive = ux > 0.0
    return dr.select(positive, dr.exp(dr.log(dr.select(positive, ux, 1.0)) / (p + 1.0)), 0.0)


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
    specular = u1 < q
    cos_theta = dr.select(specular, _blinn_cos_theta(u2.x, p), dr.safe_sqrt(1.0 - u2.x))
    d = _polar_direction(cos_theta, u2.y)  # h (Blinn lobe) or wo itself (diffuse lobe)
    wi_dot_h = dr.dot(wi, d)
    wo = dr.select(specular, 2.0 * wi_dot_h * d - wi, d)
    # (u1 >= q) rather than ~specular: in scalar variants these are Python bools.
    valid = (wi.z > 0.0) & (wo.z > 0.0) & ((u1 >= q) | (wi_dot_h > 0.0))
    pdf = dr.select(valid, blinnphong_pdf(wi, wo, p, q), 0.0)
    return wo, pdf, specular, valid & (pdf > 0.0)
