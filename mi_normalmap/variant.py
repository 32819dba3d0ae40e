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

A verdict kept on disk
----------------------
The child costs ~0.2 s of CPU (a Python start, Dr.Jit's import, one kernel) in every process
that asks; the command line (``mi-normalmap tangents`` / ``convert``) asks on every run, on
the core its OBJ scan wants. ``probe_backends(disk_cache=True)`` (the command line's call;
``make setup`` writes it through ``mi-normalmap doctor --check``) keeps the verdict in a file
of :func:`probe_cache_dir` and trusts it in a later process only when all of this holds:

* the file's key equals this process's (:func:`_probe_key`): the Python executable and
  version, the machine (host name, kernel, CPU flags), Dr.Jit's own files (size, mtime,
  inode), every variable and file that decides which libLLVM Dr.Jit loads
  (``$DRJIT_LIBLLVM_PATH`` and its file, ``$LD_LIBRARY_PATH``, ``$LD_PRELOAD``,
  ``/etc/ld.so.cache``, the ``libLLVM*.so*`` files of the folders Dr.Jit searches) and what
  decides CUDA (``$CUDA_VISIBLE_DEVICES``, ``/dev/nvidia*``, the ``libcuda`` files);
* the verdict says the LLVM backend *works*. A failure is never kept: a child that timed
  out or was killed on a loaded machine must not stick, and a broken libLLVM is the rare
  case whose message must describe the machine as it is now (it is probed as before);
* after Dr.Jit loads its libLLVM in this process (loading is safe; the abort comes with the
  first ``dr.minimum`` kernel), the library mapped into the process (``/proc/self/maps``)
  is the file the child loaded (same path, size, mtime and inode) and reports the same
  version. So a verdict whose key missed a change (another libLLVM found first) is caught
  before any kernel runs, and the child runs as if there were no file.

A stale "works" would abort the process, so anything that does not match, a file that cannot
be read or parsed, a system without ``/proc/self/maps``, or ``$MI_NORMALMAP_CACHE_DIR`` set
empty means: probe in a child as without the file. The tangent backend's choice
(:func:`mi_normalmap.tangents.corner_tangents` and the other tangent calls) reads it too, as
the command line does, so the first tangent call of a new process is as fast in a user's
script as in the command; ``probe_backends()`` without ``disk_cache`` and :func:`set_variant`
(which picks a Mitsuba variant, CUDA included) do not.

