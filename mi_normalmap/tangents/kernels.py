"""The Dr.Jit kernels behind :mod:`mi_normalmap.tangents.api`: vector helpers and mesh passes.

``ty`` is a types namespace (``ty.Float``, ``ty.UInt32``, ``ty.Bool``, ``ty.Array3f``...)
from :func:`mi_normalmap.tangents.backend._jit`; every function is traced into kernels and
differentiable where its inputs are. Inputs are validated and converted by the callers.
"""
from __future__ import annotations

import drjit as dr
import numpy as np

from . import numpy_baseline as _np
from .backend import _is_jit, _read_anywhere, _up, _wrap
from .inputs import to_numpy, zero_normal_message
from .topology import SENTINEL, TangentTopology

_FLT_MIN = float(np.finfo(np.float32).tiny)
_GS_REL2 = float(_np.GS_REL) ** 2


def _pow2_inv(ty, x):
    """``2**-floor(log2(x))`` (exact, clamped to 2**+-126) for detached float32 ``x >= 0``."""
    e = (dr.reinterpret_array(ty.UInt32, dr.detach(x)) >> 23) & 0xFF
    e = dr.minimum(dr.maximum(e, 1), 253)
    return dr.reinterpret_array(ty.Float, (254 - e) << 23)


def _max3(v):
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
    m = _max3(v)
    ok = m > _FLT_MIN
    u = v * _pow2_inv(ty, m)
    inv = 1.0 / dr.sqrt(dr.select(ok, dr.squared_norm(u), 1.0))
    return dr.select(ok, u * inv, v), ok


def _unit_fast(ty, v):
    """(v / |v|, ok) by one ``rsqrt`` where ``|v|^2 > FLT_MIN`` (ok); ``v`` unchanged elsewhere.

    Not scale-safe (:func:`_normalize` is): for vectors whose scale is known, unit ones or
    ones scaled by a power of two beforehand, where ``|v|^2 <= FLT_MIN`` means ``v`` is zero
    to float32 precision. The guard keeps gradients finite where ``v`` is zero."""
    s = dr.squared_norm(v)
    ok = s > _FLT_MIN
    return dr.select(ok, v * dr.rsqrt(dr.select(ok, s, 1.0)), v), ok


def _normalize_exact(ty, v):
    """:func:`_normalize` with the numpy baseline's arithmetic (``x x + y y + z z`` without
    fused multiply-adds): bit-identical to :func:`~.numpy_baseline.normalize`, so that
    normals normalised on the device equal the ones :class:`TangentTopology` welded."""
    m = _max3(v)
    ok = m > _FLT_MIN
    u = v * _pow2_inv(ty, m)
    inv = 1.0 / dr.sqrt(dr.select(ok, _dot(u, u), 1.0))
    return dr.select(ok, u * inv, v), ok


def _safe_angle_grad(ty, a, b):
    """``atan2(|a x b|, a.b)`` with a finite gradient everywhere (used for gradients only)."""
    c = _cross(ty, a, b)
    return dr.atan2(dr.sqrt(dr.maximum(dr.squared_norm(c), 1e-30)), dr.dot(a, b))


def _angle(ty, a, b, *, mikk: bool):
    """Angle between (normalised) ``a`` and ``b``: MikkTSpace's ``acos(clamp(dot))`` or
    Dr.Jit's ``unit_angle`` (Mitsuba's vertex normals); gradients from a stable formula."""
    if mikk:
        value = dr.acos(dr.clip(dr.dot(a, b), -1.0, 1.0))
    else:
        value = dr.unit_angle(a, b)
    return dr.replace_grad(value, _safe_angle_grad(ty, a, b))


