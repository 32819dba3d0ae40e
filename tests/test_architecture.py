"""The house plan holds: every room imports only from its own floor or below, there is no
import circle, no library module has a ``main()`` (cli.py is the one front door), and no module
is over 900 lines.

Floors, from the ground (README "Layout"): ``_util`` -> ``variant``, ``io``, ``images`` ->
``textures``, ``tangents``, ``plugins`` -> ``meshes``, ``reference``, ``render``, ``bake`` ->
``assets``, ``scenes``, ``batch``, ``recover`` -> ``cli`` (and the package's ``__init__``).
Imports inside functions count as much as those at the top.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.support import REPO

PACKAGE = REPO / "mi_normalmap"

FLOORS = {
    "_util": 0, "_aot": 0,
    "variant": 1, "io": 1, "images": 1,
    "textures": 2, "tangents": 2, "plugins": 2,
    "meshes": 3, "reference": 3, "render": 3, "bake": 3, "scene_checks": 3,
    "assets": 4, "scenes": 4, "batch": 4, "recover": 4,
    "cli": 5, "__init__": 5,
}
MAX_LINES = 900


def _modules() -> dict[str, Path]:
    """Dotted module name (relative to the package) -> file."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__" and len(parts) > 1:
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _room(module: str) -> str:
    return module.split(".")[0]


def _imports(module: str, path: Path) -> set[str]:
    """The package modules ``module`` imports (dotted, relative to the package)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    is_pkg = path.name == "__init__.py"
    here = module.split(".") if is_pkg else module.split(".")[:-1]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - (node.level - 1)] if node.level > 1 else list(here)
                target = base + (node.module.split(".") if node.module else [])
            elif node.module and node.module.split(".")[0] == "mi_normalmap":
                target = node.module.split(".")[1:]
            else:
                continue
            for alias in node.names:
                found.add(".".join(target + [alias.name]) if target else alias.name)
                found.add(".".join(target))
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "mi_normalmap":
                    found.add(".".join(alias.name.split(".")[1:]))
    modules = _modules()
    resolved = set()
    for name in found:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        if name and name != module:
            resolved.add(name)
    return resolved


def test_every_room_has_a_floor():
    rooms = {_room(m) for m in _modules() if m}
    assert rooms <= set(FLOORS), f"rooms without a floor: {sorted(rooms - set(FLOORS))}"


@pytest.mark.parametrize("module", sorted(_modules()))
def test_no_import_from_a_higher_floor(module):
    """A module imports only rooms on its own floor or below."""
    if not module:
        pytest.skip("the package's own __init__ is the top floor")
    floor = FLOORS[_room(module)]
    above = sorted(t for t in _imports(module, _modules()[module]) if FLOORS[_room(t)] > floor)
    assert not above, f"mi_normalmap.{module} (floor {floor}) imports {above}"


def test_no_import_circles():
    """The module import graph is acyclic (package __init__ re-exports excluded)."""
    modules = _modules()
    graph = {m: {t for t in _imports(m, p) if not modules[t].name == "__init__.py"}
             for m, p in modules.items() if p.name != "__init__.py"}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(graph.get(m, ())):
            if state.get(t) == 1:
                raise AssertionError("import circle: " + " -> ".join(stack[stack.index(t):] + [t]))
            if t in graph and not state.get(t):
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if not state.get(m):
            visit(m)


@pytest.mark.parametrize("module", sorted(_modules()))
def test_library_modules_have_no_main_and_stay_small(module):
    path = _modules()[module]
    text = path.read_text(encoding="utf-8")
    tree = ast.parse(text)
    if module != "cli":
        mains = [n.name for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "main"]
        assert not mains, f"{path} has a main(): commands belong in cli.py"
        assert "__main__" not in text, f"{path} runs as a script: commands belong in cli.py"
    assert len(text.splitlines()) <= MAX_LINES, f"{path} has {len(text.splitlines())} lines"
