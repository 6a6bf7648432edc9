"""Execute ``examples/tutorial.ipynb`` top to bottom and write it back with its outputs (host side).

    python -m jaxtvfc.analysis.tutorial            # from the repository root: regenerate the outputs (~1.5 min)
    python -m jaxtvfc.analysis.tutorial --check    # execute a copy; compare its numbers with the committed ones

The notebook runs in a fresh kernel of this interpreter (nbclient, a kernelspec installed into a
temporary folder), so it uses the jaxtvfc this interpreter imports. Outputs are stored without
execution counts' timing metadata, so a rerun that computes the same numbers writes the same
file up to the images' bytes. :func:`numbers` is what ``tests/test_notebook.py`` compares: every
number printed by a code cell, in order (images are compared by count, not by bytes).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
from pathlib import Path

NOTEBOOK = Path("examples") / "tutorial.ipynb"
"""The notebook, relative to the working directory (the repository root)."""
_NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")


def execute(path=NOTEBOOK, timeout: int = 900):
    """The notebook at ``path``, executed (an ``nbformat`` node; the file is not written)."""
    import nbclient
    import nbformat
    from ipykernel.kernelspec import install

    nb = nbformat.read(str(path), as_version=4)
    with tempfile.TemporaryDirectory(prefix="jaxtvfc-kernel-") as tmp:
        install(prefix=tmp, kernel_name="jaxtvfc-tutorial")
        old = os.environ.get("JUPYTER_PATH")
        os.environ["JUPYTER_PATH"] = str(Path(tmp) / "share" / "jupyter")
        try:
            nbclient.NotebookClient(nb, timeout=timeout, kernel_name="jaxtvfc-tutorial",
                                    resources={"metadata": {"path": tmp}}).execute()
        finally:
            if old is None:
                os.environ.pop("JUPYTER_PATH", None)
            else:
                os.environ["JUPYTER_PATH"] = old
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    for cell in nb.cells:
        cell.metadata.pop("execution", None)
    return nb


def text_outputs(nb) -> str:
    """The printed text of every code cell (stream outputs), in order."""
    return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
                   if o.output_type == "stream")


def numbers(nb) -> list[float]:
    """Every number the code cells printed, in order."""
    return [float(x) for x in _NUMBER.findall(text_outputs(nb))]


def images(nb) -> int:
    """How many PNG images the outputs hold."""
    return sum(1 for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
               if o.output_type in ("display_data", "execute_result") and "image/png" in o.get("data", {}))


def main(argv=None) -> int:
    import nbformat

    ap = argparse.ArgumentParser(prog="python -m jaxtvfc.analysis.tutorial", description=__doc__.split("\n\n")[0])
    ap.add_argument("--notebook", default=str(NOTEBOOK), help="the notebook (default examples/tutorial.ipynb)")
    ap.add_argument("--check", action="store_true", help="execute a copy; compare its numbers with the committed ones")
    args = ap.parse_args(argv)
    path = Path(args.notebook)
    if not path.is_file():
        print(f"ERROR: --notebook: {path} is not a file (run from the repository root, or give --notebook PATH)",
              file=sys.stderr)
        return 2
    nb = execute(path)
    if args.check:
        committed = nbformat.read(str(path), as_version=4)
        a, b = numbers(nb), numbers(committed)
        same = len(a) == len(b) and all(abs(x - y) <= 1e-6 * max(1.0, abs(y)) for x, y in zip(a, b))
        print(f"{len(a)} numbers, {images(nb)} images: " + ("the committed ones" if same else "DIFFERENT"))
        return 0 if same and images(nb) == images(committed) else 1
    nbformat.write(nb, str(path))
    print(f"wrote {path} ({len(numbers(nb))} numbers, {images(nb)} images)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
