"""Host-side tables of results (pandas): the end of the pipeline.

pandas is imported here and nowhere else in the library (STYLE A3), and only when a table is
built, so ``import jaxtvfc`` does not pay for it.

* :func:`summary_frame`: batched :class:`~jaxtvfc.metrics.Summary` -> one row per scenario;
* :func:`timeseries_frame`: one recorded trajectory (:class:`~jaxtvfc.StepOut`) -> one row per
  recorded step;
* :func:`mean_interval` and :func:`t_half_width`: the mean of a Monte Carlo sample and its
  Student-t confidence interval, the one rule of every table that reports an interval of a mean
  (``jaxtvfc table``, the scenario form of ``jaxtvfc sensitivity``);
* :func:`resmetric_figure`: one run's index series in resmetric's input format (a Plotly figure
  as JSON, the file its ``resmetric`` command reads), with our dips and family beside it.
"""

from __future__ import annotations

import typing
from typing import Any, Optional

import numpy as np

import jaxtvfc.metrics as metrics
__all__ = ["SUMMARY_PER_AGENT", "SUMMARY_SCALARS", "mean_interval", "resmetric_figure", "summary_frame",
           "t_half_width", "timeseries_frame"]


def _per_agent(field: str) -> bool:
    """Whether a :class:`~jaxtvfc.metrics.Summary` field has an agent axis (its annotation's
    shape names ``n_agents``)."""
    dims = getattr(typing.get_type_hints(metrics.Summary)[field], "dim_str", "")
    return "n_agents" in dims.split()


SUMMARY_SCALARS = tuple(f for f in metrics.Summary._fields if not _per_agent(f))
"""The metric names of one number per scenario (values and flags), in :class:`~jaxtvfc.metrics.Summary`'s
order: derived from its annotations, the one source of metric names (the sweep's
:data:`jaxtvfc.sweep.spec.METRICS`, :func:`jaxtvfc.sweep.store.metric_columns` and
:mod:`jaxtvfc.views.table` read them from here)."""

SUMMARY_PER_AGENT = tuple(f for f in metrics.Summary._fields if _per_agent(f))
"""The per-agent metric names (one number per agent), in :class:`~jaxtvfc.metrics.Summary`'s order."""


def summary_frame(summary: metrics.Summary, extra: Optional[dict] = None):
    """Long-form table of batched summaries: one row per scenario, per-agent columns suffixed."""
    import pandas as pd

    data = {}
    s = {k: np.asarray(v) for k, v in summary._asdict().items()}
    B = s["restoration"].reshape(-1).shape[0]
    for name in SUMMARY_SCALARS:
        data[name] = s[name].reshape(B)
    for name in SUMMARY_PER_AGENT:
        arr = s[name].reshape(B, -1)
        for i in range(arr.shape[1]):
            data[f"{name}_{i + 1}"] = arr[:, i]
    for k, v in (extra or {}).items():
        data[k] = np.broadcast_to(np.asarray(v), (B,))
    return pd.DataFrame(data)


def timeseries_frame(traj) -> Any:
    """Per-step table of one recorded trajectory (columns per agent and axis)."""
    import pandas as pd

    t = {k: np.asarray(v) for k, v in traj._asdict().items()}
    data = {"time": t["time"], "index": t["index"], "index_ref": t["index_ref"],
            "diverged": t["diverged"]}
    N, n = t["position"].shape[1:]
    axes = "xyz"[:n]
    for i in range(N):
        for name in ("position", "gps", "estimate", "desired"):
            for a, ax in enumerate(axes):
                data[f"{name}_{ax}_{i + 1}"] = t[name][:, i, a]
        for name in ("kl", "beta", "kappa_g", "accepted", "attack_active"):
            data[f"{name}_{i + 1}"] = t[name][:, i]
    return pd.DataFrame(data)


def t_half_width(sd, n, level: float = 0.95):
    r"""Half-width of the ``level`` confidence interval of a mean of ``n`` samples of standard
    deviation ``sd``: :math:`t_{(1+level)/2,\,n-1}\; s / \sqrt n` (Student's t quantile from
    ``scipy.stats.t``); NaN where ``n < 2`` (no interval from one sample).

    Args:
        sd: sample standard deviation(s) (``ddof=1``).
        n: sample size(s), broadcast with ``sd``.
        level: confidence level in (0, 1).

    Returns:
        the half-width(s), a float for scalar inputs.

    Raises:
        ValueError: ``level`` not in (0, 1).
    """
    from scipy import stats

    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    n = np.asarray(n)
    df = np.where(n >= 2, n - 1, np.nan)
    q = stats.t.ppf(0.5 + level / 2, df)
    half = q * np.asarray(sd, dtype=float) / np.sqrt(np.maximum(n, 1))
    return float(half) if np.ndim(half) == 0 else half


