"""Triangle meshes with tangent frames: vertex splitting, ``mi.Mesh`` attributes, PLY/OBJ/npz.

The pieces, in the order data flows through them::

    read_obj / read_ply / read_npz          ->  TriMesh (positions, faces, uvs, normals)
    tangents.corner_tangents(...)           ->  (F, 3, 4) per-corner tangent + sign w
    split_vertices(mesh, corner_tangents)   ->  TriMesh', (V', 3) tangents, (V',) tsign
    to_mitsuba(...) / write_ply(...)        ->  mi.Mesh / PLY with vertex_tangent, vertex_tsign

Conventions
-----------
* Spaces: every array is in the mesh's own (object) space. Mitsuba does **not** transform
  mesh attributes by ``to_world``, so ``vertex_tangent`` stays in object space.
* Tangent frame (glTF / MikkTSpace): ``bitangent = tsign * cross(normal, tangent)``, with
  ``tsign`` in {-1, +1}; ``tsign`` is relative to the UVs *as Mitsuba holds them*.
* UVs: v = 0 is the top row of an image texture (Mitsuba's ``bitmap``). Mitsuba's ``obj``
  plugin flips v on load by default (``flip_tex_coords=true``: v -> 1 - v), its ``ply``
  plugin does not. :func:`read_obj` returns the file's values unless ``flip_v=True``;
  flipping v mirrors the UV layout, so it flips the sign ``w`` of every tangent.
* Attribute names: Mitsuba 3.9.1 reads mesh attributes of dimension 1 and 3 only
  (``eval_attribute_1`` / ``eval_attribute_3``); the tangent is the dim-3
  ``vertex_tangent`` and its sign the dim-1 ``vertex_tsign``. Their PLY properties are
  ``tangent_x``, ``tangent_y``, ``tangent_z`` and ``tsign_x``, which Mitsuba's PLY loader maps to
  those names. Attributes are interpolated barycentrically and not normalised.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import objio, plyio
from ._meshio import atomic_write, fan_triangulate

__all__ = [
    "ANGLE_TOL_DEG",
    "MESH_EXTENSIONS",
    "TANGENTS_HELP",
    "TangentsFileResult",
    "TriMesh",
    "compute_tangents_file",
    "read_mesh",
    "read_npz",
    "read_obj",
    "read_ply",
    "split_vertices",
    "to_mitsuba",
    "transform_mesh",
    "write_npz",
    "write_obj",
    "write_ply",
]

#: Default angle (degrees) below which two corner tangents at one vertex count as equal in
#: :func:`split_vertices`: far above float32 noise between two computations of the same
#: tangent (~1e-5 deg), far below anything visible or measured (MikkTSpace parity: 0.05 deg).
ANGLE_TOL_DEG = 0.01

#: File formats by extension (lower case) for :func:`read_mesh` / :func:`compute_tangents_file`.
MESH_EXTENSIONS = (".obj", ".ply", ".npz")


# ---------------------------------------------------------------------------------------
# TriMesh
# ---------------------------------------------------------------------------------------
def _float_array(owner: str, name: str, value, cols: int, rows: int | None) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError):
        raise TypeError(f"{owner}.{name}: expected a ({'V' if rows is None else rows}, {cols}) "
                        f"array of numbers, got {type(value).__name__}") from None
    want = f"({'V' if rows is None else rows}, {cols})"
    if arr.ndim != 2 or arr.shape[1] != cols or (rows is not None and arr.shape[0] != rows):
        raise ValueError(f"{owner}.{name}: expected shape {want}, got {arr.shape}")
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        row = int(np.flatnonzero(~finite)[0])
        raise ValueError(f"{owner}.{name}: row {row} is {arr[row].tolist()}; values must be "
                         f"finite (no NaN or Inf)")
    return np.ascontiguousarray(arr)


@dataclass(frozen=True, eq=False)
class TriMesh:
    """A triangle mesh as numpy arrays, validated on construction.

    Attributes:
        positions: (V, 3) float32 vertex positions (object space), finite.
        faces: (F, 3) uint32 vertex indices, ``F >= 1``, each in ``[0, V)``; counter-clockwise
            winding seen from the front (Mitsuba's face normal ``cross(p1 - p0, p2 - p0)``).
        uvs: (V, 2) float32 texture coordinates as Mitsuba holds them (v = 0 is the top row
            of an image texture), or ``None``.
        normals: (V, 3) float32 vertex normals, finite (unit length is not required: Mitsuba
            normalises the interpolated normal), or ``None`` (then consumers compute
            Mitsuba's angle-weighted vertex normals).

    Any array-like input is converted (copied when its dtype or layout differs).

    Raises:
        TypeError: an input is not numeric (``faces``: not integer).
        ValueError: a wrong shape, a non-finite value or an out-of-range index; the message
            names the field, what was received and what is accepted.
    """

    positions: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray | None = None
    normals: np.ndarray | None = None

    def __post_init__(self):
        pos = _float_array("TriMesh", "positions", self.positions, 3, None)
        nv = pos.shape[0]
        faces = np.asarray(self.faces)
        if faces.dtype.kind not in "iu":
            raise TypeError(f"TriMesh.faces: expected an integer array, got dtype {faces.dtype}")
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
            raise ValueError(f"TriMesh.faces: expected shape (F, 3) with F >= 1, got "
                             f"{faces.shape}")
        bad = (faces < 0) | (faces >= nv)
        if bad.any():
            f, k = (int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"TriMesh.faces: faces[{f}, {k}] = {int(faces[f, k])} is out of "
                             f"range for {nv} vertices (accepted: 0 <= index < {nv})")
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "faces", np.ascontiguousarray(faces, dtype=np.uint32))
        if self.uvs is not None:
            object.__setattr__(self, "uvs", _float_array("TriMesh", "uvs", self.uvs, 2, nv))
        if self.normals is not None:
            object.__setattr__(self, "normals",
                               _float_array("TriMesh", "normals", self.normals, 3, nv))

    @property
    def vertex_count(self) -> int:
        """V, the number of vertices."""
        return int(self.positions.shape[0])

    @property
    def face_count(self) -> int:
        """F, the number of triangles."""
        return int(self.faces.shape[0])

    def __repr__(self) -> str:
        extras = [n for n in ("uvs", "normals") if getattr(self, n) is not None]
        return (f"TriMesh({self.vertex_count} vertices, {self.face_count} faces"
                f"{', ' + ', '.join(extras) if extras else ''})")


def transform_mesh(mesh: TriMesh, matrix, tangents=None, tsign=None):
    """Bake an affine ``to_world`` into a mesh, its vertex tangents and their signs.

    Mitsuba's mesh loaders apply a shape's ``to_world`` to positions and normals but never to
    attributes, and a loaded mesh keeps no transform, so a mesh that carries
    ``vertex_tangent`` / ``vertex_tsign`` must be given in world space: transform it here and
    load it with an identity ``to_world`` (e.g. through :func:`to_mitsuba` or
    :func:`write_ply`).

    Args:
        mesh: the mesh in object space.
        matrix: (4, 4) affine object-to-world matrix (last row ``0 0 0 1``), invertible.
        tangents: (V, 3) vertex tangents (object space) or ``None``.
        tsign: (V,) signs in {-1, +1} or ``None``.

    Returns:
        ``(mesh', tangents', tsign')``: positions ``M p``; normals by the inverse transpose,
        normalised; tangents by the linear part ``L`` (tangents are surface directions),
        normalised; signs times ``sign(det L)``: a mirroring transform flips the handedness of
        ``(t, b, n)``, and ``b = w cross(n, t)`` must keep pointing along ``+dp/dv``.

    Raises:
        ValueError: ``matrix`` is not a finite invertible affine 4x4; bad tangent/sign shapes.
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4) or not np.isfinite(m).all() or not np.allclose(m[3], [0, 0, 0, 1]):
        raise ValueError(f"transform_mesh: matrix must be a finite affine (4, 4) array with last "
                         f"row 0 0 0 1; got shape {m.shape}")
    linear = m[:3, :3]
    det = float(np.linalg.det(linear))
    if not np.isfinite(det) or abs(det) < 1e-30:
        raise ValueError(f"transform_mesh: matrix is singular (det of its linear part = {det:g})")

    def unit(v):
        n = np.linalg.norm(v, axis=1, keepdims=True)
        return (v / np.where(n > 0, n, 1.0)).astype(np.float32)

    positions = (mesh.positions.astype(np.float64) @ linear.T + m[:3, 3]).astype(np.float32)
    normals = None
    if mesh.normals is not None:
        normals = unit(mesh.normals.astype(np.float64) @ np.linalg.inv(linear))
    out = TriMesh(positions, mesh.faces, mesh.uvs, normals)
    nv = mesh.vertex_count
    t_out = s_out = None
    if tangents is not None:
        t = _vertex_attribute("vertex_tangent", tangents, 3, nv, "transform_mesh")
        t_out = unit(t.astype(np.float64) @ linear.T)
    if tsign is not None:
        w = _vertex_attribute("vertex_tsign", tsign, 1, nv, "transform_mesh")
        s_out = (w.reshape(-1) * np.float32(np.sign(det))).astype(np.float32)
    return out, t_out, s_out


# ---------------------------------------------------------------------------------------
# Splitting vertices where corner tangents differ
# ---------------------------------------------------------------------------------------
def _mesh_normals(mesh: TriMesh) -> np.ndarray:
    """The mesh's normals, or Mitsuba's angle-weighted vertex normals when it has none."""
    if mesh.normals is not None:
        return mesh.normals
    from .tangents import vertex_normals

    return np.asarray(vertex_normals(mesh.positions, mesh.faces), dtype=np.float32)


def _coordinate_tangent(normals: np.ndarray) -> np.ndarray:
    """``coordinate_system(normalize(n))[0]`` (Mitsuba's choice of tangent when it has none)
    for (N, 3) normals; zero normals count as +z."""
    from .tangents import coordinate_system

    n = np.asarray(normals, dtype=np.float64)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 0, n / np.where(length > 0, length, 1.0), [0.0, 0.0, 1.0])
    return coordinate_system(n.astype(np.float32))[0]


def _check_corner_tangents(corner_tangents, face_count: int) -> tuple[np.ndarray, np.ndarray]:
    """Validated (C, 3) float32 unit tangents and (C,) float32 signs, ``C = 3 F``."""
    ct = np.asarray(corner_tangents, dtype=np.float32)
    if ct.shape != (face_count, 3, 4):
        raise ValueError(f"split_vertices: corner_tangents has shape {ct.shape}; expected "
                         f"(F, 3, 4) = ({face_count}, 3, 4), xyz tangent + w per corner")
    ct = ct.reshape(-1, 4)
    finite = np.isfinite(ct).all(axis=1)
    if not finite.all():
        c = int(np.flatnonzero(~finite)[0])
        raise ValueError(f"split_vertices: corner_tangents[{c // 3}, {c % 3}] = "
                         f"{ct[c].tolist()} is not finite")
    w = ct[:, 3]
    bad = np.flatnonzero((w != 1.0) & (w != -1.0))
    if bad.size:
        c = int(bad[0])
        raise ValueError(f"split_vertices: corner_tangents[{c // 3}, {c % 3}, 3] = {w[c]}; "
                         "the sign w must be -1 or +1")
    t = ct[:, :3]
    length = np.sqrt(np.einsum("ij,ij->i", t, t))
    bad = np.flatnonzero(~(length > 0) | ~np.isfinite(length))
    if bad.size:
        c = int(bad[0])
        raise ValueError(f"split_vertices: corner_tangents[{c // 3}, {c % 3}] = "
                         f"{t[c].tolist()}; tangents must have a non-zero, finite length")
    return t / length[:, None], np.ascontiguousarray(w)


def split_vertices(mesh: TriMesh, corner_tangents, *, angle_tol_deg: float = ANGLE_TOL_DEG,
                   return_source: bool = False):
    """Split vertices whose corners disagree on the tangent frame, so tangents become per vertex.

    The corners of one vertex are grouped into clusters; each cluster becomes one output
    vertex. Two corners of a vertex share a cluster when their signs ``w`` are equal and their
    tangent directions are within ``angle_tol_deg`` of the cluster's *reference* corner, the
    first corner of the cluster in corner order (face-major: corner ``(f, k)`` precedes
    ``(f, k + 1)`` and ``(f + 1, 0)``). Clusters are formed greedily: the first unassigned
    corner of each vertex starts a cluster that takes every unassigned corner matching it.

    Output vertices: the first cluster of vertex ``i`` keeps index ``i`` (so a mesh that
    needs no split comes back with identical arrays); further clusters are appended after
    the ``V`` original vertices, ordered by round, then by original vertex index. The
    result is deterministic. Positions, UVs and normals are copied from the original vertex.
    A mesh without normals gets Mitsuba's angle-weighted vertex normals
    (:func:`mi_normalmap.tangents.vertex_normals`) *before* splitting, because normals that
    Mitsuba recomputed on the split mesh would differ on both sides of every split.

    Vectorised: one pass over the remaining corners per round; the number of rounds is the
    largest number of clusters at one vertex.

    Args:
        mesh: the mesh the tangents were computed on.
        corner_tangents: (F, 3, 4) per-corner xyz tangent and sign ``w`` in {-1, +1}, as
            returned by :func:`mi_normalmap.tangents.corner_tangents`; tangents need not be
            unit (they are normalised).
        angle_tol_deg: tolerance in degrees, ``0 <= angle_tol_deg < 180`` (0 merges only
            corners whose normalised tangents are bit-identical).
        return_source: also return the original vertex index of every output vertex.

    Returns:
        ``(mesh', tangents, tsign)`` (plus ``source`` if asked): the split :class:`TriMesh`,
        (V', 3) float32 unit tangents (of each cluster's reference corner; a vertex used by no
        face gets ``coordinate_system(normal)[0]``), (V',) float32 signs in {-1, +1}
        (``+1`` for unused vertices), and (V',) int64 original vertex indices.

    Raises:
        ValueError: ``corner_tangents`` has the wrong shape, a non-finite value, a zero
            tangent or a sign other than +-1, or ``angle_tol_deg`` is negative or not finite.
    """
    if not isinstance(mesh, TriMesh):
        raise TypeError(f"split_vertices: mesh must be a TriMesh, got {type(mesh).__name__}")
    tol = float(angle_tol_deg)
    if not (np.isfinite(tol) and 0.0 <= tol < 180.0):
        raise ValueError(f"split_vertices: angle_tol_deg = {angle_tol_deg!r}; accepted: "
                         "0 <= angle_tol_deg < 180")
    tangent, w = _check_corner_tangents(corner_tangents, mesh.face_count)
    # Unit vectors a, b are within angle t of each other iff |a - b| <= 2 sin(t / 2); the
    # chord stays accurate for small angles, where 1 - cos(t) underflows float32.
    max_chord2 = np.float32((2.0 * np.sin(np.radians(tol) / 2.0)) ** 2)
    nv = mesh.vertex_count
    corner_vertex = mesh.faces.reshape(-1).astype(np.int64)          # (C,)
    # Work in "sorted space": corners grouped by vertex, in corner order within a vertex.
    key = corner_vertex.astype(np.int32) if nv < 2**31 else corner_vertex
    order = np.argsort(key, kind="stable")                           # (C,)
    sv, st, sw = corner_vertex[order], tangent[order], w[order]
    label_sorted = np.empty(order.size, dtype=np.int64)              # output vertex per corner
    rem = np.arange(order.size)                                      # unassigned, sorted space
    ref_pos, ref_labels = [], []
    next_label, first_round = nv, True
    while rem.size:
        rv = sv[rem]
        run_start = np.empty(rem.size, dtype=bool)
        run_start[:1] = True
        np.not_equal(rv[1:], rv[:-1], out=run_start[1:])
        starts = np.flatnonzero(run_start)
        run = np.cumsum(run_start) - 1                               # run index of each corner
        ref = rem[starts]                                            # reference corners
        if first_round:                                              # rem is every corner
            d = st - st[ref[run]]
            same_sign = sw == sw[ref[run]]
            new = rv[starts]                                         # cluster 0 keeps index
        else:
            d = st[rem] - st[ref[run]]
            same_sign = sw[rem] == sw[ref[run]]
            new = np.arange(next_label, next_label + starts.size)
            next_label += starts.size
        match = (np.einsum("ij,ij->i", d, d) <= max_chord2) & same_sign
        label_sorted[rem[match]] = new[run[match]]
        ref_pos.append(ref)
        ref_labels.append(new)
        rem = rem[~match]
        first_round = False
    label = np.empty_like(label_sorted)
    label[order] = label_sorted
    ref_corners = order[np.concatenate(ref_pos)] if ref_pos else np.zeros(0, np.int64)
    ref_labels = np.concatenate(ref_labels) if ref_labels else np.zeros(0, np.int64)

    source = np.arange(next_label, dtype=np.int64)
    source[ref_labels] = corner_vertex[ref_corners]
    normals = _mesh_normals(mesh)
    out_normals = normals[source]
    out_tangent = _coordinate_tangent(out_normals)                   # for unused vertices
    out_tangent[ref_labels] = tangent[ref_corners]
    out_sign = np.ones(next_label, dtype=np.float32)
    out_sign[ref_labels] = w[ref_corners]
    out = TriMesh(mesh.positions[source], label.reshape(-1, 3),
                  None if mesh.uvs is None else mesh.uvs[source], out_normals)
    if return_source:
        return out, out_tangent.astype(np.float32), out_sign, source
    return out, out_tangent.astype(np.float32), out_sign


# ---------------------------------------------------------------------------------------
# Mitsuba meshes
# ---------------------------------------------------------------------------------------
def _vertex_attribute(name: str, value, cols: int, nv: int, func: str) -> np.ndarray | None:
    if value is None:
        return None
    arr = np.asarray(value, dtype=np.float32)
    if cols == 1 and arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    want = (nv, cols) if cols > 1 else (nv,)
    if arr.shape != want:
        raise ValueError(f"{func}: {name} has shape {arr.shape}; expected {want} for a mesh "
                         f"with {nv} vertices")
    if not np.isfinite(arr).all():
        raise ValueError(f"{func}: {name} contains NaN or Inf")
    if cols == 1 and not np.isin(arr, (-1.0, 1.0)).all():
        bad = arr[~np.isin(arr, (-1.0, 1.0))][0]
        raise ValueError(f"{func}: {name} contains {bad}; accepted values: -1 and +1")
    return np.ascontiguousarray(arr)


def to_mitsuba(mesh: TriMesh, tangents=None, tsign=None, name: str = "mesh", *,
               face_normals: bool = False):
    """Build a ``mi.Mesh`` of the *active* Mitsuba variant from ``mesh``.

    Fills ``vertex_positions``, ``faces``, ``vertex_texcoords`` (if the mesh has UVs) and
    ``vertex_normals`` through ``mi.traverse`` and adds the attributes ``vertex_tangent``
    (dim 3) and ``vertex_tsign`` (dim 1) when given. A mesh without normals gets Mitsuba's
    own angle-weighted vertex normals (computed by ``Mesh.parameters_changed``, as the ``ply``
    and ``obj`` plugins compute them), unless ``face_normals=True`` (flat shading, like their
    ``face_normals`` option). The mesh has an identity ``to_world``: positions are used as
    given, and attributes are not transformed (Mitsuba never transforms them).

    Args:
        mesh: the mesh; to attach per-vertex tangents, first :func:`split_vertices`.
        tangents: (V, 3) tangents or ``None``.
        tsign: (V,) or (V, 1) signs in {-1, +1}, or ``None``.
        name: the Mitsuba shape's name (shown in its ``repr`` and error messages).
        face_normals: no vertex normals; only allowed for a mesh without normals.

    Returns:
        The ``mi.Mesh`` (add a BSDF with ``set_bsdf`` or put it into a scene dict).

    Raises:
        RuntimeError: no Mitsuba variant is active.
        ValueError: an attribute has the wrong shape, a non-finite value or a sign other
            than +-1, or ``face_normals=True`` for a mesh that has normals.
    """
    from .variant import require_variant

    mi = require_variant("to_mitsuba")
    if not isinstance(mesh, TriMesh):
        raise TypeError(f"to_mitsuba: mesh must be a TriMesh, got {type(mesh).__name__}")
    if face_normals and mesh.normals is not None:
        raise ValueError("to_mitsuba: face_normals=True but the mesh has vertex normals; "
                         "build the TriMesh with normals=None for flat shading")
    nv = mesh.vertex_count
    tangents = _vertex_attribute("tangents", tangents, 3, nv, "to_mitsuba")
    tsign = _vertex_attribute("tsign", tsign, 1, nv, "to_mitsuba")
    m = mi.Mesh(str(name), nv, mesh.face_count, has_vertex_normals=not face_normals,
                has_vertex_texcoords=mesh.uvs is not None)
    params = mi.traverse(m)
    buffers = {"vertex_positions": mesh.positions, "faces": mesh.faces}
    if mesh.uvs is not None:
        buffers["vertex_texcoords"] = mesh.uvs
    if mesh.normals is not None:
        buffers["vertex_normals"] = mesh.normals
    for key, arr in buffers.items():
        params[key] = type(params[key])(arr.reshape(-1))
    # With vertex normals allocated but not set, update() (Mesh.parameters_changed) makes
    # Mitsuba compute its angle-weighted vertex normals from the new positions.
    params.update()
    float_type = type(params["vertex_positions"])
    if tangents is not None:
        m.add_attribute("vertex_tangent", 3, float_type(tangents.reshape(-1)))
    if tsign is not None:
        m.add_attribute("vertex_tsign", 1, float_type(tsign))
    return m


# ---------------------------------------------------------------------------------------
# PLY
# ---------------------------------------------------------------------------------------
_UV_NAMES = (("u", "v"), ("texture_u", "texture_v"), ("s", "t"))
#: Suffix schemes Mitsuba's PLY loader groups into one attribute ``vertex_<prefix>``.
_SUFFIXES = (("x", "y", "z", "w"), ("r", "g", "b", "a"), ("0", "1", "2", "3"), ("1", "2", "3", "4"))


def write_ply(path, mesh: TriMesh, tangents=None, tsign=None) -> Path:
    """Write ``mesh`` as a binary little-endian PLY file that Mitsuba's ``ply`` plugin loads.

    Vertex properties, all ``float``: ``x y z``, then ``nx ny nz`` (if normals), ``u v`` (if
    UVs), ``tangent_x tangent_y tangent_z`` (if ``tangents``), ``tsign_x`` (if ``tsign``).
    Mitsuba loads the last two groups as the attributes ``vertex_tangent`` (dim 3) and
    ``vertex_tsign`` (dim 1). UVs are written as held (load with the default
    ``flip_tex_coords=false``). Faces: ``property list uchar int vertex_indices``. Atomic.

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
                                  comments=("written by mi-normalmap",))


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
    _, elements = plyio.read_ply_elements(path)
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
            uvs = np.stack([vertex[un], vertex[vn]], axis=1).astype(np.float32)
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
    tri, _ = fan_triangulate(lists.counts)
    faces = lists.values.astype(np.int64)[tri]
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
    """Read the triangles of an OBJ file as a :class:`TriMesh` (:func:`.objio.parse_obj`).

    Corners with different ``vt`` or ``vn`` at one position become distinct vertices; polygons
    are fans; negative indices, ``v//vn``, ``v/vt`` and ``v`` corners are supported.

    Args:
        path: the ``.obj`` file.
        flip_v: ``False`` (default) returns UVs as written in the file; ``True`` returns
            ``v -> 1 - v``, the UVs Mitsuba's ``obj`` plugin holds with its default
            ``flip_tex_coords=true``. Tangent signs ``w`` computed on the two differ in sign.

    Raises:
        FileNotFoundError, ValueError: see :func:`.objio.parse_obj`.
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


TANGENTS_HELP = """\
Compute per-corner tangent frames (xyz tangent + sign w, glTF/MikkTSpace convention:
bitangent = w * cross(normal, tangent)) for a triangle mesh, and write them where Mitsuba
or your own code can use them.

Formats, by extension: MESH in .obj, .ply, .npz; OUT in .ply or .npz.
  .ply  binary PLY with vertices split where corner tangents differ and the vertex
        properties tangent_x/_y/_z and tsign_x, which Mitsuba's ply plugin loads as the
        mesh attributes vertex_tangent (dim 3) and vertex_tsign (dim 1). Normals are always
        written (Mitsuba's angle-weighted ones if MESH has none), so that the split vertices
        keep the smooth shading of the original.
  .npz  the mesh as read (keys positions, faces, uvs, normals if present) plus tangents
        (F, 3, 4) float32, one xyz+w per face corner.
  OBJ has no place for tangents, so OUT cannot be .obj: write .ply (for Mitsuba) or .npz.

The v flip and the sign w: Mitsuba's obj plugin flips v on load by default
(flip_tex_coords=true, v -> 1 - v); its ply plugin does not. Tangents are computed in the
UVs as Mitsuba holds them, so by default an OBJ's v is flipped before computing
(--flip-v / --no-flip-v override this for any input). Flipping v mirrors the UV layout:
the tangent (along +u) is unchanged, but the bitangent (along +v) reverses, so every w
changes sign. The UVs written to OUT are the ones the tangents were computed in: a PLY
written from an OBJ holds the flipped v and must be loaded with flip_tex_coords=false
(the default), which renders exactly as the OBJ loaded with Mitsuba's defaults.
"""


def compute_tangents_file(in_path, out_path, method: str = "mikktspace", *,
                          flip_v: bool | None = None,
                          angle_tol_deg: float = ANGLE_TOL_DEG) -> TangentsFileResult:
    """Read a mesh, compute its tangents and write them (the ``mi-normalmap tangents`` verb).

    See :data:`TANGENTS_HELP` for the formats and the v-flip convention. ``.ply`` output is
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
    from . import tangents as _tangents

    in_path, out_path = Path(in_path), Path(out_path)
    _extension(in_path, "mesh", MESH_EXTENSIONS)
    if out_path.suffix.lower() == ".obj":
        raise ValueError(f"-o {out_path}: OBJ cannot store tangents; write .ply (Mitsuba loads "
                         "tangent_x/_y/_z and tsign_x as vertex_tangent and vertex_tsign) or "
                         ".npz (tangents (F, 3, 4))")
    out_ext = _extension(out_path, "-o", (".ply", ".npz"))
    methods = getattr(_tangents, "METHODS", None)
    if methods is not None and method not in methods:
        raise ValueError(f"--method {method!r}: unknown tangent method (accepted: "
                         f"{', '.join(methods)})")
    from ._stages import stage

    flip = (in_path.suffix.lower() == ".obj") if flip_v is None else bool(flip_v)
    with stage("parse"):
        mesh = read_mesh(in_path, flip_v=flip)
    with stage("tangents"):
        corner = np.asarray(_tangents.corner_tangents(mesh.positions, mesh.uvs, mesh.faces,
                                                      mesh.normals, method=method),
                            dtype=np.float32)
    if out_ext == ".npz":
        with stage("write"):
            write_npz(out_path, mesh, corner)
        count_out = mesh.vertex_count
    else:
        with stage("split"):
            split, t, s = split_vertices(mesh, corner, angle_tol_deg=angle_tol_deg)
        with stage("write"):
            write_ply(out_path, split, t, s)
        count_out = split.vertex_count
    return TangentsFileResult(out_path, method, flip, mesh.face_count, mesh.vertex_count,
                              count_out, int(np.count_nonzero(corner[..., 3] < 0)))
