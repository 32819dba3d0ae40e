"""Tangent frames for triangle meshes in Dr.Jit: per-face, Mitsuba's, smooth, MikkTSpace.

API summary
-----------
``corner_tangents(positions, uvs, faces, normals=None, method="mikktspace", *,
                  topology=None, backend=None) -> np.ndarray (F, 3, 4) float32``
    The main entry point, numpy in / numpy out (Dr.Jit arrays accepted).
``corner_tangents_dr(...) -> (tangent: Array3f [3F], sign: Float [3F])``
    Same math, Dr.Jit in / Dr.Jit out, differentiable w.r.t. positions and uvs.
``TangentTopology.build(positions, uvs, faces, normals=None)``
    MikkTSpace's welding/grouping (numpy), reusable across calls and AD iterations.
``per_face``, ``vertex_normals``, ``gram_schmidt``, ``coordinate_system``,
``mitsuba_frame`` (mesh surface point -> Mitsuba's ``sh_frame``),
``mitsuba_shape_frame`` (rectangle / disk / sphere).

Conventions (all functions)
---------------------------
* **Spaces.** Everything is in the space of ``positions`` (object or world space of the
  mesh); tangents are not transformed. ``mitsuba_frame``/``mitsuba_shape_frame`` apply a
  shape's ``to_world`` first, as Mitsuba's loaders do, and return world-space frames.
* **UVs** are taken as given (no v flip): pass them as Mitsuba holds them (its OBJ loader
  flips v, its PLY loader does not). Flipping v mirrors every UV triangle, so every sign
  ``w`` flips while the tangents stay.
* **Corners.** Output ``[f, k]`` (or flat ``c = 3 f + k``) belongs to vertex ``faces[f, k]``.
* **Frame.** ``t`` (xyz) is a unit vector orthogonal to the corner's unit normal ``n``;
  ``w`` in {-1, +1}; the bitangent is ``b = w * cross(n, t)`` (glTF, MikkTSpace). ``w = +1``
  means that ``(t, b, n)`` with ``b`` along ``+dp/dv`` is right-handed.
* **Normals.** ``normals=None`` means the vertex normals Mitsuba 3.9.1 generates at load
  (:func:`vertex_normals`, angle weighted). Given normals are normalised first.
* **Precision.** float32 throughout (as Mitsuba and MikkTSpace); vectors are scaled by a
  power of two before they are squared, so huge (1e30) or tiny (1e-30) coordinates neither
  overflow nor underflow and the directions are bit-identical to unscaled arithmetic.

Methods (``METHODS``)
---------------------
``"per_face"``
    The LearnOpenGL chapter: ``E1 = p1 - p0``, ``E2 = p2 - p0``, ``dUV1 = uv1 - uv0``,
    ``dUV2 = uv2 - uv0``, ``f = 1 / (dU1 dV2 - dU2 dV1)``, ``T = f (dV2 E1 - dV1 E2)``,
    ``B = f (-dU2 E1 + dU1 E2)``, ``w = sign(dot(cross(N, T), B))`` with ``N`` the face
    normal; every corner of a face gets the face's ``T`` (Gram-Schmidt against the corner
    normal) and ``w``.
``"mitsuba"``
    Mitsuba 3.9.1's own shading frame evaluated at the corner: ``s = GS(dp_du)`` against the
    vertex normal, with Mitsuba's exact ``det == 0`` fallback ``coordinate_system(face n)``
    and its no-UV fallback ``dp_du = p1 - p0``; ``w = sign(dot(cross(n, s), dp_dv))`` is the
    handedness Mitsuba itself discards.
``"average"``
    Smooth per-vertex tangents the model-loader way: every face adds its unit ``dp_du`` and
    ``dp_dv`` directions to its three vertices weighted by the corner's interior angle (the
    weighting Mitsuba uses for vertex normals; faces with ``det == 0`` add nothing); the sum
    is Gram-Schmidt-orthogonalised against the vertex normal; ``w`` per vertex from the
    summed bitangent. Vertices are shared by index only (no welding): on a mirrored seam
    whose vertices are shared the two sides' tangents cancel and ``w`` is that of whichever
    side dominates the bitangent sum.
``"mikktspace"``
    MikkTSpace (``genTangSpaceDefault``): see :mod:`mi_normalmap._tangent_topology` for the
    grouping and its documented limits; per group the face tangents ``vOs`` are projected
    into the corner's tangent plane, normalised, weighted by the projected corner angle,
    summed and normalised; ``w`` from the group's UV orientation.

Robustness
----------
Every method returns finite unit tangents orthogonal to ``n`` with ``w`` in {-1, +1} for any
finite input: wherever a method's tangent is undefined (zero, or within ~0.014 degrees of
``+-n``) it falls back to ``coordinate_system(n)[0]``, Mitsuba's own choice for a zero
``dp_du``. Invalid input raises :class:`ValueError` (see :func:`corner_tangents`).

Backends
--------
``backend=None`` picks the backend of Dr.Jit input arrays, else the active Mitsuba variant's
(``llvm_*`` -> ``drjit.llvm.ad``, ``cuda_*`` -> ``drjit.cuda.ad``), else ``drjit.llvm.ad``
when Dr.Jit has an LLVM backend, else ``"numpy"`` (the numpy baseline in
:mod:`mi_normalmap._tangents_numpy`, numpy entry points only). Explicit values: ``"llvm"``,
``"cuda"``, ``"numpy"``. Importing this module does no work and never sets a variant.

Kernels (JIT backends)
----------------------
A warm call launches a fixed, small set of fused kernels (docs/tangents.md, "Speed"): one
that normalises the vertex normals, then ``per_face``/``mitsuba``: one over the corners;
``average``: faces (scatter-add into the vertices), vertices (Gram-Schmidt, sign), corners
(output); ``mikktspace``: contributing faces (each corner's projected, weighted tangent),
pairs (group sums by gathers, :class:`~._tangent_topology.SumPlan`; Gram-Schmidt), corners
(output). Nothing mesh-specific is compiled in: numpy buffers are handed over 64-byte
aligned (:func:`_wrap`), outputs are written by nested scatters (no ``k * n`` offsets),
counts are :func:`drjit.opaque`, and scatter-add targets of 65,536 entries or more are
padded to a power of two (:func:`_accumulator`). A repeated call, or one with a mesh of
other sizes (within the same octave above 65,536 vertices), compiles nothing
(``tests/test_tangents_kernels.py``).
"""
from __future__ import annotations

import importlib
import math
import sys
from types import SimpleNamespace

import numpy as np

