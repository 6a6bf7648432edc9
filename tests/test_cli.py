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

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

REPO = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, JAX_PLATFORMS="cpu")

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


def _cli(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "jaxtvfc", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
        env=ENV,
    )


# One interpreter runs every --help through the real entry point (saves a JAX import per command).
_HELP_SCRIPT = """
import contextlib, io, json, sys
from jaxtvfc.cli import main
out = {}
for argv in (["--help"], ["run", "--help"], ["paper", "--help"], ["bench", "--help"], [], ["--version"]):
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code
    out[" ".join(argv)] = [code, stdout.getvalue(), stderr.getvalue()]
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def helps():
    proc = subprocess.run(
        [sys.executable, "-c", _HELP_SCRIPT], capture_output=True, text=True, timeout=120, cwd=REPO, env=ENV
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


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
