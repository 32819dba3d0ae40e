"""High-poly displaced surfaces and normal maps baked from them (the chapter's closing claim).

A :class:`HeightField` ``z = h(x, y)`` over the square ``[-1, 1]^2`` is turned into

* a **high-poly** mesh, :func:`displaced_grid`: an ``N x N``-cell grid displaced to the
  surface, with the surface's exact normals at its vertices;
* a **low-poly** quad, :func:`quad_mesh` (two triangles at ``z = z0``), plus a **tangent-space
  normal map** baked for it, either analytically from the gradient (:func:`bake_analytic`) or,
  as a baking tool does, by ray casting from the quad onto the high-poly mesh in Mitsuba
  (:func:`bake_raycast`).

Frames and UVs (all functions)
------------------------------
Everything is in the quad's local space: ``x`` right, ``y`` up, ``z`` the quad's normal (lengths
in metres). UVs are as Mitsuba holds them, ``v = 0`` on the image's top row:
``u = (x + 1) / 2``, ``v = (1 - y) / 2``; so the image appears upright when the quad is seen
from ``+z`` with ``+y`` up. Texel ``(row r, column c)`` of an ``R x R`` map has its centre at
``u = (c + 0.5) / R``, ``v = (r + 0.5) / R`` (Mitsuba's ``bitmap``), i.e. at
``x = 2 u - 1``, ``y = 1 - 2 v`` (:func:`texel_centres`).

On the quad, the tangent ``T = +x`` (along ``+u``), ``N = +z``, and the image's top row is ``+y``:
baked normals are returned in the tangent frame of :mod:`mi_normalmap.textures.encoding` (``+y``
towards the top row, the OpenGL frame), which on this quad is simply ``(n . x, n . y, n . z)``
of the surface normal. ``encoding.encode_normals(n, convention)`` makes the map of either
convention. In Mitsuba's UVs this quad has ``dp/du = +x`` and ``dp/dv = -y``: UV handedness
``h = -1``, like an OBJ authored v-up, so an OpenGL map reads right with ``tangentnormalmap``
(and with Mitsuba's built-in ``normalmap`` too, identity (a) of the plugin).

Ray-cast baking
---------------
For each sample point ``(x, y)`` (texel centres, or ``k x k`` stratified points per texel), a ray
starts on a *cage* above the surface, ``(x, y, max h + margin)``, and travels along ``-z``: the
first hit is the outermost surface point over ``(x, y)`` (for a height field, the only one).
The baked normal is Mitsuba's interpolated shading normal there (``si.sh_frame.n``, the
barycentric blend of the vertex normals); with ``k > 1`` the ``k^2`` normals of a texel are
averaged and renormalised, as baking tools anti-alias. The hit's ``z`` is returned too (a
height map). A ray that slips between two triangles (through a vertex or along an edge:
Embree's intersection is not watertight) is cast once more a thousandth of the sample spacing
aside; rays that still miss are counted in :attr:`Bake.misses`, never silently filled.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._util import check_integer
from .meshes import TriMesh, grid_faces, to_mitsuba
from .render import View
from .variant import require_variant

__all__ = [
    "MATERIAL",
    "VIEWS",
    "Bake",
    "HeightField",
    "bake_analytic",
    "bake_raycast",
    "comparison_scene",
    "displaced_grid",
    "mesh_bytes",
    "quad_mesh",
    "texel_centres",
]

_MODULE = "mi_normalmap.bake"


def _positive_int(func: str, name: str, value) -> int:
    return check_integer(f"{_MODULE}.{func}()", name, value, low=1)


# ---------------------------------------------------------------------------------------
# Height field
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HeightField:
    """A smooth height field: a sum of Gaussian bumps over the square ``[-1, 1]^2``.

    ``h(x, y) = sum_i a_i exp(-((x - cx_i)^2 + (y - cy_i)^2) / (2 s_i^2))`` (metres). Smooth
    (C-infinity) everywhere, so interpolating its normals converges at second order.

    Attributes:
        centres: (K, 2) float64 bump centres ``(cx, cy)``.
        sigmas: (K,) float64 widths ``s > 0``.
        amplitudes: (K,) float64 heights ``a`` (negative: a dent).

    Raises:
        ValueError: shapes disagree, a value is not finite, or a width is not positive.
    """

    centres: np.ndarray
    sigmas: np.ndarray
    amplitudes: np.ndarray

    def __post_init__(self):
        c = np.asarray(self.centres, dtype=np.float64).reshape(-1, 2)
        s = np.asarray(self.sigmas, dtype=np.float64).reshape(-1)
        a = np.asarray(self.amplitudes, dtype=np.float64).reshape(-1)
        if not len(c) == len(s) == len(a):
            raise ValueError(f"HeightField: centres ({len(c)}), sigmas ({len(s)}) and "
                             f"amplitudes ({len(a)}) must have the same length K")
        if not (np.isfinite(c).all() and np.isfinite(s).all() and np.isfinite(a).all()):
            raise ValueError("HeightField: centres, sigmas and amplitudes must be finite")
        if (s <= 0).any():
            raise ValueError(f"HeightField: sigmas must be > 0; got {s[s <= 0][0]}")
        object.__setattr__(self, "centres", c)
        object.__setattr__(self, "sigmas", s)
        object.__setattr__(self, "amplitudes", a)

    @classmethod
    def bumps(cls, count: int = 48, *, amplitude: float = 0.03,
              sigma: tuple[float, float] = (0.04, 0.12), seed: int = 0) -> "HeightField":
        """``count`` random bumps (seeded): centres uniform in ``[-0.9, 0.9]^2``, widths
        uniform in ``sigma``, heights uniform in ``[0.5, 1] * amplitude``, one in four a dent.

        The steepest slope of one bump is ``a / s * exp(-1/2)``: 0.45 (24 degrees) for the
        defaults' narrowest, highest bump (overlaps can add up).
        """
        _positive_int("HeightField.bumps", "count", count)
        rng = np.random.default_rng(seed)
        centres = rng.uniform(-0.9, 0.9, (count, 2))
        sigmas = rng.uniform(sigma[0], sigma[1], count)
        heights = rng.uniform(0.5, 1.0, count) * amplitude
        heights[rng.uniform(size=count) < 0.25] *= -1.0
        return cls(centres, sigmas, heights)

    def _terms(self, x, y):
        x = np.asarray(x, dtype=np.float64)[..., None]
        y = np.asarray(y, dtype=np.float64)[..., None]
        dx, dy = x - self.centres[:, 0], y - self.centres[:, 1]
        g = self.amplitudes * np.exp(-(dx * dx + dy * dy) / (2.0 * self.sigmas ** 2))
        return dx, dy, g

    def height(self, x, y) -> np.ndarray:
        """``h(x, y)`` for broadcastable arrays ``x``, ``y`` (float64, their shape)."""
        x = np.asarray(x, dtype=np.float64)
        out = np.zeros(np.broadcast_shapes(np.shape(x), np.shape(y)))
        for rows in _chunks(out.size):
            xs, ys = (np.broadcast_to(a, out.shape).reshape(-1)[rows] for a in (x, y))
            out.reshape(-1)[rows] = self._terms(xs, ys)[2].sum(axis=-1)
        return out

    def gradient(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """``(dh/dx, dh/dy)`` (float64 arrays of the broadcast shape)."""
        shape = np.broadcast_shapes(np.shape(x), np.shape(y))
        gx, gy = np.zeros(shape), np.zeros(shape)
        for rows in _chunks(gx.size):
            xs, ys = (np.broadcast_to(a, shape).reshape(-1)[rows] for a in (x, y))
            dx, dy, g = self._terms(xs, ys)
            w = g / self.sigmas ** 2
            gx.reshape(-1)[rows] = -(w * dx).sum(axis=-1)
            gy.reshape(-1)[rows] = -(w * dy).sum(axis=-1)
        return gx, gy

    def normal(self, x, y) -> np.ndarray:
        """Unit surface normals ``normalize(-dh/dx, -dh/dy, 1)``: (..., 3) float64, ``z > 0``."""
        gx, gy = self.gradient(x, y)
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def scaled(self, factor: float) -> "HeightField":
        """The same bumps with heights times ``factor``."""
        return HeightField(self.centres, self.sigmas, self.amplitudes * float(factor))


def _chunks(n: int, size: int = 1 << 16):
    """Slices covering ``range(n)`` in pieces of ``size`` (bounds the (n, K) temporaries)."""
    return [slice(i, min(i + size, n)) for i in range(0, max(n, 1), size)]


# ---------------------------------------------------------------------------------------
# Meshes
# ---------------------------------------------------------------------------------------
def _grid_faces(n: int) -> np.ndarray:
    """(2 n^2, 3) uint32 triangles of an (n + 1)^2 vertex grid, row-major from ``y = -1``,
    counter-clockwise seen from ``+z``; each cell split along its ``(i, j)-(i+1, j+1)`` diagonal
    (:func:`~mi_normalmap.meshes.grid_faces` with its rows running down the picture)."""
    return grid_faces(n, n, lambda r, c: (n - r) * (n + 1) + c)


def _uv(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.stack([(x + 1.0) / 2.0, (1.0 - y) / 2.0], axis=-1)


def displaced_grid(field: HeightField, n: int) -> TriMesh:
    """The high-poly mesh: ``n x n`` cells over ``[-1, 1]^2`` displaced to ``z = h(x, y)``.

    Vertices ``(x_i, y_j, h(x_i, y_j))`` with ``x_i = -1 + 2 i / n`` (likewise ``y_j``), the
    field's exact unit normals, and the quad's UVs (module docstring); ``2 n^2`` triangles,
    counter-clockwise seen from ``+z``. ``(n + 1)^2`` vertices, float32.

    Raises:
        ValueError: ``n`` is not an integer >= 1.
    """
    n = _positive_int("displaced_grid", "n", n)
    t = np.linspace(-1.0, 1.0, n + 1)
    x, y = np.meshgrid(t, t)
    x, y = x.reshape(-1), y.reshape(-1)
    positions = np.stack([x, y, field.height(x, y)], axis=1)
    return TriMesh(positions, _grid_faces(n), _uv(x, y), field.normal(x, y))


def quad_mesh(z0: float = 0.0) -> TriMesh:
    """The low-poly quad: two triangles over ``[-1, 1]^2`` at ``z = z0``, normal ``+z``,
    the UVs of the module docstring."""
    x = np.array([-1.0, 1.0, 1.0, -1.0])
    y = np.array([-1.0, -1.0, 1.0, 1.0])
    positions = np.stack([x, y, np.full(4, float(z0))], axis=1)
    return TriMesh(positions, np.array([[0, 1, 2], [0, 2, 3]]), _uv(x, y),
                   np.tile([0.0, 0.0, 1.0], (4, 1)))


def mesh_bytes(mesh: TriMesh) -> int:
    """Bytes of the buffers Mitsuba holds for ``mesh``: float32 positions, normals, UVs and
    uint32 faces (acceleration structures not included)."""
    per_vertex = 12 + (12 if mesh.normals is not None else 0) + (8 if mesh.uvs is not None else 0)
    return mesh.vertex_count * per_vertex + mesh.face_count * 12


# ---------------------------------------------------------------------------------------
# Baking
# ---------------------------------------------------------------------------------------
def texel_centres(resolution: int, samples_per_axis: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Quad-local ``(x, y)`` of sample points in an ``R x R`` map (module docstring).

    Returns:
        Two (R, R, k, k) float64 arrays for ``k = samples_per_axis``: sample ``(a, b)`` of
        texel ``(r, c)`` sits at ``u = (c + (a + 0.5) / k) / R``, ``v = (r + (b + 0.5) / k) / R``
        (for ``k = 1``, the texel centre).
    """
    res = _positive_int("texel_centres", "resolution", resolution)
    k = _positive_int("texel_centres", "samples_per_axis", samples_per_axis)
    offs = (np.arange(k) + 0.5) / k
    u = (np.arange(res)[None, :, None, None] + offs[None, None, :, None]) / res
    v = (np.arange(res)[:, None, None, None] + offs[None, None, None, :]) / res
    u, v = np.broadcast_arrays(u, v)
    return 2.0 * u - 1.0, 1.0 - 2.0 * v


