"""A global initialiser for non-Lambertian surfaces: per-texel search with the renderer itself.

Gradient descent from a flat map (or from Lambertian photometric stereo) stalls on glossy
data: a bevel texel would have to rotate *through* a highlight to reach its true normal (a
local minimum of the image loss). :func:`search_normals` avoids local minima by brute force
over a grid of candidate normals, with the true forward model (the scene's own BSDF, lights,
shadows and geometry, through :func:`.multilight.render_lights`):

1. every texel is set to the same candidate normal ``c_j`` (a constant map: each pixel then
   sees exactly a surface with normal ``c_j``; pixel-centre samples, no noise), the K images
   are rendered, and each texel keeps the candidate with the lowest squared residual summed
   over the pixels whose centre falls in it and over all lights and channels;
2. a finer grid of slope offsets around each texel's winner refines it the same way (texels
   then differ, but by one common offset: neighbours still look alike).

Candidates are slopes ``(sx, sy)`` (``n = normalize(-sx, -sy, 1)``) on a square grid up to
``max_angle_deg`` from the geometric normal. Cost: one ``centers=True`` render of K images per
candidate (about 300 + 49 renders with the defaults). The result is the optimiser's start,
not the answer: the pixel integral, bilinear texels and the discrete grid all leave a few
degrees for gradient descent to remove.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["search_normals", "refine_with_neighbours"]

#: 2 x 2 sub-pixel quadrature used by :func:`refine_with_neighbours`.
QUADRATURE = [((i + 0.5) / 2, (j + 0.5) / 2) for j in range(2) for i in range(2)]


def _texel_index(geo, ok, map_size):
    h, w = map_size
    tx = np.floor(geo.tex_uv[:, 0] * w).astype(np.int64) % w
    ty = np.floor(geo.tex_uv[:, 1] * h).astype(np.int64) % h
    return np.where(ok, ty * w + tx, h * w)                       # h * w: "no texel"


def _centre_hits(mi, dr, problem, pixels):
    """Surface interactions at the centres of ``pixels`` (flat indices), light terms."""
    scene = problem.scene
    width, _ = problem.film_size
    sensor = scene.sensors()[0]
    idx = mi.UInt32(pixels.astype(np.uint32))
    y = idx // width
    x = idx - y * width
    height = problem.film_size[1]
    uv = mi.Point2f((mi.Float(x) + 0.5) / width, (mi.Float(y) + 0.5) / height)
    ray, _ = sensor.sample_ray(sensor.shutter_open(), 0.0, uv, mi.Point2f(0.5))
    si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True)
    terms = []
    for light in problem.lights:
        xl = mi.Point3f(*[float(c) for c in light.position])
        d = xl - si.p
        dist2 = dr.squared_norm(d)
        visible = ~scene.ray_test(si.spawn_ray_to(xl))
        terms.append((si.to_local(d * dr.rsqrt(dist2)), dr.rcp(dist2), visible,
                      mi.Color3f(*[float(c) for c in light.intensity])))
    return si, terms


def search_normals(problem, *, max_angle_deg: float = 65.0, coarse_step_deg: float = 5.0,
                   fine_steps: int = 5, refinements: int = 1, batch: int = 24, geometry=None,
                   deadline: float | None = None) -> np.ndarray:
    """Per-texel grid search for the map (module docstring).

    Args:
        problem: a :class:`~mi_normalmap.recover.problem.Problem`.
        max_angle_deg: largest tilt searched (degrees from the surface normal).
        coarse_step_deg: angular spacing of the coarse candidates (rings of constant tilt).
        fine_steps: each refinement grid is ``fine_steps x fine_steps`` slope offsets
            spanning one previous spacing (the next spacing: two of its steps).
        refinements: how many refinement grids follow the coarse one.
        batch: candidates evaluated per kernel (memory: ``batch x pixels`` lanes).
        geometry: a precomputed :func:`.photometric.pixel_geometry`.
        deadline: a ``time.monotonic()`` after which the remaining candidates are skipped.

    Returns:
        ``(H, W, 3)`` float32 raw map (the scene's convention).
    """
    import time

    import drjit as dr
    import mitsuba as mi

    from .maps import rgb_from_slopes
    from .photometric import pixel_geometry, splat_to_texels

    geo = pixel_geometry(problem) if geometry is None else geometry
    h, w = problem.map_size
    n_tex = h * w
    texel = _texel_index(geo, geo.valid, (h, w))
    pixels = np.flatnonzero(geo.valid)
    n_pix = len(pixels)
    k = len(problem.lights)
    targets = problem.targets.reshape(k, -1, 3)[:, pixels, :]           # (K, n_pix, 3)
    ctx = mi.BSDFContext()
    with dr.suspend_grad():
        si, terms = _centre_hits(mi, dr, problem, pixels)
        tgt = [mi.Color3f(targets[i].T.astype(np.float32)) for i in range(k)]
        tex_of = mi.UInt32(texel[pixels].astype(np.uint32))

        def errors(sx, sy, count):
            """Per (candidate, texel) summed squared residual; sx, sy: per lane slopes."""
            lanes = dr.arange(mi.UInt32, n_pix * count)
            q = lanes % n_pix
            j = lanes // n_pix
            s_l = dr.gather(type(si), si, q)
            inv = dr.rsqrt(sx * sx + sy * sy + 1.0)
            rgb = mi.Color3f(0.5 - 0.5 * sx * inv, 0.5 - 0.5 * sy * inv, 0.5 + 0.5 * inv)
            err = dr.zeros(mi.Float, n_pix * count)
            for (wo, invd2, vis, inten), t in zip(terms, tgt):
                v = dr.gather(mi.Bool, vis, q)
                f = problem.bsdf.eval_texel(ctx, s_l, dr.gather(mi.Vector3f, wo, q), rgb, v)
                val = dr.select(v, f * inten * dr.gather(mi.Float, invd2, q), 0.0)
                r = val - dr.gather(mi.Color3f, t, q)
                err += dr.square(r.x) + dr.square(r.y) + dr.square(r.z)
            acc = dr.zeros(mi.Float, count * n_tex)
            dr.scatter_reduce(dr.ReduceOp.Add, acc, err, j * n_tex + dr.gather(mi.UInt32, tex_of, q))
            return np.array(acc).reshape(count, n_tex)

        def run(candidates, per_texel_base=None):
            """``candidates``: (M, 2) slopes (absolute, or offsets from a per-texel base)."""
            best_err = np.full(n_tex, np.inf)
            best = np.zeros((n_tex, 2), np.float32)
            base = None
            if per_texel_base is not None:
                base = per_texel_base.reshape(-1, 2)[texel[pixels]]       # (n_pix, 2)
                bx, by = mi.Float(base[:, 0].copy()), mi.Float(base[:, 1].copy())
            for start in range(0, len(candidates), batch):
                if deadline is not None and start > 0 and time.monotonic() > deadline:
                    break
                chunk = candidates[start:start + batch]
                count = len(chunk)
                lane_j = dr.arange(mi.UInt32, n_pix * count) // n_pix
                cx = dr.gather(mi.Float, mi.Float(chunk[:, 0].copy()), lane_j)
                cy = dr.gather(mi.Float, mi.Float(chunk[:, 1].copy()), lane_j)
                if base is not None:
                    q = dr.arange(mi.UInt32, n_pix * count) % n_pix
                    cx = cx + dr.gather(mi.Float, bx, q)
                    cy = cy + dr.gather(mi.Float, by, q)
                e = errors(cx, cy, count)
                arg = np.argmin(e, axis=0)
                emin = e[arg, np.arange(n_tex)]
                better = emin < best_err
                best_err = np.where(better, emin, best_err)
                best[better] = chunk[arg[better]]
            if per_texel_base is not None:
                best = best + per_texel_base.reshape(-1, 2)
            return best.reshape(h, w, 2), np.isfinite(best_err).reshape(h, w)

        step = math.radians(coarse_step_deg)
        cands = [(0.0, 0.0)]
        rings = int(math.floor(max_angle_deg / coarse_step_deg))
        for r in range(1, rings + 1):
            theta = r * step
            count = max(6, int(round(2 * math.pi * math.sin(theta) / step)))
            for i in range(count):
                phi = 2 * math.pi * (i + 0.5 * (r % 2)) / count
                t = math.tan(theta)
                cands.append((t * math.cos(phi), t * math.sin(phi)))
        coarse, seen = run(np.array(cands, np.float32))
        # offsets in slope space spanning one coarse step around each winner, scaled with
        # the winner's tilt (d(tan)/d(theta) = 1 + tan^2)
        # refinements: a fine_steps x fine_steps grid of slope offsets spanning one previous
        # spacing, scaled by the median (1 + tan^2) of the winners (d tan / d theta; exact per
        # texel would need one pass per scale, a common scale is enough for a start)
        fine = coarse
        spacing = step
        for _ in range(refinements):
            offs = (np.arange(fine_steps) - (fine_steps - 1) / 2) * (spacing / max(fine_steps - 1, 1))
            grid = np.array([(dx, dy) for dx in offs for dy in offs], np.float32)
            scale = float(np.median(1.0 + np.sum(fine ** 2, axis=2)))
            fine, _ = run(grid * scale, per_texel_base=fine)
            spacing = 2.0 * spacing / max(fine_steps - 1, 1)
    rgb = rgb_from_slopes(fine)
    if not seen.all():
        yy, xx = np.mgrid[0:h, 0:w]
        uv = np.stack([(xx.ravel() + 0.5) / w, (yy.ravel() + 0.5) / h], axis=1)
        rgb = splat_to_texels(rgb.reshape(-1, 3), uv, seen.ravel(), (h, w))
    return rgb


def refine_with_neighbours(problem, rgb, *, max_angle_deg: float = 60.0, step_deg: float = 20.0,
                           local_deg: float = 4.0, sweeps: int = 1, geometry=None,
                           deadline: float | None = None) -> np.ndarray:
    """Coordinate search on the whole image model: texels in 9 interleaved groups (every
    third row and column), each group tried on candidate normals while all other texels keep
    their values; a texel takes the candidate that lowers the residual of the pixels around
    it (3 x 3). Pixels are rendered with a fixed 2 x 2 quadrature, so the pixel footprint,
    the bilinear texture filter and the neighbours' highlights are modelled, which the
    constant-map search of :func:`search_normals` cannot do.

    Candidates per texel: its current value, its current value tilted by ``local_deg`` in 8
    directions, and a global grid every ``step_deg`` up to ``max_angle_deg``. Assumes the
    film and the map have about one pixel per texel (the 3 x 3 neighbourhood); elsewhere it
    is a heuristic. Stops (keeping what it found) once ``deadline`` (``time.monotonic()``) has
    passed.
    """
    import time

    import drjit as dr
    import mitsuba as mi

    from .multilight import render_lights
    from .maps import rgb_channels, rgb_from_slopes, slopes_from_rgb
    from .photometric import pixel_geometry

    geo = pixel_geometry(problem) if geometry is None else geometry
    h, w = problem.map_size
    width, height = problem.film_size
    params = problem.params
    channels = int(params["normalmap.data"].shape[2])
    k = len(problem.lights)
    texel = _texel_index(geo, geo.valid, (h, w))
    ty, tx = np.divmod(np.where(texel < h * w, texel, 0), w)
    target = problem.stacked_targets().reshape(height * width, 3 * k).astype(np.float64)
    valid = geo.valid

    def residual(slopes):
        params["normalmap.data"] = mi.TensorXf(rgb_channels(rgb_from_slopes(slopes), channels))
        params.update()
        with dr.suspend_grad():
            img = render_lights(problem.scene, problem.lights, spp=len(QUADRATURE),
                                bsdf=problem.bsdf, pattern=QUADRATURE)
        img = np.array(img, np.float64).reshape(height * width, 3 * k)
        return np.where(valid, np.sum((img - target) ** 2, axis=1), 0.0)

    def per_group_texel(err, gy, gx):
        """Sum pixel errors onto the group texel inside each pixel's 3 x 3 neighbourhood."""
        oy = (gy - ty) % 3
        oy = np.where(oy == 2, -1, oy)
        ox = (gx - tx) % 3
        ox = np.where(ox == 2, -1, ox)
        gty, gtx = (ty + oy) % h, (tx + ox) % w
        acc = np.zeros(h * w)
        np.add.at(acc, (gty * w + gtx)[valid], err[valid])
        return acc.reshape(h, w)

    slopes = slopes_from_rgb(rgb).astype(np.float64)
    step = math.radians(step_deg)
    grid = [(0.0, 0.0)]
    for r in range(1, int(max_angle_deg // step_deg) + 1):
        count = max(6, int(round(2 * math.pi * math.sin(r * step) / step)))
        for i in range(count):
            phi = 2 * math.pi * (i + 0.5 * (r % 2)) / count
            t = math.tan(r * step)
            grid.append((t * math.cos(phi), t * math.sin(phi)))
    grid = np.array(grid)
    local = math.tan(math.radians(local_deg))
    locals_ = [(local * math.cos(a), local * math.sin(a))
               for a in np.linspace(0, 2 * math.pi, 8, endpoint=False)]
    yy, xx = np.mgrid[0:h, 0:w]
    for _ in range(sweeps):
        for gy in range(3):
            for gx in range(3):
                if deadline is not None and time.monotonic() > deadline:
                    break
                member = (yy % 3 == gy) & (xx % 3 == gx)
                best = per_group_texel(residual(slopes), gy, gx)
                cands = [("local", d) for d in locals_] + [("abs", g) for g in grid]
                chosen = slopes.copy()
                for kind, d in cands:
                    if deadline is not None and time.monotonic() > deadline:
                        break
                    trial = slopes.copy()
                    if kind == "local":
                        trial[member] = slopes[member] + np.array(d) * (
                            1.0 + np.sum(slopes[member] ** 2, axis=1, keepdims=True))
                    else:
                        trial[member] = d
                    e = per_group_texel(residual(trial), gy, gx)
                    better = member & (e < best)
                    best = np.where(better, e, best)
                    chosen[better] = trial[better]
                slopes = chosen
    params["normalmap.data"] = mi.TensorXf(rgb_channels(rgb_from_slopes(slopes), channels))
    params.update()
    return rgb_from_slopes(slopes)
