"""What a user runs first: every script in ``examples/`` and every command block of ``README.md``.

Each runs as a user would (a subprocess, through ``bash`` for the README's shell lines), in a
temporary copy of ``sweeps/`` as the working directory, so that every relative path of the README
resolves and everything it writes (``results/...``, the commands' default output folders) lands in
the copy, never in the checkout (checked: ``git status`` of ``results/`` is the same afterwards).

A README command runs verbatim unless :data:`INSTEAD` names it: there it runs in the form given,
or not at all, each with the reason (a full 11-minute benchmark, a 90-minute sweep, the installer,
the suite itself). :func:`test_instead_names_readme_commands` keeps that table honest: an entry
whose command is no longer in the README fails, and a new README command is run verbatim. All
of it is heavy (full paper, quick bench, sweeps), hence ``slow``.
"""

from __future__ import annotations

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
        "jaxtvfc paper", "the install is .ci/run's first step; the paper runs in full"),
    "pip install -e '.[dev]' && pytest": (None, "the install and the suite are .ci/run itself"),
    "jaxtvfc paper [--out results/paper] [--quick]": (
        "jaxtvfc paper --quick", "options in brackets: the full run is the first block's; this runs --quick"),
    "jaxtvfc bench [--out results/bench] [--quick]": (
        "jaxtvfc bench --quick --out results/quick/bench-a", "options in brackets: --quick (the full preset: below)"),
    "jaxtvfc bench": (None, "the full preset takes 11 min on the 2-core machine (docs/bench.md); it is the quick "
                      "preset's code path at larger sizes, which the next line runs"),
    "jaxtvfc bench --max-batch 1000000": (
        "jaxtvfc bench --quick --max-batch 20000 --out results/quick/bench-b",
        "B = 1e6 is the GPU's size; the same option with a size a 2-core test machine holds"),
    "XLA_FLAGS=--xla_force_host_platform_device_count=2 /usr/bin/time -v jaxtvfc sweep "
    "sweeps/studies/grid_100k.toml --out results/sweeps/grid_100k --devices all --memory 3GiB": (
        "XLA_FLAGS=--xla_force_host_platform_device_count=2 /usr/bin/time -v jaxtvfc sweep "
        "sweeps/studies/grid_100k.toml --out results/sweeps/grid_100k --devices all --memory 3GiB --dry-run",
        "4-5 min on the 2-core machine (README); the dry run plans it: variants, groups, chunks, memory "
        "against --memory 3GiB on the two host devices"),
    "pip install -e '.[cuda]'": (None, "the environment is installed once, before the suite (.ci/run; on a GPU "
                                "machine with this extra)"),
    "pytest": (None, "the suite itself (.ci/run)"),
    "pytest -m slow -n 2 --dist loadfile": (None, "the suite itself (.ci/run)"),
    "ruff check . && pyright": (None, ".ci/run runs both before the suite"),
}
#: Blocks that need an NVIDIA GPU (the ``[cuda]`` extra): run only where JAX sees one.
GPU_MARK = "'.[cuda]'"

_FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)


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


def _workdir(tmp_path: Path) -> Path:
    work = tmp_path / "work"
    shutil.copytree(REPO / "sweeps", work / "sweeps")
    return work


def _env() -> dict:
    env = dict(os.environ, MPLBACKEND="Agg")
    env.pop("JAXTVFC_XLA_CACHE", None)
    return env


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


def test_readme_has_command_blocks():
    blocks = readme_blocks()
    assert sum(lang == "python" for _, lang, _ in blocks) >= 1 and len(blocks) >= 5


def test_instead_names_readme_commands():
    """Every substitution is for a command the README still has (a stale entry fails here)."""
    commands = {c for _, lang, cmds in readme_blocks() if lang == "bash" for c in cmds}
    assert set(INSTEAD) <= commands, sorted(set(INSTEAD) - commands)


@pytest.mark.slow
@pytest.mark.parametrize("block", readme_blocks(), ids=lambda b: f"README-line-{b[0]}")
def test_readme_block_runs(block, tmp_path):
    line, lang, cmds = block
    if any(GPU_MARK in c for c in cmds) and not _has_gpu():
        pytest.skip("needs an NVIDIA GPU (the [cuda] extra)")
    work = _workdir(tmp_path)
    before = _results_status()
    if lang == "python":
        script = work / f"readme_{line}.py"
        script.write_text(cmds[0])
        assert _run([sys.executable, str(script)], work, f"README line {line}").strip()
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
    assert _results_status() == before, "a README command wrote into the checkout's results/"


@pytest.mark.slow
@pytest.mark.parametrize("script", EXAMPLES, ids=lambda p: p.name)
def test_example_runs(script, tmp_path):
    work = _workdir(tmp_path)
    before = _results_status()
    out = _run([sys.executable, str(script)], work, script.name)
    assert out.strip()
    if script.name == "table1_modes.py":  # 32 seeds of one scenario, nothing varying (it crashed on vmap before)
        assert len([ln for ln in out.splitlines() if "(paper" in ln]) == 6, out
    assert _results_status() == before, f"{script.name} wrote into the checkout's results/"


def test_examples_exist():
    assert EXAMPLES, "no examples/*.py"
