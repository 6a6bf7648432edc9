r"""Figures of sweeps and single runs (host side; ``jaxtvfc heatmap``, ``jaxtvfc plot line`` and
``jaxtvfc triangle``), drawn in the shipped style (:mod:`jaxtvfc.analysis.style`).

* :func:`heatmap`: a metric over two swept keys, one panel per facet value; each cell is the mean
  over its runs; cells where at least half of the runs diverged are hatched; where both axes are
  numeric, the boundary between cells that recovered in at least half of their runs and the
  others is drawn as a contour (a contour interpolates: not over categories). Numeric keys get
  numeric axes with at most six labelled ticks at swept values (log axes for ``logspace`` keys,
  from the manifest, or for positive values spaced geometrically), string keys and list-valued
  keys categorical ones; a list key's component ``KEY[i]`` or norm ``|KEY|`` is a numeric key
  (:func:`jaxtvfc.analysis.rows.with_columns`). Colour scales: ``shared`` (one bar), ``panel``
  (one bar per panel: each panel's own range) or ``log`` (shared, logarithmic; cells <= 0 grey).
  ``relative_to=(KEY, VALUE)`` draws the difference to the baseline rows ``KEY = VALUE`` at the
  same cell (diverging colours centred on 0); KEY must be the facet or take exactly one other
  value (the colour bar names both), and ``log`` is refused with it. The default size fits a
  two-column paper (at most 7.2 in wide), the title (wrapped to the figure's width) names every
  key the cells average over, and the legend sits below the panels.
* :func:`line`: a metric against one key, one line per value of a second key (``hue``): the mean
  over draws and its t confidence band (:func:`jaxtvfc.analysis.sweep_tables.aggregate`: per draw
  the cell's mean, then mean +- t s/sqrt(D)); a yes/no metric as the fraction of runs with the
  Wilson score interval (:func:`wilson`); the legend below the axis.
* :func:`triangle`: Bruneau's resilience triangle of one scenario: the performance index over
  time with the attack windows and the attack-free twin; the light loss area is exactly the
  reported :math:`R_s = \int_{t_a}^{t_r}(1 - I)\,dt` (``eq:def:RS``): per draw the loss
  :math:`1 - I` on the steps the metric integrates (from :math:`t_a` to the last step below the
  twin's index minus ``recover_eps``, ``jaxtvfc.metrics``), averaged over draws and drawn as steps
  ``[t_k, t_k + dt)`` from 1 down, so its area is the mean of the draws' :math:`R_s` (recorded
  every step) and it ends at :math:`t_r = t_{last} + dt`, the drawn line; the dark area inside it
  is the attack-attributable part :math:`\int (I_{ref} - I)\,dt` on the same steps (what the
  attack cost beyond the attack-free run's own shortfall). With ``seeds=K`` both end at the
  latest draw's :math:`t_r`, which the line marks.

Values print to 4 significant digits (:func:`jaxtvfc.analysis.style.fmt_value`) in ticks, legends
and titles.

Every function returns the :class:`matplotlib.figure.Figure` (tests read the axes back);
:func:`save_figure` writes PNG and PDF deterministically (:func:`jaxtvfc.io.save_figure`).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Optional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Patch, Polygon, Rectangle  # noqa: E402

from jaxtvfc.analysis import rows as _rows  # noqa: E402
from jaxtvfc.analysis.style import agent_color, fmt_value, styled, wrap  # noqa: E402

__all__ = ["METRIC_INFO", "SCALES", "close", "heatmap", "heatmap_run", "key_unit", "line", "line_run",
           "place_legend", "save_figure", "triangle"]

METRIC_INFO = {
    "restoration": ("restoration $R_s$", "s"),
    "restoration_window": ("loss over the window", "s"),
    "modified_restoration": (r"modified restoration $\bar R_s^{exp}$", "1"),
    "time_to_recover": ("time to recover $t_r - t_a$", "s"),
    "min_index": ("minimum index", "1"),
    "false_alarm_rate": ("false-alarm rate", "per agent-step"),
    "detection_delay": ("detection delay", "s"),
    "recovered": ("recovered", "fraction of runs"),
    "diverged": ("diverged", "fraction of runs"),
    "detected": ("detected", "fraction of runs"),
}
"""Metric -> (label, unit) for axes and colour bars (``1``: dimensionless)."""

SCALES = ("shared", "panel", "log")
"""Colour scales of :func:`heatmap`."""

DPI = 200
WIDTH = 7.2  # a two-column paper's full width [in]


def key_unit(key: str) -> str:
    """The unit of a scenario key from its declaration (``attack[0].bias`` -> ``m``; ``""`` if none)."""
    from jaxtvfc.config import Config
    from jaxtvfc.params import DECLS

    key = re.sub(r"^\|(.+)\|$", r"\1", key)  # the norm of a list key has the key's unit
    key = re.sub(r"(?<=[a-z_])\[\d+\]$", "", key)  # and so has a component: attack[0].bias[0]
    norm = re.sub(r"^attack\[\d+\]", "attack[]", key)
    for d in list(DECLS.values()) + list(Config.decls().values()):
        if d.key == norm:
            return d.unit
    return ""


def _label(key: str) -> str:
    u = key_unit(key)
    return f"{key} [{u}]" if u else key


def _metric_label(metric: str) -> str:
    base = re.sub(r"\[\d+\]$", "", metric)
    label, unit = METRIC_INFO.get(base, (metric, ""))
    if base != metric:
        label = f"{label} of agent {metric[len(base) + 1:-1]}"
    return f"{label} [{unit}]" if unit else label


def close(fig: Figure) -> None:
    """Release a figure."""
    plt.close(fig)


def figure_stem(path, field: str = "--out") -> Path:
    """The stem of a figure path: ``x.png``, ``x.pdf`` and ``x`` -> ``x``.

    Raises:
        SweepError: (field ``--out``) another image suffix (``x.jpg``): PNG + PDF are written.
    """
    from jaxtvfc.errors import SweepError

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in (".png", ".pdf"):
        return p.with_suffix("")
    from matplotlib.backend_bases import FigureCanvasBase

    if suffix.lstrip(".") in FigureCanvasBase.get_supported_filetypes() or suffix in (".jpg", ".jpeg", ".gif", ".bmp",
                                                                                  ".webp"):
        raise SweepError(field, f"{str(path)!r}: figures are written as PNG + PDF; give a .png or .pdf path or a "
                         f"stem without a suffix, not {p.suffix!r}")
    return p


def save_figure(fig: Figure, path) -> list[Path]:
    """Write ``fig`` as PNG and PDF next to each other (``path`` with or without a suffix, see
    :func:`figure_stem`), through :func:`jaxtvfc.io.save_figure` (deterministic bytes, atomic
    writes), fitted to the style's width (:func:`jaxtvfc.analysis.style.fit_width`) and with its
    title in the PNG (:func:`jaxtvfc.analysis.style.tag_png`: the report page's caption)."""
    from jaxtvfc.analysis.style import fig_title, fit_width, tag_png, tidy
    from jaxtvfc.io import save_figure as _save

    stem = figure_stem(path)
    stem.parent.mkdir(parents=True, exist_ok=True)
    fit_width(fig)
    tidy(fig)
    written = []
    for ext in (".png", ".pdf"):
        target = stem.with_name(stem.name + ext)
        _save(fig, target, dpi=DPI)
        written.append(target)
    tag_png(written[0], fig_title(fig))
    return written


def parse_figsize(text: Optional[str]) -> Optional[tuple[float, float]]:
    """``"7.2,3"`` -> (7.2, 3.0) inches (None passes through).

    Raises:
        SweepError: (field ``--figsize``) not two positive numbers.
    """
    from jaxtvfc.errors import SweepError

    if text is None:
        return None
    try:
        w, h = (float(v) for v in str(text).replace("x", ",").split(","))
    except ValueError:
        raise SweepError("--figsize", f"expected WIDTH,HEIGHT in inches (e.g. 7.2,3), got {text!r}") from None
    if not (0 < w <= 50 and 0 < h <= 50):
        raise SweepError("--figsize", f"width and height must be in (0, 50] inches, got {text!r}")
    return w, h


# --- axes of swept keys -------------------------------------------------------------------------


def _axis_values(col) -> tuple[list, bool]:
    """Distinct values of a key (sorted if numeric, else in order of appearance), numeric?"""
    vals = list(dict.fromkeys(col.tolist()))
    numeric = all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
                  for v in vals)
    return (sorted(vals) if numeric else vals), numeric


