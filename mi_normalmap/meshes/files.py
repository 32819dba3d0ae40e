"""TriMesh <-> files: OBJ, PLY and npz, chosen by extension; the tangents-file pipeline.

The syntax of each format lives in :mod:`mi_normalmap.io` (arrays in and out); this module
turns those arrays into :class:`~mi_normalmap.meshes.TriMesh` and back. The v-flip and
tangent-sign conventions are in :mod:`mi_normalmap.meshes.trimesh` and docs/tangents.md.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import tangents as _tangents
from .._util import atomic_write, stage
from ..io import obj as objio
from ..io import ply as plyio
from ..io._polygons import fan_triangulate
from .trimesh import ANGLE_TOL_DEG, TriMesh, _split_vertices, _vertex_attribute

__all__ = [
    "MESH_EXTENSIONS",
    "TangentsFileResult",
    "compute_tangents_file",
    "read_mesh",
    "read_npz",
    "read_obj",
    "read_ply",
    "write_npz",
    "write_obj",
    "write_ply",
]

#: File formats by extension (lower case) for :func:`read_mesh` / :func:`compute_tangents_file`.
MESH_EXTENSIONS = (".obj", ".ply", ".npz")


# ---------------------------------------------------------------------------------------
# PLY
# ---------------------------------------------------------------------------------------
_UV_NAMES = (("u", "v"), ("texture_u", "texture_v"), ("s", "t"))
#: Suffix schemes Mitsuba's PLY loader groups into one attribute ``vertex_<prefix>``.
_SUFFIXES = (("x", "y", "z", "w"), ("r", "g", "b", "a"), ("0", "1", "2", "3"), ("1", "2", "3", "4"))


def write_ply(path, mesh: TriMesh, tangents=None, tsign=None, *, scratch=None) -> Path:
    """Write ``mesh`` as a binary little-endian PLY file that Mitsuba's ``ply`` plugin loads.

    Vertex properties, all ``float``: ``x y z``, then ``nx ny nz`` (if normals), ``u v`` (if
    UVs), ``tangent_x tangent_y tangent_z`` (if ``tangents``), ``tsign_x`` (if ``tsign``).
    Mitsuba loads the last two groups as the attributes ``vertex_tangent`` (dim 3) and
    ``vertex_tsign`` (dim 1). UVs are written as held (load with the default
    ``flip_tex_coords=false``). Faces: ``property list uchar int vertex_indices``. Atomic.
    ``scratch``: see :func:`mi_normalmap.io.ply.write_ply_arrays` (memory to build the
    records in, overwritten).

    Raises:
        ValueError: ``tangents`` is not (V, 3) / ``tsign`` not (V,) with values +-1, or either
            is not finite.
    """
    if not isinstance(mesh, TriMesh):
        raise TypeError(f"write_ply: mesh must be a TriMesh, got {type(mesh).__name__}")
    nv = mesh.vertex_count
    tangents = _vertex_attribute("tangents", tangents, 3, nv, "write_ply")
    tsign = _vertex_attribute("tsign", tsign, 1, nv, "write_ply")
    props: dict[str, np.ndarray] = {n: mesh.positions[:, i] for i, n in enumerate("xyz")}
    if mesh.normals is not None:
        props.update({n: mesh.normals[:, i] for i, n in enumerate(("nx", "ny", "nz"))})
    if mesh.uvs is not None:
        props.update({"u": mesh.uvs[:, 0], "v": mesh.uvs[:, 1]})
    if tangents is not None:
        props.update({f"tangent_{c}": tangents[:, i] for i, c in enumerate("xyz")})
    if tsign is not None:
        props["tsign_x"] = tsign
    return plyio.write_ply_arrays(path, props, mesh.faces,
                                  comments=("written by mi-normalmap",), scratch=scratch)


def _group_attributes(vertex: dict, used: set[str]) -> dict[str, np.ndarray]:
    """Group the remaining vertex properties like Mitsuba: ``name_x, name_y, ...`` -> one."""
    names = [n for n in vertex if n not in used and not isinstance(vertex[n], plyio.PlyList)]
    out: dict[str, np.ndarray] = {}
    i = 0
    while i < len(names):
        prefix, _, suffix = names[i].rpartition("_")
        scheme = next((s for s in _SUFFIXES if prefix and suffix == s[0]), None)
        if scheme is None:
            i += 1                     # Mitsuba ignores names without a known suffix too
            continue
        k = 1
        while (k < len(scheme) and i + k < len(names)
               and names[i + k] == f"{prefix}_{scheme[k]}"):
            k += 1
        cols = [vertex[n].astype(np.float32) for n in names[i:i + k]]
        out[f"vertex_{prefix}"] = np.stack(cols, axis=1)
        i += k
    return out


def read_ply(path, *, flip_v: bool = False, return_attributes: bool = False):
    """Read a PLY mesh (ascii or binary, any scalar types, polygons triangulated as fans).

    Positions are ``x y z``; normals ``nx ny nz``; UVs ``u v``, ``texture_u texture_v`` or
    ``s t`` (the names Mitsuba accepts). Faces are the ``vertex_indices`` (or
    ``vertex_index``) list of the ``face`` element.

    Args:
        path: the ``.ply`` file.
        flip_v: return ``v -> 1 - v`` (Mitsuba's ``flip_tex_coords``; off by default for PLY).
        return_attributes: also return the other vertex properties grouped as Mitsuba's
            loader groups them: ``tangent_x, tangent_y, tangent_z`` -> ``"vertex_tangent"``
            (V, 3), ``tsign_x`` -> ``"vertex_tsign"`` (V, 1), float32.

    Returns:
        :class:`TriMesh`, or ``(TriMesh, attributes)`` if ``return_attributes``.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: malformed file, no ``vertex``/``face`` element, missing ``x y z`` or
            face indices, a polygon with fewer than 3 corners, or invalid mesh data.
    """
    # (copy=False: the vertex columns may be views of the file's records; each is copied
    # once below, by np.stack or astype, never kept or written as it is)
    _, elements = plyio.read_ply_elements(path, copy=False)
    for el in ("vertex", "face"):
        if el not in elements:
            raise ValueError(f"{path}: PLY file has no '{el}' element")
    vertex, face = elements["vertex"], elements["face"]
    missing = [n for n in "xyz" if n not in vertex]
    if missing:
        raise ValueError(f"{path}: PLY vertex element lacks {', '.join(missing)} "
                         f"(has: {', '.join(vertex) or 'nothing'})")
    positions = np.stack([vertex[n] for n in "xyz"], axis=1)
    used = set("xyz")
    normals = uvs = None
    if all(n in vertex for n in ("nx", "ny", "nz")):
        normals = np.stack([vertex[n] for n in ("nx", "ny", "nz")], axis=1)
        used |= {"nx", "ny", "nz"}
    for un, vn in _UV_NAMES:
        if un in vertex and vn in vertex:
            uvs = np.stack([vertex[un], vertex[vn]], axis=1).astype(np.float32, copy=False)
            if flip_v:                          # in float32, as Mitsuba's loader
                uvs[:, 1] = np.float32(1.0) - uvs[:, 1]
            used |= {un, vn}
            break
    key = next((k for k in ("vertex_indices", "vertex_index") if k in face), None)
    if key is None or not isinstance(face[key], plyio.PlyList):
        raise ValueError(f"{path}: PLY face element has no 'vertex_indices' list "
                         f"(has: {', '.join(face) or 'nothing'})")
    lists = face[key]
    if np.any(lists.counts < 3):
        bad = int(np.flatnonzero(lists.counts < 3)[0])
        raise ValueError(f"{path}: PLY face {bad} has {int(lists.counts[bad])} corners; "
                         "faces need at least 3")
    values = lists.values
    if (values.dtype.kind in "iu" and values.dtype.itemsize <= 4 and len(values) == 3 * len(lists.counts)
            and int(lists.counts.max()) == 3):
        faces = values.reshape(-1, 3)           # triangles only: TriMesh makes them uint32
    else:
        tri, _ = fan_triangulate(lists.counts)
        faces = values.astype(np.int64)[tri]
    try:
        mesh = TriMesh(positions, faces, uvs, normals)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from None
    if return_attributes:
        return mesh, _group_attributes(vertex, used)
    return mesh


# ---------------------------------------------------------------------------------------
# OBJ
# ---------------------------------------------------------------------------------------
def read_obj(path, *, flip_v: bool = False) -> TriMesh:
    """Read the triangles of an OBJ file as a :class:`TriMesh` (:func:`mi_normalmap.io.obj.parse_obj`).

    Corners with different ``vt`` or ``vn`` at one position become distinct vertices; polygons
    are fans; negative indices, ``v//vn``, ``v/vt`` and ``v`` corners are supported.

    Args:
        path: the ``.obj`` file.
        flip_v: ``False`` (default) returns UVs as written in the file; ``True`` returns
            ``v -> 1 - v``, the UVs Mitsuba's ``obj`` plugin holds with its default
            ``flip_tex_coords=true``. Tangent signs ``w`` computed on the two differ in sign.

    Raises:
        FileNotFoundError, ValueError: see :func:`mi_normalmap.io.obj.parse_obj`.
    """
    data = objio.parse_obj(path, flip_v=flip_v)
    try:
        return TriMesh(data.positions, data.faces, data.uvs, data.normals)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from None


def write_obj(path, mesh: TriMesh, *, flip_v: bool = False) -> Path:
    """Write ``mesh`` as an OBJ file (``v``, ``vt``, ``vn``, ``f a/a/a``); atomic.

    OBJ has no place for tangents. ``flip_v=True`` writes ``1 - v`` so that a reader that
    flips (Mitsuba's ``obj`` plugin by default, ``read_obj(..., flip_v=True)``) gets
    ``mesh.uvs`` back. Floats carry 9 significant digits (float32 round-trips exactly).
    """
    if not isinstance(mesh, TriMesh):
        raise TypeError(f"write_obj: mesh must be a TriMesh, got {type(mesh).__name__}")
    return objio.write_obj_arrays(path, mesh.positions, mesh.faces, mesh.uvs, mesh.normals,
                                  flip_v=flip_v, comment="written by mi-normalmap")


# ---------------------------------------------------------------------------------------
# npz
# ---------------------------------------------------------------------------------------
_NPZ_KEYS = ("positions", "faces", "uvs", "normals", "tangents")


def write_npz(path, mesh: TriMesh, tangents=None) -> Path:
    """Write ``mesh`` (and per-corner tangents) as an uncompressed ``.npz``; atomic.

    Keys: ``positions`` (V, 3) float32, ``faces`` (F, 3) uint32, ``uvs`` (V, 2) float32 and
    ``normals`` (V, 3) float32 when present, ``tangents`` (F, 3, 4) float32 (xyz + w per
    corner, as :func:`mi_normalmap.tangents.corner_tangents` returns) when given.

    Raises:
        ValueError: ``tangents`` is not (F, 3, 4) or not finite.
    """
    if not isinstance(mesh, TriMesh):
        raise TypeError(f"write_npz: mesh must be a TriMesh, got {type(mesh).__name__}")
    arrays = {"positions": mesh.positions, "faces": mesh.faces}
    if mesh.uvs is not None:
        arrays["uvs"] = mesh.uvs
    if mesh.normals is not None:
        arrays["normals"] = mesh.normals
    if tangents is not None:
        t = np.asarray(tangents, dtype=np.float32)
        if t.shape != (mesh.face_count, 3, 4):
            raise ValueError(f"write_npz: tangents has shape {t.shape}; expected (F, 3, 4) = "
                             f"({mesh.face_count}, 3, 4)")
        if not np.isfinite(t).all():
            raise ValueError("write_npz: tangents contains NaN or Inf")
        arrays["tangents"] = t
    return atomic_write(path, lambda f: np.savez(f, **arrays))


def read_npz(path, *, return_tangents: bool = False):
    """Read a mesh written by :func:`write_npz` (or any ``.npz`` with those keys).

    Required keys ``positions`` and ``faces``; optional ``uvs``, ``normals``, ``tangents``
    (other keys are ignored). Pickled objects are refused.

    Returns:
        :class:`TriMesh`, or ``(TriMesh, tangents)`` if ``return_tangents``, with
        ``tangents`` the (F, 3, 4) float32 array or ``None`` if the file has none.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: not an npz file, a required key is missing, or invalid mesh data.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(2, f"no such file: {path}", str(path))
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files if k in _NPZ_KEYS}
    except (ValueError, OSError) as exc:
        raise ValueError(f"{path}: not a readable .npz file ({exc})") from None
    missing = [k for k in ("positions", "faces") if k not in data]
    if missing:
        raise ValueError(f"{path}: npz lacks {', '.join(missing)} (required: positions, faces; "
                         f"optional: uvs, normals, tangents)")
    try:
        mesh = TriMesh(data["positions"], data["faces"], data.get("uvs"), data.get("normals"))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from None
    if not return_tangents:
        return mesh
    t = data.get("tangents")
    if t is not None and t.shape != (mesh.face_count, 3, 4):
        raise ValueError(f"{path}: tangents has shape {t.shape}; expected "
                         f"({mesh.face_count}, 3, 4)")
    return mesh, None if t is None else t.astype(np.float32)


# ---------------------------------------------------------------------------------------
# Files in, files out (the CLI verb `mi-normalmap tangents`)
# ---------------------------------------------------------------------------------------
def _extension(path: Path, param: str, accepted: tuple[str, ...]) -> str:
    ext = path.suffix.lower()
    if ext not in accepted:
        raise ValueError(f"{param} {path}: unknown mesh format {path.suffix or '(none)'!r} "
                         f"(accepted: {', '.join(accepted)})")
    return ext


def read_mesh(path, *, flip_v: bool | None = None) -> TriMesh:
    """Read a ``.obj``, ``.ply`` or ``.npz`` mesh, chosen by extension (case-insensitive).

    Args:
        path: the mesh file.
        flip_v: flip v (v -> 1 - v) on reading; ``None`` does what Mitsuba's loader for the
            format does by default: ``True`` for OBJ, ``False`` for PLY and npz.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: unknown extension (the message names the path and the accepted ones), or
            a malformed file.
    """
    path = Path(path)
    ext = _extension(path, "mesh", MESH_EXTENSIONS)
    if not path.is_file():
        raise FileNotFoundError(2, f"no such file: {path}", str(path))
    flip = (ext == ".obj") if flip_v is None else bool(flip_v)
    if ext == ".obj":
        return read_obj(path, flip_v=flip)
    if ext == ".ply":
        return read_ply(path, flip_v=flip)
    mesh = read_npz(path)
    if flip and mesh.uvs is not None:
        uvs = mesh.uvs.copy()
        uvs[:, 1] = np.float32(1.0) - uvs[:, 1]
        mesh = TriMesh(mesh.positions, mesh.faces, uvs, mesh.normals)
    return mesh


@dataclass(frozen=True)
class TangentsFileResult:
    """What :func:`compute_tangents_file` wrote.

    Attributes:
        path: the output file.
        method: the tangent method used.
        flip_v: whether v was flipped on reading.
        face_count: triangles.
        vertex_count_in: vertices of the mesh as read (OBJ: after welding corners).
        vertex_count_out: vertices written (PLY: after :func:`split_vertices`).
        negative_w: how many corners have ``w = -1`` (mirrored UVs).
    """

    path: Path
    method: str
    flip_v: bool
    face_count: int
    vertex_count_in: int
    vertex_count_out: int
    negative_w: int


def compute_tangents_file(in_path, out_path, method: str = "mikktspace", *,
                          flip_v: bool | None = None,
                          angle_tol_deg: float = ANGLE_TOL_DEG) -> TangentsFileResult:
    """Read a mesh, compute its tangents and write them (the ``mi-normalmap tangents`` verb).

    Formats and the v-flip convention: ``mi-normalmap tangents --help`` and docs/tangents.md. ``.ply`` output is
    split with :func:`split_vertices` (``angle_tol_deg``) and carries ``tangent_x/_y/_z`` +
    ``tsign_x``; ``.npz`` output is the mesh as read plus ``tangents`` (F, 3, 4).

    Args:
        in_path: ``.obj``, ``.ply`` or ``.npz`` input.
        out_path: ``.ply`` or ``.npz`` output (written atomically).
        method: a method of :func:`mi_normalmap.tangents.corner_tangents`.
        flip_v: flip v on reading; ``None``: as Mitsuba loads the input format (OBJ: yes).
        angle_tol_deg: tolerance of :func:`split_vertices` for PLY output.

    Returns:
        :class:`TangentsFileResult`.

    Raises:
        FileNotFoundError: ``in_path`` (or the output directory) does not exist.
        ValueError: unknown extension of either path (message names it and the accepted
            ones), ``.obj`` output, unknown ``method``, or a malformed input file.
    """
    in_path, out_path = Path(in_path), Path(out_path)
    _extension(in_path, "mesh", MESH_EXTENSIONS)
    if out_path.suffix.lower() == ".obj":
        raise ValueError(f"{out_path}: OBJ cannot store tangents; write .ply (Mitsuba loads "
                         "tangent_x/_y/_z and tsign_x as vertex_tangent and vertex_tsign) or "
                         ".npz (tangents (F, 3, 4))")
    out_ext = _extension(out_path, "output", (".ply", ".npz"))
    if method not in _tangents.METHODS:
        raise ValueError(f"method {method!r}: unknown tangent method (accepted: "
                         f"{', '.join(_tangents.METHODS)})")
    flip = (in_path.suffix.lower() == ".obj") if flip_v is None else bool(flip_v)
    with stage("parse"):
        mesh = read_mesh(in_path, flip_v=flip)
    with stage("tangents"):
        corner = np.asarray(_tangents.corner_tangents(mesh.positions, mesh.uvs, mesh.faces,
                                                      mesh.normals, method=method),
                            dtype=np.float32)
    negative_w = int(np.count_nonzero(corner[..., 3] < 0))
    if out_ext == ".npz":
        with stage("write"):
            write_npz(out_path, mesh, corner)
        count_out = mesh.vertex_count
    else:
        with stage("split"):                   # (no copies: the arrays are only written)
            split, t, s = _split_vertices(mesh, corner, angle_tol_deg, False, copy=False)
        with stage("write"):                   # the records in the corners' memory, done with
            write_ply(out_path, split, t, s, scratch=corner)
        count_out = split.vertex_count
    return TangentsFileResult(out_path, method, flip, mesh.face_count, mesh.vertex_count,
                              count_out, negative_w)
