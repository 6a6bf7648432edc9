"""Sweep tables and figures (``jaxtvfc.views.table``, ``jaxtvfc.views.heatmap``).

* :func:`aggregate` equals a pandas groupby written out by hand: the mean, the rows' standard
  deviation, the interval of the mean from the per-draw cell means with Student's t, the
  fractions recovered and diverged; Student's t quantiles match SciPy;
* heatmaps are read back from the Figure: one panel per facet plus one colour bar with the
  metric's unit, axis labels with the keys' units, log axes for log-spaced keys, categorical
  ticks for list-valued keys, hatched diverged cells, the recovery contour; the PNG and PDF bytes
  are deterministic.

The resilience triangle (axes, loss area, annotations) of the suite's sweep scenario:
``tests/test_figures.py``.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats
from matplotlib.collections import PolyQuadMesh, QuadMesh
from matplotlib.patches import Rectangle

from jaxtvfc import tables
from jaxtvfc.views import figure, heatmap
from jaxtvfc.views import table as sweep_tables
from jaxtvfc.errors import SweepError


def _table(seed: int = 0) -> pd.DataFrame:
    """A synthetic sweep table: 3 gains (log) x 2 biases (lists) x 2 modes x 4 draws."""
    rng = np.random.default_rng(seed)
    rows = []
    v = 0
    for k in (0.5, 1.0, 2.0):
        for b in ("[1, 1]", "[2, 2]"):
            for mode in ("none", "cl_gain"):
                for d in range(4):
                    r = k * (2.0 if b == "[2, 2]" else 1.0) * (3.0 if mode == "none" else 0.5) + rng.normal(0, 0.1)
                    rows.append(dict(variant=v, draw=d, group=int(mode == "cl_gain"), **{
                        "gains.kappa_g": k, "attack[0].bias": b, "scenario.mode": mode,
                        "restoration": r, "min_index": 1 - r / 10, "recovered": r < 2.0,
                        "diverged": bool(k == 2.0 and b == "[2, 2]" and mode == "none"),
                        "detection_delay": np.nan if d == 0 else r / 5}))
                v += 1
    return pd.DataFrame(rows)


MANIFEST = {"axes": [{"keys": ["gains.kappa_g"], "scale": "log"}, {"keys": ["attack[0].bias"], "scale": "category"},
                     {"keys": ["scenario.mode"], "scale": "category"}]}


@pytest.mark.parametrize("by", [["scenario.mode"], ["gains.kappa_g", "scenario.mode"], []])
def test_aggregate_equals_a_groupby_by_hand(by):
    t = _table()
    agg = sweep_tables.aggregate(t, by=by, metrics=["restoration", "detection_delay"], manifest=MANIFEST)
    cells = [((), t)] if not by else list(t.groupby(by, sort=False))
    assert len(agg) == len(cells)
    for i, (_, cell) in enumerate(cells):
        row = agg.iloc[i]
        for m in ("restoration", "detection_delay"):
            per_draw = cell.groupby("draw")[m].mean().dropna()
            D = len(per_draw)
            half = stats.t.ppf(0.975, D - 1) * per_draw.std(ddof=1) / np.sqrt(D)
            np.testing.assert_allclose(row[f"{m}_mean"], per_draw.mean(), rtol=1e-12)
            np.testing.assert_allclose(row[f"{m}_std"], cell[m].std(ddof=1), rtol=1e-12)
            np.testing.assert_allclose(row[f"{m}_ci_low"], per_draw.mean() - half, rtol=1e-12)
            np.testing.assert_allclose(row[f"{m}_ci_high"], per_draw.mean() + half, rtol=1e-12)
        assert row["recovered_frac"] == cell["recovered"].mean()
        assert row["diverged_frac"] == cell["diverged"].mean()
        assert (row["n_variants"], row["n_draws"], row["n_runs"]) == (cell.variant.nunique(), 4, len(cell))


def test_aggregate_defaults_to_one_row_per_variant_in_spec_order():
    t = _table()
    agg = sweep_tables.aggregate(t, manifest=MANIFEST)
    assert list(agg.columns[:3]) == ["gains.kappa_g", "attack[0].bias", "scenario.mode"]
    assert len(agg) == t.variant.nunique() and list(agg["gains.kappa_g"][:4]) == [0.5] * 4
    assert {"restoration_mean", "min_index_ci_high", "detection_delay_std"} <= set(agg.columns)
    md = sweep_tables.to_markdown(agg)
    assert md.splitlines()[0].startswith("| gains.kappa_g | attack[0].bias |")
    assert len(md.splitlines()) == len(agg) + 2


def test_aggregate_refuses_unknown_names():
    t = _table()
    with pytest.raises(SweepError, match="unknown key 'gains.kappa'") as info:
        sweep_tables.aggregate(t, by=["gains.kappa"])
    assert info.value.field == "--by"
    with pytest.raises(SweepError, match="unknown metric 'speed'"):
        sweep_tables.aggregate(t, metrics=["speed"])


def test_mean_interval_is_the_t_interval_of_a_hand_case():
    """x = (1, 2, 3, 6): mean 3, s = sqrt(14/3), t_{0.975, 3} from scipy; one sample has no interval."""
    m, lo, hi = tables.mean_interval([1.0, 2.0, 3.0, 6.0])
    half = stats.t.ppf(0.975, 3) * np.sqrt(14 / 3) / 2
    assert m == 3.0
    np.testing.assert_allclose([lo, hi], [3 - half, 3 + half], rtol=1e-14)
    np.testing.assert_allclose(half, 3.4374, rtol=1e-4)  # t = 3.1824 (a t table), 3.1824 * 2.1602 / 2
    _, lo90, _ = tables.mean_interval([1.0, 2.0, 3.0, 6.0], level=0.9)
    assert lo90 > lo
    _, lo1, hi1 = tables.mean_interval([2.0])
    assert np.isnan(lo1) and np.isnan(hi1)
    np.testing.assert_allclose(tables.t_half_width(np.array([1.0, 2.0]), np.array([2, 10])),
                               [stats.t.ppf(0.975, 1) / np.sqrt(2), stats.t.ppf(0.975, 9) * 2 / np.sqrt(10)],
                               rtol=1e-14)
    with pytest.raises(ValueError, match="level"):
        tables.t_half_width(1.0, 3, level=1.0)


def test_heatmap_axes_read_back_from_the_figure():
    t = _table()
    fig = heatmap.heatmap(t, "gains.kappa_g", "attack[0].bias", "restoration", facet="scenario.mode",
                              scales={"gains.kappa_g": "log"})
    try:
        *panels, cbar = fig.axes
        assert len(panels) == 2
        assert [a.get_title() for a in panels] == ["scenario.mode = none", "scenario.mode = cl_gain"]
        for ax in panels:
            assert ax.get_xlabel() == "gains.kappa_g" and ax.get_xscale() == "log"
            assert ax.get_ylabel() == "attack[0].bias [m]" and ax.get_yscale() == "linear"
            assert [tl.get_text() for tl in ax.get_yticklabels()] == ["[1, 1]", "[2, 2]"]
            assert [tl.get_text() for tl in ax.get_xticklabels()] == ["0.5", "1", "2"]
        assert cbar.get_ylabel() == "restoration $R_s$ [s]"
        meshes = [[c for c in ax.collections if isinstance(c, (QuadMesh, PolyQuadMesh))] for ax in panels]
        assert all(len(m) == 1 for m in meshes)
        assert meshes[0][0].get_clim() == meshes[1][0].get_clim()  # one shared colour scale
        hatched = [p for p in panels[0].patches if isinstance(p, Rectangle) and p.get_hatch()]
        assert len(hatched) == 1  # the one diverged cell (kappa_g 2, bias [2, 2], mode none)
        assert not [p for p in panels[1].patches if isinstance(p, Rectangle) and p.get_hatch()]
        # A list-valued y is categorical: no contour (it would interpolate between categories).
        assert len(panels[0].collections) == 1
        (legend,) = fig.legends  # below the panels, never over a cell
        texts = [tx.get_text() for tx in legend.get_texts()]
        assert any("diverged" in s for s in texts) and not any("recovered" in s for s in texts)
    finally:
        figure.close(fig)


def test_vector_key_component_is_a_numeric_axis_with_the_contour():
    """``attack[0].bias[0]`` (component 0 of the list key) is numeric: numeric ticks and the recovery
    contour; ``|attack[0].bias|`` is the norm (sqrt 2 x the component here)."""
    t = _table()
    fig = heatmap.heatmap(t, "gains.kappa_g", "attack[0].bias[0]", "restoration", facet="scenario.mode",
                              scales={"gains.kappa_g": "log"})
    try:
        ax = fig.axes[0]
        assert [tl.get_text() for tl in ax.get_yticklabels()] == ["1", "2"]
        assert ax.get_ylabel() == "attack[0].bias[0] [m]"
        assert len(ax.collections) == 2  # the mesh and the recovered / not-recovered contour
        rec = t[t["scenario.mode"] == "none"].groupby(["attack[0].bias", "gains.kappa_g"])["recovered"].mean()
        assert rec.min() < 0.5 < rec.max()  # the contour has a boundary to draw
    finally:
        figure.close(fig)
    from jaxtvfc.views import rows

    d = rows.with_columns(t, ["|attack[0].bias|", "attack[0].bias[1]"])
    np.testing.assert_allclose(d["|attack[0].bias|"], np.sqrt(2) * d["attack[0].bias[1]"], rtol=1e-15)
    assert rows.derived_columns(t) == ["attack[0].bias[0]", "attack[0].bias[1]", "|attack[0].bias|"]


def test_heatmap_files_are_deterministic(tmp_path):
    t = _table()
    paths = []
    for name in ("a", "b"):
        fig = heatmap.heatmap(t, "gains.kappa_g", "attack[0].bias", "min_index", scales={})
        paths.append(figure.save_figure(fig, tmp_path / f"{name}.png"))
        figure.close(fig)
    assert [p.suffix for p in paths[0]] == [".png", ".pdf"]
    for a, b in zip(*paths):
        assert a.read_bytes() == b.read_bytes(), a
    assert not list(tmp_path.glob(".tmp-*"))


def test_heatmap_refuses_unknown_keys():
    with pytest.raises(SweepError, match="not a column") as info:
        heatmap.heatmap(_table(), "gains.kappa_x", "attack[0].bias")
    assert info.value.field == "--x"
