"""PNG (and other Pillow-readable 8-bit) image files: integer codes in and out.

The arrays are *codes*, not values: ``uint8`` (8-bit files) or ``uint16`` (16-bit files), of
shape ``(H, W)`` (grey), ``(H, W, 3)`` (RGB) or ``(H, W, 4)`` (RGBA), row 0 the top of the
picture. What the codes mean (sRGB-encoded colour, raw normal-map data, linear height) is the
caller's business: see :mod:`mi_normalmap.textures` and :mod:`mi_normalmap.images`.

Writes are atomic (:func:`mi_normalmap._util.atomic_write`). Pillow handles 8-bit files and
16-bit grey; it can neither write a 16-bit *colour* PNG nor read one without dropping the low
bits, so those go through Mitsuba's own ``mi.Bitmap`` codec (no variant needed), which is what
Mitsuba's ``bitmap`` texture will read them with.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .._util import atomic_write

__all__ = ["read_png", "write_png"]

_MODES = {("uint8", 2): "L", ("uint8", 3): "RGB", ("uint8", 4): "RGBA", ("uint16", 2): "I;16",
          ("uint16", 3): None, ("uint16", 4): None}      # None: through mi.Bitmap


def write_png(path, codes, *, compress_level: int = 6) -> Path:
    """Write integer codes as a PNG file, atomically; returns the path.

    Args:
        path: destination; its directory must exist.
        codes: ``uint8`` or ``uint16``, (H, W), (H, W, 3) or (H, W, 4).
        compress_level: zlib level 0-9 (lossless at every level; 1 is about 5x faster than
            the default 6 for a rendered 256 x 256 preview, for a file ~15 % larger).

    Raises:
        TypeError: another dtype.
        ValueError: another shape.
        FileNotFoundError: the directory of ``path`` does not exist.
    """
    from PIL import Image

    arr = np.asarray(codes)
    if arr.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"write_png: codes must be uint8 or uint16 (see images.to_srgb8); "
                        f"got dtype {arr.dtype}")
    key = (arr.dtype.name, arr.ndim if arr.ndim == 2 else (arr.shape[2] if arr.ndim == 3 else 0))
    if key not in _MODES:
        raise ValueError(f"write_png: codes must have shape (H, W), (H, W, 3) or (H, W, 4); "
                         f"got {arr.dtype} {arr.shape}")
    level = int(compress_level)
    if not 0 <= level <= 9:
        raise ValueError(f"write_png: compress_level must be 0-9; got {compress_level!r}")
    if _MODES[key] is None:
        return atomic_write(Path(path), lambda f: f.write(_bitmap_png_bytes(arr)))
    picture = Image.fromarray(np.ascontiguousarray(arr))
    if picture.mode != _MODES[key]:           # e.g. an old Pillow making "I" from uint16
        picture = picture.convert(_MODES[key])
    return atomic_write(Path(path), lambda f: picture.save(f, format="PNG",
                                                           compress_level=level))


def _bitmap_png_bytes(codes: np.ndarray) -> bytes:
    """16-bit colour codes encoded as PNG by Mitsuba's ``mi.Bitmap``."""
    import mitsuba as mi

    fmt = mi.Bitmap.PixelFormat.RGB if codes.shape[2] == 3 else mi.Bitmap.PixelFormat.RGBA
    stream = mi.MemoryStream()
    mi.Bitmap(np.ascontiguousarray(codes), fmt).write(stream, mi.Bitmap.FileFormat.PNG)
    return bytes(stream.raw_buffer())


def read_png(path) -> tuple[np.ndarray, int]:
    """Read an image file's codes: ``(codes, bits)``.

    Returns:
        ``codes``: ``uint8`` (H, W), (H, W, 3) or (H, W, 4) for 8-bit files (palette images
        are expanded to RGB/RGBA), ``uint16`` of the same shapes for 16-bit files;
        ``bits``: 8 or 16.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file cannot be read as an image.
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"read_png: {str(path)!r} does not exist")
    try:
        with Image.open(path) as im:
            raw_modes = sorted({str(tile.args) for tile in im.tile})
            if im.mode in ("I;16", "I;16B", "I"):
                return np.asarray(im).astype(np.uint16), 16
            if any("16" in m for m in raw_modes):             # 16-bit colour
                import mitsuba as mi

                return np.array(mi.Bitmap(str(path)), dtype=np.uint16), 16
            if im.mode == "P":
                im = im.convert("RGBA" if "transparency" in im.info else "RGB")
            elif im.mode not in ("L", "RGB", "RGBA"):
                im = im.convert("RGB")
            return np.asarray(im, dtype=np.uint8), 8
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise ValueError(f"{str(path)!r} is not a readable image ({exc})") from None
