"""The layering of ``jaxtvfc`` (STYLE A3) as an import-linter contract, and the one rule it cannot see.

* ``[tool.importlinter]`` in ``pyproject.toml`` states the whole order of STYLE A.3 as a ``layers``
  contract (model < engine < sweep < sensitivity < views < analysis < cli, every model module in
  its place); ``lint-imports`` checks it on every import, deferred ones inside functions included.
  ``.ci/run`` runs it on the checkout, where the host-side studies live in the top-level
  ``analysis/`` folder (the optional layer ``(jaxtvfc.analysis)`` is absent there); here it runs on
  the checkout, on a copy in the wheel's layout (``analysis/`` as ``jaxtvfc/analysis/``, so the
  studies' layer is checked too) and on copies with a planted violation, so a contract that no
  longer bites fails the suite.
* import-linter reads ``import`` statements only. The host-side ``jaxtvfc.analysis`` (studies,
  paper, bench) is started by the CLI alone, by a plain import: :func:`analysis_mentions` scans
  every string constant and import of the library for it (no layer loads it, or the view layer
  ``jaxtvfc.views``, by a string such as ``importlib.import_module("jaxtvfc.analysis....")``; only
  the CLI imports ``jaxtvfc.analysis``).
"""

from __future__ import annotations

import ast
import shutil
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOT = REPO / "jaxtvfc"
FRONT_DOOR = "cli"  # jaxtvfc/cli/: the one layer allowed to import jaxtvfc.analysis
_SKIP = ("__pycache__", "analysis", "data")  # the checkout's import shims (symlinks), never the library