from . import _tangents_numpy as _np
from ._tangent_inputs import (check_arrays, check_mesh, same_faces,
                              zero_normal_message)
from ._tangent_topology import (SENTINEL, TangentTopology, build_topology, cache_get,
                                cache_put, clear_topology_cache, topology_key)

__all__ = [
    "BACKENDS",
    "METHODS",
    "TangentTopology",
    "clear_topology_cache",
    "coordinate_system",
    "corner_tangents",
    "corner_tangents_dr",
    "gram_schmidt",
    "mitsuba_frame",
    "mitsuba_shape_frame",
    "per_face",
    "resolve_backend",
    "vertex_normals",
]

#: Tangent methods accepted by :func:`corner_tangents`.
METHODS = ("per_face", "mitsuba", "average", "mikktspace")
#: Explicit backend names (``None`` = automatic, see the module docstring).
BACKENDS = ("llvm", "cuda", "numpy")
#: Analytic Mitsuba shapes :func:`mitsuba_shape_frame` reproduces.
SHAPES = ("rectangle", "disk", "sphere")

_FLT_MIN = float(np.finfo(np.float32).tiny)
_GS_REL2 = float(_np.GS_REL) ** 2


# ---------------------------------------------------------------------------------------
# Backends
# ---------------------------------------------------------------------------------------
def _types(module_name: str) -> SimpleNamespace:
    m = importlib.import_module(module_name)
    return SimpleNamespace(name=module_name, Float=m.Float, UInt32=m.UInt32, Bool=m.Bool,
                           Array2f=m.Array2f, Array3f=m.Array3f, Array4f=m.Array4f,
                           ArrayXf=m.ArrayXf)


def _llvm_works() -> bool:
    """Whether Dr.Jit's LLVM backend runs here without aborting the process.

    ``dr.has_backend`` is not enough: with Debian 12's libLLVM 15 the backend loads and then
    aborts on the first ``dr.minimum``. :func:`mi_normalmap.variant.probe_backends` tries it in
    a child process (once per process, cached); it is the one place that knows.
    """
    from .variant import probe_backends

    return probe_backends().llvm_ok


def resolve_backend(backend: str | None = None, *arrays) -> str:
    """The backend a call will use: ``"llvm"``, ``"cuda"`` or ``"numpy"`` (see module doc).

    Raises:
        ValueError: unknown ``backend``, a JIT backend Dr.Jit does not have here, or Dr.Jit
            input arrays of another backend than the one asked for.
    """
    import drjit as dr

    found = None
    for a in arrays:
        if dr.is_array_v(a) and dr.is_jit_v(a):
            found = "cuda" if dr.backend_v(a) == dr.JitBackend.CUDA else "llvm"
            break
    if backend is not None:
        if backend not in BACKENDS:
            raise ValueError(f"backend={backend!r}: unknown; accepted: None, "
                             + ", ".join(map(repr, BACKENDS)))
        if found is not None and backend != found:
            raise ValueError(f"backend={backend!r} but the inputs are Dr.Jit {found} arrays; "
                             f"pass backend=None or {found!r}")
    else:
        backend = found
    if backend is None:
        mi = sys.modules.get("mitsuba")
        variant = mi.variant() if mi is not None else None
        if variant and variant.startswith(("llvm_", "cuda_")):
            backend = variant.split("_", 1)[0]
        elif _llvm_works():
            backend = "llvm"
        else:
            backend = "numpy"
    elif backend == "llvm" and found is None and not _llvm_works():
        from .variant import probe_backends

        raise ValueError(f"backend='llvm': {probe_backends().message}")
    if backend != "numpy":
        jb = dr.JitBackend.LLVM if backend == "llvm" else dr.JitBackend.CUDA
        if not dr.has_backend(jb):
            raise ValueError(f"backend={backend!r}: Dr.Jit has no {backend} backend on this "
                             "machine; use backend='numpy' (or 'llvm')")
    return backend


def _jit(backend: str, where: str) -> SimpleNamespace:
    if backend == "numpy":
        raise ValueError(f"{where}: needs a Dr.Jit JIT backend ('llvm' or 'cuda'); "
                         "the numpy backend only serves the numpy entry points")
    return _types(f"drjit.{backend}.ad")


# ---------------------------------------------------------------------------------------
# Dr.Jit vector helpers (ty = types namespace; v = Array3f)
# ---------------------------------------------------------------------------------------
#: Byte alignment of the host buffers handed to Dr.Jit (see :func:`_wrap`).
_ALIGN = 64


def _aligned(arr: np.ndarray, align: int = _ALIGN, *, copy: bool) -> np.ndarray:
    """``arr`` C-contiguous at an ``align``-byte aligned address.

    Returns ``arr`` itself when it already is and ``copy`` is False, else an aligned copy
    (one ``memcpy``-like pass).
    """
    arr = np.ascontiguousarray(arr)
    if not copy and arr.ctypes.data % align == 0:
        return arr
    buf = np.empty(arr.nbytes + align, np.uint8)
    off = -buf.ctypes.data % align
    out = buf[off:off + arr.nbytes].view(arr.dtype).reshape(arr.shape)
    out[...] = arr
    return out


_NP_DTYPE = {"Float32": np.float32, "UInt32": np.uint32, "Bool": np.bool_}


def _wrap(Type, arr, *, copy: bool = True, anywhere: bool = False):
    """A flat Dr.Jit array (``Float``, ``UInt32`` or ``Bool``) holding numpy ``arr``.

    On the LLVM backend ``Type(ndarray)`` does not copy: the array wraps the numpy buffer and
    keeps a reference to it. Whether that buffer is 64-byte aligned is compiled into the
    kernels that read it (Dr.Jit 1.5: aligned vector loads where a kernel reads it at its own
    index; packet gathers of 2 or 4 consecutive floats, e.g. a UV pair, only from an aligned
    buffer), so a buffer of the other kind would compile those kernels again (measured
    60-200 ms each). Buffers are therefore always handed over 64-byte aligned; numpy's own
    allocations usually are not (16 bytes), so that costs one copy (~0.1 ms per MB).

    Args:
        arr: numpy array of any shape (flattened, C order) and a dtype castable to Type's.
        copy: always wrap a private copy, so that lazily evaluated results never see later
            changes to the caller's array (False: wrap ``arr``'s own buffer when it is
            aligned; only for results that are evaluated before the call returns).
        anywhere: with ``copy=False``, wrap ``arr``'s buffer whatever its alignment: for
            buffers that kernels only gather single values or 3 consecutive floats from
            (faces, positions, normals; :func:`_read_anywhere`), which Dr.Jit compiles alike
            at any alignment (no 3-float packets; checked by
            ``tests/test_tangents_kernels.py`` with misaligned inputs).
    """
    import drjit as dr

    dtype = _NP_DTYPE[dr.type_v(Type).name]
    arr = np.asarray(arr).reshape(-1)
    if arr.dtype != dtype:
        arr, copy = arr.astype(dtype), False              # astype made a private copy
    if copy or not anywhere:
        arr = _aligned(arr, _ALIGN, copy=copy)
    return Type(np.ascontiguousarray(arr))


