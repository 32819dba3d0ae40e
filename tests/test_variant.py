"""Variant selection and the LLVM probe (mi_normalmap.variant).

The broken-LLVM case is reproduced for real where Debian's libLLVM 15 is installed: Dr.Jit
honours ``DRJIT_LIBLLVM_PATH``, so a child process pointed at libLLVM 15 aborts exactly as
on a stock Debian 12 machine. The probe must report it, and never take this process down.
"""
from __future__ import annotations

import glob
import subprocess
import sys
import warnings

import pytest

from mi_normalmap import variant as V

LLVM15 = sorted(glob.glob("/usr/lib/*/libLLVM-15.so*") + glob.glob("/usr/lib/libLLVM-15.so*"))


def _lines_in_child(env_extra: dict[str, str], code: str) -> list[str]:
    """Run ``code`` in a fresh Python (``env_extra`` added, no $MI_NORMALMAP_VARIANT); it must
    exit 0 (a Dr.Jit abort would not); return its stdout lines."""
    import os

    env = dict(os.environ, **env_extra)
    env.pop("MI_NORMALMAP_VARIANT", None)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.splitlines()


def test_probe_reports_working_llvm_here():
    """This machine's set-up (make setup) installs a working libLLVM: the probe says so."""
    status = V.probe_backends()
    if not status.llvm_ok:
        pytest.skip(status.message)
    assert status.llvm_version is not None and status.llvm_version[0] >= 16
    assert status.message == ""


@pytest.mark.skipif(not LLVM15, reason="libLLVM 15 is not installed here")
def test_broken_llvm_is_detected_without_crashing():
    """With libLLVM 15 Dr.Jit aborts on dr.minimum: the probe survives, names version and fix,
    set_variant('llvm_ad_rgb') raises RuntimeError, auto-selection falls back with a warning."""
    code = (
        "import warnings, mi_normalmap as mn\n"
        "s = mn.probe_backends()\n"
        "print('OK' if not s.llvm_ok else 'MISSED'); print(s.message)\n"
        "try:\n    mn.set_variant('llvm_ad_rgb'); print('NO-RAISE')\n"
        "except RuntimeError as e:\n    print('RAISED', e)\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always'); print('AUTO', mn.set_variant(), len(w))\n"
    )
    lines = _lines_in_child({"DRJIT_LIBLLVM_PATH": LLVM15[0]}, code)
    assert lines[0] == "OK"
    assert "libLLVM 15" in lines[1] and "libllvm19" in lines[1]
    assert lines[2].startswith("RAISED") and "libllvm19" in lines[2]
    assert lines[3].startswith("AUTO scalar_rgb") and not lines[3].endswith(" 0")


def test_missing_llvm_is_reported():
    """No libLLVM at all (a bad DRJIT_LIBLLVM_PATH): reported with the install command."""
    code = "import mi_normalmap as mn; s = mn.probe_backends(); print(s.llvm_ok, s.llvm_version); print(s.message)"
    first, message = _lines_in_child({"DRJIT_LIBLLVM_PATH": "/nonexistent/libLLVM.so"}, code)[:2]
    assert first == "False None"
    assert "no usable libLLVM" in message and V.LLVM_FIX in message


def test_unknown_variant_is_rejected_with_choices():
    """A misspelt variant names itself and the available ones."""
    with pytest.raises(ValueError, match=r"unknown Mitsuba variant 'llvm_rgb'.*scalar_rgb"):
        V.set_variant("llvm_rgb")


def test_environment_override(monkeypatch):
    """$MI_NORMALMAP_VARIANT wins over automatic selection and is validated like a name."""
    import mitsuba as mi

    before = mi.variant()
    monkeypatch.setenv(V.ENV_VAR, "scalar_rgb")
    assert V.set_variant() == "scalar_rgb" and mi.variant() == "scalar_rgb"
    monkeypatch.setenv(V.ENV_VAR, "bogus")
    with pytest.raises(ValueError, match=r"\$MI_NORMALMAP_VARIANT: unknown Mitsuba variant 'bogus'"):
        V.set_variant()
    if before:
        mi.set_variant(before)


