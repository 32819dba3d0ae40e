"""Argument checks shared by the numpy modules :mod:`.encoding` and :mod:`.maps`.

A module makes one :class:`Checks` with its qualified name (``_check =
Checks("mi_normalmap.maps")``); every message then starts with the function a user called
(``mi_normalmap.maps.height_to_normal(): ...``) and names the parameter, the value received
and what is accepted. A check returns the checked value; :meth:`Checks.fail` returns its
``ValueError`` for the caller to raise.

Pure numpy on the ground floor: this module imports nothing of the package.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["Checks", "first_index"]


def first_index(mask: np.ndarray) -> tuple[int, ...]:
    """Index (one int per axis) of the first true element of ``mask``, in C order."""
    return tuple(int(i) for i in np.argwhere(mask)[0])


class Checks:
    """The argument checks of the module named ``module``; ``func`` is the checking function's
    name and ``name`` the parameter's."""

    def __init__(self, module: str):
        self.module = module

    def fail(self, func: str, message: str) -> ValueError:
        """The ``ValueError`` ``"{module}.{func}(): {message}"`` (returned, not raised)."""
        return ValueError(f"{self.module}.{func}(): {message}")

    def one_of(self, func: str, name: str, value, accepted: tuple):
        """``value``, which must be one of ``accepted`` (else ``ValueError``)."""
        if value not in accepted:
            raise self.fail(func, f"{name} must be one of {accepted}; got {value!r}")
        return value

    def real(self, func: str, name: str, value, *, low=None, low_open=False) -> float:
        """``value`` as a finite float, optionally ``>= low`` (``> low`` if ``low_open``).

        Raises:
            TypeError: ``value`` is not a real number (a string, ``None``, a complex number...).
            ValueError: it is not finite, or below the bound.
        """
        try:
            if isinstance(value, (str, bytes)):
                raise TypeError
            v = float(value)
        except (TypeError, ValueError):
            raise TypeError(f"{self.module}.{func}(): {name} must be a real number; "
                            f"got {value!r}") from None
        if not math.isfinite(v):
            raise self.fail(func, f"{name} must be a finite real number; got {value!r}")
        if low is not None and (v <= low if low_open else v < low):
            raise self.fail(func, f"{name} must be {'>' if low_open else '>='} {low}; "
                                  f"got {value!r}")
        return v

    def real_dtype(self, func: str, name: str, arr: np.ndarray) -> np.ndarray:
        """``arr``, whose dtype must be an integer or a float one (else ``TypeError``)."""
        if arr.dtype.kind not in "iuf":
            raise TypeError(f"{self.module}.{func}(): {name} must be a real-valued array; "
                            f"got dtype {arr.dtype}")
        return arr

    def finite(self, func: str, name: str, arr: np.ndarray) -> np.ndarray:
        """``arr`` as float64, every element of which must be finite (else ``ValueError``,
        with the count of non-finite elements and the first of them)."""
        arr = arr.astype(np.float64)
        bad = ~np.isfinite(arr)
        if bad.any():
            idx = first_index(bad)
            raise self.fail(func, f"{name} must be finite; got {int(bad.sum())} non-finite "
                                  f"value(s), the first {arr[idx]} at index {idx}")
        return arr

    def unit_interval(self, func: str, name: str, arr: np.ndarray) -> np.ndarray:
        """``arr``, every element of which must lie in ``[0, 1]`` (else ``ValueError``, with
        the count of elements outside and the first of them)."""
        out = (arr < 0.0) | (arr > 1.0)
        if out.any():
            idx = first_index(out)
            raise self.fail(func, f"{name} must lie in [0, 1]; got {int(out.sum())} value(s) "
                                  f"outside, the first {arr[idx]} at index {idx}")
        return arr
