"""The repository's scenes as Python: the demo wall, the chapter's scenes, their meshes, the barrel.

* :mod:`.brickwall`: the demo wall (``scenes/brickwall.xml``) as a dict and as a
  :class:`~mi_normalmap.reference.QuadScene`; :data:`SCENES_DIR`.
* :mod:`.chapter`: the chapter's other scenes (tangent wall, ground, rotating, mirrored,
  sphere, torus), each the twin of an XML file; the judged rotating sweep.
* :mod:`.meshes`: the chapter's PLY meshes with MikkTSpace tangents (``mi-normalmap meshes``).
* :mod:`.barrel`: the sample OBJ + MTL model (``mi-normalmap sample-model``).
* :mod:`.demo`: ``run_demo`` (``mi-normalmap demo``).

May import every room below it. The functions need an active variant and ``register()``.
"""
from .brickwall import BRICKWALL_XML, SCENES_DIR

__all__ = ["BRICKWALL_XML", "SCENES_DIR"]
