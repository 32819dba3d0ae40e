"""Blinn-Phong BSDF (XML type ``blinnphong``): a Lambertian base plus a normalised Blinn lobe.

The model
---------
In the local shading frame (z = shading normal; inside ``normalmap`` the perturbed one), with
``wi`` towards the viewer, ``wo`` towards the light and ``h = normalize(wi + wo)``::

    f(wi, wo) = kd / pi + ks * (p + 8) / (8 pi) * max(0, cos_theta(h)) ** p

when ``cos_theta(wi) > 0`` and ``cos_theta(wo) > 0``, and ``f = 0`` otherwise (the BSDF is
one-sided: front-side reflection only). As for every Mitsuba BSDF, ``eval`` returns
``f(wi, wo) * cos_theta(wo)``. ``kd``, ``ks`` and ``p`` are the three textures below evaluated
at the interaction; ``p`` is clamped to ``>= 0`` at evaluation.

Parameters
----------
========================  ================  =======  ========================================
Name                      Type              Default  Meaning
========================  ================  =======  ========================================
``diffuse_reflectance``   spectrum/texture  0.5      ``kd``: Lambertian albedo, in [0, 1]
``specular_reflectance``  spectrum/texture  0.04     ``ks``: Blinn lobe weight, in [0, 1]
``exponent``              float/texture     32       ``p``: Blinn exponent, ``>= 0``; a
                                                     texture is read with ``eval_1`` (one
                                                     channel, or the luminance of RGB)
========================  ================  =======  ========================================

Reflectances are linear (an sRGB bitmap is linearised by Mitsuba unless ``raw=true``).
Constant values are checked when the plugin is built: a reflectance outside [0, 1] or a negative
(or non-finite) exponent raises ``ValueError`` naming the property, the value and the accepted
range (through ``mi.load_dict``/``mi.load_file`` Mitsuba re-raises it as a ``RuntimeError`` whose
message ends with that ``ValueError`` line). Constant ``kd + ks > 1`` in a channel gives a
``RuntimeWarning`` (the surface may reflect more light than it receives). Textures are not
range-checked.

Sampling
--------
A mixture of a cosine-weighted hemisphere (probability ``1 - q``) and the Blinn half-vector
distribution ``D(h) = (p + 1) / (2 pi) cos_theta(h) ** p`` reflected about ``h`` (probability
``q``; density of ``wo`` is ``D(h) / (4 dot(wo, h))``), with
``q = mean(ks) / (mean(kd) + mean(ks))`` at the interaction (the share of the reflected energy
carried by the Blinn lobe). ``sample`` returns ``eval / pdf`` as its weight, with ``pdf`` the
full mixture density. Components: 0 = diffuse reflection, 1 = glossy reflection; a
``BSDFContext`` that disables one removes it from ``eval``, ``pdf`` and ``sample``.

Parameters exposed by ``mi.traverse`` (all differentiable): ``diffuse_reflectance.*``,
``specular_reflectance.*`` and ``exponent.*`` (e.g. ``exponent.value`` for a constant,
``diffuse_reflectance.data`` for a bitmap). Nothing is derived from them at load time, so
an update through ``mi.traverse`` takes effect without recompiling any kernel.

Examples
--------
XML, inside Mitsuba's ``normalmap`` (register the plugin first with
``mi_normalmap.register()``)::

    <bsdf type="normalmap">
        <texture name="normalmap" type="bitmap">
            <string name="filename" value="textures/brick_normal_directx.png"/>
            <boolean name="raw" value="true"/>
        </texture>
        <bsdf type="blinnphong">
            <texture name="diffuse_reflectance" type="bitmap">
                <string name="filename" value="textures/brick_diffuse.png"/>
            </texture>
            <float name="specular_reflectance" value="0.1"/>
            <float name="exponent" value="64"/>
        </bsdf>
    </bsdf>

Python dictionary (``mi.load_dict``)::

    {
        "type": "blinnphong",
        "diffuse_reflectance": {"type": "rgb", "value": [0.6, 0.3, 0.2]},
        "specular_reflectance": 0.1,
        "exponent": 64.0,
    }

The math lives in :mod:`mi_normalmap.plugins.shading`; this class only reads properties, evaluates
textures and calls it. Tested in ``scalar_rgb`` and ``llvm_ad_rgb``; written for any variant
(``cuda_*``, ``*_mono``, ``*_spectral`` load and render it too).
"""
from __future__ import annotations

