"""The analytic truth: what Mitsuba should render, in float64 numpy, and how to judge a render.

* :mod:`.cameras`: ``perspective`` / ``orthographic`` sensors, ``look_at``.
* :mod:`.textures`: Mitsuba's ``bitmap`` (filters, wrap modes, raw / sRGB decoding).
* :mod:`.bsdf`: Blinn-Phong, Lambertian, Mitsuba's ``normalmap`` around them.
* :mod:`.scene`: the quad scene (:class:`QuadScene`): intersection, shading, ``render`` with
  the pixel-area variance, ``pixel_coverage``.
* :mod:`.measure`: noise-calibrated agreement of a render with the reference, shading-normal
  probes and edge jumps on Mitsuba scenes.

May import: ``_util``, ``images``, ``variant`` (measure needs an active variant for its probes).
Nothing else imports Mitsuba. The formulas: the module docstring of :mod:`.scene`.
"""
from .textures import FILTER_TYPES, ImageTexture, WRAP_MODES, load_texture
from .cameras import OrthographicCamera, PerspectiveCamera, look_at
from .bsdf import BlinnPhong, FORMULATIONS, Lambertian, NormalMap, blinnphong_eval, blinnphong_f, bsdf_eval, perturbed_frame, shadowing_term
from .scene import PointLight, QuadHit, QuadScene, intersect_quad, pixel_coverage, quad_frame, radiance, render, shade

__all__ = [
    "blinnphong_f",
    "blinnphong_eval",
    "FILTER_TYPES",
    "WRAP_MODES",
    "FORMULATIONS",
    "ImageTexture",
    "PerspectiveCamera",
    "OrthographicCamera",
    "PointLight",
    "BlinnPhong",
    "Lambertian",
    "NormalMap",
    "QuadScene",
    "QuadHit",
    "look_at",
    "load_texture",
    "quad_frame",
    "intersect_quad",
    "perturbed_frame",
    "shadowing_term",
    "bsdf_eval",
    "shade",
    "radiance",
    "render",
    "pixel_coverage",
]
