"""Packaging: the wheel has one import name, ships its data, and runs from an installed copy.

The wheel test builds the wheel from a copy of the checkout (so the build's ``build/`` and
``*.egg-info`` never touch the working tree), installs it into a fresh virtual environment and
runs the installed console script from an empty directory: a packaged example (``run``), a tiny
sweep with ``table`` and ``report`` (the view layer ``jaxtvfc.views``), the detectors study's
scenario lookup (package data), ``paper --quick`` and the tiny bench.

Isolation from the checkout and from the editable install. The test environment has jaxtvfc
installed in editable mode: a ``.pth`` file in site-packages that installs a finder mapping
``jaxtvfc`` (and, before the wheel had one import name, ``analysis``) to the checkout. A venv made
with ``--system-site-packages`` would run that ``.pth`` too and could import the checkout. So the
venv is made *without* system site-packages, and a ``.pth`` file in it lists the folders the
test's interpreter imports its dependencies from as plain path lines: Python appends them to
``sys.path`` but does not run the ``.pth`` files inside them, so the installed dependencies (jax,
numpy, ...) are importable and the editable finder is not. ``PYTHONPATH`` is dropped and the user
site disabled; the commands run from an empty directory, so neither the checkout nor the current
directory is on the path. The test then checks that ``jaxtvfc`` and its data come from inside the
venv, and that ``import analysis`` fails there.

The build runs offline (``--no-build-isolation --no-index``) with the setuptools of the test
environment (``setuptools>=70.1`` is a dev requirement: it builds wheels without the ``wheel``
package).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

REPO = Path(__file__).resolve().parents[1]
_PATTERNS = shutil.ignore_patterns(".git", "results", "build", "dist", "*.egg-info", "__pycache__",
                                   ".pytest_cache", ".venv", ".ruff_cache")


def _SKIP(folder, names):
    """The patterns above, and the symlinks a worktree may keep inside ``jaxtvfc/`` as import shims
    (``jaxtvfc/analysis -> ../analysis``): the wheel gets those folders from ``package-dir``."""
    skipped = set(_PATTERNS(folder, names))
    return skipped | {n for n in names if (Path(folder) / n).is_symlink()}


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    env.update(PYTHONNOUSERSITE="1", PIP_DISABLE_PIP_VERSION_CHECK="1", PIP_NO_INDEX="1")
    return env


def _run(cmd, cwd, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], cwd=cwd, env=_env(), capture_output=True, text=True,
                          timeout=timeout)


def _ok(r: subprocess.CompletedProcess) -> str:
    assert r.returncode == 0, f"exit {r.returncode}\nstdout:\n{r.stdout[-3000:]}\nstderr:\n{r.stderr[-3000:]}"
    return r.stdout


def _dependency_dirs() -> list[str]:
    """The folders this interpreter imports the dependencies from: its ``sys.path`` without the
    standard library (the new venv has its own) and without anything inside the checkout."""
    stdlib = {Path(sysconfig.get_paths()[k]).resolve() for k in ("stdlib", "platstdlib")}
    dirs = []
    for entry in sys.path:
        path = Path(entry or ".").resolve()
        if entry and path.is_dir() and path not in stdlib and not path.is_relative_to(REPO):
            dirs.append(str(path))
    return list(dict.fromkeys(dirs))


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """Build the wheel from a copy of the checkout and install it into a fresh venv."""
    import setuptools

    assert Version(setuptools.__version__) >= Version("70.1"), (
        f"setuptools {setuptools.__version__} cannot build the wheel offline; install '.[dev]'")
    tmp = tmp_path_factory.mktemp("wheel")
    src, dist, venv, empty = tmp / "src", tmp / "dist", tmp / "venv", tmp / "empty"
    shutil.copytree(REPO, src, ignore=_SKIP)
    empty.mkdir()
    _ok(_run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
              "-w", dist, src], cwd=empty))
    (wheel,) = dist.glob("jaxtvfc-*.whl")
    _ok(_run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=empty))
    bindir = venv / ("Scripts" if os.name == "nt" else "bin")
    python = bindir / ("python.exe" if os.name == "nt" else "python")
    purelib = Path(_ok(_run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                            cwd=empty)).strip())
    (purelib / "_jaxtvfc_test_deps.pth").write_text("\n".join(_dependency_dirs()) + "\n")
    _ok(_run([python, "-m", "pip", "install", "--no-deps", "--no-index", "--ignore-installed", wheel], cwd=empty))
    return dict(wheel=wheel, venv=venv.resolve(), python=python, script=bindir / "jaxtvfc", empty=empty,
                tmp=tmp)


@pytest.mark.slow  # builds the wheel and a venv (module fixture)
def test_wheel_has_one_top_level_name_and_every_file(installed):
    with zipfile.ZipFile(installed["wheel"]) as zf:
        names = zf.namelist()
        (info,) = {n.split("/")[0] for n in names if n.split("/")[0].endswith(".dist-info")}
        record = {line.split(",")[0] for line in zf.read(f"{info}/RECORD").decode().splitlines() if line}
        top_level = zf.read(f"{info}/top_level.txt").decode().split() if f"{info}/top_level.txt" in names else None
    assert {n.split("/")[0] for n in names} == {"jaxtvfc", info}
    assert {n.split("/")[0] for n in record} == {"jaxtvfc", info}
    assert top_level in (None, ["jaxtvfc"]), top_level
    expected = {f"jaxtvfc/{p.relative_to(REPO / 'jaxtvfc').as_posix()}" for p in (REPO / "jaxtvfc").rglob("*.py")}
    expected |= {f"jaxtvfc/analysis/{p.relative_to(REPO / 'analysis').as_posix()}"
                 for p in (REPO / "analysis").rglob("*.py")}
    expected |= {f"jaxtvfc/data/{p.relative_to(REPO / 'sweeps').as_posix()}" for p in (REPO / "sweeps").rglob("*.toml")}
    assert not expected - set(names), f"missing from the wheel: {sorted(expected - set(names))}"


@pytest.mark.slow
def test_installed_wheel_runs_a_packaged_example(installed):
    venv, python, empty = installed["venv"], installed["python"], installed["empty"]
    probe = (
        "import json, jaxtvfc, jaxtvfc.analysis, jaxtvfc.io as r\n"
        "from jaxtvfc.analysis import bench, paper\n"
        "cases = paper.load_cases(quick=True)\n"  # every paper scenario file, from the package data
        "print(json.dumps(dict(jaxtvfc=jaxtvfc.__file__, analysis=jaxtvfc.analysis.__file__,\n"
        "    sweeps=str(r.sweeps_dir()), demo=str(r.scenario_file('examples/demo.toml')),\n"
        "    n_cases=len(cases))))\n"
    )
    where = json.loads(_ok(_run([python, "-c", probe], cwd=empty)).strip().splitlines()[-1])
    n_cases = where.pop("n_cases")
    for what, path in where.items():
        assert Path(path).resolve().is_relative_to(venv), (what, path)
    assert n_cases == len(list((REPO / "sweeps" / "paper").glob("*.toml")))
    r = _run([python, "-c", "import analysis"], cwd=empty)
    assert r.returncode != 0 and "No module named 'analysis'" in r.stderr, r.stderr

    out = installed["tmp"] / "run_demo"
    _ok(_run([installed["script"], "run", where["demo"], "--out", out], cwd=empty))
    for name in ("metrics.json", "timeseries.parquet", "overview.png"):
        assert (out / name).stat().st_size > 0, name
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["scenario"] == "demo" and metrics["x64"] is True
    assert list(empty.iterdir()) == []  # nothing written to the working directory


@pytest.mark.slow
def test_installed_wheel_paper_quick_and_tiny_bench(installed):
    """``jaxtvfc paper --quick`` and the tiny bench run from the installed wheel (about 2 min)."""
    empty = installed["empty"]
    out = installed["tmp"] / "paper"
    _ok(_run([installed["script"], "paper", "--quick", "--out", out], cwd=empty, timeout=1200))
    # the installed wheel's quick paper is the checkout's: same claims, same Table I rows
    import pandas as pd

    assert "Every choice the paper left open" in (out / "REPORT.md").read_text()
    t1 = pd.read_csv(out / "table1.csv")
    assert len(t1) == 8 and t1["rbar_pct_mean"].notna().all()
    bench_out = installed["tmp"] / "bench"
    code = ("import jax; jax.config.update('jax_enable_x64', True)\n"
            "from jaxtvfc.analysis import bench\n"
            f"bench.run({str(bench_out)!r}, 'tiny', log=lambda *a: None)\n")
    _ok(_run([installed["python"], "-c", code], cwd=empty))
    assert "| target" in (bench_out / "REPORT.md").read_text()  # the report ends with its targets table


_SPEC = """
[sweep]
base = "base.toml"
seeds = 2
[[sweep.grid]]
key = "attack[0].bias"
values = [[0.5, 0.5], [2, 2]]
"""


@pytest.mark.slow
def test_installed_wheel_sweep_table_report_and_detector_data(installed):
    """From the installed wheel, outside the checkout: a tiny sweep, ``jaxtvfc table`` and
    ``jaxtvfc report`` of it (the view layer), and the detectors study finding its scenario files
    in the package data without turning float64 on at import (about a minute)."""
    from tests.helpers import tiny_scenario

    script, empty, venv = installed["script"], installed["empty"], installed["venv"]
    work = installed["tmp"] / "sweep"
    work.mkdir()
    (work / "base.toml").write_text(tiny_scenario(record_every=0))
    (work / "spec.toml").write_text(_SPEC)
    run = work / "run"
    _ok(_run([script, "sweep", work / "spec.toml", "--out", run, "--quiet"], cwd=empty))
    table = _ok(_run([script, "table", run, "--by", "attack[0].bias", "--metric", "restoration"], cwd=empty))
    assert "| attack[0].bias" in table and "restoration_mean" in table, table
    assert len([ln for ln in table.splitlines() if ln.startswith("| [")]) == 2, table  # one row per bias
    report = _ok(_run([script, "report", run], cwd=empty))
    assert report.strip() == f"wrote {run / 'report.html'}"
    page = (run / "report.html").read_text()
    assert "<h2 id=\"summary\">Summary</h2>" in page and page.count("<img") >= 1  # a default figure, embedded
    probe = ("import json, jax\n"
             "from jaxtvfc.analysis import detectors_study as d\n"
             "x64_at_import = bool(jax.config.jax_enable_x64)\n"
             "doc = d._doc('none', 10.0, False, 3.0, 1e9, 'kl')\n"
             "print(json.dumps(dict(study=d.__file__, specs=str(d.spec_dir()), x64=x64_at_import,\n"
             "    detector=doc['detector']['kind'], n_specs=len(list(d.spec_dir().glob('*.toml'))))))\n")
    where = json.loads(_ok(_run([installed["python"], "-c", probe], cwd=empty)).strip().splitlines()[-1])
    assert where["x64"] is False  # float64 only in the study's main
    assert where["detector"] == "kl"
    assert where["n_specs"] == len(list((REPO / "sweeps" / "detectors").glob("*.toml")))
    for what in ("study", "specs"):
        assert Path(where[what]).resolve().is_relative_to(venv), (what, where[what])
    assert list(empty.iterdir()) == []  # nothing written to the working directory


def test_no_top_level_analysis_imports():
    """``analysis`` is ``jaxtvfc.analysis``: a top-level import would only work from a checkout."""
    pat = re.compile(r"^\s*(from\s+analysis(\.|\s)|import\s+analysis\b)|import_module\(f?[\"']analysis\.", re.M)
    hits = [str(p.relative_to(REPO)) for d in ("jaxtvfc", "analysis", "tests", "examples")
            for p in (REPO / d).rglob("*.py") if pat.search(p.read_text())]
    assert not hits, hits


def test_constraints_pin_versions_inside_the_declared_ranges():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"] + project["optional-dependencies"]["dev"]]
    pins = {}
    for line in (REPO / "constraints.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, version = line.split("==")
            pins[canonicalize_name(name)] = version
    for req in reqs:
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} has no pin in constraints.txt"
        assert req.specifier.contains(pins[name]), (str(req), pins[name])
    jax = next(r for r in reqs if r.name == "jax")
    assert not jax.specifier.contains("0.10.2")  # CPU miscompilation (STYLE I)
    assert pins["jaxlib"] == pins["jax"]
