"""Plain numpy implementation of every method of :mod:`mi_normalmap.tangents` (the baseline).

This module is the *numpy baseline*: the same float32 math as the Dr.Jit kernels in
:mod:`mi_normalmap.tangents`, written as straightforward whole-array numpy (one pass through
memory per operation, ``np.bincount`` for the per-group sums). It serves three purposes:

* the speed baseline that ``benchmarks/tangents.py`` times against the Dr.Jit code;
* an independent implementation the tests compare the Dr.Jit one with;
* the fallback used by :func:`mi_normalmap.tangents.corner_tangents` with ``backend="numpy"``
  (a machine without a Dr.Jit JIT backend).

Conventions are those of :mod:`mi_normalmap.tangents`: arrays are float32, vectors in the last
axis, corner ``[f, k]`` belongs to vertex ``faces[f, k]``, and the bitangent of an output
tangent ``(x, y, z, w)`` is ``w * cross(n, (x, y, z))``. Inputs are assumed validated
(finite, in-range indices, unit normals); the public functions in ``tangents`` do that.
"""
from __future__ import annotations

import numpy as np

__all__ = [
    "FLT_MIN",
    "coordinate_system",
    "corner_tangents",
    "cross",
    "dot",
    "gram_schmidt",
    "normalize",
    "per_face",
    "unit_angle",
    "vertex_normals",
]

F32 = np.float32
#: Smallest normal float32; MikkTSpace's ``NotZero(x)`` is ``|x| > FLT_MIN``.
FLT_MIN = F32(np.finfo(np.float32).tiny)
#: ``gram_schmidt`` falls back when ``|T - (T.N)N| <= GS_REL * |T|`` (T within ~0.014 deg of N).
GS_REL = F32(2.0**-12)


# ---------------------------------------------------------------------------------------
# float32 vector helpers, (..., 3) arrays
# ---------------------------------------------------------------------------------------
def dot(a, b):
    """Row-wise dot product of (..., 3) arrays, evaluated ``x*x' + y*y' + z*z'`` left to right."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def cross(a, b):
    """Row-wise cross product of (..., 3) arrays."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def pow2_inv(m):
    """``2**-floor(log2(m))`` for float32 ``m >= 0`` (exact power of two, clamped to 2**+-126).

    Multiplying a vector by this factor before squaring it keeps ``|v|^2`` inside the float32
    range for any finite ``v`` without changing the direction by a single bit.
    """
    e = (np.ascontiguousarray(m, dtype=F32).view(np.uint32) >> 23) & 0xFF
    e = np.clip(e, 1, 253).astype(np.uint32)
    return ((254 - e) << 23).astype(np.uint32).view(F32)


def normalize(v):
    """Scale-safe normalisation of (..., 3) float32 vectors.

    Returns ``(u, ok)``: ``u = v / |v|`` where ``ok`` (some ``|v_i| > FLT_MIN``, MikkTSpace's
    ``VNotZero``), and ``v`` unchanged elsewhere.
    """
    m = np.abs(v).max(axis=-1)
    ok = m > FLT_MIN
    u = v * pow2_inv(m)[..., None]
    inv = F32(1) / np.sqrt(np.where(ok, dot(u, u), F32(1)))
    return np.where(ok[..., None], u * inv[..., None], v), ok


def unit_angle(a, b):
    """Angle between unit vectors, the numerically stable form Dr.Jit's ``unit_angle`` uses."""
    d = dot(a, b)
    half_sum = np.sqrt(dot(a + b, a + b)) * F32(0.5)
    half_diff = np.sqrt(dot(a - b, a - b)) * F32(0.5)
    return np.where(d < 0, F32(np.pi) - F32(2) * np.arcsin(np.minimum(half_sum, F32(1))),
                    F32(2) * np.arcsin(np.minimum(half_diff, F32(1)))).astype(F32)


