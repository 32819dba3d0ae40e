"""Float32 OpenEXR files, 8-bit PNG previews, and image comparison.

Ground floor: imports nothing of ours and nothing of Mitsuba, so it serves renders, references
and the command line alike.

Images
------
An *image* is a numpy array of shape ``(H, W, C)`` or ``(H, W)`` (row 0 is the top of the
picture, as in Mitsuba's film and every image file), holding **linear** radiometric values.
Pixels are written to EXR as 32-bit floats; anything real-valued is accepted and cast to
float32 (so a float32 image round-trips bit for bit, a float64 one is rounded once).

Channel names follow the EXR convention: 1 channel -> ``Y``, 3 -> ``R, G, B``, 4 ->
``R, G, B, A``; any other count needs explicit names.

Metadata
--------
Header attributes written by :func:`write_exr` and returned by :func:`read_exr`:

=========  ===================================  =========================================
Python     EXR attribute type                   read back as
=========  ===================================  =========================================
``str``    ``string``                           ``str``
``int``    ``int`` (32-bit; others refused)     ``int``
``float``  ``double`` (exact)                   ``float`` (``float`` EXR attributes too)
=========  ===================================  =========================================

``bool`` is refused (it would read back as ``int``).

Writes are atomic: the bytes go to a hidden temporary file in the target's directory, which
is renamed over the target (:func:`os.replace`) only when complete. A failed write leaves
any previous file untouched and no temporary file behind.

Previews
--------
:func:`to_srgb8` maps linear values to 8-bit sRGB: multiply by ``2**exposure`` (exposure in
photographic stops), apply the exact piecewise sRGB transfer function of IEC 61966-2-1
(:func:`srgb_encode`), clamp to [0, 1], round to the nearest of 256 levels. NaN shows black.
An alpha channel is passed through linearly (clamped), never tonemapped.
"""
from __future__ import annotations

import contextlib
import errno
import math
import os
import secrets
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterator, Mapping, Sequence

import numpy as np

__all__ = [
    "COMPRESSIONS",
    "ComparisonResult",
    "atomic_write",
    "compare",
    "error_map",
    "read_exr",
    "side_by_side",
    "srgb_decode",
    "srgb_encode",
    "to_srgb8",
    "write_error_map",
    "write_exr",
    "write_png",
    "write_png_preview",
]

#: Compression names accepted by :func:`write_exr` (all lossless for float32 pixels).
COMPRESSIONS = ("zip", "piz", "zips", "rle", "none")

#: Header attributes that describe the file's structure; they are not user metadata.
_STRUCTURAL = frozenset({
    "channels", "chunkCount", "compression", "dataWindow", "displayWindow", "lineOrder",
    "name", "pixelAspectRatio", "screenWindowCenter", "screenWindowWidth", "tiles", "type",
    "version",
})

_DEFAULT_CHANNELS = {1: ("Y",), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}
_INT32 = (-(2 ** 31), 2 ** 31 - 1)


# ---------------------------------------------------------------------------------------
# Atomic file writing
# ---------------------------------------------------------------------------------------
def atomic_write(path, write: Callable[[object], None]) -> Path:
    """Call ``write(fileobj)`` on a fresh temporary file beside ``path``, then rename it.

    The temporary file is created with ``O_EXCL`` and mode ``0o666`` filtered by the umask
    (so the result has the permissions of an ordinary new file). On any exception, including
    KeyboardInterrupt, it is removed and the exception re-raised; ``path`` is untouched.
    """
    path = Path(path)
    directory = path.parent
    if not directory.is_dir():
        raise FileNotFoundError(errno.ENOENT, f"output directory does not exist (writing {path})",
                                str(directory))
    tmp = directory / f".{path.name}.{secrets.token_hex(6)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as fileobj:
            write(fileobj)
            fileobj.flush()
            os.fsync(fileobj.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


# ---------------------------------------------------------------------------------------
# Input checking
# ---------------------------------------------------------------------------------------
def _as_image(image, name: str, func: str) -> np.ndarray:
    """``image`` as a real (float or int) array of shape (H, W) or (H, W, C); else raise."""
    arr = np.asarray(image)
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.floating)
                                 or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{func}: {name} must hold real numbers; got dtype {arr.dtype}")
    if arr.ndim not in (2, 3) or arr.shape[0] == 0 or arr.shape[1] == 0 or \
            (arr.ndim == 3 and arr.shape[2] == 0):
        raise ValueError(f"{func}: {name} must have shape (H, W) or (H, W, C) with H, W, C >= 1;"
                         f" got shape {arr.shape}")
    return arr


