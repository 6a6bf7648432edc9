"""Figures a reader can read (issue 21): ``heatmap`` options, ``plot line``, ``table --where/--json/--by``,
the shipped style, the triangle's area, the paper figures' shading rule.

The suite's one sweep (``tests.test_sweep_cli.SPEC``: 12 variants x 2 draws of BASE, its kernel shared
with the other sweep tests) feeds every CLI test; the commands run in-process through
:func:`jaxtvfc.cli.main`, and the figures are read back from the Figure objects of the documented
Python functions and compared with the table's numbers computed here with pandas.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from matplotlib.colors import LogNorm

from jaxtvfc import cli
from jaxtvfc.analysis import paper_plots, rows, style, sweep_plots, sweep_tables
from tests.test_sweep_cli import BASE, assert_figure_files, write_sweep

BIAS = "attack[0].bias"
LOW, HIGH = "[0.5, 0.5]", "[2, 2]"  # the bias column holds the values' TOML text


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("figures")
    out = tmp / "run"
    assert cli.main(["sweep", str(write_sweep(tmp)), "--out", str(out), "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def table(run_dir):
    return sweep_tables.load(run_dir)[0]


def _mesh(ax) -> np.ndarray:
    return np.asarray(ax.collections[0].get_array())


# --- heatmap ----------------------------------------------------------------------------------------


def test_heatmap_defaults_fit_a_paper_and_name_what_they_average(run_dir, table):
    fig, paths = sweep_plots.heatmap_run(run_dir, x="gains.kappa_g", y=BIAS, metric="restoration")
    try:
        assert fig.get_size_inches()[0] <= 7.2
        ax = fig.axes[0]
        assert ax.get_xscale() == "log"  # a logspace axis of the spec
        assert [t.get_text() for t in ax.get_xticklabels()] == ["0.5", "1.41", "4"]
        assert [t.get_text() for t in ax.get_yticklabels()] == [LOW, HIGH]  # a list-valued key: categories
        assert fig._suptitle.get_text() == ("spec: restoration\n(mean over 2 draw(s) and gains.kappa_f (2 values))")
        expect = table.groupby([BIAS, "gains.kappa_g"])["restoration"].mean().unstack().to_numpy()
        np.testing.assert_allclose(_mesh(ax).reshape(expect.shape), expect, rtol=1e-12)
    finally:
        sweep_plots.close(fig)
    assert_figure_files(paths)


def test_heatmap_where_filters_and_the_title_says_so(run_dir, table, tmp_path):
    fig, _ = sweep_plots.heatmap_run(run_dir, x="gains.kappa_g", y=BIAS, metric="restoration",
                                     where=["gains.kappa_f=1"], path=tmp_path / "w")
    try:
        title = fig._suptitle.get_text()
        assert "gains.kappa_f (2 values)" not in title and "where gains.kappa_f = 1" in title
        sub = table[table["gains.kappa_f"] == 1.0]
        expect = sub.groupby([BIAS, "gains.kappa_g"])["restoration"].mean().unstack().to_numpy()
        np.testing.assert_allclose(_mesh(fig.axes[0]).reshape(expect.shape), expect, rtol=1e-12)
    finally:
        sweep_plots.close(fig)


def test_heatmap_relative_to_is_the_difference_to_the_baseline(table):
    fig = sweep_plots.heatmap(table, "gains.kappa_g", "gains.kappa_f", "restoration", facet=BIAS,
                              relative_to=f"{BIAS}={LOW}")
    try:
        *panels, cbar = fig.axes
        assert [a.get_title() for a in panels] == [f"{BIAS} = {HIGH}"]  # the baseline's panel left out
        cell = table.groupby([BIAS, "gains.kappa_f", "gains.kappa_g"])["restoration"].mean()
        expect = (cell.loc[HIGH] - cell.loc[LOW]).unstack().to_numpy()
        np.testing.assert_allclose(_mesh(panels[0]).reshape(expect.shape), expect, rtol=1e-12)
        lo, hi = panels[0].collections[0].get_clim()
        assert panels[0].collections[0].get_cmap().name.startswith("RdBu_r")
        assert (lo, hi) == pytest.approx((-np.abs(expect).max(), np.abs(expect).max()), rel=1e-12)
        assert cbar.get_ylabel().endswith(f"minus {BIAS} = {LOW}")
    finally:
        sweep_plots.close(fig)


def test_heatmap_scales_panel_and_log(table):
    fig = sweep_plots.heatmap(table, "gains.kappa_g", "gains.kappa_f", "restoration", facet=BIAS, scale="panel")
    try:
        panels = [a for a in fig.axes if a.get_title().startswith(BIAS)]
        assert len(panels) == 2 and len(fig.axes) == 4  # one colour bar per panel
        for a, b in zip(panels, (LOW, HIGH)):
            v = table[table[BIAS] == b].groupby(["gains.kappa_f", "gains.kappa_g"])["restoration"].mean()
            assert a.collections[0].get_clim() == pytest.approx((v.min(), v.max()), rel=1e-12)
    finally:
        sweep_plots.close(fig)
    fig = sweep_plots.heatmap(table, "gains.kappa_g", "gains.kappa_f", "restoration", facet=BIAS,
                              scale="log", figsize=(5.0, 2.0))
    try:
        norm = fig.axes[0].collections[0].norm
        cells = table.groupby([BIAS, "gains.kappa_f", "gains.kappa_g"])["restoration"].mean()
        assert isinstance(norm, LogNorm) and (norm.vmin, norm.vmax) == pytest.approx((cells.min(), cells.max()))
        assert tuple(fig.get_size_inches()) == (5.0, 2.0)
    finally:
        sweep_plots.close(fig)


def test_heatmap_cli_options_and_errors(run_dir, tmp_path, capsys):
    png = tmp_path / "cli.png"
    assert cli.main(["heatmap", str(run_dir), "--x", "gains.kappa_g", "--y", BIAS, "--scale", "log",
                     "--where", "gains.kappa_f=2", "--figsize", "4,3", "--out", str(png)]) == 0
    fig, api = sweep_plots.heatmap_run(run_dir, x="gains.kappa_g", y=BIAS, scale="log", where=["gains.kappa_f=2"],
                                       figsize=(4.0, 3.0), path=tmp_path / "api")
    sweep_plots.close(fig)
    assert_figure_files([png, png.with_suffix(".pdf")], like=api)
    capsys.readouterr()
    for argv, field in ((["--where", "nokey=1"], "--where"), (["--relative-to", "gains.kappa_g=0.5"], "--relative-to"),
                        (["--figsize", "7"], "--figsize"), (["--style", "no-such-style"], "--style")):
        assert cli.main(["heatmap", str(run_dir), "--x", "gains.kappa_g", "--y", BIAS,
                         "--out", str(png), *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"ERROR: {field}:"), err
    assert cli.main(["heatmap", str(run_dir), "--x", "gains.kappa_g", "--y", BIAS, "--where", "gains.kappa_f=3"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ERROR: --where:") and "takes the values 1, 2" in err, err


# --- plot line ---------------------------------------------------------------------------------------


def test_line_is_the_mean_and_t_band_over_draws(table):
    from scipy import stats

    fig = sweep_plots.line(table, "gains.kappa_g", "restoration", hue=BIAS, where=["gains.kappa_f=1"])
    try:
        (ax,) = fig.axes
        assert ax.get_xscale() == "log"
        data = [ln for ln in ax.lines if len(ln.get_xdata())]
        assert len(data) == 2 and len(ax.collections) == 2
        sub = table[table["gains.kappa_f"] == 1.0]
        for ln, band, b in zip(data, ax.collections, (LOW, HIGH)):
            per = sub[sub[BIAS] == b].groupby(["gains.kappa_g", "draw"])["restoration"].mean()
            g = per.groupby(level=0)
            mean, sd, n = g.mean().to_numpy(), g.std(ddof=1).to_numpy(), g.count().to_numpy()
            np.testing.assert_allclose(ln.get_xdata(), [0.5, 2**0.5, 4.0], rtol=1e-12)
            np.testing.assert_allclose(ln.get_ydata(), mean, rtol=1e-12)
            half = stats.t.ppf(0.975, n - 1) * sd / np.sqrt(n)  # t with 1 degree of freedom: 2 draws
            ys = band.get_paths()[0].vertices[:, 1]
            assert ys.max() == pytest.approx((mean + half).max(), rel=1e-9)
            assert ys.min() == pytest.approx((mean - half).min(), rel=1e-9)
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert labels[:2] == [f"{BIAS} = {LOW}", f"{BIAS} = {HIGH}"]
        assert "95 % t interval over 2 draws" in labels[2]
    finally:
        sweep_plots.close(fig)


def test_plot_line_cli(run_dir, tmp_path, capsys):
    """``plot line`` writes the figure of :func:`line_run` with the same options (the style too)."""
    out = tmp_path / "line"
    try:
        assert cli.main(["plot", "line", str(run_dir), "--x", "gains.kappa_g", "--metric", "min_index",
                         "--hue", BIAS, "--where", "gains.kappa_f>1.5", "--style", "ggplot", "--out", str(out)]) == 0
        style.set_style("ggplot")
        fig, api = sweep_plots.line_run(run_dir, x="gains.kappa_g", metric="min_index", hue=BIAS,
                                        where=["gains.kappa_f>1.5"], path=tmp_path / "api")
        sweep_plots.close(fig)
    finally:
        style.set_style(None)
    assert_figure_files([out.with_suffix(".png"), out.with_suffix(".pdf")], like=api)
    capsys.readouterr()
    assert cli.main(["plot", "line", str(run_dir), "--x", "gains.kappa_g", "--metric", "speed"]) == 2
    assert capsys.readouterr().err.startswith("ERROR: --metric:")


# --- table ---------------------------------------------------------------------------------------------


def test_table_by_order_where_and_json(run_dir, table, capsys):
    capsys.readouterr()
    assert cli.main(["table", str(run_dir), "--by", f"gains.kappa_g,{BIAS}", "--metric", "restoration",
                     "--where", "gains.kappa_f=1", "--json"]) == 0
    recs = json.loads(capsys.readouterr().out)
    got = [(r["gains.kappa_g"], r[BIAS]) for r in recs]
    kg = sorted(table["gains.kappa_g"].unique())
    assert got == [(k, b) for k in kg for b in (LOW, HIGH)]  # the first --by key varies slowest
    sub = table[table["gains.kappa_f"] == 1.0]
    expect = sub.groupby(["gains.kappa_g", BIAS])["restoration"].mean()
    for r in recs:
        assert r["restoration_mean"] == pytest.approx(expect[(r["gains.kappa_g"], r[BIAS])], rel=1e-12)
        assert r["n_runs"] == 2
    path = run_dir / "agg.json"
    assert cli.main(["table", str(run_dir), "--by", BIAS, "--json", str(path)]) == 0
    assert f"| {BIAS}" in capsys.readouterr().out  # Markdown still printed
    assert [r[BIAS] for r in json.loads(path.read_text())] == [LOW, HIGH]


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


def test_shipped_style_is_used_and_replaceable(table):
    import matplotlib as mpl

    assert style.resolve("paper").endswith("paper.mplstyle")
    with style.context():
        assert mpl.rcParams["font.size"] == 8.0
        assert mpl.rcParams["axes.prop_cycle"].by_key()["color"][0].lower() == style.PALETTE[0].lower()
    fig = sweep_plots.heatmap(table, "gains.kappa_g", BIAS)
    assert fig.axes[0].xaxis.label.get_fontsize() == 8.0
    sweep_plots.close(fig)
    style.set_style("default")
    try:
        fig = sweep_plots.heatmap(table, "gains.kappa_g", BIAS)
        assert fig.axes[0].xaxis.label.get_fontsize() == 10.0  # matplotlib's own default
        sweep_plots.close(fig)
    finally:
        style.set_style(None)
    assert style.current() == "paper"


def test_figures_are_deterministic(table, tmp_path):
    out = []
    for name in ("a", "b"):
        fig = sweep_plots.line(table, "gains.kappa_g", "restoration", hue=BIAS)
        out.append(sweep_plots.save_figure(fig, tmp_path / name))
        sweep_plots.close(fig)
    assert_figure_files(out[0], like=out[1])


# --- triangle ---------------------------------------------------------------------------------------


def _polygon_area(v):
    x, y = v[:, 0], v[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))


def test_triangle_area_is_the_reported_restoration(tmp_path):
    """The shaded loss area is R_s of the run ``jaxtvfc run`` makes (key(seed)); the axes and the
    annotations say what they show. (``seeds=K``, the mean and band over K draws, would compile
    one more kernel, the batch's trajectories: not in this suite.)"""
    import jax
    import jax.random as jr

    import jaxtvfc

    path = tmp_path / "variant.toml"  # a variant of the suite's sweep (bias [2, 2], kappa_g 4, kappa_f 2)
    path.write_text(BASE.replace("bias = [1.0, 1.0]", "bias = [2.0, 2.0]") + "[gains]\nkappa_g = 4.0\nkappa_f = 2.0\n")
    sc = jaxtvfc.load_scenario(path)
    fig = sweep_plots.triangle(sc)
    try:
        (ax,) = fig.axes
        (loss,) = [c for c in ax.collections if str(c.get_label()).startswith("loss area")]
        area = _polygon_area(loss.get_paths()[0].vertices)
        r = float(jax.device_get(jaxtvfc.simulate(sc, jr.key(sc.seed), record_every=0).summary.restoration))
        assert area == pytest.approx(r, rel=1e-9, abs=1e-12)
        assert ax.get_xlabel() == "t [s]" and ax.get_ylabel() == "performance index $I$"
        assert ax.get_title().startswith("resilience triangle: tiny ($t_a$ = 0.3 s")
        labels = [tx.get_text() for tx in ax.get_legend().get_texts()]
        assert f"loss area $R_s$ = {r:.3g} s" in labels and "attack on 1" in labels
        assert any(s.startswith("min $I$ = ") for s in labels) and not any("band" in s for s in labels)
        texts = [tx.get_text() for tx in ax.texts]
        assert "$t_a$" in texts and any(s.startswith("$t_r$") for s in texts)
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
