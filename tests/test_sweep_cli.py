"""The sweep layer's commands end to end (STYLE F33): ``sweep``, ``table``, ``heatmap``, ``triangle``
and dotted overrides on ``run``/``sweep``/``triangle``.

Every command runs through :func:`jaxtvfc.cli.main`, the console script's entry point, in this
process (same parser and error mapping, shared compile cache): exit code, files, columns.
"""

from __future__ import annotations

import contextlib
import io
import json
import textwrap
import types

import pandas as pd
import pytest

from tests.helpers import tiny_scenario
from jaxtvfc import cli

BASE = tiny_scenario(record_every=5)

SPEC = """
[sweep]
base = "base.toml"
seeds = 2
metrics = ["restoration", "time_to_recover", "min_index"]
[[sweep.grid]]
key = "attack[0].bias"
values = [[0.5, 0.5], [2, 2]]
[[sweep.grid]]
key = "gains.kappa_g"
logspace = [0.5, 4.0, 3]
"""


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli")
    (tmp / "base.toml").write_text(textwrap.dedent(BASE))
    (tmp / "spec.toml").write_text(textwrap.dedent(SPEC))
    return tmp


@pytest.fixture(scope="module")
def swept(files):
    """``jaxtvfc sweep`` through :func:`jaxtvfc.cli.main` in this process (the console script's
    entry point), its output captured."""
    out = files / "out"
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = cli.main(["sweep", str(files / "spec.toml"), "--out", str(out), "--csv"])
    r = types.SimpleNamespace(returncode=code, stdout=stdout.getvalue(), stderr=stderr.getvalue())
    assert r.returncode == 0, r.stderr
    return out, r


@pytest.mark.slow  # 12 s in the measured default run: out of the few-minute suite
def test_sweep_command_writes_the_run_directory(swept):
    out, r = swept
    assert "12 rows" in r.stdout and "table.parquet" in r.stdout
    # Not a terminal: no bar, one progress line at the start and one per chunk (issue 20 item 7).
    lines = r.stderr.splitlines()
    assert lines and all(line.startswith("spec: ") and " runs (" in line and "ETA" in line for line in lines), r.stderr
    assert lines[0].startswith("spec: 0/12 runs") and lines[-1].startswith("spec: 12/12 runs (100 %)"), r.stderr
    table = pd.read_parquet(out / "table.parquet")
    assert list(table.columns) == ["variant", "draw", "group", "attack[0].bias", "gains.kappa_g", "restoration",
                                   "time_to_recover", "min_index", "recovered", "diverged"]
    csv = pd.read_csv(out / "table.csv")
    assert list(csv.columns) == list(table.columns) and len(csv) == len(table) == 12
    pd.testing.assert_series_equal(csv["restoration"], table["restoration"], check_exact=False, rtol=1e-15)
    m = json.loads((out / "manifest.json").read_text())
    assert m["command"] == "sweep" and m["argv"][:2] == ["jaxtvfc", "sweep"] and m["table"]["rows"] == 12


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_rerun_of_a_finished_sweep_runs_nothing(swept, files, capsys):
    out, _ = swept
    assert cli.main(["sweep", str(files / "spec.toml"), "--out", str(out), "--quiet"]) == 0
    assert "0 chunk(s) run, 2 already done" in capsys.readouterr().out


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_changed_spec_is_refused_with_exit_2(swept, files, capsys):
    out, _ = swept
    assert cli.main(["sweep", str(files / "spec.toml"), "sweep.seeds=3", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ERROR: --out: ") and "another sweep" in err and "--force" in err


@pytest.mark.slow  # 7 s in the measured default run: out of the few-minute suite
def test_dry_run(files, capsys):
    assert cli.main(["sweep", str(files / "spec.toml"), "--dry-run", "--chunk-size", "4"]) == 0
    text = capsys.readouterr().out
    for phrase in ("6 x 2 draw(s) = 12 runs", "structure groups: 1", "chunks: 4 of at most 4 runs", "memory: ~",
                   "time: ~", "agent-steps/s"):
        assert phrase in text, text


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
def test_dry_run_without_time_runs_nothing(files, capsys, monkeypatch):
    """``--no-time``: the plan and memory lines, no warm run (nothing is compiled or simulated)."""
    import jaxtvfc.sweep.run as runmod

    def no_probe(*args, **kwargs):
        raise AssertionError("--no-time ran the warm run")

    monkeypatch.setattr(runmod, "_probe", no_probe)
    assert cli.main(["sweep", str(files / "spec.toml"), "--dry-run", "--no-time"]) == 0
    text = capsys.readouterr().out
    assert "structure groups: 1" in text and "memory: ~" in text and "time:" not in text, text


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_table_command(swept, tmp_path, capsys):
    out, _ = swept
    csv = tmp_path / "agg.csv"
    assert cli.main(["table", str(out), "--by", "gains.kappa_g", "--metric", "restoration,min_index",
                     "--csv", str(csv), "--parquet", str(tmp_path / "agg.parquet")]) == 0
    md = capsys.readouterr().out.splitlines()
    assert md[0].startswith("| gains.kappa_g | n_variants | n_draws | n_runs | restoration_mean |")
    assert len(md) == 2 + 3
    agg = pd.read_csv(csv)
    assert agg["gains.kappa_g"].tolist() == pytest.approx([0.5, 2**0.5, 4.0])
    assert (agg["n_runs"] == 4).all()
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "agg.parquet"), agg, check_exact=False)
    assert cli.main(["table", str(out), "--metric", "speed"]) == 2
    assert "ERROR: --metric: unknown metric 'speed'" in capsys.readouterr().err


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
def test_heatmap_command(swept, capsys):
    out, _ = swept
    assert cli.main(["heatmap", str(out), "--x", "gains.kappa_g", "--y", "attack[0].bias",
                     "--metric", "min_index"]) == 0
    assert "wrote" in capsys.readouterr().out
    stem = out / "figures" / "heatmap_min_index_gains.kappa_g_attack_0_.bias"
    for ext in (".png", ".pdf"):
        assert stem.with_name(stem.name + ext).stat().st_size > 1000
    assert cli.main(["heatmap", str(out), "--x", "gains.kappa_g", "--y", "nope"]) == 2
    assert "ERROR: --y: 'nope' is not a column" in capsys.readouterr().err


