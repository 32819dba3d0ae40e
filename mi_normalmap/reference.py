"""Analytic (numpy) references for what Mitsuba renders with our plugins.

All arrays are float64 numpy unless stated; vectors are in the last axis. Nothing here imports
Mitsuba: the module restates, in float64, what Mitsuba 3.9.1 computes in float32, so that a
render can be checked against it (see ``tests/test_reference.py``).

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
  filtering (:func:`srgb_to_linear`, :func:`load_texture`).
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

import math
import os
from dataclasses import dataclass
from typing import Union

import numpy as np

from .exr import srgb_decode as srgb_to_linear

__all__ = [
    "blinnphong_f",
    "blinnphong_eval",
    "FILTER_TYPES",
    "WRAP_MODES",
    "FORMULATIONS",
    "ImageTexture",
    "PerspectiveCamera",
    "OrthographicCamera",
    "PointLight",
    "BlinnPhong",
    "Lambertian",
    "NormalMap",
    "QuadScene",
    "QuadHit",
    "look_at",
    "srgb_to_linear",
    "load_texture",
    "quad_frame",
    "intersect_quad",
    "perturbed_frame",
    "shadowing_term",
    "bsdf_eval",
    "shade",
    "radiance",
    "render",
    "pixel_coverage",
]

#: Texture filters of Mitsuba's ``bitmap`` (its ``filter_type`` property).
FILTER_TYPES = ("bilinear", "nearest")
#: Wrap modes of Mitsuba's ``bitmap`` (its ``wrap_mode`` property).
WRAP_MODES = ("repeat", "mirror", "clamp")
#: Shading formulations of :func:`shade` (see the module docstring).
FORMULATIONS = ("world", "tangent")


# ---------------------------------------------------------------------------------------
# The Blinn-Phong BSDF (local frame)
# ---------------------------------------------------------------------------------------
def blinnphong_f(wi, wo, kd, ks, exponent):
    """Blinn-Phong BRDF value ``f(wi, wo)`` (without the cosine), local frame.

    Args:
        wi, wo: (..., 3) unit vectors in the local shading frame (z = normal).
        kd, ks: diffuse / specular reflectance, scalar or (..., C) broadcastable.
        exponent: Blinn exponent ``p >= 0``, scalar or (...,).

    Returns:
        (..., C) (or (...,) for scalar reflectances) float64; zero below either horizon.
    """
    wi = np.asarray(wi, dtype=np.float64)
    wo = np.asarray(wo, dtype=np.float64)
    p = np.asarray(exponent, dtype=np.float64)
    h = wi + wo
    h = h / np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-300)
    cos_h = np.maximum(h[..., 2], 0.0)
    valid = (wi[..., 2] > 0) & (wo[..., 2] > 0)
    spec_lobe = (p + 8.0) / (8.0 * np.pi) * cos_h ** p
    kd = np.asarray(kd, dtype=np.float64)
    ks = np.asarray(ks, dtype=np.float64)
    if kd.ndim or ks.ndim:
        f = kd / np.pi + ks * spec_lobe[..., None]
        return np.where(valid[..., None], f, 0.0)
    return np.where(valid, kd / np.pi + ks * spec_lobe, 0.0)


def blinnphong_eval(wi, wo, kd, ks, exponent):
    """What Mitsuba's ``eval`` returns: ``f(wi, wo) * cos_theta(wo)`` (local frame)."""
    f = blinnphong_f(wi, wo, kd, ks, exponent)
    cos_o = np.asarray(wo, dtype=np.float64)[..., 2]
    return f * (cos_o[..., None] if f.ndim > cos_o.ndim else cos_o)


