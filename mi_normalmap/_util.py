"""The ground floor: helpers every room uses, written once.

* :func:`atomic_write`: write a file through a temporary beside it and a rename, so that a
  reader never sees a partial file and a failed write leaves the old one untouched.
* :func:`check_integer`, :func:`check_choice` and :class:`Checks` (the same, plus reals and
  arrays, bound to a module): the package's argument checks, whose messages name the function
  a user called, the parameter, the value received and what is accepted.
* :func:`check_writable`: an output path can be written, checked before the work.
* :func:`available_memory`: what this process may still allocate.
* :func:`one_line`: an exception (or any text) as one line of text, for the command line.
* :func:`as_image`, :func:`channels3`: the check and the view shared by the image modules.
* :func:`shipped_scenes_dir`: where the shipped scenes are (checkout or installed wheel).
* :func:`stage`, :func:`recording`, :func:`format_times`: wall time per named stage of a
  command (parse, tangents, split, write), printed by ``--timings``.

Imports nothing of the package and nothing of Mitsuba.
"""
from __future__ import annotations

import contextlib
import errno
import math
import os
import re
import secrets
import stat
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = ["ArgumentTypeError", "Checks", "as_image", "atomic_write", "available_memory",
           "channels3", "check_choice", "check_integer", "check_writable",
           "clean_stale_temporaries", "clean_stale_temporaries_in", "first_index",
           "format_times", "one_line", "recording", "shipped_scenes_dir", "stage"]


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


#: Temporaries of :func:`atomic_write`: ``.NAME.PID.RANDOM.tmp`` (NAME possibly shortened).
_TMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>[0-9]+)\.[0-9a-f]{12}\.tmp$")
#: A temporary older than this is stale even when its writer's pid is alive (pid reuse).
STALE_TMP_AGE_S = 24 * 3600


def _name_max(directory: Path) -> int:
    try:
        return int(os.pathconf(directory, "PC_NAME_MAX"))
    except (OSError, ValueError, AttributeError):
        return 255


def _tmp_prefix(name: str, limit: int) -> str:
    """``name`` shortened (at a UTF-8 character boundary) so that ``.PREFIX.PID.HEX.tmp`` fits
    in ``limit`` bytes; the shortened prefix gets ``~`` so it cannot equal another name."""
    room = limit - len(f"..{2 ** 22}.{'0' * 12}.tmp".encode())  # pids stay below 2**22 on Linux
    raw = name.encode("utf-8", "surrogateescape")
    if len(raw) <= room:
        return name
    return raw[:room - 1].decode("utf-8", "ignore") + "~"


def _pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this machine. A zombie (killed, not yet reaped: in a
    container whose init does not reap orphans it stays so) counts as dead: it writes nothing
    more."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        pass
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().rpartition(b")")[2].split()[:1]
    except FileNotFoundError:
        return not os.path.isdir("/proc/self")  # procfs: it ended just now; else unknown
    except OSError:
        return True
    return state not in ([b"Z"], [b"X"])


def clean_stale_temporaries(path) -> list[Path]:
    """Remove the temporaries :func:`atomic_write` left beside ``path`` in a killed run.

    Only files named like ours for this very ``path`` (``.NAME.PID.RANDOM.tmp``) are touched,
    and only those whose writer (``PID``) is no longer running on this machine, or that are
    older than :data:`STALE_TMP_AGE_S`. Returns the files removed; never raises for a file
    that vanished or could not be removed.
    """
    path = Path(path)
    return _remove_stale(path.parent, _tmp_prefix(path.name, _name_max(path.parent)))


def clean_stale_temporaries_in(directory) -> list[Path]:
    """:func:`clean_stale_temporaries` for every name at once: remove the stale temporaries
    of :func:`atomic_write` in ``directory`` (one scan; for a writer that writes many files
    into a folder it owns, such as a sweep, instead of a scan per file)."""
    return _remove_stale(Path(directory), None)


def _remove_stale(directory: Path, prefix: str | None) -> list[Path]:
    removed = []
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return removed
    now = time.time()
    for entry in entries:
        m = _TMP.match(entry.name)
        if not m or (prefix is not None and m["name"] != prefix) or \
                int(m["pid"]) == os.getpid():
            continue
        try:
            st = entry.stat(follow_symlinks=False)
            if not stat.S_ISREG(st.st_mode):
                continue
            if _pid_alive(int(m["pid"])) and now - st.st_mtime < STALE_TMP_AGE_S:
                continue
            os.unlink(entry.path)
            removed.append(Path(entry.path))
        except OSError:
            continue
    return removed


def _can_create_in(folder: Path) -> bool:
    """Whether a file can be created in ``folder`` (tried: permissions say too little for
    root or on a read-only mount); the probe is one of our temporaries, removed at once."""
    probe = folder / f".probe.{os.getpid()}.{secrets.token_hex(6)}.tmp"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError:
        return False
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)
    return True


