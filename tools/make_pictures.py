"""The docs' pictures: each chapter scene next to what it is compared with, and the barrel.

    python tools/make_pictures.py docs/img [--size 256] [--spp 64] [--variant V]

:func:`write_pictures` renders the Python twins of :mod:`mi_normalmap.scenes.chapter` (the
same scenes as ``scenes/*.xml``) and writes labelled side-by-side PNGs (8-bit sRGB previews,
:func:`mi_normalmap.images.side_by_side`), one per scene, :data:`PICTURES`;
:func:`write_model_picture` the barrel of docs/models.md (``model_barrel.png``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import mi_normalmap
from mi_normalmap.images import side_by_side
from mi_normalmap.io.png import write_png
from mi_normalmap.reference import render as reference_render
from mi_normalmap.render import render
from mi_normalmap.scenes import brickwall as scenes
from mi_normalmap.scenes import chapter


#: Picture file names, in the order :func:`write_pictures` writes them.
PICTURES = ("brickwall_tangent.png", "ground.png", "rotating.png", "mirrored.png",
            "sphere.png", "torus.png")

_ROTATING_FRAMES = 4
#: Gain of the difference panels (same seed: the difference is the frames', not noise).
_DIFFERENCE_GAIN = 8


def _render(scene: dict, spp: int) -> np.ndarray:
    return render(scene, spp=spp, progress=False)


def _panels(size: int, spp: int) -> dict[str, tuple[list, list[str]]]:
    """Picture name -> (linear images, labels)."""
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
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, (images, labels) in _panels(size, spp).items():
        written.append(write_png(out / name, side_by_side(images, labels)))
    return written


# ---------------------------------------------------------------------------------------
# The documentation picture
# ---------------------------------------------------------------------------------------
def write_model_picture(obj_path, out_png, *, size: int = 256, spp: int = 64) -> Path:
    """Render a model three ways side by side into ``out_png`` (active variant, plugins
    registered): :func:`mi_normalmap.assets.obj.load_obj` as is; lit from the plane ``x = centre``
    (the barrel's symmetry plane); and the same with Mitsuba's built-in ``normalmap`` in place
    of ``tangentnormalmap`` (which gets the mirrored half's relief lit from the wrong side).
    """
    import dataclasses

    import mitsuba as mi

    from mi_normalmap.assets import obj as models

    model = models.read_model(obj_path)
    view = models.default_view(model.bounds)
    centre_x = float(model.bounds.mean(axis=0)[0])
    on_plane = dataclasses.replace(view, light_position=(centre_x,) + view.light_position[1:])
    images = []
    for v, builtin in ((view, False), (on_plane, False), (on_plane, True)):
        scene = models.scene_dict(model, view=v, width=size, height=size, spp=spp)
        if builtin:
            for part in model.parts:
                b = models.bsdf_dict(part.material)
                if b["type"] == "tangentnormalmap":
                    b = {"type": "normalmap", "normalmap": b["normalmap"], "bsdf": b["bsdf"]}
                scene[part.name].set_bsdf(mi.load_dict(b))
        images.append(np.asarray(mi.render(mi.load_dict(scene))))
    labels = ["tangentnormalmap", "light on the symmetry plane",
              "same, Mitsuba's built-in normalmap"]
    return write_png(out_png, side_by_side(images, labels=labels))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="tools/make_pictures.py", description=__doc__.splitlines()[0])
    ap.add_argument("folder", help="output folder (docs/img)")
    ap.add_argument("--size", type=int, default=256, help="panel size in pixels (256)")
    ap.add_argument("--spp", type=int, default=64, help="samples per pixel (64)")
    ap.add_argument("--variant", default=None, help="Mitsuba variant (default: automatic)")
    args = ap.parse_args(argv)
    print(f"variant {mi_normalmap.set_variant(args.variant)}")
    mi_normalmap.register()
    for path in write_pictures(args.folder, size=args.size, spp=args.spp):
        print(path)
    print(write_model_picture(scenes.SCENES_DIR / "models" / "barrel.obj",
                              Path(args.folder) / "model_barrel.png", size=args.size, spp=args.spp))
    return 0


if __name__ == "__main__":
    sys.exit(main())
