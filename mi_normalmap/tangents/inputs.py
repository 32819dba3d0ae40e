"""Input validation shared by :mod:`mi_normalmap.tangents` and its topology builder.

Every public entry point of the tangent code funnels its mesh through :func:`check_arrays`
(the Dr.Jit paths: cheap float32 checks, normals normalised later on the device) or
:func:`check_mesh` (the numpy paths: also int64 faces and unit normals). Both accept numpy
arrays, nested sequences and Dr.Jit arrays (``Array3f``-like nested arrays, flat buffers such
as Mitsuba's ``vertex_positions``/``faces`` parameters, tensors) and either return clean
numpy arrays or raise a :class:`ValueError` that names the parameter, what it received and
what is accepted.
"""
from __future__ import annotations

import drjit as dr
import numpy as np

from .numpy_baseline import FLT_MIN, normalize

__all__ = ["check_arrays", "check_mesh", "same_faces", "to_numpy", "unit_normals",
           "zero_normal_message"]


def to_numpy(x, cols: int, name: str, where: str) -> np.ndarray:
    """``x`` as a numpy array of shape (n, cols) (a flat Dr.Jit buffer is reshaped)."""
    if dr.is_array_v(x):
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


def _finite_f32(arr, name, where, check=True):
    """``arr`` as C-contiguous float32 (no copy when it already is), checked finite."""
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.ascontiguousarray(arr, dtype=np.float32)
    if check and not np.isfinite(out).all():          # one pass, a bool temporary
        row = int(np.flatnonzero(~np.isfinite(out).all(axis=1))[0])
        raise ValueError(f"{where}: {name}[{row}] = {arr[row].tolist()} is not finite in "
                         "float32 (NaN, Inf or beyond +-3.4e38); expected finite values")
    return out


def same_faces(Fa, known) -> bool:
    """(F, 3) integer ``Fa`` equals the int32 faces ``known`` (one pass: no upcast of uint32
    or int32 faces)."""
    if Fa.shape != known.shape:
        return False
    if Fa.dtype == np.uint32:
        known = known.view(np.uint32)
    return bool(np.array_equal(Fa, known))


def _faces_u32(Fa, V, where, check=True):
    """Integer (F, 3) faces checked against ``[0, V)``, as C-contiguous uint32 (no copy for
    C-contiguous uint32 input; a view for int32)."""
    if Fa.dtype.kind not in "iu":
        raise ValueError(f"{where}: faces has dtype {Fa.dtype}; expected an integer array "
                         "of vertex indices")
    if check and Fa.size:
        lo = int(Fa.min()) if Fa.dtype.kind == "i" else 0
        hi = int(Fa.max())
        if lo < 0 or hi >= V:
            bad = int(np.flatnonzero(((Fa < 0) | (Fa >= V)).any(axis=1))[0])
            raise ValueError(f"{where}: faces[{bad}] = {Fa[bad].tolist()} has an index outside "
                             f"[0, {V - 1}] (V = {V} vertices); expected 0 <= index < V")
    if Fa.dtype == np.int32:
        return np.ascontiguousarray(Fa).view(np.uint32)
    return np.ascontiguousarray(Fa, dtype=np.uint32)


def zero_normal_message(N, where: str) -> str:
    """The error message for the first zero-length row of (V, 3) float32 ``N``."""
    bad = int(np.flatnonzero(~(np.abs(N) > FLT_MIN).any(axis=1))[0])
    return (f"{where}: normals[{bad}] = {N[bad].tolist()} has zero length; "
            "expected non-zero vertex normals (or normals=None)")


def check_arrays(positions, uvs, faces, normals, *, where: str, finite: bool = True,
                 face_range: bool = True):
    """Validate a triangle mesh cheaply; return ``(P, UV, F, N)`` without normalising.

    One float32 pass per array: conversion (skipped for C-contiguous float32 / uint32
    input), ``isfinite``, the face index range; no float64 temporaries.

    ``finite=False`` / ``face_range=False`` skip the ``isfinite`` passes / the index range
    check, for a caller that checks these itself (on the device; a kernel must never gather
    with unchecked indices) and calls this again with the defaults for the message.

    Returns:
        P: (V, 3) float32. UV: (V, 2) float32 or None. F: (F, 3) uint32.
        N: (V, 3) float32 normals *as given* (finite, not yet checked for zero length or
        normalised; the Dr.Jit entry points do both on the device), or None.

    Raises:
        ValueError: wrong dtype or shape, NaN/Inf (or a value beyond float32), a face index
            that is negative or ``>= V``.
    """
    P = _finite_f32(to_numpy(positions, 3, "positions", where), "positions", where, finite)
    V = len(P)
    F = _faces_u32(to_numpy(faces, 3, "faces", where), V, where, face_range)
    def per_vertex(value, cols: int, name: str, what: str):
        if value is None:
            return None
        arr = _finite_f32(to_numpy(value, cols, name, where), name, where, finite)
        if len(arr) != V:
            raise ValueError(f"{where}: {name} has {len(arr)} rows but positions has {V}; "
                             f"expected one {what} per vertex")
        return arr

    UV = per_vertex(uvs, 2, "uvs", "UV")
    N = per_vertex(normals, 3, "normals", "normal")
    return P, UV, F, N


def unit_normals(N, where: str) -> np.ndarray:
    """(V, 3) float32 ``N`` normalised (:func:`~.numpy_baseline.normalize`).

    Raises:
        ValueError: a zero-length row.
    """
    Nu, ok = normalize(N)
    if not ok.all():
        raise ValueError(zero_normal_message(N, where))
    return Nu


def check_mesh(positions, uvs, faces, normals, *, where: str):
    """Validate a triangle mesh; return ``(P, UV, F, N)`` as numpy arrays.

    :func:`check_arrays` plus, for the numpy code paths, int64 faces and unit normals.

    Returns:
        P: (V, 3) float32. UV: (V, 2) float32 or None. F: (F, 3) int64.
        N: (V, 3) float32 unit normals, or None when ``normals`` is None.

    Raises:
        ValueError: as :func:`check_arrays`, and a zero-length normal.
    """
    P, UV, F, N = check_arrays(positions, uvs, faces, normals, where=where)
    return P, UV, F.astype(np.int64), None if N is None else unit_normals(N, where)
