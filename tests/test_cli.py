"""The ``jaxtvfc`` console script, end to end through ``subprocess`` (STYLE F33).

* ``--help`` on the top level and on every subcommand exits 0;
* a tiny ``jaxtvfc run`` (2 s, hybrid attack on agent 1) writes ``metrics.json`` (strict JSON, every
  documented key, finite numbers, ``null`` exactly where an event did not happen: detection delays
  where undetected, the divergence time of a run that did not diverge),
  ``timeseries.parquet`` (the documented columns, consistent with the attack), ``overview.png``
  and, last, ``run_info.json``.

Malformed inputs, interruptions, resume and determinism: ``tests/test_reliability.py``.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import re
import textwrap
import types
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jaxtvfc.cli import main

REPO = Path(__file__).resolve().parents[1]

TINY = """
[scenario]
name = "tiny"
duration = 2.0
dt = 0.01
mode = "cl_gain"
record_every = 10
seed = 3

[[attack]]
agent = 1
kind = "hybrid"
t_start = 0.5
t_end = 1.5
delta = 2.0
bias = [-2.0, -2.0]

[metrics]
window = [0.5, 2.0]
"""

METRIC_KEYS = (
    "restoration",
    "time_to_recover",
    "min_index",
    "recovered",
    "diverged",
    "modified_restoration",
    "detection_delay",
    "false_alarm_rate",
)


def _cli(*args) -> types.SimpleNamespace:
    """``jaxtvfc ARGS`` in this process (``jaxtvfc.cli.main``), its output captured: stdout and
    stderr are plain text streams, not terminals (as under nohup, a batch job or a pipe)."""
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        try:
            code = main([str(a) for a in args])
        except SystemExit as exc:  # argparse: --help, --version, usage errors
            code = exc.code
    return types.SimpleNamespace(returncode=code, stdout=stdout.getvalue(), stderr=stderr.getvalue())


@pytest.fixture(scope="module")
def helps():
    out = {}
    for argv in (["--help"], ["run", "--help"], ["paper", "--help"], ["bench", "--help"], [], ["--version"]):
        r = _cli(*argv)
        out[" ".join(argv)] = [r.returncode, r.stdout, r.stderr]
    return out


@pytest.mark.parametrize("argv", ["--help", "run --help", "paper --help", "bench --help"])
def test_help_exits_zero(helps, argv):
    code, stdout, _ = helps[argv]
    assert code == 0
    assert stdout.startswith("usage: jaxtvfc"), stdout
    if argv == "--help":
        for cmd in ("run", "paper", "bench"):
            assert cmd in stdout
    if argv == "run --help":
        assert "--out" in stdout and "scenario" in stdout and "docs/scenario.md" in stdout
    if argv in ("paper --help", "bench --help"):
        assert "--out" in stdout and "--quick" in stdout


def test_missing_subcommand_is_a_usage_error(helps):
    code, _, stderr = helps[""]
    assert code == 2 and "usage: jaxtvfc" in stderr
    assert "ERROR: COMMAND: required" in stderr and "Traceback" not in stderr


def test_version(helps):
    code, stdout, _ = helps["--version"]
    assert code == 0 and stdout.strip() == "jaxtvfc 0.1.0"


def _reject_constant(name):
    raise ValueError(f"non-JSON constant {name} in metrics.json")


@pytest.mark.slow  # 13 s in the measured default run: out of the few-minute suite
def test_tiny_run_writes_metrics_timeseries_and_figure(tmp_path):
    scenario = tmp_path / "tiny.toml"
    scenario.write_text(TINY)
    out = tmp_path / "out"
    proc = _cli("run", str(scenario), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "tiny:" in proc.stdout

    # metrics.json: strict JSON (no NaN/Infinity), every documented key, finite numbers.
    m = json.loads((out / "metrics.json").read_text(), parse_constant=_reject_constant)
    for key in METRIC_KEYS:
        assert key in m, key
    for key in ("restoration", "time_to_recover", "min_index", "modified_restoration", "false_alarm_rate"):
        assert isinstance(m[key], float) and math.isfinite(m[key]), (key, m[key])
    assert isinstance(m["recovered"], bool) and isinstance(m["diverged"], bool)
    assert not m["diverged"]
    assert 0.0 < m["min_index"] <= 1.0
    assert 0.0 <= m["false_alarm_rate"] <= 1.0
    delay = m["detection_delay"]
    assert isinstance(delay, list) and len(delay) == 6
    # Agent 1's hybrid attack (GPS -> 2x - 2) is caught at once; the others are never attacked.
    assert isinstance(delay[0], float) and 0.0 <= delay[0] <= 0.05
    assert delay[1:] == [None] * 5
    assert m["diverged_time"] is None  # did not diverge: null, where the API holds -1
    assert "wall_s" not in m  # timings live in run_info.json only

    # timeseries.parquet: one row per recorded step, the documented columns.
    ts = pd.read_parquet(out / "timeseries.parquet")
    for col in ("time", "index", "kl_1", "beta_1", "kappa_g_1", "position_x_1", "gps_x_1", "estimate_x_1"):
        assert col in ts.columns, col
    for i in range(1, 7):
        for col in ("position_y", "gps_y", "estimate_y", "kl", "beta", "kappa_g"):
            assert f"{col}_{i}" in ts.columns
    assert len(ts) == 200 // 10
    np.testing.assert_allclose(np.diff(ts["time"].to_numpy()), 0.1, rtol=1e-9)
    assert np.all(np.isfinite(ts.select_dtypes("number").to_numpy()))
    # The recorded GPS is the deceived reading 2x - 2 inside the window and x (+ noise) outside;
    # the resilient estimate ignores it.
    active = ts["attack_active_1"].to_numpy() > 0
    assert active.sum() == 10
    pos, gps, est = (ts[f"{c}_x_1"].to_numpy() for c in ("position", "gps", "estimate"))
    np.testing.assert_allclose(gps[active], 2 * pos[active] - 2, atol=5e-3)
    np.testing.assert_allclose(gps[~active], pos[~active], atol=5e-3)
    np.testing.assert_allclose(est, pos, atol=1e-2)
    assert np.all(ts["kl_1"].to_numpy()[active] > 5.0)  # chi = 5

    png = (out / "overview.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert b"Software" not in png[:4096]  # deterministic: no version/time metadata

    info = json.loads((out / "run_info.json").read_text(), parse_constant=_reject_constant)
    assert info["outputs"] == ["metrics.json", "timeseries.parquet", "overview.png"]
    assert info["seed"] == 3 and info["record_every"] == 10 and info["x64"] is True
    assert info["scenario"]["name"] == "tiny" and info["scenario"]["config"]["mode"] == "cl_gain"
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]


SPEC = """
[sweep]
name = "progress"
base = "tiny.toml"
seeds = 1