# ---------------------------------------------------------------------------------------
# Validation helpers
# ---------------------------------------------------------------------------------------
def _choice(owner: str, name: str, value, accepted: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in accepted:
        raise ValueError(f"{owner}: {name}={value!r} is not supported; "
                         f"accepted: {', '.join(repr(a) for a in accepted)}")
    return value


def _affine(owner: str, name: str, matrix) -> np.ndarray:
    """A finite, invertible affine 4x4 matrix (last row ``0 0 0 1``) as float64."""
    try:
        m = np.array(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{owner}: {name} must be a 4x4 array of numbers, "
                        f"got {type(matrix).__name__}") from None
    if m.shape != (4, 4):
        raise ValueError(f"{owner}: {name} must have shape (4, 4), got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{owner}: {name} contains non-finite entries: {m.tolist()}")
    if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{owner}: {name} must be affine (last row 0 0 0 1), "
                         f"got last row {m[3].tolist()}")
    if abs(np.linalg.det(m[:3, :3])) < 1e-12:
        raise ValueError(f"{owner}: {name} is singular (det of its 3x3 part is "
                         f"{np.linalg.det(m[:3, :3]):.3g}); accepted: an invertible transform")
    m.setflags(write=False)
    return m


def _vector(owner: str, name: str, value, *, nonnegative: bool = False) -> np.ndarray:
    """A finite 3-vector; a scalar is broadcast to all three components."""
    try:
        v = np.broadcast_to(np.asarray(value, dtype=np.float64), (3,)).copy()
    except (TypeError, ValueError):
        raise ValueError(f"{owner}: {name} must be a number or 3 numbers, got {value!r}") from None
    if not np.all(np.isfinite(v)) or (nonnegative and np.any(v < 0)):
        what = "finite, >= 0" if nonnegative else "finite"
        raise ValueError(f"{owner}: {name}={v.tolist()} is invalid; accepted: {what} values")
    v.setflags(write=False)
    return v


def _unit_interval_rgb(owner: str, name: str, value):
    """An :class:`ImageTexture` with 3 channels, or a constant RGB in [0, 1] (a float is grey)."""
    if isinstance(value, ImageTexture):
        if value.channels != 3:
            raise ValueError(f"{owner}: texture {name} must have 3 channels, "
                             f"got {value.channels}")
        return value
    v = _vector(owner, name, value)
    if np.any(v < 0) or np.any(v > 1):
        raise ValueError(f"{owner}: {name}={v.tolist()} is out of range; "
                         "accepted: values in [0, 1] or an ImageTexture")
    return v


# ---------------------------------------------------------------------------------------
# Textures
# ---------------------------------------------------------------------------------------
def _wrap(index: np.ndarray, size: int, mode: str) -> np.ndarray:
    """Resolve integer texel indices outside ``[0, size)`` like Dr.Jit's ``Texture``."""
    if mode == "repeat":
        return np.mod(index, size)
    if mode == "clamp":
        return np.clip(index, 0, size - 1)
    period = np.mod(index, 2 * size)  # mirror: every other repetition is flipped
    return np.where(period < size, period, 2 * size - 1 - period)


