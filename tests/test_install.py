"""A non-editable install carries the package, its subpackages and the shipped scenes.

``pip install .`` (a built wheel, not the source tree) into a fresh virtual environment, then,
from a directory that is not the repository: ``mi-normalmap render brickwall`` (a shipped
scene by name) and the same scene through the API (``mi_normalmap.scenes.SCENES_DIR``) both
render, and the package's files come from that environment, not from the checkout.

The fresh environment gets Mitsuba, Dr.Jit and numpy from this one through a ``.pth`` line
(no second copy of the wheels): only mi-normalmap itself is installed; pip builds its wheel
in an isolated build environment, as for any user.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

from tests.support import REPO

_IGNORED = shutil.ignore_patterns(".git", ".venv", "out", "build", "*.egg-info", "__pycache__",
                                  ".pytest_cache", ".hypothesis")


def test_listed_subpackages_match_the_tree():
    """pyproject's explicit package list holds every subpackage of mi_normalmap (a new one
    that is not listed would be missing from the wheel)."""
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    found = {"mi_normalmap"} | {
        "mi_normalmap." + ".".join(p.parent.relative_to(REPO / "mi_normalmap").parts)
        for p in (REPO / "mi_normalmap").rglob("__init__.py") if p.parent != REPO / "mi_normalmap"}
    assert found | {"mi_normalmap.scenes_data"} == listed


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """A fresh venv with mi-normalmap installed from a wheel of a copy of the repository."""
    root = tmp_path_factory.mktemp("install")
    src = root / "src"
    shutil.copytree(REPO, src, ignore=_IGNORED)
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                          check=True, capture_output=True, text=True).stdout.strip()
    # Dependencies from this environment (appended: the fresh site-packages comes first).
    Path(site, "_deps_from_test_env.pth").write_text(sysconfig.get_path("purelib") + "\n")
    # As a user installs it: pip builds the wheel in an isolated build environment (the
    # build backend from the package index, as pyproject's build-system asks).
    proc = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps",
                           "--disable-pip-version-check", str(src)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return venv


def _run(venv: Path, *args, cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def test_cli_renders_a_shipped_scene_from_another_directory(installed, tmp_path):
    """``mi-normalmap render brickwall`` works from an unrelated directory."""
    out = tmp_path / "wall.exr"
    proc = _run(installed, installed / "bin" / "mi-normalmap", "render", "brickwall", "-o", out,
                "--spp", "4", "-D", "width=32", "-D", "height=32", "-q", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert out.is_file() and out.with_suffix(".png").is_file()


def test_api_renders_a_shipped_scene_from_another_directory(installed, tmp_path):
    """The API finds the installed scenes (not the checkout's) and renders one."""
    code = ("import mi_normalmap as mn, mitsuba as mi\n"
            "from mi_normalmap.scenes import SCENES_DIR\n"
            "mn.set_variant('scalar_rgb'); mn.register()\n"
            "scene = mi.load_file(str(SCENES_DIR / 'brickwall.xml'), spp=2, width=16, height=16)\n"
            "img = mi.render(scene)\n"
            "print(mn.__file__); print(SCENES_DIR); print(img.shape)\n")
    proc = _run(installed, installed / "bin" / "python", "-c", code, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    package_file, scenes_dir, shape = proc.stdout.strip().splitlines()[-3:]
    assert Path(package_file).is_relative_to(installed)
    assert Path(scenes_dir).is_relative_to(installed) and Path(scenes_dir).name == "scenes_data"
    assert shape == "(16, 16, 3)"
