"""How the optimiser parametrises the normal map: slopes, an unnormalised vector, or a height.

Every parametrisation maps an unconstrained float array ``x`` to unit, front-facing texel
normals ``n`` (map space: the texel's raw ``(2 r - 1, 2 g - 1, 2 b - 1)`` frame), written as
``rgb = n * 0.5 + 0.5``:

* ``"slopes"`` (the default): 2 per texel, ``n = normalize(-sx, -sy, 1)``. Valid and
  front-facing for every ``x``; a flat map is ``x = 0``; the gradient never vanishes.
* ``"vector"``: 3 per texel, ``n = v / |v|`` (the forward pass normalises). Scale-free, so
  Adam's steps shrink as ``|v|`` grows; ``v`` may cross ``z <= 0`` (a back-facing texel, which
  the plugin then handles as its ``flip_invalid_normals`` says) and its gradient is
  tangential only.
* ``"height"``: 1 per texel *corner* (an ``(H + 1, W + 1)`` grid, in units of a texel's
  width): the slopes of texel ``(r, c)`` are the mean corner differences::

      dh/dcol = ((h[r, c+1] - h[r, c]) + (h[r+1, c+1] - h[r+1, c])) / 2
      dh/drow = ((h[r+1, c] - h[r, c]) + (h[r+1, c+1] - h[r, c+1])) / 2
      sx = dh/dcol,  sy = -dh/drow ("opengl": +y up the picture) or +dh/drow ("directx")

  and ``n = normalize(-sx, -sy, 1)`` (the relation of
  :func:`mi_normalmap.textures.height_to_normal`). Integrable by construction: a map that is
  not the gradient of a height (noise, cut mortar steps) cannot be represented exactly.
  A starting map is integrated by least squares (conjugate gradients, numpy).
* ``"height+slopes"``: 3 per texel corner: the height above plus a residual slope field
  (stored at each texel's top-left corner, scaled by :data:`RESIDUAL_SCALE`), so any map is
  representable; the optimiser starts from the start map's integrable projection with a zero
  residual. A prior, not a free lunch: it wins where the truth is integrable (maps baked from
  heights or geometry) and loses where it is not (``docs/recovery.md``, "Priors").

``"auto"`` (the default of :func:`~.optimize.recover_normal_map`) is not a parametrisation of
its own: it chooses ``"height+slopes"`` or ``"slopes"`` from the *start map* (photometric
stereo, the search, or the user's map; never the truth) by :func:`non_integrability`, the share
of the start's slope energy that no height field explains (:func:`choose_parametrisation`).

``docs/recovery.md`` compares them (error against time on diffuse and Blinn-Phong data).
All arrays here are ``(rows, cols, C)`` numpy float32 on the host and flat ``mi.Float``
(row-major, C per element) on the device.
"""
from __future__ import annotations

import numpy as np

from .maps import rgb_from_slopes, slopes_from_rgb

__all__ = ["PARAMETRISATIONS", "INTEGRABLE_BELOW", "choose_parametrisation",
           "non_integrability", "parametrisation"]

PARAMETRISATIONS = ("slopes", "vector", "height", "height+slopes")

#: :func:`choose_parametrisation` picks ``"height+slopes"`` when the start map's
#: :func:`non_integrability` is below this, else ``"slopes"``. Measured (``docs/recovery.md``,
#: "Choosing the prior from the data"): starts of height-made maps 0.02 to 0.13, starts of
#: curl fields 0.86 to 0.97; 0.35 is about their geometric middle.
INTEGRABLE_BELOW = 0.35

#: Below this rms slope the start map carries no shape to judge (a flat start): ``"slopes"``.
_FLAT_RMS_SLOPE = 1e-3

#: How much slower (per optimiser step) the residual slopes of ``"height+slopes"`` move than
#: the height's own slopes.
RESIDUAL_SCALE = 0.25



class _Slopes:
    name = "slopes"
    channels = 2
    corners = False

    def __init__(self, convention: str):
        self.convention = convention

    def grid(self, size):
        """The parameter grid's ``(rows, cols)`` for a map level of ``size``."""
        return tuple(size)

    def from_rgb(self, rgb: np.ndarray) -> np.ndarray:
        return slopes_from_rgb(rgb)

    def to_rgb(self, x: np.ndarray) -> np.ndarray:
        return rgb_from_slopes(x)

    def start(self, rgb: np.ndarray) -> np.ndarray:
        """The optimiser's starting parameters for a starting map (:meth:`from_rgb` here)."""
        return self.from_rgb(rgb)

    def normals_dr(self, mi, dr, x, size):
        """Flat parameters at the map's grid -> (nx, ny, nz) ``mi.Float`` per texel."""
        i = dr.arange(mi.UInt32, size[0] * size[1])
        sx = dr.gather(mi.Float, x, 2 * i)
        sy = dr.gather(mi.Float, x, 2 * i + 1)
        inv = dr.rsqrt(sx * sx + sy * sy + 1.0)
        return -sx * inv, -sy * inv, inv


