"""The unknown: a raw normal map (RGB ``n * 0.5 + 0.5``) and its slopes parametrisation.

The optimiser's variables are per-texel slopes ``s = (sx, sy)`` with ``n = normalize(-sx, -sy,
1)``: every value is a valid upward normal, so no constraint or renormalisation is needed
(docs/recovery.md compares it with an unnormalised vector and a height field).
"""
from __future__ import annotations

import numpy as np

from ..textures.encoding import angle_between

__all__ = ["angular_error_deg", "rgb_channels", "rgb_from_slopes", "slopes_from_rgb"]


def slopes_from_rgb(rgb: np.ndarray, max_slope: float = 20.0) -> np.ndarray:
    """Raw texel RGB ``(H, W, 3)`` -> slopes ``(H, W, 2)`` (``n.z`` clamped to > 0)."""
    n = np.asarray(rgb, dtype=np.float64)[..., :3] * 2.0 - 1.0
    nz = np.maximum(n[..., 2], 1.0 / max_slope)
    return np.clip(-n[..., :2] / nz[..., None], -max_slope, max_slope).astype(np.float32)


def rgb_from_slopes(s: np.ndarray) -> np.ndarray:
    """Slopes ``(H, W, 2)`` -> raw texel RGB ``(H, W, 3)`` float32."""
    s = np.asarray(s, dtype=np.float64)
    n = np.concatenate([-s, np.ones(s.shape[:-1] + (1,))], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return (n * 0.5 + 0.5).astype(np.float32)


def angular_error_deg(rgb, truth_rgb) -> np.ndarray:
    """Per-texel angle (degrees) between two raw maps of the same convention, ``(H, W)``."""
    a = np.asarray(rgb, dtype=np.float64)[..., :3] * 2.0 - 1.0
    b = np.asarray(truth_rgb, dtype=np.float64)[..., :3] * 2.0 - 1.0
    if a.shape != b.shape:
        raise ValueError(f"angular_error_deg: the maps' shapes differ: {a.shape} vs {b.shape}")
    return np.degrees(angle_between(a, b))


def rgb_channels(rgb: np.ndarray, channels: int) -> np.ndarray:
    rgb = np.asarray(rgb, np.float32)
    if channels == 4:
        rgb = np.concatenate([rgb, np.ones(rgb.shape[:2] + (1,), np.float32)], axis=2)
    return rgb
