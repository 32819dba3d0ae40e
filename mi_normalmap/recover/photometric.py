"""Photometric stereo in texture space: the baseline and the optimiser's starting point.

Per pixel, a Lambertian surface lit by near point lights gives (radiance, grey)::

    b_k = g . a_k,   a_k = E_k V_k l_k / d_k^2,   g = (kd / pi) n

with ``l_k`` the unit direction from the pixel's surface point ``p`` to light ``k``, ``d_k``
its distance, ``E_k`` the light's (grey: channel mean) intensity and ``V_k`` its visibility.
Three or more lit measurements determine ``g`` by least squares; ``n = g / |g|`` is the
world-space normal, ``pi |g|`` the (grey) albedo.

:func:`photometric_stereo` then needs the geometry to be right: ``p``, ``V_k``, the shading
frame and the UV frame are those of the scene itself (a ray through each pixel's centre,
intersected with Mitsuba; the UV frame is the ``tangentnormalmap`` plugin's own, per-vertex
MikkTSpace tangents included), so curved meshes and perspective cameras are handled. The
world normal goes to the plugin's tangent space (the inverse of its decode: UV frame,
handedness, texture mirroring, green convention, strength), and pixels are averaged into the
texel their ``uv`` falls in (through the texture's ``to_uv``). Texels no pixel sees are filled
from their neighbours (flat where nothing is known).

The robust variant (``robust=True``) drops, per pixel, measurements that a Lambertian model
cannot explain: shadowed (``V_k = 0`` or ``b_k`` below ``shadow`` times the pixel's largest
value) and, one at a time while more than 3 remain, the largest
positive residual above ``highlight`` times its prediction is fixed by dropping the one
measurement whose removal leaves the best fit (leave-one-out; a highlight only adds light). It is a heuristic (no specular model): see ``docs/recovery.md`` for where it fails.
"""
from __future__ import annotations

import numpy as np

__all__ = ["PixelGeometry", "pixel_geometry", "solve_lambertian", "world_to_texel_rgb",
           "splat_to_texels", "photometric_stereo"]


class PixelGeometry:
    """Per-pixel geometry at the pixel centres (row-major, ``N = H * W``), numpy float64.

    Attributes:
        valid: (N,) bool, the ray hits the surface.
        p: (N, 3) world positions; uv: (N, 2) the surface's uv (before ``to_uv``).
        light_a: (K, N, 3) ``a_k`` without ``E_k`` (``V_k l_k / d_k^2``).
        rgb_of: callable world normals (N, 3) -> texel RGB (N, 3) in the map's encoding.
    """