def _is_log(vals: list, numeric: bool, scale: Optional[str]) -> bool:
    """A log axis: the spec says ``log``, or (no scale known) positive values spaced geometrically."""
    if not numeric:
        return False
    if scale is not None:
        return scale == "log"
    v = np.asarray(vals, float)
    if len(v) < 3 or np.any(v <= 0):
        return False
    r = v[1:] / v[:-1]
    d = np.diff(v)
    geometric = np.allclose(r, r[0], rtol=1e-3)
    linear = np.allclose(d, d[0], rtol=1e-3)
    return bool(geometric and not linear)


def _edges(vals: list, numeric: bool, log: bool) -> np.ndarray:
    """Cell edges: midpoints (geometric on log axes), positions +- 1/2 for categories."""
    if not numeric:
        return np.arange(len(vals) + 1) - 0.5
    v = np.asarray(vals, float)
    f, finv = (np.log10, lambda a: 10 ** a) if log else (lambda a: a, lambda a: a)
    lv = f(v)
    if len(v) == 1:
        half = 0.5 if log else max(abs(v[0]) * 0.1, 0.5)
        return finv(np.array([lv[0] - half, lv[0] + half]))
    mid = (lv[1:] + lv[:-1]) / 2
    return finv(np.concatenate([[lv[0] - (lv[1] - lv[0]) / 2], mid, [lv[-1] + (lv[-1] - lv[-2]) / 2]]))


