"""``docs/plugins.md`` built from the plugin docstrings (the user documentation lives there once).

Every module named in :data:`mi_normalmap.plugins.PLUGINS` documents its plugin in its module
docstring (which is also the plugin class's ``__doc__``), written in the reStructuredText
subset this module converts to Markdown:

* a section title underlined with ``-``, ``=`` or ``~`` -> a ``###`` heading;
* a simple table (rows between ``=====  =====`` borders; a row whose first cell is empty
  continues the row above) -> a Markdown table;
* a paragraph ending in ``::`` followed by an indented block -> that paragraph ending in ``:``
  and a fenced code block (``xml`` if the block starts with ``<``, ``python`` if with ``{``,
  ``[``, ``mi.`` or an import, ``sh`` if with a ``python`` command, else ``text``);
* inline literals ````x```` and roles ``:mod:`x```, ``:func:`x``` ... -> ```x```.

Everything else (paragraphs, ``*`` lists, ``**bold**``) is the same in both languages.
Importing the plugin modules needs no Mitsuba variant, and neither does this module.

``python tools/make_plugin_docs.py [--check] [PATH]`` (default PATH: docs/plugins.md) writes
the file (atomically), or with ``--check`` exits 1 if it is not up to date.
"""
from __future__ import annotations

import importlib
import re
from pathlib import Path

from .._util import atomic_write

__all__ = ["DOCS_PATH", "COMMAND", "rst_to_markdown", "plugins_markdown", "write"]

#: The generated page.
DOCS_PATH = Path(__file__).resolve().parents[2] / "docs" / "plugins.md"

#: The command that regenerates the page.
COMMAND = "python tools/make_plugin_docs.py"
_BORDER = re.compile(r"^=+( +=+)+ *$")
_UNDERLINE = re.compile(r"^([-=~])\1{2,} *$")
_ROLE = re.compile(r":(?:mod|func|class|data|meth|attr|obj):`~?([^`]+)`")


def _inline(text: str) -> str:
    """RST inline markup -> Markdown: ``x`` -> `x`, :role:`x` -> `x`."""
    return _ROLE.sub(r"`\1`", text).replace("``", "`")


def _columns(border: str) -> list[tuple[int, int]]:
    """(start, end) character spans of a simple table's columns, from its border line."""
    return [m.span() for m in re.finditer(r"=+", border)]


def _cells(line: str, spans: list[tuple[int, int]]) -> list[str]:
    """A table row split at the column starts (the last column runs to the line's end)."""
    starts = [s for s, _ in spans] + [None]
    return [line[starts[k]:starts[k + 1]].strip() for k in range(len(spans))]


def _table(lines: list[str]) -> list[str]:
    """A simple RST table (its lines, borders included) as Markdown table lines."""
    spans = _columns(lines[0])
    borders = [i for i, ln in enumerate(lines) if _BORDER.match(ln)]
    rows: list[list[str]] = []
    header_rows = 0
    for i, line in enumerate(lines):
        if i in borders:
            if len(borders) > 2 and i == borders[1]:
                header_rows = len(rows)
            continue
        if not line.strip():
            continue
        cells = _cells(line, spans)
        if rows and not cells[0]:  # continuation of the row above
            rows[-1] = [f"{a} {b}".strip() for a, b in zip(rows[-1], cells)]
        else:
            rows.append(cells)
    if header_rows == 0:
        rows.insert(0, [""] * len(spans))
        header_rows = 1
    out = []
    for k, row in enumerate(rows):
        out.append("| " + " | ".join(_inline(c).replace("|", "\\|") for c in row) + " |")
        if k == header_rows - 1:
            out.append("|" + "|".join("---" for _ in row) + "|")
    return out


def _language(first: str) -> str:
    """Fence language of a literal block from its first line: XML, Python or plain text."""
    if first.startswith("<"):
        return "xml"
    if first.startswith(("{", "[", "mi.", "import ", "from ", "python ", ".venv/")):
        return "python" if not first.startswith(("python ", ".venv/")) else "sh"
    return "text"


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip(" "))


