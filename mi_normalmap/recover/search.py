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

def quadrature(n: int):
    """``n x n`` sub-pixel offsets (cell centres) in [0, 1)^2, row by row."""
    return [((i + 0.5) / n, (j + 0.5) / n) for j in range(n) for i in range(n)]


#: 2 x 2 sub-pixel quadrature: :func:`refine_with_neighbours`' default.
QUADRATURE = quadrature(2)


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


def _ring_grid(max_angle_deg, step_deg):
    """Slopes of normals on rings every ``step_deg`` of tilt up to ``max_angle_deg`` (the flat
    normal first)."""
    step = math.radians(step_deg)
    grid = [(0.0, 0.0)]
    for r in range(1, int(max_angle_deg // step_deg) + 1):
        count = max(6, int(round(2 * math.pi * math.sin(r * step) / step)))
        for i in range(count):
            phi = 2 * math.pi * (i + 0.5 * (r % 2)) / count
            t = math.tan(r * step)
            grid.append((t * math.cos(phi), t * math.sin(phi)))
    return np.array(grid)


def _owners(texel, valid, map_size, gy, gx):
    """For each pixel, the texel of group ``(gy, gx)`` (every third row and column) inside the
    3 x 3 texels around the pixel's own: the texel its residual is charged to."""
    h, w = map_size
    ty, tx = np.divmod(np.where(texel < h * w, texel, 0), w)
    oy = (gy - ty) % 3
    oy = np.where(oy == 2, -1, oy)
    ox = (gx - tx) % 3
    ox = np.where(ox == 2, -1, ox)
    return ((ty + oy) % h) * w + (tx + ox) % w


def refine_with_neighbours(problem, rgb, *, max_angle_deg: float = 60.0, step_deg: float = 20.0,
                           local_deg: float = 4.0, sweeps: int = 1, geometry=None,
                           deadline: float | None = None, batched: bool = True,
                           chunk: int = 8, samples: int = 2,
                           fraction: float | None = None) -> np.ndarray:
    """Coordinate search on the whole image model: texels in 9 interleaved groups (every
    third row and column), each group tried on candidate normals while all other texels keep
    their values; a texel takes the candidate that lowers the residual of the pixels around
    it (3 x 3). Pixels are rendered with a fixed 2 x 2 quadrature, so the pixel footprint,
    the bilinear texture filter and the neighbours' highlights are modelled, which the
    constant-map search of :func:`search_normals` cannot do.

    Candidates per texel: its current value, its current value tilted by ``local_deg`` in 8
    directions, and a global grid every ``step_deg`` up to ``max_angle_deg``; the first
    candidate with the lowest residual wins (the current value on a tie). Assumes the
    film and the map have about one pixel per texel (the 3 x 3 neighbourhood); elsewhere it
    is a heuristic. Stops (keeping what it found) once ``deadline`` (``time.monotonic()``) has
    passed.

    ``fraction``: per group, only that share of its texels, those whose pixels fit worst
    (squared residual over the squared target, summed over the texel's pixels), try the
    candidates (``None``: all of them); the others keep their value. ``samples``: the
    quadrature is ``samples x samples`` per pixel. ``chunk``: candidates per kernel.

    ``batched=True`` (the default) evaluates ``chunk`` candidates of a group in one kernel
    (:class:`_NeighbourModel`: hits and light terms once, the bitmap lookup done in the kernel
    with the filter and wrap mode the texture is probed to use, a box pixel); it falls back to
    one :func:`.multilight.render_lights` call per candidate (``batched=False``, any pixel
    filter) where the texture's lookup is not reproduced. The two choose the same candidates
    to float rounding on a box-filtered film (``tests/recover/test_search.py``).
    """
    import time

    import drjit as dr
    import mitsuba as mi

    from .multilight import render_lights
    from .maps import rgb_channels, rgb_from_slopes, slopes_from_rgb
    from .photometric import pixel_geometry

    geo = pixel_geometry(problem) if geometry is None else geometry
    h, w = problem.map_size
    n_tex = h * w
    width, height = problem.film_size
    params = problem.params
    channels = int(params["normalmap.data"].shape[2])
    k = len(problem.lights)
    texel = _texel_index(geo, geo.valid, (h, w))
    valid = geo.valid
    pattern = quadrature(samples)
    model = _neighbour_model(mi, dr, problem, geo, pattern) if batched else None

    target = problem.stacked_targets().reshape(height * width, 3 * k).astype(np.float64)

    def residual(slopes):
        params["normalmap.data"] = mi.TensorXf(rgb_channels(rgb_from_slopes(slopes), channels))
        params.update()
        with dr.suspend_grad():
            img = render_lights(problem.scene, problem.lights, spp=len(pattern),
                                bsdf=problem.bsdf, pattern=pattern)
        img = np.array(img, np.float64).reshape(height * width, 3 * k)
        return np.where(valid, np.sum((img - target) ** 2, axis=1), 0.0)

    energy = np.where(valid, np.sum(target ** 2, axis=1), 0.0)

    def charge(err, owner):
        acc = np.zeros(n_tex)
        np.add.at(acc, owner[valid], err[valid])
        return acc

    slopes = slopes_from_rgb(rgb).astype(np.float64).reshape(n_tex, 2)
    grid = _ring_grid(max_angle_deg, step_deg)
    local = math.tan(math.radians(local_deg))
    locals_ = np.array([(local * math.cos(a), local * math.sin(a))
                        for a in np.linspace(0, 2 * math.pi, 8, endpoint=False)])
    yy, xx = np.mgrid[0:h, 0:w]
    yy, xx = yy.ravel(), xx.ravel()
    out_of_time = False
    for _ in range(sweeps):
        for gy in range(3):
            for gx in range(3):
                if out_of_time or (deadline is not None and time.monotonic() > deadline):
                    out_of_time = True
                    break
                member = (yy % 3 == gy) & (xx % 3 == gx)
                owner = _owners(texel, valid, (h, w), gy, gx)
                # candidate maps (M, n_tex, 2): the current one, local tilts, the grid
                scale = 1.0 + np.sum(slopes ** 2, axis=1, keepdims=True)
                cands = [slopes] + [slopes + d * scale for d in locals_] \
                    + [np.broadcast_to(g, slopes.shape) for g in grid]
                cur = rgb_from_slopes(slopes)
                if model is not None:
                    with dr.suspend_grad():
                        e0 = model.errors(cur, cur[None], member, 1, owner[model.pixels])[0]
                else:
                    e0 = charge(residual(slopes.reshape(h, w, 2)), owner)
                active = member
                if fraction is not None:
                    rel = e0 / np.maximum(charge(energy, owner), 1e-12)
                    active = member & (rel >= np.quantile(rel[member], 1.0 - fraction))
                errs = [e0]
                if model is not None:
                    sel = np.flatnonzero(active[owner[model.pixels]])
                    for start in range(1, len(cands), chunk):
                        if deadline is not None and time.monotonic() > deadline:
                            out_of_time = True
                            break
                        block = cands[start:start + chunk]
                        block = block + [slopes] * (chunk - len(block))   # one kernel shape
                        cand_rgb = rgb_from_slopes(np.stack(block))
                        with dr.suspend_grad():
                            e = model.errors(cur, cand_rgb, active, chunk,
                                             owner[model.pixels], sel)
                        errs.extend(e[:min(chunk, len(cands) - start)])
                else:
                    for c in cands[1:]:
                        if deadline is not None and time.monotonic() > deadline:
                            out_of_time = True
                            break
                        trial = np.where(active[:, None], c, slopes)
                        errs.append(charge(residual(trial.reshape(h, w, 2)), owner))
                errs = np.stack(errs)
                choice = np.argmin(errs, axis=0)
                take = active & (choice > 0)
                picked = np.stack(cands[:len(errs)])[choice, np.arange(n_tex)] \
                    if take.any() else slopes
                slopes = np.where(take[:, None], picked, slopes)
    slopes = slopes.reshape(h, w, 2)
    params["normalmap.data"] = mi.TensorXf(rgb_channels(rgb_from_slopes(slopes), channels))
    params.update()
    return rgb_from_slopes(slopes)


def _neighbour_model(mi, dr, problem, geo, pattern):
    """A :class:`_NeighbourModel` of ``problem``, or ``None`` where the film's filter is not a
    box or the map texture's lookup is not one :func:`_lookup_table` reproduces."""
    scene = problem.scene
    sensor = scene.sensors()[0]
    film = sensor.film()
    if not film.rfilter().is_box_filter() or film.sample_border() \
            or sensor.needs_aperture_sample():
        return None
    width, height = problem.film_size
    pixels = np.flatnonzero(geo.valid)
    n_pix = len(pixels)
    ys, xs = np.divmod(pixels, width)
    to_uv = np.array(problem.params["normalmap.to_uv"].matrix, dtype=np.float64).reshape(3, 3) \
        if "normalmap.to_uv" in problem.params else np.eye(3)
    with dr.suspend_grad():
        fx = np.concatenate([(xs + qx) / width for qx, _ in pattern])
        fy = np.concatenate([(ys + qy) / height for _, qy in pattern])
        film_uv = mi.Point2f(fx.astype(np.float32), fy.astype(np.float32))
        ray, weight = sensor.sample_ray(sensor.shutter_open(), 0.0, film_uv, mi.Point2f(0.5))
        si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True)
        valid = si.is_valid()
        weight = dr.select(valid, mi.Float(weight.x) if hasattr(weight, "x") else weight, 0.0)
        terms = []
        for q in range(len(pattern)):
            sl = dr.arange(mi.UInt32, n_pix) + q * n_pix
            si_q = dr.gather(type(si), si, sl)
            ok = dr.gather(mi.Bool, valid, sl)
            row = []
            for light in problem.lights:
                xl = mi.Point3f(*[float(c) for c in light.position])
                d = xl - si_q.p
                dist2 = dr.squared_norm(d)
                safe = dr.select(dist2 > 0, dist2, 1.0)
                vis = ok & ~scene.ray_test(si_q.spawn_ray_to(xl), ok)
                row.append((si_q.to_local(d * dr.rsqrt(safe)), dr.rcp(safe), vis,
                            mi.Color3f(*[float(c) for c in light.intensity])))
                dr.eval(row[-1][:3])
            terms.append(row)
        dr.eval(si, weight)
        uv = np.array(si.uv, np.float64).T
    tex_uv = (np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ to_uv.T)[:, :2]
    mode = _match_lookup(mi, dr, problem, uv, tex_uv)
    if mode is None:
        return None
    return _NeighbourModel(mi, dr, problem, geo, mode, uv, si, weight, terms, pixels, tex_uv)


# ---------------------------------------------------------------------------------------
# batched neighbour-aware refinement
# ---------------------------------------------------------------------------------------
_LOOKUPS = [("bilinear", "repeat"), ("bilinear", "clamp"), ("nearest", "repeat"),
            ("nearest", "clamp")]


def _wrap(i, n, mode):
    return i % n if mode == "repeat" else np.clip(i, 0, n - 1)


def _lookup_table(uv, size, mode):
    """Texel indices ``(S, 4)`` and weights ``(S, 4)`` of a bitmap lookup at ``uv`` (``(S, 2)``,
    after ``to_uv``): Mitsuba's ``bitmap`` (row 0 at ``v = 0``), ``mode = (filter, wrap)``."""
    h, w = size
    filt, wrap = mode
    if filt == "nearest":
        x = _wrap(np.floor(uv[:, 0] * w).astype(np.int64), w, wrap)
        y = _wrap(np.floor(uv[:, 1] * h).astype(np.int64), h, wrap)
        idx = np.repeat((y * w + x)[:, None], 4, axis=1)
        wts = np.zeros(idx.shape)
        wts[:, 0] = 1.0
        return idx, wts
    px, py = uv[:, 0] * w - 0.5, uv[:, 1] * h - 0.5
    x0, y0 = np.floor(px), np.floor(py)
    fx, fy = px - x0, py - y0
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    xs = [_wrap(x0, w, wrap), _wrap(x0 + 1, w, wrap)]
    ys = [_wrap(y0, h, wrap), _wrap(y0 + 1, h, wrap)]
    idx = np.stack([ys[b] * w + xs[a] for b in range(2) for a in range(2)], axis=1)
    wts = np.stack([(fy if b else 1 - fy) * (fx if a else 1 - fx)
                    for b in range(2) for a in range(2)], axis=1)
    return idx, wts


def _match_lookup(mi, dr, problem, si_uv, tex_uv):
    """The ``(filter, wrap)`` that reproduces the map texture's own evaluation at the sample
    points (probed with a temporary random map), or ``None`` (then the caller falls back)."""
    params = problem.params
    key = "normalmap.data"
    original = params[key]
    shape = tuple(int(s) for s in original.shape)
    rng = np.random.default_rng(1)
    pattern = rng.uniform(0.0, 1.0, shape).astype(np.float32)
    picks = np.linspace(0, len(si_uv) - 1, min(len(si_uv), 4096)).astype(np.int64)
    try:
        params[key] = mi.TensorXf(pattern)
        params.update()
        si = dr.zeros(mi.SurfaceInteraction3f, len(picks))
        si.uv = mi.Point2f(si_uv[picks].T.astype(np.float32).copy())
        got = np.array(problem.bsdf.m_normalmap.eval(si)).reshape(3, -1).T
    finally:
        params[key] = original
        params.update()
    flat = pattern.reshape(-1, shape[2])[:, :3].astype(np.float64)
    for mode in _LOOKUPS:
        idx, wts = _lookup_table(tex_uv[picks], problem.map_size, mode)
        want = np.einsum("sc,scd->sd", wts, flat[idx])
        if np.allclose(got, want, atol=2e-4):
            return mode
    return None


class _NeighbourModel:
    """The image model of :func:`refine_with_neighbours` for all candidates of a texel group
    in one kernel: fixed ``QUADRATURE`` samples per pixel (hits, light terms and the sensor's
    weight computed once), each sample's texel value interpolated in-kernel from the 4 texels
    of its bitmap lookup (each the group's candidate where the texel is a group member, else
    the current map), the BSDF through ``eval_texel``; a box pixel (the mean of its samples).
    """

    def __init__(self, mi, dr, problem, geo, mode, sample_uv, si, weight, terms, pixels,
                 tex_uv):
        self.mi, self.dr, self.problem = mi, dr, problem
        h, w = problem.map_size
        self.n_tex = h * w
        self.pixels = pixels
        n_pix = len(pixels)
        self.n_pix = n_pix
        self.si, self.weight = si, weight
        self.nq = len(terms)
        idx, wts = _lookup_table(tex_uv, (h, w), mode)
        self.idx = [mi.UInt32(idx[:, c].astype(np.uint32)) for c in range(4)]
        self.wts = [mi.Float(wts[:, c].astype(np.float32)) for c in range(4)]
        k = len(problem.lights)
        width, height = problem.film_size
        tgt = problem.stacked_targets().reshape(height * width, k, 3)[pixels].reshape(-1, 3)
        self.target = mi.Color3f(np.ascontiguousarray(tgt.T, np.float32))
        # light terms flattened to index (q * n_pix + p) * k + i
        lane = dr.arange(mi.UInt32, len(terms) * n_pix * k)
        li = lane % k
        ls = lane // k
        lq = ls // n_pix
        lp = ls - lq * n_pix
        wo = dr.zeros(mi.Vector3f, dr.width(lane))
        invd2 = dr.zeros(mi.Float, dr.width(lane))
        vis = dr.zeros(mi.Bool, dr.width(lane))
        for qq, row in enumerate(terms):
            for ii, (w_, d_, v_, _) in enumerate(row):
                m = (lq == qq) & (li == ii)
                wo = dr.select(m, dr.gather(mi.Vector3f, w_, lp), wo)
                invd2 = dr.select(m, dr.gather(mi.Float, d_, lp), invd2)
                vis = dr.select(m, dr.gather(mi.Bool, v_, lp), vis)
        dr.eval(wo, invd2, vis)
        self.wo, self.invd2, self.vis = wo, invd2, vis
        self.inten = mi.Color3f(np.array([[float(c) for c in l.intensity]
                                          for l in problem.lights], np.float32).T.copy())

    def errors(self, current_rgb, cand_rgb, member, count, owner, sel=None):
        """``(count, n_tex)`` summed squared residual of the pixels each group texel owns,
        one row per candidate map; ``cand_rgb``: ``(count, n_tex, 3)``, ``member``: (n_tex,)
        bool, ``owner``: (n_pix,) the group texel each pixel's residual goes to; ``sel``: the
        pixels (indices into ``self.pixels``) to evaluate (default: all)."""
        mi, dr = self.mi, self.dr
        n_tex = self.n_tex
        n_all = self.n_pix
        sel = np.arange(n_all) if sel is None else np.asarray(sel)
        n_pix = len(sel)
        nq = self.nq
        ctx = mi.BSDFContext()
        cur = mi.Color3f(np.ascontiguousarray(current_rgb.reshape(-1, 3).T, np.float32))
        cand = mi.Color3f(np.ascontiguousarray(cand_rgb.reshape(-1, 3).T, np.float32))
        is_member = mi.Bool(member.astype(bool))
        k = len(self.problem.lights)
        # one lane per (candidate j, pixel p, sample q, light i): a single BSDF evaluation
        # in the kernel (small to compile), summed into (j, p, i) by a scatter
        lanes = dr.arange(mi.UInt32, n_pix * nq * k * count)
        i = lanes % k
        rest = lanes // k
        q = rest % nq
        rest = rest // nq
        pl = rest % n_pix
        j = rest // n_pix
        p = dr.gather(mi.UInt32, mi.UInt32(sel.astype(np.uint32)), pl)
        s = q * n_all + p
        rgb = mi.Color3f(0.0)
        for c in range(4):
            t = dr.gather(mi.UInt32, self.idx[c], s)
            mine = dr.gather(mi.Bool, is_member, t)
            v = dr.select(mine, dr.gather(mi.Color3f, cand, j * n_tex + t),
                          dr.gather(mi.Color3f, cur, t))
            rgb += dr.gather(mi.Float, self.wts[c], s) * v
        si = dr.gather(type(self.si), self.si, s)
        term = s * k + i
        vis = dr.gather(mi.Bool, self.vis, term)
        f = self.problem.bsdf.eval_texel(ctx, si, dr.gather(mi.Vector3f, self.wo, term), rgb,
                                         vis)
        val = dr.select(vis, f * dr.gather(mi.Color3f, self.inten, i)
                        * (dr.gather(mi.Float, self.invd2, term)
                           * dr.gather(mi.Float, self.weight, s) * (1.0 / nq)), 0.0)
        buf = dr.zeros(mi.Color3f, count * n_pix * k)
        dr.scatter_reduce(dr.ReduceOp.Add, buf, val, (j * n_pix + pl) * k + i)
        cell = dr.arange(mi.UInt32, count * n_pix * k)
        ci = cell % k
        cp = (cell // k) % n_pix
        cj = cell // (k * n_pix)
        cpix = dr.gather(mi.UInt32, mi.UInt32(sel.astype(np.uint32)), cp)
        r = buf - dr.gather(mi.Color3f, self.target, cpix * k + ci)
        err = dr.square(r.x) + dr.square(r.y) + dr.square(r.z)
        acc = dr.zeros(mi.Float, count * n_tex)
        own = mi.UInt32(owner.astype(np.uint32))
        dr.scatter_reduce(dr.ReduceOp.Add, acc, err, cj * n_tex + dr.gather(mi.UInt32, own, cpix))
        return np.array(acc, np.float64).reshape(count, n_tex)
