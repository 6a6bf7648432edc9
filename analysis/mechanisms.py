"""The mechanisms study: detectors x attack zoo, from the sweep's table.

    jaxtvfc sweep sweeps/studies/mechanisms.toml --out results/sweeps/mechanisms
    python -m analysis.mechanisms results/sweeps/mechanisms --out results/mechanisms

Reads the sweep's ``table.parquet`` (public: :func:`jaxtvfc.views.table.load`), aggregates each
(attack, detector) cell over its draws with :func:`jaxtvfc.tables.mean_interval` (mean and 95 %
Student-t interval of the mean; the detected fraction with Wilson's 95 % score interval), and writes ``tables.md`` (every metric with its interval) and
``mechanisms.png`` (which detector wins where: the mean restoration loss R_s per cell, the lowest
of each attack outlined). ``REPORT.md`` beside them is written by hand from ``tables.md``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

METRICS = (
    ("detected", "detected (agent 1)", "{:.2f}"),
    ("detection_delay", "detection delay [s] (detected draws)", "{:.3f}"),
    ("false_alarm_rate", "false-alarm rate [per agent-step]", "{:.2e}"),
    ("restoration", "restoration loss R_s [s]", "{:.3f}"),
    ("time_to_recover", "time to recover [s]", "{:.2f}"),
)
DETECTORS = ("kl", "nis", "nis_window", "cusum", "sprt")


def cells(table) -> dict:
    """``(attack, detector, metric) -> (mean, lo, hi, n)`` over the draws (NaN delays dropped)."""
    from jaxtvfc.tables import mean_interval

    out = {}
    for (attack, det), g in table.groupby(["attack[0].kind", "detector.kind"], sort=False):
        for m, _, _ in METRICS:
            col = "detection_delay[1]" if m == "detection_delay" else ("detected[1]" if m == "detected" else m)
            x = np.asarray(g[col], dtype=float)
            x = x[np.isfinite(x)]
            if m == "detected":  # a fraction: Wilson's score interval (scipy), not a t interval
                from scipy.stats import binomtest

                ci = binomtest(int(x.sum()), int(x.size)).proportion_ci(0.95, method="wilson")
                mean, lo, hi = float(x.mean()), ci.low, ci.high
            else:
                mean, lo, hi = mean_interval(x) if x.size else (np.nan, np.nan, np.nan)
            out[(attack, det, m)] = (float(mean), float(lo), float(hi), int(x.size))
    return out


def markdown(c: dict, attacks: list) -> str:
    """One table per metric: rows attacks, columns detectors, ``mean [lo, hi]`` (n when not all draws)."""
    lines = []
    for m, title, fmt in METRICS:
        lines += [f"### {title}", "", "| attack | " + " | ".join(DETECTORS) + " |",
                  "|---|" + "---|" * len(DETECTORS)]
        for a in attacks:
            row = []
            for d in DETECTORS:
                mean, lo, hi, n = c[(a, d, m)]
                if not np.isfinite(mean):
                    row.append("–")
                    continue
                txt = fmt.format(mean) + (f" [{fmt.format(lo)}, {fmt.format(hi)}]" if np.isfinite(lo) else "")
                row.append(txt + (f" (n={n})" if m == "detection_delay" else ""))
            lines.append(f"| {a} | " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


def figure(c: dict, attacks: list, path: Path) -> None:
    """Mean restoration loss per (attack, detector); the lowest of each attack outlined."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from jaxtvfc.views import style
    from jaxtvfc.views.figure import save_figure

    with style.context():
        R = np.array([[c[(a, d, "restoration")][0] for d in DETECTORS] for a in attacks])
        D = np.array([[c[(a, d, "detected")][0] for d in DETECTORS] for a in attacks])
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        im = ax.imshow(R, cmap="viridis_r", aspect="auto")
        for i in range(len(attacks)):
            for j in range(len(DETECTORS)):
                ax.text(j, i, f"{R[i, j]:.2f} s\n{D[i, j]:.0%}", ha="center", va="center", fontsize=7,
                        color="white" if R[i, j] > 0.6 * np.nanmax(R) else "black")
            j = int(np.nanargmin(R[i]))
            ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, lw=2.0, ec=style.PALETTE[3]))
        ax.set_xticks(range(len(DETECTORS)), DETECTORS)
        ax.set_yticks(range(len(attacks)), attacks)
        ax.set_xlabel("detector (sprt: example plug-in)")
        ax.set_ylabel("attack on agent 1, 3-8 s")
        fig.colorbar(im, ax=ax, label="mean restoration loss R_s [s]")
        ax.set_title("Which detector wins where (lower R_s is better; outlined: lowest; % = detected)", fontsize=8)
        fig.tight_layout()
        save_figure(fig, path)  # PNG + PDF, deterministic bytes, the style's width, title tagged
        plt.close(fig)


def main(argv=None) -> None:
    """Write ``tables.md`` and ``mechanisms.png`` of a mechanisms sweep's run directory."""
    ap = argparse.ArgumentParser(prog="python -m jaxtvfc.analysis.mechanisms", description=__doc__.split("\n")[0])
    ap.add_argument("run", help="the sweep's run directory (results/sweeps/mechanisms)")
    ap.add_argument("--out", default="results/mechanisms")
    args = ap.parse_args(argv)
    from jaxtvfc.views.table import load

    table, _ = load(args.run)
    attacks = list(dict.fromkeys(table["attack[0].kind"]))
    c = cells(table)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    head = (f"<!-- generated by python -m jaxtvfc.analysis.mechanisms {args.run} --out {args.out}; "
            f"{len(table)} runs, {int(table['draw'].nunique())} draws per cell -->\n\n")
    (out / "tables.md").write_text(head + markdown(c, attacks))
    figure(c, attacks, out / "mechanisms.png")


if __name__ == "__main__":
    main()
