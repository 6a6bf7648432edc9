"""The layering of ``jaxtvfc`` (STYLE A3) as an import-linter contract, and the one rule it cannot see.

* ``[tool.importlinter]`` in ``pyproject.toml`` states the whole order of STYLE A.3 as a ``layers``
  contract (model < engine < sweep < sensitivity < cli, every model module in its place);
  ``lint-imports`` checks it on every import, deferred ones inside functions included. ``.ci/run``
  runs it before the suites; here it runs once on the tree and once on a copy with a planted
  violation, so a contract that no longer bites fails the suite.
* import-linter reads ``import`` statements only. The host-side ``analysis`` package (installed as
  ``jaxtvfc.analysis``) must not be reached from the library by name *or by string*
  (``importlib.import_module("jaxtvfc.analysis....")``): only the CLI, the front door, may start it.
  :func:`analysis_mentions` scans every string constant and import of the library for it.
"""

from __future__ import annotations

import ast
import shutil
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOT = REPO / "jaxtvfc"
FRONT_DOOR = "cli"  # jaxtvfc/cli/: the one layer allowed to start analysis


def _lint(cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["lint-imports", "--config", str(REPO / "pyproject.toml"), "--no-cache"], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def test_the_layers_contract_is_kept():
    proc = _lint(REPO)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert "1 kept, 0 broken" in proc.stdout


def test_the_contract_breaks_on_a_model_module_importing_a_layer_above(tmp_path):
    """A deferred ``import jaxtvfc.engine`` inside a function of ``config.py`` breaks it, naming both."""
    shutil.copytree(ROOT, tmp_path / "jaxtvfc", ignore=shutil.ignore_patterns("__pycache__"))
    config = tmp_path / "jaxtvfc" / "config.py"
    config.write_text(config.read_text() + "\n\ndef _planted():\n    import jaxtvfc.engine\n    return jaxtvfc.engine\n")
    proc = _lint(tmp_path)
    assert proc.returncode == 1, proc.stdout[-3000:]
    assert "jaxtvfc.config is not allowed to import jaxtvfc.engine" in proc.stdout


def analysis_mentions(root: Path) -> list[str]:
    """``"file:line: text"`` for every import of, or string naming, ``analysis`` modules in the
    library under ``root`` outside ``root/cli`` (docstrings and comments are not code: skipped)."""
    found = []
    for f in sorted(root.rglob("*.py")):
        rel = f.relative_to(root)
        if rel.parts[0] == FRONT_DOOR:
            continue
        tree = ast.parse(f.read_text(), str(f))
        docs = {id(n.body[0].value) for n in ast.walk(tree)
                if isinstance(n, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
                and n.body and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
                names = [node.value]
            elif isinstance(node, ast.JoinedStr):  # f"jaxtvfc.analysis.{name}"
                names = ["".join(v.value for v in node.values if isinstance(v, ast.Constant) and isinstance(v.value, str))]
            for n in names:
                if n.startswith(("analysis.", "jaxtvfc.analysis")) or n == "analysis":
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
    (pkg / "cli" / "d.py").write_text("from jaxtvfc.analysis import paper\n")  # the front door: allowed
    assert analysis_mentions(pkg) == ["a.py:5: jaxtvfc.analysis.", "b.py:1: jaxtvfc.analysis",
                                      "b.py:1: jaxtvfc.analysis.paper", "c.py:1: analysis.bench"]
