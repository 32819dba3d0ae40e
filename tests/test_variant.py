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
    monkeypatch.setattr(V.subprocess, "run", fake_run)
    thread = V.probe_in_background()
    while not calls:
        time.sleep(0.001)
    threading.Timer(0.05, release.set).start()
    status = V.probe_backends()
    thread.join(5)
    assert len(calls) == 1 and status.llvm_ok and status.llvm_version == (19, 1, 7)
    assert V.probe_backends() is status