import math
import warnings

from . import shading
from ._variant_class import per_variant

__all__ = ["plugin_class", "XML_TYPE"]

#: The plugin's XML type (``<bsdf type="blinnphong">``).
XML_TYPE = "blinnphong"

_DOC = __doc__

#: property name -> (default, lower bound, upper bound or None, accepted range in words)
_PROPERTIES = {
    "diffuse_reflectance": (0.5, 0.0, 1.0, "a value in [0, 1]"),
    "specular_reflectance": (0.04, 0.0, 1.0, "a value in [0, 1]"),
    "exponent": (32.0, 0.0, None, "a finite float >= 0"),
}


def _constant_values(mi, props, name: str) -> list[float] | None:
    """The channel values of a constant (float or colour) property, ``None`` if absent/textured."""
    if name not in props:
        return None
    kind = props.type(name)
    if kind == mi.Properties.Type.Float:
        return [float(props.get(name))]
    if kind == mi.Properties.Type.Color:
        color = props.get(name)
        return [float(color[i]) for i in range(len(color))]
    return None


def _validate(mi, props) -> None:
    """Range-check the constant properties (see the module docstring); raise ``ValueError``."""
    constants = {}
    for name, (_, lower, upper, accepted) in _PROPERTIES.items():
        values = _constant_values(mi, props, name)
        if values is None:
            continue
        for v in values:
            if not (math.isfinite(v) and v >= lower and (upper is None or v <= upper)):
                shown = ", ".join(f"{x:.7g}" for x in values)  # float32: 7 digits
                shown = shown if len(values) == 1 else f"[{shown}]"
                raise ValueError(f"{XML_TYPE}: {name}={shown} is out of range; "
                                 f"accepted: {accepted}")
        constants[name] = values
    kd = constants.get("diffuse_reflectance")
    ks = constants.get("specular_reflectance")
    if kd is not None and ks is not None:
        n = max(len(kd), len(ks))
        total = [kd[i % len(kd)] + ks[i % len(ks)] for i in range(n)]
        if max(total) > 1.0:
            warnings.warn(f"{XML_TYPE}: diffuse_reflectance + specular_reflectance = "
                          f"{max(total):g} > 1; the surface may reflect more light than it "
                          f"receives", RuntimeWarning, stacklevel=3)


