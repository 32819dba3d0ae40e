"""Files people bring -> Mitsuba scene dicts (and scene XML): OBJ + MTL models, glTF 2.0.

* :mod:`.obj`: ``read_model``, ``load_obj`` (scene dict), ``write_scene_xml`` (the
  ``mi-normalmap convert`` verb); normal maps from ``map_Bump`` / ``bump`` / ``norm``.
* :mod:`.gltf`: ``read_gltf_model``, ``load_gltf``, ``write_gltf_scene_xml`` (``.gltf`` /
  ``.glb``; the file's TANGENT with ``vertex_tsign = -w``, else MikkTSpace).

May import every room below: ``io``, ``textures``, ``tangents``, ``plugins``, ``meshes``,
``reference``, ``render``. Conventions: docs/models.md.
"""
from .gltf import load_gltf, read_gltf_model, write_gltf_scene_xml
from .obj import load_obj, read_model, write_scene_xml

__all__ = ["load_gltf", "load_obj", "read_gltf_model", "read_model", "write_gltf_scene_xml",
           "write_scene_xml"]
