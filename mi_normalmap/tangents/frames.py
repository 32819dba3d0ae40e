"""Mitsuba 3.9.1's own shading frame (``si.sh_frame``) at points of meshes and analytic shapes.

:func:`mitsuba_frame` reproduces ``SurfaceInteraction.initialize_sh_frame`` on a triangle mesh
(per-face ``dp_du`` from the ``1/det`` formula, ``det == 0`` -> ``coordinate_system(face n)``,
no-UV ``dp_du = p1 - p0``); :func:`mitsuba_shape_frame` the frames of ``rectangle``, ``disk``
and ``sphere``. Facts and formulas: the conventions page of ../shared and docs/tangents.md.
"""
from __future__ import annotations

import math

import drjit as dr
import numpy as np

from . import numpy_baseline as _np
from .backend import _jit, _up, resolve_backend
from .inputs import check_mesh
from .kernels import (_face_normal_dr, _gram_schmidt_dr, _mitsuba_dp_dr, _normalize,
                      _vertex_normals_dr)

__all__ = ["SHAPES", "mitsuba_frame", "mitsuba_shape_frame"]

#: Analytic Mitsuba shapes :func:`mitsuba_shape_frame` reproduces.
SHAPES = ("rectangle", "disk", "sphere")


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


def _frame_out(s, t, n):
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
    return _frame_out(s, t, n)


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
    return _frame_out(s, t, nd)
