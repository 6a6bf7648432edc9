"""Heatmaps of a sweep (host side; ``jaxtvfc heatmap``), drawn in the shipped style (:mod:`jaxtvfc.views.style`).

:func:`heatmap`: a metric over two swept keys, one panel per facet value; each cell is the mean
over its runs; cells where at least half of the runs diverged are hatched; where both axes are
numeric, the boundary between cells that recovered in at least half of their runs and the others
is drawn as a contour (a contour interpolates: not over categories). Numeric keys get numeric axes
with at most six labelled ticks at swept values (log axes for ``logspace`` keys, from the
manifest, or for positive values spaced geometrically), string keys and list-valued keys
categorical ones; a list key's component ``KEY[i]`` or norm ``|KEY|`` is a numeric key
(:func:`jaxtvfc.views.rows.with_columns`). Colour scales: ``shared`` (one bar), ``panel`` (one bar
per panel: each panel's own range) or ``log`` (shared, logarithmic; cells <= 0 grey).
``relative_to=(KEY, VALUE)`` draws the difference to the baseline rows ``KEY = VALUE`` at the same
cell (diverging colours centred on 0); KEY must be the facet or take exactly one other value (the
colour bar names both), and ``log`` is refused with it. The default size fits a two-column paper
(at most 7.2 in wide), the title (wrapped to the figure's width) names every key the cells average
over, and the legend sits below the panels. :func:`heatmap_run` draws one of a run directory.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple, Optional

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Polygon, Rectangle

from jaxtvfc.views import rows as _rows
from jaxtvfc.views.figure import (WIDTH, averaged_keys, axis_values, centres, check_columns, edges, figure_stem,
                                  is_log, key_label, key_unit, metric_label, option_slug, over_text, place_legend,
                                  save_figure, slug, swept, value_ticks)
from jaxtvfc.views.style import fmt_value, styled, wrap

__all__ = ["SCALES", "heatmap", "heatmap_run"]

SCALES = ("shared", "panel", "log")
"""Colour scales of :func:`heatmap`."""


class _Grid(NamedTuple):
    """The cells of a heatmap: axis values (numeric? log?), the facets, and per facet the
    ``(3, len(ys), len(xs))`` means of (metric, diverged, recovered)."""

    xs: list
    xnum: bool
    xlog: bool
    ys: list
    ynum: bool
    ylog: bool
    facets: list
    grids: list


def _baseline(table, relative_to):
    """``(key, value)`` or ``"KEY=VALUE"`` -> (key, the matching rows, the other rows)."""
    from jaxtvfc.errors import SweepError

    if isinstance(relative_to, str):
        if "=" not in relative_to:
            raise SweepError("--relative-to", f"expected KEY=VALUE (e.g. scenario.mode=none), got {relative_to!r}")
        (w,) = _rows.parse_where([relative_to])
    else:
        (w,) = _rows.parse_where([f"{relative_to[0]}={relative_to[1]}"])
    if w.op != "=":
        raise SweepError("--relative-to", f"expected KEY=VALUE, got {w.text!r}")
    try:
        base = _rows.select(table, [w])
    except Exception as err:  # re-raise under this option's name
        raise SweepError("--relative-to", str(err).split(": ", 1)[-1]) from None
    rest = _rows.select(table, [_rows.Where((w.key, "!=", w.value, w.text))]) if len(base) < len(table) else None
    return w, base, rest


def _check_request(x: str, y: str, facet, scale: str, relative_to) -> None:
    """Refuse an unknown scale, repeated keys and a log scale of differences."""
    from jaxtvfc.errors import SweepError

    if scale not in SCALES:
        raise SweepError("--scale", f"unknown colour scale {scale!r}; one of {', '.join(SCALES)}")
    if x == y or facet in (x, y):
        raise SweepError("--y" if x == y else "--facet", f"the axes and the facet need three different keys, got "
                         f"x={x!r}, y={y!r}, facet={facet!r}")
    if relative_to is not None and scale == "log":
        raise SweepError("--scale", "log cannot draw a difference to a baseline (--relative-to): differences take "
                         "both signs; use --scale shared or panel")


def _relative(df, relative_to, x: str, y: str, facet, metric: str):
    """The rows to draw and the baseline's cell means: ``(rows, key, other value, baseline cells)``."""
    from jaxtvfc.errors import SweepError

    w, base, rest = _baseline(df, relative_to)
    rel_key = w.key
    if rel_key in (x, y):
        raise SweepError("--relative-to", f"{rel_key!r} is on an axis; the baseline must be the facet or another key")
    if rest is None:
        raise SweepError("--relative-to", f"every row has {w.text}: nothing to compare with it")
    others = list(dict.fromkeys(rest[rel_key].tolist()))
    if rel_key != facet and len(others) > 1:
        raise SweepError("--relative-to", f"{rel_key} takes {len(others) + 1} values: with --facet {rel_key} "
                         f"each other value gets its own panel, or pick one with --where (a difference to the "
                         f"mean of {len(others)} values would be drawn without saying so)")
    rel_other = others[0] if rel_key != facet else None
    bkeys = [k for k in (facet, y, x) if k is not None and k != rel_key]  # type: ignore[misc]
    base = base.assign(_v=base[metric].astype(float))
    base_cells = base.groupby(bkeys, sort=False)["_v"].mean()
    return rest.copy(), rel_key, rel_other, base_cells