def coordinate_system(n):
    """Mitsuba 3.9.1's ``coordinate_system(n)`` (Duff et al. 2017) for unit (..., 3) ``n``.

    ``sign`` is ``copysign(1, n.z)``, so ``n.z = -0.0`` counts as negative, as in Mitsuba's
    C++. Returns the two tangent vectors ``(s, t)``; ``(s, t, n)`` is right-handed.
    """
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    sign = np.copysign(F32(1), z).astype(F32)
    a = F32(-1) / (sign + z)
    b = x * y * a
    s = np.stack([x * x * a * sign + F32(1), b * sign, -x * sign], axis=-1)
    t_y = (y.astype(np.float64) * (y * a) + sign).astype(F32)  # fmadd(y, y*a, sign)
    t = np.stack([b, t_y, -y], axis=-1)
    return s.astype(F32), t.astype(F32)


def gram_schmidt(t, n, w=None):
    """``T = normalize(t - (t.n) n)``, ``B = w cross(n, T)`` for (..., 3) float32 arrays.

    ``n`` must be unit. Where ``t`` is zero or within ~0.014 degrees of ``+-n`` (``|t - (t.n)n|
    <= 2**-12 |t|``) the tangent is ``coordinate_system(n)[0]``. A second projection pass makes
    ``T`` orthogonal to ``n`` to float32 precision. ``w`` defaults to +1.
    """
    tm = np.abs(t).max(axis=-1)
    ts = t * pow2_inv(tm)[..., None]
    p = ts - dot(ts, n)[..., None] * n
    fallback = dot(p, p) <= (GS_REL * GS_REL) * dot(ts, ts)
    u, _ = normalize(p)
    u, _ = normalize(u - dot(u, n)[..., None] * n)
    u = np.where(fallback[..., None], coordinate_system(n)[0], u)
    w = np.ones(u.shape[:-1], F32) if w is None else np.asarray(w, F32)
    return u, w[..., None] * cross(n, u)


# ---------------------------------------------------------------------------------------
# Shared per-face / per-vertex quantities
# ---------------------------------------------------------------------------------------
def _corners(positions, faces):
    return positions[faces[:, 0]], positions[faces[:, 1]], positions[faces[:, 2]]


def face_normals(positions, faces):
    """Unit geometric normals ``normalize(cross(p1-p0, p2-p0))`` (F, 3) and a validity mask.

    Edges are normalised first so that huge or tiny coordinates neither overflow nor
    underflow; invalid (zero-area) faces get ``(0, 0, 1)``.
    """
    p0, p1, p2 = _corners(positions, faces)
    e0, _ = normalize(p1 - p0)
    e1, _ = normalize(p2 - p0)
    n, ok = normalize(cross(e0, e1))
    return np.where(ok[:, None], n, np.array([0, 0, 1], F32)), ok


def vertex_normals(positions, faces):
    """Mitsuba 3.9.1's generated vertex normals (``Mesh::recompute_vertex_normals``, scalar).

    Thuermer-Wuethrich angle weighting: each face adds its unit normal times its interior
    angle at the vertex; faces with a zero cross product are skipped; the sum is normalised;
    vertices without any contribution get Mitsuba's placeholder ``(1, 0, 0)``.
    """
    positions = np.asarray(positions, F32)
    faces = np.asarray(faces)
    V = len(positions)
    n_f, ok = face_normals(positions, faces)
    p = _corners(positions, faces)
    acc = np.zeros((V, 3), np.float64)
    for k in range(3):
        a, _ = normalize(p[(k + 1) % 3] - p[k])
        b, _ = normalize(p[(k + 2) % 3] - p[k])
        contrib = n_f * np.where(ok, unit_angle(a, b), F32(0))[:, None]
        for c in range(3):
            acc[:, c] += np.bincount(faces[:, k], contrib[:, c], minlength=V)
    acc = acc.astype(F32)
    n, ok_v = normalize(acc)
    return np.where(ok_v[:, None], n, np.array([1, 0, 0], F32))