def _average_normals(n: np.ndarray) -> np.ndarray:
    """(R, R, k, k, 3) -> (R, R, 3) float32: mean over the samples, renormalised."""
    m = n.mean(axis=(2, 3))
    return (m / np.linalg.norm(m, axis=-1, keepdims=True)).astype(np.float32)


def bake_analytic(field: HeightField, resolution: int, samples_per_axis: int = 1) -> np.ndarray:
    """The tangent-space normal map of ``field`` for the quad, from the exact gradient.

    Returns:
        (R, R, 3) float32 unit normals, row 0 = top, OpenGL frame (``+y`` towards the top
        row); with ``samples_per_axis = k > 1``, the renormalised mean of ``k^2`` normals per
        texel (:func:`texel_centres`).
    """
    x, y = texel_centres(resolution, samples_per_axis)
    return _average_normals(field.normal(x, y))


@dataclass(frozen=True)
class Bake:
    """Result of :func:`bake_raycast`.

    Attributes:
        normals: (R, R, 3) float32 unit tangent-space normals, row 0 = top, OpenGL frame.
        heights: (R, R) float32 mean ``z`` of the hits per texel (quad-local).
        misses: number of sample rays that hit nothing, even when cast again a thousandth of
            the sample spacing aside (their texels average the other samples; a texel with no
            hit at all gets ``(0, 0, 1)`` and height ``nan``).
    """

    normals: np.ndarray
    heights: np.ndarray
    misses: int