def _up(Type, arr):
    """A Dr.Jit array of numpy ``arr``, private and aligned (see :func:`_wrap`).

    ``Type`` is flat (``Float``, ``UInt32``, ``Bool``; ``arr`` of any shape, flattened) or
    nested (``Array2f``/``Array3f``; ``arr`` (n, cols), one aligned buffer per column).
    """
    import drjit as dr

    if dr.depth_v(Type) > 1:
        arr = np.asarray(arr)
        return Type(*[_wrap(dr.value_t(Type), arr[:, k]) for k in range(arr.shape[1])])
    return _wrap(Type, arr)


def _read_anywhere(ty, x):
    """``x`` (flat or nested) re-read by gathers at ``arange ^ opaque(0)``, lazily.

    Dr.Jit turns ``gather(x, arange(n))`` into a contiguous load, which compiles the
    alignment of ``x``'s buffer into the kernel (see :func:`_wrap`); the opaque zero keeps
    it a gather, so a caller's buffer of any alignment gives the same kernel (for inputs
    that kernels would otherwise read at their own index: faces, nested normals).
    """
    import drjit as dr

    i = dr.arange(ty.UInt32, dr.width(x)) ^ dr.opaque(ty.UInt32, 0)
    if dr.depth_v(x) > 1:
        return type(x)(*[dr.gather(type(c), c, i) for c in x])
    return dr.gather(type(x), x, i)


def _pow2_inv(ty, x):
    """``2**-floor(log2(x))`` (exact, clamped to 2**+-126) for detached float32 ``x >= 0``."""
    import drjit as dr

    e = (dr.reinterpret_array(ty.UInt32, dr.detach(x)) >> 23) & 0xFF
    e = dr.minimum(dr.maximum(e, 1), 253)
    return dr.reinterpret_array(ty.Float, (254 - e) << 23)


def _max3(v):
    import drjit as dr

    a = dr.abs(dr.detach(v))
    return dr.maximum(dr.maximum(a.x, a.y), a.z)


def _cross(ty, a, b):
    """Cross product without fused multiply-adds, so that ``cross(a, a)`` is exactly zero
    (``dr.cross`` uses ``fmsub``, whose rounding residue normalises to a random direction)."""
    return ty.Array3f(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x)


def _dot(a, b):
    """Dot product evaluated ``x x' + y y' + z z'`` without fused multiply-adds (as numpy and
    MikkTSpace do), so sign decisions on degenerate frames match the numpy baseline."""
    return a.x * b.x + a.y * b.y + a.z * b.z


def _normalize(ty, v):
    """(v / |v|, ok) where some ``|v_i| > FLT_MIN``; ``v`` unchanged elsewhere (VNotZero)."""
    import drjit as dr

    m = _max3(v)
    ok = m > _FLT_MIN
    u = v * _pow2_inv(ty, m)
    inv = 1.0 / dr.sqrt(dr.select(ok, dr.squared_norm(u), 1.0))
    return dr.select(ok, u * inv, v), ok


def _normalize_exact(ty, v):
    """:func:`_normalize` with the numpy baseline's arithmetic (``x x + y y + z z`` without
    fused multiply-adds): bit-identical to :func:`~._tangents_numpy.normalize`, so that
    normals normalised on the device equal the ones :class:`TangentTopology` welded."""
    import drjit as dr

    m = _max3(v)
    ok = m > _FLT_MIN
    u = v * _pow2_inv(ty, m)
    inv = 1.0 / dr.sqrt(dr.select(ok, _dot(u, u), 1.0))
    return dr.select(ok, u * inv, v), ok


def _safe_angle_grad(ty, a, b):
    """``atan2(|a x b|, a.b)`` with a finite gradient everywhere (used for gradients only)."""
    import drjit as dr

    c = _cross(ty, a, b)
    return dr.atan2(dr.sqrt(dr.maximum(dr.squared_norm(c), 1e-30)), dr.dot(a, b))


def _angle(ty, a, b, *, mikk: bool):
    """Angle between (normalised) ``a`` and ``b``: MikkTSpace's ``acos(clamp(dot))`` or
    Dr.Jit's ``unit_angle`` (Mitsuba's vertex normals); gradients from a stable formula."""
    import drjit as dr

    if mikk:
        value = dr.acos(dr.clip(dr.dot(a, b), -1.0, 1.0))
    else:
        value = dr.unit_angle(a, b)
    return dr.replace_grad(value, _safe_angle_grad(ty, a, b))


def _coordinate_system_dr(ty, n):
    import drjit as dr

    sign = dr.copysign(1.0, n.z)
    a = -1.0 / (sign + n.z)
    b = n.x * n.y * a
    s = ty.Array3f(n.x * n.x * a * sign + 1.0, b * sign, -n.x * sign)
    t = ty.Array3f(b, dr.fma(n.y, n.y * a, sign), -n.y)
    return s, t


def _gram_schmidt_dr(ty, t, n, w=None):
    import drjit as dr

    ts = t * _pow2_inv(ty, _max3(t))
    p = ts - dr.dot(ts, n) * n
    fallback = dr.squared_norm(dr.detach(p)) <= _GS_REL2 * dr.squared_norm(dr.detach(ts))
    u, _ = _normalize(ty, p)
    u, _ = _normalize(ty, u - dr.dot(u, n) * n)
    u = dr.select(fallback, _coordinate_system_dr(ty, n)[0], u)
    b = _cross(ty, n, u)
    return u, (b if w is None else w * b)


#: Scatter-add targets narrower than this use plain atomics (``ReduceMode.Direct``): the
#: kernel does not depend on the target's width, so meshes of any size share it.
_EXPAND_MIN = 1 << 16


