"""Figures a reader can read: ``heatmap`` options, ``plot line``, ``table --where/--json/--by``,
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
from jaxtvfc.analysis import paper_plots
from jaxtvfc.views import figure, heatmap, lines, rows, style, triangle
from jaxtvfc.views import table as sweep_tables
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
    fig, paths = heatmap.heatmap_run(run_dir, x="gains.kappa_g", y=BIAS, metric="restoration")
    try:
        assert fig.get_size_inches()[0] <= 7.2
        ax = fig.axes[0]
        assert ax.get_xscale() == "log"  # a logspace axis of the spec
        assert [t.get_text() for t in ax.get_xticklabels()] == ["0.5", "1.414", "4"]
        assert [t.get_text() for t in ax.get_yticklabels()] == [LOW, HIGH]  # a list-valued key: categories
        assert fig._suptitle.get_text() == ("spec: restoration\n(mean over 2 draw(s) and gains.kappa_f (2 values))")
        expect = table.groupby([BIAS, "gains.kappa_g"])["restoration"].mean().unstack().to_numpy()
        np.testing.assert_allclose(_mesh(ax).reshape(expect.shape), expect, rtol=1e-12)
    finally:
        figure.close(fig)
    assert_figure_files(paths)


def test_heatmap_where_filters_and_the_title_says_so(run_dir, table, tmp_path):
    fig, _ = heatmap.heatmap_run(run_dir, x="gains.kappa_g", y=BIAS, metric="restoration",
                                     where=["gains.kappa_f=1"], path=tmp_path / "w")
    try:
        title = fig._suptitle.get_text()
        assert "gains.kappa_f (2 values)" not in title and "where gains.kappa_f = 1" in title
        sub = table[table["gains.kappa_f"] == 1.0]
        expect = sub.groupby([BIAS, "gains.kappa_g"])["restoration"].mean().unstack().to_numpy()
        np.testing.assert_allclose(_mesh(fig.axes[0]).reshape(expect.shape), expect, rtol=1e-12)
    finally:
        figure.close(fig)


def test_heatmap_relative_to_is_the_difference_to_the_baseline(table):
    fig = heatmap.heatmap(table, "gains.kappa_g", "gains.kappa_f", "restoration", facet=BIAS,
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
        figure.close(fig)


def test_heatmap_scales_panel_and_log(table):
    fig = heatmap.heatmap(table, "gains.kappa_g", "gains.kappa_f", "restoration", facet=BIAS, scale="panel")
    try:
        panels = [a for a in fig.axes if a.get_title().startswith(BIAS)]
        assert len(panels) == 2 and len(fig.axes) == 4  # one colour bar per panel
        for a, b in zip(panels, (LOW, HIGH)):
            v = table[table[BIAS] == b].groupby(["gains.kappa_f", "gains.kappa_g"])["restoration"].mean()
            assert a.collections[0].get_clim() == pytest.approx((v.min(), v.max()), rel=1e-12)
    finally:
        figure.close(fig)
    fig = heatmap.heatmap(table, "gains.kappa_g", "gains.kappa_f", "restoration", facet=BIAS,
                              scale="log", figsize=(5.0, 2.0))
    try:
        norm = fig.axes[0].collections[0].norm
        cells = table.groupby([BIAS, "gains.kappa_f", "gains.kappa_g"])["restoration"].mean()
        assert isinstance(norm, LogNorm) and (norm.vmin, norm.vmax) == pytest.approx((cells.min(), cells.max()))
        assert tuple(fig.get_size_inches()) == (5.0, 2.0)
    finally:
        figure.close(fig)


def test_heatmap_cli_options_and_errors(run_dir, tmp_path, capsys):
    png = tmp_path / "cli.png"
    assert cli.main(["heatmap", str(run_dir), "--x", "gains.kappa_g", "--y", BIAS, "--scale", "log",
                     "--where", "gains.kappa_f=2", "--figsize", "4,3", "--out", str(png)]) == 0
    fig, api = heatmap.heatmap_run(run_dir, x="gains.kappa_g", y=BIAS, scale="log", where=["gains.kappa_f=2"],
                                       figsize=(4.0, 3.0), path=tmp_path / "api")
    figure.close(fig)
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

    fig = lines.line(table, "gains.kappa_g", "restoration", hue=BIAS, where=["gains.kappa_f=1"])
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
        (legend,) = fig.legends  # below the axis
        labels = [t.get_text() for t in legend.get_texts()]
        assert labels[:2] == [f"{BIAS} = {LOW}", f"{BIAS} = {HIGH}"]
        assert "95 % t interval over 2 draws" in labels[2]
    finally:
        figure.close(fig)


def test_plot_line_cli(run_dir, tmp_path, capsys):
    """``plot line`` writes the figure of :func:`line_run` with the same options (the style too)."""
    out = tmp_path / "line"
    try:
        assert cli.main(["plot", "line", str(run_dir), "--x", "gains.kappa_g", "--metric", "min_index",
                         "--hue", BIAS, "--where", "gains.kappa_f>1.5", "--style", "ggplot", "--out", str(out)]) == 0
        style.set_style("ggplot")
        fig, api = lines.line_run(run_dir, x="gains.kappa_g", metric="min_index", hue=BIAS,
                                        where=["gains.kappa_f>1.5"], path=tmp_path / "api")
        figure.close(fig)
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
    recs = json.loads(capsys.readouterr().out)["rows"]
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
    assert [r[BIAS] for r in json.loads(path.read_text())["rows"]] == [LOW, HIGH]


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
    fig = heatmap.heatmap(table, "gains.kappa_g", BIAS)
    assert fig.axes[0].xaxis.label.get_fontsize() == 8.0
    figure.close(fig)
    style.set_style("default")
    try:
        fig = heatmap.heatmap(table, "gains.kappa_g", BIAS)
        assert fig.axes[0].xaxis.label.get_fontsize() == 10.0  # matplotlib's own default
        figure.close(fig)
    finally:
        style.set_style(None)
    assert style.current() == "paper"


def test_figures_are_deterministic(table, tmp_path):
    out = []
    for name in ("a", "b"):
        fig = lines.line(table, "gains.kappa_g", "restoration", hue=BIAS)
        out.append(figure.save_figure(fig, tmp_path / name))
        figure.close(fig)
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
    fig = triangle.triangle(sc)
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
        figure.close(fig)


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


def test_triangle_draws_the_attack_attributable_area_and_both_end_at_t_r(tmp_path):
    """Beside R_s (between 1 and I), the area between I_ref and I on the same steps: NumPy over the
    recorded trajectory of the same run; both areas end exactly at the drawn t_r line."""
    import jax
    import jax.random as jr

    import jaxtvfc

    path = tmp_path / "variant.toml"
    path.write_text(BASE.replace("bias = [1.0, 1.0]", "bias = [2.0, 2.0]") + "[gains]\nkappa_g = 4.0\nkappa_f = 2.0\n")
    sc = jaxtvfc.load_scenario(path)
    res = jax.device_get(jaxtvfc.simulate(sc, jr.key(sc.seed), record_every=1))
    tr, sm = res.trajectory, res.summary
    t, index, ref = np.asarray(tr.time), np.asarray(tr.index), np.asarray(tr.index_ref)
    t_a, t_r = float(sm.attack_onset), float(sm.attack_onset) + float(sm.time_to_recover)
    steps = (t >= t_a - 1e-12) & (t < t_r - 1e-12)  # the steps restoration integrates: t_a .. t_r - dt
    expect = float(np.sum((ref - index)[steps]) * sc.config.dt)
    assert float(np.sum((1 - index)[steps]) * sc.config.dt) == pytest.approx(float(sm.restoration), rel=1e-9)
    fig = triangle.triangle(sc)
    try:
        (ax,) = fig.axes
        (rs,) = [c for c in ax.collections if str(c.get_label()).startswith("loss area")]
        (att,) = [c for c in ax.collections if str(c.get_label()).startswith("attack-attributable")]
        assert _polygon_area(att.get_paths()[0].vertices) == pytest.approx(expect, rel=1e-9, abs=1e-12)
        assert f"= {expect:.3g} s" in att.get_label()
        vlines = sorted(float(ln.get_xdata()[0]) for ln in ax.lines if ln.get_linestyle() in ("-.",))
        assert vlines == [pytest.approx(t_r, abs=1e-12)]
        for area in (rs, att):
            xs = area.get_paths()[0].vertices[:, 0]
            assert xs.max() == pytest.approx(t_r, abs=1e-9) and xs.min() == pytest.approx(t_a, abs=1e-9)
    finally:
        figure.close(fig)


# --- honest options ------------------------------------------------------------------------------


def test_relative_to_refuses_silent_averages_and_log_and_labels_the_pair(table):
    from jaxtvfc.errors import SweepError

    with pytest.raises(SweepError, match="log cannot draw a difference") as info:
        heatmap.heatmap(table, "gains.kappa_g", "gains.kappa_f", facet=BIAS, relative_to=f"{BIAS}={LOW}",
                            scale="log")
    assert info.value.field == "--scale"
    three = pd.concat([table, table.assign(**{BIAS: "[3, 3]"})], ignore_index=True)
    with pytest.raises(SweepError, match="takes 3 values: with --facet") as info:
        heatmap.heatmap(three, "gains.kappa_g", "gains.kappa_f", relative_to=f"{BIAS}={LOW}")
    assert info.value.field == "--relative-to"
    fig = heatmap.heatmap(table, "gains.kappa_g", "gains.kappa_f", relative_to=f"{BIAS}={LOW}")
    try:  # one other value: the difference is of that value, and the colour bar says which
        cell = table.groupby([BIAS, "gains.kappa_f", "gains.kappa_g"])["restoration"].mean()
        expect = (cell.loc[HIGH] - cell.loc[LOW]).unstack().to_numpy()
        np.testing.assert_allclose(_mesh(fig.axes[0]).reshape(expect.shape), expect, rtol=1e-12)
        assert fig.axes[-1].get_ylabel().endswith(f"({BIAS} = {HIGH}) minus ({BIAS} = {LOW})")
    finally:
        figure.close(fig)


def test_default_figure_names_encode_the_options_and_out_suffix_is_checked(run_dir, tmp_path, capsys):
    paths = set()
    for kw in (dict(), dict(scale="log"), dict(where=["gains.kappa_f=1"]), dict(scale="panel", where=["gains.kappa_f>=1"])):
        fig, written = heatmap.heatmap_run(run_dir, x="gains.kappa_g", y="gains.kappa_f", **kw)
        figure.close(fig)
        paths.add(written[0].name)
    fig, written = heatmap.heatmap_run(run_dir, x="gains.kappa_g", y="gains.kappa_f", facet=BIAS,
                                           relative_to=f"{BIAS}={LOW}")
    figure.close(fig)
    paths.add(written[0].name)
    assert len(paths) == 5, paths  # five figures, five files: none overwrote another
    assert "heatmap_restoration_gains.kappa_g_gains.kappa_f_log.png" in paths
    assert any("_where_gains.kappa_f_eq_1" in p for p in paths) and any("_minus_attack_0_.bias" in p for p in paths)
    capsys.readouterr()
    assert cli.main(["heatmap", str(run_dir), "--x", "gains.kappa_g", "--y", BIAS, "--out", str(tmp_path / "x.jpg")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ERROR: --out:") and "'.jpg'" in err, err
    assert not list(tmp_path.glob("x.jpg*"))


def test_yes_no_metrics_get_the_wilson_interval(table):
    """The band of ``recovered`` is the Wilson score interval of k of n runs (the closed form), inside [0, 1]."""
    from scipy.stats import norm

    t = table.assign(recovered=table["gains.kappa_g"] > 1.0)  # a yes/no column with 0 < k < n somewhere
    t.loc[t.index[:3], "recovered"] = True
    fig = lines.line(t, "gains.kappa_g", "recovered")
    try:
        (ax,) = fig.axes
        band = ax.collections[0].get_paths()[0].vertices[:, 1]
        g = t.groupby("gains.kappa_g")["recovered"]
        k, n = g.sum().to_numpy(float), g.size().to_numpy(float)
        z = norm.ppf(0.975)
        p = k / n
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
        assert band.min() == pytest.approx((centre - half).min(), abs=1e-12)
        assert band.max() == pytest.approx((centre + half).max(), abs=1e-12)
        assert 0.0 <= band.min() and band.max() <= 1.0
        assert "Wilson" in " ".join(tx.get_text() for tx in fig.legends[0].get_texts())
    finally:
        figure.close(fig)


def _overlaps(a, b) -> bool:
    return a.x0 < b.x1 - 0.5 and b.x0 < a.x1 - 0.5 and a.y0 < b.y1 - 0.5 and b.y0 < a.y1 - 0.5


def assert_legends_off_the_data(fig, need: bool = True) -> None:
    """No legend's box meets a data axis' box (colour bars and insets excepted), and every text,
    titles included, lies inside the figure."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    data_axes = [a for a in fig.axes if a.get_label() != "<colorbar>" and a.get_navigate()]
    legends = list(fig.legends) + [a.get_legend() for a in fig.axes if a.get_legend() is not None]
    assert legends or not need
    for leg in legends:
        box = leg.get_window_extent(r)
        for a in data_axes:
            assert not _overlaps(box, a.get_window_extent(r)), (leg, a)
    fbox = fig.bbox
    for txt in [fig._suptitle] + [a.title for a in fig.axes]:
        if txt is not None and txt.get_text():
            b = txt.get_window_extent(r)
            assert b.x0 >= fbox.x0 - 1 and b.x1 <= fbox.x1 + 1, txt.get_text()


