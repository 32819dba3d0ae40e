"""Files people bring -> Mitsuba scene dicts (and scene XML): OBJ + MTL models, glTF 2.0.

* :mod:`.obj`: ``read_model``, ``load_obj`` (scene dict), ``write_scene_xml`` (the
  ``mi-normalmap convert`` verb); normal maps from ``map_Bump`` / ``bump`` / ``norm``.
* :mod:`.gltf`: ``read_gltf_model``, ``load_gltf``, ``write_gltf_scene_xml`` (``.gltf`` /
  ``.glb``; the file's TANGENT with ``vertex_tsign = -w``, else MikkTSpace).

May import every room below: ``io``, ``textures``, ``tangents``, ``plugins``, ``meshes``,
``reference``, ``render``. Conventions: docs/models.md.
"""
from __future__ import annotations

import importlib

#: Public name -> the module that defines it, imported on first use (PEP 562): converting an
#: OBJ does not import the glTF reader (pygltflib), nor the other way round.
_WHERE = {
    **dict.fromkeys(("load_gltf", "read_gltf_model", "write_gltf_scene_xml"), "gltf"),
    **dict.fromkeys(("load_obj", "read_model", "write_scene_xml"), "obj"),
}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    elif name in ("gltf", "obj"):
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_WHERE))