def _channels3(arr: np.ndarray) -> np.ndarray:
    """View (H, W) as (H, W, 1)."""
    return arr[:, :, None] if arr.ndim == 2 else arr


# ---------------------------------------------------------------------------------------
# EXR
# ---------------------------------------------------------------------------------------
def _compression(name: str):
    import OpenEXR

    if name not in COMPRESSIONS:
        raise ValueError(f"write_exr: compression={name!r} is not supported; "
                         f"accepted: {', '.join(COMPRESSIONS)}")
    return {
        "zip": OpenEXR.ZIP_COMPRESSION, "piz": OpenEXR.PIZ_COMPRESSION,
        "zips": OpenEXR.ZIPS_COMPRESSION, "rle": OpenEXR.RLE_COMPRESSION,
        "none": OpenEXR.NO_COMPRESSION,
    }[name]


def _metadata_attribute(key, value):
    """The object the OpenEXR binding stores as the EXR attribute for ``value``."""
    if not isinstance(key, str) or not key:
        raise TypeError(f"write_exr: metadata keys must be non-empty str; got {key!r}")
    if key in _STRUCTURAL:
        raise ValueError(f"write_exr: metadata key {key!r} is a reserved EXR header attribute;"
                         f" reserved: {', '.join(sorted(_STRUCTURAL))}")
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"write_exr: metadata[{key!r}]={value!r}: bool is not supported "
                        "(it would read back as int); store 0/1 or a str")
    if isinstance(value, str):
        return value
    if isinstance(value, (int, np.integer)):
        value = int(value)
        if not _INT32[0] <= value <= _INT32[1]:
            raise ValueError(f"write_exr: metadata[{key!r}]={value} does not fit the EXR 32-bit "
                             "int attribute; store it as a str or float")
        return value
    if isinstance(value, (float, np.floating)):
        # The binding maps a 1-element float64 array to a `double` attribute (a Python float
        # would become a lossy 32-bit `float` attribute).
        return np.array([float(value)], dtype=np.float64)
    raise TypeError(f"write_exr: metadata[{key!r}] has type {type(value).__name__}; "
                    "accepted: str, int, float")


def _channel_names(channels, n: int) -> tuple[str, ...]:
    if channels is None:
        if n not in _DEFAULT_CHANNELS:
            raise ValueError(f"write_exr: an image with {n} channels needs explicit channel "
                             "names (channels=[...]); defaults exist for 1 (Y), 3 (RGB) and "
                             "4 (RGBA) channels")
        return _DEFAULT_CHANNELS[n]
    names = tuple(channels)
    if len(names) != n:
        raise ValueError(f"write_exr: channels={list(names)!r} names {len(names)} channels but "
                         f"the image has {n}")
    if any(not isinstance(c, str) or not c for c in names) or len(set(names)) != n:
        raise ValueError(f"write_exr: channels={list(names)!r} must be distinct non-empty str")
    return names


def write_exr(path, image, metadata: Mapping[str, str | int | float] | None = None,
              channels: Sequence[str] | None = None, *, compression: str = "zip") -> Path:
    """Write ``image`` to ``path`` as a single-part, scanline, float32 OpenEXR file; atomic.

    Args:
        path: destination file (its directory must exist); conventionally ``*.exr``.
        image: (H, W) or (H, W, C) real array-like (numpy, ``mi.TensorXf``, ...) of linear
            values; cast to float32. Row 0 is the top of the image.
        metadata: header attributes ``{name: str | int | float}`` (see the module docstring);
            names of structural EXR attributes (``channels``, ``compression``, ...) are
            refused.
        channels: one name per channel, in the image's channel order; default ``Y`` / ``RGB``
            / ``RGBA`` for 1 / 3 / 4 channels.
        compression: one of :data:`COMPRESSIONS` (all lossless); ZIP by default.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        TypeError: non-numeric image, metadata of an unsupported type.
        ValueError: wrong image shape, bad channel names or metadata, unknown compression.
        FileNotFoundError: the destination directory does not exist.
    """
    import OpenEXR

    arr = _channels3(_as_image(image, "image", "write_exr"))
    names = _channel_names(channels, arr.shape[2])
    header = {"compression": _compression(compression), "type": OpenEXR.scanlineimage}
    for key, value in (metadata or {}).items():
        header[key] = _metadata_attribute(key, value)
    pixels = {name: np.ascontiguousarray(arr[:, :, i], dtype=np.float32)
              for i, name in enumerate(names)}
    exr = OpenEXR.File(header, pixels)
    return atomic_write(Path(path), exr.write)


