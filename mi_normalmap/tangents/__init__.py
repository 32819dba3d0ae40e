"""Tangent frames for triangle meshes and Mitsuba's shapes, in Dr.Jit (numpy in and out).

* :mod:`.api`: ``corner_tangents`` (numpy in/out), ``corner_tangents_dr`` (Dr.Jit,
  differentiable), ``per_face``, ``vertex_normals``, ``coordinate_system``, ``gram_schmidt``;
  methods ``per_face``, ``mitsuba``, ``average``, ``mikktspace``.
* :mod:`.frames`: Mitsuba's own ``sh_frame`` (``mitsuba_frame``, ``mitsuba_shape_frame``).
* :mod:`.topology`: MikkTSpace welding and groups (``TangentTopology``, ``build_topology``).
* :mod:`.kernels`, :mod:`.backend`, :mod:`.inputs`: the kernels, the backend choice and
  aligned buffers, the input checks. :mod:`.numpy_baseline`: the same math in plain numpy.

May import: ``_util``, ``variant``. Conventions and measurements: docs/tangents.md.
"""
from .api import (METHODS, coordinate_system, corner_tangents, corner_tangents_dr, gram_schmidt,
                  per_face, vertex_normals)
from .backend import BACKENDS, resolve_backend
from .frames import SHAPES, mitsuba_frame, mitsuba_shape_frame
from .topology import TangentTopology, build_topology

__all__ = [
    "BACKENDS", "METHODS", "SHAPES", "TangentTopology", "build_topology", "coordinate_system",
    "corner_tangents", "corner_tangents_dr", "gram_schmidt", "mitsuba_frame",
    "mitsuba_shape_frame", "per_face", "resolve_backend", "vertex_normals",
]
