"""Images as linear numpy arrays: sRGB curves, 8-bit previews, side by side, comparison.

An *image* is a numpy array of shape ``(H, W, C)`` or ``(H, W)`` holding **linear** values,
row 0 the top of the picture (as in Mitsuba's film and every image file).

Previews
--------
:func:`to_srgb8` maps linear values to 8-bit sRGB: multiply by ``2**exposure`` (exposure in
photographic stops), apply the exact piecewise sRGB transfer function of IEC 61966-2-1
(:func:`srgb_encode`), clamp to [0, 1], round to the nearest of 256 levels. NaN shows black.
An alpha channel is passed through linearly (clamped), never tonemapped.

Comparison
----------
:func:`compare` gives RMSE, relative RMSE (RMSE over the RMS of the reference), the largest
absolute difference and PSNR; :func:`error_map` / :func:`write_error_map` picture where two
images differ.

On the ground floor with :mod:`mi_normalmap.io`: imports :mod:`mi_normalmap._util` and
:mod:`mi_normalmap.io.png`, nothing of Mitsuba.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ._util import as_image, channels3
from .io.exr import write_exr
from .io.png import write_png

__all__ = [
    "ComparisonResult",
    "MAX_EXPOSURE",
    "check_exposure",
    "compare",
    "error_map",
    "side_by_side",
    "srgb_decode",
    "srgb_encode",
    "to_srgb8",
    "write_error_map",
    "write_png_preview",
]


def srgb_encode(linear) -> np.ndarray:
    """The exact piecewise sRGB transfer function (IEC 61966-2-1), elementwise, float64.

    ``12.92 x`` for ``x <= 0.0031308``, else ``1.055 x**(1/2.4) - 0.055``. Defined for all
    real ``x`` (negative values stay on the linear segment); no clamping.
    """
    x = np.asarray(linear, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.where(x <= 0.0031308, 12.92 * x,
                        1.055 * np.power(np.maximum(x, 0.0031308), 1.0 / 2.4) - 0.055)


def srgb_decode(encoded) -> np.ndarray:
    """The inverse sRGB transfer function (IEC 61966-2-1), elementwise, float64.

    ``c / 12.92`` for ``c <= 0.04045``, else ``((c + 0.055) / 1.055) ** 2.4``: what Mitsuba
    applies per texel when it loads an 8-bit sRGB file with ``raw=false``. No clamping.
    """
    c = np.asarray(encoded, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.where(c <= 0.04045, c / 12.92,
                        ((np.maximum(c, 0.04045) + 0.055) / 1.055) ** 2.4)


def _quantise(unit: np.ndarray) -> np.ndarray:
    """[0, 1] floats (NaN allowed) -> uint8, rounding to nearest; NaN -> 0."""
    unit = np.nan_to_num(unit, nan=0.0)
    return np.rint(np.clip(unit, 0.0, 1.0) * 255.0).astype(np.uint8)


#: Accepted preview exposures, in stops: beyond them every pixel is black or white anyway,
#: and ``2**exposure`` overflows a float64 near 1024.
MAX_EXPOSURE = 64.0
#: Pixels tonemapped per chunk by :func:`to_srgb8`: its float64 temporaries stay a few
#: megabytes whatever the image size (the output itself is one byte per channel).
PREVIEW_CHUNK_PIXELS = 1 << 18


def check_exposure(exposure, func: str = "to_srgb8") -> float:
    """``exposure`` as a float in ``[-MAX_EXPOSURE, MAX_EXPOSURE]`` stops, else ``ValueError``."""
    try:
        value = float(exposure)
    except (TypeError, ValueError):
        raise TypeError(f"{func}: exposure must be a number of stops; got {exposure!r}") from None
    if not (math.isfinite(value) and abs(value) <= MAX_EXPOSURE):
        raise ValueError(f"{func}: exposure must be a finite number of stops between "
                         f"{-MAX_EXPOSURE:g} and {MAX_EXPOSURE:g}; got {exposure!r}")
    return value


def to_srgb8(image, exposure: float = 0.0) -> np.ndarray:
    """Tonemap a linear image to 8-bit sRGB (see the module docstring).

    Works through the image in chunks of :data:`PREVIEW_CHUNK_PIXELS` pixels, so that the
    memory it needs beyond the input is the uint8 output plus a few megabytes (a float32
    input is never copied whole).

    Args:
        image: (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) linear values; a 4th channel is
            alpha (kept linear, clamped).
        exposure: stops in ``[-MAX_EXPOSURE, MAX_EXPOSURE]``; values are multiplied by
            ``2**exposure`` before encoding.

    Returns:
        uint8 array of shape (H, W) for 1 channel, else (H, W, 3) or (H, W, 4).
    """
    arr = channels3(as_image(image, "image", "to_srgb8"))
    exposure = check_exposure(exposure)
    if arr.shape[2] not in (1, 3, 4):
        raise ValueError(f"to_srgb8: image must have 1, 3 or 4 channels; got shape {arr.shape}")
    h, w, c = arr.shape
    out = np.empty((h, w, c), dtype=np.uint8)
    scale = 2.0 ** exposure
    rows = max(1, PREVIEW_CHUNK_PIXELS // w)
    for y in range(0, h, rows):
        block = arr[y:y + rows]
        with np.errstate(over="ignore", invalid="ignore"):
            colour = block[:, :, :3].astype(np.float64) * scale
        out[y:y + rows, :, :min(c, 3)] = _quantise(srgb_encode(colour))
        if c == 4:
            out[y:y + rows, :, 3:] = _quantise(block[:, :, 3:].astype(np.float64))
    return out[:, :, 0] if c == 1 else out


def write_png_preview(path, image, exposure: float = 0.0, *, compress_level: int = 6) -> Path:
    """Write the 8-bit sRGB preview of a linear image (:func:`to_srgb8`) as a PNG; atomic
    (``compress_level``: as :func:`mi_normalmap.io.png.write_png`)."""
    return write_png(path, to_srgb8(image, exposure), compress_level=compress_level)


def side_by_side(images: Sequence, labels: Sequence[str] | None = None, *,
                 exposure: float = 0.0, gap: int = 4) -> np.ndarray:
    """Tonemap linear images and place them left to right, optionally labelled above.

    Args:
        images: linear images as accepted by :func:`to_srgb8` (grey ones are shown as RGB;
            alpha is dropped). Heights may differ: panels are top-aligned on black.
        labels: one caption per image, drawn in white with Pillow's default font in a strip
            above the panels; ``None`` for no strip.
        exposure: stops, as in :func:`to_srgb8`.
        gap: black pixels between panels.

    Returns:
        uint8 (H, W, 3) sRGB image, ready for :func:`write_png`.
    """
    from PIL import Image, ImageDraw, ImageFont

    if len(images) == 0:
        raise ValueError("side_by_side: images is empty; give at least one image")
    if labels is not None and len(labels) != len(images):
        raise ValueError(f"side_by_side: {len(labels)} labels for {len(images)} images")
    if int(gap) != gap or gap < 0:
        raise ValueError(f"side_by_side: gap must be a non-negative int; got {gap!r}")
    panels = []
    for img in images:
        p = channels3(to_srgb8(img, exposure))
        panels.append(np.repeat(p, 3, axis=2) if p.shape[2] == 1 else p[:, :, :3])
    width = sum(p.shape[1] for p in panels) + gap * (len(panels) - 1)
    font = ImageFont.load_default()
    strip = 0
    if labels is not None:
        boxes = [font.getbbox(str(t)) for t in labels]
        strip = max(b[3] for b in boxes) + 6
    canvas = np.zeros((strip + max(p.shape[0] for p in panels), width, 3), dtype=np.uint8)
    x = 0
    offsets = []
    for p in panels:
        canvas[strip:strip + p.shape[0], x:x + p.shape[1]] = p
        offsets.append(x)
        x += p.shape[1] + gap
    if labels is None:
        return canvas
    picture = Image.fromarray(canvas)
    draw = ImageDraw.Draw(picture)
    for x0, text in zip(offsets, labels):
        draw.text((x0 + 3, 3), str(text), fill=(255, 255, 255), font=font)
    return np.asarray(picture).copy()


# ---------------------------------------------------------------------------------------
# Comparison
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ComparisonResult:
    """Error of an image ``a`` against a reference ``b`` (see :func:`compare`).

    Attributes:
        rmse: ``sqrt(mean((a - b)**2))`` over all channels of the compared pixels.
        rel_rmse: ``rmse / sqrt(mean(b**2))``: RMSE relative to the reference's RMS value
            (0 when both are 0, ``inf`` when only the reference is 0).
        max_abs: ``max(|a - b|)``.
        psnr: ``20 log10(peak / rmse)`` dB with ``peak = max(b)`` over the compared pixels;
            ``inf`` when ``rmse == 0``, NaN when ``peak <= 0``.
        n_pixels: number of compared pixels (each with all its channels).
        n_nonfinite: number of selected pixels left out because a channel of ``a`` or of
            ``b`` is NaN or infinite there.
    """

    rmse: float
    rel_rmse: float
    max_abs: float
    psnr: float
    n_pixels: int
    n_nonfinite: int = 0

    def summary(self) -> str:
        """One line for people: ``rmse=... rel_rmse=... max_abs=... psnr=... dB (N pixels)``,
        plus ``, K non-finite pixels excluded`` when there were some."""
        excluded = (f", {self.n_nonfinite} non-finite pixel(s) excluded"
                    if self.n_nonfinite else "")
        return (f"rmse={self.rmse:.4g} rel_rmse={self.rel_rmse:.4g} max_abs={self.max_abs:.4g} "
                f"psnr={self.psnr:.2f} dB ({self.n_pixels} pixels{excluded})")


def _pair(a, b, func: str) -> tuple[np.ndarray, np.ndarray]:
    a = as_image(a, "a", func).astype(np.float64)
    b = as_image(b, "b", func).astype(np.float64)
    if a.shape != b.shape:
        raise ValueError(f"{func}: a and b must have the same shape; got a.shape={a.shape}, "
                         f"b.shape={b.shape}")
    return channels3(a), channels3(b)


def compare(a, b, mask=None) -> ComparisonResult:
    """Error metrics of image ``a`` against reference image ``b``.

    Args:
        a, b: images of the same shape, (H, W) or (H, W, C); computed in float64.
        mask: optional bool (H, W) array selecting the pixels to compare (all channels of a
            selected pixel count); default all pixels.

    Returns:
        :class:`ComparisonResult`. A pixel with a NaN or infinite channel in ``a`` or ``b``
        is left out of every metric and counted in ``n_nonfinite`` (so the metrics are always
        finite numbers, or ``inf`` / NaN only as documented for ``rel_rmse`` and ``psnr``).

    Raises:
        ValueError: shapes differ (the message gives both), bad mask shape, empty mask, or
            no selected pixel is finite in both images.
    """
    a, b = _pair(a, b, "compare")
    if mask is None:
        sel = np.ones(a.shape[:2], dtype=bool)
    else:
        sel = np.asarray(mask)
        if sel.dtype != bool or sel.shape != a.shape[:2]:
            raise ValueError(f"compare: mask must be a bool array of shape {a.shape[:2]}; "
                             f"got dtype {sel.dtype}, shape {sel.shape}")
        if not sel.any():
            raise ValueError("compare: mask selects no pixels")
    finite = np.isfinite(a).all(axis=2) & np.isfinite(b).all(axis=2)
    n_nonfinite = int((sel & ~finite).sum())
    sel = sel & finite
    if not sel.any():
        raise ValueError(f"compare: no pixel is finite in both images ({n_nonfinite} "
                         "selected pixel(s) hold NaN or infinite values)")
    da, db = a[sel], b[sel]  # (N, C)
    rmse = math.sqrt(float(np.mean((da - db) ** 2)))
    rms_ref = math.sqrt(float(np.mean(db ** 2)))
    if rms_ref > 0:
        rel = rmse / rms_ref
    else:
        rel = 0.0 if rmse == 0 else math.inf
    peak = float(np.max(db))
    if rmse == 0:
        psnr = math.inf
    elif peak > 0:
        psnr = 20.0 * math.log10(peak / rmse)
    else:
        psnr = math.nan
    return ComparisonResult(rmse=rmse, rel_rmse=rel, max_abs=float(np.max(np.abs(da - db))),
                            psnr=psnr, n_pixels=int(sel.sum()), n_nonfinite=n_nonfinite)


def error_map(a, b) -> np.ndarray:
    """Per-pixel, per-channel absolute error ``|a - b|`` as float32, shaped like ``a``."""
    a64, b64 = _pair(a, b, "error_map")
    err = np.abs(a64 - b64).astype(np.float32)
    return err[:, :, 0] if np.ndim(a) == 2 else err


def _error_map_paths(path) -> tuple[Path, Path]:
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in ("", ".exr", ".png"):
        stem = p.with_suffix("") if suffix else p
        return stem.with_name(stem.name + ".exr"), stem.with_name(stem.name + ".png")
    raise ValueError(f"write_error_map: path={str(path)!r} must end in .exr or .png, or have no "
                     "suffix (both files are written)")


def write_error_map(path, a, b, *, vmax: float | None = None,
                    colormap: str | None = None) -> tuple[Path, Path]:
    """Write :func:`error_map` of ``a`` against ``b`` as an EXR and a normalised PNG.

    Args:
        path: ``X.exr``, ``X.png`` or ``X``: both ``X.exr`` and ``X.png`` are written.
        a, b: images of the same shape.
        vmax: error shown at full scale in the PNG; default the largest error (an
            all-zero error map is black).
        colormap: ``None`` for grey; else a matplotlib colormap name (e.g. ``"inferno"``;
            needs matplotlib).

    The EXR holds the per-channel absolute error, unscaled. The PNG shows, per pixel, the
    largest error over channels divided by ``vmax`` and clamped to [0, 1], mapped
    *linearly* (no sRGB curve) to grey levels 0..255 or through the colormap. The values
    are also stored in the EXR header as ``error_vmax``.

    Returns:
        ``(exr_path, png_path)``.
    """
    exr_path, png_path = _error_map_paths(path)
    err = error_map(a, b)
    magnitude = channels3(err).max(axis=2).astype(np.float64)
    if vmax is None:
        vmax = float(np.nanmax(magnitude)) if np.isfinite(magnitude).any() else 0.0
    elif not (math.isfinite(vmax) and vmax > 0):
        raise ValueError(f"write_error_map: vmax must be a positive finite number; got {vmax!r}")
    unit = magnitude / vmax if vmax > 0 else np.zeros_like(magnitude)
    if colormap is None:
        png = _quantise(unit)
    else:
        try:
            import matplotlib
        except ImportError as exc:
            raise ImportError(f"write_error_map: colormap={colormap!r} needs matplotlib "
                              "(pip install matplotlib), or use colormap=None") from exc
        if colormap not in matplotlib.colormaps:
            raise ValueError(f"write_error_map: unknown matplotlib colormap {colormap!r}")
        rgba = matplotlib.colormaps[colormap](np.clip(np.nan_to_num(unit), 0.0, 1.0))
        png = _quantise(rgba[:, :, :3])
    write_exr(exr_path, err, metadata={"error_vmax": float(vmax)},
              channels=None if err.ndim == 2 or err.shape[2] in (1, 3, 4)
              else [f"E{i}" for i in range(err.shape[2])])
    write_png(png_path, png)
    return exr_path, png_path