class _Vector(_Slopes):
    name = "vector"
    channels = 3

    def from_rgb(self, rgb: np.ndarray) -> np.ndarray:
        n = np.asarray(rgb, np.float64)[..., :3] * 2.0 - 1.0
        norm = np.linalg.norm(n, axis=-1, keepdims=True)
        n = np.where(norm > 1e-6, n / np.maximum(norm, 1e-12), [0.0, 0.0, 1.0])
        return n.astype(np.float32)

    def to_rgb(self, x: np.ndarray) -> np.ndarray:
        n = np.asarray(x, np.float64)
        norm = np.linalg.norm(n, axis=-1, keepdims=True)
        n = np.where(norm > 1e-12, n / np.maximum(norm, 1e-30), [0.0, 0.0, 1.0])
        return (n * 0.5 + 0.5).astype(np.float32)

    def normals_dr(self, mi, dr, x, size):
        i = dr.arange(mi.UInt32, size[0] * size[1])
        v = [dr.gather(mi.Float, x, 3 * i + c) for c in range(3)]
        n2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
        inv = dr.rsqrt(dr.maximum(n2, 1e-20))
        return v[0] * inv, v[1] * inv, v[2] * inv


class _Height(_Slopes):
    name = "height"
    channels = 1
    corners = True

    def __init__(self, convention: str):
        super().__init__(convention)
        self.ysign = -1.0 if convention == "opengl" else 1.0

    def grid(self, size):
        return (size[0] + 1, size[1] + 1)

    def slopes(self, h: np.ndarray) -> np.ndarray:
        """Corner heights ``(H + 1, W + 1[, 1])`` -> slopes ``(H, W, 2)`` (module docstring)."""
        h = np.asarray(h, np.float64).reshape(h.shape[0], h.shape[1])
        d_col = 0.5 * ((h[:-1, 1:] - h[:-1, :-1]) + (h[1:, 1:] - h[1:, :-1]))
        d_row = 0.5 * ((h[1:, :-1] - h[:-1, :-1]) + (h[1:, 1:] - h[:-1, 1:]))
        return np.stack([d_col, self.ysign * d_row], axis=-1)

    def _adjoint(self, s: np.ndarray) -> np.ndarray:
        """The transpose of :meth:`slopes` (slopes -> corner heights)."""
        H, W = s.shape[:2]
        a = 0.5 * s[..., 0]
        b = 0.5 * self.ysign * s[..., 1]
        g = np.zeros((H + 1, W + 1))
        g[:-1, 1:] += a
        g[:-1, :-1] -= a
        g[1:, 1:] += a
        g[1:, :-1] -= a
        g[1:, :-1] += b
        g[:-1, :-1] -= b
        g[1:, 1:] += b
        g[:-1, 1:] -= b
        return g

    def from_rgb(self, rgb: np.ndarray, iterations: int = 400) -> np.ndarray:
        """Least-squares heights whose slopes best match the map's (conjugate gradients on
        the normal equations; the mean height is fixed at 0)."""
        s = slopes_from_rgb(rgb).astype(np.float64)
        h = np.zeros((s.shape[0] + 1, s.shape[1] + 1))
        r = self._adjoint(s) - self._adjoint(self.slopes(h))
        p = r.copy()
        rr = float(np.sum(r * r))
        for _ in range(iterations):
            if rr < 1e-20:
                break
            ap = self._adjoint(self.slopes(p))
            alpha = rr / max(float(np.sum(p * ap)), 1e-30)
            h += alpha * p
            r -= alpha * ap
            rr_new = float(np.sum(r * r))
            p = r + (rr_new / rr) * p
            rr = rr_new
        h -= h.mean()
        return h[..., None].astype(np.float32)

    def to_rgb(self, x: np.ndarray) -> np.ndarray:
        return rgb_from_slopes(self.slopes(x))

    def _height_slopes_dr(self, mi, dr, x, size):
        """``(sx, sy, k00)`` per texel on the device: the corner heights' slopes and the
        flat index of the texel's top-left corner's first value (``channels`` per corner)."""
        rows, cols = size
        i = dr.arange(mi.UInt32, rows * cols)
        r = i // cols
        c = i - r * cols
        w, k = cols + 1, self.channels
        k00, k01 = k * (r * w + c), k * (r * w + c + 1)
        k10, k11 = k * ((r + 1) * w + c), k * ((r + 1) * w + c + 1)
        h00, h01 = dr.gather(mi.Float, x, k00), dr.gather(mi.Float, x, k01)
        h10, h11 = dr.gather(mi.Float, x, k10), dr.gather(mi.Float, x, k11)
        sx = 0.5 * ((h01 - h00) + (h11 - h10))
        sy = (0.5 * self.ysign) * ((h10 - h00) + (h11 - h01))
        return sx, sy, k00

    def normals_dr(self, mi, dr, x, size):
        sx, sy, _ = self._height_slopes_dr(mi, dr, x, size)
        inv = dr.rsqrt(sx * sx + sy * sy + 1.0)
        return -sx * inv, -sy * inv, inv