def rst_to_markdown(text: str, heading: str = "###") -> str:
    """Convert a docstring in the supported RST subset (module docstring) to Markdown.

    Args:
        text: the docstring (as ``__doc__``: first line unindented, the rest flush left).
        heading: the Markdown prefix of section titles.

    Returns:
        Markdown text ending with one newline.
    """
    lines = text.strip("\n").splitlines()
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        nxt = lines[i + 1] if i + 1 < len(lines) else ""
        if line.strip() and _UNDERLINE.match(nxt) and len(nxt.strip()) >= len(line.strip()):
            out += [f"{heading} {_inline(line.strip())}", ""]
            i += 2
            continue
        if _BORDER.match(line):
            # The table ends at the first border followed by a blank line (or the end).
            j = i + 1
            while j < len(lines) and not (_BORDER.match(lines[j]) and (
                    j + 1 == len(lines) or not lines[j + 1].strip())):
                j += 1
            out += _table(lines[i:j + 1])
            i = j + 1
            continue
        if line.rstrip().endswith("::"):
            stripped = line.rstrip()[:-1]
            if stripped.strip() != ":":
                out.append(_inline(stripped))
            base = _indent(line)
            j = i + 1
            block: list[str] = []
            while j < len(lines) and (not lines[j].strip() or _indent(lines[j]) > base):
                block.append(lines[j])
                j += 1
            while block and not block[-1].strip():
                block.pop()
            body = [ln for ln in block if ln.strip()]
            cut = min(_indent(ln) for ln in body) if body else 0
            code = [ln[cut:] for ln in block]
            while code and not code[0].strip():
                code.pop(0)
            lang = _language(code[0].lstrip() if code else "")
            out += ["", f"```{lang}", *code, "```", ""]
            i = j
            continue
        out.append(_inline(line))
        i += 1
    text = "\n".join(out)
    return re.sub(r"\n{3,}", "\n\n", text).strip("\n") + "\n"


def _plugin_docs() -> list[tuple[str, str, str]]:
    """(XML type, module name, module docstring) for every registered plugin, in order."""
    from . import PLUGINS

    out = []
    for xml_type, module in PLUGINS.items():
        mod = importlib.import_module(f"{__package__}.{module}")
        if not mod.__doc__:
            raise ValueError(f"{mod.__name__} has no docstring; every plugin module must "
                             f"document its plugin")
        out.append((xml_type, mod.__name__, mod.__doc__))
    return out


def plugins_markdown() -> str:
    """The whole ``docs/plugins.md``: an index table, then one section per plugin."""
    docs = _plugin_docs()
    parts = [
        "# Plugins",
        "",
        f"<!-- Generated by `{COMMAND}` from the plugin module docstrings; edit those, "
        f"then re-run the command (a test checks that this file is up to date). -->",
        "",
        "Mitsuba plugins written in Python. Register them for the active variant with "
        "`mi_normalmap.register()` (after `mi_normalmap.set_variant()`), then use their XML "
        "type in scene files or dictionaries.",
        "",
        "| XML type | module | summary |",
        "|---|---|---|",
    ]
    for xml_type, module, doc in docs:
        summary = _inline(doc.strip().splitlines()[0]).replace("|", "\\|")
        parts.append(f"| [`{xml_type}`](#{xml_type}) | `{module}` | {summary} |")
    for xml_type, module, doc in docs:
        parts += ["", f"## {xml_type}", "", f"Module `{module}`.", "", rst_to_markdown(doc)]
    return "\n".join(parts).rstrip("\n") + "\n"


def write(path=DOCS_PATH) -> Path:
    """Write :func:`plugins_markdown` to ``path`` atomically (temporary file + rename)."""
    data = plugins_markdown().encode("utf-8")
    return atomic_write(Path(path), lambda f: f.write(data))
