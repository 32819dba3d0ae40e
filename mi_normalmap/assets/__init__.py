"""Files people bring -> Mitsuba scene dicts (and scene XML): OBJ + MTL models.

* :mod:`.obj`: ``read_model``, ``load_obj`` (scene dict), ``write_scene_xml`` (the
  ``mi-normalmap convert`` verb); normal maps from ``map_Bump`` / ``bump`` / ``norm``.

May import every room below: ``io``, ``textures``, ``tangents``, ``plugins``, ``meshes``,
``reference``, ``render``. Conventions: docs/models.md.
"""
from .obj import load_obj, read_model, write_scene_xml

__all__ = ["load_obj", "read_model", "write_scene_xml"]