def _cells(df, x: str, y: str, facet, metric: str, scales: dict, rel_key, base_cells) -> _Grid:
    """Each cell's mean of the metric (minus the baseline's), of ``diverged`` and of ``recovered``."""
    df["_v"] = df[metric].astype(float)
    df["_div"] = df["diverged"].astype(float)
    df["_rec"] = df["recovered"].astype(float)
    xs, xnum = axis_values(df[x])
    ys, ynum = axis_values(df[y])
    xlog = is_log(xs, xnum, scales.get(x))
    ylog = is_log(ys, ynum, scales.get(y))
    facets = axis_values(df[facet])[0] if facet else [None]
    keys = [facet, y, x] if facet else [y, x]
    cells = df.groupby(keys, sort=False)[["_v", "_div", "_rec"]].mean()
    grids = []
    for fv in facets:
        Z = np.full((3, len(ys), len(xs)), np.nan)
        for j, yv in enumerate(ys):
            for i, xv in enumerate(xs):
                idx = (fv, yv, xv) if facet else (yv, xv)
                if idx in cells.index:
                    Z[:, j, i] = cells.loc[idx].to_numpy(float)
                    if base_cells is not None:
                        bidx = tuple(v for k, v in zip(keys, idx) if k != rel_key)
                        bidx = bidx[0] if len(bidx) == 1 else bidx
                        Z[0, j, i] = Z[0, j, i] - base_cells.get(bidx, np.nan)
        grids.append(Z)
    return _Grid(xs, xnum, xlog, ys, ynum, ylog, facets, grids)


def _norm_for(values, scale: str, diverging: bool):
    """The colour normalisation of ``values`` (log; symmetric about 0 when ``diverging``)."""
    from matplotlib.colors import LogNorm, Normalize

    finite = values[np.isfinite(values)]
    if scale == "log":
        pos = finite[finite > 0]
        lo, hi = (float(pos.min()), float(pos.max())) if pos.size else (1e-3, 1.0)
        return LogNorm(vmin=lo, vmax=hi if hi > lo else lo * 10)
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    if diverging:
        hi = max(abs(lo), abs(hi))
        lo = -hi
    if hi <= lo:
        hi = lo + 1.0
    return Normalize(vmin=lo, vmax=hi)


