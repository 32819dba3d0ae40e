"""Analytic (numpy) references for what Mitsuba renders with our plugins.

All arrays are float64 numpy unless stated; vectors are in the last axis. Nothing here imports
Mitsuba: the module restates, in float64, what Mitsuba 3.9.1 computes in float32, so that a
render can be checked against it (see ``tests/reference/test_scene.py``).

The Blinn-Phong BSDF
--------------------
In the *local shading frame* (z = shading normal), for unit directions ``wi`` (towards the
viewer) and ``wo`` (towards the light)::

    h = normalize(wi + wo)
    f(wi, wo) = kd / pi + ks * (p + 8) / (8 pi) * max(0, cos_theta(h)) ** p

and ``f = 0`` unless ``cos_theta(wi) > 0`` and ``cos_theta(wo) > 0``. Mitsuba's
``BSDF.eval`` returns ``f * cos_theta(wo)``; so does :func:`blinnphong_eval`.

The demo scene (:class:`QuadScene`)
-----------------------------------
One ``rectangle``, one ``point`` emitter, a ``perspective`` or ``orthographic`` sensor and the
``direct`` integrator; :func:`render` computes the image Mitsuba's ``hdrfilm`` (box filter)
converges to. What it reproduces, and where Mitsuba defines it:

* **Camera rays** (``perspective.cpp``, ``orthographic.cpp``): a film position ``(x, y)`` in
  ``[0, 1]^2`` (x to the right, y **down**, ``(0, 0)`` the top-left corner of the image) maps to
  camera space as ``((1 - 2x) tan(fov/2), (1 - 2y) tan(fov/2) / aspect, 1)`` (perspective,
  ``fov`` horizontal, ``aspect = width / height``; camera space is Mitsuba's look-at frame
  ``(left, up, forward)``) or ``(1 - 2x, (1 - 2y) / aspect, near_clip)`` (orthographic, scaled by
  ``to_world``). Rays start on the near plane and end on the far plane.
* **Pixel integration**: pixel ``(i, j)`` (column, row) averages the radiance over film
  positions ``((i + a) / width, (j + b) / height)``, ``(a, b)`` uniform in ``[0, 1)^2``: what a
  ``box`` reconstruction filter of radius 0.5 accumulates. :func:`render` integrates it by
  stratified supersampling (``k x k`` cell centres per pixel).
* **The quad** (``rectangle.cpp``): ``to_world`` maps the local square ``[-1, 1]^2 x {0}`` to
  world space; ``uv = ((x + 1) / 2, (y + 1) / 2)`` from the local hit ``(x, y)``;
  ``dp_du = to_world (2, 0, 0)``; the normal is ``normalize(to_world^-T (0, 0, 1))``. The
  shading frame is ``si.sh_frame``: ``n`` that normal, ``s = normalize(dp_du - n dot(n, dp_du))``,
  ``t = cross(n, s)`` (right-handed whatever the UV orientation).
* **Textures** (``bitmap``, :class:`ImageTexture`): ``v = 0`` is the **top** row of the image
  (no flip), texel ``(r, c)`` has its centre at ``uv = ((c + 0.5) / W, (r + 0.5) / H)``;
  ``"bilinear"`` interpolates between the four nearest centres, ``"nearest"`` takes the texel
  containing ``uv``; ``"repeat"``, ``"mirror"`` and ``"clamp"`` resolve texel indices outside
  the image. An 8-bit file read with ``raw=False`` is decoded sRGB -> linear per texel, *before*
  filtering (:func:`mi_normalmap.images.srgb_decode`, :func:`load_texture`).
* **Normal map** (``normalmap``, :class:`NormalMap`): ``n = 2 * texel - 1`` relative to
  ``si.sh_frame`` (tangent space: ``+x = s``, ``+y = t``, ``+z = n``; on a rectangle ``+y`` points
  towards ``+v``, i.e. image *down*, so a DirectX-convention map reads right). With
  ``flip_invalid_normals``: if ``cos_theta(wi) * dot(wi, n) <= 0`` then ``n = (-nx, -ny, nz)``.
  The perturbed frame is ``n' = normalize(n)``, ``s' = normalize((1, 0, 0) - n' n'_x)``,
  ``t' = cross(n', s')``; the nested BSDF sees ``wi``, ``wo`` in that frame, and the result is
  zero unless ``cos_theta(wo) * cos_theta(wo') > 0``. With ``use_shadowing_function`` it is
  multiplied by Estevez et al.'s terminator term
  ``G = 2 / (1 + sqrt(1 + a2 tan^2(theta_wo)))``, ``a2 = min(0.125 tan^2(theta_n'), 1)``, both
  angles measured from the unperturbed normal. Degenerate texels behave as in Mitsuba: a zero
  vector gives black, and ``n' = (+-1, 0, 0)`` leaves ``s'``/``t'`` undefined (NaN).
* **Light** (``point``): radiance ``intensity / distance^2`` from the light's position;
  nothing can shadow it (the quad is the only shape and cannot occlude itself).

Two formulations of the normal-mapped shading (LearnOpenGL, "Normal Mapping"), selected with
``formulation=`` in :func:`shade` / :func:`render`; they agree to float64 rounding:

* ``"world"``: the TBN matrix ``[s t n]`` (columns, world space) takes the sampled normal to
  world space; the flip, the perturbed frame and all dot products are formed in world space.
* ``"tangent"``: its inverse, the transpose ``TBN^T``, takes the view and light directions to
  tangent space, where the sampled normal is used as it is.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._util import check_integer
from ._checks import _affine, _choice, _vector
from .bsdf import BlinnPhong, FORMULATIONS, Lambertian, Material, NormalMap, _dot, bsdf_eval
from .cameras import Camera, OrthographicCamera, PerspectiveCamera


@dataclass(frozen=True, eq=False)
class PointLight:
    """Mitsuba's ``point`` emitter.

    Attributes:
        position: (3,) world-space position.
        intensity: (3,) linear RGB radiant intensity (W/sr); a float is grey.
    """

    position: np.ndarray
    intensity: np.ndarray = 1.0

    def __post_init__(self):
        object.__setattr__(self, "position", _vector("PointLight", "position", self.position))
        object.__setattr__(self, "intensity", _vector("PointLight", "intensity",
                                                      self.intensity, nonnegative=True))


@dataclass(frozen=True, eq=False)
class QuadScene:
    """The demo scene: one rectangle, one point light, one camera.

    Attributes:
        to_world: (4, 4) the rectangle's ``to_world`` (local [-1, 1]^2 in the xy plane,
            normal +z).
        camera: :class:`PerspectiveCamera` or :class:`OrthographicCamera`.
        light: :class:`PointLight`.
        material: :class:`BlinnPhong` or :class:`Lambertian`.
        normal_map: :class:`NormalMap` wrapping the material, or ``None``.
    """

    to_world: np.ndarray
    camera: Camera
    light: PointLight
    material: Material
    normal_map: NormalMap | None = None

    def __post_init__(self):
        object.__setattr__(self, "to_world", _affine("QuadScene", "to_world", self.to_world))
        for name, kinds in (("camera", (PerspectiveCamera, OrthographicCamera)),
                            ("light", (PointLight,)), ("material", (BlinnPhong, Lambertian)),
                            ("normal_map", (NormalMap, type(None)))):
            value = getattr(self, name)
            if not isinstance(value, kinds):
                raise TypeError(f"QuadScene: {name} must be one of "
                                f"{', '.join(k.__name__ for k in kinds)}, "
                                f"got {type(value).__name__}")


# ---------------------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------------------
def quad_frame(to_world) -> np.ndarray:
    """The rectangle's shading frame (``si.sh_frame``) as the TBN matrix.

    Returns:
        (3, 3) float64 with columns ``s, t, n`` (world space, orthonormal, right-handed):
        ``n = normalize(to_world^-T (0, 0, 1))``, ``s`` = ``dp_du = to_world (2, 0, 0)``
        made orthogonal to ``n`` and normalised, ``t = cross(n, s)``.
    """
    m = _affine("quad_frame", "to_world", to_world)
    n = np.linalg.inv(m[:3, :3]).T @ np.array([0.0, 0.0, 1.0])
    n /= np.linalg.norm(n)
    dp_du = m[:3, :3] @ np.array([2.0, 0.0, 0.0])
    s = dp_du - n * np.dot(n, dp_du)
    s /= np.linalg.norm(s)
    return np.stack([s, np.cross(n, s), n], axis=-1)


@dataclass(frozen=True)
class QuadHit:
    """Ray-rectangle intersections (arrays of the rays' batch shape ``...``).

    Attributes:
        valid: (...,) bool, the ray hits the rectangle within its segment.
        t: (...,) distance along the ray (inf where not valid).
        p: (..., 3) world-space hit point.
        uv: (..., 2) texture coordinates.
    """

    valid: np.ndarray
    t: np.ndarray
    p: np.ndarray
    uv: np.ndarray


def intersect_quad(to_world, o, d, maxt) -> QuadHit:
    """Intersect rays with the rectangle ``to_world`` (Mitsuba's ``rectangle`` test).

    The ray goes to the rectangle's local space, hits ``z = 0`` at ``t = -o_z / d_z``; it is
    valid for ``0 <= t <= maxt`` and ``|x|, |y| <= 1``. Both faces are hit.

    Args:
        to_world: (4, 4) the rectangle's transform.
        o, d: (..., 3) world-space ray origins and directions (``d`` need not be unit).
        maxt: (...,) or scalar, segment length in units of ``|d|``.
    """
    m = _affine("intersect_quad", "to_world", to_world)
    inv = np.linalg.inv(m)
    o = np.asarray(o, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    o_local = o @ inv[:3, :3].T + inv[:3, 3]
    d_local = d @ inv[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o_local[..., 2] / d_local[..., 2]
        local = o_local + t[..., None] * d_local
        valid = ((t >= 0) & (t <= maxt) & (np.abs(local[..., 0]) <= 1.0)
                 & (np.abs(local[..., 1]) <= 1.0))
    t = np.where(valid, t, np.inf)
    p = np.where(valid[..., None], o + np.where(valid, t, 0.0)[..., None] * d, 0.0)
    uv = np.where(valid[..., None], 0.5 * local[..., :2] + 0.5, 0.0)
    return QuadHit(valid=valid, t=t, p=p, uv=uv)


# ---------------------------------------------------------------------------------------
#: Film samples :func:`render` shades at once.
_SAMPLES_PER_BAND = 2 ** 18


def shade(scene: QuadScene, p, uv, wi, formulation: str = "world") -> np.ndarray:
    """Radiance reflected towards ``wi`` at points of the quad, lit by the point light.

    What Mitsuba's ``direct`` integrator returns for a camera ray hitting the quad there:
    ``bsdf.eval(si, wo) * intensity / dist^2`` (one bounce; the light cannot be occluded).

    Args:
        scene: the scene.
        p: (..., 3) world-space points on the quad.
        uv: (..., 2) their texture coordinates.
        wi: (..., 3) unit world-space directions towards the viewer.
        formulation: ``"world"`` or ``"tangent"`` (see :func:`bsdf_eval`).

    Returns:
        (..., 3) linear RGB radiance.
    """
    p = np.asarray(p, dtype=np.float64)
    to_light = scene.light.position - p
    dist2 = _dot(to_light, to_light)
    wo = to_light / np.sqrt(dist2)[..., None]
    value = bsdf_eval(scene.material, scene.normal_map, quad_frame(scene.to_world), uv, wi, wo,
                      formulation)
    return value * (scene.light.intensity / dist2[..., None])


def radiance(scene: QuadScene, position, formulation: str = "world") -> np.ndarray:
    """Radiance along the camera rays through film positions (0 where a ray misses).

    Args:
        position: (..., 2) film positions in [0, 1]^2 (x right, y down).

    Returns:
        (..., 3) linear RGB.
    """
    o, d, maxt = scene.camera.sample_rays(position)
    hit = intersect_quad(scene.to_world, o, d, maxt)
    out = np.zeros(hit.p.shape)
    if np.any(hit.valid):
        out[hit.valid] = shade(scene, hit.p[hit.valid], hit.uv[hit.valid], -d[hit.valid],
                               formulation)
    return out


def render(scene: QuadScene, samples_per_axis: int = 8, formulation: str = "world",
           return_variance: bool = False):
    """The image a box-filtered ``hdrfilm`` converges to, by stratified supersampling.

    Each pixel averages :func:`radiance` at the centres of a ``k x k`` grid of equal cells
    (``k = samples_per_axis``); the error of that midpoint rule falls like ``k^-2`` where
    the image is smooth. Work proceeds in bands of rows of about 2^18 samples each, so
    memory stays bounded (~100 MB) whatever the resolution; time grows with
    ``width * height * k^2`` (about 1.5 s per million samples on one core).

    Args:
        return_variance: also return the variance of the radiance over each pixel's area
            (population variance of the ``k x k`` samples). With a point light and the
            ``direct`` integrator the only randomness of a Mitsuba render is the sample
            position in the pixel, so ``variance / spp`` is the expected squared error of
            a render with an ``independent`` sampler: the noise level a comparison should
            be judged against.

    Returns:
        (height, width, 3) float64 linear RGB, row 0 at the top (Mitsuba's image layout);
        with ``return_variance``, a tuple ``(image, variance)`` of two such arrays.
    """
    k = check_integer("render", "samples_per_axis", samples_per_axis, low=1)
    _choice("render", "formulation", formulation, FORMULATIONS)
    w, h = scene.camera.width, scene.camera.height
    offsets = (np.arange(k) + 0.5) / k
    x = (np.arange(w)[:, None] + offsets[None, :]) / w  # (W, k)
    band = max(1, _SAMPLES_PER_BAND // (w * k * k))
    image = np.zeros((h, w, 3))
    variance = np.zeros((h, w, 3)) if return_variance else None
    for r0 in range(0, h, band):
        rows = np.arange(r0, min(r0 + band, h))
        y = (rows[:, None] + offsets[None, :]) / h  # (R, k)
        pos = np.stack(np.broadcast_arrays(x[None, None, :, :], y[:, :, None, None]), axis=-1)
        # pos: (R, k_y, W, k_x, 2) -> mean over the k x k samples of each pixel
        values = radiance(scene, pos, formulation)
        image[rows] = values.mean(axis=(1, 3))
        if return_variance:
            variance[rows] = values.var(axis=(1, 3))
    return (image, variance) if return_variance else image


def pixel_coverage(scene: QuadScene) -> np.ndarray:
    """Pixels whose whole area sees the quad: (height, width) bool.

    A pixel is covered when the rays through its four corners all hit the quad; the pixel's
    footprint on the plane is the convex hull of those hits (perspective maps straight lines
    to straight lines), and the quad is convex, so the whole footprint lies on the quad.
    """
    w, h = scene.camera.width, scene.camera.height
    x, y = np.meshgrid(np.arange(w + 1) / w, np.arange(h + 1) / h)
    o, d, maxt = scene.camera.sample_rays(np.stack([x, y], axis=-1))
    hit = intersect_quad(scene.to_world, o, d, maxt).valid  # (h + 1, w + 1)
    return hit[:-1, :-1] & hit[1:, :-1] & hit[:-1, 1:] & hit[1:, 1:]
