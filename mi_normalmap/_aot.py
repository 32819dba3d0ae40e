"""Numba kernels built ahead of time, with Numba's JIT as the fallback.

The package's compiled loops (:mod:`mi_normalmap.tangents.topology_kernels`,
:mod:`mi_normalmap.meshes._split_kernels`, :mod:`mi_normalmap.io._obj_scan`) are written once,
as Numba functions. A kernel module takes its decorator from here instead of from Numba::

    from mi_normalmap._aot import njit

    @njit(cache=True, nogil=True, aot="float32[:, :], float32[:, :], int64, int64")
    def unit_normals(N, out, lo, hi): ...

    @njit(cache=True, nogil=True, inline="always")      # a helper: no ``aot``
    def _key_word(w): ...

``aot`` is the argument types of an entry point called from Python (Numba's signature
syntax, without the return type, which Numba infers). :func:`build` (run by ``make setup``
through ``scripts/build_kernels.py``) compiles those entry points, with the helpers they call,
into one extension module per kernel module with ``numba.pycc``; that extension imports
NumPy only, not Numba. When a kernel module is imported, :func:`njit` looks for the extension
built from *this* source: its file name carries a hash of the kernel module's bytes, of this
module's :data:`FORMAT`, of NumPy's version and of the Python version, so an edited kernel, an
upgraded NumPy, another interpreter or another CPU model finds no file (the code is compiled
for this machine's CPU, as the JIT compiles it). Then:

* **extension found**: every ``aot`` function is the extension's function (the GIL released
  while it runs, like ``nogil=True``); a helper is compiled into the entry points that call
  it (called from Python, which only a forgotten ``aot`` makes happen, it runs on the JIT
  with a warning). Numba is not imported.
* **not found** (never built, stale, or ``MI_NORMALMAP_AOT=0``): Numba's JIT, exactly as
  before (``numba.njit(**options)``, cached on disk), with a one-time
  :class:`AOTFallbackWarning` saying why and how to rebuild (none when ``MI_NORMALMAP_AOT=0``
  asks for the JIT). Without Numba this raises ImportError, as importing Numba did.

The same Python source runs both ways, so the results are the same bit for bit (no
``fastmath``; tests run both). Array arguments should be typed ``A`` layout (``float32[:, :]``)
so that any strides are accepted.

An extension built by ``numba.pycc`` checks nothing: a float64 array or a list where float32
is declared crashes the process (SIGSEGV), an array of the wrong dimension or a strided one
where ``::1`` is declared is read as if it were right (measured). So every extension function
is called through :func:`checked`, which compares the arguments with the ``aot`` types
(numpy array, dtype with byte order, dimension, C-contiguity where ``::1`` is declared, a
number for a scalar) and raises TypeError naming the function, the argument and both types;
about a microsecond per argument. (Numba's JIT compiles a new specialisation instead.)

Why ahead of time: in a new process Numba's import, compiler start and cache loads cost
~0.7 s before the first compiled loop runs (measured: docs/tangents.md); loading the
extensions costs a few milliseconds. ``numba.pycc`` is pending deprecation since Numba 0.57
(still in 0.68); the JIT fallback keeps the package working if it goes.

Imports nothing of the package, Numba only for the JIT path and for building.
"""
from __future__ import annotations

import functools
import hashlib
import importlib.machinery
import importlib.util
import os
import re
import sys
import warnings
from pathlib import Path

#: Bumped when what is baked into an extension changes (the hash of every file changes).
FORMAT = 2
#: The kernel modules :func:`build` compiles (each uses :func:`njit` with ``aot``).
KERNEL_MODULES = (
    "mi_normalmap.tangents.topology_kernels",
    "mi_normalmap.meshes._split_kernels",
    "mi_normalmap.io._obj_scan",
)
#: Default folder of the built extensions (``MI_NORMALMAP_AOT_DIR`` overrides it).
DEFAULT_DIR = Path(__file__).with_name("_built")