def test_labels_readable_titles_wrapped_legends_off_the_data(table):
    long = "a long run name that would clip at one paper column: " * 3
    t = table.assign(**{"gains.kappa_f": table["gains.kappa_f"] * (1.9999999999999998 / 2.0)})
    fig = lines.line(t, "gains.kappa_g", "restoration", hue="gains.kappa_f", title=long)
    try:
        labels = [tx.get_text() for tx in fig.legends[0].get_texts()]
        assert labels[:2] == ["gains.kappa_f = 1", "gains.kappa_f = 2"]  # not 1.9999999999999998
        assert "\n" in fig._suptitle.get_text()
        assert_legends_off_the_data(fig)
    finally:
        figure.close(fig)
    fig = heatmap.heatmap(t, "gains.kappa_g", BIAS, facet="gains.kappa_f", title=long)
    try:
        assert [a.get_title() for a in fig.axes[:2]] == ["gains.kappa_f = 1", "gains.kappa_f = 2"]
        assert_legends_off_the_data(fig, need=False)
    finally:
        figure.close(fig)
    assert style.fmt_value(1.9999999999999998) == "2" and style.fmt_value("[0.30000000000000004, 1]") == "[0.3, 1]"


def test_paper_legend_below_is_off_the_data():
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(7.2, 3.0), layout="constrained")
    t = np.linspace(0, 10, 200)
    for ax in axes:
        for k in range(4):
            ax.plot(t, np.sin(t + k), label=f"curve {k}")
    paper_plots.legend_below(fig, axes)
    try:
        assert len(fig.legends[0].get_texts()) == 4  # one entry per distinct label
        assert_legends_off_the_data(fig)
    finally:
        plt.close(fig)


