"""Mitsuba's ``bitmap`` texture in float64: bilinear/nearest lookups, repeat/mirror/clamp,
8-bit files decoded as Mitsuba decodes them (``raw`` or sRGB).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ..images import srgb_decode
from ._checks import _choice


#: Texture filters of Mitsuba's ``bitmap`` (its ``filter_type`` property).
FILTER_TYPES = ("bilinear", "nearest")
#: Wrap modes of Mitsuba's ``bitmap`` (its ``wrap_mode`` property).
WRAP_MODES = ("repeat", "mirror", "clamp")


def _wrap(index: np.ndarray, size: int, mode: str) -> np.ndarray:
    """Resolve integer texel indices outside ``[0, size)`` like Dr.Jit's ``Texture``."""
    if mode == "repeat":
        return np.mod(index, size)
    if mode == "clamp":
        return np.clip(index, 0, size - 1)
    period = np.mod(index, 2 * size)  # mirror: every other repetition is flipped
    return np.where(period < size, period, 2 * size - 1 - period)


@dataclass(frozen=True, eq=False)
class ImageTexture:
    """An image texture, evaluated as Mitsuba's ``bitmap`` plugin evaluates it.

    Attributes:
        data: (H, W, C) float64, the values Mitsuba filters: linear (a file read with
            ``raw=False`` is already sRGB-decoded here). Row 0 is the **top** row of the
            image and ``v = 0``; column 0 is ``u = 0``.
        filter_type: ``"bilinear"`` or ``"nearest"`` (:data:`FILTER_TYPES`).
        wrap_mode: ``"repeat"``, ``"mirror"`` or ``"clamp"`` (:data:`WRAP_MODES`).
        filename: the image file ``data`` was read from (:func:`load_texture`), or ``None``.
            Scene builders hand Mitsuba the file itself when it is set.
        raw: how Mitsuba must read ``filename``: ``True`` as stored (normal maps), ``False``
            sRGB-decoded (colour textures). Without ``filename`` the data is used as it is.
    """

    data: np.ndarray
    filter_type: str = "bilinear"
    wrap_mode: str = "repeat"
    filename: str | None = None
    raw: bool = True

    def __post_init__(self):
        try:
            data = np.array(self.data, dtype=np.float64)
        except (TypeError, ValueError):
            raise TypeError("ImageTexture: data must be a numeric (H, W, C) array, "
                            f"got {type(self.data).__name__}") from None
        if data.ndim != 3 or data.shape[0] < 1 or data.shape[1] < 1 or data.shape[2] < 1:
            raise ValueError(f"ImageTexture: data must have shape (H, W, C), got {data.shape}")
        if not np.all(np.isfinite(data)):
            raise ValueError("ImageTexture: data contains NaN or infinite values")
        data.setflags(write=False)
        object.__setattr__(self, "data", data)
        _choice("ImageTexture", "filter_type", self.filter_type, FILTER_TYPES)
        _choice("ImageTexture", "wrap_mode", self.wrap_mode, WRAP_MODES)
        if not isinstance(self.raw, bool):
            raise TypeError(f"ImageTexture: raw must be a bool, got {self.raw!r}")
        if self.filename is not None:
            object.__setattr__(self, "filename", os.fspath(self.filename))

    @property
    def channels(self) -> int:
        """Number of channels ``C``."""
        return self.data.shape[2]

    def eval(self, uv) -> np.ndarray:
        """Texture values at ``uv``.

        Args:
            uv: (..., 2) texture coordinates, ``u`` to the right, ``v`` down the image.

        Returns:
            (..., C) float64.
        """
        uv = np.asarray(uv, dtype=np.float64)
        if uv.shape[-1:] != (2,):
            raise ValueError(f"ImageTexture.eval: uv must have shape (..., 2), got {uv.shape}")
        h, w, _ = self.data.shape
        x = uv[..., 0] * w
        y = uv[..., 1] * h
        if self.filter_type == "nearest":
            col = _wrap(np.floor(x).astype(np.int64), w, self.wrap_mode)
            row = _wrap(np.floor(y).astype(np.int64), h, self.wrap_mode)
            return self.data[row, col]
        x = x - 0.5  # texel centres sit at half-integer positions
        y = y - 0.5
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = (x - x0)[..., None]
        fy = (y - y0)[..., None]
        c0 = _wrap(x0.astype(np.int64), w, self.wrap_mode)
        c1 = _wrap(x0.astype(np.int64) + 1, w, self.wrap_mode)
        r0 = _wrap(y0.astype(np.int64), h, self.wrap_mode)
        r1 = _wrap(y0.astype(np.int64) + 1, h, self.wrap_mode)
        d = self.data
        top = d[r0, c0] * (1.0 - fx) + d[r0, c1] * fx
        bottom = d[r1, c0] * (1.0 - fx) + d[r1, c1] * fx
        return top * (1.0 - fy) + bottom * fy


def load_texture(path, *, raw: bool, filter_type: str = "bilinear",
                 wrap_mode: str = "repeat") -> ImageTexture:
    """Read an 8-bit RGB image file (PNG, JPEG, ...) into an :class:`ImageTexture`.

    The values are what Mitsuba's ``bitmap`` loads from the same file: ``code / 255`` with
    ``raw=True``, and :func:`mi_normalmap.images.srgb_decode` of that with ``raw=False``.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not an 8-bit RGB image (Pillow would silently truncate
            16-bit colour images, so they are refused), or a bad filter/wrap mode.
    """
    from PIL import Image

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"load_texture: path={path!r} does not exist")
    with Image.open(path) as im:
        # Pillow reports a 16-bit colour PNG as mode "RGB" and truncates it to 8 bits; the
        # decoder's raw mode ("RGB;16B") tells the truth.
        raw_modes = sorted({str(tile.args) for tile in im.tile})
        if im.mode != "RGB" or any("16" in m for m in raw_modes):
            raise ValueError(f"load_texture: {path!r} is a {im.mode} image (decoded as "
                             f"{', '.join(raw_modes)}); accepted: 8-bit RGB")
        codes = np.asarray(im, dtype=np.uint8)
    data = codes.astype(np.float64) / 255.0
    if not raw:
        data = srgb_decode(data)
    return ImageTexture(data, filter_type=filter_type, wrap_mode=wrap_mode,
                        filename=path, raw=bool(raw))


def _param(value, uv: np.ndarray) -> np.ndarray:
    """A material parameter at ``uv``: (..., C) from a texture, else the constant itself."""
    if isinstance(value, ImageTexture):
        return value.eval(uv)
    return value
