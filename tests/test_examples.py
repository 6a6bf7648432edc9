"""What a user runs first: every script in ``examples/`` and every command block of ``README.md``,
and the numbers the README prints.

Each runs as a user would (a subprocess, through ``bash`` for the README's shell lines), in a
temporary copy of ``sweeps/`` as the working directory, so that every relative path of the README
resolves and everything it writes (``results/...``, the commands' default output folders) lands in
the copy, never in the checkout (checked: ``git status`` of ``results/`` is the same afterwards).

The numbers, in two links (each can fail on its own):

* **README == committed results** (default suite, no simulation): Table I, the sensitivity table,
  the attack-search tables and the quick start's ``# -> ...`` lines are the numbers of
  ``results/`` (to the 4 significant digits the README prints).
* **command == committed results** (slow suite): a README command that writes a result file the
  checkout commits (``results/sensitivity/study.json``, ``attack_search.json``, ...) writes the
  same numbers (JSON and CSV compared number by number, relative 1e-6: the run is seeded and
  deterministic, the tolerance absorbs summation-order changes of another XLA build); a python
  block's printed numbers equal its ``# -> `` comment (relative 5e-4, the README's 4 digits);
  ``examples/table1_modes.py`` prints the numbers the README quotes for it.

A README command runs verbatim unless :data:`INSTEAD` names it: there it runs in the form given,
or not at all, each with the reason. :func:`test_instead_names_readme_commands` keeps that table
honest: an entry whose command is no longer in the README fails, and a new README command is run
verbatim.
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
EXAMPLES = sorted((REPO / "examples").glob("*.py"))

#: README command -> (what the test runs instead, or None for nothing; why).
INSTEAD: dict[str, tuple[str | None, str]] = {
    "pip install -e '.[dev]' && jaxtvfc paper": (
        None, "the install is .ci/run's first step; the full paper (95 s) is a `jaxtvfc bench` target "
              "(its wall time, peak memory and byte-identity with results/paper), --quick runs below"),
    "pip install -e '.[dev]' && pytest": (None, "the install and the suite are .ci/run itself"),
    "jaxtvfc paper [--out results/paper] [--quick]": (
        None, "options in brackets: the full run is a bench target; `jaxtvfc paper --quick` runs verbatim "
              "(the console script, from the installed wheel) in tests/test_packaging.py and five times as "
              "`python -m jaxtvfc paper --quick` in tests/test_reliability.py (uninterrupted, interrupted, "
              "killed, resumed), so not a sixth time here"),
    "jaxtvfc bench [--out results/bench] [--quick]": (
        "jaxtvfc bench --quick --out results/quick/bench-a", "options in brackets: --quick (the full preset: below)"),
    "jaxtvfc bench": (None, "the full preset takes 23 min on the 2-core machine (docs/bench.md); it is the quick "
                      "preset's code path at larger sizes, which the next line runs"),
    "jaxtvfc bench --quick": (None, "the same command as the bracketed form above, which runs it"),
    "jaxtvfc bench --max-batch 1000000": (
        None, "B = 1e6 is the GPU's size; the --max-batch option is covered by tests/test_bench.py"),
    "XLA_FLAGS=--xla_force_host_platform_device_count=2 /usr/bin/time -v jaxtvfc sweep "
    "sweeps/studies/grid_100k.toml --out results/sweeps/grid_100k --devices all --memory 3GiB": (
        "XLA_FLAGS=--xla_force_host_platform_device_count=2 /usr/bin/time -v jaxtvfc sweep "
        "sweeps/studies/grid_100k.toml --out results/sweeps/grid_100k --devices all --memory 3GiB --dry-run --no-time",
        "4-5 min on the 2-core machine (README; a `jaxtvfc bench` target); the dry run plans it: variants, "
        "groups, chunks, memory against --memory 3GiB on the two host devices"),
    "pip install -e '.[cuda]'": (None, "the environment is installed once, before the suite (.ci/run; on a GPU "
                                "machine with this extra)"),
    "pytest": (None, "the suite itself (.ci/run)"),
    "pytest -m slow -n 2 --dist loadfile": (None, "the suite itself (.ci/run)"),
    "ruff check . && pyright": (None, ".ci/run runs both before the suite"),
}
#: Blocks that need an NVIDIA GPU (the ``[cuda]`` extra): run only where JAX sees one.
GPU_MARK = "'.[cuda]'"
#: Relative tolerance of a regenerated result file against the committed one.
RESULT_RTOL = 1e-6
#: Relative tolerance of a number the README prints to 4 significant digits.
PRINTED_RTOL = 5e-4

_FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)
_NUMBER = re.compile(r"[-+−]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def readme_blocks() -> list[tuple[int, str, list[str]]]:
    """``(line, language, commands)`` of every bash, python or untagged block of the README; shell
    commands have their continuation lines joined and their comments dropped."""
    text = README.read_text()
    out = []
    for m in _FENCE.finditer(text):
        lang, body = m.group(1), m.group(2)
        line = text[: m.start()].count("\n") + 1
        if lang == "python":
            out.append((line, lang, [body]))
        elif lang in ("bash", "sh", ""):
            cmds = [_strip_comment(c) for c in body.replace("\\\n", " ").splitlines()]
            out.append((line, "bash", [c for c in cmds if c]))
    return out


def _strip_comment(line: str) -> str:
    """``line`` without its shell comment (a ``#`` outside quotes, at the start or after a space),
    whitespace runs collapsed."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            line = line[:i]
            break
    return " ".join(line.split())


def numbers(text: str) -> list[float]:
    """Every number in ``text`` (a Unicode minus reads as '-')."""
    return [float(x.replace("−", "-")) for x in _NUMBER.findall(text)]


def assert_numbers_close(got, want, rtol: float, what: str, atol: float = 1e-12) -> None:
    assert len(got) == len(want), f"{what}: {len(got)} numbers, expected {len(want)}: {got} vs {want}"
    for i, (g, w) in enumerate(zip(got, want)):
        assert math.isclose(g, w, rel_tol=rtol, abs_tol=atol), f"{what}: number {i}: {g} vs {w}"


def printed(text: str) -> list[tuple[float, float]]:
    """``(value, half a unit of its last printed digit)`` of every number in ``text``."""
    out = []
    for x in _NUMBER.findall(text):
        x = x.replace("−", "-")
        mant, _, exp = x.lower().partition("e")
        decimals = len(mant.split(".")[1]) if "." in mant else 0
        out.append((float(x), 0.5 * 10.0 ** (-decimals + (int(exp) if exp else 0))))
    return out


def assert_printed(text: str, want, what: str) -> None:
    """The numbers printed in ``text`` are ``want`` rounded to the digits printed (each to half a
    unit of its last digit, plus a relative 1e-9 for the rounding of the value itself)."""
    got = printed(text)
    assert len(got) == len(want), f"{what}: {text!r} holds {len(got)} numbers, expected {len(want)}"
    for (g, half), w in zip(got, want):
        assert abs(g - w) <= half * (1 + 1e-9) + 1e-9 * abs(w), f"{what}: printed {g} for {w}"


def _section(title: str) -> str:
    """The README text under heading ``title`` (to the next heading of the same or a higher level)."""
    text = README.read_text()
    m = re.search(rf"^(#+) {re.escape(title)}\n(.*?)(?=^#{{1,2}} )", text, re.S | re.M)
    assert m, f"README: no section {title!r}"
    return m.group(2)


def _table_rows(text: str, first: str) -> list[list[str]]:
    """The cells of every Markdown table row of ``text`` whose first cell starts with ``first``."""
    rows = []
    for line in text.splitlines():
        if line.startswith("|") and not set(line) <= set("|- "):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if cells[0].startswith(first):
                rows.append(cells)
    return rows


# ---------------------------------------------------------------------------------------------
# README == committed results (no simulation)
# ---------------------------------------------------------------------------------------------


def test_readme_has_command_blocks():
    blocks = readme_blocks()
    assert sum(lang == "python" for _, lang, _ in blocks) >= 1 and len(blocks) >= 5


def test_instead_names_readme_commands():
    """Every substitution is for a command the README still has (a stale entry fails here)."""
    commands = {c for _, lang, cmds in readme_blocks() if lang == "bash" for c in cmds}
    assert set(INSTEAD) <= commands, sorted(set(INSTEAD) - commands)


def test_readme_table1_is_the_committed_table():
    want = _table_rows((REPO / "results" / "paper" / "table1.md").read_text(), "")
    got = _table_rows(_section("Reproducing the paper"), "")
    assert len(want) == 5 and got == want


def test_readme_sensitivity_table_is_the_committed_study():
    study = json.loads((REPO / "results" / "sensitivity" / "study.json").read_text())
    text = _section("Sensitivity")
    head = re.search(r"restoration_window = (\S+) \[(\S+), (\S+)\] \(95 %, (\d+) seeds\)", text)
    assert head, "README: the study's value line"
    assert_printed(" ".join(head.groups()), [study["value"], study["value_lo"], study["value_hi"], study["seeds"]],
                   "value")
    rows = {r[0].strip("`"): r for r in _table_rows(text, "`")}
    for row in study["rows"]:
        cells = rows[row["input"]]
        assert_printed(" ".join(cells[1:5]), [row["p"], row["derivative"], row["derivative_lo"], row["derivative_hi"],
                                              row["elasticity"], row["elasticity_lo"], row["elasticity_hi"], row["fd"]],
                       row["input"])
        assert math.isclose(numbers(cells[5])[0], row["fd_rel_err"], rel_tol=0.05)


def test_readme_attack_search_tables_are_the_committed_search():
    found = json.loads((REPO / "results" / "sensitivity" / "attack_search.json").read_text())
    text = _section("Sensitivity")
    rows = {r[0]: r for r in _table_rows(text, "")}
    assert_printed(rows["found profile"][1] + " " + rows["found profile"][2],
                   [found["damage"], found["kl_max_over_chi"]], "found profile")
    ref = found["reference"]
    assert_printed(rows["additive, same peak"][1] + " " + rows["additive, same peak"][2],
                   [ref["additive"]["damage"], ref["additive"]["kl_max_over_chi"]], "additive")
    assert_printed(rows["ramp over the window, same peak"][1] + " " + rows["ramp over the window, same peak"][2],
                   [ref["ramp"]["damage"], ref["ramp"]["kl_max_over_chi"]], "ramp")
    for entry in found["chi_table"]:
        cells = rows[f"{entry['chi']:g}"]
        assert_printed(cells[1] + " " + cells[2], [entry["damage"], entry["kl_max_over_chi"]], f"chi {entry['chi']:g}")


def python_expectations(body: str) -> list[tuple[str, list[float]]]:
    """``(statement, numbers)`` of every ``print(...)  # -> NUMBERS`` line of a python block."""
    out = []
    for line in body.splitlines():
        code, sep, comment = line.partition("# -> ")
        if sep and "print(" in code:
            out.append((code.strip(), numbers(comment)))
    return out


def test_the_quick_start_states_what_it_prints():
    blocks = [cmds[0] for _, lang, cmds in readme_blocks() if lang == "python"]
    assert sum(len(python_expectations(b)) for b in blocks) >= 2


# ---------------------------------------------------------------------------------------------
# Running them (slow)
# ---------------------------------------------------------------------------------------------


def _workdir(tmp_path: Path) -> Path:
    work = tmp_path / "work"
    shutil.copytree(REPO / "sweeps", work / "sweeps")
    return work


def _env() -> dict:
    return dict(os.environ, MPLBACKEND="Agg")


def _results_status() -> str:
    return subprocess.run(["git", "status", "--porcelain", "--", "results"], cwd=REPO, capture_output=True,
                          text=True).stdout


def _run(argv: list[str], cwd: Path, what: str) -> str:
    proc = subprocess.run(argv, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, f"{what}: exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc.stdout


def _has_gpu() -> bool:
    import jax

    return any(d.platform == "gpu" for d in jax.devices())


#: Keys of a result file that record how a run went, not what it computed.
_NOT_RESULTS = ("wall", "time_s", "seconds", "elapsed", "date", "host", "version", "git")


def _json_numbers(obj, path=""):
    if isinstance(obj, dict):
        for k, v in sorted(obj.items()):
            if not any(s in k for s in _NOT_RESULTS):
                yield from _json_numbers(v, f"{path}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _json_numbers(v, f"{path}[{i}]")
    elif isinstance(obj, bool) or obj is None or isinstance(obj, str):
        yield path, obj
    else:
        yield path, float(obj)


def assert_same_results(got: Path, want: Path) -> None:
    """A regenerated result file against the committed one: JSON leaf by leaf, CSV cell by cell
    (numbers to :data:`RESULT_RTOL`, everything else equal)."""
    if got.suffix == ".json":
        g = dict(_json_numbers(json.loads(got.read_text())))
        w = dict(_json_numbers(json.loads(want.read_text())))
        assert sorted(g) == sorted(w), f"{want.name}: keys differ"
        for k in w:
            if isinstance(w[k], float) and isinstance(g[k], float):
                assert math.isclose(g[k], w[k], rel_tol=RESULT_RTOL, abs_tol=1e-12), f"{want.name}{k}: {g[k]} vs {w[k]}"
            else:
                assert g[k] == w[k], f"{want.name}{k}: {g[k]!r} vs {w[k]!r}"
    else:  # csv
        import pandas as pd

        g, w = pd.read_csv(got), pd.read_csv(want)
        assert list(g.columns) == list(w.columns) and len(g) == len(w), want.name
        for c in w.columns:
            if pd.api.types.is_numeric_dtype(w[c]):
                assert g[c].to_numpy() == pytest.approx(w[c].to_numpy(), rel=RESULT_RTOL, abs=1e-12, nan_ok=True), c
            else:
                assert list(g[c]) == list(w[c]), c


@functools.cache
def _committed() -> frozenset[str] | None:
    """The files under ``results/`` that git tracks (None outside a git checkout, e.g. an sdist);
    asked once per process, not once per README block."""
    ls = subprocess.run(["git", "ls-files", "--", "results"], cwd=REPO, capture_output=True, text=True)
    return frozenset(ls.stdout.splitlines()) if ls.returncode == 0 else None


def _committed_results_written(work: Path) -> list[Path]:
    """Result files (JSON, CSV) the commands wrote under ``work/results`` that the checkout commits
    (tracked by git: an untracked file a local run left in ``results/`` is no reference)."""
    root = work / "results"
    tracked = _committed()
    out = []
    for f in sorted(root.rglob("*")) if root.exists() else []:
        rel = f.relative_to(work)
        known = rel.as_posix() in tracked if tracked is not None else (REPO / rel).exists()
        if f.suffix in (".json", ".csv") and "run_info" not in f.name and known:
            out.append(rel)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("block", readme_blocks(), ids=lambda b: f"README-line-{b[0]}")
def test_readme_block_runs_and_gives_the_readme_numbers(block, tmp_path):
    line, lang, cmds = block
    if any(GPU_MARK in c for c in cmds) and not _has_gpu():
        pytest.skip("needs an NVIDIA GPU (the [cuda] extra)")
    work = _workdir(tmp_path)
    before = _results_status()
    if lang == "python":
        script = work / f"readme_{line}.py"
        script.write_text(cmds[0])
        out = _run([sys.executable, str(script)], work, f"README line {line}")
        expected = [n for _, ns in python_expectations(cmds[0]) for n in ns]
        assert_numbers_close(numbers(out), expected, PRINTED_RTOL, f"README line {line}'s output", atol=5e-8)
    else:
        ran = 0
        for c in cmds:
            cmd, _ = INSTEAD.get(c, (c, ""))
            if cmd is None:
                continue
            _run(["bash", "-c", cmd], work, f"README line {line}: {cmd}")
            ran += 1
        if not ran:
            pytest.skip("; ".join(INSTEAD[c][1] for c in cmds))
        for rel in _committed_results_written(work):
            assert_same_results(work / rel, REPO / rel)
    assert _results_status() == before, "a README command wrote into the checkout's results/"


def _table1_modes_quotes() -> dict[tuple[str, str], float]:
    """(case, mode) -> the mean Rbar_s^exp [%] the README quotes for ``examples/table1_modes.py``."""
    text = README.read_text()
    m = re.search(r"gain tuning on raw GPS \(mode `gain`\) loses (\S+) %.*?and\s+(\S+) %.*?CL feedback alone\s+"
                  r"\(`cl`\) (\S+) % and (\S+) %,\s+both \(`cl_gain`\) (\S+) % and (\S+) %", text, re.S)
    assert m, "README: the table1_modes sentence"
    v = [float(x) for x in m.groups()]
    cases = ("exp_s1_additive_clgain", "exp_s1_add_unstable_clgain")
    return {(cases[i % 2], mode): v[2 * j + i % 2] for j, mode in enumerate(("gain", "cl", "cl_gain"))
            for i in range(2)}


def test_the_table1_modes_sentence_is_found():
    quotes = _table1_modes_quotes()
    assert len(quotes) == 6 and quotes[("exp_s1_additive_clgain", "gain")] > 0


@pytest.mark.slow
@pytest.mark.parametrize("script", EXAMPLES, ids=lambda p: p.name)
def test_example_runs(script, tmp_path):
    work = _workdir(tmp_path)
    before = _results_status()
    out = _run([sys.executable, str(script)], work, script.name)
    if script.name == "table1_modes.py":  # its printed means are the ones the README quotes
        rows = [ln.split() for ln in out.splitlines() if "(paper" in ln]
        assert len(rows) == 6, out
        for case, mode, mean, *_ in rows:
            want = _table1_modes_quotes()[(case, mode)]
            digits = len(f"{want}".split(".")[-1])
            assert round(float(mean), digits) == pytest.approx(want, abs=10 ** -digits), (case, mode, mean)
    else:
        assert "Traceback" not in out and out.strip()
    assert _results_status() == before, f"{script.name} wrote into the checkout's results/"


def test_examples_exist():
    assert EXAMPLES, "no examples/*.py"
