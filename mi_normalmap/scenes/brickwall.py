"""The chapter's scenes as Mitsuba scene dictionaries (``scenes/*.xml`` mirror them).

A scene is described once, as a :class:`mi_normalmap.reference.QuadScene`; :func:`scene_dict`
turns the description into the dictionary ``mi.load_dict`` takes, and
:func:`mi_normalmap.reference.render` computes the image it converges to. The mapping:

==========================  ============================================================
description                 Mitsuba plugin
==========================  ============================================================
``QuadScene.to_world``      ``rectangle`` with that ``to_world``
``BlinnPhong``              our ``blinnphong`` (``diffuse_reflectance``,
                            ``specular_reflectance``, ``exponent``)
``Lambertian``              ``diffuse`` (``reflectance``)
``NormalMap``               the built-in ``normalmap`` around the material, its texture a
                            raw ``bitmap``; ``flip_invalid_normals``, ``use_shadowing_function``
``ImageTexture``            ``bitmap`` (``filter_type``, ``wrap_mode``): the file itself when
                            the texture was loaded from one (Mitsuba then decodes it, with
                            the texture's ``raw``), else ``mi.Bitmap`` of its float32 data
                            used as it is (``raw=true``)
``PointLight``              ``point`` (``position``, RGB ``intensity``)
``PerspectiveCamera``       ``perspective`` (``fov``, ``fov_axis="x"``, clip planes)
``OrthographicCamera``      ``orthographic``
(always)                    ``hdrfilm`` (``rgb``, float32, ``box`` filter), ``independent``
                            sampler, ``direct`` integrator
==========================  ============================================================

Object ids (and hence ``mi.traverse`` keys) are ``quad``, ``light`` and ``camera``, the same
as in ``scenes/brickwall.xml``.

Importing this module does no work; the functions need an active Mitsuba variant (and, for
``blinnphong``, ``mi_normalmap.register()``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .._util import check_integer, shipped_scenes_dir
from ..reference import (
    BlinnPhong,
    ImageTexture,
    Lambertian,
    NormalMap,
    OrthographicCamera,
    PerspectiveCamera,
    PointLight,
    QuadScene,
    load_texture,
    look_at,
)

__all__ = [
    "SCENES_DIR",
    "BRICKWALL_XML",
    "BRICKWALL_TEXTURES",
    "scene_dict",
    "texture_dict",
    "brickwall_description",
]

#: The repository's ``scenes/`` folder (XML scenes and ``textures/``).
SCENES_DIR = shipped_scenes_dir()
#: The brick-wall demo scene, the XML twin of :func:`brickwall_description`.
BRICKWALL_XML = SCENES_DIR / "brickwall.xml"
#: Texture files of the demo, by role, inside the textures folder
#: (written by ``mi-normalmap textures scenes/textures``).
BRICKWALL_TEXTURES = {
    "diffuse": "brick_diffuse.png",
    # The built-in normalmap on a rectangle reads +G as image-down: the DirectX map.
    "normal": "brick_normal_directx.png",
}


def _transform(matrix: np.ndarray):
    """``mi.ScalarTransform4f`` of a float64 (4, 4) matrix (its inverse computed by Mitsuba)."""
    import mitsuba as mi

    return mi.ScalarTransform4f(np.asarray(matrix, dtype=np.float64))


def texture_dict(texture: ImageTexture) -> dict:
    """The ``bitmap`` dictionary for an :class:`~mi_normalmap.reference.ImageTexture`.

    A texture loaded from a file is handed over as that file (``filename``, ``raw`` as the
    texture says) so Mitsuba reads it exactly as in an XML scene; otherwise its data go in as a
    float32 ``mi.Bitmap`` with ``raw=true`` (used as it is, no sRGB decoding).
    """
    import mitsuba as mi

    out = {"type": "bitmap", "filter_type": texture.filter_type,
           "wrap_mode": texture.wrap_mode}
    if texture.filename is not None:
        out.update(filename=str(texture.filename), raw=texture.raw)
    else:
        out.update(bitmap=mi.Bitmap(np.ascontiguousarray(texture.data, dtype=np.float32)),
                   raw=True)
    return out


def _spectrum(value) -> dict:
    """A reflectance: a bitmap for a texture, else a constant ``rgb``."""
    if isinstance(value, ImageTexture):
        return texture_dict(value)
    return {"type": "rgb", "value": [float(c) for c in value]}


def _material_dict(material, normal_map: NormalMap | None) -> dict:
    if isinstance(material, BlinnPhong):
        bsdf = {"type": "blinnphong",
                "diffuse_reflectance": _spectrum(material.kd),
                "specular_reflectance": _spectrum(material.ks),
                "exponent": float(material.exponent)}
    elif isinstance(material, Lambertian):
        bsdf = {"type": "diffuse", "reflectance": _spectrum(material.kd)}
    else:
        raise TypeError(f"scene_dict: material must be BlinnPhong or Lambertian, "
                        f"got {type(material).__name__}")
    if normal_map is None:
        return bsdf
    return {"type": "normalmap",
            "normalmap": texture_dict(normal_map.texture),
            "flip_invalid_normals": normal_map.flip_invalid_normals,
            "use_shadowing_function": normal_map.use_shadowing_function,
            "bsdf": bsdf}


def _sensor_dict(camera, spp: int, seed: int) -> dict:
    film = {"type": "hdrfilm", "width": int(camera.width), "height": int(camera.height),
            "pixel_format": "rgb", "component_format": "float32",
            "rfilter": {"type": "box"}}
    sensor = {"type": "perspective" if isinstance(camera, PerspectiveCamera) else "orthographic",
              "to_world": _transform(camera.to_world),
              "near_clip": float(camera.near_clip), "far_clip": float(camera.far_clip),
              "film": film,
              "sampler": {"type": "independent", "sample_count": spp, "seed": seed}}
    if isinstance(camera, PerspectiveCamera):
        sensor.update(fov=float(camera.fov), fov_axis="x")
    elif not isinstance(camera, OrthographicCamera):
        raise TypeError(f"scene_dict: camera must be PerspectiveCamera or OrthographicCamera, "
                        f"got {type(camera).__name__}")
    return sensor


def scene_dict(scene: QuadScene, *, spp: int = 64, seed: int = 0) -> dict:
    """The ``mi.load_dict`` dictionary of a :class:`~mi_normalmap.reference.QuadScene`.

    Args:
        scene: the description.
        spp: samples per pixel of the ``independent`` sampler (``>= 1``).
        seed: the sampler's seed.

    Raises:
        TypeError: ``scene`` is not a ``QuadScene``.
        ValueError: ``spp`` or ``seed`` is not a suitable integer.
    """
    if not isinstance(scene, QuadScene):
        raise TypeError(f"scene_dict: scene must be a QuadScene, got {type(scene).__name__}")
    for name, value, low in (("spp", spp, 1), ("seed", seed, 0)):
        check_integer("scene_dict", name, value, low=low)
    return {
        "type": "scene",
        "integrator": {"type": "direct"},
        "camera": _sensor_dict(scene.camera, int(spp), int(seed)),
        "light": {"type": "point",
                  "position": [float(c) for c in scene.light.position],
                  "intensity": {"type": "rgb",
                                "value": [float(c) for c in scene.light.intensity]}},
        "quad": {"type": "rectangle", "to_world": _transform(scene.to_world),
                 "bsdf": _material_dict(scene.material, scene.normal_map)},
    }


# The demo's numbers; scenes/brickwall.xml repeats them (a test keeps the two equal).
_WALL_CAMERA = dict(origin=(0.0, 0.0, 2.6), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
_WALL_FOV = 40.0
_WALL_LIGHT = dict(position=(0.9, 1.1, 1.4), intensity=(6.0, 6.0, 6.0))
_WALL_SPECULAR = 0.1
_WALL_EXPONENT = 32.0


def brickwall_description(textures_dir=None, *, width: int = 512, height: int = 512,
                          normal_map: bool = True) -> QuadScene:
    """The brick-wall demo (``scenes/brickwall.xml``) as a description.

    A 2 x 2 wall (the ``rectangle`` as it is: the xy plane, facing +z) filling a 40 degree
    perspective view from ``(0, 0, 2.6)``; a white point light above and to the right, in
    front of it; our ``blinnphong`` with the sRGB diffuse texture, ``ks = 0.1``, ``p = 32``,
    inside Mitsuba's ``normalmap`` with the DirectX-convention normal map (both textures
    bilinear, repeat).

    Args:
        textures_dir: folder holding :data:`BRICKWALL_TEXTURES`; default
            ``scenes/textures`` of the repository.
        width, height: film resolution.
        normal_map: ``False`` for the same wall without the normal map (the demo's "before").

    Raises:
        FileNotFoundError: a texture is missing (the message says how to make them).
    """
    folder = Path(textures_dir) if textures_dir is not None else SCENES_DIR / "textures"
    paths = {role: folder / name for role, name in BRICKWALL_TEXTURES.items()}
    for path in paths.values():
        if not path.is_file():
            raise FileNotFoundError(f"brickwall_description: texture {str(path)!r} is missing; "
                                    "make the demo textures with "
                                    "`mi-normalmap textures scenes/textures`")
    diffuse = load_texture(paths["diffuse"], raw=False)
    nmap = NormalMap(load_texture(paths["normal"], raw=True)) if normal_map else None
    camera = PerspectiveCamera(look_at(**_WALL_CAMERA), width=width, height=height,
                               fov=_WALL_FOV)
    return QuadScene(to_world=np.eye(4), camera=camera, light=PointLight(**_WALL_LIGHT),
                     material=BlinnPhong(kd=diffuse, ks=_WALL_SPECULAR, exponent=_WALL_EXPONENT),
                     normal_map=nmap)
