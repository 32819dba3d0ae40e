"""Height fields, tangent-space normal maps from them, a procedural brick wall, PNG output.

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

:mod:`mi_normalmap.encoding` works with normals in the ``"opengl"`` frame (its ``convention``
only says how green is *stored*). So the map of convention ``c`` is
``encode_normals(height_to_normal(h), c)``, which equals
``height_to_normal(h, convention=c) * 0.5 + 0.5``: a normal expressed in the frame of ``c`` is
stored without a flip. (Encoding a ``"directx"``-frame result with ``convention="directx"``
would flip green twice.)

Why the demo ships two normal maps
----------------------------------
Mitsuba's built-in ``normalmap`` BSDF has no convention switch: it takes ``+G`` along
``sh_frame.t = cross(n, dp_du)``. On a ``rectangle`` (``det[dp_du, dp_dv, n] > 0``, ``v = 0`` at
the image's top row) that direction is image-*down*, so the built-in plugin on a rectangle needs
``brick_normal_directx.png``. Our own ``tangentnormalmap`` plugin is told the convention and
takes ``brick_normal_opengl.png`` with ``convention="opengl"`` (glTF's convention).

Regenerate the demo textures with ``python -m mi_normalmap.maps scenes/textures``.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._checks import Checks
from .encoding import CONVENTIONS, encode_normals
from .exr import atomic_write, srgb_decode, srgb_encode

__all__ = [
    "WRAP_MODES",
    "TEXTURE_FILES",
    "BrickMaps",
    "TextureSet",
    "height_to_normal",
    "brick_wall",
    "linear_to_srgb",
    "write_png",
    "write_height_png",
    "write_texture_set",
    "main",
]

#: Accepted values of ``wrap``: how :func:`height_to_normal` treats texels beyond the border.
WRAP_MODES = ("repeat", "clamp")

#: Key -> file name of the demo texture set written by :func:`write_texture_set`.
TEXTURE_FILES = {
    "diffuse": "brick_diffuse.png",
    "normal_opengl": "brick_normal_opengl.png",
    "normal_directx": "brick_normal_directx.png",
    "height": "brick_height.png",
}

_MODULE = "mi_normalmap.maps"


# ---------------------------------------------------------------------------------------
# Input checking
# ---------------------------------------------------------------------------------------
_check = Checks(_MODULE)  # the shared argument checks, their messages naming this module


def _integer(func: str, name: str, value, *, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{_MODULE}.{func}(): {name} must be an integer; got {value!r}")
    if value < low:
        raise _check.fail(func, f"{name} must be >= {low}; got {value!r}")
    return int(value)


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
        (``"opengl"``) frame is the one :func:`~mi_normalmap.encoding.encode_normals` expects.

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
# Procedural brick wall
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BrickMaps:
    """The maps of one procedural brick wall, all (H, W[, 3]) float32 images (row 0 = top).

    Attributes:
        height: (H, W) height in ``[0, 1]``: high on brick faces, low in the mortar joints.
        normal: (H, W, 3) unit tangent-space normals, **OpenGL convention** (``+y`` towards the
            top row); :meth:`normal_rgb` encodes them in either convention.
        diffuse: (H, W, 3) diffuse reflectance in **linear** RGB, in ``[0, 1]``.
    """

    height: np.ndarray
    normal: np.ndarray
    diffuse: np.ndarray

    def normal_rgb(self, convention: str = "opengl") -> np.ndarray:
        """(H, W, 3) float32 raw normal-map RGB in ``[0, 1]`` for ``convention``."""
        return encode_normals(self.normal, convention)


def _periodic_noise(rng: np.random.Generator, shape: tuple[int, int],
                    sigma: float) -> np.ndarray:
    """White noise low-passed by a Gaussian of ``sigma`` texels, periodic in both axes.

    Filtering in the Fourier domain makes the noise tile with the image. Returns float64
    zero-mean noise with standard deviation 1/3, clipped to ``[-1, 1]`` (0.3% of texels).
    """
    white = rng.standard_normal(shape)
    fy = np.fft.fftfreq(shape[0])[:, None]
    fx = np.fft.rfftfreq(shape[1])[None, :]
    gain = np.exp(-2.0 * (np.pi * sigma) ** 2 * (fx**2 + fy**2))
    noise = np.fft.irfft2(np.fft.rfft2(white) * gain, s=shape)
    noise -= noise.mean()
    return np.clip(noise / (3.0 * noise.std()), -1.0, 1.0)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


#: Palette (sRGB) the per-brick colours are drawn between, and the mortar colour.
_BRICK_SRGB = np.array([[0.62, 0.26, 0.17], [0.48, 0.22, 0.16], [0.70, 0.36, 0.24]])
_MORTAR_SRGB = np.array([0.64, 0.62, 0.58])


def brick_wall(size: int = 512, *, brick: tuple[int, int] = (64, 32), mortar: float = 4.0,
               bevel: float = 3.0, depth: float = 4.0, noise: float = 0.12,
               colour_variation: float = 0.2, seed: int = 0) -> BrickMaps:
    """A procedural brick wall in running bond: height, normal and diffuse maps.

    Bricks of ``brick = (width, height)`` texels (one mortar joint included) lie in courses;
    every second course is offset by half a brick. Mortar joints ``mortar`` texels wide are
    sunken by ``depth`` texels below the brick faces; brick edges are rounded over ``bevel``
    texels (a rounded-rectangle profile with a smoothstep). Periodic band-limited noise
    (seeded :class:`numpy.random.Generator`) roughens the height and the albedo, and each
    brick gets its own colour. Courses are counted from the top row.

    The wall tiles seamlessly (noise, colours and layout) when ``size`` is a multiple of
    ``width`` and of ``2 * height`` (the running-bond period); the default 512 with (64, 32)
    is. The same arguments give the same maps on every call.

    Args:
        size: texture resolution (square, ``size >= 3``).
        brick: (width, height) of one brick cell in texels, each ``> mortar``.
        mortar: joint width in texels, ``>= 0``.
        bevel: width of the rounded brick edge in texels, ``>= 0`` (0: a sharp step).
        depth: relief of the normal map: height 1 is ``depth`` texels above height 0.
        noise: fraction of the height range given to noise, in ``[0, 1)``.
        colour_variation: spread of brick brightness (log-normal sigma), ``>= 0``.
        seed: seed of the random generator (any non-negative integer).

    Returns:
        :class:`BrickMaps` with (size, size) height, (size, size, 3) normal (OpenGL
        convention, ``wrap="repeat"``) and (size, size, 3) linear diffuse.
    """
    func = "brick_wall"
    size = _integer(func, "size", size, low=3)
    seed = _integer(func, "seed", seed, low=0)
    if not isinstance(brick, (tuple, list)) or len(brick) != 2:
        raise TypeError(f"{_MODULE}.{func}(): brick must be a (width, height) pair of "
                        f"integers; got {brick!r}")
    bw = _integer(func, "brick[0] (width)", brick[0], low=1)
    bh = _integer(func, "brick[1] (height)", brick[1], low=1)
    mortar = _check.real(func, "mortar", mortar, low=0.0)
    if mortar >= min(bw, bh):
        raise _check.fail(func, f"mortar must be smaller than the brick cell {bw}x{bh}; "
                                 f"got {mortar!r}")
    bevel = _check.real(func, "bevel", bevel, low=0.0)
    depth = _check.real(func, "depth", depth)
    noise = _check.real(func, "noise", noise, low=0.0)
    if noise >= 1.0:
        raise _check.fail(func, f"noise must lie in [0, 1); got {noise!r}")
    colour_variation = _check.real(func, "colour_variation", colour_variation, low=0.0)

    rng_noise, rng_colour = (np.random.default_rng(s)
                             for s in np.random.SeedSequence(seed).spawn(2))
    y, x = np.mgrid[0:size, 0:size].astype(np.float64) + 0.5          # texel centres (H, W)
    course = np.floor(y / bh)
    xs = x + np.where(course % 2 == 1, 0.5 * bw, 0.0)                  # running-bond offset
    column = np.floor(xs / bw)

    # Rounded-rectangle profile: inward distance from the brick face's outline.
    half = np.array([bw, bh]) * 0.5 - mortar * 0.5                    # face half-extent
    radius = min(bevel, *half)
    qx = np.abs(xs - (column + 0.5) * bw) - (half[0] - radius)
    qy = np.abs(y - (course + 0.5) * bh) - (half[1] - radius)
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0)) \
        + np.minimum(np.maximum(qx, qy), 0.0) - radius                 # signed distance
    profile = _smoothstep(-outside / bevel) if bevel > 0 else (outside <= 0).astype(float)

    grain = _periodic_noise(rng_noise, (size, size), sigma=0.7)        # fine, per texel
    swell = _periodic_noise(rng_noise, (size, size), sigma=4.0)        # gentle undulation
    roughness = 0.5 + 0.5 * (0.7 * grain + 0.3 * swell)                # in [0, 1]
    height = (1.0 - noise) * profile + noise * roughness

    # Per-brick colour: brick ids wrap with the tile so a brick cut by the border is one brick.
    n_courses, n_columns = math.ceil(size / bh), math.ceil(size / bw)
    ids = (course % n_courses).astype(int) * n_columns + (column % n_columns).astype(int)
    n_bricks = n_courses * n_columns
    mix = rng_colour.dirichlet(np.ones(len(_BRICK_SRGB)), size=n_bricks)    # (B, 3) weights
    brightness = np.exp(colour_variation * rng_colour.standard_normal(n_bricks))
    brick_lin = srgb_decode(mix @ _BRICK_SRGB) * brightness[:, None]   # (B, 3)
    mortar_lin = srgb_decode(_MORTAR_SRGB)
    face = profile[..., None]
    diffuse = face * brick_lin[ids] + (1.0 - face) * mortar_lin
    diffuse *= (1.0 + 0.15 * grain)[..., None]
    diffuse = np.clip(diffuse, 0.0, 1.0)

    normal = height_to_normal(height, strength=depth, wrap="repeat", convention="opengl")
    return BrickMaps(height=height.astype(np.float32), normal=normal,
                     diffuse=diffuse.astype(np.float32))


# ---------------------------------------------------------------------------------------
# Writing textures
# ---------------------------------------------------------------------------------------
def linear_to_srgb(c) -> np.ndarray:
    """The sRGB transfer function (IEC 61966-2-1) applied to linear values clamped to ``[0, 1]``."""
    return srgb_encode(np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0))


def _check_directory(func: str, path) -> Path:
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"{_MODULE}.{func}(): the directory of path {str(path)!r} "
                                f"does not exist; create it first")
    return path


def _atomic_save(path: Path, image) -> Path:
    """Save a Pillow image as PNG at ``path`` atomically (:func:`mi_normalmap.exr.atomic_write`)."""
    return atomic_write(path, lambda f: image.save(f, format="PNG"))


def write_png(path, rgb, srgb: bool) -> Path:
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
    func = "write_png"
    from PIL import Image

    if not isinstance(srgb, (bool, np.bool_)):
        raise TypeError(f"{_MODULE}.{func}(): srgb must be True or False; got {srgb!r}")
    arr = _check.unit_interval(func, "rgb", _image(func, "rgb", rgb, ("H, W, 3", "H, W")))
    path = _check_directory(func, path)
    values = linear_to_srgb(arr) if srgb else arr
    return _atomic_save(path, Image.fromarray(np.rint(values * 255).astype(np.uint8)))


def write_height_png(path, height) -> int:
    """Write an (H, W) height map in ``[0, 1]`` as a linear grayscale PNG, atomically.

    The file is 16-bit (Pillow mode ``I;16``, codes ``rint(h * 65535)``) where Pillow can
    write that (Pillow >= 10 can; the tests check the round trip), else 8-bit
    (``rint(h * 255)``).

    Returns:
        The bit depth written: 16 or 8.

    Raises:
        ValueError: wrong shape, non-finite values or values outside ``[0, 1]``.
        FileNotFoundError: the directory of ``path`` does not exist.
    """
    func = "write_height_png"
    from PIL import Image

    arr = _check.unit_interval(func, "height", _image(func, "height", height, ("H, W",)))
    path = _check_directory(func, path)
    try:
        image = Image.fromarray(np.rint(arr * 65535).astype(np.uint16))
        if image.mode != "I;16":
            raise ValueError(f"Pillow made mode {image.mode} from uint16")
        _atomic_save(path, image)
        return 16
    except (ValueError, TypeError, OSError):          # this Pillow cannot write I;16 PNGs
        _atomic_save(path, Image.fromarray(np.rint(arr * 255).astype(np.uint8)))
        return 8


@dataclass(frozen=True)
class TextureSet:
    """Paths of a written demo texture set (see :data:`TEXTURE_FILES`)."""

    diffuse: Path
    normal_opengl: Path
    normal_directx: Path
    height: Path
    height_bits: int


def write_texture_set(outdir, size: int = 512, seed: int = 0, **wall_options) -> TextureSet:
    """Generate :func:`brick_wall` and write the demo's four PNG files into ``outdir``.

    Files (created with missing parent directories; each replaced atomically):

    * ``brick_diffuse.png``: 8-bit sRGB-encoded diffuse colour.
    * ``brick_normal_opengl.png``: 8-bit raw normal map, ``+G`` towards the top row.
    * ``brick_normal_directx.png``: 8-bit raw normal map, ``+G`` towards the bottom row (what
      Mitsuba's built-in ``normalmap`` needs on a ``rectangle``; see the module docstring).
    * ``brick_height.png``: 16-bit (else 8-bit) linear grayscale height in ``[0, 1]``.

    Args:
        outdir: output directory.
        size, seed, **wall_options: passed to :func:`brick_wall`.
    """
    maps = brick_wall(size, seed=seed, **wall_options)
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {key: out / name for key, name in TEXTURE_FILES.items()}
    write_png(paths["diffuse"], maps.diffuse, srgb=True)
    write_png(paths["normal_opengl"], maps.normal_rgb("opengl"), srgb=False)
    write_png(paths["normal_directx"], maps.normal_rgb("directx"), srgb=False)
    bits = write_height_png(paths["height"], maps.height)
    return TextureSet(height_bits=bits, **paths)


def main(argv: list[str] | None = None) -> int:
    """``python -m mi_normalmap.maps OUTDIR [--size N] [--seed S]``: write the texture set."""
    parser = argparse.ArgumentParser(
        prog="python -m mi_normalmap.maps",
        description="Write the procedural brick-wall textures (diffuse, OpenGL and DirectX "
                    "normal maps, height) as PNG files into OUTDIR.")
    parser.add_argument("outdir", metavar="OUTDIR", help="output directory (created if missing)")
    parser.add_argument("--size", type=int, default=512, help="resolution in texels (512)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (0)")
    args = parser.parse_args(argv)
    try:
        result = write_texture_set(args.outdir, size=args.size, seed=args.seed)
    except (ValueError, TypeError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for key in TEXTURE_FILES:
        path = getattr(result, key)
        print(f"{path}  ({path.stat().st_size / 1024:.0f} KiB)")
    print(f"height map: {result.height_bits}-bit grayscale")
    return 0


if __name__ == "__main__":
    sys.exit(main())