def check_writable(path, what: str = "output") -> Path:
    """Check, before any work, that ``path`` can be written; return it as a ``Path``.

    Accepted: an existing regular file that may be replaced, or a new name in a folder that
    exists and is writable, or in one that can be created (its nearest existing ancestor is a
    writable folder).

    Raises:
        ValueError: ``path`` is a directory, its parent (or an ancestor) is a file, or a folder
            is not writable; the message names the path and says what to fix.
    """
    p = Path(path)
    for part in p.parts:
        size = len(part.encode("utf-8", "surrogateescape"))
        if size > 255:  # NAME_MAX of every common file system; checked before any stat()
            raise ValueError(f"{what} {p}: file name is {size} bytes; file systems allow 255")
    if p.is_dir():
        raise ValueError(f"{what} {p}: is a directory; give a file name (e.g. {p / 'out'})")
    parent = p.parent if str(p.parent) else Path(".")
    ancestor = parent
    while not ancestor.exists():
        if ancestor.parent == ancestor:
            break
        ancestor = ancestor.parent
    if ancestor.exists() and not ancestor.is_dir():
        raise ValueError(f"{what} {p}: {ancestor} is a file, not a folder; choose another "
                         "output path")
    if not os.access(ancestor, os.W_OK | os.X_OK) or not _can_create_in(ancestor):
        raise ValueError(f"{what} {p}: folder {ancestor} is not writable; choose a writable "
                         "folder or fix its permissions")
    if p.exists() and not os.access(p, os.W_OK) and not os.access(parent, os.W_OK):
        raise ValueError(f"{what} {p}: exists and cannot be replaced")
    return p


def atomic_write(path, write: Callable[[object], None], *, clean_stale: bool = True,
                 sync: bool = True) -> Path:
    """Call ``write(fileobj)`` on a fresh temporary file beside ``path``, ``fsync`` it, then
    rename it over ``path``.

    The temporary ``.NAME.PID.RANDOM.tmp`` (``NAME`` shortened when the whole would exceed
    the file system's name limit, so any valid ``path`` works) is created with ``O_EXCL`` and
    mode ``0o666`` filtered by the umask (so the result has the permissions of an ordinary new
    file). On any exception, including KeyboardInterrupt, it is removed and the exception
    re-raised; ``path`` is untouched. Temporaries of ``path`` left by a killed writer are
    removed first (:func:`clean_stale_temporaries`, a scan of the directory), unless
    ``clean_stale=False``: for a caller that cleans the whole folder itself
    (:func:`clean_stale_temporaries_in`, once for many files). The rename is not followed by
    an ``fsync`` of the directory: a caller that needs the new name itself to survive a power
    loss fsyncs the directory afterwards (once for many files). ``sync=False`` skips the
    file's own ``fsync`` too: for a caller that fsyncs many files as a group later (a sweep's
    frames, :class:`mi_normalmap.batch.manifest.ManifestWriter`); the rename alone is atomic
    against a killed process, not against a power loss.
    """
    path = Path(path)
    directory = path.parent
    if not directory.is_dir():
        raise FileNotFoundError(errno.ENOENT, f"output directory does not exist (writing {path})",
                                str(directory))
    if clean_stale:
        clean_stale_temporaries(path)
    prefix = _tmp_prefix(path.name, _name_max(directory))
    tmp = directory / f".{prefix}.{os.getpid()}.{secrets.token_hex(6)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as fileobj:
            write(fileobj)
            fileobj.flush()
            if sync:
                os.fsync(fileobj.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def available_memory() -> int | None:
    """Bytes this process may still allocate: the least of ``MemAvailable`` (/proc/meminfo),
    the cgroup v2 limit less its usage, and ``RLIMIT_AS`` / ``RLIMIT_DATA`` less what the
    process holds; ``None`` when none of them is known (not Linux)."""
    bounds = []
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    bounds.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit.isdigit():
            used = int(Path("/sys/fs/cgroup/memory.current").read_text().strip())
            bounds.append(max(int(limit) - used, 0))
    except (OSError, ValueError):
        pass
    try:
        import resource

        held_vm, held_data = _held_memory()
        for which, held in ((resource.RLIMIT_AS, held_vm), (resource.RLIMIT_DATA, held_data)):
            soft, _ = resource.getrlimit(which)
            if soft != resource.RLIM_INFINITY and held is not None:
                bounds.append(max(soft - held, 0))
    except (ImportError, OSError, ValueError):
        pass
    return min(bounds) if bounds else None


def _held_memory() -> tuple[int | None, int | None]:
    """``(VmSize, VmData)`` of this process in bytes, from /proc/self/status."""
    vm = data = None
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmSize:"):
                    vm = int(line.split()[1]) * 1024
                elif line.startswith("VmData:"):
                    data = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return vm, data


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


# ---------------------------------------------------------------------------------------
# Stage timings (``--timings``)
# ---------------------------------------------------------------------------------------
_ACTIVE: list[dict] = []


@contextmanager
def recording():
    """Wall time per named stage of a command: record the stages run inside the block into the yielded dict (name -> seconds)."""
    times: dict[str, float] = {}
    _ACTIVE.append(times)
    try:
        yield times
    finally:
        _ACTIVE.remove(times)


@contextmanager
def stage(name: str):
    """Add the block's wall time to stage ``name`` of every open recording."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        dt = time.perf_counter() - t0
        for times in _ACTIVE:
            times[name] = times.get(name, 0.0) + dt


def format_times(times: dict, total: float | None = None) -> str:
    """``"parse 1.23 s, tangents 0.25 s, ... (total 2.0 s)"``."""
    parts = [f"{k} {v:.3f} s" for k, v in times.items()]
    if total is not None:
        parts.append(f"other {max(total - sum(times.values()), 0.0):.3f} s")
        return ", ".join(parts) + f" (total {total:.3f} s)"
    return ", ".join(parts)