def _panel(ax, g: _Grid, Z, norm, cmap, scale: str) -> tuple:
    """Draw one panel's cells, hatches and contour: ``(mesh, hatched?, contour?, cells <= 0 on a log scale?)``."""
    xe, ye = edges(g.xs, g.xnum, g.xlog), edges(g.ys, g.ynum, g.ylog)
    values = np.ma.masked_invalid(Z[0])
    under = False
    if scale == "log":
        under = bool(np.any(np.isfinite(Z[0]) & (Z[0] <= 0)))
        values = np.ma.masked_invalid(np.where(Z[0] <= 0, norm.vmin * 1e-3, Z[0]))
    mesh = ax.pcolormesh(xe, ye, values, norm=norm, cmap=cmap, shading="flat", rasterized=True)
    hatched = contour = False
    for j in range(len(g.ys)):
        for i in range(len(g.xs)):
            if np.isfinite(Z[1, j, i]) and Z[1, j, i] >= 0.5:
                ax.add_patch(Rectangle((xe[i], ye[j]), xe[i + 1] - xe[i], ye[j + 1] - ye[j], fill=False,
                                       hatch="///", edgecolor="0.15", linewidth=0.0))
                hatched = True
    R = Z[2]
    # A contour interpolates between cells: only where both axes are numbers.
    if g.xnum and g.ynum and R.shape[0] >= 2 and R.shape[1] >= 2 and np.nanmin(R) < 0.5 < np.nanmax(R):
        ax.contour(centres(g.xs, g.xnum), centres(g.ys, g.ynum), np.ma.masked_invalid(R), levels=[0.5],
                   colors="white", linewidths=1.4)
        contour = True
    return mesh, hatched, contour, under


def _panel_axes(ax, g: _Grid, x: str, y: str, first: bool, n: int, scale: str) -> None:
    """Labels, scales, limits and ticks of one panel (the y label once unless every panel has its bar)."""
    xe, ye = edges(g.xs, g.xnum, g.xlog), edges(g.ys, g.ynum, g.ylog)
    ax.set_xlabel(key_label(x))
    ax.set_ylabel(key_label(y))
    if not first and scale != "panel":
        ax.yaxis.label.set_visible(False)  # shared y axis: the label is drawn once, on the first panel
    if g.xlog:
        ax.set_xscale("log")
    if g.ylog:
        ax.set_yscale("log")
    ax.set_xlim(xe[0], xe[-1])
    ax.set_ylim(ye[0], ye[-1])
    value_ticks(ax, "x", g.xs, g.xnum, g.xlog, max_ticks=4 if n > 2 else 6)
    value_ticks(ax, "y", g.ys, g.ynum, g.ylog)
    ax.grid(False)


def _legend(axes, hatched: bool, contour: bool, under: bool) -> None:
    """Legend proxies of the hatching, the contour and the grey cells on the last panel, below the panels."""
    handles = []
    if hatched:
        handles.append(Patch(facecolor="none", edgecolor="0.15", hatch="///", label="diverged (>= half of runs)"))
    if contour:
        handles.append(Line2D([], [], color="white", lw=1.4, label="recovered in half of runs"))
    if under:
        handles.append(Patch(facecolor="0.75", label="<= 0 (log scale)"))
    for h in handles:  # legend proxies on the last panel: a caller's ax.legend() keeps them
        if isinstance(h, Patch):  # an empty polygon: no area, not a cell (cells are Rectangles)
            axes[-1].add_patch(Polygon(np.full((1, 2), np.nan), closed=True, facecolor=h.get_facecolor(),
                                       edgecolor=h.get_edgecolor(), hatch=h.get_hatch(), fill=h.get_fill(),
                                       linewidth=0.0, label=h.get_label()))
        else:
            axes[-1].plot([], [], color=h.get_color(), lw=h.get_linewidth(), label=h.get_label())
    if handles:
        place_legend(axes[-1])