@dataclass(frozen=True, eq=False)
class ImageTexture:
    """An image texture, evaluated as Mitsuba's ``bitmap`` plugin evaluates it.

    Attributes:
        data: (H, W, C) float64, the values Mitsuba filters: linear (a file read with
            ``raw=False`` is already sRGB-decoded here). Row 0 is the **top** row of the
            image and ``v = 0``; column 0 is ``u = 0``.
        filter_type: ``"bilinear"`` or ``"nearest"`` (:data:`FILTER_TYPES`).
        wrap_mode: ``"repeat"``, ``"mirror"`` or ``"clamp"`` (:data:`WRAP_MODES`).
        filename: the image file ``data`` was read from (:func:`load_texture`), or ``None``.
            Scene builders hand Mitsuba the file itself when it is set.
        raw: how Mitsuba must read ``filename``: ``True`` as stored (normal maps), ``False``
            sRGB-decoded (colour textures). Without ``filename`` the data is used as it is.
    """

    data: np.ndarray
    filter_type: str = "bilinear"
    wrap_mode: str = "repeat"
    filename: str | None = None
    raw: bool = True

    def __post_init__(self):
        try:
            data = np.array(self.data, dtype=np.float64)
        except (TypeError, ValueError):
            raise TypeError("ImageTexture: data must be a numeric (H, W, C) array, "
                            f"got {type(self.data).__name__}") from None
        if data.ndim != 3 or data.shape[0] < 1 or data.shape[1] < 1 or data.shape[2] < 1:
            raise ValueError(f"ImageTexture: data must have shape (H, W, C), got {data.shape}")
        if not np.all(np.isfinite(data)):
            raise ValueError("ImageTexture: data contains NaN or infinite values")
        data.setflags(write=False)
        object.__setattr__(self, "data", data)
        _choice("ImageTexture", "filter_type", self.filter_type, FILTER_TYPES)
        _choice("ImageTexture", "wrap_mode", self.wrap_mode, WRAP_MODES)
        if not isinstance(self.raw, bool):
            raise TypeError(f"ImageTexture: raw must be a bool, got {self.raw!r}")
        if self.filename is not None:
            object.__setattr__(self, "filename", os.fspath(self.filename))

    @property
    def channels(self) -> int:
        """Number of channels ``C``."""
        return self.data.shape[2]

    def eval(self, uv) -> np.ndarray:
        """Texture values at ``uv``.

        Args:
            uv: (..., 2) texture coordinates, ``u`` to the right, ``v`` down the image.

        Returns:
            (..., C) float64.
        """
        uv = np.asarray(uv, dtype=np.float64)
        if uv.shape[-1:] != (2,):
            raise ValueError(f"ImageTexture.eval: uv must have shape (..., 2), got {uv.shape}")
        h, w, _ = self.data.shape
        x = uv[..., 0] * w
        y = uv[..., 1] * h
        if self.filter_type == "nearest":
            col = _wrap(np.floor(x).astype(np.int64), w, self.wrap_mode)
            row = _wrap(np.floor(y).astype(np.int64), h, self.wrap_mode)
            return self.data[row, col]
        x = x - 0.5  # texel centres sit at half-integer positions
        y = y - 0.5
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = (x - x0)[..., None]
        fy = (y - y0)[..., None]
        c0 = _wrap(x0.astype(np.int64), w, self.wrap_mode)
        c1 = _wrap(x0.astype(np.int64) + 1, w, self.wrap_mode)
        r0 = _wrap(y0.astype(np.int64), h, self.wrap_mode)
        r1 = _wrap(y0.astype(np.int64) + 1, h, self.wrap_mode)
        d = self.data
        top = d[r0, c0] * (1.0 - fx) + d[r0, c1] * fx
        bottom = d[r1, c0] * (1.0 - fx) + d[r1, c1] * fx
        return top * (1.0 - fy) + bottom * fy


def load_texture(path, *, raw: bool, filter_type: str = "bilinear",
                 wrap_mode: str = "repeat") -> ImageTexture:
    """Read an 8-bit RGB image file (PNG, JPEG, ...) into an :class:`ImageTexture`.

    The values are what Mitsuba's ``bitmap`` loads from the same file: ``code / 255`` with
    ``raw=True``, and :func:`srgb_to_linear` of that with ``raw=False``.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not an 8-bit RGB image (Pillow would silently truncate
            16-bit colour images, so they are refused), or a bad filter/wrap mode.
    """
    from PIL import Image

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"load_texture: path={path!r} does not exist")
    with Image.open(path) as im:
        # Pillow reports a 16-bit colour PNG as mode "RGB" and truncates it to 8 bits; the
        # decoder's raw mode ("RGB;16B") tells the truth.
        raw_modes = sorted({str(tile.args) for tile in im.tile})
        if im.mode != "RGB" or any("16" in m for m in raw_modes):
            raise ValueError(f"load_texture: {path!r} is a {im.mode} image (decoded as "
                             f"{', '.join(raw_modes)}); accepted: 8-bit RGB")
        codes = np.asarray(im, dtype=np.uint8)
    data = codes.astype(np.float64) / 255.0
    if not raw:
        data = srgb_to_linear(data)
    return ImageTexture(data, filter_type=filter_type, wrap_mode=wrap_mode,
                        filename=path, raw=bool(raw))


def _param(value, uv: np.ndarray) -> np.ndarray:
    """A material parameter at ``uv``: (..., C) from a texture, else the constant itself."""
    if isinstance(value, ImageTexture):
        return value.eval(uv)
    return value


