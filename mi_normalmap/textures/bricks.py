"""The procedural brick wall of the demo: height, diffuse colour, OpenGL/DirectX normal maps.

Orientation and conventions are those of :mod:`mi_normalmap.textures.heightmaps`.

Why the demo ships two normal maps
----------------------------------
Mitsuba's built-in ``normalmap`` BSDF has no convention switch: it takes ``+G`` along
``sh_frame.t = cross(n, dp_du)``. On a ``rectangle`` (``det[dp_du, dp_dv, n] > 0``, ``v = 0`` at
the image's top row) that direction is image-*down*, so the built-in plugin on a rectangle needs
``brick_normal_directx.png``. Our own ``tangentnormalmap`` plugin is told the convention and
takes ``brick_normal_opengl.png`` with ``convention="opengl"`` (glTF's convention).

Regenerate the demo textures with ``mi-normalmap textures scenes/textures``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._util import available_memory
from ..images import srgb_decode
from .encoding import encode_normals
from .heightmaps import _MODULE, _check, height_to_normal, write_height_png, write_texture_png

__all__ = ["TEXTURE_FILES", "BrickMaps", "TextureSet", "brick_wall", "smoothstep", "write_texture_set"]

#: Key -> file name of the demo texture set written by :func:`write_texture_set`.
TEXTURE_FILES = {
    "diffuse": "brick_diffuse.png",
    "normal_opengl": "brick_normal_opengl.png",
    "normal_directx": "brick_normal_directx.png",
    "height": "brick_height.png",
}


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


def smoothstep(x: np.ndarray) -> np.ndarray:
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
    size = _check.integer(func, "size", size, low=3)
    seed = _check.integer(func, "seed", seed, low=0)
    if not isinstance(brick, (tuple, list)) or len(brick) != 2:
        raise TypeError(f"{_MODULE}.{func}(): brick must be a (width, height) pair of "
                        f"integers; got {brick!r}")
    bw = _check.integer(func, "brick[0] (width)", brick[0], low=1)
    bh = _check.integer(func, "brick[1] (height)", brick[1], low=1)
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
    profile = smoothstep(-outside / bevel) if bevel > 0 else (outside <= 0).astype(float)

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


@dataclass(frozen=True)
class TextureSet:
    """Paths of a written demo texture set (see :data:`TEXTURE_FILES`)."""

    diffuse: Path
    normal_opengl: Path
    normal_directx: Path
    height: Path
    height_bits: int


#: Largest ``size`` :func:`write_texture_set` accepts (a 16K texture set is ~60 GiB of work).
MAX_TEXTURE_SIZE = 16384
#: Peak bytes per texel of :func:`write_texture_set`, measured with tracemalloc (232-244
#: at sizes 256 and 1024), rounded up.
BYTES_PER_TEXEL = 256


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
        size, seed, **wall_options: passed to :func:`brick_wall`; ``size`` at most
            :data:`MAX_TEXTURE_SIZE`, and small enough that :data:`BYTES_PER_TEXEL` per texel
            fit in the memory available.

    Raises:
        ValueError: ``size`` is above ``MAX_TEXTURE_SIZE`` or would not fit in memory
            (checked before any work), or :func:`brick_wall` refuses it.
    """
    if isinstance(size, (int, np.integer)) and size > MAX_TEXTURE_SIZE:  # the rest: brick_wall
        raise ValueError(f"write_texture_set: size must be at most {MAX_TEXTURE_SIZE}; "
                         f"got {size!r}")
    need, have = int(size) ** 2 * BYTES_PER_TEXEL, available_memory()
    if isinstance(size, (int, np.integer)) and have is not None and need > have:
        raise ValueError(f"write_texture_set: size={size} needs about {need / 2**30:.1f} GiB "
                         f"but {have / 2**30:.1f} GiB of memory is available; choose a smaller "
                         "size")
    maps = brick_wall(size, seed=seed, **wall_options)
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {key: out / name for key, name in TEXTURE_FILES.items()}
    write_texture_png(paths["diffuse"], maps.diffuse, srgb=True)
    write_texture_png(paths["normal_opengl"], maps.normal_rgb("opengl"), srgb=False)
    write_texture_png(paths["normal_directx"], maps.normal_rgb("directx"), srgb=False)
    bits = write_height_png(paths["height"], maps.height)
    return TextureSet(height_bits=bits, **paths)