def pixel_geometry(problem) -> PixelGeometry:
    """Intersect a ray through every pixel centre; frames, visibility and light directions."""
    import drjit as dr
    import mitsuba as mi

    scene, bsdf = problem.scene, problem.bsdf
    width, height = problem.film_size
    sensor = scene.sensors()[0]
    with dr.suspend_grad():
        idx = dr.arange(mi.UInt32, width * height)
        y = idx // width
        x = idx - y * width
        uv = mi.Point2f((mi.Float(x) + 0.5) / width, (mi.Float(y) + 0.5) / height)
        ray, _ = sensor.sample_ray(sensor.shutter_open(), 0.0, uv, mi.Point2f(0.5))
        si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True)
        valid = si.is_valid() & (si.shape == mi.ShapePtr(problem.shape))
        a = []
        for light in problem.lights:
            xl = mi.Point3f(*[float(c) for c in light.position])
            d = xl - si.p
            dist2 = dr.squared_norm(d)
            visible = valid & ~scene.ray_test(si.spawn_ray_to(xl), valid)
            a.append(dr.select(visible, d * dr.rsqrt(dist2) / dist2, 0.0))
        w, tangent = bsdf.uv_frame(si, valid)
        if tangent is None:
            c, s = mi.Float(1.0), mi.Float(0.0)
        else:
            c, s = tangent
        frame = si.sh_frame
        strength = float(bsdf.m_strength.x[0]) if dr.is_jit_v(mi.Float) else float(bsdf.m_strength.x)
        sign_u, sign_b = bsdf.texel_axis_signs
        dr.eval(si, a, w, c, s)

    geo = PixelGeometry()
    geo.valid = np.array(valid, dtype=bool)
    geo.p = np.array(si.p, dtype=np.float64).T if np.array(si.p).shape[0] == 3 else np.array(si.p)
    geo.uv = np.array(si.uv, dtype=np.float64).T
    geo.light_a = np.stack([np.array(v, dtype=np.float64).T for v in a])
    fs, ft, fn = (np.array(v, dtype=np.float64).T for v in (frame.s, frame.t, frame.n))
    w_np, c_np, s_np = (np.array(v, dtype=np.float64) for v in (w, c, s))
    c_np = np.broadcast_to(c_np, geo.valid.shape)
    s_np = np.broadcast_to(s_np, geo.valid.shape)

    def rgb_of(n_world: np.ndarray) -> np.ndarray:
        """World normals (N, 3) -> raw texel RGB (N, 3): the inverse of the plugin's decode
        (:func:`mi_normalmap.perturb.texel_to_local`)."""
        nx = np.sum(n_world * fs, axis=1)
        ny = np.sum(n_world * ft, axis=1)
        nz = np.sum(n_world * fn, axis=1)
        x_t = nx * c_np + ny * s_np                        # along T
        y_b = w_np * (-nx * s_np + ny * c_np)              # along B (w cross(N, T))
        xm, ym = x_t * sign_u, y_b * sign_b                # map space (mirroring, green)
        if strength != 0.0:
            xm, ym = xm / strength, ym / strength
        n = np.stack([xm, ym, nz], axis=1)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        return n * 0.5 + 0.5

    geo.rgb_of = rgb_of
    to_uv = np.array(problem.params["normalmap.to_uv"].matrix, dtype=np.float64).reshape(3, 3) \
        if "normalmap.to_uv" in problem.params else np.eye(3)
    uvh = np.concatenate([geo.uv, np.ones((geo.uv.shape[0], 1))], axis=1) @ to_uv.T
    geo.tex_uv = uvh[:, :2]
    return geo


def solve_lambertian(b: np.ndarray, a: np.ndarray, *, robust: bool = False,
                     shadow: float = 0.02, highlight: float = 0.15):
    """Per-pixel weighted least squares for ``g`` in ``b_k = g . a_k``.

    Args:
        b: (K, N) grey measurements. a: (K, N, 3) light vectors (``E_k`` included; zero where
            the light is not visible).
        robust: drop shadows and highlights (see the module docstring).
        shadow, highlight: the robust variant's thresholds (fractions).

    Returns:
        ``(g (N, 3), ok (N,) bool)``: ``ok`` where 3 or more measurements were used and the
        system is well conditioned.
    """
    k, n = b.shape
    weights = (np.linalg.norm(a, axis=2) > 0).astype(np.float64)       # visible
    if robust:
        weights *= b > shadow * np.max(b, axis=0, keepdims=True)

    def solve(wts):
        m = np.einsum("kn,kni,knj->nij", wts, a, a)
        r = np.einsum("kn,kn,kni->ni", wts, b, a)
        scale = np.trace(m, axis1=1, axis2=2)[:, None, None]
        m = m + 1e-9 * np.maximum(scale, 1e-30) * np.eye(3)
        g = np.linalg.solve(m, r[..., None])[..., 0]
        cond_ok = np.linalg.cond(m) < 1e6
        return g, cond_ok & (wts.sum(axis=0) >= 3)

    g, ok = solve(weights)
    if robust:
        cols = np.arange(n)

        def misfit(wts, g_):
            pred = np.einsum("kni,ni->kn", a, g_)
            rel = (b - pred) / np.maximum(np.abs(pred), 1e-12)
            return np.where(wts > 0, rel, -np.inf).max(axis=0), \
                np.sqrt(np.sum(wts * (b - pred) ** 2, axis=0) / np.maximum(wts.sum(0), 1))

        for _ in range(k - 3):
            worst_rel, _ = misfit(weights, g)
            todo = (worst_rel > highlight) & (weights.sum(axis=0) > 3)
            if not todo.any():
                break
            # leave-one-out: drop the measurement whose removal leaves the best fit
            best_rms = np.full(n, np.inf)
            best_k = np.zeros(n, np.int64)
            best_g = g.copy()
            for j in range(k):
                w_j = weights.copy()
                w_j[j] = 0.0
                g_j, _ = solve(w_j)
                _, rms = misfit(w_j, g_j)
                better = todo & (weights[j] > 0) & (rms < best_rms)
                best_rms = np.where(better, rms, best_rms)
                best_k = np.where(better, j, best_k)
                best_g = np.where(better[:, None], g_j, best_g)
            sel = todo & np.isfinite(best_rms)
            weights[best_k[sel], cols[sel]] = 0.0
            g = np.where(sel[:, None], best_g, g)
            ok = ok & ((weights.sum(axis=0) >= 3) | ~sel)
    return g, ok