@contextlib.contextmanager
def _captured_stderr_fd() -> Iterator[list[str]]:
    """Capture what C code writes to file descriptor 2 (OpenEXR's core logs errors there).

    Yields a list that holds the captured text after the block. While the block runs, every
    thread's writes to fd 2 are captured too, so keep the block short (one file open).
    """
    out: list[str] = []
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield out
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            out.append(sink.read().decode("utf-8", "replace"))


def _first_line(text: str) -> str:
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[0] if lines else ""


def _open_exr(path: Path):
    """``OpenEXR.File`` for ``path`` with one-line errors and no noise on stderr."""
    import io

    import OpenEXR

    if not path.exists():
        raise FileNotFoundError(f"read_exr: no such file: {str(path)!r}")
    if path.is_dir():
        raise ValueError(f"read_exr: {str(path)!r} is a directory, not an OpenEXR file")
    if not OpenEXR.isOpenExrFile(str(path)):
        raise ValueError(f"read_exr: {str(path)!r} is not an OpenEXR file (no EXR magic number)")
    printed = io.StringIO()
    error = None
    with _captured_stderr_fd() as logged, contextlib.redirect_stdout(printed):
        try:
            exr = OpenEXR.File(str(path), separate_channels=True)
            exr.channels()  # a part whose pixels failed to decode is dropped: this raises
        except Exception as exc:  # the binding raises RuntimeError/ValueError/...
            error = exc
    noise = (logged[0] if logged else "") + printed.getvalue()
    if error is not None:
        reason = _first_line(noise) or _first_line(str(error)) or type(error).__name__
        raise ValueError(f"read_exr: cannot read {str(path)!r}: {reason}") from error
    if noise.strip():  # a successful read that logged something: pass it on
        sys.stderr.write(noise)
    return exr


def _metadata_value(value):
    if isinstance(value, np.ndarray) and value.dtype == np.float64 and value.size == 1:
        return float(value.reshape(()))
    return value


def read_exr(path, channels: Sequence[str] | None = None) -> tuple[np.ndarray, dict]:
    """Read the first part of a (scanline or tiled, non-deep) OpenEXR file.

    Args:
        path: the file.
        channels: names of the channels to return, in this order. By default: ``R, G, B``
            (then ``A``) when the file has them, followed by any other channels in the
            file's (alphabetical) order; a single-channel file gives an (H, W) image.

    Returns:
        ``(image, metadata)``: ``image`` is float32 (H, W, C), or (H, W) for a
        single-channel file (half and uint channels are converted); ``metadata`` holds the
        header's non-structural attributes (typed as in the module docstring; other
        attribute types as the OpenEXR binding returns them).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: not an OpenEXR file, unreadable or truncated, subsampled channels, or a
            requested channel is absent (the message names the file and the problem).
    """
    path = Path(path)
    exr = _open_exr(path)
    planes = {name: ch.pixels for name, ch in exr.channels().items()}
    if any(p.ndim != 2 for p in planes.values()) or \
            len({p.shape for p in planes.values()}) > 1:
        raise ValueError(f"read_exr: {str(path)!r} has deep or subsampled channels "
                         f"({ {n: p.shape for n, p in planes.items()} }); not supported")
    if channels is None:
        rgba = [c for c in ("R", "G", "B", "A") if c in planes]
        first = rgba if {"R", "G", "B"} <= set(rgba) else []
        names = first + [c for c in planes if c not in first]
    else:
        names = list(channels)
        if not names:
            raise ValueError("read_exr: channels=[] selects nothing; name at least one of "
                             f"{list(planes)}")
        missing = [c for c in names if c not in planes]
        if missing:
            raise ValueError(f"read_exr: channels={names!r}: {str(path)!r} has no channel "
                             f"{missing!r}; available: {list(planes)}")
    image = np.stack([planes[c].astype(np.float32, copy=False) for c in names], axis=-1)
    if image.shape[2] == 1 and channels is None:
        image = image[:, :, 0]
    metadata = {k: _metadata_value(v) for k, v in exr.header().items() if k not in _STRUCTURAL}
    return np.ascontiguousarray(image), metadata