def test_style_applies_to_what_callers_draw_after_a_figure_function(table):
    """A legend or line a caller adds after heatmap() returns, and a figure of its own, use the style."""
    import matplotlib as mpl
    import matplotlib.pyplot as plt

    fig = heatmap.heatmap(table, "gains.kappa_g", BIAS)
    ax = fig.axes[0]
    (ln,) = ax.plot([0.5, 4], [0, 1], label="a caller's line")
    leg = ax.legend()
    try:
        assert mpl.colors.to_hex(ln.get_color()) == style.PALETTE[0].lower()
        assert leg.get_texts()[0].get_fontsize() == 6.5  # paper.mplstyle's legend.fontsize
    finally:
        figure.close(fig)
    fig2, ax2 = plt.subplots()
    try:
        assert tuple(fig2.get_size_inches()) == (7.2, 3.0)
        assert mpl.colors.to_hex(ax2.plot([0, 1])[0].get_color()) == style.PALETTE[0].lower()
    finally:
        plt.close(fig2)
    import jaxtvfc.views.style as st

    big, _ = plt.subplots(figsize=(13.5, 4.0))
    st.fit_width(big)
    assert tuple(big.get_size_inches()) == (7.2, 2.6)
    plt.close(big)


def _committed_pngs():
    from pathlib import Path

    return sorted((Path(__file__).resolve().parents[1] / "results").rglob("*.png"))