# ---------------------------------------------------------------------------------------
# Scene description
# ---------------------------------------------------------------------------------------
def look_at(origin, target, up) -> np.ndarray:
    """Camera-to-world matrix (4, 4), built exactly as Mitsuba's ``Transform4f.look_at``.

    Columns: ``left = normalize(cross(up, dir))``, ``new_up = cross(dir, left)``,
    ``dir = normalize(target - origin)``, ``origin``. Camera space is therefore
    (x = left, y = up, z = forward).

    Raises:
        ValueError: ``origin == target`` or ``up`` parallel to the viewing direction.
    """
    origin = _vector("look_at", "origin", origin)
    target = _vector("look_at", "target", target)
    up = _vector("look_at", "up", up)
    direction = target - origin
    if np.linalg.norm(direction) == 0:
        raise ValueError(f"look_at: origin and target are the same point {origin.tolist()}")
    direction = direction / np.linalg.norm(direction)
    left = np.cross(up, direction)
    if np.linalg.norm(left) < 1e-12:
        raise ValueError(f"look_at: up={up.tolist()} is parallel to the viewing direction "
                         f"{direction.tolist()}; accepted: any other up vector")
    left = left / np.linalg.norm(left)
    new_up = np.cross(direction, left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, new_up, direction, origin
    return m


def _film_size(owner: str, width, height) -> None:
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{owner}: {name}={v!r} is invalid; accepted: an integer >= 1")


def _clip_range(owner: str, near_clip, far_clip) -> None:
    if not (math.isfinite(near_clip) and math.isfinite(far_clip) and 0 < near_clip < far_clip):
        raise ValueError(f"{owner}: near_clip={near_clip!r}, far_clip={far_clip!r} are invalid; "
                         "accepted: 0 < near_clip < far_clip, finite")


@dataclass(frozen=True, eq=False)
class PerspectiveCamera:
    """Mitsuba's ``perspective`` sensor with ``fov_axis="x"`` and no principal point offset.

    Attributes:
        to_world: (4, 4) camera-to-world (usually :func:`look_at`); camera space is
            (x = left, y = up, z = forward).
        width, height: film resolution in pixels.
        fov: horizontal field of view in degrees, in (0, 180).
        near_clip, far_clip: ray segment along the camera's z axis (Mitsuba's defaults).
    """

    to_world: np.ndarray
    width: int
    height: int
    fov: float
    near_clip: float = 1e-2
    far_clip: float = 1e4

    def __post_init__(self):
        object.__setattr__(self, "to_world", _affine("PerspectiveCamera", "to_world",
                                                     self.to_world))
        _film_size("PerspectiveCamera", self.width, self.height)
        if not (isinstance(self.fov, (int, float)) and 0 < self.fov < 180):
            raise ValueError(f"PerspectiveCamera: fov={self.fov!r} is invalid; "
                             "accepted: degrees in (0, 180)")
        _clip_range("PerspectiveCamera", self.near_clip, self.far_clip)

    def sample_rays(self, position) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World-space rays through film positions, as ``Sensor.sample_ray`` makes them.

        Args:
            position: (..., 2) film position in [0, 1]^2, x right, y down.

        Returns:
            ``(o, d, maxt)``: origins on the near plane (..., 3), unit directions (..., 3)
            and the segment length (...,) up to the far plane.
        """
        position = np.asarray(position, dtype=np.float64)
        tan_half = math.tan(math.radians(0.5 * self.fov))
        aspect = self.width / self.height
        local = np.stack([(1.0 - 2.0 * position[..., 0]) * tan_half,
                          (1.0 - 2.0 * position[..., 1]) * tan_half / aspect,
                          np.ones(position.shape[:-1])], axis=-1)
        local /= np.linalg.norm(local, axis=-1, keepdims=True)
        d = local @ self.to_world[:3, :3].T
        near_t = self.near_clip / local[..., 2]
        o = self.to_world[:3, 3] + d * near_t[..., None]
        maxt = self.far_clip / local[..., 2] - near_t
        return o, d, maxt


@dataclass(frozen=True, eq=False)
class OrthographicCamera:
    """Mitsuba's ``orthographic`` sensor.

    Attributes:
        to_world: (4, 4) camera-to-world; the film spans camera-space x in [-1, 1] and
            y in [-1/aspect, 1/aspect], so a scale in ``to_world`` sets the viewed extent
            (e.g. ``look_at(...) @ diag(s, s, 1, 1)``).
        width, height: film resolution in pixels.
        near_clip, far_clip: ray segment along the camera's z axis (Mitsuba's defaults).
    """

    to_world: np.ndarray
    width: int
    height: int
    near_clip: float = 1e-2
    far_clip: float = 1e4

    def __post_init__(self):
        object.__setattr__(self, "to_world", _affine("OrthographicCamera", "to_world",
                                                     self.to_world))
        _film_size("OrthographicCamera", self.width, self.height)
        _clip_range("OrthographicCamera", self.near_clip, self.far_clip)

    def sample_rays(self, position) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World-space rays through film positions; see :meth:`PerspectiveCamera.sample_rays`."""
        position = np.asarray(position, dtype=np.float64)
        aspect = self.width / self.height
        local = np.stack([1.0 - 2.0 * position[..., 0],
                          (1.0 - 2.0 * position[..., 1]) / aspect,
                          np.full(position.shape[:-1], self.near_clip)], axis=-1)
        o = local @ self.to_world[:3, :3].T + self.to_world[:3, 3]
        forward = self.to_world[:3, 2] / np.linalg.norm(self.to_world[:3, 2])
        d = np.broadcast_to(forward, o.shape)
        maxt = np.full(position.shape[:-1], self.far_clip - self.near_clip)
        return o, d, maxt


