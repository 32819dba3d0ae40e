"""docs/plugins.md is generated from the plugin docstrings (mi_normalmap.plugins.docs).

Proved here: the committed page is exactly what the generator makes from the current
docstrings (so the docs cannot drift from the code); every registered plugin has a section
with its parameter table and examples; the RST subset converts as documented (titles, simple
tables with continuation rows, literal blocks with their language, inline literals and roles).
"""
from __future__ import annotations

import subprocess
import sys

import re

from mi_normalmap.plugins import PLUGINS, docs
from tests.support import REPO


def test_docs_plugins_md_is_up_to_date():
    """docs/plugins.md == plugins_markdown(); if not, run the command in the message."""
    assert docs.DOCS_PATH.read_text(encoding="utf-8") == docs.plugins_markdown(), (
        f"docs/plugins.md is out of date: run `{docs.COMMAND}`")


def _tool(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "tools" / "make_plugin_docs.py"), *args],
                          capture_output=True, text=True, timeout=120)


def test_check_mode_detects_a_stale_page(tmp_path):
    """--check exits 0 on a fresh page and 1 on an edited one, naming the fix."""
    page = tmp_path / "plugins.md"
    assert _tool(str(page)).returncode == 0
    assert _tool("--check", str(page)).returncode == 0
    page.write_text(page.read_text() + "edited\n")
    stale = _tool("--check", str(page))
    assert stale.returncode == 1
    assert docs.COMMAND in stale.stderr


def test_every_plugin_has_a_section_with_parameters_and_examples():
    """One '## <xml type>' section per PLUGINS entry, in order, each with a Markdown
    parameter table (Name | Type | Default | Meaning) and fenced XML and Python examples."""
    page = docs.plugins_markdown()
    sections = re.split(r"^## ", page, flags=re.M)[1:]
    assert [s.splitlines()[0] for s in sections] == list(PLUGINS)
    for section in sections:
        name = section.splitlines()[0]
        assert re.search(r"^\| Name \| Type \| Default \| Meaning \|$", section, re.M), name
        assert "```xml\n<bsdf" in section, name
        assert "```python\n{" in section, name
        assert "``" not in section.replace("```", ""), f"{name}: RST literal left over"


def test_rst_subset_conversion():
    """Titles, a simple table with a header and a continuation row, a literal block after a
    paragraph ending in '::', inline literals and roles."""
    rst = """Summary line with ``code`` and :mod:`mi_normalmap.encoding`.

Parameters
----------
======  =====  ==================
Name    Type   Meaning
======  =====  ==================
``a``   float  first line
               continued | here
``b``   bool   short
======  =====  ==================

Example::

    <bsdf type="x">
        <float name="a" value="1"/>
    </bsdf>

A dict::

    {"type": "x"}

Done.
"""
    md = docs.rst_to_markdown(rst)
    assert md.startswith("Summary line with `code` and `mi_normalmap.encoding`.\n")
    assert "### Parameters\n" in md
    assert ("| Name | Type | Meaning |\n|---|---|---|\n"
            "| `a` | float | first line continued \\| here |\n"
            "| `b` | bool | short |\n") in md
    assert ("Example:\n\n```xml\n<bsdf type=\"x\">\n    <float name=\"a\" value=\"1\"/>\n"
            "</bsdf>\n```\n") in md
    assert "A dict:\n\n```python\n{\"type\": \"x\"}\n```\n\nDone.\n" in md
