"""Figures and tables of the detectors x attacks study (:mod:`jaxtvfc.analysis.detectors_study`).

``python -m jaxtvfc.analysis.detectors_report results/detectors`` rewrites the figures and
``tables.md`` from ``roc.json.gz`` and ``restoration.json.gz`` (no simulation).
"""

from __future__ import annotations

import gzip
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from jaxtvfc.io import save_figure

DET_ORDER = ("kl", "nis", "nis_window", "cusum")
ATT_ORDER = ("additive", "ramp", "random_walk", "replay", "stealthy_drift")
UNITS = {"bias": "m", "rate": "m/s", "walk": "m/√s", "delay": "s", "stealth": "× threshold"}


def _read(out: Path, name: str):
    gz = out / f"{name}.json.gz"
    if gz.exists():
        return json.loads(gzip.decompress(gz.read_bytes()))
    return json.loads((out / f"{name}.json").read_text())


def _load(out: Path):
    return _read(out, "roc"), _read(out, "restoration")


def roc_points(rows):
    """(detector, attack, magnitude) -> arrays (threshold, P_FA, P_D, P_D standard error, rows):
    P_FA from the detector's attack-free (``none``) variants at the same threshold."""
    acc = defaultdict(lambda: defaultdict(list))
    for r in rows:
        acc[(r["detector"], r["attack"], r["magnitude"])][r["threshold"]].append(r)
    h0 = {}
    for (det, att, _), by_t in acc.items():
        if att == "none":
            h0[det] = {t: np.mean([r["false_alarm_rate"] for r in v]) for t, v in by_t.items()}
    out = {}
    for key, by_t in acc.items():
        ts = sorted(by_t)
        fa = np.array([h0[key[0]][t] for t in ts])
        pd = np.array([np.mean([r["detected"] for r in by_t[t]]) for t in ts])
        n = np.array([len(by_t[t]) for t in ts])
        out[key] = (np.array(ts), fa, pd, np.sqrt(pd * (1 - pd) / n), [by_t[t] for t in ts])
    return out


def operating_point(pts, det, target=1e-3):
    """Index of the threshold whose pooled false-alarm rate is the largest one <= target."""
    fa = pts[(det, "none", 0.0)][1]
    ok = np.nonzero(fa <= target)[0]
    return int(ok[np.argmax(fa[ok])]) if ok.size else int(np.argmin(fa)), fa


def false_alarm_table(rows) -> list[str]:
    """The attack-free NIS alarm rates with rejections off / on (:func:`detectors_study.false_alarms`):
    the mean of the runs' rates with its 95 % Student t interval over runs (run-to-run spread,
    :func:`jaxtvfc.tables.mean_interval`), the binomial interval it replaces, the variance factor
    (variance of the runs' rates / the binomial variance), and the clustering of alarms."""
    import scipy.stats

    from jaxtvfc.tables import mean_interval

    acc = defaultdict(list)
    for r in rows:
        acc[(r["setting"], r["alpha"])].append(r)
    lines = ["## False alarms with rejections active (attack-free, NIS at the design alpha)", "",
             "`off`: the GPS is accepted at every step and an alarm is the statistic above the alpha quantile "
             "(counted offline); `on`: an alarm rejects the GPS update and the estimate falls back on the "
             "neighbours (Algorithm 1), mode `none`; `on, cl`: the same with the controller on that estimate. "
             f"{len(next(iter(acc.values())))} independent 10 s runs of 6 agents per cell (the study's base "
             "scenario, attack-free); interval: 95 % Student t over the runs' rates (run-to-run spread), beside "
             "the binomial interval that treats every agent-step as independent; variance factor: the variance of "
             "the runs' rates over the binomial variance of one run's.", "",
             "| rejections | alpha | measured rate [95 % CI, runs] | binomial 95 % CI | variance factor | "
             "P(alarm, given an alarm of the agent the step before) |", "|---|---|---|---|---|---|"]
    order = {"off": 0, "on": 1, "on, cl": 2}
    for (setting, alpha), rs in sorted(acc.items(), key=lambda kv: (order.get(kv[0][0], 3), kv[0][1])):
        rate = np.array([r["alarms"] / r["agent_steps"] for r in rs])
        m, lo, hi = mean_interval(rate)
        n = sum(r["agent_steps"] for r in rs)
        p = sum(r["alarms"] for r in rs) / n
        se = np.sqrt(p * (1 - p) / n) * scipy.stats.norm.ppf(0.975)  # the binomial (normal) half-width
        binom_var = p * (1 - p) / rs[0]["agent_steps"]
        factor = rate.var(ddof=1) / binom_var if binom_var > 0 else float("nan")
        prior = sum(r["prior_alarms"] for r in rs)
        cond = sum(r["after_alarm"] for r in rs) / prior if prior else float("nan")
        lines.append(f"| {setting} | {alpha:g} | {m:.3g} [{lo:.3g}, {hi:.3g}] | [{p - se:.3g}, {p + se:.3g}] | "
                     f"{factor:.3g} | {cond:.3g} |")
    return lines


