"""The ground floor: helpers every room uses, written once.

* :func:`atomic_write`: write a file through a temporary beside it and a rename, so that a
  reader never sees a partial file and a failed write leaves the old one untouched.
* :func:`check_integer`, :func:`check_choice` and :class:`Checks` (the same, plus reals and
  arrays, bound to a module): the package's argument checks, whose messages name the function
  a user called, the parameter, the value received and what is accepted.
* :func:`one_line`: an exception (or any text) as one line of text, for the command line.
* :func:`as_image`, :func:`channels3`: the check and the view shared by the image modules.
* :func:`shipped_scenes_dir`: where the shipped scenes are (checkout or installed wheel).

Imports nothing of the package and nothing of Mitsuba.
"""
from __future__ import annotations

import contextlib
import errno
import math
import os
import secrets
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = ["ArgumentTypeError", "Checks", "as_image", "atomic_write", "channels3", "check_choice",
           "check_integer", "first_index", "one_line", "shipped_scenes_dir"]


def one_line(error, *, with_type: bool = False) -> str:
    """``error`` (an exception or a string) as one line: runs of white space become one space.

    An exception with an empty message gives its type's name; ``with_type=True`` prefixes
    the type's name to a non-empty message (``"ValueError: ..."``).
    """
    text = " ".join(str(error).split())
    if isinstance(error, BaseException):
        name = type(error).__name__
        if not text:
            return name
        if with_type:
            return f"{name}: {text}"
    return text


def atomic_write(path, write: Callable[[object], None]) -> Path:
    """Call ``write(fileobj)`` on a fresh temporary file beside ``path``, then rename it.

    The temporary file is created with ``O_EXCL`` and mode ``0o666`` filtered by the umask
    (so the result has the permissions of an ordinary new file). On any exception, including
    KeyboardInterrupt, it is removed and the exception re-raised; ``path`` is untouched.
    """
    path = Path(path)
    directory = path.parent
    if not directory.is_dir():
        raise FileNotFoundError(errno.ENOENT, f"output directory does not exist (writing {path})",
                                str(directory))
    tmp = directory / f".{path.name}.{secrets.token_hex(6)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as fileobj:
            write(fileobj)
            fileobj.flush()
            os.fsync(fileobj.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def as_image(image, name: str, func: str) -> np.ndarray:
    """``image`` as a real (float or int) array of shape (H, W) or (H, W, C); else raise."""
    arr = np.asarray(image)
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.floating)
                                 or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{func}: {name} must hold real numbers; got dtype {arr.dtype}")
    if arr.ndim not in (2, 3) or arr.shape[0] == 0 or arr.shape[1] == 0 or \
            (arr.ndim == 3 and arr.shape[2] == 0):
        raise ValueError(f"{func}: {name} must have shape (H, W) or (H, W, C) with H, W, C >= 1;"
                         f" got shape {arr.shape}")
    return arr


def channels3(arr: np.ndarray) -> np.ndarray:
    """View (H, W) as (H, W, 1)."""
    return arr[:, :, None] if arr.ndim == 2 else arr



def first_index(mask: np.ndarray) -> tuple[int, ...]:
    """Index (one int per axis) of the first true element of ``mask``, in C order."""
    return tuple(int(i) for i in np.argwhere(mask)[0])


class ArgumentTypeError(TypeError, ValueError):
    """An argument of the wrong type: a ``TypeError`` that is also a ``ValueError``, so that
    callers catching bad input as ``ValueError`` (the command line does) catch it too."""


def check_integer(where: str, name: str, value, *, low: int | None = None) -> int:
    """``value`` as an ``int``: an integer (not a bool), ``>= low`` if given.

    The one integer check of the package; messages read
    ``"{where}: {name} must be an integer >= {low}; got {value!r}"``.

    Raises:
        ArgumentTypeError: not an integer. ValueError: below ``low``.
    """
    bound = "" if low is None else f" >= {low}"
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ArgumentTypeError(f"{where}: {name} must be an integer{bound}; got {value!r}")
    if low is not None and value < low:
        raise ValueError(f"{where}: {name} must be an integer{bound}; got {value!r}")
    return int(value)


def check_choice(where: str, name: str, value, accepted: tuple):
    """``value``, which must be one of ``accepted``: the one choice check of the package;
    messages read ``"{where}: {name} must be one of {accepted}; got {value!r}"``.

    Raises:
        ValueError: ``value`` is not in ``accepted`` (a str compared with str choices only).
    """
    if not isinstance(value, type(accepted[0])) or value not in accepted:
        raise ValueError(f"{where}: {name} must be one of {tuple(accepted)}; got {value!r}")
    return value


class Checks:
    """The argument checks of the module named ``module``; ``func`` is the checking function's
    name and ``name`` the parameter's."""

    def __init__(self, module: str):
        self.module = module

    def fail(self, func: str, message: str) -> ValueError:
        """The ``ValueError`` ``"{module}.{func}(): {message}"`` (returned, not raised)."""
        return ValueError(f"{self.module}.{func}(): {message}")

    def one_of(self, func: str, name: str, value, accepted: tuple):
        """``value``, which must be one of ``accepted`` (:func:`check_choice`)."""
        return check_choice(f"{self.module}.{func}()", name, value, accepted)

    def integer(self, func: str, name: str, value, *, low: int | None = None) -> int:
        """``value`` as an int, ``>= low`` if given (:func:`check_integer`)."""
        return check_integer(f"{self.module}.{func}()", name, value, low=low)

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


def shipped_scenes_dir() -> Path:
    """The folder of the shipped scenes (XML, textures, meshes, models).

    In a source checkout (an editable install) it is the repository's ``scenes/``; in an
    installed wheel the same files travel as the package data ``mi_normalmap/scenes_data``.
    """
    package = Path(__file__).resolve().parent
    checkout = package.parent / "scenes"
    if (checkout / "brickwall.xml").is_file():
        return checkout
    return package / "scenes_data"
