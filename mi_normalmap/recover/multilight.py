"""One camera, K point lights: render all K images in one pass, differentiably.

A calibrated multi-light set-up (photometric stereo's) images one surface under K point
lights with a fixed camera. Rendering it with Mitsuba's ``direct`` or ``prb`` integrator costs
K renders (and K backward passes), each tracing the same camera rays, intersecting the same
surface and evaluating the same normal-map texels. :func:`render_lights` traces the camera
rays once, intersects once, and evaluates the surface BSDF towards every light in the same
Dr.Jit kernel: one primal kernel (and one backward kernel) for all K images.

What it computes (the model)
----------------------------
Per camera sample (ray, weight ``W`` from the sensor) hitting the surface at ``p``, the
value splatted for light ``k`` (position ``x_k``, radiant intensity ``I_k``, RGB) is::

    W * V_k(p) * f(wi, wo_k) * cos_theta(wo_k) * I_k / |x_k - p|^2,   wo_k = (x_k - p) / |x_k - p|

with ``f * cos`` the surface BSDF's ``eval`` (Mitsuba's convention) and ``V_k`` a shadow ray
from ``p`` to ``x_k``. This is exactly the estimator of Mitsuba's ``direct`` (and of
``prb`` at ``max_depth=2``) for a scene whose only emitter is that point light: a delta light
is reached only by emitter sampling, and a sample whose ray misses every shape gives 0 (no
environment). Emitters in the scene are ignored. The expected image is therefore
``direct``'s, to Monte Carlo noise (``tests/test_recover_multilight.py`` checks it, and the
gradients, against ``direct``/``prb`` and central differences).

Samples are placed as Mitsuba's AD integrators place them (the sensor's sampler, cloned and
seeded with ``seed``, one uniform 2-D offset per sample inside its pixel, splatted with the
film's reconstruction filter into an :class:`mi.ImageBlock`, divided by the summed filter
weights). Geometry (rays, hits, shadow rays) is computed with gradients suspended: point
lights and a fixed mesh leave no visibility discontinuity that moves with the normal map, the
BSDF parameters or the lights' intensities, so plain AD of this estimator is the derivative
of its expectation. (Differentiating vertex positions would need ``prb``'s reparametrisation
at silhouettes; this is not that.)

Seeds: :func:`render_lights` with the same seed draws the same samples. An optimiser must
use *different* seeds for the primal image in its loss and for the image it differentiates
(else the gradient of an L2 loss is biased by the pixel variance), and fresh ones each
iteration; :func:`mi_normalmap.recover.optimize.recover_normal_map` does.

Shapes: the result is a ``mi.TensorXf`` of shape ``(H, W, 3 K)``, film size ``(W, H)``,
channels ``[R_0, G_0, B_0, R_1, ...]`` in the order of ``lights``, linear RGB radiance.
RGB variants only (``llvm_ad_rgb``, ``cuda_ad_rgb``, ``scalar_rgb`` for small tests).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PointLight", "render_lights", "split_images"]


@dataclass(frozen=True)
class PointLight:
    """An isotropic point light: ``position`` (world space, 3 floats) and radiant
    ``intensity`` (linear RGB, 3 floats, W/sr in Mitsuba's units; the ``point`` emitter's
    ``intensity``)."""

    position: tuple[float, float, float]
    intensity: tuple[float, float, float]

    def emitter_dict(self) -> dict:
        """The Mitsuba ``point`` emitter with this light's position and intensity."""
        return {"type": "point", "position": list(self.position),
                "intensity": {"type": "rgb", "value": list(self.intensity)}}


