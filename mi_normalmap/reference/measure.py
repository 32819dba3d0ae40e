"""Measurements behind the chapter scenes' claims: noise-calibrated image agreement, shading
normals recovered from a BSDF, and the jump of those normals across mesh edges.

Judging a render against a reference (:func:`noise_ratio`)
-----------------------------------------------------------
With a point light and the ``direct`` integrator the only randomness of a Mitsuba render is
the sample position inside each pixel; the reference (:func:`mi_normalmap.reference.render`
with ``return_variance=True``) knows the radiance variance over each pixel's area, so the
expected squared error of a render with ``spp`` samples is ``variance / spp``. The ratio of
the measured relative RMSE to that prediction is ~1 for a render that differs from the
reference by noise alone, and far above 1 for a wrong frame or convention. The accepted band
is :data:`NOISE_RATIO`.

Comparing two renders of the same expected image (:func:`pair_noise_ratio`) works the same way
without a reference: the RMSE of their difference is compared with that of two independent
renders of one scene (different seeds), which measures the noise of a difference directly.

Shading normals from a BSDF (:func:`shading_normals`)
------------------------------------------------------
A normal-mapping BSDF around Mitsuba's ``diffuse`` (reflectance ``rho``), without a shadowing
term, evaluates to ``rho / pi * max(0, dot(n', wo))`` (times the same-side mask), where ``n'``
is its perturbed normal: linear in ``wo`` wherever it is positive. Evaluating it for
:data:`PROBE_DIRECTIONS` directions of the upper hemisphere and fitting that linear function
by least squares over the lit directions recovers ``n'`` exactly (photometric stereo on the
BSDF itself), whatever the plugin does internally. The fit's residual is checked: a BSDF that
is not of this form (a shadowing term, a glossy lobe) is refused rather than misread.

All directions and normals returned here are world-space numpy float64 arrays ``(N, 3)``.
Importing this module does no work. The image measures are numpy only; the BSDF and ray
probes need an active JIT variant (``llvm_*``, ``cuda_*``: they evaluate many points at once;
``RuntimeError`` in ``scalar_*``) and ``mi_normalmap.register()`` for our plugins.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._util import check_integer
from ..textures.encoding import angle_between

__all__ = [
    "NOISE_RATIO",
    "PROBE_DIRECTIONS",
    "Agreement",
    "noise_ratio",
    "pair_noise_ratio",
    "hemisphere_directions",
    "shading_normals",
    "surface_interactions",
    "EdgeSamples",
    "edge_samples",
    "edge_jumps",
    "angle_deg",
]

#: Directions per shading point used by :func:`shading_normals`.
PROBE_DIRECTIONS = 64

#: Largest relative residual of the linear fit of :func:`shading_normals` (float32 evals:
#: ~1e-6; a shadowing term or a glossy lobe leaves >= 1e-2).
_FIT_RESIDUAL = 1e-4


#: Accepted range of measured / predicted relative RMSE (:meth:`Agreement.agrees`). The
#: measured RMSE over >= 4096 pixels is precise to a few percent; the prediction uses the
#: k x k midpoint samples of the reference, whose variance estimate is slightly low for small
#: k: hence the asymmetric band.
NOISE_RATIO = (0.85, 1.25)


# ---------------------------------------------------------------------------------------
# Image agreement
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Agreement:
    """Measured vs predicted noise of an image comparison.

    Attributes:
        rel_rmse: measured relative RMSE over the compared pixels.
        predicted: the relative RMSE pure Monte Carlo noise would give.
        ratio: ``rel_rmse / predicted`` (~1: noise only).
        n_pixels: number of compared pixels.
    """

    rel_rmse: float
    predicted: float
    ratio: float
    n_pixels: int

    def agrees(self, band: tuple[float, float]) -> bool:
        """``band[0] <= ratio <= band[1]``."""
        return band[0] <= self.ratio <= band[1]


def _mask(mask, shape) -> np.ndarray:
    sel = np.ones(shape[:2], bool) if mask is None else np.asarray(mask)
    if sel.dtype != bool or sel.shape != tuple(shape[:2]):
        raise ValueError(f"mask must be a bool array of shape {tuple(shape[:2])}; got dtype "
                         f"{sel.dtype}, shape {sel.shape}")
    if not sel.any():
        raise ValueError("mask selects no pixels")
    return sel


def noise_ratio(image, reference, variance, spp: int, mask=None) -> Agreement:
    """How far ``image`` is from ``reference``, in units of its expected Monte Carlo noise.

    Args:
        image: (H, W, 3) the render (linear).
        reference: (H, W, 3) the converged image; variance: (H, W, 3) the radiance variance
            over each pixel's area (both from :func:`mi_normalmap.reference.render`).
        spp: samples per pixel of ``image``.
        mask: (H, W) bool, the pixels to compare (e.g. :func:`~mi_normalmap.reference.
            pixel_coverage`); default all.

    Raises:
        ValueError: shapes differ, an empty mask, a non-positive ``spp``, or a reference
            that is zero over the mask.
    """
    a = np.asarray(image, np.float64)
    b = np.asarray(reference, np.float64)
    v = np.asarray(variance, np.float64)
    if not (a.shape == b.shape == v.shape):
        raise ValueError(f"noise_ratio: image, reference and variance must have one shape; "
                         f"got {a.shape}, {b.shape}, {v.shape}")
    check_integer("noise_ratio", "spp", spp, low=1)
    sel = _mask(mask, a.shape)
    rms = math.sqrt(float(np.mean(b[sel] ** 2)))
    if rms == 0:
        raise ValueError("noise_ratio: the reference is zero over the mask")
    rel = math.sqrt(float(np.mean((a[sel] - b[sel]) ** 2))) / rms
    predicted = math.sqrt(float(np.mean(v[sel])) / spp) / rms
    return Agreement(rel, predicted, rel / predicted if predicted > 0 else math.inf,
                     int(sel.sum()))


def pair_noise_ratio(a, b, a_again, mask=None) -> Agreement:
    """How far two renders ``a``, ``b`` of (supposedly) one expected image are apart, in units
    of the noise of a difference, measured from ``a`` and ``a_again`` (the same scene as ``a``
    rendered with another seed).

    ``predicted`` is ``rmse(a - a_again) / rms(a)``, ``rel_rmse`` is ``rmse(a - b) / rms(a)``;
    ``b`` must be independent of ``a`` (another seed, or mirrored pixels). A ratio near 1 means
    ``a`` and ``b`` differ by noise alone.
    """
    a, b, c = (np.asarray(x, np.float64) for x in (a, b, a_again))
    if not (a.shape == b.shape == c.shape):
        raise ValueError(f"pair_noise_ratio: the images must have one shape; got {a.shape}, "
                         f"{b.shape}, {c.shape}")
    sel = _mask(mask, a.shape)
    rms = math.sqrt(float(np.mean(a[sel] ** 2)))
    if rms == 0:
        raise ValueError("pair_noise_ratio: image a is zero over the mask")
    rel = math.sqrt(float(np.mean((a[sel] - b[sel]) ** 2))) / rms
    predicted = math.sqrt(float(np.mean((a[sel] - c[sel]) ** 2))) / rms
    return Agreement(rel, predicted, rel / predicted if predicted > 0 else math.inf,
                     int(sel.sum()))


# ---------------------------------------------------------------------------------------
# Shading normals from a BSDF
# ---------------------------------------------------------------------------------------
def hemisphere_directions(count: int = PROBE_DIRECTIONS) -> np.ndarray:
    """(count, 3) unit vectors spread over the upper hemisphere (z > 0), a Fibonacci spiral
    in ``z`` from 0.99 down to 0.05 (uniform in solid angle, grazing directions left out)."""
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 3:
        raise ValueError(f"hemisphere_directions: count={count!r}; accepted: an integer >= 3")
    k = np.arange(count) + 0.5
    z = 0.99 - 0.94 * k / count
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


def _require_jit(func: str):
    """The ``mitsuba`` module, if the active variant vectorises (these probes need wide arrays)."""
    import drjit as dr
    import mitsuba as mi

    if mi.variant() is None or not dr.is_jit_v(mi.Float):
        raise RuntimeError(f"measure.{func}: needs a JIT variant (llvm_ad_rgb, cuda_ad_rgb); "
                           f"active: {mi.variant()}")
    return mi


def _frame_np(si) -> np.ndarray:
    """(N, 3, 3) world-space columns s, t, n of ``si.sh_frame``."""
    f = si.sh_frame
    return np.stack([np.array(f.s).T, np.array(f.t).T, np.array(f.n).T], -1)


def shading_normals(bsdf, si, *, directions: int = PROBE_DIRECTIONS):
    """The perturbed shading normal a diffuse-nested normal-mapping BSDF uses at each point.

    Args:
        bsdf: an ``mi.BSDF`` of the form described in the module docstring (a normal-mapping
            plugin around ``diffuse``, shadowing term off). The bare ``diffuse`` gives the
            unperturbed ``si.sh_frame.n``.
        si: ``mi.SurfaceInteraction3f`` of ``N`` points (``wi`` set), e.g. from
            :func:`surface_interactions`.
        directions: number of probe directions (``>= 3``).

    Returns:
        ``(normals, valid)``: (N, 3) unit world-space normals (NaN where not valid) and (N,)
        bool: fewer than 3 lit directions (the BSDF is black towards ``wi``, or the normal is
        below the horizon) make a point invalid.

    Raises:
        ValueError: the evaluations are not linear in ``wo`` (see the module docstring).
    """
    import drjit as dr

    mi = _require_jit("shading_normals")
    local = hemisphere_directions(directions)  # (K, 3)
    k = local.shape[0]
    n = dr.width(si)
    index = mi.UInt32(np.repeat(np.arange(n, dtype=np.uint32), k))
    wide = dr.gather(type(si), si, index)
    wo = mi.Vector3f(*np.tile(local, (n, 1)).T)
    value = np.array(bsdf.eval(mi.BSDFContext(), wide, wo)).T.reshape(n, k, -1).mean(-1)
    lit = value > 0
    a = np.einsum("nk,ki,kj->nij", lit.astype(np.float64), local, local)
    b = np.einsum("nk,ki->ni", value, local)
    valid = lit.sum(1) >= 3
    fit = np.full((n, 3), np.nan)
    if valid.any():
        fit[valid] = np.linalg.solve(a[valid], b[valid][..., None])[..., 0]
        predicted = np.einsum("ni,ki->nk", fit[valid], local)
        resid = np.abs(np.where(lit[valid], predicted - value[valid], 0.0)).max(1)
        scale = np.abs(value[valid]).max(1)
        worst = float((resid / scale).max())
        if worst > _FIT_RESIDUAL:
            raise ValueError(f"shading_normals: the BSDF's values are not linear in wo "
                             f"(relative residual {worst:.3g} > {_FIT_RESIDUAL}); accepted: a "
                             "normal-mapping BSDF around 'diffuse' with the shadowing term off")
    local_n = fit / np.linalg.norm(fit, axis=1, keepdims=True)
    world = np.einsum("nij,nj->ni", _frame_np(si), local_n)
    return world, valid


def surface_interactions(scene, points, towards, *, offset: float = 1e-3):
    """Surface interactions at ``points`` seen from the direction ``towards``.

    Casts rays from ``points + offset * towards`` (unit) along ``-towards`` (world space).

    Returns:
        ``(si, prim_index)``: the ``mi.SurfaceInteraction3f`` (``wi`` towards the ray's
        origin) and (N,) int64 primitive index of the hit (-1 for a miss).
    """
    mi = _require_jit("surface_interactions")
    p = np.asarray(points, np.float64)
    d = np.asarray(towards, np.float64)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    ray = mi.Ray3f(mi.Point3f(*(p + offset * d).T), mi.Vector3f(*(-d).T))
    si = scene.ray_intersect(ray)
    hit = np.array(si.is_valid())
    prim = np.where(hit, np.array(si.prim_index).astype(np.int64), -1)
    return si, prim


@dataclass(frozen=True)
class EdgeSamples:
    """Point pairs straddling the interior edges of a triangle mesh.

    Attributes:
        faces: (E, 2) the two faces sharing each edge.
        points: (E, 2, 3) a point inside each face, at distance ``eps`` (relative: a fraction
            of the way from the edge's midpoint to the face's third vertex).
        normals: (E, 2, 3) the faces' unit geometric normals.
    """

    faces: np.ndarray
    points: np.ndarray
    normals: np.ndarray


def edge_samples(positions, faces, eps: float = 1e-3) -> EdgeSamples:
    """:class:`EdgeSamples` for every edge shared by exactly two faces *by vertex index*.

    Edges whose faces do not share the vertices (UV seams, or wherever a mesh was split to
    give each side its own tangent frame) are left out: there the mesh is meant to be
    discontinuous.
    """
    if not (isinstance(eps, float) and 0 < eps < 0.5):
        raise ValueError(f"edge_samples: eps={eps!r}; accepted: a float in (0, 0.5)")
    pos = np.asarray(positions, np.float64)
    tri = np.asarray(faces, np.int64)
    corner = np.arange(3)
    a, b = tri[:, corner], tri[:, (corner + 1) % 3]                  # (F, 3) edge ends
    third = tri[:, (corner + 2) % 3]
    key = np.sort(np.stack([a, b], -1), -1).reshape(-1, 2)          # (3F, 2)
    face = np.repeat(np.arange(len(tri)), 3)
    third = third.reshape(-1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, face, third = key[order], face[order], third[order]
    same = np.all(key[1:] == key[:-1], axis=1)
    # keep runs of exactly two (manifold interior edges)
    start = np.flatnonzero(same & ~np.r_[False, same[:-1]] & ~np.r_[same[1:], False])
    pair_faces = np.stack([face[start], face[start + 1]], 1)
    mid = 0.5 * (pos[key[start, 0]] + pos[key[start, 1]])            # (E, 3)
    apex = np.stack([pos[third[start]], pos[third[start + 1]]], 1)   # (E, 2, 3)
    points = mid[:, None] + eps * (apex - mid[:, None])
    p0, p1, p2 = (pos[tri[pair_faces][..., i]] for i in range(3))
    normal = np.cross(p1 - p0, p2 - p0)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    return EdgeSamples(pair_faces, points, normal)


def angle_deg(a, b) -> np.ndarray:
    """Angle in degrees between (..., 3) vectors ``a`` and ``b``
    (:func:`mi_normalmap.textures.angle_between`, the atan2 form, accurate near 0)."""
    return np.degrees(angle_between(a, b))


def edge_jumps(scene, bsdf, samples: EdgeSamples) -> np.ndarray:
    """Angle (degrees) between the shading normals ``bsdf`` uses on the two sides of each edge.

    Args:
        scene: an ``mi.Scene`` holding the mesh (and nothing in front of it along the
            sample normals at distance 1e-3).
        bsdf: a probe BSDF (see :func:`shading_normals`) to evaluate at the hits.
        samples: from :func:`edge_samples` on the same mesh.

    Returns:
        (E,) float64 angles; NaN for an edge where a ray hit another face or the probe was
        not valid on either side.
    """
    pts = samples.points.reshape(-1, 3)
    nrm = samples.normals.reshape(-1, 3)
    si, prim = surface_interactions(scene, pts, nrm)
    normals, valid = shading_normals(bsdf, si)
    ok = (valid & (prim == samples.faces.reshape(-1))).reshape(-1, 2).all(1)
    n = normals.reshape(-1, 2, 3)
    return np.where(ok, angle_deg(n[:, 0], n[:, 1]), np.nan)