def test_auto_selection_prefers_fastest_working_backend():
    """Without a name: cuda if it works, else llvm if it works, else scalar (with a warning)."""
    import mitsuba as mi

    before = mi.variant()
    status = V.probe_backends()
    expected = "cuda_ad_rgb" if status.cuda_ok else "llvm_ad_rgb" if status.llvm_ok else "scalar_rgb"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        import os
        saved = os.environ.pop(V.ENV_VAR, None)
        try:
            assert V.set_variant() == expected
        finally:
            if saved is not None:
                os.environ[V.ENV_VAR] = saved
    assert any(issubclass(w.category, RuntimeWarning) for w in caught) == (expected == "scalar_rgb")
    if before:
        mi.set_variant(before)


def test_import_has_no_side_effects():
    """Importing the package sets no variant and registers nothing."""
    lines = _lines_in_child({}, "import mitsuba as mi, mi_normalmap, mi_normalmap.plugins as p; "
                                "print(mi.variant(), sorted(p.registered_variants()))")
    assert lines == ["None []"]


def test_register_needs_a_variant_and_is_idempotent():
    """register() without a variant raises; with one it registers once per variant."""
    code = ("import mi_normalmap as mn\n"
            "try:\n    mn.register(); print('NO-RAISE')\n"
            "except RuntimeError as e:\n    print('RAISED')\n"
            "mn.set_variant('scalar_rgb'); a = mn.register(); b = mn.register()\n"
            "import mi_normalmap.plugins as p; print(a == b, sorted(p.registered_variants()))\n")
    assert _lines_in_child({}, code) == ["RAISED", "True ['scalar_rgb']"]


@pytest.mark.skipif(not LLVM15, reason="libLLVM 15 is not installed here")
def test_tangents_never_touch_a_broken_llvm():
    """With libLLVM 15 and no variant set, tangent code picks the numpy backend (it would
    otherwise abort on dr.minimum), and an explicit backend='llvm' is a ValueError naming
    the fix."""
    code = (
        "import numpy as np\n"
        "from mi_normalmap import tangents as T\n"
        "p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)\n"
        "uv = p[:, :2].copy(); f = np.array([[0, 1, 2]])\n"
        "print(T.resolve_backend(None), T.corner_tangents(p, uv, f)[0, 0].tolist())\n"
        "try:\n    T.corner_tangents(p, uv, f, backend='llvm'); print('NO-RAISE')\n"
        "except ValueError as e:\n    print('RAISED', e)\n"
    )
    lines = _lines_in_child({"DRJIT_LIBLLVM_PATH": LLVM15[0]}, code)
    assert lines[0] == "numpy [1.0, 0.0, 0.0, 1.0]"
    assert lines[1].startswith("RAISED backend='llvm'") and "libllvm19" in lines[1]


def test_functions_that_need_a_variant_say_so_by_name():
    """Without an active variant, every entry point that builds Mitsuba objects raises one
    RuntimeError naming itself and the call that fixes it."""
    code = (
        "import numpy as np\n"
        "from mi_normalmap import meshes, render, plugins\n"
        "m = meshes.TriMesh(np.eye(3, dtype=np.float32), np.array([[0, 1, 2]]))\n"
        "for call in (lambda: meshes.to_mitsuba(m), lambda: render.render({}),\n"
        "             lambda: plugins.register()):\n"
        "    try:\n        call(); print('NO-RAISE')\n"
        "    except RuntimeError as e:\n        print(e)\n"
    )
    lines = _lines_in_child({}, code)
    assert len(lines) == 3
    for line, name in zip(lines, ("to_mitsuba", "render", "mi_normalmap.register()")):
        assert line.startswith(name) and "no Mitsuba variant is active" in line, line
        assert "mi_normalmap.set_variant()" in line


def test_background_probe_is_shared_with_later_calls(monkeypatch):
    """probe_in_background() runs the child once: a probe_backends() call made meanwhile
    waits for it and returns its result instead of starting a second child."""
    import json
    import threading
    import time

    calls = []
    release = threading.Event()

    def fake_run(*args, **kwargs):
        calls.append(args)
        release.wait(5)
        out = json.dumps({"llvm_ok": True, "llvm_version": [19, 1, 7], "cuda_ok": False})
        return subprocess.CompletedProcess(args, 0, stdout=out + "\n", stderr="")

    monkeypatch.setattr(V, "_cached", None)
    monkeypatch.setattr(subprocess, "run", fake_run)
    thread = V.probe_in_background()
    while not calls:
        time.sleep(0.001)
    threading.Timer(0.05, release.set).start()
    status = V.probe_backends()
    thread.join(5)
    assert len(calls) == 1 and status.llvm_ok and status.llvm_version == (19, 1, 7)
    assert V.probe_backends() is status


