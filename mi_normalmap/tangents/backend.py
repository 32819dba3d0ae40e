"""Which Dr.Jit backend runs the tangent kernels, and numpy <-> Dr.Jit buffers.

``resolve_backend(None, *arrays)`` picks: the backend of Dr.Jit inputs; else ``cuda`` when the
active Mitsuba variant is a CUDA one; else ``llvm`` when :func:`mi_normalmap.variant.probe_backends`
says Dr.Jit's LLVM backend works (Debian's libLLVM 15 aborts it); else ``numpy``
(:mod:`.numpy_baseline`). Host arrays are copied into 64-byte aligned buffers, because the
alignment of a wrapped numpy buffer is compiled into the kernel (a new buffer would recompile).
"""
from __future__ import annotations

import importlib
import sys
from types import SimpleNamespace

import drjit as dr
import numpy as np

from ..variant import probe_backends

__all__ = ["BACKENDS", "resolve_backend"]

#: Explicit backend names (``None`` = automatic).
BACKENDS = ("llvm", "cuda", "numpy")


def _types(module_name: str) -> SimpleNamespace:
    m = importlib.import_module(module_name)
    return SimpleNamespace(name=module_name, Float=m.Float, UInt32=m.UInt32, Bool=m.Bool,
                           Array2f=m.Array2f, Array3f=m.Array3f, Array4f=m.Array4f,
                           ArrayXf=m.ArrayXf, UInt64=m.UInt64, Array2u64=m.Array2u64)


def _llvm_works() -> bool:
    """Whether Dr.Jit's LLVM backend runs here without aborting the process.

    ``dr.has_backend`` is not enough: with Debian 12's libLLVM 15 the backend loads and then
    aborts on the first ``dr.minimum``. :func:`mi_normalmap.variant.probe_backends` tries it in
    a child process (once per process, cached); it is the one place that knows. A "works"
    verdict kept on disk by an earlier process is used when it still holds for this process
    (``disk_cache=True``, as the command line asks: the module doc of
    :mod:`mi_normalmap.variant`, "A verdict kept on disk"), so a new process's first
    tangent call does not wait ~0.2 s for a child.
    """
    return probe_backends(disk_cache=True).llvm_ok


def resolve_backend(backend: str | None = None, *arrays) -> str:
    """The backend a call will use: ``"llvm"``, ``"cuda"`` or ``"numpy"`` (see module doc).

    Raises:
        ValueError: unknown ``backend``, a JIT backend Dr.Jit does not have here, or Dr.Jit
            input arrays of another backend than the one asked for.
    """
    found = None
    for a in arrays:
        if dr.is_array_v(a) and dr.is_jit_v(a):
            found = "cuda" if dr.backend_v(a) == dr.JitBackend.CUDA else "llvm"
            break
    if backend is not None:
        if backend not in BACKENDS:
            raise ValueError(f"backend={backend!r}: unknown; accepted: None, "
                             + ", ".join(map(repr, BACKENDS)))
        if found is not None and backend != found:
            raise ValueError(f"backend={backend!r} but the inputs are Dr.Jit {found} arrays; "
                             f"pass backend=None or {found!r}")
    else:
        backend = found
    if backend is None:
        mi = sys.modules.get("mitsuba")
        variant = mi.variant() if mi is not None else None
        if variant and variant.startswith(("llvm_", "cuda_")):
            backend = variant.split("_", 1)[0]
        elif _llvm_works():
            backend = "llvm"
        else:
            backend = "numpy"
    elif backend == "llvm" and found is None and not _llvm_works():

        raise ValueError(f"backend='llvm': {probe_backends(disk_cache=True).message}")
    if backend != "numpy":
        jb = dr.JitBackend.LLVM if backend == "llvm" else dr.JitBackend.CUDA
        if not dr.has_backend(jb):
            raise ValueError(f"backend={backend!r}: Dr.Jit has no {backend} backend on this "
                             "machine; use backend='numpy' (or 'llvm')")
    return backend


def _jit(backend: str, where: str) -> SimpleNamespace:
    if backend == "numpy":
        raise ValueError(f"{where}: needs a Dr.Jit JIT backend ('llvm' or 'cuda'); "
                         "the numpy backend only serves the numpy entry points")
    return _types(f"drjit.{backend}.ad")


