"""What every figure of the views layer shares (host side): labels and units, axes over swept
keys, the legend below the panels, saving as PNG + PDF, the Wilson interval of a yes/no metric.

The figures themselves: :mod:`jaxtvfc.views.heatmap` (``jaxtvfc heatmap``),
:mod:`jaxtvfc.views.lines` (``jaxtvfc plot line``), :mod:`jaxtvfc.views.triangle`
(``jaxtvfc triangle``), all drawn in the shipped style (:mod:`jaxtvfc.views.style`). Values print
to 4 significant digits (:func:`jaxtvfc.views.style.fmt_value`) in ticks, legends and titles.
Every figure function returns the :class:`matplotlib.figure.Figure` (tests read the axes back);
:func:`save_figure` writes PNG and PDF deterministically (:func:`jaxtvfc.io.save_figure`).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Optional

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from jaxtvfc.views.style import fmt_value

__all__ = ["DPI", "METRIC_INFO", "WIDTH", "averaged_keys", "check_columns", "close", "figure_stem", "key_label",
           "key_unit", "metric_label", "option_slug", "over_text", "parse_figsize", "place_legend", "save_figure",
           "slug", "swept", "wilson"]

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


def key_label(key: str) -> str:
    u = key_unit(key)
    return f"{key} [{u}]" if u else key


def metric_label(metric: str) -> str:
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
    writes), fitted to the style's width (:func:`jaxtvfc.views.style.fit_width`) and with its
    title in the PNG (:func:`jaxtvfc.views.style.tag_png`: the report page's caption)."""
    from jaxtvfc.views.style import fig_title, fit_width, tag_png, tidy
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


def axis_values(col) -> tuple[list, bool]:
    """Distinct values of a key (sorted if numeric, else in order of appearance), numeric?"""
    vals = list(dict.fromkeys(col.tolist()))
    numeric = all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
                  for v in vals)
    return (sorted(vals) if numeric else vals), numeric


def is_log(vals: list, numeric: bool, scale: Optional[str]) -> bool:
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


def edges(vals: list, numeric: bool, log: bool) -> np.ndarray:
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


def value_ticks(ax, axis: str, vals: list, numeric: bool, log: bool, max_ticks: int = 6) -> None:
    """Ticks at swept values: at most ``max_ticks`` labelled (evenly thinned), 4 significant digits."""
    from matplotlib.ticker import FixedLocator, NullLocator

    a = ax.xaxis if axis == "x" else ax.yaxis
    if not numeric:
        pos = np.arange(len(vals))
        labels = [fmt_value(v) for v in vals]
        step = max(1, int(np.ceil(len(vals) / max_ticks)))
        a.set_major_locator(FixedLocator(pos[::step].tolist()))
        a.set_ticklabels(labels[::step])
        if axis == "x" and max(len(s) for s in labels) * min(len(vals), max_ticks) > 24:
            plt.setp(a.get_ticklabels(), rotation=30, ha="right")
        return
    step = max(1, int(np.ceil(len(vals) / max_ticks)))
    shown = list(vals[::step])
    a.set_major_locator(FixedLocator(shown))
    a.set_ticklabels([_fmt(v) for v in shown])
    a.set_minor_locator(NullLocator())


def centres(vals: list, numeric: bool) -> np.ndarray:
    """Cell centres: the values of a numeric key, positions 0, 1, ... of categories."""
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


def over_text(n_draws: int, averaged: Sequence[str], table) -> str:
    """``mean over D draw(s), KEY (n values) and ...`` (a figure title's second line)."""
    parts = [f"{n_draws} draw(s)"] + [f"{k} ({table[k].nunique()} values)" for k in averaged]
    return "mean over " + (", ".join(parts[:-1]) + " and " + parts[-1] if len(parts) > 1 else parts[0])


def check_columns(table, pairs) -> None:
    """Refuse an option naming a column the table lacks (its error lists the columns)."""
    from jaxtvfc.errors import SweepError
    from jaxtvfc.views.rows import derived_columns

    for opt, k in pairs:
        if k is not None and k not in table.columns:
            derived = derived_columns(table)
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


def slug(text: str) -> str:
    """``text`` as a file-name part (runs of other characters become ``_``)."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")


def swept(table, manifest) -> list[str]:
    """The swept keys of a run (:func:`jaxtvfc.views.table.swept_keys`)."""
    from jaxtvfc.views.table import swept_keys

    return swept_keys(table, manifest)


def option_slug(scale=None, relative_to=None, where=None) -> str:
    """The part of a default figure name that encodes its options (so that a figure drawn with
    other options never overwrites it): ``_log``, ``_minus_KEY_VALUE``, ``_where_...``."""
    parts = []
    if scale:
        parts.append(slug(scale))
    if relative_to is not None:
        text = relative_to if isinstance(relative_to, str) else f"{relative_to[0]}={relative_to[1]}"
        parts.append("minus_" + slug(text.replace("=", "_")))
    for w in where or ():
        text = w if isinstance(w, str) else w.text
        for op, name in (("!=", "_ne_"), ("<=", "_le_"), (">=", "_ge_"), ("==", "_eq_"), ("=", "_eq_"),
                         ("<", "_lt_"), (">", "_gt_")):
            text = text.replace(op, name)
        parts.append("where_" + slug(text))
    return "".join("_" + p for p in parts)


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

