"""Tangent frames for triangle meshes in Dr.Jit: per-face, Mitsuba's, smooth, MikkTSpace.

``corner_tangents(positions, uvs, faces, normals=None, method="mikktspace", *,
                  topology=None, backend=None) -> np.ndarray (F, 3, 4) float32``
    The main entry point, numpy in / numpy out (Dr.Jit arrays accepted).
``corner_tangents_dr(...) -> (tangent: Array3f [3F], sign: Float [3F])``
    Same math, Dr.Jit in / Dr.Jit out, differentiable w.r.t. positions and uvs.
``per_face``, ``vertex_normals``, ``gram_schmidt``, ``coordinate_system``.

Conventions: everything is in the space of ``positions``; UVs as Mitsuba holds them (its OBJ
loader flips v, its PLY loader does not; flipping v flips every ``w``); output ``[f, k]``
belongs to vertex ``faces[f, k]``; ``t`` is a unit vector orthogonal to the corner's unit
normal, ``w`` in {-1, +1}, bitangent ``b = w * cross(n, t)`` (``w = +1``: ``b`` along
``+dp/dv``; glTF's ``w`` is the negative, docs/tangents.md); ``normals=None`` means Mitsuba 3.9.1's angle-weighted vertex normals; float32
throughout. Methods (:data:`METHODS`): ``per_face`` (the chapter's ``1/det`` formula),
``mitsuba`` (Mitsuba's own ``sh_frame`` at the corner), ``average`` (angle-weighted smooth
tangents), ``mikktspace`` (grouping in :mod:`.topology`). Every method returns finite unit
frames for any finite input (fallback ``coordinate_system(n)[0]``); invalid input raises
``ValueError``. The backend choice is :func:`~.backend.resolve_backend`.

Why, with the formulas, the stability table, the kernels and their speed: docs/tangents.md.
"""
from __future__ import annotations

import drjit as dr
import numpy as np

from . import METHODS  # defined by the package, without Dr.Jit
from . import numpy_baseline as _np
from .backend import _is_jit, _jit, _types, _wrap, resolve_backend
from .inputs import check_arrays, check_mesh, same_faces
from .kernels import (_as_vec_dr, _check_finite_dr, _coordinate_system_dr, _device_topology,
                      _faces_dr, _finite_rows, _gram_schmidt_dr, _mikk_vertices_dr,
                      _packed_vertices, _per_face_dr, _require_nonzero, _same_faces_dr,
                      _tangents_dr, _tangents_mikktspace_dr, _unit_normals_dr,
                      _uv_anywhere, _vertex_normals_dr)
from .topology import (TangentTopology, build_topology, cache_get, cache_put,
                       clear_topology_cache, topology_key)

__all__ = [
    "METHODS",
    "clear_topology_cache",
    "coordinate_system",
    "corner_tangents",
    "corner_tangents_dr",
    "gram_schmidt",
    "per_face",
    "vertex_normals",
]



def coordinate_system(n):
    """Mitsuba 3.9.1's ``coordinate_system(n)`` (Duff et al. 2017, branchless ONB).

    Args:
        n: unit normals, a Dr.Jit ``Array3f`` or a numpy (..., 3) array.

    Returns:
        ``(s, t)`` of the same kind: ``(s, t, n)`` is right-handed orthonormal. ``sign`` is
        ``copysign(1, n.z)`` (``n.z = -0.0`` counts as negative, as in Mitsuba's C++).
    """
    if _is_jit(n):
        return _coordinate_system_dr(_types(type(n).__module__), n)
    return _np.coordinate_system(np.asarray(n, np.float32))


