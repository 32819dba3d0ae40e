"""Input validation shared by :mod:`mi_normalmap.tangents` and its topology builder.

Every public entry point of the tangent code funnels its mesh through :func:`check_mesh`,
which accepts numpy arrays, nested sequences and Dr.Jit arrays (``Array3f``-like nested
arrays, flat buffers such as Mitsuba's ``vertex_positions``/``faces`` parameters, tensors)
and either returns clean float32 / int64 numpy arrays or raises a :class:`ValueError` that
names the parameter, what it received and what is accepted.
"""
from __future__ import annotations

import numpy as np

from ._tangents_numpy import normalize

__all__ = ["check_mesh", "to_numpy"]


def to_numpy(x, cols: int, name: str, where: str) -> np.ndarray:
    """``x`` as a numpy array of shape (n, cols) (a flat Dr.Jit buffer is reshaped)."""
    try:
        import drjit as dr

        is_dr = dr.is_array_v(x)
    except ImportError:  # pragma: no cover - drjit is a dependency
        is_dr = False
    if is_dr:
        if dr.is_tensor_v(x):
            arr = np.asarray(x)
        elif dr.depth_v(x) >= 2:                      # Array3f-like: (cols, n) -> (n, cols)
            arr = np.asarray(x).T
        else:                                          # flat buffer of cols * n values
            arr = np.asarray(x)
            if arr.ndim == 1 and arr.size % cols == 0:
                arr = arr.reshape(-1, cols)
    else:
        try:
            arr = np.asarray(x)
        except Exception as exc:  # ragged lists etc.
            raise ValueError(f"{where}: {name} could not be converted to an array ({exc}); "
                             f"expected an (N, {cols}) array") from None
    if arr.dtype == object or arr.dtype.kind not in "fiu":
        raise ValueError(f"{where}: {name} has dtype {arr.dtype}; expected a real "
                         f"{'integer' if name == 'faces' else 'floating-point'} array")
    if arr.ndim != 2 or arr.shape[1] != cols:
        raise ValueError(f"{where}: {name} has shape {arr.shape}; expected (N, {cols})")
    return arr


def _finite_f32(arr, name, where):
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.ascontiguousarray(arr, dtype=np.float32)
    bad = ~np.isfinite(out)
    if bad.any():
        row = int(np.flatnonzero(bad.any(axis=1))[0])
        raise ValueError(f"{where}: {name}[{row}] = {arr[row].tolist()} is not finite in "
                         "float32 (NaN, Inf or beyond +-3.4e38); expected finite values")
    return out


def check_mesh(positions, uvs, faces, normals, *, where: str):
    """Validate a triangle mesh; return ``(P, UV, F, N)`` as numpy arrays.

    Returns:
        P: (V, 3) float32. UV: (V, 2) float32 or None. F: (F, 3) int64.
        N: (V, 3) float32 unit normals, or None when ``normals`` is None.

    Raises:
        ValueError: wrong dtype or shape, NaN/Inf (or a value beyond float32), a face index
            that is negative or ``>= V``, a zero-length normal.
    """
    P = _finite_f32(to_numpy(positions, 3, "positions", where), "positions", where)
    V = len(P)
    Fa = to_numpy(faces, 3, "faces", where)
    if Fa.dtype.kind not in "iu":
        raise ValueError(f"{where}: faces has dtype {Fa.dtype}; expected an integer array "
                         "of vertex indices")
    if Fa.size:
        lo, hi = int(Fa.min()), int(Fa.max())
        if lo < 0 or hi >= V:
            bad = int(np.flatnonzero(((Fa < 0) | (Fa >= V)).any(axis=1))[0])
            raise ValueError(f"{where}: faces[{bad}] = {Fa[bad].tolist()} has an index outside "
                             f"[0, {V - 1}] (V = {V} vertices); expected 0 <= index < V")
    F = np.ascontiguousarray(Fa, dtype=np.int64)
    UV = None
    if uvs is not None:
        UV = _finite_f32(to_numpy(uvs, 2, "uvs", where), "uvs", where)
        if len(UV) != V:
            raise ValueError(f"{where}: uvs has {len(UV)} rows but positions has {V}; "
                             "expected one UV per vertex")
    N = None
    if normals is not None:
        Nr = _finite_f32(to_numpy(normals, 3, "normals", where), "normals", where)
        if len(Nr) != V:
            raise ValueError(f"{where}: normals has {len(Nr)} rows but positions has {V}; "
                             "expected one normal per vertex")
        N, ok = normalize(Nr)
        if not ok.all():
            bad = int(np.flatnonzero(~ok)[0])
            raise ValueError(f"{where}: normals[{bad}] = {Nr[bad].tolist()} has zero length; "
                             "expected non-zero vertex normals (or normals=None)")
    return P, UV, F, N
