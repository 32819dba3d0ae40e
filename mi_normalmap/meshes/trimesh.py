"""TriMesh and what is done to it: transform, split by tangents, ``mi.Mesh`` with tangent attributes.

The pieces, in the order data flows through them::

    read_obj / read_ply / read_npz          ->  TriMesh (positions, faces, uvs, normals)
    tangents.corner_tangents(...)           ->  (F, 3, 4) per-corner tangent + sign w
    split_vertices(mesh, corner_tangents)   ->  TriMesh', (V', 3) tangents, (V',) tsign
    to_mitsuba(...) / write_ply(...)        ->  mi.Mesh / PLY with vertex_tangent, vertex_tsign

Conventions
-----------
* Spaces: every array is in the mesh's own (object) space. Mitsuba does **not** transform
  mesh attributes by ``to_world``, so ``vertex_tangent`` stays in object space.
* Tangent frame (MikkTSpace's sign): ``bitangent = tsign * cross(normal, tangent)`` along
  ``+dp/dv``, with ``tsign`` in {-1, +1} relative to the UVs *as Mitsuba holds them*; a glTF
  ``TANGENT.w`` is ``-tsign`` (docs/tangents.md, "Sign conventions").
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

import os
from dataclasses import dataclass

import numpy as np

from .. import tangents as _tangents   # lazy package: its modules load on first use
from ..variant import require_variant

__all__ = ["ANGLE_TOL_DEG", "SIGN_TOL", "TriMesh", "grid_faces", "split_vertices", "to_mitsuba",
           "transform_mesh"]

#: Default angle (degrees) below which two corner tangents at one vertex count as equal in
#: :func:`split_vertices`: far above float32 noise between two computations of the same
#: tangent (~1e-5 deg), far below anything visible or measured (MikkTSpace parity: 0.05 deg).
ANGLE_TOL_DEG = 0.01

#: How far from +-1 a tangent sign may be and still count as +-1 (:func:`to_mitsuba`,
#: :func:`~mi_normalmap.meshes.write_ply`, :func:`transform_mesh` snap it with ``np.sign``):
#: float32 rounding of a unit value written by another tool (0.99999994) is ~6e-8; 1e-3 leaves
#: room for 16-bit normalised encodings and refuses anything that is not meant as a sign.
SIGN_TOL = 1e-3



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
    # One flat reduction first (all(axis=1) over rows of 2-3 values is ~50x slower).
    if not np.isfinite(arr).all():
        row = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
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
        if int(faces.max()) >= nv or int(faces.min()) < 0:   # two reductions, no temporaries
            bad = (faces < 0) | (faces >= nv)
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

    @classmethod
    def _checked(cls, positions, faces, uvs=None, normals=None) -> "TriMesh":
        """A TriMesh of arrays already known to be valid (made from a validated mesh: float32
        and uint32, C-contiguous, right shapes, finite, indices in range): no checks, no
        copies. For code in this package that derives one mesh from another."""
        mesh = object.__new__(cls)
        for name, value in (("positions", positions), ("faces", faces), ("uvs", uvs),
                            ("normals", normals)):
            object.__setattr__(mesh, name, value)
        return mesh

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
        A mirroring transform (``det L < 0``) also reverses the winding of every face
        (corners 1 and 2 swapped; vertices keep their indices), as glTF prescribes: the face
        normal ``cross(p1 - p0, p2 - p0)`` then still points to the side the transformed
        normals point to, so tangents recomputed on ``mesh'`` agree with ``tangents'``.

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
    faces = mesh.faces if det > 0 else np.ascontiguousarray(mesh.faces[:, [0, 2, 1]])
    out = TriMesh(positions, faces, mesh.uvs, normals)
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

    return np.asarray(_tangents.vertex_normals(mesh.positions, mesh.faces), dtype=np.float32)


def _coordinate_tangent(normals: np.ndarray) -> np.ndarray:
    """``coordinate_system(normalize(n))[0]`` (Mitsuba's choice of tangent when it has none)
    for (N, 3) normals; zero normals count as +z."""

    n = np.asarray(normals, dtype=np.float64)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 0, n / np.where(length > 0, length, 1.0), [0.0, 0.0, 1.0])
    return _tangents.coordinate_system(n.astype(np.float32))[0]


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


def _split_args(mesh, angle_tol_deg) -> np.float32:
    """Checked arguments of :func:`split_vertices`: the float32 squared chord of the tolerance."""
    if not isinstance(mesh, TriMesh):
        raise TypeError(f"split_vertices: mesh must be a TriMesh, got {type(mesh).__name__}")
    tol = float(angle_tol_deg)
    if not (np.isfinite(tol) and 0.0 <= tol < 180.0):
        raise ValueError(f"split_vertices: angle_tol_deg = {angle_tol_deg!r}; accepted: "
                         "0 <= angle_tol_deg < 180")
    # Unit vectors a, b are within angle t of each other iff |a - b| <= 2 sin(t / 2); the
    # chord stays accurate for small angles, where 1 - cos(t) underflows float32.
    return np.float32((2.0 * np.sin(np.radians(tol) / 2.0)) ** 2)


def _split_kernels():
    """:mod:`._split_kernels` when Numba imports and ``MI_NORMALMAP_SPLIT`` is not ``numpy``."""
    if os.environ.get("MI_NORMALMAP_SPLIT", "").lower() == "numpy":
        return None
    try:
        from . import _split_kernels
    except ImportError:                                  # Numba missing
        return None
    return _split_kernels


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

    Compiled (Numba, :mod:`mi_normalmap.meshes._split_kernels`): one pass in corner order,
    O(corners) for meshes whose vertices have few clusters (no sort; a mesh that needs no
    split costs one comparison per corner and allocates only per-vertex arrays; the general
    kernels run when some vertex needs a second cluster). Without Numba a vectorised numpy version with
    the same result runs (one pass over the remaining corners per round).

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
    return _split_vertices(mesh, corner_tangents, angle_tol_deg, return_source, copy=True)


def _split_vertices(mesh: TriMesh, corner_tangents, angle_tol_deg, return_source, *, copy):
    """:func:`split_vertices`; ``copy=False``: a mesh that needs no split comes back with
    the input's own arrays (for a caller that only writes them out, such as
    :func:`mi_normalmap.meshes.compute_tangents_file`)."""
    k = _split_kernels()
    if k is None:
        return _split_vertices_numpy(mesh, corner_tangents, angle_tol_deg=angle_tol_deg,
                                     return_source=return_source)
    max_chord2 = _split_args(mesh, angle_tol_deg)
    ct = np.asarray(corner_tangents, dtype=np.float32)
    if ct.shape != (mesh.face_count, 3, 4):
        _check_corner_tangents(ct, mesh.face_count)                  # raises, naming the shape
    ct = np.ascontiguousarray(ct).reshape(-1, 4)
    n_corners, nv = ct.shape[0], mesh.vertex_count
    corner_vertex = mesh.faces.reshape(-1)
    # First the common case, no vertex splits: one pass, O(V) new memory (in a new process
    # every new array is paid in page faults: the general kernels' ~170 MB for 1M triangles
    # cost more than their work). Any corner that starts a second cluster: the general path.
    first_ref = np.empty(nv, np.int64)
    out_tangent = np.empty((nv, 3), np.float32)
    out_sign = np.empty(nv, np.float32)
    status = k.one_cluster_per_vertex(ct, corner_vertex, nv, max_chord2, first_ref,
                                      out_tangent, out_sign)
    if status == k.OK:
        normals = _mesh_normals(mesh)
        if copy:
            positions, out_normals = mesh.positions.copy(), normals.copy()
            uvs = None if mesh.uvs is None else mesh.uvs.copy()
            faces = mesh.faces.copy()
        else:
            positions, out_normals, uvs, faces = mesh.positions, normals, mesh.uvs, mesh.faces
        unused = np.flatnonzero(first_ref < 0)
        if unused.size:                                  # vertices no face uses
            out_tangent[unused] = _coordinate_tangent(out_normals[unused])
        out = TriMesh._checked(positions, faces, uvs, out_normals)
        if return_source:
            return out, out_tangent, out_sign, np.arange(nv)
        return out, out_tangent, out_sign
    if status == k.SPLIT:
        # Some vertices split (seams): per-vertex arrays for the first cluster of each vertex,
        # per-corner ones only for the corners that do not join it (``split_few``).
        status, labels, source, ref_corner, out_tangent, out_sign = k.split_few(
            ct, corner_vertex, nv, max_chord2)
        if status == k.OK:
            return _split_mesh(mesh, _mesh_normals(mesh), labels, source, ref_corner,
                               out_tangent, out_sign, return_source, same=False)
    tangent = np.empty((n_corners, 3), np.float32)
    w = np.empty(n_corners, np.float32)
    if k.unit_tangents(ct, tangent, w) != k.OK:        # numpy's checks name the corner
        tangent, w = _check_corner_tangents(ct.reshape(-1, 3, 4), mesh.face_count)
    ref_of_corner = np.empty(n_corners, np.int64)
    first_ref = np.empty(nv, np.int64)
    next_ref = np.empty(n_corners, np.int64)
    most = k.cluster_corners(corner_vertex, tangent, w, nv, max_chord2, ref_of_corner,
                             first_ref, next_ref, np.empty(nv, np.int64))
    labels, source, ref_corner, out_tangent, out_sign = k.number_clusters(
        corner_vertex, tangent, w, nv, most, ref_of_corner, first_ref, next_ref)
    # most <= 1: no vertex splits, so the same vertices, faces and order (copied)
    return _split_mesh(mesh, _mesh_normals(mesh), labels, source, ref_corner, out_tangent,
                       out_sign, return_source, same=most <= 1)


def _split_mesh(mesh, normals, labels, source, ref_corner, out_tangent, out_sign,
                return_source, *, same):
    """The split mesh from the compiled kernels' outputs (output vertex ``i`` is input vertex
    ``source[i]``; ``same``: the identity, so the arrays are copied instead of gathered);
    vertices no face uses get a tangent from their normal."""
    if same:
        positions, out_normals = mesh.positions.copy(), normals.copy()
        uvs = None if mesh.uvs is None else mesh.uvs.copy()
    else:
        positions, out_normals = mesh.positions[source], normals[source]
        uvs = None if mesh.uvs is None else mesh.uvs[source]
    unused = np.flatnonzero(ref_corner < 0)
    if unused.size:                                      # vertices no face uses
        out_tangent[unused] = _coordinate_tangent(out_normals[unused])
    out = TriMesh._checked(positions, labels.reshape(-1, 3), uvs, out_normals)
    if return_source:
        return out, out_tangent, out_sign, source
    return out, out_tangent, out_sign


def _split_vertices_numpy(mesh: TriMesh, corner_tangents, *,
                          angle_tol_deg: float = ANGLE_TOL_DEG, return_source: bool = False):
    """:func:`split_vertices` in vectorised numpy (without Numba; the tests' reference).

    Works in rounds: one pass over the remaining corners per round; the number of rounds is
    the largest number of clusters at one vertex.
    """
    max_chord2 = _split_args(mesh, angle_tol_deg)
    tangent, w = _check_corner_tangents(corner_tangents, mesh.face_count)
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
    if cols == 1:
        # Signs within rounding of +-1 (e.g. 0.99999 from a file or an interpolation) are
        # snapped to +-1; anything else is refused.
        off = np.abs(np.abs(arr) - 1.0) > SIGN_TOL
        if off.any():
            bad = arr[off][0]
            raise ValueError(f"{func}: {name} contains {bad}; accepted values: -1 and +1 "
                             f"(within {SIGN_TOL:g})")
        arr = np.sign(arr).astype(np.float32)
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
        tsign: (V,) or (V, 1) signs in {-1, +1} (values within :data:`SIGN_TOL` of +-1 are
            snapped to +-1), or ``None``.
        name: the Mitsuba shape's name (shown in its ``repr`` and error messages).
        face_normals: no vertex normals; only allowed for a mesh without normals.

    Returns:
        The ``mi.Mesh`` (add a BSDF with ``set_bsdf`` or put it into a scene dict).

    Raises:
        RuntimeError: no Mitsuba variant is active.
        ValueError: an attribute has the wrong shape, a non-finite value or a sign other
            than +-1, or ``face_normals=True`` for a mesh that has normals.
    """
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
    buffers = {"vertex_positions": mesh.positions, "faces": mesh.faces}
    if mesh.uvs is not None:
        buffers["vertex_texcoords"] = mesh.uvs
    if mesh.normals is not None:
        buffers["vertex_normals"] = mesh.normals
    # Mesh.add_attribute (3.9.1) takes a sequence of floats and converts it element by
    # element (1.5 M floats from a list made by tolist(): ~0.15 s + 0.1 s for tolist). A list
    # of one repeated 0.0 costs a fifth of that; the values then go in as one buffer copy
    # through mi.traverse, like the other buffers.
    for key, dim, arr in (("vertex_tangent", 3, tangents), ("vertex_tsign", 1, tsign)):
        if arr is not None:
            m.add_attribute(key, dim, [0.0] * (dim * nv))
            buffers[key] = arr
    params = mi.traverse(m)
    for key, arr in buffers.items():
        params[key] = type(params[key])(arr.reshape(-1))
    # With vertex normals allocated but not set, update() (Mesh.parameters_changed) makes
    # Mitsuba compute its angle-weighted vertex normals from the new positions.
    params.update()
    return m


def grid_faces(rows: int, cols: int, index, mirror_from: int | None = None) -> np.ndarray:
    """Two triangles per cell of a (rows x cols) vertex-index grid ``index(r, c)``.

    Cell ``(r, c)`` has corners ``a = (r, c)``, ``b = (r, c + 1)``, ``d = (r + 1, c)``,
    ``e = (r + 1, c + 1)``; its triangles are ``(a, d, b)`` and ``(b, d, e)`` (diagonal
    ``b``-``d``), or, for columns ``c >= mirror_from``, the mirror image ``(a, d, e)`` and
    ``(a, e, b)`` (diagonal ``a``-``e``). All are counter-clockwise when ``+c`` points to the
    viewer's right and ``+r`` down (rows run down the picture).
    """
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    r, c = r.ravel(), c.ravel()
    a, b, d, e = index(r, c), index(r, c + 1), index(r + 1, c), index(r + 1, c + 1)
    flip = np.zeros(r.shape, bool) if mirror_from is None else c >= mirror_from
    first = np.where(flip[:, None], np.stack([a, d, e], 1), np.stack([a, d, b], 1))
    second = np.where(flip[:, None], np.stack([a, e, b], 1), np.stack([b, d, e], 1))
    return np.concatenate([first, second]).astype(np.uint32)
