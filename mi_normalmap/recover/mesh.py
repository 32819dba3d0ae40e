"""Recovery on a curved mesh: the chapter's low-poly torus with MikkTSpace tangents.

The torus (:func:`mi_normalmap.scenes.meshes.torus`: 24 x 10 quads, the map tiled 4 x 1) is
built in memory with per-vertex MikkTSpace tangents as the mesh attributes
``vertex_tangent`` / ``vertex_tsign`` (what the ``tangentnormalmap`` plugin reads with
``tangents="auto"``), seen by a perspective camera from above and in front, lit by point
lights scattered above it (not a symmetric ring). Data are rendered by Mitsuba's own
``direct`` integrator, one render per light, never by :func:`.multilight.render_lights`.

``tangents="face"`` gives the same scene read through per-face frames (``sh_frame``-based):
with data made with the per-vertex frames, that is the wrong geometry for a recovery.

Used by ``benchmarks/recovery_mesh.py`` and the tests.
"""
from __future__ import annotations

import math

import numpy as np

from .multilight import PointLight

__all__ = ["torus_lights", "torus_scene", "render_direct_torus", "torus_problem",
           "seen_texels"]

_MESH = {}


def _torus_mesh(segments: int = 24, sides: int = 10):
    if (segments, sides) not in _MESH:
        from ..scenes.meshes import torus, with_tangents

        _MESH[(segments, sides)] = with_tangents(torus(segments=segments, sides=sides))
    return _MESH[(segments, sides)]


def torus_lights(count: int = 6, seed: int = 1, intensity: float = 15.0) -> list[PointLight]:
    """``count`` point lights above the torus at irregular azimuths (a jittered ring, seeded),
    elevations 35 to 65 degrees, 3 to 3.6 units from the centre."""
    rng = np.random.default_rng(seed)
    lights = []
    for i in range(count):
        phi = 2.0 * math.pi * (i + rng.uniform(-0.3, 0.3)) / count
        e = math.radians(rng.uniform(35.0, 65.0))
        r = rng.uniform(3.0, 3.6)
        pos = (r * math.cos(e) * math.cos(phi), r * math.sin(e), r * math.cos(e) * math.sin(phi))
        lights.append(PointLight(pos, (intensity,) * 3))
    return lights


def torus_scene(rgb, *, tangents: str = "auto", material: str = "blinnphong", albedo=0.5,
                specular: float = 0.3, exponent: float = 32.0, size: int = 128,
                convention: str = "opengl", emitters=(), segments: int = 24, sides: int = 10):
    """An ``mi.Scene``: the torus (``tangentnormalmap`` over ``rgb``, ``(H, W, 3)`` raw map
    in ``convention``, around ``blinnphong`` or ``diffuse`` with ``albedo``), a 45-degree
    perspective camera (``size`` pixels square, box filter) and ``emitters`` (dicts).
    ``segments`` x ``sides``: the torus's quads (the chapter's 24 x 10 by default)."""
    import mitsuba as mi

    from ..meshes import to_mitsuba
    from .synthetic import load, nested_bsdf_dict

    mesh, tangent, tsign = _torus_mesh(segments, sides)
    nested = nested_bsdf_dict(material, albedo, specular, exponent, where="torus_scene")
    obj = to_mitsuba(mesh, tangent, tsign, name="torus")
    obj.set_bsdf(load({"type": "tangentnormalmap", "tangents": tangents,
                       "convention": convention,
                       "normalmap": {"type": "bitmap", "data": np.asarray(rgb, np.float32),
                                     "raw": True, "wrap_mode": "repeat"},
                       "bsdf": nested}))
    d = {"type": "scene",
         "sensor": {"type": "perspective", "fov": 45, "fov_axis": "x",
                    "to_world": mi.ScalarTransform4f().look_at(origin=[0, 2.4, 2.8],
                                                               target=[0, -0.1, 0],
                                                               up=[0, 1, 0]),
                    "film": {"type": "hdrfilm", "width": size, "height": size,
                             "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                    "sampler": {"type": "independent", "sample_count": 4}},
         "torus": obj}
    for i, e in enumerate(emitters):
        d[f"light_{i}"] = e
    return mi.load_dict(d)


def render_direct_torus(rgb, lights, *, spp: int = 64, seed: int = 0, **scene_kw) -> np.ndarray:
    """Mitsuba's ``direct``, one render per light (the light the scene's only emitter):
    ``(K, H, W, 3)`` float32."""
    import mitsuba as mi

    images = []
    for i, light in enumerate(lights):
        scene = torus_scene(rgb, emitters=[light.emitter_dict()], **scene_kw)
        img = mi.render(scene, integrator=mi.load_dict({"type": "direct"}), spp=spp,
                        seed=seed + 7919 * i)
        images.append(np.array(img, dtype=np.float32)[:, :, :3])
    return np.stack(images)


def torus_problem(truth, *, size: int = 128, material: str = "blinnphong", albedo=0.5,
                  data_spp: int = 64, tangents: str = "auto", lights=None, targets=None,
                  **material_kw):
    """``(problem, targets)``: data rendered from ``truth`` with the per-vertex frames, and
    the problem's scene (a flat placeholder map) read with ``tangents`` (``"face"``: the
    wrong frames). ``targets`` reuses images already rendered."""
    from .problem import make_problem
    from .synthetic import flat_rgb

    lights = torus_lights() if lights is None else lights
    kw = dict(material=material, albedo=albedo, size=size, **material_kw)
    if targets is None:
        targets = render_direct_torus(truth, lights, spp=data_spp, **kw)
    scene = torus_scene(flat_rgb(np.asarray(truth).shape[:2]), tangents=tangents, **kw)
    return make_problem(scene, lights, targets), targets


def seen_texels(problem) -> np.ndarray:
    """``(H, W)`` bool: the texels some pixel centre's ``uv`` falls in (repeating), i.e. the
    texels the images constrain; errors on a mesh are reported over these."""
    from .photometric import pixel_geometry

    geo = pixel_geometry(problem)
    h, w = problem.map_size
    uv = geo.tex_uv[geo.valid]
    tx = np.floor(uv[:, 0] * w).astype(np.int64) % w
    ty = np.floor(uv[:, 1] * h).astype(np.int64) % h
    seen = np.zeros((h, w), bool)
    seen[ty, tx] = True
    return seen
