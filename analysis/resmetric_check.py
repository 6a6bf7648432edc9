r"""Reproduce one run's resilience family with resmetric, from its export.

``jaxtvfc run SCENARIO --out DIR --export-resmetric`` writes ``DIR/resmetric.json``
(:func:`jaxtvfc.tables.resmetric_figure`): the index series as the Plotly figure resmetric reads,
our dips and family in ``layout.meta.jaxtvfc``. This module feeds that file to resmetric's own front
door, ``resmetric.plot.create_plot_from_data`` (the function behind its ``resmetric-cli`` command),
with the dips given as manual dips, reads resmetric's numbers off the figure it returns (its bars and
its time-below trace) and sets them beside ours::

    python -m jaxtvfc.analysis.resmetric_check DIR/resmetric.json

Per attacked window (agent) and field: ours, resmetric's, and how they relate (the conventions
table of ``docs/metrics.md``):

* ``auc`` = the "(Local) AUC for dip" bar; ``irm`` = the "IRM" bar (NaN on our side below the
  significance gate). resmetric refuses a dip with no decline (``Q_t_r = Q_t_d``: its recovery
  ability and IRM divide by zero; we give ``irm = Q_t_d / (TAPL + 1)`` there): such dips are listed
  as skipped;
* ``recovery_rate`` = the "Recovery Rate" bar / dt (resmetric's is per sample);
* ``robustness_mdd`` = the "Robustness" bar (``1 - MDD``, resmetric's ``extract_mdd_from_dip``:
  the deepest local minimum against a local maximum before it; ours the running-peak maximum
  drawdown of ``calculate_max_drawdown``; equal when the dip's highest sample before its trough is
  its first, which the report checks);
* ``robustness`` = ``Q_t_r``, the minimum inside resmetric's IRM (no bar of its own);
* ``time_below`` = the "Time below" trace's count over the window's segment, times dt (resmetric
  counts samples, with its threshold in percent).

resmetric's own dip detection (``max_dips``, its default, and ``threshold_dips``) is run too and its
dip count reported: on a noisy index it finds other dips than the attack windows.

resmetric is a test-only dependency (the ``dev`` extra); this module imports it when called.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional, Union

import numpy as np

__all__ = ["reproduce", "to_markdown", "main"]


def _load(fig: Union[str, Path, dict]) -> dict:
    if isinstance(fig, dict):
        return fig
    return json.loads(Path(fig).read_text())


def _bars(figure, prefix: str) -> list:
    return [float(tr.y[0]) for tr in figure.data if tr.type == "bar" and (tr.name or "").startswith(prefix)]


def reproduce(fig: Union[str, Path, dict], threshold: Optional[float] = None) -> dict:
    """resmetric's family on our dips of an export, beside ours.

    Args:
        fig: the export (a path or the dict of :func:`jaxtvfc.tables.resmetric_figure`).
        threshold: the index threshold of ``time_below`` (default: the export's ``index_threshold``).

    Returns:
        ``{"rows": [dict(agent, dip, field, ours, resmetric, rule)], "resmetric_dips": {...},
        "peak_first": {agent: bool}}``.
    """
    from resmetric import metrics as rm
    from resmetric.plot import create_plot_from_data

    doc = _load(fig)
    meta = doc["layout"]["meta"]["jaxtvfc"]
    trace = doc["data"][0]
    y = np.asarray(trace["y"], dtype=np.float64)
    dt = float(meta["dt"])
    threshold = float(meta["index_threshold"]) if threshold is None else threshold
    windows = sorted(((int(a), tuple(d)) for a, d in meta["dips"].items()), key=lambda w: (w[1], w[0]))
    dips = sorted({d for _, d in windows})
    declines = [d for d in dips if y[d[0]:d[1] + 1].min() < y[d[0]]]
    kw = dict(dip_detection_algorithm="manual_dips", recovery_algorithm="recovery_ability", threshold=100 * threshold)
    text = json.dumps(doc)
    # resmetric divides by Q_t_d - Q_t_r (recovery ability, IRM): a dip with no decline is refused.
    if not declines:
        raise ValueError("no dip of the export declines (Q_t_r < Q_t_d): resmetric refuses them all")
    core = create_plot_from_data(text, include_bars=True, include_dip_auc=True, include_time_below_thresh=True,
                                 include_irm=True, manual_dips=declines, **kw)
    auc = dict(zip(declines, _bars(core, "(Local) AUC for dip")))
    rr = dict(zip(declines, _bars(core, "Recovery Rate")))
    rob = dict(zip(declines, _bars(core, "Robustness")))
    irm = dict(zip(declines, _bars(core, "IRM")))
    count = next(np.asarray(tr.y, dtype=float) for tr in core.data if (tr.name or "").startswith("Time below")
                 and tr.y is not None and tr.y[0] is not None)
    onsets = sorted({d[0] + 1 for d in dips})
    rows, peak_first = [], {}
    nan = float("nan")
    for agent, d in windows:
        if d not in declines:
            continue
        ours = meta["family"][str(agent)]
        b, e = d
        seg_end = min([o - 1 for o in onsets if o > b + 1], default=len(y) - 1)
        below = (count[seg_end] - (count[b] if b >= 0 else 0.0)) * dt
        seg = y[b:e + 1]
        first = int(np.argmin(seg))
        peak_first[agent] = bool(seg[0] >= seg[:first + 1].max())
        theirs = {
            "auc": (auc[d], "(Local) AUC for dip"),
            "irm": (irm.get(d, nan), "IRM bar"),
            "recovery_rate": (rr[d] / dt, "Recovery Rate bar / dt"),
            "robustness_mdd": (rob[d], "Robustness bar (1 - MDD)"),
            "robustness": (float(seg.min()), "Q_t_r of the IRM"),
            "time_below": (below, "Time below trace x dt over the segment"),
        }
        for field, (value, rule) in theirs.items():
            mine = ours[field]
            rows.append(dict(agent=agent, dip=f"({b}, {e})", field=field,
                             ours=float("nan") if mine is None else float(mine), resmetric=float(value), rule=rule))
    found = {
        "max_dips": len(rm.extract_max_dips_based_on_maxs(rm._get_dips(list(y), maxs=rm.detect_peaks(y)))),
        "threshold_dips": len(rm.extract_max_dips_based_on_threshold(list(y), 100 * threshold)),
        "ours": len(dips),
    }
    skipped = [agent for agent, d in windows if d not in declines]
    return dict(rows=rows, resmetric_dips=found, peak_first=peak_first, skipped=skipped)


def to_markdown(result: dict) -> str:
    """The side-by-side table of :func:`reproduce` (relative difference in the last column)."""
    lines = ["| agent | dip (k_d, k_ns) | field | ours | resmetric | rel. diff | resmetric's number |",
             "|---:|---|---|---:|---:|---:|---|"]
    for r in result["rows"]:
        a, b = r["ours"], r["resmetric"]
        rel = abs(a - b) / max(abs(b), 1e-300) if np.isfinite(a) and np.isfinite(b) else float("nan")
        cell = lambda v: "NaN" if not np.isfinite(v) else f"{v:.10g}"  # noqa: E731
        lines.append(f"| {r['agent']} | {r['dip']} | {r['field']} | {cell(a)} | {cell(b)} | "
                     f"{'' if not np.isfinite(rel) else f'{rel:.1e}'} | {r['rule']} |")
    f = result["resmetric_dips"]
    lines.append("")
    lines.append(f"Dips: ours {f['ours']}; resmetric's own detection on the same series: max_dips {f['max_dips']}, "
                 f"threshold_dips {f['threshold_dips']}. Highest pre-trough sample first (robustness_mdd "
                 f"conventions agree): {result['peak_first']}. Windows skipped (no decline, refused by resmetric): "
                 f"{result['skipped'] or 'none'}.")
    return "\n".join(lines)


def main(argv=None) -> int:
    """``python -m jaxtvfc.analysis.resmetric_check FILE``: print the table."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m jaxtvfc.analysis.resmetric_check DIR/resmetric.json", file=sys.stderr)
        return 2
    print(to_markdown(reproduce(argv[0])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