class _HeightSlopes(_Height):
    """``"height+slopes"``: the height's slopes plus a residual slope field that moves
    :data:`RESIDUAL_SCALE` times as fast (module docstring)."""
    name = "height+slopes"
    channels = 3

    def split(self, x: np.ndarray):
        x = np.asarray(x, np.float64)
        return x[..., :1], RESIDUAL_SCALE * x[:-1, :-1, 1:3]

    def from_rgb(self, rgb: np.ndarray, iterations: int = 400) -> np.ndarray:
        h = super().from_rgb(rgb, iterations)
        x = np.zeros(h.shape[:2] + (3,), np.float32)
        x[..., 0] = h[..., 0]
        resid = (slopes_from_rgb(rgb).astype(np.float64) - self.slopes(h)) / RESIDUAL_SCALE
        x[:-1, :-1, 1:3] = resid
        return x

    def start(self, rgb: np.ndarray) -> np.ndarray:
        """The starting point: the start map projected onto heights (its best integrable
        fit), the residual zero: the projection drops the start's non-integrable speckle,
        and the residual slopes can grow back only what the images ask for."""
        x = self.from_rgb(rgb)
        x[..., 1:3] = 0.0
        return x

    def to_rgb(self, x: np.ndarray) -> np.ndarray:
        h, resid = self.split(x)
        return rgb_from_slopes(self.slopes(h) + resid)

    def normals_dr(self, mi, dr, x, size):
        sx, sy, k00 = self._height_slopes_dr(mi, dr, x, size)
        sx = sx + RESIDUAL_SCALE * dr.gather(mi.Float, x, k00 + 1)
        sy = sy + RESIDUAL_SCALE * dr.gather(mi.Float, x, k00 + 2)
        inv = dr.rsqrt(sx * sx + sy * sy + 1.0)
        return -sx * inv, -sy * inv, inv


def non_integrability(rgb: np.ndarray, convention: str) -> float:
    """How far a raw map ``(H, W, 3)`` is from the gradient of any height field, in [0, 1].

    ``sqrt(sum |s - grad h|^2 / sum |s|^2)`` over all texels, with ``s`` the map's slopes and
    ``h`` their least-squares corner heights (the ``"height"`` parametrisation's stencil and
    fit, so 0 means exactly representable by it). An energy ratio, not a per-texel median:
    a few speckled texels (a glossy start's outliers) barely move it, while a curl field
    spread over the whole map gives nearly 1. ``nan`` for a (nearly) flat map."""
    h_param = _Height(convention)
    s = slopes_from_rgb(rgb).astype(np.float64)
    energy = float(np.sum(s * s))
    if energy <= (_FLAT_RMS_SLOPE ** 2) * s.shape[0] * s.shape[1]:
        return float("nan")
    r = s - h_param.slopes(h_param.from_rgb(rgb))
    return float(np.sqrt(np.sum(r * r) / energy))


def choose_parametrisation(rgb: np.ndarray, convention: str) -> tuple[str, float]:
    """``("height+slopes" or "slopes", non_integrability)`` for a start map: the integrable
    prior where the start is close to a height field (:data:`INTEGRABLE_BELOW`), the exact
    per-texel slopes otherwise, and for a flat start (nothing to judge: ``nan``)."""
    ratio = non_integrability(rgb, convention)
    name = "height+slopes" if ratio < INTEGRABLE_BELOW else "slopes"   # nan -> slopes
    return name, ratio


def parametrisation(name: str, convention: str):
    """The parametrisation ``name`` (one of :data:`PARAMETRISATIONS`) for a map of
    ``convention``; ``ValueError`` naming the accepted values otherwise."""
    table = {"slopes": _Slopes, "vector": _Vector, "height": _Height,
             "height+slopes": _HeightSlopes}
    if name not in table:
        raise ValueError(f"recover_normal_map: parametrisation={name!r}; accepted: "
                         f"{', '.join(PARAMETRISATIONS)}")
    return table[name](convention)
