"""Analytic (numpy) references for what Mitsuba renders with our plugins.

All arrays are float64 numpy unless stated; vectors are in the last axis.

The Blinn-Phong BSDF
--------------------
In the *local shading frame* (z = shading normal), for unit directions ``wi`` (towards the
viewer) and ``wo`` (towards the light)::

    h = normalize(wi + wo)
    f(wi, wo) = kd / pi + ks * (p + 8) / (8 pi) * max(0, cos_theta(h)) ** p

and ``f = 0`` unless ``cos_theta(wi) > 0`` and ``cos_theta(wo) > 0``. Mitsuba's
``BSDF.eval`` returns ``f * cos_theta(wo)``; so does :func:`blinnphong_eval`.
"""
from __future__ import annotations

import numpy as np

__all__ = ["blinnphong_f", "blinnphong_eval"]


def blinnphong_f(wi, wo, kd, ks, exponent):
    """Blinn-Phong BRDF value ``f(wi, wo)`` (without the cosine), local frame.

    Args:
        wi, wo: (..., 3) unit vectors in the local shading frame (z = normal).
        kd, ks: diffuse / specular reflectance, scalar or (..., C) broadcastable.
        exponent: Blinn exponent ``p >= 0``, scalar or (...,).

    Returns:
        (..., C) (or (...,) for scalar reflectances) float64; zero below either horizon.
    """
    wi = np.asarray(wi, dtype=np.float64)
    wo = np.asarray(wo, dtype=np.float64)
    p = np.asarray(exponent, dtype=np.float64)
    h = wi + wo
    h = h / np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-300)
    cos_h = np.maximum(h[..., 2], 0.0)
    valid = (wi[..., 2] > 0) & (wo[..., 2] > 0)
    spec_lobe = (p + 8.0) / (8.0 * np.pi) * cos_h ** p
    kd = np.asarray(kd, dtype=np.float64)
    ks = np.asarray(ks, dtype=np.float64)
    if kd.ndim or ks.ndim:
        f = kd / np.pi + ks * spec_lobe[..., None]
        return np.where(valid[..., None], f, 0.0)
    return np.where(valid, kd / np.pi + ks * spec_lobe, 0.0)


def blinnphong_eval(wi, wo, kd, ks, exponent):
    """What Mitsuba's ``eval`` returns: ``f(wi, wo) * cos_theta(wo)`` (local frame)."""
    f = blinnphong_f(wi, wo, kd, ks, exponent)
    cos_o = np.asarray(wo, dtype=np.float64)[..., 2]
    return f * (cos_o[..., None] if f.ndim > cos_o.ndim else cos_o)