def gram_schmidt(t, n, w=1.0):
    """Gram-Schmidt re-orthogonalisation used by every method.

    ``T = normalize(t - dot(t, n) n)``, ``B = w cross(n, T)``.

    Args:
        t: tangents to orthogonalise (any length). n: unit normals. w: signs (+-1), scalar
            or per element. Dr.Jit ``Array3f``/``Float`` or numpy (..., 3)/(...,) arrays.

    Returns:
        ``(T, B)``: unit ``T`` orthogonal to ``n`` (to float32 precision: a second projection
        pass removes the first one's rounding) and ``B``. Where ``t`` is zero or within ~0.014
        degrees of ``+-n`` (``|t - (t.n)n| <= 2**-12 |t|``), ``T = coordinate_system(n)[0]``.
    """
    if _is_jit(t) or _is_jit(n):
        return _gram_schmidt_dr(_types(type(t if _is_jit(t) else n).__module__), t, n, w)
    t = np.asarray(t, np.float32)
    n = np.asarray(n, np.float32)
    return _np.gram_schmidt(t, n, np.broadcast_to(np.asarray(w, np.float32), t.shape[:-1]))


# ---------------------------------------------------------------------------------------
# Public mesh API
# ---------------------------------------------------------------------------------------
def _check_method(method, topology, where):
    if method not in METHODS:
        raise ValueError(f"{where}: method={method!r} is unknown; accepted: "
                         + ", ".join(METHODS))
    if topology is not None:
        if method != "mikktspace":
            raise ValueError(f"{where}: topology is only used by method='mikktspace' "
                             f"(got method={method!r}); pass topology=None")
        if not isinstance(topology, TangentTopology):
            raise ValueError(f"{where}: topology is a {type(topology).__name__}; expected a "
                             "TangentTopology (TangentTopology.build(...))")


def _check_topology(topology, F, V, where):
    """``topology`` was built for this mesh: V vertices and the faces ``F`` (F, 3) ints."""
    if not (topology.n_vertices == V and same_faces(F, topology.faces)):
        _topology_mismatch(topology, len(F), V, where)


def _topology_mismatch(topology, nF, V, where):
    raise ValueError(f"{where}: topology was built for V={topology.n_vertices}, "
                     f"F={topology.n_faces} with other faces than the given mesh "
                     f"(V={V}, F={nF}); rebuild it with TangentTopology.build")


def _check_topology_dr(ty, topology, fi, V, where):
    """:func:`_check_topology` for Dr.Jit faces ``fi`` [3F]: compared on the device."""
    nF = dr.width(fi) // 3
    if topology.n_vertices != V or topology.n_faces != nF:
        _topology_mismatch(topology, nF, V, where)
    if nF and not bool(_same_faces_dr(ty, fi, _device_topology(ty, topology)["fi"])[0]):
        _topology_mismatch(topology, nF, V, where)


def vertex_normals(positions, faces, *, backend: str | None = None) -> np.ndarray:
    """Vertex normals as Mitsuba 3.9.1 generates them at load (numpy (V, 3) float32).

    ``Mesh::recompute_vertex_normals``: every face adds its unit geometric normal times its
    interior angle at the vertex (Thuermer-Wuethrich); zero-area faces add nothing; the sum
    is normalised; a vertex without contributions gets Mitsuba's placeholder ``(1, 0, 0)``.

    Raises:
        ValueError: invalid mesh (see :func:`corner_tangents`).
    """
    P, _, F, _ = check_arrays(positions, None, faces, None, where="vertex_normals")
    be = resolve_backend(backend, positions, faces)
    if be == "numpy" or len(F) == 0:
        return _np.vertex_normals(P, F.astype(np.int64))
    ty = _jit(be, "vertex_normals")
    n = _vertex_normals_dr(ty, _wrap(ty.Float, P, copy=False, anywhere=True),
                           _wrap(ty.UInt32, F, copy=False, anywhere=True), len(P))
    return np.ascontiguousarray(np.asarray(n).T, np.float32)


