r"""Aggregate tables of a sweep (host side; ``jaxtvfc table``).

:func:`aggregate` groups the tidy table of a sweep (one row per (variant, draw), see
:mod:`jaxtvfc.sweep.store`) by some swept keys and summarises each metric over the rows of a cell:

* ``<m>_mean``: the mean; ``<m>_std``: the sample standard deviation of the cell's rows (the
  spread of the metric: over draws, and over the variants the cell pools);
* ``<m>_ci_low``, ``<m>_ci_high``: the ``level`` (95 %) confidence interval of the mean, from the
  **draws**: per draw d the cell's mean :math:`m_d` (over the cell's variants), then
  :math:`\bar m \pm t_{(1+level)/2,\,D-1}\, s(m_d)/\sqrt D` (:func:`jaxtvfc.tables.t_half_width`,
  scipy's t quantile). Draws are independent in both
  noise modes, while variants of one draw share their noise under common noise, so the draws, not
  the rows, are the Monte Carlo sample (with one variant per cell this is the textbook interval
  over the rows). NaN with fewer than two draws;
* ``recovered_frac``, ``diverged_frac``: fractions of the cell's runs; ``n_variants``,
  ``n_draws``, ``n_runs``.

NaN values (``detection_delay`` where not every attacked agent was flagged; ``irm`` and
``recovery_rate`` on a dip below the significance gate ``metrics.dip_min_depth``) are left out of
means and deviations. The gated metrics (:data:`jaxtvfc.metrics.GATED`, and their per-agent
columns) are heavy-tailed near the gate, so their cells also report the distribution over the
cell's runs: ``<m>_median``, ``<m>_q05``, ``<m>_q95`` (NumPy's linear quantiles of the non-NaN
runs) and ``<m>_nan``, the number of NaN runs (a dip gated out; for the worst-window column
also a run with no attacked agent). Cells keep the order of the
variants (the spec's axis order).
"""

# pyright: reportAttributeAccessIssue=false, reportIndexIssue=false, reportArgumentType=false, reportCallIssue=false
# (the pandas stubs type groupby results as unions of Series, DataFrame and scalars)
from __future__ import annotations

import json
from pathlib import Path
from collections.abc import Sequence
from typing import TYPE_CHECKING, Optional

import numpy as np

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["aggregate", "load", "to_markdown", "metric_columns", "swept_keys"]

_BASE_COLUMNS = ("variant", "draw", "group")


def load(out):
    """``(table, manifest)`` of a run directory (or of a ``table.parquet`` path; manifest None
    when there is none beside it).

    Raises:
        SweepError: no table (the sweep has not finished: rerun ``jaxtvfc sweep`` to resume it).
    """
    import pandas as pd

    from jaxtvfc.errors import SweepError

    p = Path(out)
    table_path = p / "table.parquet" if p.is_dir() else p
    manifest_path = table_path.parent / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else None
    if not table_path.exists():
        if manifest is not None:
            raise SweepError(str(p), "the sweep has no table.parquet yet (not finished): rerun the same "
                             "`jaxtvfc sweep` command to resume it")
        raise SweepError(str(p), "not a sweep run directory (no table.parquet)")
    return pd.read_parquet(table_path), manifest


def swept_keys(table, manifest: Optional[dict] = None) -> list[str]:
    """The swept keys of a table: from the manifest's axes, else the columns between ``group``
    and the first metric."""
    if manifest is not None:
        return [k for a in manifest.get("axes", []) for k in a["keys"] if k in table.columns]
    from jaxtvfc.sweep.spec import METRICS

    cols = list(table.columns)
    start = cols.index("group") + 1 if "group" in cols else 0
    keys = []
    for c in cols[start:]:
        if c in METRICS or c.split("[")[0] in METRICS:
            break
        if c != "lambda_2" and not c.startswith("degree["):  # derived per-variant columns (topology)
            keys.append(c)
    return keys


def metric_columns(table) -> list[str]:
    """The table's scalar metric columns (per-agent ``m[i]`` columns excluded); in the table of
    ``jaxtvfc sensitivity SPEC`` also ``J`` and its ``dJ/d<input>`` and ``elasticity/<input>``
    columns (:mod:`jaxtvfc.sensitivity.sweep_form`)."""
    from jaxtvfc.sensitivity.sweep_form import is_derivative_column
    from jaxtvfc.sweep.spec import METRICS
    from jaxtvfc.sweep.store import ALWAYS

    return [c for c in table.columns
            if (c in METRICS and c not in ALWAYS) or c == "J" or is_derivative_column(c)]


