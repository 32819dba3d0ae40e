"""Tangent-space normal maps as data: unit vectors <-> RGB, green conventions, quantisation.

Pure numpy; this module imports nothing else of the package (but its private argument checks,
:mod:`._checks`) and nothing of Mitsuba.

Spaces and conventions
----------------------
Every vector here is a **tangent-space** normal ``n = (x, y, z)`` in one fixed frame: ``+z``
along the surface normal, ``+x`` along the tangent (``+u``, the image's right), ``+y`` along the
bitangent towards the image's **top** row (glTF's and OpenGL's frame). Vectors live in the last
axis of an array of shape ``(..., 3)``.

The *encoding* stores ``rgb = n * 0.5 + 0.5`` (so each channel is in ``[0, 1]``) and decodes with
``n = normalize(rgb * 2 - 1)``. It is a **raw, linear** encoding: normal maps must never be
sRGB-decoded (Mitsuba: ``<bitmap raw="true">``).

``convention`` says only how a map *stores* green; the vectors going in and coming out are always
in the frame above:

* ``"opengl"`` (glTF, Blender, Mitsuba's sphere and OBJ assets): ``G = y * 0.5 + 0.5``: ``+G``
  points towards the **top** row of the image ("Y+", "green up").
* ``"directx"`` (Unreal, 3ds Max, Substance's DirectX export): ``G = -y * 0.5 + 0.5``: ``+G``
  points towards the **bottom** row of the image ("Y-", "green down"). Converting a map between
  the two flips green: ``G -> 1 - G``.

Dr.Jit inputs
-------------
Functions accept numpy-convertible data. Dr.Jit tensors are converted with ``np.asarray``;
Dr.Jit JIT 3-vectors (``mi.Vector3f``, ``mi.Color3f``, structure of arrays, shape ``(3, N)``) are
converted to ``(N, 3)``. Results are always numpy arrays.

Quantisation error
------------------
With ``M = 2**bits - 1`` codes, rounding moves each channel of ``rgb`` by at most ``1 / (2 M)``,
i.e. each component of ``rgb * 2 - 1`` by at most ``d = 1 / M``. The error vector ``e`` of the
decoded (not yet renormalised) vector ``n + e`` therefore has ``|e| <= sqrt(3) d``. For a unit
``n`` and ``|e| = r < 1`` the direction of ``n + e`` is furthest from ``n`` when ``n + e`` is
tangent to the sphere of radius ``r`` around ``n``, where ``sin(angle) = r``. Renormalising does
not change the direction, so the angle between ``n`` and the decoded unit vector is at most
``asin(sqrt(3) / M)``: 0.3892 degrees at 8 bits, 0.001514 degrees at 16 bits. This is tight:
it is approached where all three channels sit half a code from their rounded values and the error
``e`` is perpendicular to ``n``, which happens near every ``n`` with ``s . n = 0`` for a sign
vector ``s = (+-1, +-1, +-1)``, e.g. ``n = (1, 1, 0) / sqrt(2)``.

That is exact arithmetic. The round trip through this module also rounds to float32 three times:
the encoded ``rgb`` and the dequantised ``rgb`` (each by at most ``2**-25`` per channel, so
``2**-24`` per component of ``rgb * 2 - 1``) and the decoded unit vector (at most ``2**-25`` per
component). Hence the bound :func:`quantization_error_bound` states and the tests hold the code
to::

    asin(sqrt(3) * (1 / M + 2**-23)) + asin(sqrt(3) * 2**-25)

(float64 intermediate rounding, below 1e-12 rad, is ignored). The float32 terms add 2.6e-7 rad,
1% of the 16-bit bound and nothing visible at 8 bits.
"""
from __future__ import annotations

import math
import sys

import numpy as np

from .._util import Checks, first_index

