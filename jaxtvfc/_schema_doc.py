"""Regenerate the schema tables of ``docs/scenario.md`` from the declarations.

Usage: ``python -m jaxtvfc._schema_doc docs/scenario.md`` (``tests/test_declaration.py`` fails
while the file and the declarations disagree).
"""

from __future__ import annotations

import sys
from pathlib import Path

from jaxtvfc.scenario import render_docs


def main(argv: list[str]) -> int:
    """Rewrite each ``<!-- schema:SECTION -->`` block of the given Markdown file in place."""
    if len(argv) != 1:
        print("usage: python -m jaxtvfc._schema_doc docs/scenario.md", file=sys.stderr)
        return 2
    path = Path(argv[0])
    path.write_text(render_docs(path.read_text()))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
