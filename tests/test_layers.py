"""The layering of ``jaxtvfc`` (STYLE A3), read from the source by an AST scan of every import.

* The model modules (the flat ``jaxtvfc/*.py`` except ``io.py``, ``resources.py`` and
  ``__main__.py``, and ``jaxtvfc/__init__.py``) import nothing from the layers above them:
  ``engine``, ``sweep``, ``sensitivity``, ``cli``, nor from ``io`` / ``resources``.
* No import cycle anywhere in ``jaxtvfc``.

Imports inside functions count as much as top-level ones (``ast.walk`` sees both): a deferred
import hides a cycle from the interpreter, not from the architecture. The scanner is checked on
a small synthetic package first, so that a scan that finds nothing is a scan that works.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "jaxtvfc"
ABOVE = ("engine", "sweep", "sensitivity", "cli", "io", "resources")
NOT_MODEL = ("io", "resources", "__main__")


def module_files(root: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` under ``root`` (a package named ``root.name``)."""
    out = {}
    for f in sorted(root.rglob("*.py")):
        parts = (root.name, *f.relative_to(root).with_suffix("").parts)
        name = ".".join(parts)
        out[name.removesuffix(".__init__")] = f
    return out


def imports(name: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """The modules of ``mods`` that module ``name`` imports (``from pkg import sub`` names ``pkg.sub``
    when that is a module, else ``pkg``); relative imports resolved; any depth in the file."""
    top = next(iter(mods)).split(".")[0]
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = pkg.split(".")
                parts = parts[: len(parts) - (node.level - 1)]
                base = ".".join(parts + ([base] if base else []))
            if base.split(".")[0] != top:
                continue
            for alias in node.names:
                cand = f"{base}.{alias.name}"
                found.add(cand if cand in mods else base)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == top:
                    found.add(alias.name)
    return {d for d in found if d in mods and d != name}


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the package's modules it imports."""
    mods = module_files(root)
    return {m: imports(m, f, mods) for m, f in mods.items()}


def model_modules(root: Path) -> list[str]:
    """The flat model modules (and the package ``__init__``)."""
    mods = module_files(root)
    flat = [m for m, f in mods.items() if m.count(".") == 1 and f.name != "__init__.py"
            and m.split(".")[1] not in NOT_MODEL]
    return [root.name, *flat]


def layer_violations(root: Path) -> list[str]:
    """``"model -> layer above"`` for every model module importing engine/sweep/sensitivity/cli/io/resources."""
    graph = import_graph(root)
    above = tuple(f"{root.name}.{a}" for a in ABOVE)
    return sorted(f"{m} -> {d}" for m in model_modules(root) for d in graph[m]
                  if d in above or d.startswith(tuple(a + "." for a in above)))


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out = []
    counter = 0
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on.add(start)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return sorted(out)


def test_model_imports_no_layer_above_it():
    assert model_modules(ROOT)[1:], "no model modules found"
    assert layer_violations(ROOT) == []


def test_no_import_cycle_in_jaxtvfc():
    graph = import_graph(ROOT)
    assert len(graph) > 30 and any(graph.values())
    assert cycles(graph) == []


@pytest.fixture
def toy(tmp_path):
    """A package ``pkg``: model ``a`` (imports ``b`` at top level and ``engine.run`` inside a
    function), model ``b`` (relative import of ``a``: a cycle), ``engine/run.py`` (imports ``a``)."""
    root = tmp_path / "pkg"
    (root / "engine").mkdir(parents=True)
    (root / "__init__.py").write_text("from pkg import a as a\n")
    (root / "a.py").write_text("import pkg.b\n\ndef f():\n    from pkg.engine import run\n    return run\n")
    (root / "b.py").write_text("from . import a\n")
    (root / "io.py").write_text("from pkg.engine import run\n")
    (root / "engine" / "__init__.py").write_text("")
    (root / "engine" / "run.py").write_text("from ..a import f\n")
    return root


def test_scanner_finds_layer_violations_and_cycles(toy):
    graph = import_graph(toy)
    assert graph["pkg.a"] == {"pkg.b", "pkg.engine.run"}
    assert graph["pkg.b"] == {"pkg.a"} and graph["pkg.engine.run"] == {"pkg.a"}
    assert layer_violations(toy) == ["pkg.a -> pkg.engine.run"]  # io.py is not a model module
    assert cycles(graph) == [["pkg.a", "pkg.b", "pkg.engine.run"]]