def _cast_down(scene, x: np.ndarray, y: np.ndarray, z: float):
    """Hit normals (N, 3), hit z (N,), hit mask (N,) of rays ``(x, y, z) -> -z`` (numpy out)."""
    import drjit as dr
    import mitsuba as mi

    if dr.is_jit_v(mi.Float):
        o = mi.Point3f(mi.Float(x.astype(np.float32)), mi.Float(y.astype(np.float32)),
                       mi.Float(np.full(x.size, z, np.float32)))
        si = scene.ray_intersect(mi.Ray3f(o, mi.Vector3f(0.0, 0.0, -1.0)))
        valid = si.is_valid()
        n = dr.select(valid, si.sh_frame.n, mi.Vector3f(0.0, 0.0, 1.0))
        pz = dr.select(valid, si.p.z, dr.nan)
        return (np.stack([np.asarray(c) for c in (n.x, n.y, n.z)], axis=1),
                np.asarray(pz), np.asarray(valid))
    normals = np.zeros((x.size, 3))
    heights = np.full(x.size, np.nan)
    valid = np.zeros(x.size, dtype=bool)
    direction = mi.Vector3f(0.0, 0.0, -1.0)
    for i in range(x.size):
        si = scene.ray_intersect(mi.Ray3f(mi.Point3f(float(x[i]), float(y[i]), z), direction))
        if si.is_valid():
            normals[i] = [si.sh_frame.n.x, si.sh_frame.n.y, si.sh_frame.n.z]
            heights[i], valid[i] = si.p.z, True
    return normals, heights, valid