Camera = Union[PerspectiveCamera, OrthographicCamera]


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
class BlinnPhong:
    """Our ``blinnphong`` BSDF (see the module docstring for ``f``).

    Attributes:
        kd: ``diffuse_reflectance``: linear RGB in [0, 1] (a float is grey) or an
            :class:`ImageTexture` with 3 channels.
        ks: ``specular_reflectance``, same types.
        exponent: Blinn exponent ``p >= 0``.
    """

    kd: object = 0.5
    ks: object = 0.04
    exponent: float = 32.0

    def __post_init__(self):
        object.__setattr__(self, "kd", _unit_interval_rgb("BlinnPhong", "kd", self.kd))
        object.__setattr__(self, "ks", _unit_interval_rgb("BlinnPhong", "ks", self.ks))
        if not (isinstance(self.exponent, (int, float)) and math.isfinite(self.exponent)
                and self.exponent >= 0):
            raise ValueError(f"BlinnPhong: exponent={self.exponent!r} is invalid; "
                             "accepted: a finite float >= 0")

    def eval(self, wi, wo, uv) -> np.ndarray:
        """``f(wi, wo) * cos_theta(wo)`` (..., 3) for local-frame (..., 3) directions at ``uv``."""
        return blinnphong_eval(wi, wo, _param(self.kd, uv), _param(self.ks, uv),
                               float(self.exponent))


@dataclass(frozen=True, eq=False)
class Lambertian:
    """Mitsuba's ``diffuse`` BSDF: ``f = kd / pi`` above both horizons.

    Attributes:
        kd: ``reflectance``: linear RGB in [0, 1] (a float is grey) or an
            :class:`ImageTexture` with 3 channels.
    """

    kd: object = 0.5

    def __post_init__(self):
        object.__setattr__(self, "kd", _unit_interval_rgb("Lambertian", "kd", self.kd))

    def eval(self, wi, wo, uv) -> np.ndarray:
        """``kd / pi * cos_theta(wo)`` (..., 3), zero unless both ``cos_theta > 0``.

        Only the z components of ``wi``, ``wo`` are read (as Mitsuba's ``diffuse`` does).
        """
        wi = np.asarray(wi, dtype=np.float64)
        wo = np.asarray(wo, dtype=np.float64)
        kd = np.asarray(_param(self.kd, uv), dtype=np.float64)
        valid = (wi[..., 2] > 0) & (wo[..., 2] > 0)
        return np.where(valid[..., None], kd / np.pi * wo[..., 2:3], 0.0)


Material = Union[BlinnPhong, Lambertian]


