"""Optional joint unknowns of a recovery: per-texel albedo, a global specular reflectance and
a global exponent of the ``tangentnormalmap``'s nested BSDF.

Each is optimised as an unconstrained float ``z`` mapped to a valid value by construction:

=============  ==========================================  ==============================
name           the nested BSDF's parameter                 value (valid for every ``z``)
=============  ==========================================  ==============================
``albedo``     ``diffuse_reflectance`` (``blinnphong``) or   ``sigmoid(z)`` in (0, 1), per
               ``reflectance`` (``diffuse``): a ``bitmap``   texel and channel, at the
               texture (its resolution is the albedo's)      bitmap's resolution
``specular``   ``specular_reflectance``: a constant          ``softplus(z) > 0`` (grey or
               (float or RGB)                                RGB, as the scene holds it)
``exponent``   ``exponent``: a constant                      ``exp(z) > 0``
=============  ==========================================  ==============================

The scene's values are the starting point (an albedo clipped to [0.01, 0.99] first, where
the sigmoid's slope is not negligible). :func:`resolve_unknowns` checks the names against the
scene's BSDF and raises a one-line ``ValueError`` naming what is missing.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["UNKNOWNS", "Unknown", "resolve_unknowns", "parse_unknowns"]

#: Names accepted by ``recover_normal_map(unknowns=...)`` and ``--recover``.
UNKNOWNS = ("albedo", "specular", "exponent")

_KEYS = {
    "albedo": ("nested_bsdf.diffuse_reflectance", "nested_bsdf.reflectance"),
    "specular": ("nested_bsdf.specular_reflectance",),
    "exponent": ("nested_bsdf.exponent",),
}
_TRANSFORM = {"albedo": "sigmoid", "specular": "softplus", "exponent": "exp"}


def parse_unknowns(value) -> tuple[str, ...]:
    """``None`` / ``""`` / ``"albedo,exponent"`` / a sequence -> a tuple of known names, in
    :data:`UNKNOWNS` order, no repeats; ``ValueError`` for an unknown name."""
    if value is None:
        return ()
    names = [v.strip() for v in value.split(",")] if isinstance(value, str) else list(value)
    names = [n for n in names if n != ""]
    for n in names:
        if n not in UNKNOWNS:
            raise ValueError(f"unknowns: {n!r} is not a recoverable parameter; accepted: "
                             f"{', '.join(UNKNOWNS)}")
    return tuple(n for n in UNKNOWNS if n in names)


@dataclass
class Unknown:
    """One joint unknown: its ``name``, the ``key`` in ``mi.traverse(bsdf)``, the transform
    and the host ``shape`` of its value (``(H, W, C)`` for the albedo, ``(C,)`` else)."""

    name: str
    key: str
    transform: str
    shape: tuple
    kind: str            # "tensor", "float" or "color"

    # -- host side -----------------------------------------------------------------------
    def value_of(self, z: np.ndarray) -> np.ndarray:
        """Unconstrained ``z`` -> the valid value (numpy float64)."""
        z = np.asarray(z, np.float64)
        if self.transform == "sigmoid":
            return 1.0 / (1.0 + np.exp(-z))
        if self.transform == "softplus":
            return np.where(z > 20.0, z, np.log1p(np.exp(np.minimum(z, 20.0))))
        return np.exp(z)

    def z_of(self, value: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`value_of` (values clipped into its range first)."""
        v = np.asarray(value, np.float64)
        if self.transform == "sigmoid":
            v = np.clip(v, 0.01, 0.99)
            return np.log(v / (1.0 - v)).astype(np.float32)
        if self.transform == "softplus":
            v = np.maximum(v, 1e-4)
            return np.where(v > 20.0, v, np.log(np.expm1(np.minimum(v, 20.0)))).astype(
                np.float32)
        return np.log(np.maximum(v, 1e-4)).astype(np.float32)

    # -- device side ---------------------------------------------------------------------
    def apply(self, mi, dr, params, z) -> None:
        """Write ``value(z)`` (flat ``mi.Float``, differentiable) into ``params[key]``."""
        if self.transform == "sigmoid":
            v = dr.rcp(1.0 + dr.exp(-z))
        elif self.transform == "softplus":
            v = dr.select(z > 20.0, z, dr.log(1.0 + dr.exp(dr.minimum(z, 20.0))))
        else:
            v = dr.exp(z)
        if self.kind == "tensor":
            params[self.key] = mi.TensorXf(v, self.shape)
        elif self.kind == "color":
            params[self.key] = dr.unravel(mi.Color3f, v)
        else:
            params[self.key] = v

    def current(self, params) -> np.ndarray:
        """The scene's value now (host, ``shape``)."""
        return np.array(params[self.key], np.float64).reshape(self.shape)


def _entry(params, base: str):
    for suffix in (".data", ".value"):
        if base + suffix in params:
            return base + suffix, suffix
    return None, None


def resolve_unknowns(params, names, nested_type: str = "the nested BSDF") -> list[Unknown]:
    """The :class:`Unknown` objects for ``names`` (validated by :func:`parse_unknowns`) in
    the ``tangentnormalmap``'s parameters ``params`` (``mi.traverse(bsdf)``)."""
    import mitsuba as mi

    out = []
    for name in parse_unknowns(names):
        key = suffix = None
        for base in _KEYS[name]:
            key, suffix = _entry(params, base)
            if key is not None:
                break
        if key is None:
            wanted = " or ".join(b.split(".", 1)[1] for b in _KEYS[name])
            raise ValueError(f"unknowns: {name!r} cannot be recovered: {nested_type} has no "
                             f"{wanted} parameter; accepted for this scene: "
                             f"{', '.join(_available(params)) or 'none (normals only)'}")
        value = params[key]
        if name == "albedo":
            if suffix != ".data":
                raise ValueError(f"unknowns: 'albedo' is per texel, but the scene's "
                                 f"{key.split('.')[1]} is a constant; accepted: a bitmap "
                                 f"texture (its resolution is the recovered albedo's)")
            if not isinstance(value, mi.TensorXf):
                raise ValueError(f"unknowns: the scene's albedo bitmap is stored as integers "
                                 f"({type(value).__name__}); accepted: a float texture "
                                 f"(an EXR, or data given as floats)")
            shape, kind = tuple(int(s) for s in value.shape), "tensor"
        else:
            if suffix != ".value":
                raise ValueError(f"unknowns: {name!r} is a global value, but the scene's "
                                 f"{key.split('.')[1]} is a texture; accepted: a constant")
            arr = np.array(value, np.float64).ravel()
            kind = "color" if isinstance(value, mi.Color3f) else "float"
            shape = (arr.size,)
        out.append(Unknown(name, key, _TRANSFORM[name], shape, kind))
    return out


def _available(params) -> list[str]:
    names = []
    for name in UNKNOWNS:
        for base in _KEYS[name]:
            key, suffix = _entry(params, base)
            if key is not None and (suffix == ".data") == (name == "albedo"):
                names.append(name)
                break
    return names