@pytest.mark.slow  # 8 s in the measured default run: out of the few-minute suite
def test_triangle_command_with_overrides(files, tmp_path, capsys):
    assert cli.main(["triangle", str(files / "base.toml"), "attack[0].bias=[2, 2]", "gains.kappa_g=0.5",
                     "--out", str(tmp_path / "tri")]) == 0
    assert "tri.png" in capsys.readouterr().out
    assert (tmp_path / "tri.png").exists() and (tmp_path / "tri.pdf").exists()


@pytest.mark.slow  # 12 s in the measured default run: out of the few-minute suite
def test_run_command_takes_overrides(files, tmp_path, capsys):
    base = files / "base.toml"
    assert cli.main(["run", str(base), "--out", str(tmp_path / "a"), "--no-plot", "--record-every", "0"]) == 0
    assert cli.main(["run", str(base), "attack[0].bias=[3, 3]", "--out", str(tmp_path / "b"), "--no-plot",
                     "--record-every", "0"]) == 0
    a, b = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in "ab")
    assert b["restoration"] > a["restoration"]  # a stronger attack costs more
    capsys.readouterr()
    assert cli.main(["run", str(base), "gains.kappa_x=1", "--out", str(tmp_path / "c")]) == 2
    assert "ERROR: " in capsys.readouterr().err


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_sweep_overrides_join_the_spec(files):
    from jaxtvfc.cli.sweep import load_spec

    plain = load_spec(files / "spec.toml")
    spec = load_spec(files / "spec.toml", ["sweep.seeds=3", "gains.kappa_f=1.5", "sweep.noise=independent"])
    assert (spec.seeds, spec.noise, spec.set) == (3, "independent", {"gains.kappa_f": 1.5})
    assert spec.digest() != plain.digest()
    from jaxtvfc.errors import SweepError

    with pytest.raises(SweepError, match="also fixed in sweep.set"):
        load_spec(files / "spec.toml", ["gains.kappa_g=1.0"])
    with pytest.raises(SweepError) as info:
        load_spec(files / "spec.toml", ["sweep.grid=[]"])
    assert info.value.field == "sweep.grid"