@pytest.mark.parametrize("png", _committed_pngs(), ids=lambda p: f"{p.parent.name}/{p.name}")
def test_committed_figure_is_in_the_style(png):
    """At most 7.2 in wide at its dpi, and every dominant colour is the palette's (Okabe-Ito, the
    style's colour maps, their blends with white, black or grey: style.palette_violations)."""
    from PIL import Image

    with Image.open(png) as im:
        dpi, width = im.info.get("dpi", (72, 72))[0], im.size[0]
    assert width / dpi <= 7.2 + 0.01, f"{png.name}: {width / dpi:.2f} in wide"
    assert style.palette_violations(png) == [], png.name


def test_palette_check_catches_matplotlibs_default_colours(tmp_path):
    import matplotlib.pyplot as plt

    with style.context("default"):
        fig, ax = plt.subplots(figsize=(3, 2))
        for k in range(3):
            ax.plot([0, 1], [k, k + 1], lw=4)
        fig.savefig(tmp_path / "d.png", dpi=100)
        plt.close(fig)
    bad = style.palette_violations(tmp_path / "d.png")
    assert len(bad) >= 2  # tab:orange and tab:green are not Okabe-Ito


def test_where_values_lists_and_errors():
    from jaxtvfc.errors import SweepError

    t = pd.DataFrame({"k": [1.0, 2.0], "b": ["[-1.0, -1.0]", "[2.0, 2.0]"], "m": ["x", "y"]})
    assert rows.select(t, ["b=[-1,-1]"])["k"].tolist() == [1.0]  # lists compare as numbers, not text
    assert rows.select(t, ["b!=[-1,-1]"])["k"].tolist() == [2.0]
    assert rows.select(t, ["b[0]<0"])["k"].tolist() == [1.0]  # a component is a column
    with pytest.raises(SweepError, match="the value 'abc' is not a number, and k is numeric") as info:
        rows.select(t, ["k<abc"])
    assert info.value.field == "--where"
    agg = pd.DataFrame({"b": ["[10, 1]", "[2, 2]", "[-1, 5]"]})
    assert rows.order_by(agg, ["b"])["b"].tolist() == ["[-1, 5]", "[2, 2]", "[10, 1]"]  # not text order


def test_table_json_has_metadata_and_stderr_names_the_spreads(run_dir, capsys):
    capsys.readouterr()
    assert cli.main(["table", str(run_dir), "--by", "gains.kappa_g", "--metric", "restoration",
                     "--where", "gains.kappa_f=1", "--level", "0.9", "--json"]) == 0
    out = capsys.readouterr()
    doc = json.loads(out.out)
    meta = doc["meta"]
    assert meta["level"] == 0.9 and meta["where"] == ["gains.kappa_f=1"] and meta["by"] == ["gains.kappa_g"]
    assert meta["averaged_keys"] == [BIAS] and meta["n_draws"] == 2 and len(doc["rows"]) == 3
    assert "over its 2 draw(s) and the averaged keys attack[0].bias (2 values)" in out.err
    assert "90 % t interval of the mean over the 2 draws" in out.err