Selection order of :func:`set_variant` with no name: ``$MI_NORMALMAP_VARIANT`` if set,
else ``cuda_ad_rgb`` when a CUDA device works, else ``llvm_ad_rgb`` when the LLVM backend
works, else ``scalar_rgb`` with a :class:`RuntimeWarning`.
"""
from __future__ import annotations

import json
import os
import sys
import threading
import warnings
from dataclasses import dataclass

__all__ = [
    "BackendStatus",
    "LLVM_FIX",
    "probe_backends",
    "probe_cache_dir",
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
#: Folder of the probe's verdict file (:func:`probe_cache_dir`); set empty: no file.
CACHE_DIR_VAR = "MI_NORMALMAP_CACHE_DIR"
#: Version of the verdict file's layout (part of its key).
_CACHE_FORMAT = 1
#: Folders Dr.Jit 1.x globs for ``libLLVM*.so.*`` when ``dlopen("libLLVM.so")`` fails.
_LLVM_GLOB_DIRS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib/wsl/lib")
#: Folders ``dlopen("libLLVM.so")`` / ``dlopen("libcuda.so")`` may find them in besides
#: ``$LD_LIBRARY_PATH`` and ``/etc/ld.so.cache``.
_LIB_DIRS = ("/lib", "/usr/lib", "/lib64", "/usr/lib64", "/usr/local/lib", *_LLVM_GLOB_DIRS)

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
    try:
        with open("/proc/self/maps") as maps:
            out["llvm_library"] = next((ln.split(None, 5)[5].strip() for ln in maps
                                        if "libLLVM" in ln and len(ln.split(None, 5)) > 5), None)
    except OSError:
        pass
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


def probe_in_background(*, disk_cache: bool = False) -> threading.Thread | None:
    """Start :func:`probe_backends` (``disk_cache`` passed on) on a thread and return it
    (already started); ``None`` where a kept verdict makes the thread needless.

    The probe is a child process that waits for Dr.Jit to load (about a second); a command
    that will need it can start it first and read files meanwhile: the later
    :func:`probe_backends` call (from :func:`set_variant` or the tangent backend's choice)
    waits for this one instead of starting a second child.

    With ``disk_cache`` and a kept "works" verdict for this process's key (the file's key and
    library checked here, without Dr.Jit) no thread is started: the later call reads the
    verdict and checks the mapped libLLVM on the caller's thread, where Dr.Jit is imported
    anyway. (A thread that only imported Dr.Jit beside the command's own imports and parse
    made both slower: the two threads hand the GIL back and forth at every file access of
    an import, each hand-over up to the 5 ms switch interval; measured +0.2 s of start-up.)
    """
    if disk_cache and _cached is None:
        try:
            key = _probe_key()
        except Exception:
            key = None
        if key is not None and _kept_entry(key) is not None:
            return None
    thread = threading.Thread(target=probe_backends, kwargs={"disk_cache": disk_cache},
                              name="mi_normalmap-probe", daemon=True)
    thread.start()
    return thread


def probe_backends(refresh: bool = False, timeout: float = 120.0, *,
                   disk_cache: bool = False) -> BackendStatus:
    """Test Dr.Jit's CUDA and LLVM backends in a child process (cached per process).

    Never raises for a broken backend and never lets an abort reach the caller: a child
    that dies or hangs yields ``llvm_ok=False`` with a message naming the fix. Thread-safe:
    a call made while another thread probes waits for that probe's result.

    Args:
        refresh: probe again (a child), ignoring this process's result and the file.
        timeout: seconds the child may take.
        disk_cache: use the verdict file of :func:`probe_cache_dir` (module docstring, "A
            verdict kept on disk"): trust a matching "works" verdict (checked against the
            libLLVM this process then loads), and keep a child's "works" verdict for later
            processes. The command line's and the tangent backend choice's; off by default
            (:func:`set_variant`, direct calls).
    """
    with _probe_lock:
        return _probe(refresh, timeout, disk_cache)


def probe_cache_dir() -> str | None:
    """The folder of the probe's verdict file: ``$MI_NORMALMAP_CACHE_DIR`` (set empty: none),
    else ``$XDG_CACHE_HOME/mi-normalmap``, else ``~/.cache/mi-normalmap``; ``None`` when no
    folder can be named (no home). By default never inside the repository."""
    forced = os.environ.get(CACHE_DIR_VAR)
    if forced is not None:
        return forced or None
    base = os.environ.get("XDG_CACHE_HOME", "")
    if not os.path.isabs(base):
        home = os.path.expanduser("~")
        if not os.path.isabs(home):
            return None
        base = os.path.join(home, ".cache")
    return os.path.join(base, "mi-normalmap")


def _file_id(path: str) -> list | None:
    """(real path, size, mtime ns, inode, device) of ``path``, or ``None`` if it is missing."""
    try:
        real = os.path.realpath(path)
        st = os.stat(real)
    except OSError:
        return None
    return [real, st.st_size, st.st_mtime_ns, st.st_ino, st.st_dev]


def _listing(folder: str, prefixes: tuple[str, ...], suffixes: tuple[str, ...] = ("",)) -> list:
    """``[name, _file_id]`` of each entry of ``folder`` whose name starts with one of
    ``prefixes`` and ends with one of ``suffixes``, sorted by name (one directory read)."""
    try:
        with os.scandir(folder) as it:
            names = sorted(e.name for e in it
                           if e.name.startswith(prefixes) and e.name.endswith(suffixes))
    except OSError:
        return []
    return [[n, _file_id(os.path.join(folder, n))] for n in names]


def _probe_key() -> dict | None:
    """Everything that decides the probe's verdict in this process (see the module
    docstring), as JSON-able values; ``None`` when Dr.Jit is not installed."""
    import importlib.util

    spec = importlib.util.find_spec("drjit")            # (does not import it)
    if spec is None or not spec.submodule_search_locations:
        return None
    drjit_dir = list(spec.submodule_search_locations)[0]
    try:
        with open("/proc/cpuinfo", "rb") as f:
            cpu = next((ln for ln in f.read().split(b"\n") if ln.startswith(b"flags")), b"")
    except OSError:
        cpu = b""
    import hashlib

    env = {v: os.environ.get(v) for v in (LLVM_PATH_VAR, "LD_LIBRARY_PATH", "LD_PRELOAD",
                                          "CUDA_VISIBLE_DEVICES")}
    lib_dirs = [d for d in (os.environ.get("LD_LIBRARY_PATH") or "").split(":") if d]
    lib_dirs += [drjit_dir, *_LIB_DIRS]
    return {
        "format": _CACHE_FORMAT,
        "python": [sys.executable, _file_id(sys.executable), sys.version],
        "machine": list(os.uname()) if hasattr(os, "uname") else [sys.platform],
        "cpu_flags": hashlib.sha256(cpu).hexdigest(),
        # Dr.Jit's libraries and its package's first module (its version)
        "drjit": _listing(drjit_dir, ("",), (".so", "__init__.py")),
        "env": env,
        "forced_llvm": _file_id(env[LLVM_PATH_VAR]) if env[LLVM_PATH_VAR] else None,
        "ld_so_cache": _file_id("/etc/ld.so.cache"),
        # the libLLVM and libcuda files dlopen or Dr.Jit's glob may pick, folder by folder
        "libraries": [[d, _listing(d, ("libLLVM", "libcuda"))] for d in dict.fromkeys(lib_dirs)],
        "nvidia_devices": _listing("/dev", ("nvidia",)),
    }


def _cache_file(key: dict) -> str | None:
    import hashlib

    folder = probe_cache_dir()
    if folder is None:
        return None
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
    return os.path.join(folder, f"backend-probe-{digest}.json")


def _loaded_llvm() -> str | None:
    """The libLLVM file mapped into this process (``/proc/self/maps``), or ``None``."""
    with open("/proc/self/maps") as maps:
        for ln in maps:
            parts = ln.split(None, 5)
            if len(parts) > 5 and "libLLVM" in parts[5]:
                return parts[5].strip()
    return None


def _kept_entry(key: dict) -> dict | None:
    """The kept "works" entry for ``key`` whose library file is still the one recorded, or
    ``None`` (no file, unreadable, corrupt, foreign or stale). Does not import Dr.Jit."""
    try:
        path = _cache_file(key)
        if path is None:
            return None
        with open(path, encoding="utf-8") as f:
            entry = json.load(f)
        if entry.get("key") != key or entry.get("llvm_ok") is not True:
            return None
        version, library = entry["llvm_version"], entry["llvm_library"]
        if not (isinstance(version, list) and len(version) == 3 and isinstance(library, str)):
            return None
        if entry["llvm_library_id"] != _file_id(library):
            return None
        return entry
    except Exception:                    # unreadable, corrupt or foreign: probe as without it
        return None


def _read_verdict(key: dict) -> BackendStatus | None:
    """The kept verdict for ``key`` if there is one that may be trusted (module docstring);
    loads Dr.Jit's LLVM backend in this process to check the library. ``None``: probe."""
    try:
        entry = _kept_entry(key)
        if entry is None:
            return None
        version = entry["llvm_version"]
        import drjit as dr

        if not dr.has_backend(dr.JitBackend.LLVM):
            return None
        loaded = _loaded_llvm()
        if (loaded is None or _file_id(loaded) != entry["llvm_library_id"]
                or list(dr.detail.llvm_version()) != version):
            return None
        return BackendStatus(True, tuple(version), bool(entry["cuda_ok"]), "")
    except Exception:                    # unreadable, corrupt or foreign: probe as without it
        return None


