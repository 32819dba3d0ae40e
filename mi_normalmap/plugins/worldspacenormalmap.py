"""The chapter's mistake as a BSDF (XML type ``worldspacenormalmap``): a teaching aid.

**Do not use this plugin for rendering.** It exists so that the failure LearnOpenGL's
"Normal Mapping" chapter describes can be rendered and measured (``scenes/ground_worldspace.xml``,
``tests/scenes/test_chapter.py``): a normal map's decoded vectors used *as if they were
world-space normals*. A tangent-space map stores vectors near ``(0, 0, 1)`` (its blue), so on a
floor facing ``+y`` every perturbed normal ends up pointing near world ``+z``: sideways, towards
the map's blue, instead of up. The right way is :mod:`mi_normalmap.plugins.tangentnormalmap`
(the texel expressed in the surface's tangent frame).

What it computes, per shading point (all world space):

* ``n_w = 2 * texel - 1``: the texel as stored (no green convention, no strength);
* the perturbed frame ``n' = normalize(n_w)``, ``s' = normalize(dp_du - n' dot(n', dp_du))``
  (``coordinate_system(n')`` where that vanishes), ``t' = cross(n', s')``;
* the nested BSDF sees ``wi`` and ``wo`` in that frame; the result is zero unless ``wo`` lies
  on the same side of the geometric shading frame and of the perturbed one (as in Mitsuba's
  ``normalmap``). No ``flip_invalid_normals``, no shadowing term: the chapter's shader has
  neither.

A zero texel (``rgb = 0.5``) has no direction: the frame is NaN there and the BSDF returns 0.

Parameters
----------
=============  =======  ========  ===============================================
Name           Type     Default   Meaning
=============  =======  ========  ===============================================
``normalmap``  texture  required  the normal map, loaded ``raw=true``
(nested)       bsdf     required  the material whose frame is (mis)perturbed
=============  =======  ========  ===============================================

``mi.traverse`` exposes ``normalmap.*`` and ``nested_bsdf.*``.

Examples
--------
XML (after ``mi_normalmap.register()``)::

    <bsdf type="worldspacenormalmap">
        <texture name="normalmap" type="bitmap">
            <string name="filename" value="textures/brick_normal_opengl.png"/>
            <boolean name="raw" value="true"/>
        </texture>
        <bsdf type="diffuse"/>
    </bsdf>

Python dictionary::

    {"type": "worldspacenormalmap",
     "normalmap": {"type": "bitmap", "filename": "brick_normal_opengl.png", "raw": True},
     "bsdf": {"type": "diffuse"}}
"""
from __future__ import annotations

from ._variant_class import per_variant
from .tangentnormalmap import check_normalmap_texture

__all__ = ["plugin_class", "world_space_frame", "XML_TYPE"]

#: The plugin's XML type.
XML_TYPE = "worldspacenormalmap"

_DOC = __doc__


def world_space_frame(mi, dr, texel, dp_du):
    """The perturbed frame of the chapter's mistake, world space.

    Args:
        mi, dr: the ``mitsuba`` and ``drjit`` modules (active variant).
        texel: ``mi.Color3f``/``mi.Vector3f``, the raw normal-map value in [0, 1]^3.
        dp_du: ``mi.Vector3f``, the surface's world-space ``dp/du``.

    Returns:
        ``mi.Frame3f`` with ``n = normalize(2 texel - 1)`` taken as a *world* vector,
        ``s`` = ``dp_du`` made orthogonal to it (``coordinate_system(n)[0]`` where that
        vanishes) and ``t = cross(n, s)``; NaN for a zero texel vector.
    """
    n = dr.normalize(mi.Vector3f(texel) * 2.0 - 1.0)
    s = dp_du - n * dr.dot(n, dp_du)
    length2 = dr.squared_norm(s)
    fallback = mi.coordinate_system(n)[0]
    s = dr.select(length2 > 1e-12 * dr.maximum(dr.squared_norm(dp_du), 1e-30),
                  s * dr.rsqrt(length2), fallback)
    return mi.Frame3f(s, dr.cross(n, s), n)