def per_face(positions, uvs, faces, *, backend: str | None = None):
    """The chapter's per-triangle frame (numpy in / numpy out).

    Returns:
        ``(T, B, N, w)``: unit tangent and bitangent along the chapter's ``T`` and ``B``
        (F, 3), unit face normal ``N`` (F, 3), ``w = sign(dot(cross(N, T), B))`` (F,),
        float32. Where ``det == 0`` (or the tangent vanishes) ``T, B = coordinate_system(N)``;
        zero-area faces have ``N = (0, 0, 1)``. ``uvs=None``: ``T ~ p1 - p0``, ``B ~ p2 - p0``.
    """
    P, UV, F, _ = check_arrays(positions, uvs, faces, None, where="per_face")
    be = resolve_backend(backend, positions, uvs, faces)
    if be == "numpy" or len(F) == 0:
        return _np.per_face(P, UV, F.astype(np.int64))
    ty = _jit(be, "per_face")
    view = lambda T, a: _wrap(T, a, copy=False)  # noqa: E731
    t, b, n, w = _per_face_dr(ty, view(ty.Float, P), None if UV is None else view(ty.Float, UV),
                              view(ty.UInt32, F))
    as_np = lambda v: np.ascontiguousarray(np.asarray(v).T, np.float32)  # noqa: E731
    return as_np(t), as_np(b), as_np(n), np.asarray(w, np.float32)


def _corners_to_numpy(ty, t, w, index) -> np.ndarray:
    """(F, 3, 4) float32 from per-entry tangents ``t`` (``Array3f``), signs ``w`` and the
    corners' entries ``index`` (UInt32 [3F], None: one entry per corner).

    Entries are evaluated into an interleaved (x y z w) buffer, then one kernel gathers the
    corners' rows into the output, in its final layout; nested scatters have no literal
    size in the kernel, unlike ``np.asarray(Array3f)``, whose offsets ``k * 3F`` are
    compiled in. With ``index`` the rows travel as two 64-bit words (x y, z w: the same
    bits), which halves the gathers and the scatters (scalar stores on CPUs without
    AVX-512) of the corner kernel. The numpy result is a view of that buffer (no host copy
    on LLVM).
    """
    def interleaved(v, n, T, k):
        buf = dr.empty(T, k * n)
        # one nested scatter (buf[k i + j]): k flat scatters into one target would be
        # k kernels, each recomputing the tangent
        dr.scatter(buf, v, dr.arange(ty.UInt32, n))
        dr.eval(buf)
        return buf

    if index is None:
        out = interleaved(ty.Array4f(t.x, t.y, t.z, w), dr.width(w), ty.Float, 4)
        return np.asarray(out).reshape(-1, 3, 4)
    bits = lambda x: ty.UInt64(dr.reinterpret_array(ty.UInt32, x))  # noqa: E731
    words = ty.Array2u64(bits(t.x) | (bits(t.y) << 32), bits(t.z) | (bits(w) << 32))
    table = interleaved(words, dr.width(w), ty.UInt64, 2)
    out = interleaved(dr.gather(ty.Array2u64, table, index), dr.width(index), ty.UInt64, 2)
    return np.asarray(out).view(np.float32).reshape(-1, 3, 4)


