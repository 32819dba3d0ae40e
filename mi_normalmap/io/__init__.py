"""File formats, one module each, arrays in and out; nothing here knows a Mitsuba scene.

* :mod:`.exr`: ``read_exr`` / ``write_exr`` (float32 OpenEXR with typed metadata).
* :mod:`.png`: ``read_png`` / ``write_png`` (8-bit, 16-bit grey codes).
* :mod:`.ply`: ``read_ply_elements`` / ``write_ply_arrays``.
* :mod:`.obj`: ``parse_obj`` / ``write_obj_arrays``; :mod:`.mtl`: ``parse_mtl``.
* :mod:`.gltf`: ``read_gltf`` (pygltflib): primitives, materials, images, nodes, cameras, lights.
* :mod:`.scene_xml`: ``write_scene_xml`` (plain scene -> Mitsuba XML, the one writer).

:data:`READERS` / :data:`WRITERS` map a lower-case extension to the module's verb. Each
format module is imported when first used (``from mi_normalmap.io import obj``, or an
attribute of this package), not by importing the package.
Writes are atomic (:func:`mi_normalmap._util.atomic_write`). May import: ``_util``.
"""
from __future__ import annotations

import importlib

_MODULES = ("exr", "gltf", "mtl", "obj", "ply", "png", "scene_xml")

__all__ = ["READERS", "WRITERS", *_MODULES]


def _readers() -> dict:
    """Extension -> reader (``read_*`` of the format's module)."""
    exr, gltf, mtl, obj, ply, png = (importlib.import_module(f".{m}", __name__)
                                     for m in ("exr", "gltf", "mtl", "obj", "ply", "png"))
    return {".exr": exr.read_exr, ".png": png.read_png, ".ply": ply.read_ply_elements,
            ".obj": obj.parse_obj, ".mtl": mtl.parse_mtl, ".gltf": gltf.read_gltf,
            ".glb": gltf.read_gltf}


def _writers() -> dict:
    """Extension -> writer (``write_*`` of the format's module)."""
    exr, obj, ply, png, scene_xml = (importlib.import_module(f".{m}", __name__)
                                     for m in ("exr", "obj", "ply", "png", "scene_xml"))
    return {".exr": exr.write_exr, ".png": png.write_png, ".ply": ply.write_ply_arrays,
            ".obj": obj.write_obj_arrays, ".xml": scene_xml.write_scene_xml}


def __getattr__(name: str):
    # The format modules (and READERS / WRITERS) are imported on first use (PEP 562), so that
    # a command reading one format does not import the others (glTF, EXR, XML).
    if name in _MODULES:
        value = importlib.import_module(f".{name}", __name__)
    elif name == "READERS":
        value = _readers()
    elif name == "WRITERS":
        value = _writers()
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