def roc_envelope(fa, pd):
    """The monotone envelope of measured ROC points: with the thresholds in decreasing order (false
    alarms rising), the running maxima of the false-alarm rate and of P_D. A tighter threshold can
    always be chosen, so the envelope is the operating curve the measured points support; the raw
    points zig-zag by their Monte Carlo error (a few draws per point)."""
    order = np.argsort(fa, kind="stable")
    return np.maximum.accumulate(np.asarray(fa)[order]), np.maximum.accumulate(np.asarray(pd)[order])


_STYLES = (":", "--", "-")
_MARKERS = ("v", "s", "o")


def _colors() -> dict:
    from jaxtvfc.views.style import PALETTE

    return dict(zip(DET_ORDER, PALETTE[:4]))


def _roc_figure(out: Path, pts, mags, number) -> None:
    """``roc.png``: ROC curves, one panel per attack kind; the sixth slot holds the legend."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    colors, styles, markers = _colors(), _STYLES, _MARKERS
    fig, grid = plt.subplots(2, 3, figsize=(7.2, 4.8), sharey=True, layout="constrained")
    axes = grid.ravel()
    for ax, att in zip(axes, ATT_ORDER):
        for det in DET_ORDER:
            for m, ls, mk in zip(sorted(mags[att]), styles, markers):
                _, fa, pd, se, _ = pts[(det, att, m)]
                fa = np.maximum(fa, 1e-6)
                ax.plot(fa, pd, mk, color=colors[det], ms=2.5, alpha=0.45, mew=0)
                efa, epd = roc_envelope(fa, pd)
                ax.step(efa, epd, ls, where="post", color=colors[det], lw=1.0)
        ax.set_xscale("log")
        ax.set_xlim(8e-7, 1.2)
        ax.set_ylim(-0.03, 1.03)
        ax.set_title(f"{att}\n{number[att]} = " + ", ".join(f"{m:g}" for m in sorted(mags[att]))
                     + f" {UNITS[number[att]]}", fontsize=7)
        ax.set_xlabel("false alarms per agent-step (H0)")
    for ax in grid[:, 0]:
        ax.set_ylabel("P(detected within 1 s)")
    leg_ax = axes[-1]
    leg_ax.axis("off")
    handles = [Line2D([], [], color=colors[d], lw=1.4, label=d) for d in DET_ORDER]
    handles += [Line2D([], [], color="0.3", ls=ls, marker=mk, ms=3, lw=1.0, label=f"{name} magnitude")
                for ls, mk, name in zip(styles, markers, ("small", "middle", "large"))]
    leg_ax.legend(handles=handles, loc="center", frameon=False, fontsize=7,
                  title="colour: detector; line: magnitude\nmarkers: measured points; lines: their\n"
                        "monotone envelope (rates < 1e-6 at 1e-6)")
    save_figure(fig, out / "roc.png", dpi=200)
    plt.close(fig)


def _delays_figure(out: Path, pts, mags, number, op) -> None:
    """``delays.png``: the delays at each detector's operating point, middle magnitude."""
    import matplotlib.pyplot as plt

    colors = _colors()
    # Delays at each detector's operating point (pooled FA <= 1e-3), middle magnitude.
    fig, grid = plt.subplots(2, 3, figsize=(7.2, 4.2), layout="constrained")
    axes = grid.ravel()
    for ax, att in zip(axes, ATT_ORDER):
        m = sorted(mags[att])[1]
        data = []
        for det in DET_ORDER:
            rows = pts[(det, att, m)][4][op[det][0]]
            d = [r["delay"] for r in rows if r["delay"] >= 0]
            data.append(d if d else [np.nan])
        bp = ax.boxplot(data, showfliers=True, patch_artist=True, widths=0.6, medianprops={"color": "k"})
        for patch, det in zip(bp["boxes"], DET_ORDER):
            patch.set_facecolor(colors[det])
            patch.set_alpha(0.5)
        ax.set_xticks(range(1, len(DET_ORDER) + 1), DET_ORDER)
        ax.set_title(f"{att} {m:g} {UNITS[number[att]]}")
        ax.set_ylabel("detection delay [s]")
    axes[-1].axis("off")
    axes[-1].text(0.5, 0.5, "at each detector's operating point\n(attack-free false alarms <= 1e-3\n"
                  "per agent-step), middle magnitude;\ndraws never detected are left out",
                  ha="center", va="center", fontsize=7, transform=axes[-1].transAxes)
    save_figure(fig, out / "delays.png", dpi=200)
    plt.close(fig)