def corner_tangents(positions, uvs, faces, normals=None, method: str = "mikktspace", *,
                    topology: TangentTopology | None = None,
                    backend: str | None = None) -> np.ndarray:
    """Per-corner tangent frames of a triangle mesh (numpy in / numpy out).

    Args:
        positions: (V, 3) vertex positions (any real dtype; computed in float32).
        uvs: (V, 2) texture coordinates as given (no v flip), or None (Mitsuba's no-UV
            fallback ``dp_du = p1 - p0``; MikkTSpace then welds on position and normal).
        faces: (F, 3) integer vertex indices.
        normals: (V, 3) vertex normals (normalised here) or None for Mitsuba's generated
            normals (:func:`vertex_normals`).
        method: one of :data:`METHODS` (see the module docstring).
        topology: a :class:`TangentTopology` of this mesh to reuse (``"mikktspace"`` only);
            built on the fly when None.
        backend: None, ``"llvm"``, ``"cuda"`` or ``"numpy"`` (see the module docstring).

    Accepts numpy arrays, sequences and Dr.Jit arrays (nested ``Array3f``-like, flat
    buffers such as Mitsuba's ``vertex_positions``, tensors).

    Returns:
        (F, 3, 4) float32: ``[f, k, :3]`` the unit tangent at corner k of face f (orthogonal
        to the corner's normal), ``[f, k, 3]`` the sign ``w`` in {-1, +1}; the bitangent is
        ``w * cross(n, t)``. On the LLVM backend the array is a view of Dr.Jit's output buffer
        (owned by the array; writable).

    Raises:
        ValueError: wrong dtype or shape (the message names the parameter, what it got and
            what is accepted), NaN or Inf (or values beyond float32), a negative or
            out-of-range face index, a zero-length normal, an unknown method or backend, a
            topology of another mesh.

    Cost on the JIT backends: on the host one ``isfinite`` pass per array, a min/max of the
    faces, for ``"mikktspace"`` a comparison with the topology's faces, and copies only of
    inputs that are not float32 / 32-bit ints or (UVs except for ``"mikktspace"``, faces)
    not 64-byte aligned; the normals are normalised and checked on the device; the kernels
    read the numpy buffers in place and write the result in its final layout
    (docs/tangents.md, "Speed").
    """
    where = "corner_tangents"
    _check_method(method, topology, where)
    be = resolve_backend(backend, positions, uvs, faces, normals)
    if be == "numpy":
        P, UV, F, N = check_mesh(positions, uvs, faces, normals, where=where)
        if len(F) == 0:
            return np.zeros((0, 3, 4), np.float32)
        N = N if N is not None else _np.vertex_normals(P, F)
        if method == "mikktspace":
            topology = _topology_for(topology, P, UV, F, N, where)
        return _np.corner_tangents(P, UV, F, N, method, topology)
    ty = _jit(be, where)
    # The caller's buffers are used in place where aligned: all is evaluated before return.
    view = lambda T, a, anywhere=False: _wrap(T, a, copy=False, anywhere=anywhere)  # noqa: E731
    # A mesh seen before (same content: topology_key) takes its topology from the cache.
    key, cached, packed = None, False, None
    if method == "mikktspace" and topology is None:
        arrays = check_arrays(positions, uvs, faces, normals, where=where, finite=False,
                              face_range=False)
        if len(arrays[2]) and arrays[3] is not None:
            # the vertex kernel needs no topology: launched first, it runs on Dr.Jit's
            # threads while this one hashes the arrays (its checks cover a cache hit; on a
            # miss the host checks below come first)
            packed = _pack_vertices(ty, view, *arrays, reuse=False, topology=None)
        if len(arrays[2]):
            key = topology_key(*arrays)
            topology = cache_get(key)
            cached = topology is not None
    # isfinite on the device (deferred: read at the end) unless a topology is built here;
    # with a topology also the faces: the kernels index with the topology's, and checked
    # against it on the device they are in range iff they equal it (a cached topology was
    # built from these very faces, checked then)
    on_device = method != "mikktspace" or topology is not None
    reuse = method == "mikktspace" and topology is not None and not cached
    if cached:
        P, UV, F, N = arrays
    else:
        P, UV, F, N = check_arrays(positions, uvs, faces, normals, where=where,
                                   finite=not on_device, face_range=not reuse)
    if len(F) == 0:
        return np.zeros((0, 3, 4), np.float32)
    V = len(P)
    if reuse and (topology.n_vertices != V or topology.faces.shape != F.shape):
        check_arrays(positions, uvs, faces, normals, where=where)     # range errors first
        _topology_mismatch(topology, len(F), V, where)
    if method == "mikktspace":
        if topology is None:
            if N is None:
                topology = build_topology(P, UV, F, _np.vertex_normals(P, F))
            else:                                    # normalised inside (compiled)
                topology = build_topology(P, UV, F, N, unit=False, where=where)
            if key is not None:
                cache_put(key, topology)
        if packed is None:
            packed = _pack_vertices(ty, view, P, UV, F, N, reuse=reuse, topology=topology)
        rows, all_ok = packed
        t, w, n, index = _tangents_mikktspace_dr(ty, _packed_vertices(ty, rows, UV is not None),
                                                 _device_topology(ty, topology))
        out = _corners_to_numpy(ty, _gram_schmidt_dr(ty, t, n, fast=True)[0], w, index)
    else:
        Pd = view(ty.Float, P, anywhere=True)
        finite = _finite_rows(ty, V, Pd, None if UV is None else view(ty.Float, UV))
        fi = view(ty.UInt32, F, anywhere=True)             # only gathered from
        if N is None:
            Nd = _vertex_normals_dr(ty, Pd, fi, V)
            all_ok = dr.all(finite, axis=None)
        else:
            Nd, all_ok = _unit_normals_dr(ty, view(ty.Float, N, anywhere=True), V, check=True,
                                          also=finite)
        UVd = None if UV is None else view(ty.Float, UV)
        out = _corners_to_numpy(ty, *_corner_tangents_dr(ty, Pd, UVd, fi, Nd, method, None))
    # The checks are read last (no synchronisation midway): NaN/Inf input reaches the kernels
    # harmlessly (the indices were checked on the host) and raises here.
    if all_ok is not None and not bool(all_ok[0]):
        check_arrays(positions, uvs, faces, normals, where=where)   # NaN/Inf, range: raises,
        if reuse:                                                   # naming the row
            _check_topology(topology, F, V, where)
        _require_nonzero(all_ok, where, host=N)                     # else: a zero normal
    return out