# ---------------------------------------------------------------------------------------
# The verdict kept on disk (probe_backends(disk_cache=True), the command line's call)
# ---------------------------------------------------------------------------------------
_KEPT_TWICE = (
    "import json, resource, sys\n"
    "from mi_normalmap import variant as V\n"
    "s = V.probe_backends(disk_cache=True)\n"
    "r = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
    "print(json.dumps([s.llvm_ok, s.llvm_version, s.cuda_ok, s.message,\n"
    "                  r.ru_utime + r.ru_stime > 0, 'subprocess' in sys.modules]))\n"
)


def _kept_files(folder) -> list:
    return sorted(p.name for p in folder.glob("backend-probe-*.json"))


def test_kept_verdict_is_used_by_the_next_process(tmp_path):
    """A working backend's verdict is written by the first process and read by the next,
    which then starts no child and gets the same answer."""
    import json

    env = {V.CACHE_DIR_VAR: str(tmp_path)}
    if not V.probe_backends().llvm_ok:
        pytest.skip("the LLVM backend does not work here (nothing is kept)")
    first = json.loads(_lines_in_child(env, _KEPT_TWICE)[0])
    assert first[0] is True and first[4] is True          # probed in a child ...
    assert len(_kept_files(tmp_path)) == 1                # ... and kept
    second = json.loads(_lines_in_child(env, _KEPT_TWICE)[0])
    assert second[:4] == first[:4]
    assert second[4] is False and second[5] is False      # no child, not even subprocess


def _fake_child(monkeypatch, llvm_ok=True, returncode=0, library="from the process"):
    """subprocess.run replaced by a child that reports ``llvm_ok``; returns its call list.
    ``library``: the libLLVM it says it loaded (default: the one this process has mapped)."""
    import json

    calls = []
    if library == "from the process":
        import drjit as dr

        dr.has_backend(dr.JitBackend.LLVM)
        library = V._loaded_llvm()
        version = list(dr.detail.llvm_version())
    else:
        version = [19, 1, 7]

    def fake_run(*args, **kwargs):
        calls.append(args)
        out = json.dumps({"llvm_ok": llvm_ok, "llvm_version": version, "cuda_ok": False,
                          "llvm_library": library})
        return subprocess.CompletedProcess(args, returncode, stdout=out + "\n", stderr="")

    monkeypatch.setattr(V, "_cached", None)
    monkeypatch.setattr(subprocess, "run", fake_run)
    return calls


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv(V.CACHE_DIR_VAR, str(tmp_path))
    return tmp_path


def test_kept_verdict_round_trip_and_corrupt_file(cache_dir, monkeypatch):
    """Kept "works" verdict: the next probe needs no child. A corrupt, truncated or foreign
    file: the child runs again, as without the file, and the file is written anew."""
    calls = _fake_child(monkeypatch)
    if V._loaded_llvm() is None:
        pytest.skip("no libLLVM mapped in this process")
    status = V.probe_backends(disk_cache=True)
    assert status.llvm_ok and len(calls) == 1
    (kept,) = cache_dir.glob("backend-probe-*.json")
    good = kept.read_text()
    monkeypatch.setattr(V, "_cached", None)
    assert V.probe_backends(disk_cache=True) == status and len(calls) == 1
    for bad in ("", "{", "[1, 2]", '{"key": 1}', good.replace('"llvm_ok": true', '"llvm_ok": 1'),
                good.replace('"llvm_version": [', '"llvm_version": [0, ')):
        kept.write_text(bad)
        monkeypatch.setattr(V, "_cached", None)
        before = len(calls)
        assert V.probe_backends(disk_cache=True) == status
        assert len(calls) == before + 1, bad
        assert kept.read_text() == good                    # rewritten by the child's verdict
    # without disk_cache (the library's own calls) the file is not read
    monkeypatch.setattr(V, "_cached", None)
    V.probe_backends()
    assert len(calls) == before + 2