def _acos(x):
    """``acos(x)`` for float32 ``x`` in [-1, 1]: Dr.Jit's float32 ``acos`` (Cephes: the same
    polynomial and branches) with its ``sqrt`` taken as ``u * rsqrt(u)``, which costs a
    fraction of a vector square root on CPUs (measured: the face kernel's three ``acos``
    were ~30% of it). Error <= 4.4e-7 absolute, 2.4e-7 relative, about 2 ulps (Dr.Jit's:
    3.0e-7, 1.4e-7; measured on 2e6 points of [-1, 1] against numpy's float64). Values only
    (its ``rsqrt`` guard is not differentiable): callers detach the argument."""
    xa = dr.abs(x)
    big = xa > 0.5
    u = 0.5 * (1.0 - xa)
    z = dr.select(big, u, x * x)
    r = dr.select(big, u * dr.rsqrt(dr.select(u > 0, u, 1.0)), xa)     # sqrt(u) where big
    p = dr.fma(dr.fma(dr.fma(dr.fma(4.2163199048e-2, z, 2.4181311049e-2), z, 4.5470025998e-2),
                      z, 7.4953002686e-2), z, 1.666675242e-1)
    p = dr.fma(p, z * r, r)
    twice = p + p
    return dr.select(big, dr.select(x < 0, np.pi - twice, twice),
                     0.5 * np.pi - dr.copysign(p, x))


def _mikk_weight(ty, cos, a, b):
    """MikkTSpace's angle weight ``acos(clamp(cos))`` for ``cos`` the cosine between ``a``
    and ``b`` (any lengths; :func:`_acos`); gradients (where ``a`` or ``b`` carries any) from
    the stable ``atan2`` form (:func:`_safe_angle_grad`, scale-invariant)."""
    value = _acos(dr.clip(dr.detach(cos), -1.0, 1.0))
    if dr.grad_enabled(a) or dr.grad_enabled(b):
        value = dr.replace_grad(value, _safe_angle_grad(ty, a, b))
    return value


def _coordinate_system_dr(ty, n):
    sign = dr.copysign(1.0, n.z)
    a = -1.0 / (sign + n.z)
    b = n.x * n.y * a
    s = ty.Array3f(n.x * n.x * a * sign + 1.0, b * sign, -n.x * sign)
    t = ty.Array3f(b, dr.fma(n.y, n.y * a, sign), -n.y)
    return s, t


def _gram_schmidt_dr(ty, t, n, w=None, *, fast: bool = False):
    """``(T, B)`` of :func:`~.api.gram_schmidt`; ``fast``: the two normalisations by
    :func:`_unit_fast` (the same frames to a few ulps: where the result is kept, ``|p|^2 >
    2^-24 |ts|^2`` and ``ts`` has its largest component in [1, 2), so ``|p|^2`` is a normal
    float)."""
    unit = _unit_fast if fast else _normalize
    ts = t * _pow2_inv(ty, _max3(t))
    p = ts - dr.dot(ts, n) * n
    fallback = dr.squared_norm(dr.detach(p)) <= _GS_REL2 * dr.squared_norm(dr.detach(ts))
    u, _ = unit(ty, p)
    u, _ = unit(ty, u - dr.dot(u, n) * n)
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
    if n < _EXPAND_MIN:
        return dr.zeros(ty.Array3f, n), dr.ReduceMode.Direct
    return dr.zeros(ty.Array3f, 1 << (n - 1).bit_length()), dr.ReduceMode.Auto


def _sign(ty, x):
    return dr.select(dr.detach(x) < 0, ty.Float(-1.0), ty.Float(1.0))


# ---------------------------------------------------------------------------------------
# Dr.Jit mesh kernels (inputs already validated / converted)
# ---------------------------------------------------------------------------------------
def _face_vertices(ty, fi, nf):
    base = dr.arange(ty.UInt32, nf) * 3
    return [dr.gather(ty.UInt32, fi, base + k) for k in range(3)]


def _vertex_normals_dr(ty, P, fi, V):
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
    """Bool [1], launched: the flat faces ``F`` [3F] equal ``fi`` [3F] (the topology's own,
    aligned buffer, read at the kernel's index; ``F`` re-read by gathers, so that its
    alignment does not matter: :func:`_read_anywhere`)."""
    return dr.all(_read_anywhere(ty, F) == fi, axis=None)