def uv_frame(positions, uvs, faces):
    """Per-face UV derivative directions, Mitsuba's formula (F, 3) x 2, plus ``det`` (F,).

    ``dp_du ~ (duv1.y dp0 - duv0.y dp1) / det``, ``dp_dv ~ (-duv1.x dp0 + duv0.x dp1) / det``
    with ``dp0 = p1 - p0``, ``dp1 = p2 - p0``, ``duv0 = uv1 - uv0``, ``duv1 = uv2 - uv0``,
    ``det = duv0.x duv1.y - duv0.y duv1.x`` (Mitsuba's fused ``fmsub``, emulated in float64).
    Returned as unit directions (the numerator times ``sign(det)``, normalised; zero where
    degenerate). ``uvs=None`` is Mitsuba's no-UV fallback ``dp_du = dp0``, ``dp_dv = dp1``.
    """
    p0, p1, p2 = _corners(positions, faces)
    dp0, dp1 = p1 - p0, p2 - p0
    if uvs is None:
        det = np.ones(len(faces), F32)
        du, dv = dp0, dp1
    else:
        q0, q1, q2 = _corners(uvs, faces)
        duv0, duv1 = q1 - q0, q2 - q0
        det = (duv0[:, 0].astype(np.float64) * duv1[:, 1]
               - (duv0[:, 1] * duv1[:, 0]).astype(np.float64)).astype(F32)
        sgn = np.where(det < 0, F32(-1), F32(1))[:, None]
        # scale the UV deltas by a power of two so tiny/huge UVs stay in range
        us = pow2_inv(np.maximum(np.abs(duv0).max(-1), np.abs(duv1).max(-1)))[:, None]
        a0, a1 = duv0 * us, duv1 * us
        ps = pow2_inv(np.maximum(np.abs(dp0).max(-1), np.abs(dp1).max(-1)))[:, None]
        e0, e1 = dp0 * ps, dp1 * ps
        du = sgn * (a1[:, 1:2] * e0 - a0[:, 1:2] * e1)
        dv = sgn * (-a1[:, 0:1] * e0 + a0[:, 0:1] * e1)
    du, _ = normalize(du)
    dv, _ = normalize(dv)
    return du, dv, det


# ---------------------------------------------------------------------------------------
# The methods
# ---------------------------------------------------------------------------------------
def per_face(positions, uvs, faces):
    """The chapter's per-triangle frame: unit ``T``, ``B``, face normal ``N`` (F, 3), ``w`` (F,).

    Degenerate faces (``det == 0``, or a zero tangent) use ``coordinate_system(N)``.
    """
    n, _ = face_normals(positions, faces)
    t, b, det = uv_frame(positions, uvs, faces)
    bad = (det == 0) | (np.abs(t).max(-1) == 0) | (np.abs(b).max(-1) == 0)
    cs, ct = coordinate_system(n)
    t = np.where(bad[:, None], cs, t)
    b = np.where(bad[:, None], ct, b)
    w = np.where(dot(cross(n, t), b) < 0, F32(-1), F32(1))
    return t, b, n, w


def _mitsuba_dp(positions, uvs, faces):
    """Mitsuba's dp_du/dp_dv directions with its exact ``det == 0`` fallback."""
    n, _ = face_normals(positions, faces)
    du, dv, det = uv_frame(positions, uvs, faces)
    cs, ct = coordinate_system(n)
    bad = (det == 0)[:, None]
    return np.where(bad, cs, du), np.where(bad, ct, dv)


def _corner_normals(normals, faces):
    return normals[faces.reshape(-1)]


def _angle_weights(positions, faces):
    """Interior angle of every corner (F, 3) (zero for degenerate corners)."""
    p = _corners(positions, faces)
    out = np.empty((len(faces), 3), F32)
    for k in range(3):
        a, oa = normalize(p[(k + 1) % 3] - p[k])
        b, ob = normalize(p[(k + 2) % 3] - p[k])
        out[:, k] = np.where(oa & ob, unit_angle(a, b), F32(0))
    return out


