"""Choosing a Mitsuba variant without risking the caller's process.

This is the only module of the package that calls :func:`mitsuba.set_variant`.

Why a probe is needed
---------------------
Dr.Jit's LLVM backend loads whichever ``libLLVM`` it finds. On Debian 12 it skips
libLLVM 14 and loads libLLVM 15, which *aborts the whole process*
(``LLVM ERROR: Cannot select ... fminimum``) the first time a kernel uses
``dr.minimum``. No Python exception is raised, so the only safe way to know whether the
LLVM backend works is to try it in a child process. :func:`probe_backends` does exactly
that, once per process (the result is cached), and reports the libLLVM version it saw.

The fix on Debian 12 is ``apt-get install -y libllvm19`` (Dr.Jit then prefers the newer
library); ``make demo`` / ``make test`` do this automatically when run as root.

Selection order of :func:`set_variant` with no name: ``$MI_NORMALMAP_VARIANT`` if set,
else ``cuda_ad_rgb`` when a CUDA device works, else ``llvm_ad_rgb`` when the LLVM backend
works, else ``scalar_rgb`` with a :class:`RuntimeWarning`.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import warnings
from dataclasses import dataclass

__all__ = [
    "BackendStatus",
    "LLVM_FIX",
    "probe_backends",
    "probe_in_background",
    "set_variant",
    "current_variant",
    "require_variant",
]

#: Shell command that repairs the broken-LLVM case on Debian 12.
LLVM_FIX = "apt-get update && apt-get install -y libllvm19"

ENV_VAR = "MI_NORMALMAP_VARIANT"
#: Dr.Jit's variable naming the libLLVM to load; when set, it is the one library tried.
LLVM_PATH_VAR = "DRJIT_LIBLLVM_PATH"

# The child process: report versions, then run the operation that aborts with libLLVM 15.
_PROBE = r"""
import json, sys
out = {"llvm_version": None, "llvm_ok": False, "cuda_ok": False}
import drjit as dr
try:
    out["cuda_ok"] = bool(dr.has_backend(dr.JitBackend.CUDA))
    if out["cuda_ok"]:
        from drjit.cuda import Float as CF
        x = dr.minimum(CF(1.0, 2.0), 1.5)
        dr.eval(x)
        out["cuda_ok"] = list(x) == [1.0, 1.5]
except Exception:
    out["cuda_ok"] = False
print(json.dumps(out), flush=True)
if dr.has_backend(dr.JitBackend.LLVM):
    out["llvm_version"] = list(dr.detail.llvm_version())
    print(json.dumps(out), flush=True)
    from drjit.llvm import Float
    x = dr.minimum(Float(1.0, 2.0), 1.5)
    dr.eval(x)
    out["llvm_ok"] = list(x) == [1.0, 1.5]