# ---------------------------------------------------------------------------------------
# PNG previews
# ---------------------------------------------------------------------------------------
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


def to_srgb8(image, exposure: float = 0.0) -> np.ndarray:
    """Tonemap a linear image to 8-bit sRGB (see the module docstring).

    Args:
        image: (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) linear values; a 4th channel is
            alpha (kept linear, clamped).
        exposure: stops; values are multiplied by ``2**exposure`` before encoding.

    Returns:
        uint8 array of shape (H, W) for 1 channel, else (H, W, 3) or (H, W, 4).
    """
    arr = _as_image(image, "image", "to_srgb8").astype(np.float64)
    if not math.isfinite(exposure):
        raise ValueError(f"to_srgb8: exposure must be a finite number of stops; got {exposure!r}")
    arr = _channels3(arr)
    if arr.shape[2] not in (1, 3, 4):
        raise ValueError(f"to_srgb8: image must have 1, 3 or 4 channels; got shape {arr.shape}")
    colour = srgb_encode(arr[:, :, :3] * 2.0 ** exposure)
    out = _quantise(colour)
    if arr.shape[2] == 4:
        out = np.concatenate([out, _quantise(arr[:, :, 3:])], axis=2)
    return out[:, :, 0] if arr.shape[2] == 1 else out


def write_png(path, image8) -> Path:
    """Write a uint8 (H, W), (H, W, 3) or (H, W, 4) array as a PNG file; atomic."""
    from PIL import Image

    arr = np.asarray(image8)
    if arr.dtype != np.uint8:
        raise TypeError(f"write_png: image8 must be uint8 (see to_srgb8); got dtype {arr.dtype}")
    if not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] in (3, 4))):
        raise ValueError(f"write_png: image8 must have shape (H, W), (H, W, 3) or (H, W, 4); "
                         f"got {arr.shape}")
    picture = Image.fromarray(np.ascontiguousarray(arr))
    return atomic_write(Path(path), lambda f: picture.save(f, format="PNG"))


def write_png_preview(path, image, exposure: float = 0.0) -> Path:
    """Write the 8-bit sRGB preview of a linear image (:func:`to_srgb8`) as a PNG; atomic."""
    return write_png(path, to_srgb8(image, exposure))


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
        p = _channels3(to_srgb8(img, exposure))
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
    """

    rmse: float
    rel_rmse: float
    max_abs: float
    psnr: float
    n_pixels: int

    def as_dict(self) -> dict:
        """The fields as a plain dict."""
        return asdict(self)

    def summary(self) -> str:
        """One line for people: ``rmse=... rel_rmse=... max_abs=... psnr=... dB (N pixels)``."""
        return (f"rmse={self.rmse:.4g} rel_rmse={self.rel_rmse:.4g} max_abs={self.max_abs:.4g} "
                f"psnr={self.psnr:.2f} dB ({self.n_pixels} pixels)")


def _pair(a, b, func: str) -> tuple[np.ndarray, np.ndarray]:
    a = _as_image(a, "a", func).astype(np.float64)
    b = _as_image(b, "b", func).astype(np.float64)
    if a.shape != b.shape:
        raise ValueError(f"{func}: a and b must have the same shape; got a.shape={a.shape}, "
                         f"b.shape={b.shape}")
    return _channels3(a), _channels3(b)


def compare(a, b, mask=None) -> ComparisonResult:
    """Error metrics of image ``a`` against reference image ``b``.

    Args:
        a, b: images of the same shape, (H, W) or (H, W, C); computed in float64.
        mask: optional bool (H, W) array selecting the pixels to compare (all channels of a
            selected pixel count); default all pixels.

    Returns:
        :class:`ComparisonResult`. Non-finite values propagate into the metrics.

    Raises:
        ValueError: shapes differ (the message gives both), bad mask shape, empty mask.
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
                            psnr=psnr, n_pixels=int(sel.sum()))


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
    magnitude = _channels3(err).max(axis=2).astype(np.float64)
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