@dataclass(frozen=True, eq=False)
class NormalMap:
    """Mitsuba's built-in ``normalmap`` BSDF around the material.

    Attributes:
        texture: (H, W, 3) :class:`ImageTexture` in [0, 1], read raw (``n = 2 t - 1``,
            tangent space relative to ``si.sh_frame``).
        flip_invalid_normals: the plugin option of the same name (default true).
        use_shadowing_function: the plugin option of the same name (default true).
    """

    texture: ImageTexture
    flip_invalid_normals: bool = True
    use_shadowing_function: bool = True

    def __post_init__(self):
        if not isinstance(self.texture, ImageTexture):
            raise TypeError(f"NormalMap: texture must be an ImageTexture, "
                            f"got {type(self.texture).__name__}")
        if self.texture.channels != 3:
            raise ValueError(f"NormalMap: texture must have 3 channels, "
                             f"got {self.texture.channels}")
        for name in ("flip_invalid_normals", "use_shadowing_function"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"NormalMap: {name} must be a bool, got {getattr(self, name)!r}")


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
# The normal map's frame, tangent space
# ---------------------------------------------------------------------------------------
def _normalize(v: np.ndarray) -> np.ndarray:
    """``v / |v|`` along the last axis; NaN for a zero vector (as in float arithmetic)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)


def perturbed_frame(n_tex, wi, flip_invalid_normals: bool = True) -> np.ndarray:
    """The ``normalmap`` plugin's perturbed frame, in tangent space.

    Args:
        n_tex: (..., 3) decoded normal ``2 * texel - 1`` (tangent space, not normalised).
        wi: (..., 3) unit direction towards the viewer, tangent space.
        flip_invalid_normals: mirror ``n`` to ``(-nx, -ny, nz)`` where
            ``cos_theta(wi) * dot(wi, n) <= 0``.

    Returns:
        (..., 3, 3) with columns ``s', t', n'`` (tangent space): ``n' = normalize(n)``,
        ``s' = normalize((1, 0, 0) - n' n'_x)``, ``t' = cross(n', s')``. NaN where ``n`` is
        zero or ``n' = (+-1, 0, 0)``, as in Mitsuba.
    """
    n = np.array(n_tex, dtype=np.float64)
    wi = np.asarray(wi, dtype=np.float64)
    if flip_invalid_normals:
        flip = wi[..., 2] * np.sum(wi * n, axis=-1) <= 0
        n[..., :2] = np.where(flip[..., None], -n[..., :2], n[..., :2])
    n = _normalize(n)
    s = _normalize(np.array([1.0, 0.0, 0.0]) - n * n[..., :1])
    return np.stack([s, np.cross(n, s), n], axis=-1)


def _tan2_from_cos(c: np.ndarray) -> np.ndarray:
    """``tan^2`` of the angle whose cosine is ``c``: ``max(0, 1 - c^2) / c^2`` (Mitsuba's)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.maximum(1.0 - c * c, 0.0) / (c * c)


def shadowing_term(cos_n, cos_wo) -> np.ndarray:
    """Estevez et al.'s terminator term, as ``normalmap`` applies it.

    Args:
        cos_n: (...,) cosine between the perturbed and the unperturbed normal.
        cos_wo: (...,) cosine between ``wo`` and the unperturbed normal.

    Returns:
        (...,) ``G = 2 / (1 + sqrt(1 + a2 tan^2(theta_wo)))``,
        ``a2 = min(0.125 tan^2(theta_n), 1)``; in (0, 1].
    """
    tan2_n = _tan2_from_cos(np.asarray(cos_n, dtype=np.float64))
    tan2_wo = _tan2_from_cos(np.asarray(cos_wo, dtype=np.float64))
    alpha2 = np.minimum(0.125 * tan2_n, 1.0)
    with np.errstate(invalid="ignore"):  # 0 * inf at a flat normal and a grazing wo
        return 2.0 / (1.0 + np.sqrt(1.0 + alpha2 * tan2_wo))


# ---------------------------------------------------------------------------------------
# Shading
# ---------------------------------------------------------------------------------------
#: Film samples :func:`render` shades at once.
_SAMPLES_PER_BAND = 2 ** 18


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, axis=-1)