@styled
def heatmap(table, x: str, y: str, metric: str = "restoration", *, facet: Optional[str] = None,
            scales: Optional[dict] = None, title: Optional[str] = None, cmap: Optional[str] = None,
            label: Optional[str] = None, scale: str = "shared", relative_to=None,
            where: Optional[Sequence[str]] = None, figsize: Optional[tuple[float, float]] = None) -> Figure:
    """A metric of a sweep over two keys (see the module docstring).

    Args:
        table: the sweep's table (one row per run).
        x, y: swept keys (columns) on the axes.
        metric: the metric column (booleans are drawn as the fraction of runs).
        facet: a key with one panel per value.
        scales: key -> ``"linear" | "log" | "category"`` (the spec's axis scales; a numeric key
            without one gets a log axis when its positive values are spaced geometrically).
        title: the figure's title.
        cmap: colour map (default ``viridis``; ``RdBu_r`` on limits symmetric about 0 for a
            derivative or elasticity column of ``jaxtvfc sensitivity SPEC`` and for ``relative_to``).
        label: the colour bar's label (default from :data:`~jaxtvfc.views.figure.METRIC_INFO`).
        scale: ``shared`` | ``panel`` | ``log`` (:data:`SCALES`).
        relative_to: ``"KEY=VALUE"`` or ``(KEY, VALUE)``: each cell minus the mean of the rows with
            KEY = VALUE at the same x, y (and facet, unless KEY is the facet; the baseline's own
            panel is left out).
        where: row filters (:mod:`jaxtvfc.views.rows`), applied first.
        figsize: (width, height) in inches (default: at most 7.2 in wide).

    Returns:
        the Figure: axes ``fig.axes[:n]`` are the n panels, the rest colour bars (one, or one per
        panel with ``scale="panel"``).

    Raises:
        SweepError: an unknown key, metric, scale or filter.
    """
    from jaxtvfc.sensitivity.sweep_form import is_derivative_column

    scales = scales or {}
    _check_request(x, y, facet, scale, relative_to)
    table = _rows.with_columns(table, (x, y, facet))
    check_columns(table, (("--x", x), ("--y", y), ("--facet", facet), ("--metric", metric)))
    df = _rows.select(table, where) if where else table.copy()
    rel_key = base_cells = rel_other = None
    if relative_to is not None:
        df, rel_key, rel_other, base_cells = _relative(df, relative_to, x, y, facet, metric)
    g = _cells(df, x, y, facet, metric, scales, rel_key, base_cells)
    diverging = is_derivative_column(metric) or relative_to is not None
    if diverging:  # a sign matters: white at 0, red up, blue down
        cmap = cmap or "RdBu_r"
    colormap = plt.get_cmap(cmap or "viridis").copy()
    shared = _norm_for(np.concatenate([z[0].ravel() for z in g.grids]), scale, diverging)
    if scale == "log":
        colormap = colormap.with_extremes(under="0.75")
    n = len(g.facets)
    if figsize is None:
        w = min(WIDTH, 1.75 * n + 1.1 + (0.45 * n if scale == "panel" else 0.0))
        figsize = (max(w, 4.2), 2.9 if n > 1 else 3.4)
    fig, axes = plt.subplots(1, n, figsize=figsize, squeeze=False, layout="constrained")
    axes = list(axes[0])
    text = label or metric_label(metric)
    if relative_to is not None:
        text = f"{text}\n{_rel_label(relative_to, rel_key, rel_other)}"
    meshes = []
    any_hatch = any_contour = any_under = False
    for k, (ax, fv, Z) in enumerate(zip(axes, g.facets, g.grids)):
        norm = _norm_for(Z[0], scale, diverging) if scale == "panel" else shared
        mesh, hatched, contour, under = _panel(ax, g, Z, norm, colormap, scale)
        meshes.append(mesh)
        any_hatch, any_contour, any_under = any_hatch or hatched, any_contour or contour, any_under or under
        _panel_axes(ax, g, x, y, k == 0, n, scale)
        if facet:
            ax.set_title(wrap(f"{facet} = {fmt_value(fv)}", figsize[0] / n, 8.0))
        if scale == "panel":
            cb = fig.colorbar(mesh, ax=ax, shrink=0.95, pad=0.02)
            cb.ax.tick_params(labelsize=6)
            if k == n - 1:
                cb.set_label(text)
    if scale != "panel":
        cbar = fig.colorbar(meshes[-1], ax=axes, shrink=0.95, pad=0.02, extend="min" if any_under else "neither")
        cbar.set_label(text)
    _legend(axes, any_hatch, any_contour, any_under)
    if title:
        fig.suptitle(wrap(title, figsize[0], 9.0))
    return fig