__all__ = [
    "CONVENTIONS",
    "BIT_DEPTHS",
    "encode_normals",
    "decode_normals",
    "flip_green",
    "convert_convention",
    "quantize",
    "dequantize",
    "quantization_error_bound",
    "angle_between",
]

#: Accepted values of every ``convention`` parameter.
CONVENTIONS = ("opengl", "directx")

#: Accepted values of every ``bits`` parameter, and the integer dtype of their codes.
BIT_DEPTHS = {8: np.uint8, 16: np.uint16}

#: Vectors shorter than this are treated as zero-length (no direction to decode).
_MIN_LENGTH = 1e-6

_MODULE = "mi_normalmap.textures"


# ---------------------------------------------------------------------------------------
# Input checking
# ---------------------------------------------------------------------------------------
def _to_numpy(x) -> np.ndarray:
    """``x`` as a numpy array; Dr.Jit JIT vectors (SoA, shape (3, N)) become (N, 3)."""
    dr = sys.modules.get("drjit")          # a Dr.Jit array implies drjit is imported already
    if dr is not None and dr.is_array_v(x):
        arr = np.asarray(x)
        if not dr.is_tensor_v(x) and dr.depth_v(x) >= 2:
            arr = np.moveaxis(arr, 0, -1)
        return arr
    return np.asarray(x)


_check = Checks(_MODULE)  # the shared argument checks, their messages naming this module


def _check_convention(func: str, convention) -> str:
    return _check.one_of(func, "convention", convention, CONVENTIONS)


def _check_bits(func: str, bits) -> int:
    if isinstance(bits, bool) or bits not in BIT_DEPTHS:
        raise _check.fail(func, f"bits must be one of {tuple(BIT_DEPTHS)}; got {bits!r}")
    return int(bits)


def _check_triples(func: str, name: str, x, *, unit_range: bool) -> np.ndarray:
    """``x`` as a float64 (..., 3) array with finite values (in [0, 1] if ``unit_range``)."""
    arr = _to_numpy(x)
    if arr.dtype.kind in "iu" and unit_range:
        raise TypeError(f"{_MODULE}.{func}(): {name} has integer dtype {arr.dtype}; expected "
                        f"floats in [0, 1] (convert integer codes with dequantize(codes, bits))")
    _check.real_dtype(func, name, arr)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise _check.fail(func, f"{name} must have shape (..., 3) (three channels in the last "
                                 f"axis); got shape {arr.shape}")
    arr = _check.finite(func, name, arr)
    return _check.unit_interval(func, name, arr) if unit_range else arr


def _normalize(func: str, name: str, v: np.ndarray, what: str) -> np.ndarray:
    """Unit vectors along ``v`` (float64, (..., 3)); zero-length vectors raise."""
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    short = length[..., 0] < _MIN_LENGTH
    if short.any():
        idx = first_index(short)
        raise _check.fail(func, f"{name} holds {int(short.sum())} zero-length {what} (length < "
                                 f"{_MIN_LENGTH:g}), the first {v[idx].tolist()} at index {idx}; "
                                 f"accepted: vectors with a direction")
    return v / length


# ---------------------------------------------------------------------------------------
# Encoding
# ---------------------------------------------------------------------------------------
def encode_normals(n, convention: str = "opengl") -> np.ndarray:
    """Encode tangent-space normals as normal-map RGB.

    Args:
        n: (..., 3) tangent-space vectors in the module's frame (``+z`` = surface normal, ``+y``
            towards the image's top row). They are normalised first, so they need not be unit
            length, but they must be finite and non-zero.
        convention: ``"opengl"`` (``G = y * 0.5 + 0.5``, +G towards the top row) or
            ``"directx"`` (``G = -y * 0.5 + 0.5``, +G towards the bottom row).

    Returns:
        (..., 3) float32 ``rgb = n * 0.5 + 0.5`` in ``[0, 1]``, raw (linear, no sRGB curve).

    Raises:
        TypeError: ``n`` is not a real-valued array.
        ValueError: wrong shape, non-finite values, zero-length vectors, unknown convention.
    """
    func = "encode_normals"
    _check_convention(func, convention)
    v = _normalize(func, "n", _check_triples(func, "n", n, unit_range=False), "vector(s)")
    if convention == "directx":
        v[..., 1] = -v[..., 1]
    return np.clip(v * 0.5 + 0.5, 0.0, 1.0).astype(np.float32)