def aggregate(table, by: Optional[Sequence[str]] = None, metrics: Optional[Sequence[str]] = None,
              level: float = 0.95, manifest: Optional[dict] = None) -> pd.DataFrame:
    """Aggregate a sweep's table over draws (see the module docstring).

    Args:
        table: the sweep's table (``table.parquet``).
        by: keys (columns) to group by; default every swept key (one row per variant); ``[]``
            pools everything into one row.
        metrics: metric columns to summarise (default :func:`metric_columns`).
        level: confidence level of the interval.
        manifest: the run's manifest (for the default ``by``).

    Returns:
        pandas DataFrame, one row per cell.

    Raises:
        SweepError: an unknown key or metric (naming it and the allowed ones).
    """
    import pandas as pd

    from jaxtvfc.errors import SweepError
    from jaxtvfc.tables import t_half_width

    by = swept_keys(table, manifest) if by is None else list(by)
    metrics = metric_columns(table) if metrics is None else list(metrics)
    for k in by:
        if k not in table.columns or k == "draw":
            allowed = [c for c in table.columns if c not in metric_columns(table)]
            raise SweepError("--by", f"unknown key {k!r}; the table's keys: {', '.join(map(str, allowed))}")
    for m in metrics:
        if m not in table.columns:
            raise SweepError("--metric", f"unknown metric {m!r}; the table has: "
                             f"{', '.join(c for c in table.columns if c not in by and c not in _BASE_COLUMNS)}")
    if not 0 < level < 1:
        raise SweepError("--level", f"must be in (0, 1), got {level}")
    df = table.copy()
    cell = list(by) if by else ["_all"]
    if not by:
        df["_all"] = 0
    values = df[metrics].astype(float)
    frame = pd.concat([df[cell + ["variant", "draw"]], values, df[["recovered", "diverged"]].astype(float)], axis=1)
    cells = frame.groupby(cell, sort=False, dropna=False)
    out = cells.agg(n_variants=("variant", "nunique"), n_draws=("draw", "nunique"), n_runs=("variant", "size"))
    per_draw = frame.groupby(cell + ["draw"], sort=False, dropna=False)[metrics].mean()
    pd_cells = per_draw.groupby(level=list(range(len(cell))), sort=False, dropna=False)
    means = pd_cells.mean()
    sds = pd_cells.std(ddof=1)
    counts = pd_cells.count()
    spread = cells[metrics].std(ddof=1)
    for m in metrics:
        n = counts[m].to_numpy()
        half = t_half_width(sds[m].to_numpy(), n, level)
        mean = means[m].to_numpy()
        out[f"{m}_mean"] = mean
        out[f"{m}_std"] = spread[m].to_numpy()
        out[f"{m}_ci_low"] = mean - half
        out[f"{m}_ci_high"] = mean + half
    from jaxtvfc.metrics import GATED

    for m in metrics:
        if m.split("[")[0] not in GATED:
            continue
        col = cells[m]
        out[f"{m}_median"] = col.median().to_numpy()
        out[f"{m}_q05"] = col.quantile(0.05).to_numpy()
        out[f"{m}_q95"] = col.quantile(0.95).to_numpy()
        out[f"{m}_nan"] = col.apply(lambda c: int(c.isna().sum())).to_numpy()
    fr = cells[["recovered", "diverged"]].mean()
    out["recovered_frac"] = fr["recovered"].to_numpy()
    out["diverged_frac"] = fr["diverged"].to_numpy()
    out = out.reset_index()
    if not by:
        out = out.drop(columns=["_all"])
    return out


def _cell(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v)).lower()
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return "" if np.isnan(v) else f"{float(v):.4g}"
    return str(v).replace("|", "\\|")


def to_markdown(df) -> str:
    """A DataFrame as a Markdown table (numbers to 4 significant digits; NaN as blank)."""
    cols = [str(c) for c in df.columns]
    rows = [[_cell(v) for v in r] for r in df.itertuples(index=False)]
    from pandas.api.types import is_bool_dtype, is_numeric_dtype

    numeric = [is_numeric_dtype(df[c]) and not is_bool_dtype(df[c]) for c in df.columns]
    widths = [max([len(c)] + [len(r[i]) for r in rows]) for i, c in enumerate(cols)]

    def line(cells):
        return "| " + " | ".join(x.rjust(w) if num else x.ljust(w) for x, w, num in zip(cells, widths, numeric)) + " |"

    rule = "|" + "|".join(("-" * (w + 1) + ":") if num else ("-" * (w + 2)) for w, num in zip(widths, numeric)) + "|"
    return "\n".join([line(cols), rule] + [line(r) for r in rows])