def _pack_vertices(ty, view, P, UV, F, N, *, reuse, topology):
    """Launch the MikkTSpace vertex kernel (:func:`_mikk_vertices_dr`): ``(rows, all_ok)``.

    ``all_ok`` folds in that positions and UVs are finite, and with ``reuse`` (a topology
    the caller holds) that ``F`` equals the topology's faces (compared on the device). With
    ``N`` None the normals are Mitsuba's, generated with the topology's faces."""
    V = len(P)
    Pd = view(ty.Float, P, anywhere=True)
    # read where it lies (no aligned copy of the caller's buffer)
    UVd = None if UV is None else _uv_anywhere(ty, view(ty.Float, UV, anywhere=True))
    finite = _finite_rows(ty, V, Pd, UVd)
    if reuse:
        fi = _device_topology(ty, topology)["fi"]
        finite = finite & _same_faces_dr(ty, view(ty.UInt32, F, anywhere=True), fi)
    if N is None:                                   # (only with a topology: checked faces)
        Nd = _vertex_normals_dr(ty, Pd, _device_topology(ty, topology)["fi"], V)
    else:
        Nd = view(ty.Float, N, anywhere=True)
    return _mikk_vertices_dr(ty, Pd, UVd, Nd, V, normalise=N is not None, check=True,
                             also=finite)


def _topology_for(topology, P, UV, F, N, where):
    if topology is None:
        return build_topology(P, UV, F, N)
    _check_topology(topology, F, len(P), where)
    return topology


def _corner_tangents_dr(ty, P, UV, fi, N, method, topology):
    """Orthogonalised tangents and signs per entry and the corners' entries (see
    :func:`_tangents_dr`): ``(t, w, index)``.

    ``N``: evaluated unit normals ``Array3f`` [V]. ``P``/``UV``: ``Array3f``/``Array2f`` or
    flat ``Float`` buffers (only gathered from). Nothing is evaluated here except the
    scatter targets of ``"average"`` and ``"mikktspace"``.
    """
    dev = _device_topology(ty, topology) if method == "mikktspace" else None
    t, w, n, index = _tangents_dr(ty, P, UV, fi, N, method, dev)
    t, _ = _gram_schmidt_dr(ty, t, n, fast=method == "mikktspace")
    return t, w, index