def _accumulator(ty, n: int):
    """A zero ``Array3f`` scatter-add target for ``n`` entries and the reduction mode for it.

    Below :data:`_EXPAND_MIN` entries: width ``n``, atomics. From there on Dr.Jit's default
    (on LLVM a private copy of the target per thread, reduced afterwards: ~1.2-1.7x faster
    than atomics at 1M faces, measured), whose kernel has the target's width compiled in;
    the target is padded to the next power of two, so that one kernel serves every mesh of
    that octave (at most 2x the accumulator memory; 5% for the 1M-face torus).
    """
    import drjit as dr

    if n < _EXPAND_MIN:
        return dr.zeros(ty.Array3f, n), dr.ReduceMode.Direct
    return dr.zeros(ty.Array3f, 1 << (n - 1).bit_length()), dr.ReduceMode.Auto


def _sign(ty, x):
    import drjit as dr

    return dr.select(dr.detach(x) < 0, ty.Float(-1.0), ty.Float(1.0))


# ---------------------------------------------------------------------------------------
# Public helpers that accept numpy or Dr.Jit arrays
# ---------------------------------------------------------------------------------------
def _is_jit(x) -> bool:
    import drjit as dr

    return dr.is_array_v(x) and dr.is_jit_v(x)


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
# Dr.Jit mesh kernels (inputs already validated / converted)
# ---------------------------------------------------------------------------------------
def _face_vertices(ty, fi, nf):
    import drjit as dr

    base = dr.arange(ty.UInt32, nf) * 3
    return [dr.gather(ty.UInt32, fi, base + k) for k in range(3)]


def _vertex_normals_dr(ty, P, fi, V):
    import drjit as dr

    nf = dr.width(fi) // 3
    idx = _face_vertices(ty, fi, nf)
    p = [dr.gather(ty.Array3f, P, i) for i in idx]
    e0, _ = _normalize(ty, p[1] - p[0])
    e1, _ = _normalize(ty, p[2] - p[0])
    n, ok = _normalize(ty, _cross(ty, e0, e1))
    acc, mode = _accumulator(ty, V)
    for k in range(3):
        a, _ = _normalize(ty, p[(k + 1) % 3] - p[k])
        b, _ = _normalize(ty, p[(k + 2) % 3] - p[k])
        dr.scatter_add(acc, n * _angle(ty, a, b, mikk=False), idx[k], ok, mode=mode)
    dr.eval(acc)                              # a pending scatter target cannot be read lazily
    if dr.width(acc) != V:                    # padded (see _accumulator)
        acc = dr.gather(ty.Array3f, acc, dr.arange(ty.UInt32, V))
    nv, okv = _normalize(ty, acc)
    nv = dr.select(okv, nv, ty.Array3f(1, 0, 0))
    dr.eval(nv)                               # one kernel (gathers would evaluate x, y, z apart)
    return nv


def _unit_normals_dr(ty, N, V: int, *, check: bool, also=None):
    """Given vertex normals normalised on the device: ``(n, all_ok)``.

    Args:
        N: ``Array3f`` [V] or a flat ``Float`` [3V] (x0 y0 z0 x1 ...; only gathered from).
        check: also launch the reduction ``all_ok`` (Bool [1]: every normal is finite and
            non-zero, and ``also`` holds), else ``all_ok`` is None. It is not read here
            (reading it synchronises): read it once the rest of the work is launched.
        also: None or a lazy Bool [V] folded into ``all_ok`` (:func:`_finite_rows`).

    Returns:
        ``n``: ``Array3f`` [V], evaluated (one kernel, bit-identical to the numpy baseline's
        normalisation).
    """
    import drjit as dr

    if dr.depth_v(N) == 1:
        N = dr.gather(ty.Array3f, N, dr.arange(ty.UInt32, V))
    else:
        N = _read_anywhere(ty, N)
    n, ok = _normalize_exact(ty, N)
    if not check:
        dr.eval(n)
        return n, None
    ok &= dr.all(dr.isfinite(N))
    if also is not None:
        ok &= also
    dr.eval(n, ok)                                  # one kernel
    return n, dr.all(ok, axis=None)


