"""The sweep layer's commands end to end (STYLE F33): ``sweep``, ``table``, ``heatmap``, ``triangle``
and dotted overrides, through :func:`jaxtvfc.cli.main` (the console script's entry point) in this
process: exit codes, messages, files, columns, and the numbers against the documented functions.

The suite's one sweep lives here. :data:`BASE` is ``tests.helpers.tiny_scenario`` (6 agents, a 1 s
run of mode none, an additive attack on agent 1 over [0.3, 0.8] s, every 5th step recorded) and
:data:`SPEC` sweeps it over 2 biases x 3 gains (a log axis) x 2 formation gains in 2 draws of
common noise: one Config, one compiled chunk kernel. The sweep, figure, report, sensitivity and
CLI tests import them (with :func:`write_sweep` and :func:`run_cli`), so that a pytest process
compiles the chunk kernel and the one-scenario kernels of BASE once.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import textwrap
import types
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jaxtvfc import cli
from tests.helpers import tiny_scenario

BASE = tiny_scenario(record_every=5)

SPEC = """
[sweep]
base = "base.toml"
seeds = 2
[[sweep.grid]]
key = "attack[0].bias"
values = [[0.5, 0.5], [2, 2]]
[[sweep.grid]]
key = "gains.kappa_g"
logspace = [0.5, 4.0, 3]
[[sweep.grid]]
key = "gains.kappa_f"
values = [1.0, 2.0]
"""
KEYS = ["attack[0].bias", "gains.kappa_g", "gains.kappa_f"]
N_VARIANTS, N_DRAWS = 12, 2

PNG = b"\x89PNG\r\n\x1a\n"


def write_sweep(folder: Path, spec: str = SPEC, base: str = BASE) -> Path:
    """``folder/base.toml`` and ``folder/spec.toml`` (the spec's path)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "base.toml").write_text(textwrap.dedent(base))
    path = folder / "spec.toml"
    path.write_text(textwrap.dedent(spec))
    return path


def run_cli(*args) -> types.SimpleNamespace:
    """``jaxtvfc ARGS`` in this process (:func:`jaxtvfc.cli.main`), its output captured: stdout and
    stderr are plain text streams, not terminals (as under nohup, a batch job or a pipe)."""
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        try:
            code = cli.main([str(a) for a in args])
        except SystemExit as exc:  # argparse: --help, --version, usage errors
            code = exc.code
    return types.SimpleNamespace(returncode=code, stdout=stdout.getvalue(), stderr=stderr.getvalue())


def assert_figure_files(paths, like=None) -> None:
    """``paths`` are a whole PNG and PDF (and, given ``like``, byte-equal to those files)."""
    png, pdf = (Path(p) for p in paths)
    assert (png.suffix, pdf.suffix) == (".png", ".pdf")
    assert png.read_bytes()[:8] == PNG and png.read_bytes().endswith(b"IEND\xaeB`\x82"), png
    assert pdf.read_bytes()[:5] == b"%PDF-" and pdf.read_bytes().rstrip().endswith(b"%%EOF"), pdf
    if like is not None:
        for mine, theirs in zip((png, pdf), like):
            assert mine.read_bytes() == Path(theirs).read_bytes(), (mine, theirs)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli")
    write_sweep(tmp)
    return tmp


@pytest.fixture(scope="module")
def swept(files):
    """``jaxtvfc sweep spec.toml --out out --csv`` (default chunk size: one chunk per draw)."""
    r = run_cli("sweep", files / "spec.toml", "--out", files / "out", "--csv")
    assert r.returncode == 0, r.stderr
    return files / "out", r


def test_sweep_command_writes_the_run_directory(swept, files):
    out, r = swept
    # The final line states the real chunk sizes (12 runs: one draw), not the budget's 4,096.
    assert re.fullmatch(rf"spec: 24 rows \(2 chunk\(s\) run, 0 already done; chunks of 12 runs\) in [\d.]+ s -> "
                        rf"{re.escape(str(out / 'table.parquet'))}\n", r.stdout), r.stdout
    # Not a terminal: no bar, one progress line at the start and one per chunk (issue 20 item 7).
    done = [re.fullmatch(r"spec: (\d+)/24 runs \((\d+) %\), (\S+) runs/s, elapsed \S+, ETA (\S+)", line)
            for line in r.stderr.splitlines()]
    assert all(done), r.stderr
    assert [(int(m[1]), int(m[2])) for m in done] == [(0, 0), (12, 50), (24, 100)], r.stderr
    assert (done[0][3], done[0][4], done[-1][4]) == ("?", "?", "00:00")
    table = pd.read_parquet(out / "table.parquet")
    assert list(table.columns[:6]) == ["variant", "draw", "group", *KEYS]
    assert len(table) == N_VARIANTS * N_DRAWS
    csv = pd.read_csv(out / "table.csv")
    assert list(csv.columns) == list(table.columns)
    for col in ("restoration", "min_index", "gains.kappa_g"):
        np.testing.assert_allclose(csv[col], table[col], rtol=1e-15, err_msg=col)
    m = json.loads((out / "manifest.json").read_text())
    assert m["command"] == "sweep" and m["argv"][:3] == ["jaxtvfc", "sweep", str(files / "spec.toml")]
    assert m["table"] == dict(file="table.parquet", rows=24, columns=list(table.columns), csv=True)
    assert (out / "spec.toml").read_text() == (files / "spec.toml").read_text()


def test_rerun_of_a_finished_sweep_runs_nothing(swept, files):
    out, _ = swept
    r = run_cli("sweep", files / "spec.toml", "--out", out, "--quiet")
    assert r.returncode == 0 and "(0 chunk(s) run, 2 already done;" in r.stdout, r.stdout + r.stderr
    assert r.stderr == ""


def test_changed_spec_is_refused_with_exit_2(swept, files):
    out, _ = swept
    r = run_cli("sweep", files / "spec.toml", "sweep.seeds=3", "--out", out)
    assert r.returncode == 2
    assert r.stderr.startswith("ERROR: --out: ") and "another sweep" in r.stderr and "--force" in r.stderr


def test_dry_run_measures_on_the_sweeps_own_kernel(swept, files):
    """The time estimate's warm run is the first chunk at the run's own chunk size (here the
    sweep's kernel, already compiled in this process)."""
    r = run_cli("sweep", files / "spec.toml", "--dry-run")
    assert r.returncode == 0, r.stderr
    for phrase in ("variants: 12 x 2 draw(s) = 24 runs, noise common, seed 0", "structure groups: 1",
                   "chunks: 2 of at most 4096 runs (memory budget", "memory: ~",
                   "      0        12  6  none        100     12       2  attack_bias, kappa_f, kappa_g, kappa_g_max\n",
                   f"work: {24 * 6 * 100:.3g} agent-steps\n", "time: ~", "agent-steps/s on group 0 with a short "
                   "warm run of 12 runs"):
        assert phrase in r.stdout, (phrase, r.stdout)


def test_dry_run_without_time_runs_nothing(files, monkeypatch):
    """``--no-time``: the plan and memory lines, no warm run (nothing is compiled or simulated)."""
    import jaxtvfc.sweep.run as runmod

    def no_probe(*args, **kwargs):
        raise AssertionError("--no-time ran the warm run")

    monkeypatch.setattr(runmod, "_probe", no_probe)
    r = run_cli("sweep", files / "spec.toml", "--dry-run", "--no-time", "--chunk-size", "5")
    assert r.returncode == 0, r.stderr
    assert "chunks: 6 of at most 5 runs (--chunk-size)" in r.stdout and "time:" not in r.stdout, r.stdout
    # 6 chunks of 5 rows are computed for 24 (each draw's last chunk padded to 5)
    assert f"work: {24 * 600:.3g} agent-steps ({30 * 600:.3g} computed" in r.stdout, r.stdout


def test_table_command(swept, tmp_path):
    out, _ = swept
    csv, parquet = tmp_path / "agg.csv", tmp_path / "agg.parquet"
    r = run_cli("table", out, "--by", "gains.kappa_g", "--metric", "restoration,min_index", "--csv", csv,
                "--parquet", parquet)
    assert r.returncode == 0, r.stderr
    md = r.stdout.splitlines()
    assert md[0].startswith("| gains.kappa_g | n_variants | n_draws | n_runs | restoration_mean |")
    assert len(md) == 2 + 3
    agg = pd.read_csv(csv)
    table = pd.read_parquet(out / "table.parquet")
    np.testing.assert_allclose(agg["gains.kappa_g"], [0.5, 2**0.5, 4.0], rtol=1e-12)
    # the mean over draws of each draw's mean over the cell's 4 variants (2 biases x 2 formation gains)
    cell = table.groupby(["gains.kappa_g", "draw"])["restoration"].mean().groupby(level=0).mean()
    np.testing.assert_allclose(agg["restoration_mean"], cell.to_numpy(), rtol=1e-12)
    assert agg["n_runs"].tolist() == [8, 8, 8] and agg["n_variants"].tolist() == [4, 4, 4]
    pd.testing.assert_frame_equal(pd.read_parquet(parquet), agg, check_exact=False, rtol=1e-12)
    r = run_cli("table", out, "--metric", "speed")
    assert r.returncode == 2 and r.stderr.startswith("ERROR: --metric: unknown metric 'speed'"), r.stderr


def test_heatmap_command_draws_heatmap_run(swept, tmp_path):
    """The command writes exactly the figure :func:`heatmap_run` draws with the same options."""
    from jaxtvfc.views import figure, heatmap

    out, _ = swept
    r = run_cli("heatmap", out, "--x", "gains.kappa_g", "--y", "attack[0].bias", "--metric", "min_index",
                "--facet", "gains.kappa_f", "--scale", "panel")
    assert r.returncode == 0, r.stderr
    stem = out / "figures" / "heatmap_min_index_gains.kappa_g_attack_0_.bias_by_gains.kappa_f_panel"  # --scale panel: in the name
    paths = [stem.with_name(stem.name + ext) for ext in (".png", ".pdf")]
    assert r.stdout == f"wrote {paths[0]}, {paths[1]}\n"
    fig, api = heatmap.heatmap_run(out, x="gains.kappa_g", y="attack[0].bias", metric="min_index",
                                       facet="gains.kappa_f", scale="panel", path=tmp_path / "api")
    figure.close(fig)
    assert_figure_files(paths, like=api)
    r = run_cli("heatmap", out, "--x", "gains.kappa_g", "--y", "nope")
    assert r.returncode == 2 and r.stderr.startswith("ERROR: --y: 'nope' is not a column"), r.stderr


def test_triangle_command_with_overrides(files, tmp_path):
    """``triangle BASE KEY=VALUE ...``: the figure of :func:`triangle.triangle` for the scenario with
    the overrides applied (the same bytes as drawing it from an edited file)."""
    import jaxtvfc
    from jaxtvfc.views import figure, triangle

    r = run_cli("triangle", files / "base.toml", "attack[0].bias=[2, 2]", "gains.kappa_f=2.0",
                "--out", tmp_path / "tri")
    assert r.returncode == 0, r.stderr
    assert r.stdout == f"wrote {tmp_path / 'tri.png'}, {tmp_path / 'tri.pdf'}\n"
    edited = tmp_path / "edited.toml"
    edited.write_text(BASE.replace("bias = [1.0, 1.0]", "bias = [2.0, 2.0]") + "[gains]\nkappa_f = 2.0\n")
    fig = triangle.triangle(jaxtvfc.load_scenario(edited))
    api = figure.save_figure(fig, tmp_path / "api")
    figure.close(fig)
    assert_figure_files([tmp_path / "tri.png", tmp_path / "tri.pdf"], like=api)
    r = run_cli("triangle", files / "base.toml", "--seeds", "0", "--out", tmp_path / "t0")
    assert r.returncode == 2 and r.stderr.startswith("ERROR: --seeds: must be >= 1"), r.stderr


def test_run_refuses_an_unknown_override_key(files, tmp_path):
    r = run_cli("run", files / "base.toml", "gains.kappa_x=1", "--out", tmp_path / "c")
    assert r.returncode == 2 and r.stderr.startswith("ERROR: gains.kappa_x: "), r.stderr
    assert not (tmp_path / "c").exists()


def test_sweep_overrides_join_the_spec(files):
    from jaxtvfc.cli.sweep import load_spec
    from jaxtvfc.errors import SweepError

    plain = load_spec(files / "spec.toml")
    spec = load_spec(files / "spec.toml", ["sweep.seeds=3", "trajectory.period=4.0", "sweep.noise=independent"])
    assert (spec.seeds, spec.noise, spec.set) == (3, "independent", {"trajectory.period": 4.0})
    assert spec.digest() != plain.digest()
    with pytest.raises(SweepError, match="also fixed in sweep.set"):
        load_spec(files / "spec.toml", ["gains.kappa_g=1.0"])
    with pytest.raises(SweepError) as info:
        load_spec(files / "spec.toml", ["sweep.grid=[]"])
    assert info.value.field == "sweep.grid"