[[sweep.grid]]
key = "gains.kappa_g"
values = [0.5, 1.0, 1.5, 2.0]
"""


@pytest.mark.slow  # 11 s in the measured default run: out of the few-minute suite
def test_sweep_progress_off_a_terminal_is_one_line_per_chunk(tmp_path):
    """Issue 20 item 7: under nohup, in a batch job or a pipe (stderr not a terminal) a sweep
    writes one plain line per chunk on stderr: done / total, rate and ETA."""
    (tmp_path / "tiny.toml").write_text(TINY.replace("record_every = 10", "record_every = 0"))
    (tmp_path / "spec.toml").write_text(textwrap.dedent(SPEC))
    out = tmp_path / "out"
    r = _cli("sweep", tmp_path / "spec.toml", "--out", out, "--chunk-size", "1")
    assert r.returncode == 0, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.startswith("progress: ")]
    # The start, then one line per chunk (4 variants, 1 per chunk).
    assert len(lines) == 5, r.stderr
    pattern = re.compile(r"^progress: (\d+)/4 variants \(\d+ %\), (\S+) variants/s, elapsed \S+, ETA (\S+)$")
    done = []
    for line in lines:
        m = pattern.match(line)
        assert m, line
        done.append(int(m.group(1)))
    assert done == [0, 1, 2, 3, 4]
    assert float(pattern.match(lines[-1]).group(2)) > 0 and pattern.match(lines[-1]).group(3) == "00:00"
    # --quiet: no progress at all.
    q = _cli("sweep", tmp_path / "spec.toml", "--out", tmp_path / "q", "--chunk-size", "1", "--quiet")
    assert q.returncode == 0 and "progress: " not in q.stderr, q.stderr


def test_memory_flag_has_one_grammar(tmp_path):
    """``--memory`` of run and sweep: the same sizes accepted and the same refusal (exit 2)."""
    (tmp_path / "tiny.toml").write_text(TINY)
    (tmp_path / "spec.toml").write_text(textwrap.dedent(SPEC))
    for argv in (["run", tmp_path / "tiny.toml", "--out", tmp_path / "o"], ["sweep", tmp_path / "spec.toml",
                                                                              "--dry-run"]):
        r = _cli(*argv, "--memory", "4 parsecs")
        assert r.returncode == 2 and r.stderr.strip().splitlines()[-1] == (
            "ERROR: --memory: must be a size such as 4GiB, 512MiB, 2G or 1.5GB, got '4 parsecs'"), r.stderr
        assert "Traceback" not in r.stderr
