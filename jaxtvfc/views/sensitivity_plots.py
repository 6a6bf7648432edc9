"""Figures of the sensitivity tools (``jaxtvfc attack-search``, ``jaxtvfc sobol``, the README study).

Host side only (matplotlib); each function returns a Figure the caller saves, drawn in the shipped
style (:mod:`jaxtvfc.views.style`) at a paper's width.
"""

from __future__ import annotations

import numpy as np

from jaxtvfc.views.style import styled


def _plt():
    import matplotlib.pyplot as plt

    return plt


@styled
def attack_search_figure(result, reference: dict, dt: float, stealth: float):
    """Profile per axis; the agent's statistic D / chi per step for the found, additive and ramp attacks."""
    plt = _plt()
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(7.2, 3.2), layout="constrained")
    for c in range(result.knots.shape[1]):
        a0.plot(result.times, result.knots[:, c], marker="o", label="xyz"[c])
    a0.set_xlabel("t [s]")
    a0.set_ylabel("bias b(t) [m]")
    a0.set_title("found profile (piecewise linear)")
    a0.legend()
    t = np.arange(result.kl_trace.size) * dt
    a1.semilogy(t, np.maximum(result.kl_trace / result.chi, 1e-6), label=f"found (damage {result.damage:.3g})")
    for name, (dmg, _, det, kl) in reference.items():
        a1.semilogy(t, np.maximum(kl / result.chi, 1e-6), alpha=0.7,
                    label=f"{name}, same peak (damage {dmg:.3g}{', detected' if det else ''})")
    a1.axhline(1.0, color="k", lw=1, label="χ")
    a1.axhline(stealth, color="k", lw=1, ls="--", label=f"{stealth:g} χ")
    a1.set_xlabel("t [s]")
    a1.set_ylabel("D / χ (attacked agent)")
    # Below the axes: inside, every corner holds a curve or the chi lines.
    a1.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2, fontsize=6, frameon=False)
    return fig


@styled
def sobol_figure(rows):
    """Sobol S1 and ST (with SALib's 95 % confidence) beside the local elasticities."""
    plt = _plt()
    keys = [r["key"] for r in rows]
    x = np.arange(len(keys))
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(7.2, 3.0), layout="constrained")
    a0.bar(x - 0.2, [r["S1"] for r in rows], 0.4, yerr=[r["S1_conf"] for r in rows], label="S1")
    a0.bar(x + 0.2, [r["ST"] for r in rows], 0.4, yerr=[r["ST_conf"] for r in rows], label="ST")
    a0.set_xticks(x, keys, rotation=20, fontsize=8)
    a0.set_title("global: Sobol indices (SALib)")
    a0.legend()
    a1.bar(x, [r["elasticity"] for r in rows], 0.5, color="C2")
    a1.set_xticks(x, keys, rotation=20, fontsize=8)
    a1.set_title("local: d log J / d log p at the centre")
    a1.axhline(0.0, color="k", lw=0.8)
    return fig


@styled
def sensitivity_figure(rep: dict):
    """Elasticities of one ``jaxtvfc sensitivity`` report (with their 95 % intervals over seeds)."""
    plt = _plt()
    rows = rep["rows"]
    x = np.arange(len(rows))
    e = np.array([r["elasticity"] for r in rows])
    lo = np.array([r["elasticity_lo"] for r in rows])
    hi = np.array([r["elasticity_hi"] for r in rows])
    fig, ax = plt.subplots(figsize=(4.5, 2.8), layout="constrained")
    ax.bar(x, e, 0.5, yerr=[e - lo, hi - e])
    ax.set_xticks(x, [r["input"] for r in rows], rotation=20, fontsize=8)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_ylabel(f"d log J / d log p, J = {rep['objective']}")
    ax.set_title(f"{rep['scenario']}: {rep['mode']} mode, {rep['seeds']} seed(s)")
    return fig
