r"""Line plots of a sweep (host side; ``jaxtvfc plot line``), drawn in the shipped style (:mod:`jaxtvfc.views.style`).

:func:`line`: a metric against one key, one line per value of a second key (``hue``): the mean
over draws and its t confidence band (:func:`jaxtvfc.views.table.aggregate`: per draw the cell's
mean, then mean +- t s/sqrt(D)); a yes/no metric as the fraction of runs with the Wilson score
interval (:func:`jaxtvfc.views.figure.wilson`); the legend below the axis. :func:`line_run` draws
one of a run directory.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Optional

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from jaxtvfc.views import rows as _rows
from jaxtvfc.views.figure import (averaged_keys, axis_values, check_columns, figure_stem, is_log, key_label,
                                  metric_label, option_slug, over_text, save_figure, slug, swept, value_ticks,
                                  wilson)
from jaxtvfc.views.style import agent_color, fmt_value, styled, wrap

__all__ = ["line", "line_run"]


def _points(df, x: str, hue: Optional[str], yes_no: bool, level: float):
    """One row per (hue, x) cell: ``_y_mean``, ``_y_ci_low``, ``_y_ci_high`` (and ``_n`` runs for yes/no)."""
    from jaxtvfc.views.table import aggregate

    by = [hue, x] if hue else [x]
    if yes_no:
        g = df.groupby(by, sort=False, dropna=False)["_y"]
        agg = g.agg(_y_mean="mean", _n="size", _k="sum").reset_index()
        lo, hi = wilson(agg["_k"].to_numpy(), agg["_n"].to_numpy(), level)
        agg["_y_ci_low"], agg["_y_ci_high"] = lo, hi
        return agg
    return aggregate(df, by=by, metrics=["_y"], level=level)


def _band_text(df, agg, yes_no: bool, level: float) -> str:
    """What the band is: the Wilson interval over n runs per point, or the t interval over D draws."""
    if yes_no:
        n_runs = int(agg["_n"].min()), int(agg["_n"].max())
        runs = f"{n_runs[0]}" if n_runs[0] == n_runs[1] else f"{n_runs[0]}-{n_runs[1]}"
        return f"{100 * level:g} % Wilson interval over {runs} runs per point"
    n_draws = int(df["draw"].nunique()) if "draw" in df.columns else 1
    return f"{100 * level:g} % t interval over {n_draws} draws" if n_draws > 1 else "one draw: no band"


@styled
def line(table, x: str, metric: str, *, hue: Optional[str] = None, where: Optional[Sequence[str]] = None,
         level: float = 0.95, scales: Optional[dict] = None, title: Optional[str] = None,
         figsize: Optional[tuple[float, float]] = None, label: Optional[str] = None) -> Figure:
    r"""A metric against one key: the mean and its confidence band, one line per value of ``hue``.

    A numeric metric: each point is a cell of :func:`jaxtvfc.views.table.aggregate`
    (``by=[hue, x]``): per draw the mean over the cell's variants, then the mean over the D draws
    with the interval :math:`\bar m \pm t_{(1+level)/2,\,D-1}\, s/\sqrt D` (no band with one
    draw). A yes/no metric (``recovered``, ``diverged``, ``detected``): the fraction of the cell's
    n runs with the Wilson score interval (:func:`~jaxtvfc.views.figure.wilson`), which stays
    inside [0, 1].

    Args:
        table: the sweep's table.
        x: the key on the x axis (numeric: a numeric axis, log for logspace keys; a list-valued
            key's component ``KEY[i]`` or norm ``|KEY|``; else categories).
        metric: the metric column.
        hue: one line per value of this key.
        where: row filters (:mod:`jaxtvfc.views.rows`).
        level: confidence level of the band.
        scales: key -> axis scale (the spec's; see :func:`jaxtvfc.views.heatmap.heatmap`).
        title: the figure's title (wrapped to the figure's width).
        figsize: (width, height) in inches (default 3.5 x 2.9: one paper column, the legend below).
        label: the y label (default from :data:`~jaxtvfc.views.figure.METRIC_INFO`).

    Returns:
        the Figure (one axis; ``ax.lines`` one per hue value, ``ax.collections`` the bands; the
        legend is a figure legend below the axis).

    Raises:
        SweepError: an unknown key, metric or filter; ``hue == x``.
    """
    from pandas.api.types import is_bool_dtype

    from jaxtvfc.errors import SweepError

    table = _rows.with_columns(table, (x, hue))
    check_columns(table, (("--x", x), ("--hue", hue), ("--metric", metric)))
    if hue == x:
        raise SweepError("--hue", f"must differ from --x ({x!r})")
    df = _rows.select(table, where) if where else table.copy()
    yes_no = is_bool_dtype(df[metric])
    df = df.assign(_y=df[metric].astype(float))
    agg = _points(df, x, hue, yes_no, level)
    xs, xnum = axis_values(df[x])
    xlog = is_log(xs, xnum, (scales or {}).get(x))
    fig, ax = plt.subplots(figsize=figsize or (3.5, 2.9), layout="constrained")
    hues = axis_values(df[hue])[0] if hue else [None]
    pos = {v: (float(v) if xnum else float(i)) for i, v in enumerate(xs)}
    for k, hv in enumerate(hues):
        sub = agg if hue is None else agg[agg[hue] == hv]
        sub = sub.assign(_p=[pos[v] for v in sub[x]]).sort_values("_p")
        color = agent_color(k)
        lab = None if hue is None else f"{hue} = {fmt_value(hv)}"
        ax.plot(sub["_p"], sub["_y_mean"], "o-", color=color, ms=3, label=lab)
        lo, hi = sub["_y_ci_low"].to_numpy(float), sub["_y_ci_high"].to_numpy(float)
        if np.isfinite(lo).any():
            ax.fill_between(sub["_p"], lo, hi, color=color, alpha=0.2, lw=0)
    if xlog:
        ax.set_xscale("log")
    value_ticks(ax, "x", xs, xnum, xlog)
    ax.set_xlabel(key_label(x))
    ax.set_ylabel(label or metric_label(metric))
    if yes_no:
        ax.set_ylim(-0.03, 1.03)
    ax.plot([], [], " ", label=f"band: {_band_text(df, agg, yes_no, level)}")
    handles, labels = ax.get_legend_handles_labels()
    width = fig.get_size_inches()[0]
    fig.legend(handles, labels, loc="outside lower center", ncol=1 if max(map(len, labels)) > 0.09 * width * 72 / 6.5
               else min(2, len(labels)), frameon=False)
    if title:
        fig.suptitle(wrap(title, width, 8.0), fontsize=8)
    return fig


def line_run(out, *, x: str, metric: str, hue: Optional[str] = None, where: Optional[Sequence[str]] = None,
             level: float = 0.95, path=None, figsize: Optional[tuple[float, float]] = None) -> tuple[Figure, list[Path]]:
    """:func:`line` of a run directory (axis scales from its manifest; the title names the run, the
    filters and every key the points average over), saved as PNG + PDF (default
    ``OUT/figures/line_<metric>_<x>[_by_<hue>]``)."""
    from jaxtvfc.views.table import load

    if path is not None:
        figure_stem(path)  # a wrong suffix is refused before any drawing
    table, manifest = load(out)
    scales = {k: a["scale"] for a in (manifest or {}).get("axes", []) for k in a["keys"]}
    name = (manifest or {}).get("name", Path(out).name)
    shown = _rows.select(table, where) if where else table
    averaged = averaged_keys(shown, swept(table, manifest), (x, hue))
    n_draws: int = shown["draw"].nunique()  # pyright: ignore[reportAssignmentType]
    sub = ", ".join(s for s in (over_text(n_draws, averaged, shown), _rows.describe(where)) if s)
    fig = line(table, x, metric, hue=hue, where=where, level=level, scales=scales, figsize=figsize,
               title=f"{name}: {metric} ({sub})")
    if path is None:
        stem = f"line_{slug(metric)}_{slug(x)}" + (f"_by_{slug(hue)}" if hue else "")
        path = Path(out) / "figures" / (stem + option_slug(where=where))
    return fig, save_figure(fig, path)