def _sample_rays(mi, dr, sensor, spp: int, seed: int, centers: bool = False, sampler=None,
                 pattern=None):
    """Camera rays for every pixel x ``spp`` samples (pixel-major), Mitsuba's AD layout.

    Returns ``(ray, weight, splat_pos)``: the rays, the sensor's ray weight and the film
    position each sample is splatted at (pixel corner for a box filter, as Mitsuba does, else
    the jittered position).
    """
    film = sensor.film()
    if film.sample_border():
        raise ValueError("render_lights: films with sample_border=true are not supported; "
                         "accepted: hdrfilm with sample_border=false (the default)")
    size = film.crop_size()
    offset = film.crop_offset()
    sampler = (sensor.sampler() if sampler is None else sampler).clone()
    sampler.set_sample_count(spp)
    sampler.set_samples_per_wavefront(spp)
    n = int(size[0]) * int(size[1]) * spp
    sampler.seed(seed, n)
    idx = dr.arange(mi.UInt32, n) // spp
    pos = mi.Vector2i()
    pos.y = mi.Int32(idx // int(size[0]))
    pos.x = mi.Int32(idx) - pos.y * int(size[0])
    pos += mi.Vector2i(offset)
    if pattern is not None:
        offsets = mi.Vector2f(np.asarray(pattern, np.float32).T.copy())
        jitter = dr.gather(mi.Vector2f, offsets, dr.arange(mi.UInt32, n) % spp)
    elif centers:
        jitter = mi.Vector2f(0.5)
    else:
        jitter = sampler.next_2d()
    pos_f = mi.Vector2f(pos) + jitter
    scale = mi.ScalarVector2f(1.0 / size[0], 1.0 / size[1])
    uv = (pos_f - mi.ScalarVector2f(offset)) * scale
    aperture = sampler.next_2d() if sensor.needs_aperture_sample() else mi.Vector2f(0.5)
    time = sensor.shutter_open()
    if sensor.shutter_open_time() > 0:
        time += sampler.next_1d() * sensor.shutter_open_time()
    ray, weight = sensor.sample_ray(time, 0.0, uv, aperture)
    splat = mi.Vector2f(pos) if film.rfilter().is_box_filter() else pos_f
    return ray, weight, splat


def render_lights(scene, lights, *, spp: int = 4, seed: int = 0, sensor: int = 0,
                  bsdf=None, centers: bool = False, sampler=None, pattern=None):
    """Render one image per point light in one pass (differentiable w.r.t. BSDF parameters
    and, through ``intensity`` arrays, the lights' intensities).

    Args:
        scene: ``mi.Scene`` with a sensor (its film size, filter and sampler type are used;
            its integrator and emitters are not).
        lights: sequence of :class:`PointLight` (or objects with ``position`` and
            ``intensity``; ``intensity`` may be an ``mi.Color3f`` with gradients enabled).
        spp: samples per pixel (>= 1).
        seed: the sampler's seed (use a fresh one per call in an optimisation).
        sensor: index of the sensor.
        bsdf: optional ``mi.BSDF`` that every hit uses (the surface's, found by the caller):
            one direct call instead of a virtual call over the scene's BSDFs.
        sampler: an ``mi.Sampler`` to use instead of the sensor's (e.g. ``stratified``:
            jittered strata per pixel, unbiased, less noise for the same ``spp``).
        pattern: ``(spp, 2)`` fixed sub-pixel offsets in [0, 1)^2 (a deterministic quadrature
            of the pixel, for searches; not an unbiased estimate).
        centers: place every sample at its pixel's centre (deterministic; *not* the film's
            expected image, which averages over the pixel: for searches, not for losses).

    Returns:
        ``mi.TensorXf`` (H, W, 3 K): the K images side by side in the channel axis.
    """
    import drjit as dr
    import mitsuba as mi

    if not mi.is_rgb:
        raise RuntimeError(f"render_lights: needs an RGB variant; the active one is "
                           f"{mi.variant()}")
    if isinstance(spp, bool) or not isinstance(spp, (int, np.integer)) or spp < 1:
        raise ValueError(f"render_lights: spp must be a positive integer; got {spp!r}")
    lights = list(lights)
    if not lights:
        raise ValueError("render_lights: lights is empty; accepted: one or more point lights")
    cam = scene.sensors()[sensor]
    film = cam.film()
    k = len(lights)
    with dr.suspend_grad():
        ray, weight, splat = _sample_rays(mi, dr, cam, int(spp), int(seed), centers, sampler,
                                          pattern)
        si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True)
        valid = si.is_valid()
        geometry = []
        for light in lights:
            x = mi.Point3f(*[float(c) for c in light.position])
            d = x - si.p
            dist2 = dr.squared_norm(d)
            wo = d * dr.rsqrt(dr.select(dist2 > 0, dist2, 1.0))
            shadow_ray = si.spawn_ray_to(x)
            visible = valid & ~scene.ray_test(shadow_ray, valid)
            geometry.append((si.to_local(wo), dr.rcp(dr.select(dist2 > 0, dist2, 1.0)),
                             visible))
    ctx = mi.BSDFContext()
    values = []
    if bsdf is None:
        target = si.bsdf(ray)
    for (wo_local, inv_d2, visible), light in zip(geometry, lights):
        intensity = light.intensity
        if not isinstance(intensity, mi.Color3f):
            intensity = mi.Color3f(*[float(c) for c in intensity])
        if bsdf is None:
            f = target.eval(ctx, si, wo_local, visible)
        else:
            f = bsdf.eval(ctx, si, wo_local, visible)
        value = dr.select(visible, f * intensity * inv_d2 * weight, 0.0)
        values += [value.x, value.y, value.z]
    block = mi.ImageBlock(film.crop_size(), film.crop_offset(), 3 * k + 1, film.rfilter())
    block.set_coalesce(spp >= 4)
    block.put(splat, values + [mi.Float(1.0)])
    tensor = block.tensor()
    acc = tensor.array
    h, w = int(film.crop_size()[1]), int(film.crop_size()[0])
    c = 3 * k + 1
    pix = dr.arange(mi.UInt32, h * w)
    wsum = dr.gather(mi.Float, acc, pix * c + 3 * k)
    inv = dr.select(wsum > 0, dr.rcp(wsum), 0.0)
    chan = dr.arange(mi.UInt32, h * w * 3 * k)
    p_idx = chan // (3 * k)
    out = dr.gather(mi.Float, acc, p_idx * c + (chan - p_idx * (3 * k))) \
        * dr.gather(mi.Float, inv, p_idx)
    return mi.TensorXf(out, (h, w, 3 * k))


def split_images(stacked) -> list[np.ndarray]:
    """``(H, W, 3 K)`` (tensor or array) -> K numpy float32 images ``(H, W, 3)``."""
    arr = np.asarray(stacked, dtype=np.float32)
    if arr.ndim != 3 or arr.shape[2] % 3:
        raise ValueError(f"split_images: expected shape (H, W, 3 K); got {arr.shape}")
    return [arr[:, :, 3 * i:3 * i + 3] for i in range(arr.shape[2] // 3)]
