"""Build docs/plugins.md from the plugin module docstrings, or check that it is current.

    python tools/make_plugin_docs.py [--check] [PATH]      # default PATH: docs/plugins.md

Exit status 1 with ``--check`` when the page is out of date.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mi_normalmap.plugins import docs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog=docs.COMMAND, description=__doc__.splitlines()[0])
    ap.add_argument("path", nargs="?", default=str(docs.DOCS_PATH), help="output file")
    ap.add_argument("--check", action="store_true", help="only check that it is up to date")
    args = ap.parse_args(argv)
    path = Path(args.path)
    if args.check:
        current = path.read_text(encoding="utf-8") if path.exists() else None
        if current != docs.plugins_markdown():
            print(f"{path} is out of date; run: {docs.COMMAND}", file=sys.stderr)
            return 1
        print(f"{path} is up to date")
        return 0
    print(f"wrote {docs.write(path)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