def _finite_rows(ty, V: int, P, UV):
    """Bool [V], lazy: vertex v's position (and UV) are finite. ``P``/``UV``: flat ``Float``
    buffers [3V]/[2V] (or None), gathered from, so their alignment does not matter; ``UV``
    may also be the lazy ``Array2f`` of :func:`_uv_anywhere`."""
    v = dr.arange(ty.UInt32, V)
    ok = dr.all(dr.isfinite(dr.gather(ty.Array3f, P, v)))
    if UV is not None:
        ok &= dr.all(dr.isfinite(_uv_rows(ty, UV, v)))
    return ok


def _uv_rows(ty, UV, v):
    """``Array2f`` UVs of the vertices ``v = arange(V)``: ``UV`` itself when nested, else
    gathered from the flat (aligned) buffer [2V] as 2-float packets."""
    return UV if dr.depth_v(UV) > 1 else dr.gather(ty.Array2f, UV, v)


def _uv_anywhere(ty, UV):
    """``Array2f`` [V], lazy, of the flat UV buffer ``UV`` [2V] at any alignment: two single
    gathers per vertex (no packet, whose load would compile the buffer's alignment into the
    kernel: :func:`~.backend._wrap`), so the caller's buffer needs no aligned copy."""
    i = (dr.arange(ty.UInt32, dr.width(UV) // 2) ^ dr.opaque(ty.UInt32, 0)) * 2
    return ty.Array2f(dr.gather(ty.Float, UV, i), dr.gather(ty.Float, UV, i + 1))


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
    e0, _ = _normalize(ty, p[1] - p[0])
    e1, _ = _normalize(ty, p[2] - p[0])
    n, ok = _normalize(ty, _cross(ty, e0, e1))
    return dr.select(ok, n, ty.Array3f(0, 0, 1))


def _per_face_dr(ty, P, UV, fi):
    """Chapter frame per face: unit T, B, face normal N (Array3f [F]) and w (Float [F])."""
    idx = _face_vertices(ty, fi, dr.width(fi) // 3)
    return _per_face_from(ty, [dr.gather(ty.Array3f, P, i) for i in idx],
                          None if UV is None else [dr.gather(ty.Array2f, UV, i) for i in idx])


def _per_face_from(ty, p, q):
    n = _face_normal_dr(ty, p)
    t, b, det = _uv_frame_dr(ty, p, q)
    bad = (det == 0) | (_max3(t) == 0) | (_max3(b) == 0)
    cs, ct = _coordinate_system_dr(ty, n)
    t = dr.select(bad, cs, t)
    b = dr.select(bad, ct, b)
    return t, b, n, _sign(ty, _dot(_cross(ty, n, t), b))


def _mitsuba_dp_dr(ty, p, q):
    n = _face_normal_dr(ty, p)
    du, dv, det = _uv_frame_dr(ty, p, q)
    cs, ct = _coordinate_system_dr(ty, n)
    bad = det == 0
    return dr.select(bad, cs, du), dr.select(bad, ct, dv)


def _corner_faces(ty, fi):
    """For each corner c = 3 f + k: the three vertex indices of its face f, in face order."""
    f3 = (dr.arange(ty.UInt32, dr.width(fi)) // 3) * 3
    return [dr.gather(ty.UInt32, fi, f3 + k) for k in range(3)]


#: Floats per row of the MikkTSpace corner contributions (x y z and a zero): rows of a
#: power-of-two width travel as packets (aligned vector loads and stores plus a transpose on
#: LLVM instead of one gather or scalar store per float; ``dr.JitFlag.PacketOps``).
ROW = 4

#: Floats per row of the packed MikkTSpace vertex buffer: position, unit normal, UV.
VERTEX_ROW = 8


def _gather_sum(ty, rows, table):
    """Row sums by a :class:`SumPlan` table: ``sum_j rows[table[j]]`` (Array3f, lazy).

    ``rows``: flat ``Float`` buffer of :data:`ROW`-float rows (x y z 0); ``table``:
    ``SUM_WIDTH`` UInt32 arrays, :data:`SENTINEL` slots skipped (masked packet gathers, which
    read 0). The sum runs in table order, slot 0 first."""
    total = None
    for idx in table:
        v = dr.gather(ty.Array4f, rows, idx, idx != SENTINEL)
        v = ty.Array3f(v.x, v.y, v.z)
        total = v if total is None else total + v
    return total


def _rows(ty, v):
    """``Array3f`` ``v`` evaluated into a flat buffer of :data:`ROW`-float rows (x y z 0)."""
    buf = dr.empty(ty.Float, ROW * dr.width(v))
    dr.scatter(buf, ty.Array4f(v.x, v.y, v.z, 0.0), dr.arange(ty.UInt32, dr.width(v)))
    dr.eval(buf)
    return buf


def _mikk_vertices_dr(ty, P, UV, N, V: int, *, normalise: bool, check: bool, also=None):
    """The packed vertex buffer the MikkTSpace kernels gather from, and its checks.

    One kernel over the vertices writes row v = (p.x p.y p.z u n.x n.y n.z v) (UV 0 without
    UVs; the normal in the row's second half, so that the pair kernel reads it as one aligned
    4-float packet): :data:`VERTEX_ROW` floats, so that a face gathers each of its vertices as one
    packet instead of 8 single gathers (the same bits as gathering ``P``, ``N``, ``UV``).

    Args:
        P: flat ``Float`` [3V] positions; UV: flat ``Float`` [2V] (aligned), the
            ``Array2f`` [V] of :func:`_uv_anywhere` or None;
        N: flat ``Float`` [3V] or ``Array3f`` [V] normals (all only gathered from).
        normalise: normalise ``N`` here (bit-identical to :func:`_unit_normals_dr`), else
            ``N`` is already unit (Mitsuba's generated normals).
        check, also: as :func:`_unit_normals_dr` (the zero/finite check of the normals,
            ``also`` folded in).

    Returns:
        ``(rows, all_ok)``: ``Float`` [8V], evaluated; Bool [1] or None.
    """
    v = dr.arange(ty.UInt32, V)
    given = dr.gather(ty.Array3f, N, v) if dr.depth_v(N) == 1 else _read_anywhere(ty, N)
    n, ok = _normalize_exact(ty, given) if normalise else (given, None)
    if check and normalise:
        ok &= dr.all(dr.isfinite(given))
    p = dr.gather(ty.Array3f, P, v)
    q = ty.Array2f(0.0, 0.0) if UV is None else _uv_rows(ty, UV, v)
    rows = dr.empty(ty.Float, VERTEX_ROW * V)
    dr.scatter(rows, ty.ArrayXf([p.x, p.y, p.z, q.x, n.x, n.y, n.z, q.y]), v)
    if also is not None:
        ok = also if ok is None else ok & also
    if not check or ok is None:
        dr.eval(rows)
        return rows, None
    dr.eval(rows, ok)                                # one kernel
    return rows, dr.all(ok, axis=None)


def _split_vertices(ty, P, UV, N):
    """Vertex attributes gathered from separate arrays: ``at(i) -> (p, q, n)`` (q None
    without UVs) and ``normal(i)``."""
    def at(i):
        return (dr.gather(ty.Array3f, P, i),
                None if UV is None else dr.gather(ty.Array2f, UV, i),
                dr.gather(ty.Array3f, N, i))
    return at, lambda i: dr.gather(ty.Array3f, N, i)


def _packed_vertices(ty, rows, has_uv: bool):
    """:func:`_split_vertices` for the packed buffer of :func:`_mikk_vertices_dr`."""
    def at(i):
        r = dr.gather(ty.ArrayXf, rows, i, shape=(VERTEX_ROW, dr.width(i)))
        return (ty.Array3f(r[0], r[1], r[2]), ty.Array2f(r[3], r[7]) if has_uv else None,
                ty.Array3f(r[4], r[5], r[6]))

    def normal(i):                     # the row's second half: one 4-float packet
        n = dr.gather(ty.Array4f, rows, 2 * i + 1)
        return ty.Array3f(n.x, n.y, n.z)
    return at, normal


def _tangents_mikktspace_dr(ty, vertices, dev):
    """MikkTSpace: one kernel over the contributing faces writes each corner's projected,
    angle-weighted tangent; the group sums are gathers by the topology's :class:`SumPlan`
    (deterministic; no scatter-reduction), fused into the kernel over its pairs (the
    result's entries). Faces come from the topology; ``vertices``: ``(at, normal)`` of
    :func:`_split_vertices` or :func:`_packed_vertices`."""
    at, normal = vertices
    G, g = dev["n_groups"], dev["pair_group"]
    nc = dr.width(dev["contrib"])
    if nc:
        pqn = [at(i) for i in dev["contrib_vertices"]]
        p = [a[0] for a in pqn]
        e01, e02, e12 = p[1] - p[0], p[2] - p[0], p[2] - p[1]
        # the edges scaled once per face by a power of two (exact), largest component in
        # [1, 2): the projected edges' squared norms below are normal floats unless an edge
        # is zero to float32 precision against the face's longest (then weight pi/2, as for
        # a zero edge)
        sc = _pow2_inv(ty, dr.maximum(dr.maximum(_max3(e01), _max3(e02)), _max3(e12)))
        e01, e02, e12 = e01 * sc, e02 * sc, e12 * sc
        if pqn[0][1] is None:
            vos = e01
        else:
            q = [a[1] for a in pqn]
            t21, t31 = q[1] - q[0], q[2] - q[0]
            vos = t31.y * e01 - t21.y * e02
        # MikkTSpace normalises vos; only its direction counts (t below is normalised), so a
        # power of two brings it to the same range instead (largest component in [1, 2))
        vos = vos * _pow2_inv(ty, _max3(vos))
        fsign = dev["fsign"]
        # corner k: (p[k+2] - p[k], p[k+1] - p[k]) (fl(a - b) = -fl(b - a): the same bits)
        edges = ((e02, e01), (-e01, e12), (-e12, -e02))
        contrib = []
        for k in range(3):
            n = pqn[k][2]
            # projections onto the plane of n, each coordinate one fused multiply-add
            t, v1, v2 = (dr.fma(n, -dr.dot(n, v), v) for v in (vos, *edges[k]))
            # MikkTSpace's weight acos(dot(v1 / |v1|, v2 / |v2|)), one rsqrt for both norms
            s12 = dr.squared_norm(v1) * dr.squared_norm(v2)
            ok = s12 > _FLT_MIN
            cos = dr.select(ok, dr.dot(v1, v2) * dr.rsqrt(dr.select(ok, s12, 1.0)), 0.0)
            ang = _mikk_weight(ty, cos, v1, v2)
            # the face's UV orientation times t / |t| times the weight (zero where t is:
            # MikkTSpace keeps a zero t)
            st = dr.squared_norm(t)
            okt = st > _FLT_MIN
            c = t * dr.select(okt, (fsign * ang) * dr.rsqrt(dr.select(okt, st, 1.0)), 0.0)
            contrib += [c.x, c.y, c.z, ty.Float(0.0)]
        # one packet scatter: row 3 i + k = corner k of contributing face i, ROW floats each
        rows = dr.empty(ty.Float, 3 * ROW * nc)
        dr.scatter(rows, ty.ArrayXf(contrib), dr.arange(ty.UInt32, nc))
        dr.eval(rows)
        for table in dev["tables"][:-1]:      # chunked levels (groups of > SUM_WIDTH corners)
            rows = _rows(ty, _gather_sum(ty, rows, table))
        s = _gather_sum(ty, rows, dev["tables"][-1])
    else:                                     # no contributing face: all defaults
        s = dr.zeros(ty.Array3f, dr.width(g))
    # the sum is not normalised: the Gram-Schmidt after it (``fast``) scales it itself
    # G opaque, so that the kernel does not depend on the mesh
    t = dr.select(g != dr.opaque(ty.UInt32, G), s, ty.Array3f(1, 0, 0))
    return t, dev["pair_sign"], normal(dev["pair_vertex"]), dev["pair"]


def _tangents_average_dr(ty, P, UV, fi, N):
    """Average: one kernel over the faces scatter-adds angle-weighted dp_du, dp_dv into the
    vertices; entries of the result are the vertices (every corner of a vertex agrees)."""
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
    if method == "mikktspace":
        return _tangents_mikktspace_dr(ty, _split_vertices(ty, P, UV, N), dev)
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


def _contrib_vertices(ty, fi, fc):
    """``[fi[3 fc + k] for k in 0, 1, 2]``, evaluated (one kernel)."""
    if dr.width(fc) == 0:
        return [dr.zeros(ty.UInt32, 0) for _ in range(3)]
    cv = [dr.gather(ty.UInt32, fi, fc * 3 + k) for k in range(3)]
    dr.eval(*cv)
    return cv


def _device_topology(ty, topo: TangentTopology) -> dict:
    """The index buffers the MikkTSpace kernels need, uploaded once per backend.

    Keys: ``fi`` [3F] faces, ``contrib`` [Fc] contributing faces, ``contrib_vertices``
    their vertices (3 arrays [Fc], evaluated), ``fsign`` [Fc] their UV orientation, and
    from the topology's :class:`SumPlan`: ``tables`` (per level a list of
    ``SUM_WIDTH`` UInt32 arrays), ``pair`` [3F], ``pair_group``, ``pair_vertex``,
    ``pair_sign``; ``n_groups``. All are private, aligned copies (:func:`_up`).
    """
    dev = topo.device_cache.get(ty.name)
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
            # the contributing faces' vertices, one array per corner: read at the face
            # kernel's own index (contiguous loads instead of gathers through ``contrib``)
            "contrib_vertices": _contrib_vertices(ty, own(ty.UInt32, topo.faces),
                                                  own(ty.UInt32, fc)),
            "fsign": _up(ty.Float, topo.face_sign[fc]),
            "tables": [[own(ty.UInt32, row) for row in table] for table in plan.tables],
            "pair": own(ty.UInt32, plan.pair),
            "pair_group": _up(ty.UInt32, plan.pair_group),
            "pair_vertex": _up(ty.UInt32, plan.pair_vertex),
            "pair_sign": _up(ty.Float, plan.pair_sign),
            "n_groups": topo.n_groups,
        }
        topo.device_cache[ty.name] = dev
    return dev


# ---------------------------------------------------------------------------------------
# Input conversion for the Dr.Jit entry point
# ---------------------------------------------------------------------------------------
def _unravel(ty, Vec, flat, cols):
    """``dr.unravel`` by strided gathers (Dr.Jit 1.5's ``unravel(Array2f, ...)`` followed by
    a gather crashes in the backward pass with "dirty variable encountered")."""
    i = dr.arange(ty.UInt32, dr.width(flat) // cols) * cols
    return Vec(*[dr.gather(ty.Float, flat, i + k) for k in range(cols)])


def _as_vec_dr(ty, x, cols: int, name: str, where: str):
    """Dr.Jit ``Array{cols}f`` from a nested/flat/tensor Dr.Jit array or array-like."""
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
    arr = to_numpy(x, cols, name, where).astype(np.float32)
    return _up(Vec, arr)


def _check_finite_dr(ty, x, name, where):
    if not dr.all(dr.isfinite(_read_anywhere(ty, dr.detach(x))), axis=None):
        raise ValueError(f"{where}: {name} contains NaN or Inf; expected finite values")


def _faces_dr(ty, faces, V, where, validate):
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
    Fa = to_numpy(faces, 3, "faces", where)
    if Fa.dtype.kind not in "iu":
        raise ValueError(f"{where}: faces has dtype {Fa.dtype}; expected an integer array")
    if Fa.size and (Fa.min() < 0 or Fa.max() >= V):
        raise ValueError(f"{where}: faces has an index outside [0, {V - 1}]; expected "
                         "0 <= index < V")
    return _up(ty.UInt32, Fa)