print(json.dumps(out), flush=True)
"""


@dataclass(frozen=True)
class BackendStatus:
    """Outcome of :func:`probe_backends`.

    Attributes:
        llvm_ok: the LLVM backend loaded and ran ``dr.minimum`` correctly.
        llvm_version: ``(major, minor, patch)`` of the libLLVM Dr.Jit loaded, or ``None``
            when it found none.
        cuda_ok: a CUDA device is present and ran a kernel.
        message: human-readable diagnosis (empty when LLVM works).
    """

    llvm_ok: bool
    llvm_version: tuple[int, int, int] | None
    cuda_ok: bool
    message: str = ""


_cached: BackendStatus | None = None


_probe_lock = threading.Lock()


def probe_in_background() -> threading.Thread:
    """Start :func:`probe_backends` on a thread and return it (already started).

    The probe is a child process that waits for Dr.Jit to load (about a second); a command
    that will need it can start it first and read files meanwhile: the later
    :func:`probe_backends` call (from :func:`set_variant` or the tangent backend's choice)
    waits for this one instead of starting a second child.
    """
    thread = threading.Thread(target=probe_backends, name="mi_normalmap-probe", daemon=True)
    thread.start()
    return thread


def probe_backends(refresh: bool = False, timeout: float = 120.0) -> BackendStatus:
    """Test Dr.Jit's CUDA and LLVM backends in a child process (cached per process).

    Never raises for a broken backend and never lets an abort reach the caller: a child
    that dies or hangs yields ``llvm_ok=False`` with a message naming the fix. Thread-safe:
    a call made while another thread probes waits for that probe's result.
    """
    with _probe_lock:
        return _probe(refresh, timeout)


def _probe(refresh: bool, timeout: float) -> BackendStatus:
    global _cached
    if _cached is not None and not refresh:
        return _cached
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE],
            capture_output=True, text=True, timeout=timeout,
        )
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
        info = json.loads(lines[-1]) if lines else {}
        crashed = proc.returncode != 0
        stderr = proc.stderr
    except subprocess.TimeoutExpired:
        info, crashed, stderr = {}, True, "timed out"
    version = tuple(info["llvm_version"]) if info.get("llvm_version") else None
    llvm_ok = bool(info.get("llvm_ok")) and not crashed
    if llvm_ok:
        msg = ""
    elif version is None:
        msg = ("Dr.Jit found no usable libLLVM, so the llvm_* variants cannot run. "
               f"Install one with: {LLVM_FIX}")
    else:
        detail = " (LLVM ERROR: Cannot select ... fminimum)" if "fminimum" in stderr else ""
        msg = (f"Dr.Jit loaded libLLVM {'.'.join(map(str, version))}, which aborts the "
               f"process on dr.minimum{detail}; the llvm_* variants are unusable. "
               f"Fix: {LLVM_FIX}")
    forced = os.environ.get(LLVM_PATH_VAR)
    if not llvm_ok and forced:
        # Dr.Jit loads exactly this library: installing another one changes nothing.
        seen = f"libLLVM {'.'.join(map(str, version))}" if version else "no usable libLLVM"
        msg = (f"${LLVM_PATH_VAR}={forced} makes Dr.Jit load that library ({seen}), and the "
               f"llvm_* variants do not work with it. Fix: unset {LLVM_PATH_VAR}, or point it "
               f"at libLLVM 19 (installed by: {LLVM_FIX})")
    # cuda_ok is printed before the LLVM test, so it survives an LLVM abort.
    _cached = BackendStatus(llvm_ok, version, bool(info.get("cuda_ok")), msg)
    return _cached


def current_variant() -> str | None:
    """The active Mitsuba variant, or ``None`` if none is set."""
    import mitsuba as mi

    return mi.variant()


def require_variant(func: str, then: str = ""):
    """The ``mitsuba`` module, once a variant is active; else a RuntimeError naming ``func``.

    Args:
        func: the caller as users know it (e.g. ``"to_mitsuba"``), first in the message.
        then: what else to call first, appended to the advice (e.g. ``" and
            mi_normalmap.register()"``).
    """
    import mitsuba as mi

    if mi.variant() is None:
        raise RuntimeError(f"{func}: no Mitsuba variant is active; call "
                           f"mi_normalmap.set_variant(){then} first")
    return mi


def set_variant(name: str | None = None) -> str:
    """Activate a Mitsuba variant and return its name.

    Args:
        name: a Mitsuba variant such as ``"llvm_ad_rgb"``; ``None`` selects automatically
            (see the module docstring), honouring ``$MI_NORMALMAP_VARIANT``.

    Raises:
        ValueError: ``name`` is not a variant of the installed Mitsuba.
        RuntimeError: an ``llvm_*``/``cuda_*`` variant was asked for explicitly but its
            backend does not work here (the message says why and how to fix it).
    """
    import mitsuba as mi

    explicit = name is not None
    if name is None:
        name = os.environ.get(ENV_VAR) or None
        explicit = name is not None
        source = f"${ENV_VAR}" if explicit else None
    else:
        source = "variant"
    if name is not None:
        available = mi.variants()
        if name not in available:
            raise ValueError(f"{source}: unknown Mitsuba variant {name!r}; "
                             f"available: {', '.join(available)}")
        if name.startswith("llvm_") or name.startswith("cuda_"):
            status = probe_backends()
            if name.startswith("llvm_") and not status.llvm_ok:
                raise RuntimeError(f"{source}={name!r}: {status.message}")
            if name.startswith("cuda_") and not status.cuda_ok:
                raise RuntimeError(f"{source}={name!r}: no working CUDA device here")
    else:
        status = probe_backends()
        if status.cuda_ok:
            name = "cuda_ad_rgb"
        elif status.llvm_ok:
            name = "llvm_ad_rgb"
        else:
            name = "scalar_rgb"
            warnings.warn(f"falling back to the slow scalar_rgb variant: {status.message}",
                          RuntimeWarning, stacklevel=2)
    if mi.variant() != name:
        mi.set_variant(name)
    return name
