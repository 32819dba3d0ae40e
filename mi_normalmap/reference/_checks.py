"""Argument checks of the reference's scene descriptions: messages name the class, the field,
the value and what is accepted.
"""
from __future__ import annotations

import numpy as np

from .._util import check_choice


def _choice(owner: str, name: str, value, accepted: tuple[str, ...]) -> str:
    return check_choice(owner, name, value, accepted)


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
