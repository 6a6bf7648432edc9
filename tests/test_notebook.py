"""``examples/tutorial.ipynb`` runs top to bottom (nbclient, a fresh ``python3`` kernel of this
interpreter): one scenario, a sweep, a heatmap, a line plot and a gradient (checked against a central
difference inside the notebook). Notebooks are where these users work, so the suite executes it."""

from __future__ import annotations

import base64
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "examples" / "tutorial.ipynb"

nbformat = pytest.importorskip("nbformat", reason="nbformat is in the dev extra (pip install -e '.[dev]')")
nbclient = pytest.importorskip("nbclient", reason="nbclient is in the dev extra (pip install -e '.[dev]')")
pytest.importorskip("ipykernel", reason="ipykernel is in the dev extra (pip install -e '.[dev]')")


def _kernel(tmp_path) -> str:
    """A kernelspec named for this interpreter (the notebook runs in the test's environment)."""
    from ipykernel.kernelspec import install

    prefix = tmp_path / "jupyter"
    install(prefix=str(prefix), kernel_name="jaxtvfc-test")
    return str(prefix / "share" / "jupyter")


@pytest.mark.slow  # a kernel start and a sweep: ~1 min alone, more on shared cores (.ci/run runs -m slow)
def test_tutorial_notebook_runs(tmp_path, monkeypatch):
    monkeypatch.setenv("JUPYTER_PATH", _kernel(tmp_path))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=900, kernel_name="jaxtvfc-test",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert "restoration R_s = " in text and "runs; columns:" in text and "central difference" in text
    pngs = [o["data"]["image/png"] for o in outputs if o.output_type in ("display_data", "execute_result")
            and "image/png" in o.get("data", {})]
    assert len(pngs) == 2  # the heatmap and the line plot
    assert all(base64.b64decode(p)[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