def mean_interval(x, level: float = 0.95, axis: int = 0):
    r"""Mean of a sample and the ``level`` Student-t confidence interval of that mean.

    :math:`\bar x \pm t_{(1+level)/2,\,n-1}\, s / \sqrt n` over ``axis`` (:func:`t_half_width`,
    :math:`s` the sample standard deviation); the bounds are NaN with fewer than two samples.

    Args:
        x: the sample (n along ``axis``).
        level: confidence level in (0, 1).
        axis: the sample axis.

    Returns:
        ``(mean, low, high)``.
    """
    x = np.asarray(x, dtype=float)
    n = x.shape[axis]
    m = x.mean(axis)
    sd = x.std(axis, ddof=1) if n >= 2 else np.full(np.shape(m), np.nan)
    half = t_half_width(sd, n, level)
    return m, m - half, m + half


def resmetric_figure(summary: metrics.Summary, traj, dt: float, *, index_threshold: float = 0.9,
                     name: str = "I", path: Optional[str] = None) -> dict:
    r"""One run's index series as resmetric's input: a Plotly figure (``plotly.io.from_json``
    reads it; resmetric's ``resmetric-cli FILE`` command and ``resmetric.plot.create_plot_from_data``
    take it), as a JSON-ready dict.

    One trace, ``name``: ``x`` = the step index k (:math:`t = k\,dt`), ``y`` = the index
    :math:`I(t_k)` (``eq:perf:index``). resmetric works on sample indices, so its dips are in k
    and its recovery rate is per sample (ours per second: divide by dt). ``layout.meta.jaxtvfc``
    holds what a reproduction needs: ``dt``; the twin's index ``index_ref`` (the recovery rule's
    reference); per attacked agent (1-based, as in the scenario file) our dip ``[k_d, k_ns]``
    (``dip_start``/``dip_end`` over dt) and our family (``jaxtvfc.metrics.PER_WINDOW``, NaN as
    ``null``); ``manual_dips``, the dips in the text resmetric's ``--manual-dips`` parses; and
    ``resmetric_cli``, the command that evaluates resmetric's family on exactly those dips
    (``--threshold`` is resmetric's percent: 100 ``index_threshold``).

    Args:
        summary: the run's :class:`~jaxtvfc.metrics.Summary` (one scenario, host or device arrays).
        traj: its recorded trajectory (:class:`~jaxtvfc.StepOut`), every step (``record_every = 1``).
        dt: the step (``Config.dt``).
        index_threshold: ``metrics.index_threshold`` of the run (for ``resmetric_cli``).
        name: the trace name.
        path: where the file will be written (for ``resmetric_cli``; ``FILE`` when None).

    Returns:
        the figure as a dict of lists, numbers and strings.

    Raises:
        ValueError: the trajectory is decimated (resmetric's dips are sample indices: a dip
            between recorded samples would be rounded to other samples).
    """
    s = {k: np.asarray(v) for k, v in summary._asdict().items()}
    t = np.asarray(traj.time, dtype=np.float64).reshape(-1)
    k = np.rint(t / dt).astype(np.int64)
    if k.size and (k[0] != 0 or np.any(np.diff(k) != 1)):
        raise ValueError(f"record_every: the export needs every step recorded (record_every = 1); this "
                         f"trajectory holds every {int(k[1] - k[0]) if k.size > 1 else '?'}th step")

    def num(x):
        x = float(x)
        return x if np.isfinite(x) else None

    dips, family = {}, {}
    for i in np.nonzero(s["dip_end"].reshape(-1) >= 0)[0]:
        kd, ke = (int(np.rint(s[f].reshape(-1)[i] / dt)) for f in ("dip_start", "dip_end"))
        dips[str(i + 1)] = [kd, ke]
        family[str(i + 1)] = {f: num(s[f].reshape(-1)[i]) for f in metrics.PER_WINDOW}
    order = sorted({tuple(d) for d in dips.values()})  # agents with one onset share one dip
    manual = "[" + ", ".join(f"({a}, {b})" for a, b in order) + "]"
    return {
        "data": [{"type": "scatter", "name": name, "x": k.tolist(),
                  "y": np.asarray(traj.index, dtype=np.float64).reshape(-1).tolist()}],
        "layout": {
            "title": {"text": f"{name}: performance index (eq:perf:index) per step, dt = {dt:g} s"},
            "xaxis": {"title": {"text": "step k (t = k dt)"}},
            "meta": {"jaxtvfc": {
                "dt": float(dt),
                "index_threshold": float(index_threshold),
                "index_ref": np.asarray(traj.index_ref, dtype=np.float64).reshape(-1).tolist(),
                "dips": dips,
                "family": family,
                "manual_dips": manual,
                "resmetric_cli": f"resmetric-cli {path or 'FILE'} --manual-dips \"{manual}\" --bars --rec-ab --dip-auc --irm --time "
                                 f"--threshold {100 * index_threshold:g} --silent --save resmetric.html",
            }},
        },
    }
