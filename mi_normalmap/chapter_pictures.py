"""The pictures of ``docs/scenes.md``: each chapter scene rendered next to what it is compared with.

:func:`write_pictures` renders the Python twins of :mod:`mi_normalmap.chapter` (the same
scenes as ``scenes/*.xml``) and writes labelled side-by-side PNGs (8-bit sRGB previews,
:func:`mi_normalmap.exr.side_by_side`), one per scene, :data:`PICTURES`. Needs an active
variant and ``mi_normalmap.register()``; run it through ``python -m mi_normalmap.chapter
--pictures docs/img``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from . import chapter

__all__ = ["PICTURES", "write_pictures"]

#: Picture file names, in the order :func:`write_pictures` writes them.
PICTURES = ("brickwall_tangent.png", "ground.png", "rotating.png", "mirrored.png",
            "sphere.png", "torus.png")

_ROTATING_FRAMES = 4
#: Gain of the difference panels (same seed: the difference is the frames', not noise).
_DIFFERENCE_GAIN = 8


def _render(scene: dict, spp: int) -> np.ndarray:
    from .render import render

    return render(scene, spp=spp, progress=False)


def _panels(size: int, spp: int) -> dict[str, tuple[list, list[str]]]:
    """Picture name -> (linear images, labels)."""
    from . import scenes
    from .reference import render as reference_render

    common = dict(width=size, height=size, spp=spp)
    builtin_wall = scenes.scene_dict(scenes.brickwall_description(width=size, height=size),
                                     spp=spp)
    half = max(size * 2 // 3, 16)
    angles = chapter.frame_angles(_ROTATING_FRAMES)
    out = {
        "brickwall_tangent.png": (
            [_render(builtin_wall, spp), _render(chapter.brickwall_tangent(**common), spp)],
            ["built-in normalmap, DirectX map", "tangentnormalmap, OpenGL map"]),
        "ground.png": (
            [_render(chapter.ground(**common), spp),
             _render(chapter.ground(mode="worldspace", **common), spp)],
            ["tangent space (right)", "map read as world space (wrong)"]),
        "rotating.png": (
            [_render(chapter.rotating(float(a), width=half, height=half, spp=spp), spp)
             for a in angles] +
            [reference_render(chapter.rotating_description(float(angles[-1]), width=half,
                                                           height=half))],
            [f"{a:g} deg" for a in angles] + [f"{angles[-1]:g} deg, reference"]),
        "mirrored.png": (
            [_render(chapter.mirrored(**common), spp),
             _render(chapter.mirrored(plugin="normalmap", **common), spp)],
            ["tangentnormalmap", "built-in normalmap"]),
    }
    for name in ("sphere", "torus"):
        build = getattr(chapter, name)
        smooth = _render(build(tangents="auto", **common), spp)
        faceted = _render(build(tangents="face", **common), spp)
        out[f"{name}.png"] = (
            [smooth, faceted, _DIFFERENCE_GAIN * np.abs(smooth - faceted)],
            ["MikkTSpace tangents", "per-face frames", f"|difference| x {_DIFFERENCE_GAIN}"])
    return out


def write_pictures(folder, *, size: int = 256, spp: int = 64) -> list[Path]:
    """Render the chapter scenes and write :data:`PICTURES` into ``folder``.

    Args:
        folder: output directory (created if missing); files are replaced atomically.
        size: width and height of each panel in pixels (the rotating frames: 2/3 of it).
        spp: samples per pixel of every render.

    Returns:
        The written paths.
    """
    from .exr import side_by_side, write_png

    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, (images, labels) in _panels(size, spp).items():
        written.append(write_png(out / name, side_by_side(images, labels)))
    return written