def _fmt(v) -> str:
    return fmt_value(v)


def _value_ticks(ax, axis: str, vals: list, numeric: bool, log: bool, max_ticks: int = 6) -> None:
    """Ticks at swept values: at most ``max_ticks`` labelled (evenly thinned), 4 significant digits."""
    from matplotlib.ticker import FixedLocator, NullLocator

    a = ax.xaxis if axis == "x" else ax.yaxis
    if not numeric:
        pos = np.arange(len(vals))
        labels = [fmt_value(v) for v in vals]
        step = max(1, int(np.ceil(len(vals) / max_ticks)))
        a.set_major_locator(FixedLocator(pos[::step]))
        a.set_ticklabels(labels[::step])
        if axis == "x" and max(len(s) for s in labels) * min(len(vals), max_ticks) > 24:
            plt.setp(a.get_ticklabels(), rotation=30, ha="right")
        return
    step = max(1, int(np.ceil(len(vals) / max_ticks)))
    shown = list(vals[::step])
    a.set_major_locator(FixedLocator(shown))
    a.set_ticklabels([_fmt(v) for v in shown])
    a.set_minor_locator(NullLocator())


def _centres(vals: list, numeric: bool) -> np.ndarray:
    return np.asarray(vals, float) if numeric else np.arange(len(vals), dtype=float)


def averaged_keys(table, keys: Sequence[str], shown: Sequence[Optional[str]]) -> list[str]:
    """The keys of ``keys`` not in ``shown`` that take more than one value in ``table``: the cells
    of a figure average over them."""
    bases = set()
    for k in shown:
        if k is not None:
            bases.add(k)
            bases.add(re.sub(r"^\|(.+)\|$", r"\1", re.sub(r"^(.+)\[\d+\]$", r"\1", k)))
    return [k for k in keys if k not in bases and k in table.columns and table[k].nunique(dropna=False) > 1]


def _over_text(n_draws: int, averaged: Sequence[str], table) -> str:
    parts = [f"{n_draws} draw(s)"] + [f"{k} ({table[k].nunique()} values)" for k in averaged]
    return "mean over " + (", ".join(parts[:-1]) + " and " + parts[-1] if len(parts) > 1 else parts[0])


