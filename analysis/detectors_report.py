"""Figures and tables of the detectors x attacks study (:mod:`analysis.detectors_study`).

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
        acc[(r["mode"], r["alpha"])].append(r)
    lines = ["## False alarms with rejections active (attack-free, NIS at the design alpha)", "",
             "Mode `none`: an alarm changes nothing (rejections off); mode `cl`: an alarm rejects the GPS update "
             f"and the estimate falls back on the neighbours (Algorithm 1). {len(next(iter(acc.values())))} "
             "independent 10 s runs of 6 agents per cell; interval: 95 % Student t over the runs' rates "
             "(run-to-run spread), beside the binomial interval that treats every agent-step as independent.", "",
             "| mode | alpha | measured rate [95 % CI, runs] | binomial 95 % CI | variance factor | "
             "P(alarm, given an alarm of the agent the step before) |", "|---|---|---|---|---|---|"]
    for (mode, alpha), rs in sorted(acc.items(), key=lambda kv: (kv[0][0] != "none", kv[0][1])):
        rate = np.array([r["alarms"] / r["agent_steps"] for r in rs])
        m, lo, hi = mean_interval(rate)
        n = sum(r["agent_steps"] for r in rs)
        p = sum(r["alarms"] for r in rs) / n
        se = np.sqrt(p * (1 - p) / n) * scipy.stats.norm.ppf(0.975)  # the binomial (normal) half-width
        binom_var = p * (1 - p) / rs[0]["agent_steps"]
        factor = rate.var(ddof=1) / binom_var if binom_var > 0 else float("nan")
        prior = sum(r["prior_alarms"] for r in rs)
        cond = sum(r["after_alarm"] for r in rs) / prior if prior else float("nan")
        lines.append(f"| {mode} | {alpha:g} | {m:.3g} [{lo:.3g}, {hi:.3g}] | [{p - se:.3g}, {p + se:.3g}] | "
                     f"{factor:.3g} | {cond:.3g} |")
    return lines


def write(out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    roc_rows, rest_rows = _load(out)
    pts = roc_points(roc_rows)
    mags = defaultdict(set)
    number = {}
    for r in roc_rows:
        mags[r["attack"]].add(r["magnitude"])
        number[r["attack"]] = r["number"]
    colors = dict(zip(DET_ORDER, ("C0", "C1", "C2", "C3")))
    styles = (":", "--", "-")

    # ROC curves: one panel per attack kind.
    fig, axes = plt.subplots(1, len(ATT_ORDER), figsize=(4 * len(ATT_ORDER), 3.6), sharey=True)
    for ax, att in zip(axes, ATT_ORDER):
        for det in DET_ORDER:
            for m, ls in zip(sorted(mags[att]), styles):
                _, fa, pd, _, _ = pts[(det, att, m)]
                ax.plot(np.maximum(fa, 1e-6), pd, ls, color=colors[det], marker=".",
                        label=(det if ls == "-" else None) if att == ATT_ORDER[0] else None)
        ax.set_xscale("log")
        ax.set_xlim(8e-7, 1.2)
        ax.set_title(f"{att}: {number[att]} = " + ", ".join(f"{m:g}" for m in sorted(mags[att]))
                     + f" {UNITS[number[att]]}", fontsize=8)
        ax.set_xlabel("false-alarm rate per agent-step (H0)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("P(detected within 1 s)")
    fig.legend(loc="lower center", ncol=4, fontsize=8, frameon=False,
               title="colour: detector; dotted / dashed / solid: small / middle / large magnitude "
                     "(rates below 1e-6 drawn at 1e-6)", title_fontsize=8)
    fig.tight_layout(rect=(0, 0.14, 1, 1))
    save_figure(fig, out / "roc.png", dpi=110)
    plt.close(fig)

    # Delays at each detector's operating point (pooled FA <= 1e-3), middle magnitude.
    op = {det: operating_point(pts, det) for det in DET_ORDER}
    fig, axes = plt.subplots(1, len(ATT_ORDER), figsize=(4 * len(ATT_ORDER), 3.2))
    for ax, att in zip(axes, ATT_ORDER):
        m = sorted(mags[att])[1]
        data = []
        for det in DET_ORDER:
            rows = pts[(det, att, m)][4][op[det][0]]
            d = [r["delay"] for r in rows if r["delay"] >= 0]
            data.append(d if d else [np.nan])
        ax.boxplot(data, showfliers=True)
        ax.set_xticks(range(1, len(DET_ORDER) + 1), DET_ORDER, fontsize=8)
        ax.set_title(f"{att} {m:g} {UNITS[number[att]]}", fontsize=9)
        ax.set_ylabel("detection delay [s]")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, out / "delays.png", dpi=110)
    plt.close(fig)

    # Restoration under cl_gain.
    racc = defaultdict(list)
    for r in rest_rows:
        racc[(r["detector"], r["attack"], r["magnitude"])].append(r)
    fig, axes = plt.subplots(1, len(ATT_ORDER), figsize=(4 * len(ATT_ORDER), 3.2))
    for ax, att in zip(axes, ATT_ORDER):
        ms = sorted(mags[att])
        w = 0.2
        for j, det in enumerate(DET_ORDER):
            v = [np.mean([r["restoration"] for r in racc[(det, att, m)]]) for m in ms]
            ax.bar(np.arange(len(ms)) + (j - 1.5) * w, v, w, color=colors[det], label=det if att == ATT_ORDER[0] else None)
        ax.set_xticks(range(len(ms)), [f"{m:g}" for m in ms])
        ax.set_title(f"{att} ({UNITS[number[att]]})", fontsize=9)
        ax.set_ylabel("restoration R_s [s]")
        ax.grid(alpha=0.3)
    fig.legend(loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    save_figure(fig, out / "restoration.png", dpi=110)
    plt.close(fig)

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