def _lint(cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["lint-imports", "--config", str(REPO / "pyproject.toml"), "--no-cache"], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def _wheel_layout(tmp: Path) -> Path:
    """A copy of the package as the wheel installs it: ``jaxtvfc/`` with ``analysis/`` inside."""
    shutil.copytree(ROOT, tmp / "jaxtvfc", ignore=shutil.ignore_patterns(*_SKIP))
    shutil.copytree(REPO / "analysis", tmp / "jaxtvfc" / "analysis", ignore=shutil.ignore_patterns("__pycache__"))
    return tmp


def test_the_layers_contract_is_kept():
    proc = _lint(REPO)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert "1 kept, 0 broken" in proc.stdout


def test_the_contract_is_kept_in_the_wheels_layout(tmp_path):
    proc = _lint(_wheel_layout(tmp_path))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert "1 kept, 0 broken" in proc.stdout


def test_the_contract_breaks_on_a_model_module_importing_a_layer_above(tmp_path):
    """A deferred ``import jaxtvfc.engine`` inside a function of ``config.py`` breaks it, naming both."""
    shutil.copytree(ROOT, tmp_path / "jaxtvfc", ignore=shutil.ignore_patterns(*_SKIP))
    config = tmp_path / "jaxtvfc" / "config.py"
    config.write_text(config.read_text() + "\n\ndef _planted():\n    import jaxtvfc.engine\n    return jaxtvfc.engine\n")
    proc = _lint(tmp_path)
    assert proc.returncode == 1, proc.stdout[-3000:]
    assert "jaxtvfc.config is not allowed to import jaxtvfc.engine" in proc.stdout


def test_the_contract_breaks_on_the_views_importing_a_study(tmp_path):
    """In the wheel's layout the studies are a layer: the view layer may not import them (a
    deferred import in ``views/table.py`` breaks the contract), and they may import the views."""
    table = _wheel_layout(tmp_path) / "jaxtvfc" / "views" / "table.py"
    table.write_text(table.read_text() + "\n\ndef _planted():\n    from jaxtvfc.analysis import studies\n"
                     "    return studies\n")
    proc = _lint(tmp_path)
    assert proc.returncode == 1, proc.stdout[-3000:]
    assert "jaxtvfc.views is not allowed to import jaxtvfc.analysis" in proc.stdout
    assert "jaxtvfc.views.table -> jaxtvfc.analysis.studies" in proc.stdout


_LOADED = ("analysis.", "jaxtvfc.analysis", "jaxtvfc.views")


def _docstrings(tree) -> set:
    return {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
            and n.body and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}


def analysis_mentions(root: Path) -> list[str]:
    """``"file:line: text"`` for every string naming ``analysis`` or ``views`` modules anywhere in
    the library under ``root`` (a load by string), and for every import of ``analysis`` outside
    ``root/cli`` (docstrings and comments are not code: skipped; the checkout's shims too)."""
    found = []
    for f in sorted(root.rglob("*.py")):
        rel = f.relative_to(root)
        if rel.parts[0] in _SKIP:
            continue
        tree = ast.parse(f.read_text(), str(f))
        docs = _docstrings(tree)
        for node in ast.walk(tree):
            names, imported = [], False
            if isinstance(node, ast.Import):
                names, imported = [a.name for a in node.names], True
            elif isinstance(node, ast.ImportFrom):
                names, imported = [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names], True
            elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
                names = [node.value]
            elif isinstance(node, ast.JoinedStr):  # f"jaxtvfc.analysis.{name}"
                names = ["".join(v.value for v in node.values if isinstance(v, ast.Constant) and isinstance(v.value, str))]
            for n in names:
                if imported and (rel.parts[0] == FRONT_DOOR or n.startswith("jaxtvfc.views")):
                    continue  # the CLI imports the studies; every layer above may import the views
                if n.startswith(_LOADED) or n == "analysis":
                    found.append(f"{rel}:{node.lineno}: {n}")
    return sorted(set(found))


def test_the_library_never_names_analysis():
    assert analysis_mentions(ROOT) == []


def test_the_string_scan_finds_planted_loads(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "cli").mkdir(parents=True)
    (pkg / "a.py").write_text('"""Docs may say jaxtvfc.analysis."""\nimport importlib\n\n'
                              'def f(name):\n    return importlib.import_module(f"jaxtvfc.analysis.{name}")\n')
    (pkg / "b.py").write_text("from jaxtvfc.analysis import paper\n")
    (pkg / "c.py").write_text("X = 'analysis.bench'\n")
    (pkg / "cli" / "d.py").write_text("from jaxtvfc.analysis import paper\nfrom jaxtvfc.views import heatmap\n")
    (pkg / "cli" / "e.py").write_text("import importlib\nV = importlib.import_module('jaxtvfc.views.report')\n")
    assert analysis_mentions(pkg) == ["a.py:5: jaxtvfc.analysis.", "b.py:1: jaxtvfc.analysis",
                                      "b.py:1: jaxtvfc.analysis.paper", "c.py:1: analysis.bench",
                                      "cli/e.py:2: jaxtvfc.views.report"]


_IMPORT_PROBE = """
import json, pkgutil, importlib, sys
import jax, matplotlib
import matplotlib.pyplot  # noqa: F401 (the baseline: pyplot imported; reading rcParams["backend"] would resolve it)
before = dict(x64=bool(jax.config.jax_enable_x64), backend=matplotlib.rcParams._get_backend_or_none(),
              rc=sorted((k, repr(matplotlib.rcParams[k])) for k in list(matplotlib.rcParams) if k != "backend"))
import jaxtvfc.views, jaxtvfc.analysis
names = [f"{pkg.__name__}.{m.name}" for pkg in (jaxtvfc.views, jaxtvfc.analysis)
         for m in pkgutil.iter_modules(pkg.__path__)]
for name in names:
    importlib.import_module(name)
after = dict(x64=bool(jax.config.jax_enable_x64), backend=matplotlib.rcParams._get_backend_or_none(),
             rc=sorted((k, repr(matplotlib.rcParams[k])) for k in list(matplotlib.rcParams) if k != "backend"))
print(json.dumps(dict(names=names, same=before == after, before=before["x64"], after=after["x64"],
                      backends=[before["backend"], after["backend"]])))
"""


def test_importing_the_views_and_the_studies_changes_nothing_global():
    """Importing every module of ``jaxtvfc.views`` and ``jaxtvfc.analysis`` (a fresh process)
    leaves JAX's float64 flag, matplotlib's backend (after pyplot's own import) and every rcParam
    as they were: the studies
    turn float64 on in their ``main``, the style is applied when the first figure is drawn."""
    import json
    import sys

    proc = subprocess.run([sys.executable, "-c", _IMPORT_PROBE], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert {"jaxtvfc.views.style", "jaxtvfc.views.heatmap", "jaxtvfc.analysis.detectors_study",
            "jaxtvfc.analysis.studies"} <= set(got["names"]), got["names"]
    assert got["before"] is False and got["after"] is False, got
    assert got["same"], got
