"""Triangle meshes: :class:`TriMesh`, what is done to it, and its files.

* :mod:`.trimesh`: ``TriMesh``, ``transform_mesh``, ``split_vertices``, ``to_mitsuba``,
  ``grid_faces``.
* :mod:`.files`: ``read_mesh`` / ``read_obj`` / ``read_ply`` / ``read_npz``, their
  ``write_*`` twins, and ``compute_tangents_file`` (the ``mi-normalmap tangents`` verb).

May import: ``_util``, ``variant``, ``io``, ``tangents``. Conventions: docs/tangents.md.
"""
from .files import (MESH_EXTENSIONS, TangentsFileResult, compute_tangents_file,
                    read_mesh, read_npz, read_obj, read_ply, write_npz, write_obj, write_ply)
from .trimesh import ANGLE_TOL_DEG, SIGN_TOL, TriMesh, grid_faces, split_vertices, to_mitsuba, transform_mesh

__all__ = [
    "ANGLE_TOL_DEG", "MESH_EXTENSIONS", "SIGN_TOL", "TangentsFileResult", "TriMesh",
    "compute_tangents_file", "grid_faces", "read_mesh", "read_npz", "read_obj", "read_ply", "split_vertices",
    "to_mitsuba", "transform_mesh", "write_npz", "write_obj", "write_ply",
]