def test_tangent_backend_choice_reads_the_kept_verdict(cache_dir, monkeypatch):
    """The tangent calls' backend choice (``resolve_backend``) uses a kept "works" verdict as
    the command line does: a new process's first tangent call starts no child; without a
    kept verdict it probes in a child, and keeps what it found."""
    from mi_normalmap.tangents.backend import resolve_backend

    calls = _fake_child(monkeypatch)
    if V._loaded_llvm() is None:
        pytest.skip("no libLLVM mapped in this process")
    monkeypatch.setattr(V, "_cached", None)
    # "llvm" asked for: the probe decides whether it may run (with no argument an active
    # Mitsuba llvm variant would decide, as in the rest of the suite, without a probe)
    assert resolve_backend("llvm") == "llvm" and len(calls) == 1    # no file yet: a child
    assert len(_kept_files(cache_dir)) == 1
    monkeypatch.setattr(V, "_cached", None)                         # a new process
    assert resolve_backend("llvm") == "llvm" and len(calls) == 1    # the kept verdict


def test_failed_or_crashed_verdict_is_never_kept(cache_dir, monkeypatch):
    """A broken backend, or a child that died (even one that printed "ok" first), leaves
    no file: the next process probes again."""
    for llvm_ok, rc in ((False, 0), (True, -6), (False, -9)):
        calls = _fake_child(monkeypatch, llvm_ok=llvm_ok, returncode=rc)
        status = V.probe_backends(disk_cache=True)
        assert not status.llvm_ok and len(calls) == 1
        assert _kept_files(cache_dir) == []


def test_kept_verdict_for_another_library_is_not_trusted(cache_dir, monkeypatch):
    """The file says the child loaded another libLLVM than the one this process maps (the
    key missed a change): not trusted, the child runs."""
    calls = _fake_child(monkeypatch)
    if V._loaded_llvm() is None:
        pytest.skip("no libLLVM mapped in this process")
    V.probe_backends(disk_cache=True)
    (kept,) = cache_dir.glob("backend-probe-*.json")
    import json

    entry = json.loads(kept.read_text())
    other = next((p for p in LLVM15 if V._file_id(p) != entry["llvm_library_id"]), None)
    if other is None:
        other = str(cache_dir / "libLLVM-99.so.1")
        with open(other, "wb") as f:
            f.write(b"not a library")
    entry["llvm_library"], entry["llvm_library_id"] = other, V._file_id(other)
    kept.write_text(json.dumps(entry))
    monkeypatch.setattr(V, "_cached", None)
    assert V.probe_backends(disk_cache=True).llvm_ok and len(calls) == 2
    # a library file changed since it was kept (size / mtime): not trusted either
    entry = json.loads(kept.read_text())
    entry["llvm_library_id"][1] += 1
    kept.write_text(json.dumps(entry))
    monkeypatch.setattr(V, "_cached", None)
    V.probe_backends(disk_cache=True)
    assert len(calls) == 3