def _per_corner(ty, t, w, index):
    """Entries ``(t, w)`` expanded to corners (lazy gathers from the evaluated entries)."""
    if index is None:
        return t, w
    dr.eval(t, w)                    # one kernel (a gather would evaluate x, y, z, w apart)
    return dr.gather(ty.Array3f, t, index), dr.gather(ty.Float, w, index)


def corner_tangents_dr(positions, uvs, faces, normals=None, method: str = "mikktspace", *,
                       topology: TangentTopology | None = None, backend: str | None = None,
                       validate: bool = True):
    """:func:`corner_tangents` with Dr.Jit in and out, differentiable (AD backends).

    Args:
        positions: Dr.Jit ``Array3f`` (V), flat ``Float`` (3V, e.g. a Mitsuba mesh's
            ``vertex_positions`` parameter), tensor (V, 3), or an array-like.
        uvs: ``Array2f`` (V), flat ``Float`` (2V), tensor (V, 2), array-like, or None.
        faces: ``UInt32`` (3F) / ``Array3u`` / array-like (F, 3).
        normals: like ``positions``, or None (Mitsuba's generated normals, computed in Dr.Jit
            and differentiable w.r.t. positions).
        method, backend: as :func:`corner_tangents`.
        topology: required to be reused in a loop for ``"mikktspace"`` (built from the
            detached values when None, which costs a numpy pass per call).
        validate: check finiteness, index ranges, zero normals and that ``topology``'s faces
            are ``faces`` (a few reductions on the device); pass False inside an optimisation
            loop once the inputs are known to be valid (then only sizes are checked).

    Returns:
        ``(tangent, sign)``: ``Array3f`` and ``Float`` of width 3F, corner ``c = 3 f + k``,
        unevaluated. Gradients flow from ``tangent`` to ``positions``, ``uvs`` and
        ``normals``; ``sign`` is piecewise constant.

    Raises:
        ValueError: as :func:`corner_tangents` (finiteness only when ``validate``).
    """
    where = "corner_tangents_dr"
    _check_method(method, topology, where)
    be = resolve_backend(backend, positions, uvs, faces, normals)
    ty = _jit(be, where)
    P = _as_vec_dr(ty, positions, 3, "positions", where)
    V = dr.width(P)
    UV = None if uvs is None else _as_vec_dr(ty, uvs, 2, "uvs", where)
    if UV is not None and dr.width(UV) != V:
        raise ValueError(f"{where}: uvs has {dr.width(UV)} rows but positions has {V}; "
                         "expected one UV per vertex")
    fi = _faces_dr(ty, faces, V, where, validate)
    if validate:
        _check_finite_dr(ty, P, "positions", where)
        if UV is not None:
            _check_finite_dr(ty, UV, "uvs", where)
    if normals is None:
        N = _vertex_normals_dr(ty, P, fi, V)
    else:
        N = _as_vec_dr(ty, normals, 3, "normals", where)
        if dr.width(N) != V:
            raise ValueError(f"{where}: normals has {dr.width(N)} rows but positions has {V}")
        if validate:
            _check_finite_dr(ty, N, "normals", where)
        N, all_ok = _unit_normals_dr(ty, N, V, check=validate)
        _require_nonzero(all_ok, where)
    if dr.width(fi) == 0:
        return dr.zeros(ty.Array3f, 0), dr.zeros(ty.Float, 0)
    if method == "mikktspace":
        if topology is None:
            host = lambda v: None if v is None else np.asarray(dr.detach(v)).T  # noqa: E731
            topology = TangentTopology.build(host(P), host(UV), np.asarray(fi).reshape(-1, 3),
                                             None if normals is None else host(N))
        elif validate:
            _check_topology_dr(ty, topology, fi, V, where)
        elif topology.n_vertices != V or 3 * topology.n_faces != dr.width(fi):
            _topology_mismatch(topology, dr.width(fi) // 3, V, where)
    return _per_corner(ty, *_corner_tangents_dr(ty, P, UV, fi, N, method, topology))