def bake_raycast(highpoly: TriMesh, resolution: int, *, samples_per_axis: int = 1,
                 margin: float = 0.01, chunk: int = 1 << 22) -> Bake:
    """Bake the quad's normal map by ray casting onto ``highpoly`` in Mitsuba (active variant).

    Rays start on the cage ``z = max z of highpoly + margin`` above each sample point
    (:func:`texel_centres`) and go along ``-z`` (module docstring). JIT variants trace all rays
    of a chunk at once; ``scalar_*`` variants one by one (fine for small maps only).

    Args:
        highpoly: the detailed mesh, quad-local (e.g. :func:`displaced_grid`); with normals.
        resolution: map size ``R``.
        samples_per_axis: ``k``: rays per texel ``k^2``.
        margin: cage offset above the highest vertex (metres, > 0).
        chunk: rays per launch in JIT variants (bounds memory).

    Returns:
        :class:`Bake`.

    Raises:
        RuntimeError: no variant is active.
        ValueError: ``highpoly`` has no normals, or a bad resolution, sample count or margin.
    """

    mi = require_variant(f"{_MODULE}.bake_raycast()")
    if not isinstance(highpoly, TriMesh) or highpoly.normals is None:
        raise ValueError(f"{_MODULE}.bake_raycast(): highpoly must be a TriMesh with normals "
                         f"(the baked normal is its interpolated shading normal); got "
                         f"{highpoly!r}")
    if not (math.isfinite(margin) and margin > 0):
        raise ValueError(f"{_MODULE}.bake_raycast(): margin must be > 0; got {margin!r}")
    chunk = _positive_int("bake_raycast", "chunk", chunk)
    x, y = texel_centres(resolution, samples_per_axis)
    scene = mi.load_dict({"type": "scene", "highpoly": to_mitsuba(highpoly, name="highpoly")})
    cage = float(highpoly.positions[:, 2].max()) + float(margin)
    xf, yf = x.reshape(-1), y.reshape(-1)
    normals = np.empty((xf.size, 3))
    heights = np.empty(xf.size)
    valid = np.empty(xf.size, dtype=bool)
    for rows in _chunks(xf.size, chunk):
        normals[rows], heights[rows], valid[rows] = _cast_down(scene, xf[rows], yf[rows], cage)
    # A ray through a vertex or along an edge can slip between triangles (Embree is not
    # watertight): cast those once more, moved by a thousandth of the sample spacing.
    retry = np.flatnonzero(~valid)
    if retry.size:
        step = 1e-3 * 2.0 / (x.shape[0] * x.shape[2])
        normals[retry], heights[retry], valid[retry] = _cast_down(
            scene, xf[retry] + step, yf[retry] + 0.7 * step, cage)
    shape = x.shape
    w = valid.reshape(shape)[..., None]
    n = np.where(w, normals.reshape(shape + (3,)), 0.0).sum(axis=(2, 3))
    empty = ~w.any(axis=(2, 3))[..., 0]
    n[empty] = (0.0, 0.0, 1.0)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore"):
        h = np.where(w[..., 0], heights.reshape(shape), 0.0).sum(axis=(2, 3)) \
            / w[..., 0].sum(axis=(2, 3))
    h[empty] = np.nan
    return Bake(n.astype(np.float32), h.astype(np.float32), int((~valid).sum()))