def _build(mi, dr):
    """Define the ``worldspacenormalmap`` class for the active variant."""

    class WorldSpaceNormalMap(mi.BSDF):
        def __init__(self, props):
            super().__init__(props)
            nested = [props.get(name) for name in props.keys()
                      if isinstance(props.get(name), mi.BSDF)]
            if len(nested) != 1:
                raise ValueError(f"{XML_TYPE}: needs exactly one nested bsdf, got {len(nested)}")
            if "normalmap" not in props:
                raise ValueError(f"{XML_TYPE}: the texture 'normalmap' is required")
            self.m_nested = nested[0]
            self.m_normalmap = props.get_texture("normalmap")
            check_normalmap_texture(mi, self.m_normalmap, XML_TYPE)
            self.m_components = [self.m_nested.flags(i)
                                 for i in range(self.m_nested.component_count())]
            self.m_flags = self.m_nested.flags()

        def _perturbed(self, si, active):
            """A copy of ``si`` with the mistaken frame; its ``wi`` in that frame."""
            frame = world_space_frame(mi, dr, self.m_normalmap.eval_3(si, active), si.dp_du)
            out = mi.SurfaceInteraction3f(si)
            out.sh_frame = frame
            out.wi = frame.to_local(si.to_world(si.wi))
            return out

        def eval(self, ctx, si, wo, active=True):
            psi = self._perturbed(si, active)
            wo_p = psi.to_local(si.to_world(wo))
            active = active & (mi.Frame3f.cos_theta(wo) * mi.Frame3f.cos_theta(wo_p) > 0)
            value = self.m_nested.eval(ctx, psi, wo_p, active)
            return dr.select(active, value, 0.0)

        def pdf(self, ctx, si, wo, active=True):
            psi = self._perturbed(si, active)
            wo_p = psi.to_local(si.to_world(wo))
            active = active & (mi.Frame3f.cos_theta(wo) * mi.Frame3f.cos_theta(wo_p) > 0)
            return dr.select(active, self.m_nested.pdf(ctx, psi, wo_p, active), 0.0)

        def eval_pdf(self, ctx, si, wo, active=True):
            psi = self._perturbed(si, active)
            wo_p = psi.to_local(si.to_world(wo))
            active = active & (mi.Frame3f.cos_theta(wo) * mi.Frame3f.cos_theta(wo_p) > 0)
            value, pdf = self.m_nested.eval_pdf(ctx, psi, wo_p, active)
            return dr.select(active, value, 0.0), dr.select(active, pdf, 0.0)

        def sample(self, ctx, si, sample1, sample2, active=True):
            psi = self._perturbed(si, active)
            bs, weight = self.m_nested.sample(ctx, psi, sample1, sample2, active)
            wo = si.to_local(psi.to_world(bs.wo))
            active = active & (mi.Frame3f.cos_theta(wo) * mi.Frame3f.cos_theta(bs.wo) > 0)
            # A failed sample keeps a finite direction (a zero texel gives a NaN frame).
            bs.wo = dr.select(active, wo, mi.Vector3f(0.0, 0.0, 1.0))
            bs.pdf = dr.select(active, bs.pdf, 0.0)
            return bs, dr.select(active, weight, 0.0)

        def traverse(self, callback):
            callback.put("normalmap", self.m_normalmap, mi.ParamFlags.Differentiable)
            callback.put("nested_bsdf", self.m_nested, mi.ParamFlags.Differentiable)

        def to_string(self):
            return f"WorldSpaceNormalMap[normalmap={self.m_normalmap}, nested={self.m_nested}]"

    WorldSpaceNormalMap.__doc__ = _DOC
    return WorldSpaceNormalMap


#: ``plugin_class()`` -> the class for the active variant (built once per variant).
plugin_class = per_variant(_build)