# --- heatmaps ------------------------------------------------------------------------------------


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
        label: the colour bar's label (default from :data:`METRIC_INFO`).
        scale: ``shared`` | ``panel`` | ``log`` (:data:`SCALES`).
        relative_to: ``"KEY=VALUE"`` or ``(KEY, VALUE)``: each cell minus the mean of the rows with
            KEY = VALUE at the same x, y (and facet, unless KEY is the facet; the baseline's own
            panel is left out).
        where: row filters (:mod:`jaxtvfc.analysis.rows`), applied first.
        figsize: (width, height) in inches (default: at most 7.2 in wide).

    Returns:
        the Figure: axes ``fig.axes[:n]`` are the n panels, the rest colour bars (one, or one per
        panel with ``scale="panel"``).

    Raises:
        SweepError: an unknown key, metric, scale or filter.
    """
    from matplotlib.colors import LogNorm, Normalize

    from jaxtvfc.errors import SweepError
    from jaxtvfc.sensitivity.sweep_form import is_derivative_column

    scales = scales or {}
    if scale not in SCALES:
        raise SweepError("--scale", f"unknown colour scale {scale!r}; one of {', '.join(SCALES)}")
    if x == y or facet in (x, y):
        raise SweepError("--y" if x == y else "--facet", f"the axes and the facet need three different keys, got "
                         f"x={x!r}, y={y!r}, facet={facet!r}")
    if relative_to is not None and scale == "log":
        raise SweepError("--scale", "log cannot draw a difference to a baseline (--relative-to): differences take "
                         "both signs; use --scale shared or panel")
    table = _rows.with_columns(table, (x, y, facet))
    _check_columns(table, (("--x", x), ("--y", y), ("--facet", facet), ("--metric", metric)))
    df = _rows.select(table, where) if where else table.copy()
    rel_key = None
    base_cells = None
    rel_other = None
    if relative_to is not None:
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
        if rel_key != facet:
            rel_other = others[0]
        bkeys = [k for k in (facet, y, x) if k is not None and k != rel_key]  # type: ignore[misc]
        base = base.assign(_v=base[metric].astype(float))
        base_cells = base.groupby(bkeys, sort=False)["_v"].mean()
        df = rest.copy()
    df["_v"] = df[metric].astype(float)
    df["_div"] = df["diverged"].astype(float)
    df["_rec"] = df["recovered"].astype(float)
    xs, xnum = _axis_values(df[x])
    ys, ynum = _axis_values(df[y])
    xlog = _is_log(xs, xnum, scales.get(x))
    ylog = _is_log(ys, ynum, scales.get(y))
    facets = _axis_values(df[facet])[0] if facet else [None]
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
    diverging = is_derivative_column(metric) or relative_to is not None
    if diverging:  # a sign matters: white at 0, red up, blue down
        cmap = cmap or "RdBu_r"
    cmap = plt.get_cmap(cmap or "viridis").copy()

    def norm_for(values):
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

    shared = norm_for(np.concatenate([g[0].ravel() for g in grids]))
    if scale == "log":
        cmap = cmap.with_extremes(under="0.75")
    n = len(facets)
    if figsize is None:
        w = min(WIDTH, 1.75 * n + 1.1 + (0.45 * n if scale == "panel" else 0.0))
        figsize = (max(w, 4.2), 2.9 if n > 1 else 3.4)
    fig, axes = plt.subplots(1, n, figsize=figsize, squeeze=False, layout="constrained")
    axes = list(axes[0])
    xe, ye = _edges(xs, xnum, xlog), _edges(ys, ynum, ylog)
    xc, yc = _centres(xs, xnum), _centres(ys, ynum)
    meshes = []
    any_hatch = any_contour = any_under = False
    for k, (ax, fv, Z) in enumerate(zip(axes, facets, grids)):
        norm = norm_for(Z[0]) if scale == "panel" else shared
        values = np.ma.masked_invalid(Z[0])
        if scale == "log":
            any_under = any_under or bool(np.any(np.isfinite(Z[0]) & (Z[0] <= 0)))
            values = np.ma.masked_invalid(np.where(Z[0] <= 0, norm.vmin * 1e-3, Z[0]))
        mesh = ax.pcolormesh(xe, ye, values, norm=norm, cmap=cmap, shading="flat", rasterized=True)
        meshes.append(mesh)
        for j in range(len(ys)):
            for i in range(len(xs)):
                if np.isfinite(Z[1, j, i]) and Z[1, j, i] >= 0.5:
                    ax.add_patch(Rectangle((xe[i], ye[j]), xe[i + 1] - xe[i], ye[j + 1] - ye[j], fill=False,
                                           hatch="///", edgecolor="0.15", linewidth=0.0))
                    any_hatch = True
        R = Z[2]
        # A contour interpolates between cells: only where both axes are numbers.
        if xnum and ynum and R.shape[0] >= 2 and R.shape[1] >= 2 and np.nanmin(R) < 0.5 < np.nanmax(R):
            ax.contour(xc, yc, np.ma.masked_invalid(R), levels=[0.5], colors="white", linewidths=1.4)
            any_contour = True
        ax.set_xlabel(_label(x))
        ax.set_ylabel(_label(y))
        if k > 0 and scale != "panel":
            ax.yaxis.label.set_visible(False)  # shared y axis: the label is drawn once, on the first panel
        if xlog:
            ax.set_xscale("log")
        if ylog:
            ax.set_yscale("log")
        ax.set_xlim(xe[0], xe[-1])
        ax.set_ylim(ye[0], ye[-1])
        _value_ticks(ax, "x", xs, xnum, xlog, max_ticks=4 if n > 2 else 6)
        _value_ticks(ax, "y", ys, ynum, ylog)
        ax.grid(False)
        if facet:
            ax.set_title(wrap(f"{facet} = {fmt_value(fv)}", figsize[0] / n, 8.0))
        if scale == "panel":
            cb = fig.colorbar(mesh, ax=ax, shrink=0.95, pad=0.02)
            cb.ax.tick_params(labelsize=6)
            if k == n - 1:
                cb.set_label(label or _metric_label(metric) if relative_to is None else
                             f"{label or _metric_label(metric)}\n{_rel_label(relative_to, rel_key, rel_other)}")
    if scale != "panel":
        cbar = fig.colorbar(meshes[-1], ax=axes, shrink=0.95, pad=0.02,
                            extend="min" if any_under else "neither")
        text = label or _metric_label(metric)
        cbar.set_label(text if relative_to is None else f"{text}\n{_rel_label(relative_to, rel_key, rel_other)}")
    handles = []
    if any_hatch:
        handles.append(Patch(facecolor="none", edgecolor="0.15", hatch="///", label="diverged (>= half of runs)"))
    if any_contour:
        handles.append(plt.Line2D([], [], color="white", lw=1.4, label="recovered in half of runs"))
    if any_under:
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
    if title:
        fig.suptitle(wrap(title, figsize[0], 9.0))
    return fig


def _check_columns(table, pairs) -> None:
    from jaxtvfc.errors import SweepError

    for opt, k in pairs:
        if k is not None and k not in table.columns:
            derived = _rows.derived_columns(table)
            raise SweepError(opt, f"{k!r} is not a column of the table; columns: {', '.join(map(str, table.columns))}"
                             + (f"; list-valued keys as numbers: {', '.join(derived)}" if derived else ""))


def place_legend(ax):
    """The legend of a heatmap (every labelled mark of ``ax``) as a figure legend below the panels
    (never over a cell), on a grey frame so that the white contour and the hatching both show;
    call it again after adding a labelled line (e.g. a theoretical boundary) to include it (the
    previous one is replaced)."""
    fig = ax.figure
    for old in list(fig.legends):
        if getattr(old, "_jaxtvfc_heatmap", False):
            old.remove()
    handles, labels = ax.get_legend_handles_labels()
    ncol = max(1, min(len(handles), int(fig.get_size_inches()[0] // 2.0)))
    leg = fig.legend(handles, labels, loc="outside lower center", ncol=ncol, framealpha=1.0)
    leg.get_frame().set_facecolor("0.6")
    leg._jaxtvfc_heatmap = True  # type: ignore[attr-defined]
    return leg


def _rel_text(relative_to) -> str:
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


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")


def _swept(table, manifest) -> list[str]:
    from jaxtvfc.analysis.sweep_tables import swept_keys

    return swept_keys(table, manifest)


def heatmap_run(out, *, x: str, y: str, metric: str = "restoration", facet: Optional[str] = None,
                path=None, scale: str = "shared", relative_to=None, where: Optional[Sequence[str]] = None,
                figsize: Optional[tuple[float, float]] = None) -> tuple[Figure, list[Path]]:
    """:func:`heatmap` of a run directory (axis scales from its manifest; the title names the run,
    the metric, the filters and every key the cells average over), saved as PNG + PDF (default
    ``OUT/figures/heatmap_<metric>_<x>_<y>[_by_<facet>]``)."""
    from jaxtvfc.analysis.sweep_tables import load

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
    averaged = averaged_keys(shown, _swept(table, manifest), (x, y, facet, rel_key))
    head = f"{name}: J = {objective}" if objective else f"{name}: {metric}"
    if relative_to is not None:
        head += f" minus {_rel_text(relative_to)}"
    sub = ", ".join(s for s in (_over_text(shown["draw"].nunique(), averaged, shown), _rows.describe(where)) if s)
    fig = heatmap(table, x, y, metric, facet=facet, scales=scales, title=head + "\n" + f"({sub})",
                  label=_sensitivity_label(metric, objective) if objective else None, scale=scale,
                  relative_to=relative_to, where=where, figsize=figsize)
    if path is None:
        stem = f"heatmap_{_slug(metric)}_{_slug(x)}_{_slug(y)}" + (f"_by_{_slug(facet)}" if facet else "")
        path = Path(out) / "figures" / (stem + _option_slug(scale=scale if scale != "shared" else None,
                                                            relative_to=relative_to, where=where))
    return fig, save_figure(fig, path)


def _option_slug(scale=None, relative_to=None, where=None) -> str:
    """The part of a default figure name that encodes its options (so that a figure drawn with
    other options never overwrites it): ``_log``, ``_minus_KEY_VALUE``, ``_where_...``."""
    parts = []
    if scale:
        parts.append(_slug(scale))
    if relative_to is not None:
        text = relative_to if isinstance(relative_to, str) else f"{relative_to[0]}={relative_to[1]}"
        parts.append("minus_" + _slug(text.replace("=", "_")))
    for w in where or ():
        text = w if isinstance(w, str) else w.text
        for op, name in (("!=", "_ne_"), ("<=", "_le_"), (">=", "_ge_"), ("==", "_eq_"), ("=", "_eq_"),
                         ("<", "_lt_"), (">", "_gt_")):
            text = text.replace(op, name)
        parts.append("where_" + _slug(text))
    return "".join("_" + p for p in parts)


# --- line plots ----------------------------------------------------------------------------------


@styled
def line(table, x: str, metric: str, *, hue: Optional[str] = None, where: Optional[Sequence[str]] = None,
         level: float = 0.95, scales: Optional[dict] = None, title: Optional[str] = None,
         figsize: Optional[tuple[float, float]] = None, label: Optional[str] = None) -> Figure:
    r"""A metric against one key: the mean and its confidence band, one line per value of ``hue``.

    A numeric metric: each point is a cell of :func:`jaxtvfc.analysis.sweep_tables.aggregate`
    (``by=[hue, x]``): per draw the mean over the cell's variants, then the mean over the D draws
    with the interval :math:`\bar m \pm t_{(1+level)/2,\,D-1}\, s/\sqrt D` (no band with one
    draw). A yes/no metric (``recovered``, ``diverged``, ``detected``): the fraction of the cell's
    n runs with the Wilson score interval (:func:`wilson`), which stays inside [0, 1].

    Args:
        table: the sweep's table.
        x: the key on the x axis (numeric: a numeric axis, log for logspace keys; a list-valued
            key's component ``KEY[i]`` or norm ``|KEY|``; else categories).
        metric: the metric column.
        hue: one line per value of this key.
        where: row filters (:mod:`jaxtvfc.analysis.rows`).
        level: confidence level of the band.
        scales: key -> axis scale (the spec's; see :func:`heatmap`).
        title: the figure's title (wrapped to the figure's width).
        figsize: (width, height) in inches (default 3.5 x 2.9: one paper column, the legend below).
        label: the y label (default from :data:`METRIC_INFO`).

    Returns:
        the Figure (one axis; ``ax.lines`` one per hue value, ``ax.collections`` the bands; the
        legend is a figure legend below the axis).

    Raises:
        SweepError: an unknown key, metric or filter; ``hue == x``.
    """
    from pandas.api.types import is_bool_dtype

    from jaxtvfc.analysis.sweep_tables import aggregate
    from jaxtvfc.errors import SweepError

    table = _rows.with_columns(table, (x, hue))
    _check_columns(table, (("--x", x), ("--hue", hue), ("--metric", metric)))
    if hue == x:
        raise SweepError("--hue", f"must differ from --x ({x!r})")
    df = _rows.select(table, where) if where else table.copy()
    yes_no = is_bool_dtype(df[metric])
    df = df.assign(_y=df[metric].astype(float))
    by = [hue, x] if hue else [x]
    if yes_no:
        g = df.groupby(by, sort=False, dropna=False)["_y"]
        agg = g.agg(_y_mean="mean", _n="size", _k="sum").reset_index()
        lo, hi = wilson(agg["_k"].to_numpy(), agg["_n"].to_numpy(), level)
        agg["_y_ci_low"], agg["_y_ci_high"] = lo, hi
    else:
        agg = aggregate(df, by=by, metrics=["_y"], level=level)
    xs, xnum = _axis_values(df[x])
    xlog = _is_log(xs, xnum, (scales or {}).get(x))
    fig, ax = plt.subplots(figsize=figsize or (3.5, 2.9), layout="constrained")
    hues = _axis_values(df[hue])[0] if hue else [None]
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
    _value_ticks(ax, "x", xs, xnum, xlog)
    ax.set_xlabel(_label(x))
    ax.set_ylabel(label or _metric_label(metric))
    if yes_no:
        ax.set_ylim(-0.03, 1.03)
        n_runs = int(agg["_n"].min()), int(agg["_n"].max())
        runs = f"{n_runs[0]}" if n_runs[0] == n_runs[1] else f"{n_runs[0]}-{n_runs[1]}"
        band_text = f"{100 * level:g} % Wilson interval over {runs} runs per point"
    else:
        n_draws = int(df["draw"].nunique()) if "draw" in df.columns else 1
        band_text = f"{100 * level:g} % t interval over {n_draws} draws" if n_draws > 1 else "one draw: no band"
    ax.plot([], [], " ", label=f"band: {band_text}")
    handles, labels = ax.get_legend_handles_labels()
    width = fig.get_size_inches()[0]
    fig.legend(handles, labels, loc="outside lower center", ncol=1 if max(map(len, labels)) > 0.09 * width * 72 / 6.5
               else min(2, len(labels)), frameon=False)
    if title:
        fig.suptitle(wrap(title, width, 8.0), fontsize=8)
    return fig


def wilson(k, n, level: float = 0.95):
    r"""The Wilson score interval of a proportion k/n (arrays), the scipy implementation
    (:meth:`scipy.stats.binomtest(...).proportion_ci(method="wilson")`)."""
    from scipy.stats import binomtest

    k, n = np.asarray(k, int), np.asarray(n, int)
    lo, hi = np.full(k.shape, np.nan), np.full(k.shape, np.nan)
    for i, (kk, nn) in enumerate(zip(k.ravel(), n.ravel())):
        if nn > 0:
            ci = binomtest(int(kk), int(nn)).proportion_ci(confidence_level=level, method="wilson")
            lo.flat[i], hi.flat[i] = ci.low, ci.high
    return lo, hi


def line_run(out, *, x: str, metric: str, hue: Optional[str] = None, where: Optional[Sequence[str]] = None,
             level: float = 0.95, path=None, figsize: Optional[tuple[float, float]] = None) -> tuple[Figure, list[Path]]:
    """:func:`line` of a run directory (axis scales from its manifest; the title names the run, the
    filters and every key the points average over), saved as PNG + PDF (default
    ``OUT/figures/line_<metric>_<x>[_by_<hue>]``)."""
    from jaxtvfc.analysis.sweep_tables import load

    if path is not None:
        figure_stem(path)  # a wrong suffix is refused before any drawing
    table, manifest = load(out)
    scales = {k: a["scale"] for a in (manifest or {}).get("axes", []) for k in a["keys"]}
    name = (manifest or {}).get("name", Path(out).name)
    shown = _rows.select(table, where) if where else table
    averaged = averaged_keys(shown, _swept(table, manifest), (x, hue))
    sub = ", ".join(s for s in (_over_text(shown["draw"].nunique(), averaged, shown), _rows.describe(where)) if s)
    fig = line(table, x, metric, hue=hue, where=where, level=level, scales=scales, figsize=figsize,
               title=f"{name}: {metric} ({sub})")
    if path is None:
        stem = f"line_{_slug(metric)}_{_slug(x)}" + (f"_by_{_slug(hue)}" if hue else "")
        path = Path(out) / "figures" / (stem + _option_slug(where=where))
    return fig, save_figure(fig, path)


# --- the resilience triangle ----------------------------------------------------------------------


def loss_profile(traj: dict, summ: dict, recover_eps: float, dt: float):
    """Per-draw loss on the steps ``restoration`` integrates, and the mean over draws.

    The metric (``jaxtvfc.metrics``) adds ``(1 - I_k) dt`` for every step ``k`` with
    ``t_k >= t_a`` up to the last step with ``I_k < I_ref,k - recover_eps``; with a trajectory
    recorded every step, ``loss.sum(axis=1) * dt`` is each draw's ``restoration``.

    Returns:
        ``(loss (K, T), mean loss (T,))``.
    """
    t = traj["time"][0]
    index, ref = traj["index"], traj["index_ref"]
    t_a = np.asarray(summ["attack_onset"], float)[:, None]
    after = t[None, :] >= t_a - 1e-9 * max(dt, 1.0)
    unrec = after & (index < ref - recover_eps)
    last = np.where(unrec.any(axis=1), unrec.shape[1] - 1 - np.argmax(unrec[:, ::-1], axis=1), -1)
    upto = np.arange(index.shape[1])[None, :] <= last[:, None]
    loss = np.where(after & upto, 1.0 - index, 0.0)
    return loss, loss.mean(axis=0)


@styled
def triangle(scenario, *, seeds: Optional[int] = None, seed: Optional[int] = None,
             record_every: Optional[int] = None, figsize: Optional[tuple[float, float]] = None) -> Figure:
    r"""The resilience triangle of one scenario (see the module docstring).

    Args:
        scenario: a :class:`~jaxtvfc.scenario.Scenario`.
        seeds: None: one run with key ``jr.key(seed)`` (as ``jaxtvfc run``); K: K draws with keys
            ``draw_key(jr.key(seed), d)`` (:func:`jaxtvfc.noise.draw_key`, a sweep's draws), drawn as the mean and a 5-95 % band.
        seed: noise seed (default the scenario's).
        record_every: trajectory decimation (default 1: every step, so that the drawn area is
            the reported :math:`R_s`; coarser records draw it to within one record's width).
        figsize: (width, height) in inches (default 4.8 x 3.4, the legend below the axis).

    Returns:
        the Figure (one axis).
    """
    import jax
    import jax.random as jr

    import jaxtvfc
    from jaxtvfc import engine
    from jaxtvfc.noise import draw_key

    cfg, p = scenario.config, scenario.params
    seed = scenario.seed if seed is None else int(seed)
    every = int(record_every or 1)
    if seeds is None:
        res = jax.device_get(jaxtvfc.simulate(scenario, jr.key(seed), record_every=every))
        traj = {k: np.asarray(v)[None] for k, v in res.trajectory._asdict().items()}
        summ = {k: np.asarray(v)[None] for k, v in res.summary._asdict().items()}
    else:
        keys = draw_key(jr.key(seed), np.arange(int(seeds)))  # a sweep's draws d = 0..K-1
        res = engine.run_batch(cfg, engine.broadcast_params(p, int(seeds)), keys, record_every=every)
        traj = {k: np.asarray(v) for k, v in res.trajectory._asdict().items()}
        summ = {k: np.asarray(v) for k, v in res.summary._asdict().items()}
    t = traj["time"][0]
    index, ref = traj["index"], traj["index_ref"]
    K = index.shape[0]
    mean, ref_mean = index.mean(0), ref.mean(0)
    t_a = float(np.mean(summ["attack_onset"]))
    t_r = t_a + float(np.mean(summ["time_to_recover"]))
    R_s = float(np.mean(summ["restoration"]))
    recovered = float(np.mean(summ["recovered"]))

    per_loss, loss = loss_profile(traj, summ, float(p.recover_eps), cfg.dt * every)
    gap = np.where(per_loss > 0, ref - index, 0.0) if K == 1 else np.where(per_loss != 0, ref - index, 0.0)
    # The steps the metric integrates (t_a <= t_k <= t_last), drawn as rectangles [t_k, t_k + dt):
    # the area is exactly the sum, from t_a to t_r = t_last + dt (jaxtvfc.metrics), the drawn line.
    on = (per_loss != 0).any(axis=0) | (loss > 0)
    attributable = float(np.mean(gap.sum(axis=1))) * cfg.dt * every
    if K > 1:  # every draw has its own t_r: the areas end at the latest one, and so does its line
        t_r_line = t_a + float(np.max(summ["time_to_recover"]))
    else:
        t_r_line = t_r

    fig, ax = plt.subplots(figsize=figsize or (4.8, 3.6), layout="constrained")
    for i in np.nonzero(np.asarray(p.attack_on) > 0)[0]:
        t0, t1 = float(max(p.attack_t_start[i], t[0])), float(min(p.attack_t_end[i], cfg.duration))
        if t1 > t0:
            ax.axvspan(t0, t1, color=agent_color(int(i)), alpha=0.1, lw=0, label=f"attack on {i + 1}")
    if K > 1:
        lo, hi = np.percentile(index, [5, 95], axis=0)
        ax.fill_between(t, lo, hi, color="C0", alpha=0.25, lw=0, label=f"5-95 % band over {K} draws")
    ax.plot(t, mean, color="C0", lw=1.1, label="index $I$" + (f" (mean of {K} draws)" if K > 1 else ""))
    ax.plot(t, ref_mean, color="0.35", lw=0.8, ls="--", label="attack-free twin $I_{ref}$")
    ax.axhline(1.0, color="0.5", lw=0.5)  # R_s integrates 1 - I (eq:def:RS): the area hangs from I = 1
    dt_rec = cfg.dt * every
    if on.any():
        idx = np.nonzero(on)[0]
        ks = np.arange(idx[0], idx[-1] + 1)
        te = np.append(t[ks], t[ks[-1]] + dt_rec)  # rectangle k spans [t_k, t_k + dt)
        top = 1.0 - np.append(loss[ks], loss[ks[-1]])
        ax.fill_between(te, top, 1.0, step="post", color="C3", alpha=0.25, lw=0,
                        label=f"loss area $R_s$ = {R_s:.3g} s" + (" (mean of draws)" if K > 1 else ""))
        low = np.append(mean[ks], mean[ks[-1]])
        high = np.append(ref_mean[ks], ref_mean[ks[-1]])
        ax.fill_between(te, low, np.maximum(high, low), step="post", color="C3", alpha=0.6, lw=0,
                        label=r"attack-attributable $\int (I_{ref} - I)\,dt$" + f" = {attributable:.3g} s")
    after = t >= t_a
    k = int(np.argmin(np.where(after, mean, np.inf))) if after.any() else int(np.argmin(mean))
    ax.plot([t[k]], [mean[k]], "v", color="C3", ms=5, zorder=5, label=f"min $I$ = {mean[k]:.3g} at {t[k]:.3g} s")
    ax.axvline(t_a, color="k", lw=0.8, ls=":")
    ax.axvline(t_r_line, color="k", lw=0.8, ls="-.")
    ymin = float(min(np.min(index), np.min(1.0 - loss)))
    span = 1.0 - ymin + 0.02
    ax.set_xlim(float(t[0]), float(t[-1]))
    ax.set_ylim(max(-0.02, ymin - 0.08 * span), 1.0 + 0.16 * span)
    inside = ("data", "axes fraction")
    close_lines = abs(t_r_line - t_a) < 0.08 * (t[-1] - t[0])
    ax.annotate("$t_a$", (t_a, 0.985), xycoords=inside, xytext=(-2, 0), textcoords="offset points",
                ha="right", va="top", fontsize=7)
    right = t_r_line < t[0] + 0.8 * (t[-1] - t[0])
    tr_text = "$t_r$" + (f" (latest of {K} draws)" if K > 1 else "") + ("" if recovered >= 0.5 else " (not recovered)")
    ax.annotate(tr_text, (t_r_line, 0.985 if not close_lines else 0.9),
                xycoords=inside, xytext=(2 if right else -2, 0), textcoords="offset points",
                ha="left" if right else "right", va="top", fontsize=7)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("performance index $I$")
    width = fig.get_size_inches()[0]
    ax.set_title(wrap(f"resilience triangle: {scenario.name} ($t_a$ = {t_a:.3g} s, $t_r$ = {t_r:.3g} s"
                      + (f", mean of {K} draws" if K > 1 else "") + ")", width, 7.0), fontsize=7)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2, fontsize=6, frameon=False)
    return fig
