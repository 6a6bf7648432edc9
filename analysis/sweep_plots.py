r"""Figures of sweeps and single runs (host side; ``jaxtvfc heatmap`` and ``jaxtvfc triangle``).

* :func:`heatmap`: a metric over two swept keys, one panel per facet value with a shared colour
  scale and one colour bar (labelled with the metric's unit); each cell is the mean over its runs;
  cells where at least half of the runs diverged are hatched; the boundary between cells that
  recovered in at least half of their runs and the others is drawn as a contour; log-spaced keys
  (``logspace`` axes) get log axes, list-valued and string keys categorical ones.
* :func:`triangle`: Bruneau's resilience triangle of one scenario: the performance index over
  time with the attack windows, the loss area :math:`R_s = \int_{t_a}^{t_r}(1 - I)\,dt` shaded,
  :math:`t_a`, :math:`t_r` and the minimum index annotated; with ``seeds`` the mean over the
  draws and a 5-95 % band.

Every function returns the :class:`matplotlib.figure.Figure` (tests read the axes back);
:func:`save_figure` writes PNG and PDF deterministically (no timestamps) and atomically.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Patch, Rectangle  # noqa: E402

__all__ = ["METRIC_INFO", "close", "heatmap", "heatmap_run", "key_unit", "save_figure", "triangle"]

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


def key_unit(key: str) -> str:
    """The unit of a scenario key from its declaration (``attack[0].bias`` -> ``m``; ``""`` if none)."""
    from jaxtvfc.config import Config
    from jaxtvfc.params import DECLS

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


def save_figure(fig: Figure, path) -> list[Path]:
    """Write ``fig`` as PNG and PDF next to each other (``path`` with or without a suffix).

    Deterministic bytes (no creation date, fixed software tag) and atomic writes (temporary file,
    fsync, rename).
    """
    from jaxtvfc.sweep.store import atomic_write

    p = Path(path)
    stem = p.with_suffix("") if p.suffix.lower() in (".png", ".pdf") else p
    written = []
    for ext, meta in ((".png", {"Software": "jaxtvfc"}),
                      (".pdf", {"CreationDate": None, "ModDate": None, "Producer": "jaxtvfc", "Creator": "jaxtvfc"})):
        target = stem.with_name(stem.name + ext)
        with atomic_write(target, None) as tmp:
            fig.savefig(tmp, format=ext[1:], metadata=meta, dpi=150)
        written.append(target)
    return written


# --- heatmaps ------------------------------------------------------------------------------------


def _axis_values(col) -> tuple[list, bool]:
    """Distinct values of a key (sorted if numeric, else in order of appearance), numeric?"""
    vals = list(dict.fromkeys(col.tolist()))
    numeric = all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
                  for v in vals)
    return (sorted(vals) if numeric else vals), numeric


def _edges(vals: list, numeric: bool, log: bool) -> np.ndarray:
    """Cell edges: midpoints (geometric on log axes), positions +- 1/2 for categories."""
    if not numeric:
        return np.arange(len(vals) + 1) - 0.5
    v = np.asarray(vals, float)
    if log:
        lv = np.log10(v)
        mid = (lv[1:] + lv[:-1]) / 2 if len(v) > 1 else np.array([])
        step0 = (lv[1] - lv[0]) / 2 if len(v) > 1 else 0.5
        step1 = (lv[-1] - lv[-2]) / 2 if len(v) > 1 else 0.5
        return 10 ** np.concatenate([[lv[0] - step0], mid, [lv[-1] + step1]])
    mid = (v[1:] + v[:-1]) / 2 if len(v) > 1 else np.array([])
    step0 = (v[1] - v[0]) / 2 if len(v) > 1 else 0.5
    step1 = (v[-1] - v[-2]) / 2 if len(v) > 1 else 0.5
    return np.concatenate([[v[0] - step0], mid, [v[-1] + step1]])


def _log_ticks(axis, vals: list) -> None:
    """Ticks at the swept values of a log axis (at most 8 labelled), no minor labels."""
    from matplotlib.ticker import FixedLocator, NullFormatter, NullLocator

    step = max(1, int(np.ceil(len(vals) / 8)))
    shown = list(vals[::step])
    axis.set_major_locator(FixedLocator(shown))
    axis.set_ticklabels([f"{v:.3g}" for v in shown])
    axis.set_minor_locator(NullLocator())
    axis.set_minor_formatter(NullFormatter())


def _centres(vals: list, numeric: bool) -> np.ndarray:
    return np.asarray(vals, float) if numeric else np.arange(len(vals), dtype=float)


def heatmap(table, x: str, y: str, metric: str = "restoration", *, facet: Optional[str] = None,
            scales: Optional[dict] = None, title: Optional[str] = None, cmap: Optional[str] = None,
            label: Optional[str] = None) -> Figure:
    """A metric of a sweep over two keys (see the module docstring).

    Args:
        table: the sweep's table (one row per run).
        x, y: swept keys (columns) on the axes.
        metric: the metric column (booleans are drawn as the fraction of runs).
        facet: a key with one panel per value (shared colour scale).
        scales: key -> ``"linear" | "log" | "category"`` (the spec's axis scales; default linear
            for numbers, category otherwise).
        title: the figure's title.
        cmap: colour map (default ``viridis``; for a derivative or elasticity column of
            ``jaxtvfc sensitivity SPEC`` the diverging ``RdBu_r`` on limits symmetric about 0).
        label: the colour bar's label (default from :data:`METRIC_INFO`).

    Returns:
        the Figure: axes ``fig.axes[:-1]`` are the panels, ``fig.axes[-1]`` the colour bar.

    Raises:
        SweepError: an unknown key or metric.
    """
    from jaxtvfc.errors import SweepError

    scales = scales or {}
    if x == y or facet in (x, y):
        raise SweepError("--y" if x == y else "--facet", f"the axes and the facet need three different keys, got "
                         f"x={x!r}, y={y!r}, facet={facet!r}")
    for opt, k in (("--x", x), ("--y", y), ("--facet", facet), ("--metric", metric)):
        if k is not None and k not in table.columns:
            raise SweepError(opt, f"{k!r} is not a column of the table; columns: {', '.join(map(str, table.columns))}")
    df = table.copy()
    df["_v"] = df[metric].astype(float)
    df["_div"] = df["diverged"].astype(float)
    df["_rec"] = df["recovered"].astype(float)
    xs, xnum = _axis_values(df[x])
    ys, ynum = _axis_values(df[y])
    xlog = xnum and scales.get(x) == "log"
    ylog = ynum and scales.get(y) == "log"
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
        grids.append(Z)
    allv = np.concatenate([g[0].ravel() for g in grids])
    finite = allv[np.isfinite(allv)]
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    from jaxtvfc.sensitivity.gradients import is_derivative_column

    if is_derivative_column(metric):  # a sign matters: white at 0, red up, blue down
        cmap = cmap or "RdBu_r"
        vmax = max(abs(vmin), abs(vmax))
        vmin = -vmax
    cmap = cmap or "viridis"
    if vmax <= vmin:
        vmax = vmin + 1.0
    n = len(facets)
    fig, axes = plt.subplots(1, n, figsize=(4.4 * n + 1.2, 4.0), squeeze=False, constrained_layout=True)
    axes = list(axes[0])
    xe, ye = _edges(xs, xnum, xlog), _edges(ys, ynum, ylog)
    xc, yc = _centres(xs, xnum), _centres(ys, ynum)
    mesh = None
    any_hatch = any_contour = False
    for ax, fv, Z in zip(axes, facets, grids):
        mesh = ax.pcolormesh(xe, ye, np.ma.masked_invalid(Z[0]), vmin=vmin, vmax=vmax, cmap=cmap, shading="flat")
        for j in range(len(ys)):
            for i in range(len(xs)):
                if np.isfinite(Z[1, j, i]) and Z[1, j, i] >= 0.5:
                    ax.add_patch(Rectangle((xe[i], ye[j]), xe[i + 1] - xe[i], ye[j + 1] - ye[j], fill=False,
                                           hatch="///", edgecolor="0.15", linewidth=0.0))
                    any_hatch = True
        R = Z[2]
        if R.shape[0] >= 2 and R.shape[1] >= 2 and np.nanmin(R) < 0.5 < np.nanmax(R):
            ax.contour(xc, yc, np.ma.masked_invalid(R), levels=[0.5], colors="white", linewidths=1.6)
            any_contour = True
        ax.set_xlabel(_label(x))
        ax.set_ylabel(_label(y))
        if xlog:
            ax.set_xscale("log")
            _log_ticks(ax.xaxis, xs)
        if ylog:
            ax.set_yscale("log")
            _log_ticks(ax.yaxis, ys)
        if not xnum:
            ax.set_xticks(np.arange(len(xs)), [str(v) for v in xs], rotation=30 if len(xs) > 4 else 0)
        if not ynum:
            ax.set_yticks(np.arange(len(ys)), [str(v) for v in ys])
        ax.set_xlim(xe[0], xe[-1])
        ax.set_ylim(ye[0], ye[-1])
        if facet:
            ax.set_title(f"{facet} = {fv}")
    cbar = fig.colorbar(mesh, ax=axes, shrink=0.95)
    cbar.set_label(label or _metric_label(metric))
    handles = []
    if any_hatch:
        handles.append(Patch(facecolor="none", edgecolor="0.15", hatch="///", label="diverged (>= half of runs)"))
    if any_contour:
        handles.append(plt.Line2D([], [], color="white", lw=1.6, label="recovered in half of runs"))
    if handles:
        leg = axes[-1].legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.8)
        leg.get_frame().set_facecolor("0.85")
    if title:
        fig.suptitle(title)
    return fig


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


def heatmap_run(out, *, x: str, y: str, metric: str = "restoration", facet: Optional[str] = None,
                path=None) -> tuple[Figure, list[Path]]:
    """:func:`heatmap` of a run directory (axis scales from its manifest), saved as PNG + PDF
    (default ``OUT/figures/heatmap_<metric>_<x>_<y>[_by_<facet>]``)."""
    from jaxtvfc.analysis.sweep_tables import load

    table, manifest = load(out)
    scales = {k: a["scale"] for a in (manifest or {}).get("axes", []) for k in a["keys"]}
    name = (manifest or {}).get("name", Path(out).name)
    objective = ((manifest or {}).get("sensitivity") or {}).get("objective")
    fig = heatmap(table, x, y, metric, facet=facet, scales=scales,
                  title=(f"{name}: J = {objective}" if objective else f"{name}: {metric}")
                  + f" (mean over {table['draw'].nunique()} draw(s))",
                  label=_sensitivity_label(metric, objective) if objective else None)
    if path is None:
        stem = f"heatmap_{_slug(metric)}_{_slug(x)}_{_slug(y)}" + (f"_by_{_slug(facet)}" if facet else "")
        path = Path(out) / "figures" / stem
    return fig, save_figure(fig, path)


# --- the resilience triangle ----------------------------------------------------------------------


def triangle(scenario, *, seeds: Optional[int] = None, seed: Optional[int] = None,
             record_every: Optional[int] = None) -> Figure:
    r"""The resilience triangle of one scenario (see the module docstring).

    Args:
        scenario: a :class:`~jaxtvfc.scenario.Scenario`.
        seeds: None: one run with key ``jr.key(seed)`` (as ``jaxtvfc run``); K: K draws with keys
            ``fold_in(jr.key(seed), d)`` (as a sweep's draws), drawn as the mean and a 5-95 % band.
        seed: noise seed (default the scenario's).
        record_every: trajectory decimation (default the scenario's, else 10 steps).

    Returns:
        the Figure (one axis).
    """
    import jax
    import jax.random as jr

    import jaxtvfc
    from jaxtvfc.engine import batch
    from jaxtvfc.analysis.plots import shade_attacks

    cfg, p = scenario.config, scenario.params
    seed = scenario.seed if seed is None else int(seed)
    every = record_every or cfg.record_every or 10
    if seeds is None:
        res = jax.device_get(jaxtvfc.simulate(scenario, jr.key(seed), record_every=every))
        traj = {k: np.asarray(v)[None] for k, v in res.trajectory._asdict().items()}
        summ = {k: np.asarray(v)[None] for k, v in res.summary._asdict().items()}
    else:
        keys = jax.vmap(lambda d: jr.fold_in(jr.key(seed), d))(np.arange(int(seeds), dtype=np.uint32))
        res = batch.run_batch(cfg, batch.broadcast_params(p, int(seeds)), keys, record_every=every)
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

    fig, ax = plt.subplots(figsize=(8.0, 4.6), constrained_layout=True)
    shade_attacks(ax, scenario)
    if K > 1:
        lo, hi = np.percentile(index, [5, 95], axis=0)
        ax.fill_between(t, lo, hi, color="C0", alpha=0.25, lw=0, label=f"5-95 % band over {K} draws")
    ax.plot(t, mean, color="C0", lw=1.4, label="index $I$" + (f" (mean of {K} draws)" if K > 1 else ""))
    ax.plot(t, ref_mean, color="0.35", lw=0.9, ls="--", label="attack-free twin $I_{ref}$")
    loss = (t >= t_a) & (t <= t_r)
    ax.fill_between(t, mean, 1.0, where=loss, color="C3", alpha=0.3, lw=0,
                    label=f"loss area $R_s$ = {R_s:.3g} s")
    after = t >= t_a
    k = int(np.argmin(np.where(after, mean, np.inf))) if after.any() else int(np.argmin(mean))
    ax.plot([t[k]], [mean[k]], "v", color="C3", ms=7, label=f"min $I$ = {mean[k]:.3g} at {t[k]:.3g} s")
    ax.axvline(t_a, color="k", lw=0.9, ls=":")
    ax.axvline(t_r, color="k", lw=0.9, ls="-.")
    ymin = float(np.min(index))
    top = ("data", "axes fraction")
    ax.annotate("$t_a$", (t_a, 1.0), xycoords=top, xytext=(0, 2), textcoords="offset points", ha="center",
                va="bottom", fontsize=9)
    ax.annotate("$t_r$" + ("" if recovered >= 0.5 else " (not recovered)"), (t_r, 1.0), xycoords=top,
                xytext=(0, 2 if abs(t_r - t_a) > 0.04 * (t[-1] - t[0]) else 12), textcoords="offset points",
                ha="center", va="bottom", fontsize=9)
    ax.set_xlim(float(t[0]), float(t[-1]))
    ax.set_ylim(max(0.0, ymin - 0.05 * (1.0 - ymin + 0.02)), 1.0 + 0.05 * (1.0 - ymin + 0.02))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("performance index $I$")
    ax.set_title(f"resilience triangle: {scenario.name} ($t_a$ = {t_a:.3g} s, $t_r$ = {t_r:.3g} s)")
    ax.legend(fontsize=7, loc="lower right")
    return fig
