"""Tangent frames for triangle meshes and Mitsuba's shapes, in Dr.Jit (numpy in and out).

* :mod:`.api`: ``corner_tangents`` (numpy in/out), ``corner_tangents_dr`` (Dr.Jit,
  differentiable), ``per_face``, ``vertex_normals``, ``coordinate_system``, ``gram_schmidt``;
  methods ``per_face``, ``mitsuba``, ``average``, ``mikktspace``.
* :mod:`.frames`: Mitsuba's own ``sh_frame`` (``mitsuba_frame``, ``mitsuba_shape_frame``).
* :mod:`.topology`: MikkTSpace welding and groups (``TangentTopology``, ``build_topology``),
  a content-keyed cache of built topologies (``clear_topology_cache``); compiled with Numba
  in :mod:`.topology_kernels` (the numpy builder stays as reference and fallback), on
  several threads (:mod:`.parallel`) for big meshes.
* :mod:`.kernels`, :mod:`.backend`, :mod:`.inputs`: the kernels, the backend choice and
  aligned buffers, the input checks. :mod:`.numpy_baseline`: the same math in plain numpy.

May import: ``_util``, ``variant``. Conventions and measurements: docs/tangents.md.
"""
from __future__ import annotations

import importlib

#: Tangent methods accepted by :func:`corner_tangents` (defined here, without Dr.Jit, so that
#: the command line can list them without importing Dr.Jit).
METHODS = ("per_face", "mitsuba", "average", "mikktspace")

#: Public name -> the submodule that defines it, imported on first use (PEP 562): importing
#: ``mi_normalmap.tangents`` costs nothing until a function is used.
_WHERE = {
    **dict.fromkeys(("coordinate_system", "corner_tangents", "corner_tangents_dr",
                     "gram_schmidt", "per_face", "vertex_normals"), "api"),
    **dict.fromkeys(("BACKENDS", "resolve_backend"), "backend"),
    **dict.fromkeys(("SHAPES", "mitsuba_frame", "mitsuba_shape_frame"), "frames"),
    **dict.fromkeys(("TangentTopology", "build_topology", "clear_topology_cache"), "topology"),
}

__all__ = ["METHODS", *sorted(_WHERE)]


def __getattr__(name: str):
    if name in _WHERE:
        value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_WHERE))
