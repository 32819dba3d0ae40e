"""The data of a normal-map recovery: scene (camera + surface), point lights, images, truth.

The contract (shared by :func:`load_problem` and the ``mi-normalmap recover`` command):

* ``SCENE.xml`` (or an ``mi.Scene``) holds the camera and the surface. Exactly one shape's
  BSDF is a ``tangentnormalmap`` whose ``normalmap`` is a ``bitmap``: that texture's
  resolution is the unknown's resolution, its texels are a placeholder (never the truth), its
  ``convention`` is the convention of every map read or written here. The nested BSDF's
  parameters are known. The scene's emitters are ignored.
* ``lights.json``: a JSON list of point lights ``{"position": [x, y, z], "intensity": v}``
  with ``v`` a number or ``[r, g, b]`` (world space; Mitsuba's ``point`` emitter units).
* the images: one linear-RGB EXR per light, the film's size, taken in sorted file-name order
  to match the list.

Every check raises ``ValueError`` (``FileNotFoundError`` for a missing path) whose one-line
message names the file or parameter, the value and what is accepted.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..io.exr import read_exr
from ..io.png import read_png
from .multilight import PointLight

__all__ = ["read_map", "Problem", "load_lights", "parse_lights", "load_images", "find_surface",
           "make_problem", "load_problem"]


def _finite_numbers(value, n: int) -> bool:
    return (isinstance(value, (list, tuple)) and len(value) == n
            and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                    and math.isfinite(v) for v in value))


def parse_lights(data, where: str = "lights") -> list[PointLight]:
    """Validate a decoded lights list (see the module docstring) into :class:`PointLight`s."""
    if not isinstance(data, list) or not data:
        raise ValueError(f"{where}: expected a non-empty JSON list of point lights "
                         f'{{"position": [x, y, z], "intensity": v or [r, g, b]}}; got '
                         f"{type(data).__name__ if not isinstance(data, list) else 'an empty list'}")
    lights = []
    for i, item in enumerate(data):
        if not isinstance(item, dict):
            raise ValueError(f"{where}[{i}]: expected an object with position and intensity; "
                             f"got {item!r}")
        unknown = set(item) - {"position", "intensity"}
        if unknown:
            raise ValueError(f"{where}[{i}]: unknown key(s) {sorted(unknown)}; accepted: "
                             f"position, intensity")
        pos = item.get("position")
        if not _finite_numbers(pos, 3):
            raise ValueError(f"{where}[{i}].position: expected 3 finite numbers; got {pos!r}")
        inten = item.get("intensity")
        if isinstance(inten, (int, float)) and not isinstance(inten, bool):
            inten = [inten] * 3
        if not _finite_numbers(inten, 3) or min(inten) < 0 or max(inten) <= 0:
            raise ValueError(f"{where}[{i}].intensity: expected a number > 0 or [r, g, b] "
                             f">= 0 (not all 0); got {item.get('intensity')!r}")
        lights.append(PointLight(tuple(float(v) for v in pos), tuple(float(v) for v in inten)))
    return lights


def load_lights(path) -> list[PointLight]:
    """Read ``lights.json`` (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(2, "No such file or directory", str(path))
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    return parse_lights(data, str(path))


def load_images(directory, count: int, size: tuple[int, int]) -> np.ndarray:
    """The ``count`` EXR images of ``directory`` in sorted file-name order, checked.

    Args:
        directory: folder holding exactly ``count`` ``*.exr`` files (other files are ignored).
        count: the number of lights.
        size: the film's ``(width, height)``.

    Returns:
        float32 ``(count, H, W, 3)`` linear RGB (the first three channels, R, G, B).
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(2, "No such file or directory (--images)", str(directory))
    files = sorted(p for p in directory.iterdir() if p.suffix.lower() == ".exr")
    if len(files) != count:
        raise ValueError(f"{directory}: {len(files)} .exr image(s) for {count} light(s); "
                         f"accepted: exactly one image per light, in sorted file-name order")
    width, height = size
    images = []
    for path in files:
        image, _ = read_exr(path)
        if image.ndim == 2:
            image = np.repeat(image[:, :, None], 3, axis=2)
        if image.shape[:2] != (height, width):
            raise ValueError(f"{path}: image size {image.shape[1]}x{image.shape[0]} does not "
                             f"match the film's {width}x{height}")
        if image.shape[2] < 3:
            raise ValueError(f"{path}: {image.shape[2]} channel(s); accepted: RGB (or Y)")
        image = image[:, :, :3]
        bad = ~np.isfinite(image)
        if bad.any():
            y, x, _ = (int(v) for v in np.argwhere(bad)[0])
            raise ValueError(f"{path}: {int(bad.any(axis=2).sum())} pixel(s) are NaN or "
                             f"infinite, the first at x={x}, y={y}; accepted: finite values")
        images.append(image)
    return np.stack(images).astype(np.float32)


def read_map(path, map_size: tuple[int, int] | None = None, what: str = "map") -> np.ndarray:
    """A raw normal map file (``.exr``, or 8/16-bit ``.png``, read without any sRGB curve)
    as ``(H, W, 3)`` float32 in [0, 1]; checked against ``map_size`` ``(H, W)``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(2, f"No such file or directory ({what})", str(path))
    if path.suffix.lower() == ".exr":
        rgb, _ = read_exr(path)
    else:
        try:
            codes, bits = read_png(path)
        except ValueError as exc:
            raise ValueError(f"{what} {path}: not a readable image ({exc})") from None
        rgb = codes.astype(np.float32) / np.float32(255.0 if bits == 8 else 65535.0)
    if rgb.ndim != 3 or rgb.shape[2] < 3:
        raise ValueError(f"{what} {path}: expected an RGB image; got shape {rgb.shape}")
    rgb = rgb[:, :, :3].astype(np.float32)
    if map_size is not None and rgb.shape[:2] != tuple(map_size):
        raise ValueError(f"{what} {path}: size {rgb.shape[1]}x{rgb.shape[0]} does not match "
                         f"the scene's normal map {map_size[1]}x{map_size[0]}")
    if not np.all(np.isfinite(rgb)):
        raise ValueError(f"{what} {path}: NaN or infinite texels; accepted: finite values")
    return rgb


def find_surface(scene):
    """``(shape, bsdf)``: the one shape whose BSDF is our ``tangentnormalmap`` over a bitmap."""
    from ..plugins import tangentnormalmap

    cls = tangentnormalmap.plugin_class()
    found = [(s, s.bsdf()) for s in scene.shapes() if isinstance(s.bsdf(), cls)]
    if len(found) != 1:
        raise ValueError(f"scene: {len(found)} shape(s) with a tangentnormalmap BSDF; "
                         f"accepted: exactly one (the surface whose normal map is recovered)")
    shape, bsdf = found[0]
    import mitsuba as mi

    params = mi.traverse(bsdf)
    if "normalmap.data" not in params:
        raise ValueError("scene: the tangentnormalmap's normalmap is not a bitmap; accepted: "
                         "a bitmap texture (its resolution is the recovered map's)")
    return shape, bsdf


def _probe(mi, dr, texture, points):
    """``texture.eval`` at a list of (u, v) points -> (P, 3) numpy."""
    si = dr.zeros(mi.SurfaceInteraction3f, len(points))
    si.uv = mi.Point2f(np.array(points, np.float32).T.copy())
    return np.array(texture.eval(si)).reshape(3, -1).T


def make_differentiable(bsdf) -> None:
    """Give ``bsdf`` (a ``tangentnormalmap``) a float32 bitmap with the same texels, filter,
    wrap mode and ``to_uv`` if its map is stored as integers (Mitsuba keeps a raw 8-bit PNG
    as ``uint8``, which is not differentiable). Filter and wrap mode are probed by evaluating
    the texture on a temporary random pattern (they are not exposed by ``mi.traverse``)."""
    import drjit as dr
    import mitsuba as mi

    texture = bsdf.m_normalmap
    params = mi.traverse(texture)
    data = params["data"]
    if isinstance(data, mi.TensorXf):
        return
    original = np.array(data)
    h, w = original.shape[:2]
    scale = 255.0 if original.dtype == np.uint8 else 65535.0 if original.dtype == np.uint16 \
        else 1.0
    rng = np.random.default_rng(0)
    pattern = rng.integers(0, 256 if scale == 255.0 else 65536, size=original.shape)
    params["data"] = type(data)(pattern.astype(original.dtype))
    params.update()
    pat = pattern.astype(np.float64) / scale
    if pat.ndim == 2:
        pat = pat[..., None]
    v = 0.5 / h
    got = _probe(mi, dr, texture, [(1.0 / w, v), (-0.5 / w, v), (-1.5 / w, v)])
    params["data"] = type(data)(original)
    params.update()
    row = pat[0, :, :3]
    filter_type = "bilinear" if np.allclose(got[0], 0.5 * (row[0] + row[1]), atol=1e-3) \
        else "nearest"
    if np.allclose(got[1], row[w - 1], atol=1e-3):
        wrap = "repeat"
    elif np.allclose(got[2], row[0], atol=1e-3):
        wrap = "clamp"
    else:
        wrap = "mirror"
    rgb = original.astype(np.float32) / np.float32(scale)
    new = {"type": "bitmap", "data": mi.TensorXf(rgb), "raw": True,
           "filter_type": filter_type, "wrap_mode": wrap}
    if "to_uv" in params:
        m = np.array(params["to_uv"].matrix, np.float64).reshape(3, 3)
        new["to_uv"] = mi.ScalarTransform3f(m.tolist())
    bsdf.m_normalmap = mi.load_dict(new)


@dataclass
class Problem:
    """A loaded recovery problem.

    Attributes:
        scene: ``mi.Scene`` (camera + surface).
        shape, bsdf: the surface and its ``tangentnormalmap`` BSDF.
        params: ``mi.traverse(bsdf)``.
        lights: the K point lights.
        targets: float32 ``(K, H, W, 3)`` images (H, W: the film's size).
        map_size: ``(H, W)`` of the normal map (the unknown).
        convention: the map's green convention (``"opengl"`` or ``"directx"``).
    """

    scene: object
    shape: object
    bsdf: object
    params: object
    lights: list
    targets: np.ndarray
    map_size: tuple[int, int]
    convention: str
    initial_rgb: np.ndarray = field(repr=False, default=None)

    @property
    def film_size(self) -> tuple[int, int]:
        """``(W, H)`` of the film."""
        size = self.scene.sensors()[0].film().crop_size()
        return int(size[0]), int(size[1])

    def stacked_targets(self) -> np.ndarray:
        """Targets as ``(H, W, 3 K)`` (the layout of :func:`render_lights`)."""
        return np.concatenate(list(self.targets), axis=2)


def make_problem(scene, lights, images) -> Problem:
    """A :class:`Problem` from an ``mi.Scene``, point lights and images ``(K, H, W, 3)``."""
    shape, bsdf = find_surface(scene)
    import mitsuba as mi

    make_differentiable(bsdf)
    params = mi.traverse(bsdf)
    lights = [l if isinstance(l, PointLight) else PointLight(tuple(l["position"]),
                                                              tuple(l["intensity"]))
              for l in lights]
    images = np.asarray(images, dtype=np.float32)
    film = scene.sensors()[0].film().crop_size()
    if images.ndim != 4 or images.shape[0] != len(lights) or images.shape[3] != 3 \
            or images.shape[1:3] != (int(film[1]), int(film[0])):
        raise ValueError(f"images: expected shape ({len(lights)}, {int(film[1])}, "
                         f"{int(film[0])}, 3) (one film-sized RGB image per light); got "
                         f"{images.shape}")
    if not np.all(np.isfinite(images)):
        raise ValueError("images: NaN or infinite pixels; accepted: finite values")
    data = np.array(params["normalmap.data"])
    convention = bsdf.m_convention
    return Problem(scene=scene, shape=shape, bsdf=bsdf, params=params, lights=lights,
                   targets=images, map_size=(data.shape[0], data.shape[1]),
                   convention=convention, initial_rgb=data[:, :, :3].copy())


def load_problem(scene_xml, images_dir, lights_json) -> Problem:
    """Load ``SCENE.xml``, ``lights.json`` and the image folder (see the module docstring)."""
    from ..render import load_scene

    lights = load_lights(lights_json)
    scene = load_scene(scene_xml)
    film = scene.sensors()[0].film().crop_size()
    images = load_images(images_dir, len(lights), (int(film[0]), int(film[1])))
    return make_problem(scene, lights, images)