def test_probe_key_changes_with_each_input(tmp_path, monkeypatch):
    """Each thing that decides the verdict changes the key (so the file name)."""
    import os
    import types

    for var in (V.LLVM_PATH_VAR, "LD_LIBRARY_PATH", "LD_PRELOAD", "CUDA_VISIBLE_DEVICES"):
        monkeypatch.delenv(var, raising=False)
    libdir = tmp_path / "lib"
    libdir.mkdir()
    fake_drjit = tmp_path / "drjit"
    fake_drjit.mkdir()
    (fake_drjit / "libdrjit-core.so").write_bytes(b"x" * 10)
    (fake_drjit / "__init__.py").write_text("__version__ = '1.5.0'\n")
    spec = types.SimpleNamespace(submodule_search_locations=[str(fake_drjit)])
    import importlib.util

    monkeypatch.setattr(importlib.util, "find_spec", lambda name: spec)
    seen = [V._probe_key()]
    assert seen[0] == V._probe_key()                      # deterministic

    def changed(what):
        key = V._probe_key()
        assert key not in seen, what
        seen.append(key)

    (fake_drjit / "libdrjit-core.so").write_bytes(b"x" * 11)
    changed("Dr.Jit's library rebuilt")
    (fake_drjit / "__init__.py").write_text("__version__ = '1.6.0'\n")
    changed("Dr.Jit's version")
    monkeypatch.setenv("LD_LIBRARY_PATH", str(libdir))
    changed("LD_LIBRARY_PATH")
    (libdir / "libLLVM-20.so.1").write_bytes(b"llvm")
    changed("a libLLVM installed where dlopen looks")
    os.utime(libdir / "libLLVM-20.so.1", ns=(1, 1))
    changed("that libLLVM replaced (mtime)")
    (libdir / "libcuda.so.1").write_bytes(b"cuda")
    changed("a CUDA driver installed")
    monkeypatch.setattr(V, "_LIB_DIRS", (*V._LIB_DIRS, str(tmp_path / "sys")))
    (tmp_path / "sys").mkdir()
    (tmp_path / "sys" / "libLLVM.so.21.1").write_bytes(b"llvm")
    changed("a libLLVM in a folder Dr.Jit globs")
    monkeypatch.setenv(V.LLVM_PATH_VAR, str(libdir / "libLLVM-20.so.1"))
    changed("DRJIT_LIBLLVM_PATH")
    (libdir / "libLLVM-20.so.1").write_bytes(b"llvm 20.1.1")
    changed("the forced library's contents")
    monkeypatch.setenv("LD_PRELOAD", "/x/libfoo.so")
    changed("LD_PRELOAD")
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "1")
    changed("CUDA_VISIBLE_DEVICES")
    monkeypatch.setattr(V.sys, "executable", str(tmp_path / "python"))
    changed("another Python")
    monkeypatch.setattr(V.os, "uname", lambda: ("Linux", "other-host", "6", "#1", "x86_64"))
    changed("another machine")
    assert len({V._cache_file(k) for k in seen}) == len(seen)


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    """$MI_NORMALMAP_CACHE_DIR, else $XDG_CACHE_HOME/mi-normalmap, else ~/.cache; set empty:
    no file at all (always a child)."""
    monkeypatch.setenv(V.CACHE_DIR_VAR, str(tmp_path / "c"))
    assert V.probe_cache_dir() == str(tmp_path / "c")
    monkeypatch.delenv(V.CACHE_DIR_VAR)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert V.probe_cache_dir() == str(tmp_path / "xdg" / "mi-normalmap")
    monkeypatch.setenv("XDG_CACHE_HOME", "relative")              # not absolute: ignored
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert V.probe_cache_dir() == str(tmp_path / "home" / ".cache" / "mi-normalmap")
    monkeypatch.setenv(V.CACHE_DIR_VAR, "")
    assert V.probe_cache_dir() is None
    calls = _fake_child(monkeypatch, library=None)
    V.probe_backends(disk_cache=True)
    monkeypatch.setattr(V, "_cached", None)
    V.probe_backends(disk_cache=True)
    assert len(calls) == 2


@pytest.mark.skipif(not LLVM15, reason="libLLVM 15 is not installed here")
def test_command_with_a_kept_verdict_never_touches_a_broken_llvm(tmp_path):
    """A "works" verdict kept for this machine, then $DRJIT_LIBLLVM_PATH points Dr.Jit at
    libLLVM 15; and a "works" verdict forged under that very key naming libLLVM 19: the
    command still probes (another key / the mapped library differs), finds it broken, uses
    numpy and exits 0 (an abort would be status -6)."""
    import json
    import os

    import numpy as np

    if not V.probe_backends().llvm_ok:
        pytest.skip("the LLVM backend does not work here")
    env = dict(os.environ, **{V.CACHE_DIR_VAR: str(tmp_path)})
    env.pop(V.ENV_VAR, None)
    subprocess.run([sys.executable, "-m", "mi_normalmap.cli", "doctor", "--check"], env=env,
                   check=True, capture_output=True)
    (good,) = tmp_path.glob("backend-probe-*.json")
    entry = json.loads(good.read_text())
    forged = dict(entry)
    env[V.LLVM_PATH_VAR] = LLVM15[0]
    forged["key"] = json.loads(subprocess.run(
        [sys.executable, "-c", "import json; from mi_normalmap import variant as V; "
                               "print(json.dumps(V._probe_key()))"],
        env=env, check=True, capture_output=True, text=True).stdout)
    name = subprocess.run([sys.executable, "-c", "from mi_normalmap import variant as V; "
                                                 "print(V._cache_file(V._probe_key()))"],
                          env=env, check=True, capture_output=True, text=True).stdout.strip()
    with open(name, "w") as f:
        json.dump(forged, f)
    mesh = tmp_path / "quad.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                    "f 1/1 2/2 3/3\nf 1/1 3/3 4/4\n")
    proc = subprocess.run([sys.executable, "-m", "mi_normalmap.cli", "tangents", str(mesh),
                           "-o", str(tmp_path / "quad.npz")], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    t = np.load(tmp_path / "quad.npz")["tangents"]
    np.testing.assert_allclose(t[..., :3], np.broadcast_to([1, 0, 0], (2, 3, 3)), atol=1e-6)
    assert json.loads(open(name).read()) == forged        # the failure did not overwrite it
