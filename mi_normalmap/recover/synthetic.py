"""Synthetic recovery set-ups: a normal-mapped quad, lights, and data rendered by Mitsuba.

Used by the tests, the benchmark and the docs. The data are rendered with Mitsuba's own
``direct`` integrator (one render per light, the light as the scene's only emitter), never
with :func:`.multilight.render_lights`, so a recovery is judged on images it did not make.

The quad is Mitsuba's ``rectangle`` (``[-1, 1]^2`` in the xy plane, facing ``+z``), seen by
an orthographic camera along ``-z`` that frames it exactly; ``size`` pixels across.
"""
from __future__ import annotations

import math

import numpy as np

from .multilight import PointLight

__all__ = ["ring_lights", "nested_bsdf_dict", "quad_scene_dict", "flat_rgb", "load", "render_direct"]


def ring_lights(count: int = 6, elevation_deg: float = 45.0, distance: float = 3.0,
                intensity: float = 20.0, phase_deg: float = 0.0) -> list[PointLight]:
    """``count`` point lights on a ring around the ``z`` axis, ``elevation_deg`` above the
    quad's plane, ``distance`` from its centre (world units), grey ``intensity``."""
    lights = []
    e = math.radians(elevation_deg)
    for i in range(count):
        phi = math.radians(phase_deg) + 2.0 * math.pi * i / count
        pos = (distance * math.cos(e) * math.cos(phi), distance * math.cos(e) * math.sin(phi),
               distance * math.sin(e))
        lights.append(PointLight(pos, (intensity,) * 3))
    return lights


def flat_rgb(size: tuple[int, int]) -> np.ndarray:
    """A flat raw normal map ``(H, W, 3)``: every texel ``(0.5, 0.5, 1)``."""
    rgb = np.full(tuple(size) + (3,), 0.5, np.float32)
    rgb[..., 2] = 1.0
    return rgb


def nested_bsdf_dict(material: str, albedo, specular: float, exponent: float, *,
                     where: str) -> dict:
    """The known surface BSDF inside ``tangentnormalmap``: ``"blinnphong"`` (``kd = albedo``,
    ``ks = specular``, ``p = exponent``) or ``"diffuse"``; ``albedo`` a float or an
    ``(H, W, 3)`` linear RGB texture. ``where`` names the caller in the error."""
    if np.ndim(albedo) == 0:
        kd = {"type": "rgb", "value": [float(albedo)] * 3}
    else:
        kd = {"type": "bitmap", "data": np.asarray(albedo, np.float32), "raw": True}
    if material == "blinnphong":
        return {"type": "blinnphong", "diffuse_reflectance": kd,
                "specular_reflectance": float(specular), "exponent": float(exponent)}
    if material == "diffuse":
        return {"type": "diffuse", "reflectance": kd}
    raise ValueError(f"{where}: material={material!r}; accepted: 'blinnphong', 'diffuse'")


def quad_scene_dict(normal_rgb, *, albedo=0.5, material: str = "blinnphong",
                    specular: float = 0.3, exponent: float = 32.0, size: int = 128,
                    convention: str = "opengl", spp: int = 4, emitters=(),
                    filter_type: str = "bilinear") -> dict:
    """A scene dict (load it with :func:`load`): the orthographic camera and the quad.

    Args:
        normal_rgb: ``(H, W, 3)`` raw map in ``convention`` (the truth, or a placeholder).
        albedo: a float or an ``(H, W, 3)`` linear RGB texture (the known ``kd``).
        material: ``"blinnphong"`` (``ks = specular``, ``p = exponent``) or ``"diffuse"``.
        emitters: Mitsuba emitter dicts to add (e.g. ``PointLight.emitter_dict()``).
    """
    import mitsuba as mi

    nested = nested_bsdf_dict(material, albedo, specular, exponent, where="quad_scene_dict")
    scene = {
        "type": "scene",
        "sensor": {
            "type": "orthographic",
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 3], target=[0, 0, 0],
                                                       up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": size, "height": size,
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": spp},
        },
        "surface": {
            "type": "rectangle",
            "bsdf": {"type": "tangentnormalmap", "convention": convention,
                     "normalmap": {"type": "bitmap",
                                   "data": np.asarray(normal_rgb, np.float32),
                                   "raw": True, "filter_type": filter_type,
                                   "wrap_mode": "repeat"},
                     "bsdf": nested},
        },
    }
    for i, e in enumerate(emitters):
        scene[f"light_{i}"] = e
    return scene


def _to_mitsuba(value):
    import mitsuba as mi

    if isinstance(value, dict):
        return {k: _to_mitsuba(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return mi.TensorXf(value)
    return value


def load(scene_dict: dict):
    """``mi.load_dict`` of a dict whose textures hold numpy arrays (converted to tensors
    on each call, so one dict loads any number of times)."""
    import mitsuba as mi

    return mi.load_dict(_to_mitsuba(scene_dict))


def render_direct(scene_dict: dict, lights, *, spp: int = 256, seed: int = 0) -> np.ndarray:
    """Mitsuba's ``direct`` integrator, one render per light: ``(K, H, W, 3)`` float32."""
    import mitsuba as mi

    images = []
    for i, light in enumerate(lights):
        d = dict(scene_dict)
        d = {k: v for k, v in d.items() if not k.startswith("light_")}
        d["light_0"] = light.emitter_dict()
        scene = load(d)
        img = mi.render(scene, integrator=mi.load_dict({"type": "direct"}), spp=spp,
                        seed=seed + 7919 * i)
        images.append(np.array(img, dtype=np.float32)[:, :, :3])
    return np.stack(images)