__all__ = ["AOTFallbackWarning", "DEFAULT_DIR", "FORMAT", "KERNEL_MODULES", "arg_types",
           "build", "build_dir", "checked", "extension_path", "njit", "status"]


class AOTFallbackWarning(RuntimeWarning):
    """A kernel module runs through Numba's JIT because its ahead-of-time build is missing
    or was built from other sources."""


#: module name -> its extension module, or False (JIT); decided at the module's first njit.
_LOADED: dict[str, object] = {}
#: module name -> {function name: (Numba dispatcher, aot argument types)} (JIT path only).
_ENTRIES: dict[str, dict] = {}
_FORCE_JIT = [False]                # set by the builder: it compiles from the JIT functions


def build_dir() -> Path:
    """Where the extensions are looked for and written."""
    return Path(os.environ.get("MI_NORMALMAP_AOT_DIR") or DEFAULT_DIR)


@functools.lru_cache(maxsize=1)
def _cpu_id() -> str:
    """What identifies this machine's CPU model and features (Linux: the first processor's
    vendor, family, model and flags in /proc/cpuinfo), or "" where that cannot be read."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            first = f.read(1 << 16).split("\n\n", 1)[0]
    except OSError:
        return ""
    keep = ("vendor_id", "cpu family", "model", "model name", "flags", "Features",
            "CPU implementer", "CPU part")
    return "\n".join(line for line in first.splitlines()
                     if line.partition(":")[0].strip() in keep)


def _target_cpu() -> str:
    """LLVM's CPU for the build: this machine's (``host``, as the JIT compiles for) where its
    identity is known and goes into the hash, else a generic one of the architecture."""
    return "host" if _cpu_id() else ""


def _key(module_name: str, source: Path) -> str:
    import numpy as np

    h = hashlib.blake2b(digest_size=8)
    h.update(f"{FORMAT}|{module_name}|{np.__version__}|{sys.implementation.cache_tag}|"
             f"{_cpu_id()}|".encode())
    h.update(source.read_bytes())
    return h.hexdigest()


def _source(module_name: str) -> Path:
    mod = sys.modules.get(module_name)
    origin = getattr(mod, "__file__", None)
    if origin is None:
        origin = importlib.util.find_spec(module_name).origin
    return Path(origin)


def extension_name(module_name: str, source: Path | None = None) -> str:
    """The extension's module name for the current source of ``module_name``:
    ``<module path with _>_<16 hex digits of the hash>``."""
    stem = module_name.removeprefix("mi_normalmap.").replace(".", "_")
    return f"{stem}_{_key(module_name, source or _source(module_name))}"


def extension_path(module_name: str, source: Path | None = None) -> Path:
    """The file the extension of the current source of ``module_name`` has (or would have)."""
    suffix = importlib.machinery.EXTENSION_SUFFIXES[0]
    return build_dir() / (extension_name(module_name, source) + suffix)


def _wanted() -> bool:
    return os.environ.get("MI_NORMALMAP_AOT", "1").strip().lower() not in ("0", "off", "no",
                                                                          "false")


def _load(module_name: str):
    """The extension of ``module_name`` (cached), or False for the JIT path."""
    ext = _LOADED.get(module_name)
    if ext is not None:
        return ext
    ext = False
    if _wanted():
        path = extension_path(module_name)
        why = None
        if path.is_file():
            spec = importlib.util.spec_from_file_location(path.stem.split(".")[0], path)
            try:
                ext = importlib.util.module_from_spec(spec)
                spec.loader.exec_module(ext)
            except ImportError as e:                   # e.g. built against another ABI
                ext, why = False, f"it does not load ({e})"
        else:
            stale = sorted(p.name for p in build_dir().glob(
                extension_name(module_name).rsplit("_", 1)[0] + "_*"))
            why = ("it was built from other sources (" + ", ".join(stale) + ")" if stale
                   else f"it was not built (no {path.name} in {path.parent})")
        if why is not None:
            warnings.warn(
                f"mi-normalmap: the ahead-of-time build of {module_name} is not used: {why}; "
                "Numba's JIT runs instead (same results, ~0.7 s more in a new process). "
                "Rebuild with `make setup` or `python scripts/build_kernels.py`; "
                "MI_NORMALMAP_AOT=0 selects the JIT without this warning.",
                AOTFallbackWarning, stacklevel=4)
    _LOADED[module_name] = ext
    return ext


class _Helper:
    """A function without ``aot`` while its module runs from the extension: compiled into
    the entry points that call it, so Python should never call it. If Python does (an entry
    point that lacks its ``aot`` types), the call runs on a JIT copy of the module
    (:func:`jit_copy`), with a warning saying what to add."""

    def __init__(self, func):
        self.py_func = func
        self.__name__ = func.__name__
        self.__doc__ = func.__doc__

    def __call__(self, *args, **kwargs):
        warnings.warn(f"mi-normalmap: {self.py_func.__module__}.{self.__name__} is called "
                      "from Python but has no aot= argument types, so it is not in the "
                      "ahead-of-time build: Numba's JIT runs it; add aot=... to its @njit",
                      AOTFallbackWarning, stacklevel=2)
        return getattr(jit_copy(self.py_func.__module__), self.__name__)(*args, **kwargs)


def njit(*, aot: str | None = None, **options):
    """Decorator for a kernel function: the ahead-of-time built one where it exists (see the
    module doc), else ``numba.njit(**options)``. ``aot``: the argument types of an entry
    point called from Python (None: a helper only compiled code calls)."""
    def decorate(func):
        module_name = func.__module__
        ext = None if _FORCE_JIT[0] else _load(module_name)
        if ext:
            if aot is None:
                return _Helper(func)
            return checked(getattr(ext, func.__name__), f"{module_name}.{func.__name__}", aot)
        import numba

        disp = numba.njit(**options)(func)
        if aot is not None:
            _ENTRIES.setdefault(module_name, {})[func.__name__] = (disp, aot)
        return disp
    return decorate


#: Numba's scalar and dtype names in ``aot`` types -> numpy's.
_NUMPY_NAMES = {"boolean": "bool", "bool_": "bool"}


@functools.lru_cache(maxsize=None)
def arg_types(aot: str) -> tuple[tuple[str, int, bool], ...]:
    """``aot`` types as ``((numpy dtype name, ndim, C-contiguous), ...)``; ndim 0: a scalar.

    >>> arg_types("float32[:, ::1], int64[:], int64")
    (('float32', 2, True), ('int64', 1, False), ('int64', 0, False))
    """
    out = []
    for item in re.findall(r"\w+(?:\[[^\]]*\])?", aot):
        name, _, dims = item.partition("[")
        parts = [d.strip() for d in dims.rstrip("]").split(",")] if dims else []
        out.append((_NUMPY_NAMES.get(name, name), len(parts), bool(parts) and parts[-1] == "::1"))
    return tuple(out)


def _describe(value) -> str:
    import numpy as np

    if isinstance(value, np.ndarray):
        layout = "" if value.flags.c_contiguous else ", strided"
        return f"a {value.ndim}-D {value.dtype.str} ({value.dtype}) array{layout}"
    return f"{type(value).__name__} {value!r}"[:80]


def _scalar_ok(kind: str, value) -> bool:
    import numpy as np

    if kind == "bool":
        return isinstance(value, (bool, np.bool_, int, np.integer))
    if kind.startswith(("int", "uint")):
        return isinstance(value, (int, np.integer))            # bool is an int
    return isinstance(value, (int, float, np.integer, np.floating))


def checked(fn, where: str, aot: str):
    """``fn`` (an extension function compiled for the types ``aot``) behind a check of its
    arguments: TypeError, naming ``where``, the argument and the types, instead of the crash
    or the wrong reads of a mismatched call (module docstring). ``__wrapped__`` is ``fn``."""
    import numpy as np

    types = arg_types(aot)
    dtypes = [np.dtype(name) if ndim else None for name, ndim, _ in types]

    def call(*args):
        if len(args) != len(types):
            raise TypeError(f"{where}() takes {len(types)} arguments ({aot}); got {len(args)}")
        for i, (value, (name, ndim, contiguous), dtype) in enumerate(zip(args, types, dtypes)):
            if ndim:
                if (isinstance(value, np.ndarray) and value.dtype == dtype and value.ndim == ndim
                        and (not contiguous or value.flags.c_contiguous)):
                    continue
                want = f"a {ndim}-D {dtype.str} ({name}) array" + (
                    ", C-contiguous" if contiguous else "")
            elif _scalar_ok(name, value):
                continue
            else:
                want = f"a {name} number"
            raise TypeError(f"{where}: argument {i} must be {want} (aot types: {aot}); "
                            f"got {_describe(value)}")
        return fn(*args)

    call.__name__ = getattr(fn, "__name__", where.rsplit(".", 1)[-1])
    call.__qualname__ = call.__name__
    call.__doc__ = getattr(fn, "__doc__", None)
    call.__wrapped__ = fn
    return call


def status(module_name: str) -> str:
    """``"aot"`` or ``"jit"`` for an imported kernel module, else ``"ready"`` (its extension
    exists for the current source), ``"missing"`` or ``"off"`` (``MI_NORMALMAP_AOT=0``);
    imports nothing."""
    if module_name in _LOADED:
        return "aot" if _LOADED[module_name] else "jit"
    if not _wanted():
        return "off"
    return "ready" if extension_path(module_name).is_file() else "missing"


_COPIES: dict[str, object] = {}


def jit_copy(module_name: str):
    """A second copy of the kernel module ``module_name`` on Numba's JIT, whatever the one
    imported uses (for comparing the two paths in one process). It has the same name (not in
    ``sys.modules``), so its functions share Numba's disk cache with a JIT process's."""
    if module_name not in _COPIES:
        spec = importlib.util.spec_from_file_location(module_name, _source(module_name))
        mod = importlib.util.module_from_spec(spec)
        forced, _FORCE_JIT[0] = _FORCE_JIT[0], True
        try:
            spec.loader.exec_module(mod)
        finally:
            _FORCE_JIT[0] = forced
        _COPIES[module_name] = mod
    return _COPIES[module_name]


def _no_gil_flags():
    """pycc's compiler flags with the GIL released in the Python wrapper (``nogil=True``):
    ``numba.pycc.compiler`` builds a plain ``Flags()`` (GIL held) for every entry."""
    from numba.core.compiler import Flags
    from numba.pycc import compiler

    class NoGilFlags(Flags):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.release_gil = True

    compiler.Flags = NoGilFlags


def build(module_name: str, out_dir: Path | None = None) -> Path:
    """Compile the ``aot`` entry points of ``module_name`` into its extension in
    ``out_dir`` (default :func:`build_dir`), replacing any older build of that module;
    returns its path. Needs Numba, a C compiler and Python's headers. Run it in a process of
    its own (the kernel module is imported here in JIT mode)."""
    import shutil
    import tempfile

    _FORCE_JIT[0] = True
    if module_name in sys.modules and _LOADED.get(module_name):
        raise RuntimeError(f"{module_name} was imported from its extension; build in a new "
                           "process")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")              # pycc's pending deprecation
        from numba.pycc import CC
    _no_gil_flags()
    mod = importlib.import_module(module_name)
    source = Path(mod.__file__)
    name = extension_name(module_name, source)
    out_dir = Path(out_dir or build_dir())
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".build-") as tmp:
        cc = CC(name, source_module=mod)
        cc.output_dir = tmp
        cc.target_cpu = _target_cpu()
        for fname, (disp, aot) in sorted(_ENTRIES.get(module_name, {}).items()):
            cc.export(fname, f"({aot},)")(disp.py_func)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cc.compile()
        built = Path(tmp) / cc.output_file
        final = out_dir / cc.output_file
        for old in out_dir.glob(name.rsplit("_", 1)[0] + "_*"):
            if old.is_file() and old.name != final.name:
                old.unlink()
        shutil.move(str(built), str(final))
    return final