def _build(mi, dr):
    """Define the ``blinnphong`` class for the active variant (see :func:`per_variant`)."""

    class BlinnPhong(mi.BSDF):
        def __init__(self, props):
            super().__init__(props)
            _validate(mi, props)
            defaults = {name: spec[0] for name, spec in _PROPERTIES.items()}
            self.m_diffuse = props.get_texture("diffuse_reflectance",
                                               defaults["diffuse_reflectance"])
            self.m_specular = props.get_texture("specular_reflectance",
                                                defaults["specular_reflectance"])
            self.m_exponent = props.get_unbounded_texture("exponent", defaults["exponent"])
            diffuse = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide
            glossy = mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide
            self.m_components = [diffuse, glossy]
            self.m_flags = diffuse | glossy

        # -- helpers ---------------------------------------------------------------------
        @staticmethod
        def _lobes(ctx):
            """(diffuse enabled, glossy enabled) as Python bools, per the context's mask."""
            return (ctx.is_enabled(mi.BSDFFlags.DiffuseReflection, 0),
                    ctx.is_enabled(mi.BSDFFlags.GlossyReflection, 1))

        def _inputs(self, si, active):
            """``kd``, ``ks`` (``mi.Spectrum``) and ``p >= 0`` (``mi.Float``) at ``si``."""
            kd = self.m_diffuse.eval(si, active)
            ks = self.m_specular.eval(si, active)
            p = dr.maximum(self.m_exponent.eval_1(si, active), 0.0)
            return kd, ks, p

        # -- BSDF interface --------------------------------------------------------------
        def eval(self, ctx, si, wo, active=True):
            diffuse, specular = self._lobes(ctx)
            kd, ks, p = self._inputs(si, active)
            value, _ = shading.blinnphong_eval_pdf(si.wi, wo, kd, ks, p, 0.0, diffuse,
                                                   specular, active)
            return value

        def pdf(self, ctx, si, wo, active=True):
            diffuse, specular = self._lobes(ctx)
            if not (diffuse or specular):
                return dr.zeros(mi.Float, dr.width(wo))
            kd, ks, p = self._inputs(si, active)
            q = shading.specular_probability(kd, ks, diffuse, specular)
            _, pdf = shading.blinnphong_eval_pdf(si.wi, wo, kd, ks, p, q, diffuse, specular,
                                                 active)
            return pdf

        def eval_pdf(self, ctx, si, wo, active=True):
            diffuse, specular = self._lobes(ctx)
            kd, ks, p = self._inputs(si, active)
            if diffuse or specular:
                q = shading.specular_probability(kd, ks, diffuse, specular)
                return shading.blinnphong_eval_pdf(si.wi, wo, kd, ks, p, q, diffuse,
                                                   specular, active)
            value = shading.blinnphong_eval(si.wi, wo, kd, ks, p, diffuse, specular)
            return dr.select(active, value, 0.0), dr.zeros(mi.Float, dr.width(wo))

        def sample(self, ctx, si, sample1, sample2, active=True):
            diffuse, specular = self._lobes(ctx)
            bs = dr.zeros(mi.BSDFSample3f)
            if not (diffuse or specular):
                return bs, dr.zeros(mi.Spectrum)
            kd, ks, p = self._inputs(si, active)
            q = shading.specular_probability(kd, ks, diffuse, specular)
            wo, chose_specular, valid = shading.sample_blinnphong_direction(
                si.wi, sample1, sample2, p, q)
            value, pdf = shading.blinnphong_eval_pdf(si.wi, wo, kd, ks, p, q, diffuse, specular)
            valid &= active & (pdf > 0.0)
            bs.wo = wo
            bs.pdf = dr.select(valid, pdf, 0.0)
            bs.eta = 1.0
            bs.sampled_component = dr.select(chose_specular, mi.UInt32(1), mi.UInt32(0))
            bs.sampled_type = dr.select(chose_specular,
                                        mi.UInt32(+mi.BSDFFlags.GlossyReflection),
                                        mi.UInt32(+mi.BSDFFlags.DiffuseReflection))
            weight = value / dr.select(valid, pdf, 1.0)
            return bs, dr.select(valid, weight, 0.0)

        def eval_diffuse_reflectance(self, si, active=True):
            return self.m_diffuse.eval(si, active)

        def traverse(self, callback):
            flags = mi.ParamFlags.Differentiable
            callback.put("diffuse_reflectance", self.m_diffuse, flags)
            callback.put("specular_reflectance", self.m_specular, flags)
            callback.put("exponent", self.m_exponent, flags)

        def to_string(self):
            return (f"BlinnPhong[diffuse_reflectance={self.m_diffuse}, "
                    f"specular_reflectance={self.m_specular}, exponent={self.m_exponent}]")

    BlinnPhong.__doc__ = _DOC
    return BlinnPhong


#: ``plugin_class()`` -> the ``BlinnPhong`` class for the active variant (built once per variant).
plugin_class = per_variant(_build)