def _rel_text(relative_to) -> str:
    """``KEY = VALUE`` of a baseline (the value as the table compares it)."""
    if isinstance(relative_to, str):
        k, v = relative_to.split("=", 1)
        return f"{k.strip()} = {fmt_value(_rows.parse_where([relative_to])[0].value)}"
    return f"{relative_to[0]} = {fmt_value(relative_to[1])}"


def _rel_label(relative_to, key, other) -> str:
    """``minus KEY = V`` (the facet's panels name the other values), or ``KEY = W minus KEY = V``."""
    if other is None:
        return f"minus {_rel_text(relative_to)}"
    return f"({key} = {fmt_value(other)}) minus ({_rel_text(relative_to)})"


_OBJECTIVE_UNITS = {"restoration_window": "s", "rbar_exp": "1", "soft_min_index": "1", "final_error": "m",
                    "mean_error": "m", "mean_kl": "1"}


def _sensitivity_label(metric: str, objective: str) -> Optional[str]:
    """Colour-bar label of a column of ``jaxtvfc sensitivity SPEC`` (None: not one of its columns)."""
    ju = _OBJECTIVE_UNITS.get(objective, "")
    for prefix, kind in (("dJ/d", "d"), ("elasticity/", "e"), ("p/", "p")):
        if metric.startswith(prefix):
            lab = metric[len(prefix):]
            pu = key_unit(re.sub(r"\[\d+\]$", "", lab))
            if kind == "e":
                return f"elasticity d log J / d log {lab} [1]"
            if kind == "p":
                return f"{lab}" + (f" [{pu}]" if pu else "")
            unit = ju if not pu else (f"{ju}/{pu}" if ju != "1" else f"1/{pu}")
            return f"dJ/d {lab}" + (f" [{unit}]" if unit else "")
    if metric == "J":
        return f"J = {objective}" + (f" [{ju}]" if ju else "")
    return None


def heatmap_run(out, *, x: str, y: str, metric: str = "restoration", facet: Optional[str] = None,
                path=None, scale: str = "shared", relative_to=None, where: Optional[Sequence[str]] = None,
                figsize: Optional[tuple[float, float]] = None) -> tuple[Figure, list[Path]]:
    """:func:`heatmap` of a run directory (axis scales from its manifest; the title names the run,
    the metric, the filters and every key the cells average over), saved as PNG + PDF (default
    ``OUT/figures/heatmap_<metric>_<x>_<y>[_by_<facet>]``)."""
    from jaxtvfc.views.table import load

    if path is not None:
        figure_stem(path)  # a wrong suffix is refused before any drawing
    table, manifest = load(out)
    scales = {k: a["scale"] for a in (manifest or {}).get("axes", []) for k in a["keys"]}
    name = (manifest or {}).get("name", Path(out).name)
    objective = ((manifest or {}).get("sensitivity") or {}).get("objective")
    shown = _rows.select(table, where) if where else table
    rel_key = None
    if relative_to is not None:
        rel_key = (relative_to.split("=", 1)[0].strip() if isinstance(relative_to, str) else relative_to[0])
    averaged = averaged_keys(shown, swept(table, manifest), (x, y, facet, rel_key))
    head = f"{name}: J = {objective}" if objective else f"{name}: {metric}"
    if relative_to is not None:
        head += f" minus {_rel_text(relative_to)}"
    n_draws: int = shown["draw"].nunique()  # pyright: ignore[reportAssignmentType]
    sub = ", ".join(s for s in (over_text(n_draws, averaged, shown), _rows.describe(where)) if s)
    fig = heatmap(table, x, y, metric, facet=facet, scales=scales, title=head + "\n" + f"({sub})",
                  label=_sensitivity_label(metric, objective) if objective else None, scale=scale,
                  relative_to=relative_to, where=where, figsize=figsize)
    if path is None:
        stem = f"heatmap_{slug(metric)}_{slug(x)}_{slug(y)}" + (f"_by_{slug(facet)}" if facet else "")
        path = Path(out) / "figures" / (stem + option_slug(scale=scale if scale != "shared" else None,
                                                           relative_to=relative_to, where=where))
    return fig, save_figure(fig, path)
