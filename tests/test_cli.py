"""The ``jaxtvfc`` console script end to end (STYLE F33), on the suite's one scenario file
(``tests.test_sweep_cli.BASE``: 6 agents, a 1 s run of mode none, an additive attack on agent 1).

* ``--help`` on the top level and on the subcommands exits 0, ``--version``, a missing command;
* ``jaxtvfc run`` writes ``metrics.json`` (strict JSON, ``null`` exactly where an event did not
  happen), ``timeseries.parquet`` (the documented columns), ``overview.png`` and, last,
  ``run_info.json``, and every number equals ``jaxtvfc.simulate`` of the same scenario and key;
  ``record_every = 0`` in the file is honoured and the flag overrides it; overrides apply;
* ``attack-search``, ``sobol``, ``gsa`` and ``calibrate`` write their reports, and the numbers they
  report for a point equal ``jaxtvfc.simulate`` of the scenario at that point;
* the installed console script itself refuses a resource bomb with exit 2 and one ``ERROR:`` line.

Every command but the last runs in this process through :func:`jaxtvfc.cli.main` (one compile of
each kernel for the whole suite). The sweep commands: ``tests/test_sweep_cli.py``; ``sensitivity``:
``tests/test_sensitivity_sweep.py``; malformed inputs, interruptions and resume:
``tests/test_reliability.py``.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import tomllib

import jax
import jax.random as jr
import numpy as np
import pandas as pd
import pytest

import jaxtvfc
from jaxtvfc import tables
from jaxtvfc.scenario import build_scenario
from tests.test_sweep_cli import BASE, run_cli

SEED = 0  # the file's (tiny_scenario sets none)


@pytest.fixture(scope="module")
def helps():
    out = {}
    for argv in (["--help"], ["run", "--help"], ["paper", "--help"], ["bench", "--help"], [], ["--version"]):
        r = run_cli(*argv)
        out[" ".join(argv)] = [r.returncode, r.stdout, r.stderr]
    return out


@pytest.mark.parametrize("argv", ["--help", "run --help", "paper --help", "bench --help"])
def test_help_exits_zero(helps, argv):
    code, stdout, _ = helps[argv]
    assert code == 0
    assert stdout.startswith("usage: jaxtvfc"), stdout
    if argv == "--help":
        for cmd in ("run", "sweep", "table", "heatmap", "triangle", "sensitivity", "attack-search", "sobol", "gsa",
                    "calibrate", "plot", "report", "paper", "bench"):
            assert re.search(rf"^    {cmd}\b", stdout, re.M), cmd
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
    assert code == 0 and stdout == f"jaxtvfc {jaxtvfc.__version__}\n" and jaxtvfc.__version__ == "0.1.0"


def _reject_constant(name):
    raise ValueError(f"non-JSON constant {name} in metrics.json")


def _scenario(tmp_path, name: str, text: str = BASE, **gains) -> jaxtvfc.Scenario:
    """BASE (edited) as a file, loaded by the public loader; ``gains`` as a [gains] table."""
    path = tmp_path / name
    path.write_text(text + ("[gains]\n" + "".join(f"{k} = {v!r}\n" for k, v in gains.items()) if gains else ""))
    return jaxtvfc.load_scenario(path)


def _summary(sc, key=None) -> dict:
    return jax.device_get(jaxtvfc.simulate(sc, jr.key(SEED) if key is None else key, record_every=0).summary)._asdict()


def _assert_metrics_are_the_summary(m: dict, s: dict) -> None:
    """metrics.json against the API's Summary: every field, ``null`` where (and only where) the API
    holds -1 beside a false flag."""
    assert set(m) == set(s) | {"scenario", "seed", "n_steps", "record_every", "mode", "x64"}
    for key, v in s.items():
        v = np.asarray(v)
        if key in ("detection_delay", "diverged_time"):
            flag = np.atleast_1d(np.asarray(s["detected" if key == "detection_delay" else "diverged"]))
            got = np.atleast_1d(np.asarray(m[key], dtype=object))
            assert [g is None for g in got] == (~flag).tolist(), (key, got)
            assert np.all(np.atleast_1d(v)[~flag] == -1.0)
            np.testing.assert_allclose(got[flag].astype(float), np.atleast_1d(v)[flag], rtol=1e-12, err_msg=key)
        elif v.dtype == bool:
            assert m[key] == v.tolist(), key
        else:
            np.testing.assert_allclose(np.asarray(m[key], float), v, rtol=1e-12, atol=1e-15, err_msg=key)


def test_run_writes_what_simulate_computes(tmp_path):
    """Two runs of one file with ``record_every = 0``: with ``--record-every 5`` and an override
    (every output), and as written (summary only). Their numbers are ``jaxtvfc.simulate``'s."""
    file0 = tmp_path / "zero.toml"
    file0.write_text(BASE.replace("record_every = 5", "record_every = 0"))
    a = run_cli("run", file0, "attack[0].bias=[2.0, 0.5]", "--record-every", 5, "--out", tmp_path / "a")
    b = run_cli("run", file0, "--out", tmp_path / "b")
    assert (a.returncode, b.returncode) == (0, 0), a.stderr + b.stderr
    assert a.stdout.startswith("tiny: restoration=") and "summary only" not in a.stdout
    assert b.stdout.rstrip().endswith("(record_every = 0: summary only, no timeseries or overview)"), b.stdout
    assert a.stderr == b.stderr == ""  # no progress off a terminal, no warning

    # The API on the same scenarios (BASE as loaded: record_every only decimates the record).
    sc_b = _scenario(tmp_path, "b.toml")
    sc_a = _scenario(tmp_path, "a.toml", BASE.replace("bias = [1.0, 1.0]", "bias = [2.0, 0.5]"))
    res = jax.device_get(jaxtvfc.simulate(sc_a, jr.key(SEED), record_every=1))
    for d, sc, summary, every in (("a", sc_a, res.summary._asdict(), 5), ("b", sc_b, _summary(sc_b), 0)):
        out = tmp_path / d
        m = json.loads((out / "metrics.json").read_text(), parse_constant=_reject_constant)
        _assert_metrics_are_the_summary(m, summary)
        assert (m["scenario"], m["seed"], m["n_steps"], m["record_every"], m["mode"], m["x64"]) == (
            "tiny", SEED, 100, every, "none", True)
        info = json.loads((out / "run_info.json").read_text(), parse_constant=_reject_constant)
        assert info["outputs"] == (["metrics.json", "timeseries.parquet", "overview.png"] if every else ["metrics.json"])
        assert sorted(p.name for p in out.iterdir()) == sorted(info["outputs"] + ["run_info.json"])
        assert info["command"] == "run" and info["seed"] == SEED and info["record_every"] == every
        assert info["overrides"] == (["attack[0].bias=[2.0, 0.5]"] if d == "a" else [])
        assert info["scenario"]["config"] == dict(info["scenario"]["config"], mode="none", record_every=0, n_agents=6)
        assert info["scenario"]["params"]["u_max"] == "inf"  # JSON has no inf: TOML's spelling
        np.testing.assert_array_equal(info["scenario"]["params"]["attack_bias"][0], np.asarray(sc.params.attack_bias)[0])
        assert info["started"] <= info["finished"]
    assert res.summary.restoration > _summary(sc_b)["restoration"]  # the larger bias: a larger loss

    # timeseries.parquet: every 5th step of the run (steps 0, 5, ...), the documented columns.
    ts = pd.read_parquet(tmp_path / "a" / "timeseries.parquet")
    traj = jax.tree_util.tree_map(lambda x: np.asarray(x)[::5], res.trajectory)
    pd.testing.assert_frame_equal(ts, tables.timeseries_frame(traj), check_exact=True)
    np.testing.assert_allclose(ts["time"], 0.05 * np.arange(20), rtol=0, atol=1e-12)
    for i in range(1, 7):
        for col, field, j in (("position_x", "position", 0), ("gps_y", "gps", 1), ("estimate_x", "estimate", 0)):
            np.testing.assert_array_equal(ts[f"{col}_{i}"], getattr(traj, field)[:, i - 1, j])
        np.testing.assert_array_equal(ts[f"kl_{i}"], traj.kl[:, i - 1])
    np.testing.assert_array_equal(ts["index"], traj.index)
    # The attack on agent 1 acts on [0.3, 0.8) s, and only there.
    np.testing.assert_array_equal(ts["attack_active_1"] > 0, (ts["time"] >= 0.3 - 1e-9) & (ts["time"] < 0.8 - 1e-9))
    assert not ts[[f"attack_active_{i}" for i in range(2, 7)]].to_numpy().any()

    png = (tmp_path / "a" / "overview.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and png.endswith(b"IEND\xaeB`\x82")
    assert b"Software" not in png[:4096]  # deterministic: no version/time metadata
    assert not [p.name for p in tmp_path.rglob("*.tmp")]


def test_memory_flag_has_one_grammar(tmp_path):
    """``--memory`` of run and sweep: the same refusal (exit 2) before anything runs."""
    (tmp_path / "base.toml").write_text(BASE)
    (tmp_path / "spec.toml").write_text('[sweep]\nbase = "base.toml"\n[[sweep.grid]]\nkey = "gains.kappa_g"\n'
                                        "values = [0.5, 1.0]\n")
    for argv in (["run", tmp_path / "base.toml", "--out", tmp_path / "o"], ["sweep", tmp_path / "spec.toml",
                                                                            "--dry-run"]):
        r = run_cli(*argv, "--memory", "4 parsecs")
        assert r.returncode == 2 and r.stderr == (
            "ERROR: --memory: must be a size such as 4GiB, 512MiB, 2G or 1.5GB, got '4 parsecs'\n"), r.stderr
    assert not (tmp_path / "o").exists()


def test_the_console_script_refuses_a_bomb_with_exit_2_and_one_line(tmp_path):
    """The installed ``jaxtvfc`` script as a real process (its ``sys.exit`` and error mapping): a
    10^11-step scenario is refused at once, exit 2, one ``ERROR:`` line, no traceback, no output."""
    script = shutil.which("jaxtvfc")
    if script is None:
        pytest.skip("the jaxtvfc console script is not installed (pip install -e .)")
    (tmp_path / "bomb.toml").write_text("[scenario]\nduration = 1e9\n")
    proc = subprocess.run([script, "run", str(tmp_path / "bomb.toml"), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)  # a hang guard
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("ERROR: scenario.duration: ") and proc.stderr.count("\n") == 1, proc.stderr
    assert proc.stdout == "" and not (tmp_path / "o").exists()


# --- the sensitivity tools on BASE: the number reported for a point is the simulator's ---------------------


def _doc(**gains) -> dict:
    doc = tomllib.loads(BASE)
    doc["gains"] = dict(gains)
    return doc


def test_attack_search_command(tmp_path):
    """The found profile stays within the budget and undetected (max D / chi <= stealth); the
    reference additive attack at the same peak is detected, its damage the simulator's
    restoration over the window."""
    (tmp_path / "base.toml").write_text(BASE)
    out = tmp_path / "as"
    r = run_cli("attack-search", tmp_path / "base.toml", "--agent", 1, "--budget", 1.0, "--knots", 4, "--steps", 3,
                "--out", out)
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "attack_search.json").read_text())
    assert (rep["agent"], rep["budget"], rep["knots"], rep["chi"]) == (1, 1.0, 4, 5.0)
    np.testing.assert_allclose(rep["times"], np.linspace(0.3, 1.0, 4), rtol=1e-12)  # the window's start to the end
    profile = np.asarray(rep["profile"])
    assert profile.shape == (4, 2) and np.linalg.norm(profile, axis=1).max() <= 1.0 + 1e-12
    np.testing.assert_allclose(rep["peak"], np.linalg.norm(profile, axis=1).max(), rtol=1e-12)
    assert rep["detected"] is False and rep["kl_max_over_chi"] <= 0.9
    add = rep["reference"]["additive"]
    assert add["detected"] is True and add["kl_max_over_chi"] >= 1.0
    peak = profile[np.argmax(np.linalg.norm(profile, axis=1))]
    doc = tomllib.loads(BASE)
    doc["attack"] = [dict(agent=1, kind="additive", t_start=0.3, bias=peak.tolist())]
    s = _summary(build_scenario(doc))
    np.testing.assert_allclose(add["damage"], s["restoration_window"], rtol=1e-10)
    assert (out / "attack_search.md").read_text().startswith("tiny (none), agent 1, B = 1.0 m, stealth 0.9\n")
    assert (out / "attack_search.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The numbers only: the wall time goes to the (gitignored) run_info, so a rerun writes the same bytes.
    assert json.loads((out / "attack_search.run_info.json").read_text())["command"] == "attack-search"
    assert not {"wall_s", "started", "finished"} & set(rep)


def test_sobol_command(tmp_path):
    """``sobol``: 32 runs of SALib's design; the mean objective over the design is the mean of the
    simulator's restoration over those points, and the local elasticities at the centre (the
    scenario form of ``sensitivity``) are the simulator's."""
    from SALib.sample import sobol as sobol_sample

    (tmp_path / "base.toml").write_text(BASE)
    out = tmp_path / "sobol"
    r = run_cli("sobol", tmp_path / "base.toml", "--vary", "gains.kappa_g=0.5:3", "--vary", "gains.kappa_f=0.8:4",
                "--n", 8, "--out", out)
    assert r.returncode == 0, r.stderr
    assert "jaxtvfc sobol: an alias of `jaxtvfc gsa --method sobol --elasticity`" in r.stderr  # it says so
    rep = json.loads((out / "sobol.json").read_text())
    assert set(rep) == {"objective", "n", "runs", "rows", "y_mean"}  # the numbers only: a rerun writes the same bytes
    assert json.loads((out / "sobol.run_info.json").read_text())["command"] == "sobol"
    assert (rep["objective"], rep["n"], rep["runs"]) == ("restoration_window", 8, 32)
    assert [row["key"] for row in rep["rows"]] == ["gains.kappa_g", "gains.kappa_f"]
    problem = dict(num_vars=2, names=["gains.kappa_g", "gains.kappa_f"], bounds=[[0.5, 3.0], [0.8, 4.0]])
    X = sobol_sample.sample(problem, 8, calc_second_order=False, seed=0)
    y = [_summary(build_scenario(_doc(kappa_g=float(x[0]), kappa_f=float(x[1]))))["restoration_window"] for x in X]
    np.testing.assert_allclose(rep["y_mean"], np.mean(y), rtol=1e-10)
    kg, kf = rep["rows"]
    assert kg["ST"] > 10 * kf["ST"]  # the tracking gain drives the loss; the formation gain barely does
    # The local elasticities at the box centre (1.75, 2.4), d log J / d log p under the engine's key
    # of seed 0: the simulator's, by central differences.
    key, h = jaxtvfc.engine.seed_keys(0, 1)[0], 1e-5
    J = _summary(build_scenario(_doc(kappa_g=1.75, kappa_f=2.4)), key)["restoration_window"]
    for row, (name, p) in zip(rep["rows"], (("kappa_g", 1.75), ("kappa_f", 2.4))):
        at = dict(kappa_g=1.75, kappa_f=2.4)
        up, down = (_summary(build_scenario(_doc(**dict(at, **{name: p + e}))), key)["restoration_window"] for e in (h, -h))
        np.testing.assert_allclose(row["elasticity"], (up - down) / (2 * h) * p / J, rtol=1e-4, err_msg=name)
    assert (out / "sobol.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("flag,item,allow_log,message", [
    ("--vary", "gains.kappa_g", False, "is not KEY=LO:HI"),
    ("--vary", "gains.kappa_g=1:2:3", False, "is not KEY=LO:HI"),
    ("--vary", "gains.kappa_g=0.1:2:log", False, "is not KEY=LO:HI"),
    ("--vary", "=1:2", False, "is not KEY=LO:HI"),
    ("--vary", "gains.kapa_g=1:2", False, "kappa_g"),
    ("--numbers", "attack[0].delta=a:b", False, "LO and HI must be numbers"),
    ("--numbers", "attack[0].delta=1:inf", False, "finite"),
    ("--free", "gains.kappa_g=2:1", True, "did you mean gains.kappa_g=1:2?"),
    ("--free", "gains.kappa_g=1:1:log", True, "needs LO < HI"),
])
def test_one_range_grammar_refuses_naming_the_flag_and_the_form(flag, item, allow_log, message):
    """``KEY=LO:HI`` (``calibrate --free`` also ``KEY=LO:HI:log``): one parser for every range flag;
    a bad item is a ScenarioError on that flag saying what is wrong (the allowed form where it is
    the form)."""
    from jaxtvfc.cli._common import Range, parse_ranges
    from jaxtvfc.errors import ScenarioError

    with pytest.raises(ScenarioError) as err:
        parse_ranges([item], flag, allow_log=allow_log)
    assert err.value.field == flag and message in err.value.message, err.value
    if "form" in message or "is not" in message:
        assert ("KEY=LO:HI:log" in err.value.message) == allow_log
    with pytest.raises(ScenarioError, match="given twice"):
        parse_ranges(["gains.kappa_g=1:2", "gains.kappa_g=2:3"], flag)
    with pytest.raises(ScenarioError, match="give at least one"):
        parse_ranges([], flag)
    assert parse_ranges(["gains.kappa_g=0.01:2:log", "attack[0].delta=1:3"], "--free", allow_log=True) == [
        Range("gains.kappa_g", 0.01, 2.0, True), Range("attack[0].delta", 1.0, 3.0, False)]


def test_gsa_command_saves_samples_that_are_the_simulators_runs(tmp_path):
    """``gsa`` (Morris, its default method): samples.npz re-analyses with SALib to the reported
    indices, and its outputs Y are the simulator's restoration at the sample points (one fixed
    noise draw). (``--method sobol`` is the SALib design and analysis of ``sobol``, above.)"""
    from SALib.analyze import morris as morris_analyze

    (tmp_path / "base.toml").write_text(BASE)
    out = tmp_path / "gsa"
    r = run_cli("gsa", tmp_path / "base.toml", "--vary", "gains.kappa_g=0.5:3", "--vary", "gains.kappa_f=0.8:4",
                "--r", 3, "--out", out)
    assert r.returncode == 0, r.stderr
    z = np.load(out / "samples.npz")
    rep = json.loads((out / "gsa.json").read_text())
    assert (rep["method"], rep["runs"], rep["noise"]) == ("morris", 9, "one fixed noise draw (common to every sample)")
    assert z["X"].shape == (3 * 3, 2) and z["Y"].shape == (9,)
    for x, y in list(zip(z["X"], z["Y"]))[:4]:
        s = _summary(build_scenario(_doc(kappa_g=float(x[0]), kappa_f=float(x[1]))))
        np.testing.assert_allclose(y, s["restoration_window"], rtol=1e-10)
    problem = dict(num_vars=2, names=list(z["names"]), bounds=z["bounds"].tolist())
    assert problem == dict(num_vars=2, names=["gains.kappa_g", "gains.kappa_f"], bounds=[[0.5, 3.0], [0.8, 4.0]])
    si = morris_analyze.analyze(problem, z["X"], z["Y"], num_levels=4, seed=0)
    for name in ("mu", "mu_star", "sigma"):
        np.testing.assert_allclose([row[name] for row in rep["rows"]], si[name], rtol=1e-12, err_msg=name)
    assert (out / "gsa.md").read_text().startswith("# morris indices of `restoration_window` (9 runs")


def test_calibrate_command(tmp_path):
    """``calibrate``: the fitted value it reports at its best point is the simulator's
    ``modified_restoration`` there (rbar_exp, the engine's keys of seed 0), the residual its
    scaled distance to the target; bad targets and bounds are refused."""
    (tmp_path / "base.toml").write_text(BASE)
    out = tmp_path / "cal"
    r = run_cli("calibrate", tmp_path / "base.toml", "--target", "rbar_exp=0.05", "--free", "gains.kappa_g=0.5:3",
                "--starts", 2, "--steps", 2, "--seeds", 1, "--design", 4, "--out", out)
    assert r.returncode == 0, r.stderr
    rep = json.loads((out / "calibration.json").read_text())
    assert len(rep["starts"]) == 2 and rep["best"]["loss"] == min(s["loss"] for s in rep["starts"])
    (theta,) = rep["best"]["theta"]
    assert 0.5 <= theta <= 3.0
    (t,) = rep["targets"]
    s = _summary(build_scenario(_doc(kappa_g=theta)), key=jaxtvfc.engine.seed_keys(0, 1)[0])
    np.testing.assert_allclose(t["fitted"], s["modified_restoration"], rtol=1e-10)
    np.testing.assert_allclose(t["residual"], (t["fitted"] - t["target"]) / t["scale"], rtol=1e-12)
    assert (out / "calibration.md").read_text().startswith("# Calibration")
    for argv, field in ((["--target", "nope=1", "--free", "gains.kappa_g=0.5:3"], "--target"),
                        (["--target", "rbar_exp=0.1", "--free", "gains.kappa_g=3:1"], "--free")):
        r = run_cli("calibrate", tmp_path / "base.toml", *argv, "--out", tmp_path / "bad")
        assert r.returncode == 2 and r.stderr.startswith(f"ERROR: {field}: "), r.stderr
    assert not (tmp_path / "bad").exists()