def decode_normals(rgb, convention: str = "opengl", strength: float = 1.0) -> np.ndarray:
    """Decode normal-map RGB to unit tangent-space normals.

    ``n = normalize((rgb * 2 - 1) * (strength, strength, 1))`` after undoing the green flip of
    ``"directx"`` maps: ``strength`` is glTF's ``normalTexture.scale`` (0 flattens the map, 1
    leaves it as stored, > 1 exaggerates it, < 0 inverts the relief).

    Args:
        rgb: (..., 3) float values in ``[0, 1]``, raw (as stored, without sRGB decoding).
            Integer codes must go through :func:`dequantize` first.
        convention: ``"opengl"`` or ``"directx"``: how the map's green channel was written.
        strength: finite real number scaling the tangential components ``x`` and ``y``.

    Returns:
        (..., 3) float32 unit tangent-space vectors in the module's frame (``+y`` towards the
        image's top row), whatever the map's convention.

    Raises:
        TypeError: integer or non-numeric ``rgb``, non-numeric ``strength``.
        ValueError: wrong shape, non-finite values or values outside ``[0, 1]``, unknown
            convention, non-finite strength, or a texel decoding to a zero-length vector
            (e.g. ``rgb = (0.5, 0.5, 0.5)``, or ``strength = 0`` with ``b = 0.5``).
    """
    func = "decode_normals"
    _check_convention(func, convention)
    s = _check.real(func, "strength", strength)
    v = _check_triples(func, "rgb", rgb, unit_range=True) * 2.0 - 1.0
    if convention == "directx":
        v[..., 1] = -v[..., 1]
    v[..., :2] *= s
    return _normalize(func, "rgb", v, "normal(s) after decoding").astype(np.float32)


def _encoded_map(func: str, rgb) -> np.ndarray:
    """An encoded map as a new array: unsigned codes as they are, floats checked in [0, 1]."""
    arr = _to_numpy(rgb)
    if arr.dtype.kind == "u":
        if arr.ndim == 0 or arr.shape[-1] != 3:
            raise _check.fail(func, f"rgb must have shape (..., 3); got shape {arr.shape}")
        return arr.copy()
    return _check_triples(func, "rgb", arr, unit_range=True).astype(np.float32)


def flip_green(rgb) -> np.ndarray:
    """Flip the green channel: convert an OpenGL map to DirectX or back.

    Args:
        rgb: (..., 3) encoded map, either floats in ``[0, 1]`` (``G -> 1 - G``) or unsigned
            integer codes (``G -> max - G`` with ``max`` the dtype's largest value, e.g. 255
            for uint8). Red and blue are unchanged.

    Returns:
        A new array of the same shape; float input comes back as float32, codes keep their
        dtype.
    """
    out = _encoded_map("flip_green", rgb)
    top = np.iinfo(out.dtype).max if out.dtype.kind == "u" else 1.0
    out[..., 1] = top - out[..., 1]
    return out


def convert_convention(rgb, src: str, dst: str) -> np.ndarray:
    """Re-express an encoded map written in convention ``src`` in convention ``dst``.

    Args:
        rgb: as for :func:`flip_green`.
        src, dst: ``"opengl"`` or ``"directx"``.

    Returns:
        ``flip_green(rgb)`` if the conventions differ, else an unchanged copy (float32 for
        float input, the same dtype for unsigned integer codes).
    """
    func = "convert_convention"
    _check_convention(func, src)
    _check_convention(func, dst)
    return flip_green(rgb) if src != dst else _encoded_map(func, rgb)