def _perturbed_directions_world(tbn, n_tex, wi, wo, flip):
    """Formulation 1: the sampled normal goes to world space (TBN), shading happens there.

    Returns ``(wi', wo', cos(n', n), cos(wo, n))``: the directions in the perturbed frame and
    the two cosines the shadowing term needs.
    """
    s, n = tbn[:, 0], tbn[:, 2]
    normal = n_tex @ tbn.T  # TBN n_tex: world-space perturbed normal, unnormalised
    if flip:
        # (-x, -y, z) in tangent space is the reflection of the vector about the n axis.
        bad = _dot(wi, n) * _dot(wi, normal) <= 0
        mirrored = 2.0 * _dot(normal, n)[..., None] * n - normal
        normal = np.where(bad[..., None], mirrored, normal)
    n_p = _normalize(normal)  # the perturbed frame, world space
    s_p = _normalize(s - n_p * _dot(n_p, s)[..., None])
    t_p = np.cross(n_p, s_p)
    frame = np.stack([s_p, t_p, n_p], axis=-1)  # (..., 3, 3), columns s', t', n'
    wi_p = np.einsum("...k,...kj->...j", wi, frame)
    wo_p = np.einsum("...k,...kj->...j", wo, frame)
    return wi_p, wo_p, _dot(n_p, n), _dot(wo, n)


def _perturbed_directions_tangent(tbn, n_tex, wi, wo, flip):
    """Formulation 2: TBN^T takes the view and light directions to tangent space.

    Returns the same four quantities as :func:`_perturbed_directions_world`.
    """
    wi_t = wi @ tbn  # TBN^T wi
    wo_t = wo @ tbn
    frame = perturbed_frame(n_tex, wi_t, flip)
    wi_p = np.einsum("...k,...kj->...j", wi_t, frame)
    wo_p = np.einsum("...k,...kj->...j", wo_t, frame)
    return wi_p, wo_p, frame[..., 2, 2], wo_t[..., 2]


def bsdf_eval(material: Material, normal_map: NormalMap | None, tbn, uv, wi, wo,
              formulation: str = "world") -> np.ndarray:
    """What Mitsuba's ``bsdf.eval(ctx, si, si.to_local(wo))`` returns on the quad's surface.

    Args:
        material: :class:`BlinnPhong` or :class:`Lambertian`.
        normal_map: the :class:`NormalMap` around it, or ``None`` for the bare material.
        tbn: (3, 3) ``si.sh_frame`` as columns ``s, t, n`` (world space, orthonormal,
            right-handed); :func:`quad_frame` for the rectangle.
        uv: (..., 2) texture coordinates.
        wi, wo: (..., 3) unit world-space directions towards the viewer and the light.
        formulation: ``"world"`` or ``"tangent"`` (:data:`FORMULATIONS`); with a normal map
            both give the same value (to rounding), without one there is nothing to choose.

    Returns:
        (..., 3) ``f * cos_theta(wo')``, times the shadowing term if enabled; 0 where ``wo``
        and ``wo'`` lie on different sides of the unperturbed frame.
    """
    _choice("bsdf_eval", "formulation", formulation, FORMULATIONS)
    tbn = np.asarray(tbn, dtype=np.float64)
    if tbn.shape != (3, 3):
        raise ValueError(f"bsdf_eval: tbn must have shape (3, 3), got {tbn.shape}")
    uv = np.asarray(uv, dtype=np.float64)
    wi = np.asarray(wi, dtype=np.float64)
    wo = np.asarray(wo, dtype=np.float64)
    if normal_map is None:
        return material.eval(wi @ tbn, wo @ tbn, uv)  # TBN^T w: local directions
    n_tex = 2.0 * normal_map.texture.eval(uv) - 1.0
    directions = (_perturbed_directions_world if formulation == "world"
                  else _perturbed_directions_tangent)
    with np.errstate(invalid="ignore"):
        wi_p, wo_p, cos_n, cos_wo = directions(tbn, n_tex, wi, wo,
                                               normal_map.flip_invalid_normals)
        value = material.eval(wi_p, wo_p, uv)
        if normal_map.use_shadowing_function:
            value = value * shadowing_term(cos_n, cos_wo)[..., None]
        same_side = cos_wo * wo_p[..., 2] > 0
    return np.where(same_side[..., None], value, 0.0)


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
    k = samples_per_axis
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"render: samples_per_axis={k!r} is invalid; accepted: an integer >= 1")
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
