"""Inverse problems on normal maps: recover a surface's tangent-space map from images.

=============================  ============================================================
:func:`recover_normal_map`     gradient descent, the whole loop (:mod:`.optimize`)
:func:`photometric_stereo`     Lambertian least squares, plain or robust (:mod:`.photometric`)
:class:`Result`                the recovered map, its history and timings
:func:`render_lights`          K point-light images in one differentiable pass
                               (:mod:`.multilight`)
:func:`load_problem`           SCENE.xml + lights.json + an image folder, checked
                               (:mod:`.problem`)
:data:`UNKNOWNS`               the joint unknowns ``recover_normal_map(unknowns=)`` takes
                               (:mod:`.unknowns`)
:data:`PARAMETRISATIONS`       the normals' variables (:mod:`.normals`)
:mod:`.mesh`                   the torus set-up (curved-mesh recovery)
=============================  ============================================================

Needs an active RGB JIT variant (``llvm_ad_rgb``, ``cuda_ad_rgb``) and
``mi_normalmap.register()``. Nothing happens at import. See ``docs/recovery.md``.
"""
from __future__ import annotations

from .multilight import PointLight, render_lights, split_images
from .maps import angular_error_deg
from .normals import PARAMETRISATIONS
from .optimize import Result, recover_normal_map
from .unknowns import UNKNOWNS
from .photometric import photometric_stereo
from .problem import (Problem, load_lights, load_problem, make_problem, parse_lights,
                      read_map)
from .search import refine_with_neighbours, search_normals

__all__ = ["recover_normal_map", "photometric_stereo", "Result", "render_lights",
           "split_images", "PointLight", "Problem", "load_problem", "make_problem",
           "load_lights", "parse_lights", "angular_error_deg", "read_map", "search_normals",
           "refine_with_neighbours", "UNKNOWNS", "PARAMETRISATIONS"]
