"""Figures a reader can read (issue 21): ``heatmap`` options, ``plot line``, ``table --where/--json/--by``,
the shipped style, the triangle's area, the paper figures' shading rule.

One tiny sweep (one Config: 12 variants x 3 draws of a 1 s run) feeds every CLI test; the commands run
in-process through :func:`jaxtvfc.cli.main` and the figures are read back from the returned Figure
objects of the documented Python functions.
"""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pandas as pd
import pytest
from matplotlib.colors import LogNorm

from tests.helpers import tiny_scenario
from jaxtvfc import cli
from jaxtvfc.analysis import paper_plots, rows, style, sweep_plots, sweep_tables

BASE = tiny_scenario(record_every=5)

SPEC = """
[sweep]
base = "base.toml"
seeds = 3
metrics = ["restoration", "time_to_recover", "min_index", "modified_restoration"]
[[sweep.grid]]
key = "attack[0].delta"
values = [0.5, 2.0]
[[sweep.grid]]
key = "gains.kappa_g"
logspace = [0.5, 4.0, 3]
[[sweep.grid]]
key = "gains.kappa_f"
values = [1.0, 2.0]
"""


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("figures")
    (tmp / "base.toml").write_text(textwrap.dedent(BASE))
    (tmp / "spec.toml").write_text(textwrap.dedent(SPEC))
    out = tmp / "run"
    assert cli.main(["sweep", str(tmp / "spec.toml"), "--out", str(out), "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def table(run_dir):
    return sweep_tables.load(run_dir)[0]


# --- heatmap ----------------------------------------------------------------------------------------


@pytest.mark.slow  # 11 s in the measured default run: out of the few-minute suite
def test_heatmap_defaults_fit_a_paper_and_name_what_they_average(run_dir):
    fig, paths = sweep_plots.heatmap_run(run_dir, x="gains.kappa_g", y="attack[0].delta", metric="restoration")
    try:
        assert fig.get_size_inches()[0] <= 7.2
        ax = fig.axes[0]
        assert ax.get_xscale() == "log"  # a logspace axis of the spec
        assert [t.get_text() for t in ax.get_xticklabels()] == ["0.5", "1.41", "4"]
        title = fig._suptitle.get_text()
        assert "3 draw(s)" in title and "gains.kappa_f (2 values)" in title
    finally:
        sweep_plots.close(fig)
    assert [p.suffix for p in paths] == [".png", ".pdf"] and all(p.stat().st_size > 1000 for p in paths)


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
def test_heatmap_where_filters_and_the_title_says_so(run_dir, table):
    fig, _ = sweep_plots.heatmap_run(run_dir, x="gains.kappa_g", y="attack[0].delta", metric="restoration",
                                     where=["gains.kappa_f=1"], path=run_dir / "figures" / "w")
    try:
        title = fig._suptitle.get_text()
        assert "gains.kappa_f (2 values)" not in title and "where gains.kappa_f = 1" in title
        mesh = fig.axes[0].collections[0]
        sub = table[table["gains.kappa_f"] == 1.0]
        expect = sub.groupby(["attack[0].delta", "gains.kappa_g"])["restoration"].mean().unstack().to_numpy()
        np.testing.assert_allclose(np.asarray(mesh.get_array()).reshape(expect.shape), expect, rtol=1e-12)
    finally:
        sweep_plots.close(fig)


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_heatmap_relative_to_is_the_difference_to_the_baseline(table):
    fig = sweep_plots.heatmap(table, "gains.kappa_g", "gains.kappa_f", "restoration", facet="attack[0].delta",
                              relative_to="attack[0].delta=0.5")
    try:
        *panels, cbar = fig.axes
        assert [a.get_title() for a in panels] == ["attack[0].delta = 2.0"]  # the baseline's panel left out
        cell = table.groupby(["attack[0].delta", "gains.kappa_f", "gains.kappa_g"])["restoration"].mean()
        expect = (cell.loc[2.0] - cell.loc[0.5]).unstack().to_numpy()
        mesh = panels[0].collections[0]
        np.testing.assert_allclose(np.asarray(mesh.get_array()).reshape(expect.shape), expect, rtol=1e-12)
        lo, hi = mesh.get_clim()
        assert mesh.get_cmap().name.startswith("RdBu_r") and lo == -hi
        assert "minus attack[0].delta = 0.5" in cbar.get_ylabel()
    finally:
        sweep_plots.close(fig)


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_heatmap_scales_panel_and_log(table):
    fig = sweep_plots.heatmap(table, "gains.kappa_g", "gains.kappa_f", "restoration", facet="attack[0].delta",
                              scale="panel")
    try:
        panels = [a for a in fig.axes if a.get_title().startswith("attack")]
        assert len(panels) == 2 and len(fig.axes) == 4  # one colour bar per panel
        clims = [a.collections[0].get_clim() for a in panels]
        assert clims[0] != clims[1]
        for a, d in zip(panels, (0.5, 2.0)):
            v = table[table["attack[0].delta"] == d].groupby(["gains.kappa_f", "gains.kappa_g"])["restoration"].mean()
            assert a.collections[0].get_clim() == pytest.approx((v.min(), v.max()))
    finally:
        sweep_plots.close(fig)
    fig = sweep_plots.heatmap(table, "gains.kappa_g", "gains.kappa_f", "restoration", facet="attack[0].delta",
                              scale="log", figsize=(5.0, 2.0))
    try:
        assert isinstance(fig.axes[0].collections[0].norm, LogNorm)
        assert tuple(fig.get_size_inches()) == (5.0, 2.0)
    finally:
        sweep_plots.close(fig)


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
def test_heatmap_cli_options_and_errors(run_dir, capsys):
    png = run_dir / "figures" / "cli.png"
    assert cli.main(["heatmap", str(run_dir), "--x", "gains.kappa_g", "--y", "attack[0].delta", "--scale", "log",
                     "--where", "gains.kappa_f=2", "--figsize", "4,3", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    capsys.readouterr()
    for argv, field in ((["--where", "gains.kappa_f=3"], "--where"), (["--where", "nokey=1"], "--where"),
                        (["--relative-to", "gains.kappa_g=0.5"], "--relative-to"), (["--figsize", "7"], "--figsize"),
                        (["--style", "no-such-style"], "--style")):
        assert cli.main(["heatmap", str(run_dir), "--x", "gains.kappa_g", "--y", "attack[0].delta",
                         "--out", str(png), *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"ERROR: {field}:"), err
    assert "takes the values 1, 2" in _err(run_dir, capsys, ["--where", "gains.kappa_f=3"])


def _err(run_dir, capsys, extra):
    cli.main(["heatmap", str(run_dir), "--x", "gains.kappa_g", "--y", "attack[0].delta", *extra])
    return capsys.readouterr().err


# --- plot line ---------------------------------------------------------------------------------------


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_line_is_the_mean_and_t_band_over_draws(table):
    from scipy import stats

    fig = sweep_plots.line(table, "gains.kappa_g", "restoration", hue="attack[0].delta", where=["gains.kappa_f=1"])
    try:
        (ax,) = fig.axes
        assert ax.get_xscale() == "log"
        data = [ln for ln in ax.lines if len(ln.get_xdata())]
        assert len(data) == 2 and len(ax.collections) == 2
        sub = table[table["gains.kappa_f"] == 1.0]
        for ln, band, d in zip(data, ax.collections, (0.5, 2.0)):
            per = sub[sub["attack[0].delta"] == d].groupby(["gains.kappa_g", "draw"])["restoration"].mean()
            g = per.groupby(level=0)
            mean, sd, n = g.mean().to_numpy(), g.std(ddof=1).to_numpy(), g.count().to_numpy()
            np.testing.assert_allclose(ln.get_ydata(), mean, rtol=1e-12)
            half = stats.t.ppf(0.975, n - 1) * sd / np.sqrt(n)
            ys = band.get_paths()[0].vertices[:, 1]
            assert ys.max() == pytest.approx((mean + half).max(), rel=1e-9)
            assert ys.min() == pytest.approx((mean - half).min(), rel=1e-9)
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert labels[:2] == ["attack[0].delta = 0.5", "attack[0].delta = 2.0"]
        assert "95 % t interval over 3 draws" in labels[2]
    finally:
        sweep_plots.close(fig)


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
def test_plot_line_cli(run_dir, capsys):
    out = run_dir / "figures" / "line"
    assert cli.main(["plot", "line", str(run_dir), "--x", "gains.kappa_g", "--metric", "min_index",
                     "--hue", "attack[0].delta", "--where", "gains.kappa_f>1.5", "--style", "ggplot",
                     "--out", str(out)]) == 0
    assert (run_dir / "figures" / "line.png").stat().st_size > 1000
    assert cli.main(["plot", "line", str(run_dir), "--x", "gains.kappa_g", "--metric", "speed"]) == 2
    assert capsys.readouterr().err.startswith("ERROR: --metric:")


# --- table ---------------------------------------------------------------------------------------------


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_table_by_order_where_and_json(run_dir, table, capsys):
    capsys.readouterr()
    assert cli.main(["table", str(run_dir), "--by", "gains.kappa_g,attack[0].delta", "--metric", "restoration",
                     "--where", "gains.kappa_f=1", "--json"]) == 0
    recs = json.loads(capsys.readouterr().out)
    got = [(r["gains.kappa_g"], r["attack[0].delta"]) for r in recs]
    kg = sorted(table["gains.kappa_g"].unique())
    assert got == [(k, d) for k in kg for d in (0.5, 2.0)]  # the first --by key varies slowest
    sub = table[table["gains.kappa_f"] == 1.0]
    expect = sub.groupby(["gains.kappa_g", "attack[0].delta"])["restoration"].mean()
    for r in recs:
        assert r["restoration_mean"] == pytest.approx(expect[(r["gains.kappa_g"], r["attack[0].delta"])], rel=1e-12)
        assert r["n_runs"] == 3
    path = run_dir / "agg.json"
    assert cli.main(["table", str(run_dir), "--by", "attack[0].delta", "--json", str(path)]) == 0
    assert "| attack[0].delta" in capsys.readouterr().out  # Markdown still printed
    assert [r["attack[0].delta"] for r in json.loads(path.read_text())] == [0.5, 2.0]


def test_where_grammar():
    t = pd.DataFrame({"a": [1.0, 2.0, 3.0], "m": ["x", "y", "x"], "v": ["[1, 1]", "[2, 2]", "[1, 1]"]})
    assert rows.select(t, ["a>=2"])["a"].tolist() == [2.0, 3.0]
    assert rows.select(t, ["m=x", "a<3"])["a"].tolist() == [1.0]
    assert rows.select(t, ["v=[1,1]"])["a"].tolist() == [1.0, 3.0]
    assert rows.select(t, ["a=2.0000001"])["a"].tolist() == [2.0]  # numbers match to 1e-6
    assert rows.select(t, ["m!=x"])["m"].tolist() == ["y"]
    from jaxtvfc.errors import SweepError

    with pytest.raises(SweepError, match="expected KEY=VALUE"):
        rows.parse_where(["a"])
    with pytest.raises(SweepError, match="not numeric"):
        rows.select(t, ["m<1"])


# --- style ----------------------------------------------------------------------------------------------


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_shipped_style_is_used_and_replaceable(table):
    import matplotlib as mpl

    assert style.resolve("paper").endswith("paper.mplstyle")
    with style.context():
        assert mpl.rcParams["font.size"] == 8.0
        assert mpl.rcParams["axes.prop_cycle"].by_key()["color"][0].lower() == style.PALETTE[0].lower()
    fig = sweep_plots.heatmap(table, "gains.kappa_g", "attack[0].delta")
    assert fig.axes[0].xaxis.label.get_fontsize() == 8.0
    sweep_plots.close(fig)
    style.set_style("default")
    try:
        fig = sweep_plots.heatmap(table, "gains.kappa_g", "attack[0].delta")
        assert fig.axes[0].xaxis.label.get_fontsize() == 10.0  # matplotlib's own default
        sweep_plots.close(fig)
    finally:
        style.set_style(None)
    assert style.current() == "paper"


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
def test_figures_are_deterministic(table, tmp_path):
    out = []
    for name in ("a", "b"):
        fig = sweep_plots.line(table, "gains.kappa_g", "restoration", hue="attack[0].delta")
        out.append(sweep_plots.save_figure(fig, tmp_path / name))
        sweep_plots.close(fig)
    for a, b in zip(*out):
        assert a.read_bytes() == b.read_bytes(), a


# --- triangle ---------------------------------------------------------------------------------------


def _polygon_area(v):
    x, y = v[:, 0], v[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))


@pytest.mark.slow  # 24 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("seeds", [None, 3])
def test_triangle_area_is_the_reported_restoration(seeds):
    import jax

    import jaxtvfc
    from jaxtvfc import engine

    sc = jaxtvfc.make_scenario(scenario=dict(name="tiny", duration=2.0, mode="none"),
                               attack=[dict(agent=1, kind="additive", t_start=0.5, t_end=1.2, bias=[1.0, 1.0])])
    fig = sweep_plots.triangle(sc, seeds=seeds)
    try:
        (ax,) = fig.axes
        (loss,) = [c for c in ax.collections if str(c.get_label()).startswith("loss area")]
        area = _polygon_area(loss.get_paths()[0].vertices)
        if seeds is None:
            r = jax.device_get(jaxtvfc.simulate(sc, jax.random.key(sc.seed))).summary.restoration
        else:
            keys = jax.vmap(lambda d: jax.random.fold_in(jax.random.key(sc.seed), d))(np.arange(seeds, dtype=np.uint32))
            r = np.asarray(engine.run_batch(sc.config, engine.broadcast_params(sc.params, seeds), keys).summary.restoration)
        assert float(np.mean(r)) > 0.05
        assert area == pytest.approx(float(np.mean(r)), rel=1e-9, abs=1e-12)
        # Every annotation inside the axes; the legend below them (off the min-I marker).
        for t in ax.texts:
            assert 0.0 <= t.xy[1] <= 1.0 and t.xycoords == ("data", "axes fraction")
        fig.canvas.draw()
        leg, box = ax.get_legend().get_window_extent(), ax.get_window_extent()
        assert leg.y1 <= box.y0
    finally:
        sweep_plots.close(fig)


# --- paper figures: shading only where it belongs ----------------------------------------------


def test_shading_belongs_to_the_cases_that_have_the_attack():
    import matplotlib.pyplot as plt

    import jaxtvfc

    both = jaxtvfc.make_scenario(scenario=dict(name="both", duration=10.0), attack=[
        dict(agent=1, kind="additive", t_start=2.0, t_end=6.0, bias=[1.0, 1.0]),
        dict(agent=4, kind="additive", t_start=4.0, t_end=8.0, bias=[1.0, 1.0])])
    one = jaxtvfc.make_scenario(scenario=dict(name="one", duration=10.0), attack=[
        dict(agent=1, kind="additive", t_start=2.0, t_end=6.0, bias=[1.0, 1.0])])
    normal = jaxtvfc.make_scenario(scenario=dict(name="normal", duration=10.0))
    fig, ax = plt.subplots()
    try:
        paper_plots.shade_cases(ax, [(normal, "k", "normal"), (one, "C1", "one"), (both, "C2", "both")])
        spans = {p.get_label(): p.get_extents() for p in ax.patches}
        assert set(spans) == {"attack on 1", "attack on 4 (both only)"}
        axbox = ax.get_window_extent()
        assert spans["attack on 1"].height == pytest.approx(axbox.height)  # full height: every attacked case
        assert spans["attack on 4 (both only)"].height < 0.05 * axbox.height  # a strip in that case's colour
    finally:
        plt.close(fig)