def splat_to_texels(rgb: np.ndarray, tex_uv: np.ndarray, ok: np.ndarray,
                    map_size: tuple[int, int]) -> np.ndarray:
    """Average per-pixel texel RGB into the map (nearest texel of each pixel's ``uv``,
    repeating), fill unseen texels from their neighbours; ``(H, W, 3)`` float32."""
    h, w = map_size
    n = rgb * 2.0 - 1.0
    tx = np.floor(tex_uv[:, 0] * w).astype(np.int64) % w
    ty = np.floor(tex_uv[:, 1] * h).astype(np.int64) % h
    acc = np.zeros((h * w, 3))
    cnt = np.zeros(h * w)
    sel = ok & np.all(np.isfinite(n), axis=1)
    np.add.at(acc, ty[sel] * w + tx[sel], n[sel])
    np.add.at(cnt, ty[sel] * w + tx[sel], 1.0)
    acc = acc.reshape(h, w, 3)
    known = cnt.reshape(h, w) > 0
    if not known.any():
        out = np.zeros((h, w, 3))
        out[..., 2] = 1.0
        return (out * 0.5 + 0.5).astype(np.float32)
    for _ in range(max(h, w)):                      # diffuse into the unknown texels
        if known.all():
            break
        s = np.zeros_like(acc)
        c = np.zeros((h, w))
        for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            s += np.roll(np.where(known[..., None], acc, 0), (dy, dx), axis=(0, 1))
            c += np.roll(known, (dy, dx), axis=(0, 1))
        new = ~known & (c > 0)
        acc[new] = s[new]
        known = known | new
    norm = np.linalg.norm(acc, axis=2, keepdims=True)
    out = np.where(norm > 0, acc / np.maximum(norm, 1e-12), np.array([0.0, 0.0, 1.0]))
    return (out * 0.5 + 0.5).astype(np.float32)


def world_to_texel_rgb(geo: PixelGeometry, n_world: np.ndarray) -> np.ndarray:
    """World normals per pixel -> texel RGB per pixel (see :func:`pixel_geometry`)."""
    return geo.rgb_of(n_world)


def photometric_stereo(problem, *, robust: bool = False, geometry: PixelGeometry | None = None,
                       shadow: float = 0.02, highlight: float = 0.15):
    """Lambertian photometric stereo with near point lights, in the map's texture space.

    Args:
        problem: a :class:`~mi_normalmap.recover.problem.Problem`.
        robust: reject shadows and highlights (module docstring).
        geometry: a precomputed :func:`pixel_geometry` (else computed here).

    Returns:
        ``(rgb, albedo)``: the normal map ``(H, W, 3)`` float32 raw RGB in the scene's
        convention (texel space of the problem's map) and the per-pixel grey albedo
        ``(H_film, W_film)`` (``pi |g|``; 0 where unsolved).
    """
    geo = pixel_geometry(problem) if geometry is None else geometry
    targets = problem.targets                                  # (K, H, W, 3)
    k = targets.shape[0]
    b = targets.reshape(k, -1, 3).mean(axis=2).astype(np.float64)
    e = np.array([np.mean(l.intensity) for l in problem.lights])
    a = geo.light_a * e[:, None, None]
    g, ok = solve_lambertian(b, a, robust=robust, shadow=shadow, highlight=highlight)
    ok &= geo.valid
    norm = np.linalg.norm(g, axis=1)
    ok &= norm > 0
    n_world = g / np.maximum(norm, 1e-30)[:, None]
    rgb_pix = geo.rgb_of(n_world)
    rgb = splat_to_texels(rgb_pix, geo.tex_uv, ok, problem.map_size)
    width, height = problem.film_size
    albedo = np.where(ok, np.pi * norm, 0.0).reshape(height, width)
    return rgb, albedo
