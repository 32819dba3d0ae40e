"""Height fields -> tangent-space normal maps; texture arrays -> PNG files.

Image and tangent-space orientation (used throughout)
-----------------------------------------------------
Arrays are images: shape ``(H, W)`` or ``(H, W, C)``, **row 0 is the top of the picture**,
column 0 its left edge. This is how Mitsuba's ``bitmap`` texture reads a file: ``v = 0`` is the
top row, ``u`` grows to the right.

Tangent-space normals ``(x, y, z)``: ``+z`` is the surface normal, ``+x`` is ``+u``, i.e. towards
the image's **right** (increasing column). ``+y`` depends on ``convention``:

* ``"opengl"``: ``+y`` points towards the **top row** of the image (decreasing row index). A
  height that increases towards the top row tilts the normal towards the bottom (``y < 0``).
* ``"directx"``: ``+y`` points towards the **bottom row** (increasing row index).

:mod:`mi_normalmap.textures.encoding` works with normals in the ``"opengl"`` frame (its ``convention``
only says how green is *stored*). So the map of convention ``c`` is
``encode_normals(height_to_normal(h), c)``, which equals
``height_to_normal(h, convention=c) * 0.5 + 0.5``: a normal expressed in the frame of ``c`` is
stored without a flip. (Encoding a ``"directx"``-frame result with ``convention="directx"``
would flip green twice.)

The procedural brick wall that uses these is :mod:`mi_normalmap.textures.bricks`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .._util import Checks
from ..images import srgb_encode
from ..io.png import write_png
from .encoding import CONVENTIONS

__all__ = [
    "WRAP_MODES",
    "height_to_normal",
    "write_height_png",
    "write_texture_png",
]

#: Accepted values of ``wrap``: how :func:`height_to_normal` treats texels beyond the border.
WRAP_MODES = ("repeat", "clamp")

_MODULE = "mi_normalmap.textures"


# ---------------------------------------------------------------------------------------
# Input checking
# ---------------------------------------------------------------------------------------
_check = Checks(_MODULE)  # the shared argument checks, their messages naming this module


def _image(func: str, name: str, x, shapes: tuple[str, ...]) -> np.ndarray:
    """``x`` as a finite float64 array of ndim 2 ('H, W') and/or 3 ('H, W, 3') in ``shapes``."""
    arr = _check.real_dtype(func, name, np.asarray(x))
    ok = ("H, W" in shapes and arr.ndim == 2) or \
         ("H, W, 3" in shapes and arr.ndim == 3 and arr.shape[2] == 3)
    if not ok:
        accepted = " or ".join(f"({s})" for s in shapes)
        raise _check.fail(func, f"{name} must have shape {accepted}; got shape {arr.shape}")
    return _check.finite(func, name, arr)


# ---------------------------------------------------------------------------------------
# Height field -> normal map
# ---------------------------------------------------------------------------------------
def height_to_normal(height, strength: float = 1.0, wrap: str = "repeat",
                     convention: str = "opengl", texel_size: float = 1.0) -> np.ndarray:
    """Tangent-space normals of the surface ``z = strength * height`` by central differences.

    With ``t = texel_size``, ``s = strength`` and ``h[r, c]`` (row ``r`` from the top, column
    ``c`` from the left)::

        dh/dx = (h[r, c + 1] - h[r, c - 1]) / (2 t)      # +x = image right (+u)
        dh/dy = (h[r - 1, c] - h[r + 1, c]) / (2 t)      # +y = image up ("opengl")
        n     = normalize(-s dh/dx, -s dh/dy, 1)

    and for ``"directx"`` (``+y`` = image down) the ``y`` component is negated. So in
    ``"opengl"`` a height increasing towards the top row gives ``y < 0``: the normal leans
    towards the bottom of the picture, away from the slope.

    Args:
        height: (H, W) real array, ``H, W >= 3``, in the same length unit as ``texel_size``.
        strength: finite real factor on the height (0: flat map; negative: inverted relief).
        wrap: texels beyond the border: ``"repeat"`` (the image tiles: column -1 is column
            W - 1) or ``"clamp"`` (the border texel repeats, halving the border slope).
        convention: ``"opengl"`` or ``"directx"``, the direction of ``+y`` (see above).
        texel_size: finite distance ``> 0`` between neighbouring texel centres.

    Returns:
        (H, W, 3) float32 unit tangent-space normals, ``z > 0``, in the frame of
        ``convention``: ``n * 0.5 + 0.5`` is the normal map of that convention. The default
        (``"opengl"``) frame is the one :func:`~mi_normalmap.textures.encoding.encode_normals` expects.

    Raises:
        TypeError: non-numeric arguments.
        ValueError: wrong shape, fewer than 3 rows or columns, non-finite values, unknown
            ``wrap`` or ``convention``, ``texel_size <= 0``.
    """
    func = "height_to_normal"
    h = _image(func, "height", height, ("H, W",))
    if min(h.shape) < 3:
        raise _check.fail(func, f"height must have at least 3 rows and 3 columns (central "
                                 f"differences); got shape {h.shape}")
    s = _check.real(func, "strength", strength)
    t = _check.real(func, "texel_size", texel_size, low=0.0, low_open=True)
    _check.one_of(func, "wrap", wrap, WRAP_MODES)
    _check.one_of(func, "convention", convention, CONVENTIONS)

    p = np.pad(h, 1, mode="wrap" if wrap == "repeat" else "edge")
    dh_dx = (p[1:-1, 2:] - p[1:-1, :-2]) / (2.0 * t)
    dh_dy_up = (p[:-2, 1:-1] - p[2:, 1:-1]) / (2.0 * t)
    n = np.stack([-s * dh_dx, -s * dh_dy_up, np.ones_like(h)], axis=-1)
    if convention == "directx":
        n[..., 1] = -n[..., 1]
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return n.astype(np.float32)


# ---------------------------------------------------------------------------------------
# Writing textures
# ---------------------------------------------------------------------------------------
def _check_directory(func: str, path) -> Path:
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"{_MODULE}.{func}(): the directory of path {str(path)!r} "
                                f"does not exist; create it first")
    return path


def write_texture_png(path, rgb, srgb: bool) -> Path:
    """Write an (H, W, 3) or (H, W) image with values in ``[0, 1]`` as an 8-bit PNG, atomically.

    Codes are ``rint(value * 255)`` of the values as given (``srgb=False``) or after the sRGB
    transfer function (``srgb=True``).

    Args:
        path: destination; its directory must exist. An existing file is replaced only once
            the new one is complete.
        rgb: (H, W, 3) RGB or (H, W) grey values in ``[0, 1]``.
        srgb: ``True`` for colour given in *linear* RGB, stored sRGB-encoded (load it in
            Mitsuba with ``raw="false"``, the default). ``False`` for data that must stay
            linear, such as normal maps, stored raw (load with ``raw="true"``).

    Returns:
        The path written.

    Raises:
        TypeError: ``srgb`` is not a bool, ``rgb`` is not numeric.
        ValueError: wrong shape, non-finite values or values outside ``[0, 1]``.
        FileNotFoundError: the directory of ``path`` does not exist.
    """
    func = "write_texture_png"
    if not isinstance(srgb, (bool, np.bool_)):
        raise TypeError(f"{_MODULE}.{func}(): srgb must be True or False; got {srgb!r}")
    arr = _check.unit_interval(func, "rgb", _image(func, "rgb", rgb, ("H, W, 3", "H, W")))
    path = _check_directory(func, path)
    values = srgb_encode(arr) if srgb else arr
    return write_png(path, np.rint(values * 255).astype(np.uint8))


def write_height_png(path, height) -> int:
    """Write an (H, W) height map in ``[0, 1]`` as a linear grayscale PNG, atomically.

    The file is 16-bit grey, codes ``rint(h * 65535)`` (Pillow >= 10, a dependency, writes
    mode ``I;16``; the tests check the round trip).

    Returns:
        The bit depth written: 16.

    Raises:
        ValueError: wrong shape, non-finite values or values outside ``[0, 1]``.
        FileNotFoundError: the directory of ``path`` does not exist.
    """
    func = "write_height_png"
    arr = _check.unit_interval(func, "height", _image(func, "height", height, ("H, W",)))
    path = _check_directory(func, path)
    write_png(path, np.rint(arr * 65535).astype(np.uint16))
    return 16