def _same_faces_dr(ty, F, fi):
    """Bool [1], launched: the flat faces ``F`` [3F] equal ``fi`` [3F] (3-wide gathers, so
    that ``F``'s alignment does not matter)."""
    import drjit as dr

    f = dr.arange(ty.UInt32, dr.width(fi) // 3)
    eq = [dr.gather(ty.UInt32, F, 3 * f + k) == dr.gather(ty.UInt32, fi, 3 * f + k)
          for k in range(3)]
    return dr.all(eq[0] & eq[1] & eq[2], axis=None)


def _finite_rows(ty, V: int, P, UV):
    """Bool [V], lazy: vertex v's position (and UV) are finite. ``P``/``UV``: flat ``Float``
    buffers [3V]/[2V] (or None), gathered from, so their alignment does not matter."""
    import drjit as dr

    v = dr.arange(ty.UInt32, V)
    ok = dr.all(dr.isfinite(dr.gather(ty.Array3f, P, v)))
    if UV is not None:
        ok &= dr.all(dr.isfinite(dr.gather(ty.Array2f, UV, v)))
    return ok


def _require_nonzero(all_ok, where: str, host=None) -> None:
    """Raise the zero-normal ValueError unless ``all_ok`` (see :func:`_unit_normals_dr`);
    ``host``: the (V, 3) numpy normals, to name the first bad row in the message."""
    if all_ok is None or bool(all_ok[0]):
        return
    if host is not None:
        raise ValueError(zero_normal_message(host, where))
    raise ValueError(f"{where}: normals has a zero-length normal; expected non-zero vertex "
                     "normals (or normals=None)")


def _uv_frame_dr(ty, p, q):
    """Per-face unit dp_du / dp_dv directions (Mitsuba's formula) and Mitsuba's det."""
    import drjit as dr

    dp0, dp1 = p[1] - p[0], p[2] - p[0]
    if q is None:
        du, _ = _normalize(ty, dp0)
        dv, _ = _normalize(ty, dp1)
        return du, dv, ty.Float(1.0)
    duv0, duv1 = q[1] - q[0], q[2] - q[0]
    det = dr.fma(duv0.x, duv1.y, -(duv0.y * duv1.x))
    sg = _sign(ty, det)
    ua = dr.abs(dr.detach(duv0))
    ub = dr.abs(dr.detach(duv1))
    us = _pow2_inv(ty, dr.maximum(dr.maximum(ua.x, ua.y), dr.maximum(ub.x, ub.y)))
    ps = _pow2_inv(ty, dr.maximum(_max3(dp0), _max3(dp1)))
    a0, a1 = duv0 * us, duv1 * us
    e0, e1 = dp0 * ps, dp1 * ps
    du, _ = _normalize(ty, sg * (a1.y * e0 - a0.y * e1))
    dv, _ = _normalize(ty, sg * (a0.x * e1 - a1.x * e0))
    return du, dv, det


def _face_normal_dr(ty, p):
    import drjit as dr

    e0, _ = _normalize(ty, p[1] - p[0])
    e1, _ = _normalize(ty, p[2] - p[0])
    n, ok = _normalize(ty, _cross(ty, e0, e1))
    return dr.select(ok, n, ty.Array3f(0, 0, 1))


def _per_face_dr(ty, P, UV, fi):
    """Chapter frame per face: unit T, B, face normal N (Array3f [F]) and w (Float [F])."""
    import drjit as dr

    idx = _face_vertices(ty, fi, dr.width(fi) // 3)
    return _per_face_from(ty, [dr.gather(ty.Array3f, P, i) for i in idx],
                          None if UV is None else [dr.gather(ty.Array2f, UV, i) for i in idx])


def _per_face_from(ty, p, q):
    import drjit as dr

    n = _face_normal_dr(ty, p)
    t, b, det = _uv_frame_dr(ty, p, q)
    bad = (det == 0) | (_max3(t) == 0) | (_max3(b) == 0)
    cs, ct = _coordinate_system_dr(ty, n)
    t = dr.select(bad, cs, t)
    b = dr.select(bad, ct, b)
    return t, b, n, _sign(ty, _dot(_cross(ty, n, t), b))


def _mitsuba_dp_dr(ty, p, q):
    import drjit as dr

    n = _face_normal_dr(ty, p)
    du, dv, det = _uv_frame_dr(ty, p, q)
    cs, ct = _coordinate_system_dr(ty, n)
    bad = det == 0
    return dr.select(bad, cs, du), dr.select(bad, ct, dv)


def _corner_faces(ty, fi):
    """For each corner c = 3 f + k: the three vertex indices of its face f, in face order."""
    import drjit as dr

    f3 = (dr.arange(ty.UInt32, dr.width(fi)) // 3) * 3
    return [dr.gather(ty.UInt32, fi, f3 + k) for k in range(3)]


def _gather_sum(ty, rows, table):
    """Row sums by a :class:`SumPlan` table: ``sum_j rows[table[j]]`` (Array3f, lazy).

    ``rows``: flat ``Float`` buffer of x y z rows; ``table``: ``SUM_WIDTH`` UInt32 arrays,
    :data:`SENTINEL` slots skipped (masked gathers)."""
    import drjit as dr

    total = None
    for idx in table:
        v = dr.gather(ty.Array3f, rows, idx, idx != SENTINEL)
        total = v if total is None else total + v
    return total


def _rows(ty, v):
    """``Array3f`` ``v`` evaluated into a flat interleaved buffer (x y z per row)."""
    import drjit as dr

    buf = dr.empty(ty.Float, 3 * dr.width(v))
    dr.scatter(buf, v, dr.arange(ty.UInt32, dr.width(v)))
    dr.eval(buf)
    return buf


def _tangents_mikktspace_dr(ty, P, UV, N, dev):
    """MikkTSpace: one kernel over the contributing faces writes each corner's projected,
    angle-weighted tangent; the group sums are gathers by the topology's :class:`SumPlan`
    (deterministic; no scatter-reduction), fused into the kernel over its pairs (the
    result's entries). Faces come from the topology."""
    import drjit as dr

    fc, fi, G = dev["contrib"], dev["fi"], dev["n_groups"]
    g = dev["pair_group"]
    nc = dr.width(fc)
    if nc:
        idx = [dr.gather(ty.UInt32, fi, fc * 3 + k) for k in range(3)]
        p = [dr.gather(ty.Array3f, P, i) for i in idx]
        if UV is None:
            vos = p[1] - p[0]
        else:
            q = [dr.gather(ty.Array2f, UV, i) for i in idx]
            t21, t31 = q[1] - q[0], q[2] - q[0]
            vos = t31.y * (p[1] - p[0]) - t21.y * (p[2] - p[0])
        vos, _ = _normalize(ty, vos)
        vos = vos * dev["fsign"]
        contrib = []
        for k in range(3):
            n = dr.gather(ty.Array3f, N, idx[k])
            t, _ = _normalize(ty, vos - dr.dot(n, vos) * n)
            v1 = p[(k + 2) % 3] - p[k]
            v2 = p[(k + 1) % 3] - p[k]
            v1, _ = _normalize(ty, v1 - dr.dot(n, v1) * n)
            v2, _ = _normalize(ty, v2 - dr.dot(n, v2) * n)
            c = t * _angle(ty, v1, v2, mikk=True)
            contrib += [c.x, c.y, c.z]
        # one nested scatter: rows[3 (3 i + k) + xyz], i.e. row 3 i + k = corner k of face i
        rows = dr.empty(ty.Float, 9 * nc)
        dr.scatter(rows, ty.ArrayXf(contrib), dr.arange(ty.UInt32, nc))
        dr.eval(rows)
        for table in dev["tables"][:-1]:      # chunked levels (groups of > SUM_WIDTH corners)
            rows = _rows(ty, _gather_sum(ty, rows, table))
        s = _gather_sum(ty, rows, dev["tables"][-1])
    else:                                     # no contributing face: all defaults
        s = dr.zeros(ty.Array3f, dr.width(g))
    t, _ = _normalize(ty, s)
    # G opaque, so that the kernel does not depend on the mesh
    t = dr.select(g != dr.opaque(ty.UInt32, G), t, ty.Array3f(1, 0, 0))
    return t, dev["pair_sign"], dr.gather(ty.Array3f, N, dev["pair_vertex"]), dev["pair"]


def _tangents_average_dr(ty, P, UV, fi, N):
    """Average: one kernel over the faces scatter-adds angle-weighted dp_du, dp_dv into the
    vertices; entries of the result are the vertices (every corner of a vertex agrees)."""
    import drjit as dr

    V = dr.width(N)                           # P may be a flat [3V] buffer
    nf = dr.width(fi) // 3
    idx = _face_vertices(ty, fi, nf)
    p = [dr.gather(ty.Array3f, P, i) for i in idx]
    q = None if UV is None else [dr.gather(ty.Array2f, UV, i) for i in idx]
    t, b, det = _uv_frame_dr(ty, p, q)
    valid = det != 0
    acc_t, mode = _accumulator(ty, V)
    acc_b, _ = _accumulator(ty, V)
    for k in range(3):
        e1, o1 = _normalize(ty, p[(k + 1) % 3] - p[k])
        e2, o2 = _normalize(ty, p[(k + 2) % 3] - p[k])
        wgt = _angle(ty, e1, e2, mikk=False)
        act = valid & o1 & o2
        dr.scatter_add(acc_t, t * wgt, idx[k], act, mode=mode)
        dr.scatter_add(acc_b, b * wgt, idx[k], act, mode=mode)
    if dr.width(acc_t) != V:                  # padded (see _accumulator)
        v = dr.arange(ty.UInt32, V)
        acc_t, acc_b = dr.gather(ty.Array3f, acc_t, v), dr.gather(ty.Array3f, acc_b, v)
    return acc_t, _sign(ty, _dot(_cross(ty, N, acc_t), acc_b)), N, _read_anywhere(ty, fi)


def _tangents_dr(ty, P, UV, fi, N, method, dev=None):
    """Un-orthogonalised tangents per *entry*: ``(t, w, n, index)``.

    ``t`` (Array3f), ``w`` (Float) and the normal ``n`` (Array3f) to orthogonalise against,
    all of one width; corner c takes entry ``index[c]`` (UInt32 [3F]), or entry c when
    ``index`` is None. Entries are corners (``per_face``, ``mitsuba``), vertices
    (``average``) or (group, vertex) pairs (``mikktspace``): where many corners share an
    entry its Gram-Schmidt is done once, bit-identical to doing it per corner.
    """
    import drjit as dr

    if method == "mikktspace":
        return _tangents_mikktspace_dr(ty, P, UV, N, dev)
    if method == "average":
        return _tangents_average_dr(ty, P, UV, fi, N)
    # per_face / mitsuba: the face quantities are recomputed per corner (one kernel)
    idx = _corner_faces(ty, fi)
    p = [dr.gather(ty.Array3f, P, i) for i in idx]
    q = None if UV is None else [dr.gather(ty.Array2f, UV, i) for i in idx]
    n_c = dr.gather(ty.Array3f, N, _read_anywhere(ty, fi))
    if method == "per_face":
        t, _, _, w = _per_face_from(ty, p, q)
        return t, w, n_c, None
    du, dv = _mitsuba_dp_dr(ty, p, q)
    s, _ = _gram_schmidt_dr(ty, du, n_c)
    return s, _sign(ty, _dot(_cross(ty, n_c, s), dv)), n_c, None


def _device_topology(ty, topo: TangentTopology) -> dict:
    """The index buffers the MikkTSpace kernels need, uploaded once per backend.

    Keys: ``fi`` [3F] faces, ``contrib`` [Fc] contributing faces, ``fsign`` [Fc] their UV
    orientation, and from the topology's :class:`SumPlan`: ``tables`` (per level a list of
    ``SUM_WIDTH`` UInt32 arrays), ``pair`` [3F], ``pair_group``, ``pair_vertex``,
    ``pair_sign``; ``n_groups``. All are private, aligned copies (:func:`_up`).
    """
    dev = topo._device.get(ty.name)
    if dev is None:
        fc = topo.contrib_faces
        plan = topo.sum_plan()
        # the topology's own arrays, wrapped where they are aligned uint32 (the compiled
        # builder allocates them so): private to the topology, never written after the build
        own = lambda T, a: _wrap(T, a.view(np.uint32) if a.dtype == np.int32 else a,  # noqa
                                 copy=False)
        dev = {
            "fi": own(ty.UInt32, topo.faces),
            "contrib": own(ty.UInt32, fc),
            "fsign": _up(ty.Float, topo.face_sign[fc]),
            "tables": [[own(ty.UInt32, row) for row in table] for table in plan.tables],
            "pair": own(ty.UInt32, plan.pair),
            "pair_group": _up(ty.UInt32, plan.pair_group),
            "pair_vertex": _up(ty.UInt32, plan.pair_vertex),
            "pair_sign": _up(ty.Float, plan.pair_sign),
            "n_groups": topo.n_groups,
        }
        topo._device[ty.name] = dev
    return dev


# ---------------------------------------------------------------------------------------
# Input conversion for the Dr.Jit entry point
# ---------------------------------------------------------------------------------------
def _unravel(ty, Vec, flat, cols):
    """``dr.unravel`` by strided gathers (Dr.Jit 1.5's ``unravel(Array2f, ...)`` followed by
    a gather crashes in the backward pass with "dirty variable encountered")."""
    import drjit as dr

    i = dr.arange(ty.UInt32, dr.width(flat) // cols) * cols
    return Vec(*[dr.gather(ty.Float, flat, i + k) for k in range(cols)])


def _as_vec_dr(ty, x, cols: int, name: str, where: str):
    """Dr.Jit ``Array{cols}f`` from a nested/flat/tensor Dr.Jit array or array-like."""
    import drjit as dr

    Vec = ty.Array3f if cols == 3 else ty.Array2f
    if _is_jit(x):
        if dr.is_tensor_v(x):
            if len(x.shape) != 2 or x.shape[1] != cols:
                raise ValueError(f"{where}: {name} has shape {tuple(x.shape)}; expected "
                                 f"(N, {cols})")
            return _unravel(ty, Vec, ty.Float(x.array), cols)
        if dr.depth_v(x) == 1:
            if dr.width(x) % cols:
                raise ValueError(f"{where}: {name} is a flat array of {dr.width(x)} values; "
                                 f"expected a multiple of {cols}")
            return _unravel(ty, Vec, ty.Float(x), cols)
        if dr.size_v(x) != cols:
            raise ValueError(f"{where}: {name} is a {type(x).__name__}; expected "
                             f"{cols} components per vertex")
        return Vec(x)
    from ._tangent_inputs import to_numpy

    arr = to_numpy(x, cols, name, where).astype(np.float32)
    return _up(Vec, arr)


def _check_finite_dr(ty, x, name, where):
    import drjit as dr

    if not dr.all(dr.isfinite(_read_anywhere(ty, dr.detach(x))), axis=None):
        raise ValueError(f"{where}: {name} contains NaN or Inf; expected finite values")


def _faces_dr(ty, faces, V, where, validate):
    import drjit as dr

    if _is_jit(faces):
        if dr.depth_v(faces) == 2:
            fi = dr.ravel(faces)
        else:
            fi = faces
        fi = ty.UInt32(fi)
        if dr.width(fi) % 3:
            raise ValueError(f"{where}: faces has {dr.width(fi)} indices; expected 3 per face")
        if validate and dr.width(fi) and int(dr.max(fi, axis=None)[0]) >= V:
            raise ValueError(f"{where}: faces has an index >= V = {V}; expected indices in "
                             f"[0, {V - 1}]")
        return fi
    from ._tangent_inputs import to_numpy

    Fa = to_numpy(faces, 3, "faces", where)
    if Fa.dtype.kind not in "iu":
        raise ValueError(f"{where}: faces has dtype {Fa.dtype}; expected an integer array")
    if Fa.size and (Fa.min() < 0 or Fa.max() >= V):
        raise ValueError(f"{where}: faces has an index outside [0, {V - 1}]; expected "
                         "0 <= index < V")
    return _up(ty.UInt32, Fa)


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
    import drjit as dr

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
    corners' rows (4-float packets) into the output, in its final layout; nested scatters
    have no literal size in the kernel, unlike ``np.asarray(Array3f)``, whose offsets
    ``k * 3F`` are compiled in. The numpy result is a view of that buffer (no host copy on
    LLVM).
    """
    import drjit as dr

    def interleaved(v4, n):
        buf = dr.empty(ty.Float, 4 * n)
        # one nested scatter (buf[4i + k]): four flat scatters into one target would be
        # four kernels, each recomputing the tangent
        dr.scatter(buf, v4, dr.arange(ty.UInt32, n))
        dr.eval(buf)
        return buf

    rows = ty.Array4f(t.x, t.y, t.z, w)
    if index is not None:
        table = interleaved(rows, dr.width(w))
        rows = dr.gather(ty.Array4f, table, index)
    out = interleaved(rows, dr.width(rows))
    return np.asarray(out).reshape(-1, 3, 4)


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
    inputs that are not float32 / 32-bit ints or (UVs, faces) not 64-byte aligned; the
    normals are normalised and checked on the device; the kernels read the numpy buffers
    in place and write the result in its final layout (docs/tangents.md, "Speed").
    """
    import drjit as dr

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
    # A mesh seen before (same content: topology_key) takes its topology from the cache.
    key, cached = None, False
    if method == "mikktspace" and topology is None:
        arrays = check_arrays(positions, uvs, faces, normals, where=where, finite=False,
                              face_range=False)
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
    ty = _jit(be, where)
    # The caller's buffers are used in place where aligned: all is evaluated before return.
    view = lambda T, a, anywhere=False: _wrap(T, a, copy=False, anywhere=anywhere)  # noqa: E731
    Pd = view(ty.Float, P, anywhere=True)
    UVd = None if UV is None else view(ty.Float, UV)
    finite = _finite_rows(ty, V, Pd, UVd) if on_device else None
    if method == "mikktspace":
        if topology is None:
            if N is None:
                topology = build_topology(P, UV, F, _np.vertex_normals(P, F))
            else:                                    # normalised inside (compiled)
                topology = build_topology(P, UV, F, N, unit=False, where=where)
            if key is not None:
                cache_put(key, topology)
        fi = _device_topology(ty, topology)["fi"]
        if reuse:
            same = _same_faces_dr(ty, view(ty.UInt32, F, anywhere=True), fi)
            finite = finite & same                        # (same: Bool [1], broadcast)
    else:
        fi = view(ty.UInt32, F, anywhere=True)             # only gathered from
    if N is None:
        Nd = _vertex_normals_dr(ty, Pd, fi, V)
        all_ok = None if finite is None else dr.all(finite, axis=None)
    else:
        Nd, all_ok = _unit_normals_dr(ty, view(ty.Float, N, anywhere=True), V, check=True,
                                      also=finite)
    out = _corners_to_numpy(ty, *_corner_tangents_dr(ty, Pd, UVd, fi, Nd, method, topology))
    # The checks are read last (no synchronisation midway): NaN/Inf input reaches the kernels
    # harmlessly (the indices were checked on the host) and raises here.
    if all_ok is not None and not bool(all_ok[0]):
        check_arrays(positions, uvs, faces, normals, where=where)   # NaN/Inf, range: raises,
        if reuse:                                                   # naming the row
            _check_topology(topology, F, V, where)
        _require_nonzero(all_ok, where, host=N)                     # else: a zero normal
    return out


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
    t, _ = _gram_schmidt_dr(ty, t, n)
    return t, w, index


def _per_corner(ty, t, w, index):
    """Entries ``(t, w)`` expanded to corners (lazy gathers from the evaluated entries)."""
    import drjit as dr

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
    import drjit as dr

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


# ---------------------------------------------------------------------------------------
# Mitsuba's frame at a surface point
# ---------------------------------------------------------------------------------------
def _as_4x4(m, where):
    arr = np.asarray(m, dtype=np.float64)
    if arr.shape == (4, 4, 1):                     # a JIT variant's Transform4f of width 1
        arr = arr[..., 0]
    if arr.shape != (4, 4) or not np.isfinite(arr).all():
        raise ValueError(f"{where}: to_world has shape {arr.shape}; expected a finite 4x4 "
                         "matrix or a mitsuba Transform4f")
    return arr


def _matrix(to_world, where):
    """``(M, M_it)``: the 4x4 matrix and the 3x3 matrix normals are transformed with.

    A Mitsuba transform carries its own ``inverse_transpose`` and Mitsuba uses that one (it
    differs from ``inv(M).T`` e.g. after ``rotate()`` about an unnormalised axis, which
    Mitsuba does not normalise); a plain matrix uses ``inv(M[:3, :3]).T``.
    """
    if to_world is None:
        return np.eye(4), np.eye(3)
    M = _as_4x4(getattr(to_world, "matrix", to_world), where)
    if abs(np.linalg.det(M[:3, :3])) == 0:
        raise ValueError(f"{where}: to_world is singular; expected an invertible transform")
    if hasattr(to_world, "inverse_transpose"):
        return M, _as_4x4(to_world.inverse_transpose, where)[:3, :3]
    return M, np.linalg.inv(M[:3, :3]).T


def _frame_out(ty, s, t, n):
    as_np = lambda v: np.ascontiguousarray(np.asarray(v).T, np.float32)  # noqa: E731
    return as_np(s), as_np(t), as_np(n)


def mitsuba_frame(positions, uvs, faces, normals, face_index, bary, *, to_world=None,
                  flip_normals: bool = False, face_normals: bool = False,
                  backend: str | None = None):
    """Mitsuba 3.9.1's shading frame ``si.sh_frame`` at points on a triangle mesh.

    Reproduces what a mesh loaded with ``to_world``/``flip_normals``/``face_normals`` shows
    to a ray: positions are transformed (affine) and normals with the inverse transpose;
    missing normals are generated from the transformed positions; at a point with
    barycentrics ``(b1, b2)`` on face f: per-face ``dp_du`` (``det == 0`` fallback
    ``coordinate_system(face n)``, no-UV ``dp_du = p1 - p0``), shading normal
    ``normalize(b0 n0 + b1 n1 + b2 n2)`` (face normal if ``face_normals``), both negated by
    ``flip_normals``; ``s = GS(dp_du)``, ``t = n x s``.

    Args:
        positions, uvs, faces, normals: the mesh in object space, as for
            :func:`corner_tangents` (``normals=None``: generated, as Mitsuba does at load).
        face_index: (Q,) integer face per query point. bary: (Q, 2) ``(b1, b2)``, Mitsuba's
            ``prim_uv``.
        to_world: 4x4 matrix or ``mitsuba.(Scalar)Transform4f``; None = identity.

    Returns:
        ``(s, t, n)``: (Q, 3) float32 world-space unit vectors, right-handed.
    """
    where = "mitsuba_frame"
    P, UV, F, N = check_mesh(positions, uvs, faces, normals, where=where)
    M, M_it = _matrix(to_world, where)
    P = (P.astype(np.float64) @ M[:3, :3].T + M[:3, 3]).astype(np.float32)
    if N is not None:
        N, _ = _np.normalize((N.astype(np.float64) @ M_it.T).astype(np.float32))
    fidx = np.asarray(face_index).reshape(-1)
    if fidx.dtype.kind not in "iu" or (fidx.size and (fidx.min() < 0 or fidx.max() >= len(F))):
        raise ValueError(f"{where}: face_index must be integers in [0, {len(F) - 1}]")
    b = np.asarray(bary, np.float32).reshape(-1, 2)
    if len(b) != len(fidx) or not np.isfinite(b).all():
        raise ValueError(f"{where}: bary has shape {np.shape(bary)}; expected ({len(fidx)}, 2) "
                         "finite barycentrics")
    be = resolve_backend(backend)
    ty = _jit(be, where)
    import drjit as dr

    Pd = _up(ty.Array3f, P)
    fi = _up(ty.UInt32, F)
    fq = _up(ty.UInt32, fidx)
    idx = [dr.gather(ty.UInt32, fi, fq * 3 + k) for k in range(3)]
    p = [dr.gather(ty.Array3f, Pd, i) for i in idx]
    q = None if UV is None else [dr.gather(ty.Array2f, _up(ty.Array2f, UV), i) for i in idx]
    du, _ = _mitsuba_dp_dr(ty, p, q)
    n_geo = _face_normal_dr(ty, p)
    if face_normals:
        n = n_geo
    else:
        Nd = _vertex_normals_dr(ty, Pd, fi, len(P)) if N is None else _up(ty.Array3f, N)
        b1, b2 = _up(ty.Float, b[:, 0]), _up(ty.Float, b[:, 1])
        nn = [dr.gather(ty.Array3f, Nd, i) for i in idx]
        n = dr.fma(nn[2], b2, dr.fma(nn[1], b1, nn[0] * (1.0 - b1 - b2)))
        n, ok = _normalize(ty, n)
        n = dr.select(ok, n, n_geo)
    if flip_normals:
        n = -n
    s, t = _gram_schmidt_dr(ty, du, n)
    return _frame_out(ty, s, t, n)


def mitsuba_shape_frame(shape: str, uv, *, to_world=None, flip_normals: bool = False,
                        backend: str | None = None):
    """Mitsuba 3.9.1's ``sh_frame`` on its analytic ``rectangle``, ``disk`` and ``sphere``.

    From each shape's own ``dp_du`` at the point with surface coordinates ``uv``:

    * ``rectangle``: local ``p = (2u - 1, 2v - 1, 0)``, ``dp_du = M (2, 0, 0)``,
      ``n = normalize(M^-T (0, 0, 1))``;
    * ``disk``: ``uv = (r, phi / 2pi)``, ``dp_du = M (cos phi, sin phi, 0)`` (``(1, 0, 0)`` at
      the centre), ``n`` as the rectangle;
    * ``sphere``: ``uv = (phi / 2pi, theta / pi)``, local ``p`` on the unit sphere,
      ``dp_du = 2 pi M (-p_y, p_x, 0)`` (zero at the poles, where ``s`` falls back to
      ``coordinate_system(n)[0]`` as in Mitsuba), ``n = normalize(M p)``;

    ``flip_normals`` negates ``n`` (so ``t`` flips); ``s = GS(dp_du)``, ``t = n x s``.

    Args:
        shape: one of :data:`SHAPES`. uv: (Q, 2) surface coordinates (Mitsuba's ``si.uv``).
        to_world: 4x4 matrix or ``mitsuba.(Scalar)Transform4f`` (None = identity).

    Returns:
        ``(s, t, n)``: (Q, 3) float32 world-space unit vectors.
    """
    where = "mitsuba_shape_frame"
    if shape not in SHAPES:
        raise ValueError(f"{where}: shape={shape!r} is unknown; accepted: " + ", ".join(SHAPES))
    M, M_it = _matrix(to_world, where)
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    if not np.isfinite(uv).all():
        raise ValueError(f"{where}: uv contains NaN or Inf; expected finite coordinates")
    u, v = uv[:, 0], uv[:, 1]
    L = M[:3, :3]
    zero = np.zeros_like(u)
    if shape == "rectangle":
        du = np.stack([2 + zero, zero, zero], -1)
        n = np.tile(M_it @ [0.0, 0.0, 1.0], (len(u), 1))
    elif shape == "disk":
        phi = 2 * math.pi * v
        c, s_ = np.where(u != 0, np.cos(phi), 1.0), np.where(u != 0, np.sin(phi), 0.0)
        du = np.stack([c, s_, zero], -1)
        n = np.tile(M_it @ [0.0, 0.0, 1.0], (len(u), 1))
    else:
        theta, phi = math.pi * v, 2 * math.pi * u
        p = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
        p[np.abs(np.sin(theta)) < 1e-12, :2] = 0.0          # exact poles, as Mitsuba's rd == 0
        du = 2 * math.pi * np.stack([-p[:, 1], p[:, 0], zero], -1)
        n = p @ L.T
    du = (du @ L.T).astype(np.float32)
    n, _ = _np.normalize(n.astype(np.float32))
    if flip_normals:
        n = -n
    be = resolve_backend(backend)
    if be == "numpy":
        s, t = _np.gram_schmidt(du, n)
        return s, t, n
    ty = _jit(be, where)
    nd = _up(ty.Array3f, n)
    s, t = _gram_schmidt_dr(ty, _up(ty.Array3f, du), nd)
    return _frame_out(ty, s, t, nd)