def _average(positions, uvs, faces, normals):
    V = len(positions)
    t, b, det = uv_frame(positions, uvs, faces)
    if uvs is not None:
        valid = det != 0
        t, b = t * valid[:, None], b * valid[:, None]
    wgt = _angle_weights(positions, faces)
    acc_t = np.zeros((V, 3), np.float64)
    acc_b = np.zeros((V, 3), np.float64)
    for k in range(3):
        for c in range(3):
            acc_t[:, c] += np.bincount(faces[:, k], t[:, c] * wgt[:, k], minlength=V)
            acc_b[:, c] += np.bincount(faces[:, k], b[:, c] * wgt[:, k], minlength=V)
    acc_t, acc_b = acc_t.astype(F32), acc_b.astype(F32)
    w_v = np.where(dot(cross(normals, acc_t), acc_b) < 0, F32(-1), F32(1))
    fi = faces.reshape(-1)
    return acc_t[fi], w_v[fi]


def _mikktspace(positions, uvs, faces, normals, topology):
    topo = topology
    fc = topo.contrib_faces                     # (Fc,) faces that contribute
    fcs = faces[fc]
    p = _corners(positions, fcs)
    if uvs is None:
        vos = p[1] - p[0]
    else:
        q = _corners(uvs, fcs)
        t21, t31 = q[1] - q[0], q[2] - q[0]
        vos = t31[:, 1:2] * (p[1] - p[0]) - t21[:, 1:2] * (p[2] - p[0])
    vos, _ = normalize(vos)
    vos = vos * topo.face_sign[fc][:, None]
    acc = np.zeros((topo.n_groups, 3), np.float64)
    for k in range(3):
        n = normals[fcs[:, k]]
        t, _ = normalize(vos - dot(n, vos)[:, None] * n)
        v1 = p[(k + 2) % 3] - p[k]
        v2 = p[(k + 1) % 3] - p[k]
        v1, o1 = normalize(v1 - dot(n, v1)[:, None] * n)
        v2, o2 = normalize(v2 - dot(n, v2)[:, None] * n)
        ang = np.arccos(np.clip(dot(v1, v2), F32(-1), F32(1)))    # MikkTSpace's weight
        g = topo.corner_group.reshape(-1, 3)[fc, k]
        for c in range(3):
            acc[:, c] += np.bincount(g, t[:, c] * ang, minlength=topo.n_groups)
    acc, _ = normalize(acc.astype(F32))
    acc = np.concatenate([acc, np.array([[1, 0, 0]], F32)])   # row -1: the default frame
    out = topo.corner_out.reshape(-1)
    return acc[out], topo.corner_sign.reshape(-1)


def corner_tangents(positions, uvs, faces, normals, method, topology=None):
    """numpy baseline of :func:`mi_normalmap.tangents.corner_tangents` (validated inputs).

    Args:
        positions: (V, 3) float32. uvs: (V, 2) float32 or None. faces: (F, 3) int.
        normals: (V, 3) float32 unit vertex normals (already generated when the user gave none).
        method: one of ``"per_face"``, ``"mitsuba"``, ``"average"``, ``"mikktspace"``.
        topology: a :class:`~mi_normalmap.tangents.TangentTopology` (``"mikktspace"`` only).

    Returns:
        (F, 3, 4) float32: unit tangent xyz and sign w per corner.
    """
    positions = np.asarray(positions, F32)
    normals = np.asarray(normals, F32)
    F = len(faces)
    n_c = _corner_normals(normals, faces)
    if method == "per_face":
        t, _, _, w = per_face(positions, uvs, faces)
        t, w = np.repeat(t, 3, axis=0), np.repeat(w, 3)
    elif method == "mitsuba":
        du, dv = _mitsuba_dp(positions, uvs, faces)
        du, dv = np.repeat(du, 3, axis=0), np.repeat(dv, 3, axis=0)
        s, _ = gram_schmidt(du, n_c)
        w = np.where(dot(cross(n_c, s), dv) < 0, F32(-1), F32(1))
        t = s
    elif method == "average":
        t, w = _average(positions, uvs, faces, normals)
    elif method == "mikktspace":
        t, w = _mikktspace(positions, uvs, faces, normals, topology)
    else:
        raise ValueError(f"method={method!r}: unknown; accepted: per_face, mitsuba, average, "
                         "mikktspace")
    t, _ = gram_schmidt(t, n_c)
    out = np.empty((F * 3, 4), F32)
    out[:, :3] = t
    out[:, 3] = w
    return out.reshape(F, 3, 4)