# ---------------------------------------------------------------------------------------
# Dr.Jit vector helpers (ty = types namespace; v = Array3f)
# ---------------------------------------------------------------------------------------
#: Byte alignment of the host buffers handed to Dr.Jit (see :func:`_wrap`).
_ALIGN = 64


def _aligned(arr: np.ndarray, align: int = _ALIGN, *, copy: bool) -> np.ndarray:
    """``arr`` C-contiguous at an ``align``-byte aligned address.

    Returns ``arr`` itself when it already is and ``copy`` is False, else an aligned copy
    (one ``memcpy``-like pass).
    """
    arr = np.ascontiguousarray(arr)
    if not copy and arr.ctypes.data % align == 0:
        return arr
    buf = np.empty(arr.nbytes + align, np.uint8)
    off = -buf.ctypes.data % align
    out = buf[off:off + arr.nbytes].view(arr.dtype).reshape(arr.shape)
    out[...] = arr
    return out


_NP_DTYPE = {"Float32": np.float32, "UInt32": np.uint32, "Bool": np.bool_}


def _wrap(Type, arr, *, copy: bool = True, anywhere: bool = False):
    """A flat Dr.Jit array (``Float``, ``UInt32`` or ``Bool``) holding numpy ``arr``.

    On the LLVM backend ``Type(ndarray)`` does not copy: the array wraps the numpy buffer and
    keeps a reference to it. Whether that buffer is 64-byte aligned is compiled into the
    kernels that read it (Dr.Jit 1.5: aligned vector loads where a kernel reads it at its own
    index; packet gathers of 2 or 4 consecutive floats, e.g. a UV pair, only from an aligned
    buffer), so a buffer of the other kind would compile those kernels again (measured
    60-200 ms each). Buffers are therefore always handed over 64-byte aligned; numpy's own
    allocations usually are not (16 bytes), so that costs one copy (~0.1 ms per MB).

    Args:
        arr: numpy array of any shape (flattened, C order) and a dtype castable to Type's.
        copy: always wrap a private copy, so that lazily evaluated results never see later
            changes to the caller's array (False: wrap ``arr``'s own buffer when it is
            aligned; only for results that are evaluated before the call returns).
        anywhere: with ``copy=False``, wrap ``arr``'s buffer whatever its alignment: for
            buffers that kernels only gather single values or 3 consecutive floats from
            (faces, positions, normals; :func:`_read_anywhere`), which Dr.Jit compiles alike
            at any alignment (no 3-float packets; checked by
            ``tests/tangents/test_kernels.py`` with misaligned inputs).
    """
    dtype = _NP_DTYPE[dr.type_v(Type).name]
    arr = np.asarray(arr).reshape(-1)
    if arr.dtype != dtype:
        arr, copy = arr.astype(dtype), False              # astype made a private copy
    if copy or not anywhere:
        arr = _aligned(arr, _ALIGN, copy=copy)
    return Type(np.ascontiguousarray(arr))


def _up(Type, arr):
    """A Dr.Jit array of numpy ``arr``, private and aligned (see :func:`_wrap`).

    ``Type`` is flat (``Float``, ``UInt32``, ``Bool``; ``arr`` of any shape, flattened) or
    nested (``Array2f``/``Array3f``; ``arr`` (n, cols), one aligned buffer per column).
    """
    if dr.depth_v(Type) > 1:
        arr = np.asarray(arr)
        return Type(*[_wrap(dr.value_t(Type), arr[:, k]) for k in range(arr.shape[1])])
    return _wrap(Type, arr)


def _read_anywhere(ty, x):
    """``x`` (flat or nested) re-read by gathers at ``arange ^ opaque(0)``, lazily.

    Dr.Jit turns ``gather(x, arange(n))`` into a contiguous load, which compiles the
    alignment of ``x``'s buffer into the kernel (see :func:`_wrap`); the opaque zero keeps
    it a gather, so a caller's buffer of any alignment gives the same kernel (for inputs
    that kernels would otherwise read at their own index: faces, nested normals).
    """
    i = dr.arange(ty.UInt32, dr.width(x)) ^ dr.opaque(ty.UInt32, 0)
    if dr.depth_v(x) > 1:
        return type(x)(*[dr.gather(type(c), c, i) for c in x])
    return dr.gather(type(x), x, i)


def _is_jit(x) -> bool:
    return dr.is_array_v(x) and dr.is_jit_v(x)
