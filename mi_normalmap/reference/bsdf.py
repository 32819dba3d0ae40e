"""The reference BSDF side: Blinn-Phong, Lambertian, Mitsuba's ``normalmap`` around them
(perturbed frame, flip of invalid normals, shadowing term), evaluated in world or tangent space.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Union

import numpy as np

from ._checks import _choice, _vector
from .textures import ImageTexture, _param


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


#: Shading formulations of :func:`bsdf_eval` and :func:`~mi_normalmap.reference.scene.shade`.
FORMULATIONS = ("world", "tangent")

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