# ---------------------------------------------------------------------------------------
# Quantisation
# ---------------------------------------------------------------------------------------
def quantize(rgb, bits: int) -> np.ndarray:
    """Round encoded values in ``[0, 1]`` to ``bits``-bit integer codes.

    ``code = rint(rgb * (2**bits - 1))`` (round half to even), as an image file stores them.

    Args:
        rgb: (..., 3) floats in ``[0, 1]`` (any encoded map, e.g. from :func:`encode_normals`).
        bits: 8 (uint8 codes) or 16 (uint16 codes).

    Returns:
        (..., 3) uint8 or uint16 codes.

    Raises:
        TypeError: integer (already quantised) or non-numeric ``rgb``.
        ValueError: wrong shape, non-finite values or values outside ``[0, 1]``, bits not 8
            or 16.
    """
    func = "quantize"
    bits = _check_bits(func, bits)
    arr = _check_triples(func, "rgb", rgb, unit_range=True)
    return np.rint(arr * (2**bits - 1)).astype(BIT_DEPTHS[bits])


def dequantize(codes, bits: int) -> np.ndarray:
    """Integer codes back to encoded values in ``[0, 1]``: ``codes / (2**bits - 1)``.

    Args:
        codes: (..., 3) integer array with values in ``[0, 2**bits - 1]``.
        bits: 8 or 16.

    Returns:
        (..., 3) float32 in ``[0, 1]``.

    Raises:
        TypeError: ``codes`` is not an integer array.
        ValueError: wrong shape, codes out of range, bits not 8 or 16.
    """
    func = "dequantize"
    bits = _check_bits(func, bits)
    arr = _to_numpy(codes)
    if arr.dtype.kind not in "iu":
        raise TypeError(f"{_MODULE}.{func}(): codes must be an integer array; got dtype "
                        f"{arr.dtype}")
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise _check.fail(func, f"codes must have shape (..., 3); got shape {arr.shape}")
    top = 2**bits - 1
    out = (arr < 0) | (arr > top)
    if out.any():
        idx = first_index(out)
        raise _check.fail(func, f"codes must lie in [0, {top}] for bits={bits}; got "
                                 f"{int(out.sum())} code(s) outside, the first {arr[idx]} at "
                                 f"index {idx}")
    return (arr.astype(np.float64) / top).astype(np.float32)


def quantization_error_bound(bits: int) -> float:
    """Worst-case angle (radians) between a unit normal and its quantised round trip.

    The round trip is ``decode_normals(dequantize(quantize(encode_normals(n), bits), bits))``
    (same convention, ``strength=1``). With ``M = 2**bits - 1`` the bound is
    ``asin(sqrt(3) * (1 / M + 2**-23)) + asin(sqrt(3) * 2**-25)``: half a code per channel plus
    this module's float32 roundings (the module docstring derives it). Values: 6.793e-3 rad
    (0.3892 deg) for 8 bits, 2.669e-5 rad (0.001529 deg) for 16 bits.

    Raises:
        ValueError: ``bits`` is not 8 or 16.
    """
    bits = _check_bits("quantization_error_bound", bits)
    per_component = 1.0 / (2**bits - 1) + 2.0**-23
    return math.asin(math.sqrt(3.0) * per_component) + math.asin(math.sqrt(3.0) * 2.0**-25)


def angle_between(a, b) -> np.ndarray:
    """Angle in radians between vectors ``a`` and ``b``, accurate at small angles.

    Args:
        a, b: (..., 3) broadcastable, any non-zero length.

    Returns:
        (...,) float64 ``atan2(|a x b|, a . b)`` in ``[0, pi]`` (exact to float64 rounding even
        for nearly parallel vectors, unlike ``acos`` of the dot product).
    """
    a = _check_triples("angle_between", "a", a, unit_range=False)
    b = _check_triples("angle_between", "b", b, unit_range=False)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))