def _store_verdict(key: dict, status: BackendStatus, library: str | None) -> None:
    """Keep a "works" verdict for later processes (atomically; failures are ignored: the
    next process probes again)."""
    if not status.llvm_ok or status.llvm_version is None or not library:
        return
    library_id = _file_id(library)
    path = _cache_file(key)
    if library_id is None or path is None:
        return
    entry = {"key": key, "llvm_ok": True, "llvm_version": list(status.llvm_version),
             "cuda_ok": status.cuda_ok, "llvm_library": library, "llvm_library_id": library_id}
    from pathlib import Path

    from ._util import atomic_write

    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        atomic_write(Path(path), lambda f: f.write(json.dumps(entry).encode("utf-8")))
    except OSError:
        pass


def _probe(refresh: bool, timeout: float, disk_cache: bool = False) -> BackendStatus:
    global _cached
    if _cached is not None and not refresh:
        return _cached
    key = None
    if disk_cache:
        try:
            key = _probe_key()
        except Exception:
            key = None
        kept = _read_verdict(key) if key is not None and not refresh else None
        if kept is not None:
            _cached = kept
            return _cached
    import subprocess                    # (not needed when the kept verdict is trusted)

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
    if key is not None and not crashed:
        _store_verdict(key, _cached, info.get("llvm_library"))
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
