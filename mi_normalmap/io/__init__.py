"""File formats, one module each, arrays in and out; nothing here knows a Mitsuba scene.

* :mod:`.exr`: ``read_exr`` / ``write_exr`` (float32 OpenEXR with typed metadata).
* :mod:`.png`: ``read_png`` / ``write_png`` (8-bit, 16-bit grey codes).
* :mod:`.ply`: ``read_ply_elements`` / ``write_ply_arrays``.
* :mod:`.obj`: ``parse_obj`` / ``write_obj_arrays``; :mod:`.mtl`: ``parse_mtl``.
* :mod:`.gltf`: ``read_gltf`` (pygltflib): primitives, materials, images, nodes, cameras, lights.
* :mod:`.scene_xml`: ``write_scene_xml`` (plain scene -> Mitsuba XML, the one writer).

:data:`READERS` / :data:`WRITERS` map a lower-case extension to the module's verb.
Writes are atomic (:func:`mi_normalmap._util.atomic_write`). May import: ``_util``.
"""
from . import exr, gltf, mtl, obj, ply, png, scene_xml

#: Extension -> reader (``read_*`` of the format's module).
READERS = {".exr": exr.read_exr, ".png": png.read_png, ".ply": ply.read_ply_elements,
           ".obj": obj.parse_obj, ".mtl": mtl.parse_mtl, ".gltf": gltf.read_gltf,
           ".glb": gltf.read_gltf}
#: Extension -> writer (``write_*`` of the format's module).
WRITERS = {".exr": exr.write_exr, ".png": png.write_png, ".ply": ply.write_ply_arrays,
           ".obj": obj.write_obj_arrays, ".xml": scene_xml.write_scene_xml}

__all__ = ["READERS", "WRITERS", "exr", "gltf", "mtl", "obj", "ply", "png", "scene_xml"]
