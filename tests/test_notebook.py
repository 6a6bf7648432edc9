"""``examples/tutorial.ipynb`` is committed with its outputs, and rerunning it gives them back.

The notebook teaches resilience: one attack in modes ``none`` and ``cl_gain`` with the detector's
alarm and the resilience triangle, a small sweep with its heatmap and its report page, a gradient
checked against a central difference, and a computed sentence interpreting each number.
``python -m jaxtvfc.analysis.tutorial`` regenerates the outputs; this test executes a copy in a fresh
kernel of this interpreter (nbclient) and compares every printed number with the committed ones
(relative 1e-6; images by count, not bytes). The default suite checks the committed outputs
without a kernel: every code cell has run, there is no error, and the teaching is there.
"""

from __future__ import annotations

import base64
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "examples" / "tutorial.ipynb"

nbformat = pytest.importorskip("nbformat", reason="nbformat is in the dev extra (pip install -e '.[dev]')")


def _runner():
    from jaxtvfc.analysis import tutorial

    return tutorial


def test_tutorial_is_committed_with_its_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    run = _runner()
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.get("execution_count") for c in code)  # every cell ran
    assert not [o for c in code for o in c.get("outputs", []) if o.output_type == "error"]
    text = run.text_outputs(nb)
    for must in ("mode none: R_s = ", "mode cl_gain: R_s = ", "alarmed on", "attributable to the attack",
                 "95 % t interval", "report.html:", "central difference"):
        assert must in text, must
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert sum(ln.startswith("-> ") for ln in lines) >= 6  # a sentence interpreting the numbers of each step
    assert run.images(nb) == 3  # the two triangles and the heatmap
    pngs = [o["data"]["image/png"] for c in code for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert all(base64.b64decode(p)[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


@pytest.mark.slow  # a kernel start, four compiles and a sweep: ~1.5 min on two shared cores
def test_tutorial_reruns_to_its_committed_numbers():
    pytest.importorskip("nbclient", reason="nbclient is in the dev extra (pip install -e '.[dev]')")
    pytest.importorskip("ipykernel", reason="ipykernel is in the dev extra (pip install -e '.[dev]')")
    run = _runner()
    fresh = run.execute(NOTEBOOK)
    committed = nbformat.read(NOTEBOOK, as_version=4)
    a, b = run.numbers(fresh), run.numbers(committed)
    assert len(a) == len(b) and len(a) > 50
    assert a == pytest.approx(b, rel=1e-6, abs=1e-9)
    assert run.images(fresh) == run.images(committed) == 3