def _restoration_figure(out: Path, mags, number, rest_rows) -> None:
    """``restoration.png``: restoration under ``cl_gain`` per detector and magnitude."""
    import matplotlib.pyplot as plt

    colors = _colors()
    racc = defaultdict(list)
    for r in rest_rows:
        racc[(r["detector"], r["attack"], r["magnitude"])].append(r)
    fig, grid = plt.subplots(2, 3, figsize=(7.2, 4.2), layout="constrained")
    axes = grid.ravel()
    for ax, att in zip(axes, ATT_ORDER):
        ms = sorted(mags[att])
        w = 0.2
        for j, det in enumerate(DET_ORDER):
            v = [np.mean([r["restoration"] for r in racc[(det, att, m)]]) for m in ms]
            ax.bar(np.arange(len(ms)) + (j - 1.5) * w, v, w, color=colors[det], label=det)
        ax.set_xticks(range(len(ms)), [f"{m:g}" for m in ms])
        ax.set_title(f"{att} ({UNITS[number[att]]})")
        ax.set_ylabel("restoration $R_s$ [s]")
    axes[-1].axis("off")
    axes[-1].legend(*axes[0].get_legend_handles_labels(), loc="center", frameon=False,
                    title="mode cl_gain, mean over draws")
    save_figure(fig, out / "restoration.png", dpi=200)
    plt.close(fig)


def draw_figures(out: Path, pts, mags, number, rest_rows, op) -> None:
    """``roc.png``, ``delays.png`` and ``restoration.png`` in the shipped style (7.2 in wide)."""
    from jaxtvfc.views.style import context

    with context():
        _roc_figure(out, pts, mags, number)
        _delays_figure(out, pts, mags, number, op)
        _restoration_figure(out, mags, number, rest_rows)


def write(out: Path) -> None:
    """Rewrite the figures and ``tables.md`` of the study's folder ``out`` from its data files."""
    roc_rows, rest_rows = _load(out)
    pts = roc_points(roc_rows)
    mags = defaultdict(set)
    number = {}
    for r in roc_rows:
        mags[r["attack"]].add(r["magnitude"])
        number[r["attack"]] = r["number"]
    op = {det: operating_point(pts, det) for det in DET_ORDER}
    draw_figures(out, pts, mags, number, rest_rows, op)
    racc = defaultdict(list)
    for r in rest_rows:
        racc[(r["detector"], r["attack"], r["magnitude"])].append(r)

    # Tables.
    lines = ["## Operating points (largest threshold grid point with attack-free false-alarm rate <= 1e-3 "
             "per agent-step)", "",
             "| detector | threshold | measured false-alarm rate |", "|---|---|---|"]
    for det in DET_ORDER:
        i, fa = op[det]
        t = pts[(det, "additive", sorted(mags["additive"])[0])][0][i]
        lines.append(f"| {det} | {t:.4g} | {fa[i]:.2e} |")
    lines += ["", "## Detection probability within 1 s / by the end of the run (7 s), at the operating point "
              "(median delay [s])", "",
              "| attack | magnitude | " + " | ".join(DET_ORDER) + " |", "|---|---|" + "---|" * len(DET_ORDER)]
    for att in ATT_ORDER:
        for m in sorted(mags[att]):
            cells = []
            for det in DET_ORDER:
                rows = pts[(det, att, m)][4][op[det][0]]
                pd = np.mean([r["detected"] for r in rows])
                d = [r["delay"] for r in rows if r["delay"] >= 0]
                ever = np.mean([r["detected_ever"] for r in rows])
                cells.append(f"{pd:.2f} / {ever:.2f} ({np.median(d):.2f})" if d else f"{pd:.2f} / {ever:.2f} (–)")
            lines.append(f"| {att} | {m:g} {UNITS[number[att]]} | " + " | ".join(cells) + " |")
    lines += ["", "## Restoration under cl_gain (mean R_s [s] over draws; `modified_restoration` in brackets; "
              "`det` = fraction of draws whose attacked agent was alarmed)", "",
              "| attack | magnitude | " + " | ".join(DET_ORDER) + " |", "|---|---|" + "---|" * len(DET_ORDER)]
    for att in ATT_ORDER:
        for m in sorted(mags[att]):
            cells = []
            for det in DET_ORDER:
                rs = racc[(det, att, m)]
                cells.append(f"{np.mean([r['restoration'] for r in rs]):.3f} "
                             f"[{np.mean([r['modified_restoration'] for r in rs]):.4f}] "
                             f"det {np.mean([r['detected'] for r in rs]):.2f}")
            lines.append(f"| {att} | {m:g} {UNITS[number[att]]} | " + " | ".join(cells) + " |")
    if (out / "false_alarms.json.gz").exists():
        lines += [""] + false_alarm_table(_read(out, "false_alarms"))
    from jaxtvfc import io

    io.atomic_write_text(out / "tables.md", "\n".join(lines) + "\n")
    print((out / "tables.md").read_text())


if __name__ == "__main__":
    write(Path(sys.argv[1] if len(sys.argv) > 1 else "results/detectors"))