# ---------------------------------------------------------------------------------------
# The comparison scenes (high-poly mesh vs normal-mapped quad, same camera and light)
# ---------------------------------------------------------------------------------------
def _elevated(distance: float, elevation_deg: float, azimuth_deg: float) -> tuple:
    e, a = math.radians(elevation_deg), math.radians(azimuth_deg)
    return (distance * math.cos(e) * math.cos(a), distance * math.cos(e) * math.sin(a),
            distance * math.sin(e))


#: The two views of the benchmark. ``fair``: a long lens (20 degrees) 8 degrees off the normal
#: sees only the inside of the square (no silhouette), and the light stands 59 degrees high,
#: above the steepest slope of :meth:`HeightField.bumps` (26 degrees), so the displaced surface
#: casts no shadows: the normal map lacks only parallax (a bump's height times the tangent of
#: the viewing angle, at most 8 + 10 degrees here). ``grazing``: the camera 12 degrees above
#: the surface sees its far edge against the sky, and the light 15 degrees high makes the
#: bumps cast long shadows: what a normal map cannot do.
VIEWS = {
    "fair": View(_elevated(5.0, 82.0, -90.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 20.0,
                 _elevated(6.0, 59.0, 35.0), 1.2 * 6.0 ** 2, name="fair",
                 note="8 degrees off the normal, light 59 degrees high: no silhouette, "
                      "no shadows"),
    "grazing": View(_elevated(2.3, 12.0, -90.0), (0.0, 0.3, 0.0), (0.0, 0.0, 1.0), 40.0,
                    _elevated(3.0, 15.0, 30.0), 2.5 * 3.0 ** 2, name="grazing",
                    note="12 degrees above the surface, light 15 degrees high: "
                         "silhouette, parallax and cast shadows"),
}

#: The material of both surfaces: our ``blinnphong``.
MATERIAL = {"type": "blinnphong", "diffuse_reflectance": {"type": "rgb", "value": [0.5] * 3},
            "specular_reflectance": {"type": "rgb", "value": [0.2] * 3}, "exponent": 40.0}


def comparison_scene(mesh: TriMesh, view: View, *, normal_map=None,
                     width: int = 128, height: int = 128, spp: int = 16,
                     seed: int = 0) -> dict:
    """A scene dict (active variant, plugins registered): ``mesh`` under ``view``'s camera and
    light, made of :data:`MATERIAL`, optionally normal-mapped.

    Args:
        mesh: quad-local mesh (:func:`displaced_grid` or :func:`quad_mesh`); used as world
            space (identity ``to_world``).
        view: one of :data:`VIEWS` (or your own).
        normal_map: ``None``, or an (R, R, 3) uint8 OpenGL-convention normal-map image (row 0 =
            top), wrapped in our ``tangentnormalmap`` (``use_shadowing_function=false``: the
            terminator term darkens grazing light on purpose, which the true surface does not;
            ``tangents="face"``, exact on the flat quad). It is held as Mitsuba holds an 8-bit
            PNG: a uint8 texture, bilinear, clamped at the border.
        width, height, spp, seed: film and ``independent`` sampler.

    Raises:
        ValueError: ``normal_map`` is not an (R, R, 3) uint8 array.
    """
    import mitsuba as mi


    bsdf = dict(MATERIAL)
    if normal_map is not None:
        img = np.asarray(normal_map)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"{_MODULE}.comparison_scene(): normal_map must be an (R, R, 3) "
                             f"uint8 image; got dtype {img.dtype}, shape {img.shape}")
        bsdf = {"type": "tangentnormalmap", "convention": "opengl", "tangents": "face",
                "use_shadowing_function": False,
                "normalmap": {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(img)),
                              "raw": True, "filter_type": "bilinear", "wrap_mode": "clamp"},
                "bsdf": bsdf}
    shape = to_mitsuba(mesh, name="surface")
    shape.set_bsdf(mi.load_dict(bsdf))
    return {
        "type": "scene",
        **view.scene_entries(width, height, spp, seed),
        "surface": shape,
    }
