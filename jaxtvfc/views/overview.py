"""The figure of one run (host side; ``jaxtvfc run``), drawn in the shipped style (:mod:`jaxtvfc.views.style`).

:func:`overview` is the figure of ``jaxtvfc run``: one glance should say what happened. Every
agent keeps one colour in every panel and one legend names them (attacked agents marked); attacked
agents are drawn on top, thicker, the others thinner and lighter so that overlapping healthy
traces do not hide the attacked one; attack windows are shaded on every time axis; the index axis
is zoomed to the data; a panel with nothing to show says so in words instead of staying blank.
Figures are saved atomically and deterministically (:func:`jaxtvfc.io.save_figure`).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D

from jaxtvfc.io import save_figure
from jaxtvfc.views.style import PALETTE, agent_color, styled, tag_png

AGENT_COLORS = list(PALETTE)
"""The agents' colours (the shipped style's colour-blind-safe cycle; :func:`agent_color`)."""


def _shade(ax, scenario, label=True):
    """Shade every attacked agent's window on a time axis: clipped to the run, empty ones skipped."""
    p = scenario.params
    on = np.asarray(p.attack_on) > 0
    for i in np.nonzero(on)[0]:
        t0 = float(max(p.attack_t_start[i], 0.0))
        t1 = float(min(p.attack_t_end[i], scenario.config.duration))
        if t1 > t0:
            ax.axvspan(t0, t1, color=agent_color(int(i)), alpha=0.12, lw=0,
                       label=f"attack on agent {i + 1}" if label else None)


def _no_data(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=7, color="0.35",
            wrap=True)
    ax.set_xticks([])
    ax.set_yticks([])


def _zoom(ax, *series, lo_floor=None, hi_cap=None, min_span=1e-3) -> None:
    """Set the y-limits to the finite data of ``series`` (5 % margin, at least ``min_span`` wide)."""
    vals = np.concatenate([np.asarray(s, float).ravel() for s in series])
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return
    lo, hi = float(vals.min()), float(vals.max())
    span = max(hi - lo, min_span)
    mid = 0.5 * (lo + hi)
    lo, hi = mid - 0.55 * span, mid + 0.55 * span
    if lo_floor is not None:
        lo = max(lo, lo_floor)
    if hi_cap is not None:
        hi = min(hi, hi_cap)
    ax.set_ylim(lo, hi)


def _per_agent(ax, t, y, attacked, log=False):
    """One line per agent: attacked agents on top and thicker, the others thin and light."""
    for i in range(y.shape[1]):
        yi = np.asarray(y[:, i], float)
        if log:
            yi = np.maximum(yi, 1e-12)
        hit = bool(attacked[i])
        ax.plot(t, yi, color=agent_color(i), lw=1.6 if hit else 0.7, alpha=1.0 if hit else 0.5,
                zorder=3 if hit else 2)
    if log:
        ax.set_yscale("log")
        pos = np.asarray(y, float)[1:]
        pos = pos[np.isfinite(pos) & (pos > 0)]
        if pos.size:  # zoom past the exact zeros of the first steps
            ax.set_ylim(max(float(np.percentile(pos, 0.5)) / 3, float(pos.min())), float(pos.max()) * 3)


def _trajectories(ax, pos, des, attacked, N: int) -> None:
    """Trajectories (xy), zoomed to the desired motion when an agent runs away."""
    for i in range(N):
        hit = bool(attacked[i])
        ax.plot(pos[:, i, 0], pos[:, i, 1], lw=1.2 if hit else 0.7, color=agent_color(i), alpha=1.0 if hit else 0.75,
                zorder=3 if hit else 2)
        # desired motion on top, dark and dotted, so it shows where the agents track it
        ax.plot(des[:, i, 0], des[:, i, 1], lw=0.8, ls=(0, (1, 1.5)), color="k", alpha=0.75, zorder=5)
        ax.plot(*pos[0, i, :2], "o", ms=3, color=agent_color(i), zorder=6)
    lo, hi = np.nanmin(des[..., :2], axis=(0, 1)), np.nanmax(des[..., :2], axis=(0, 1))
    plo, phi = np.nanmin(pos[..., :2], axis=(0, 1)), np.nanmax(pos[..., :2], axis=(0, 1))
    size = float(np.max(hi - lo)) or 1.0
    if np.any(plo < lo - 2 * size) or np.any(phi > hi + 2 * size):
        ax.set_xlim(lo[0] - 0.5 * size, hi[0] + 0.5 * size)
        ax.set_ylim(lo[1] - 0.5 * size, hi[1] + 0.5 * size)
        ax.text(0.02, 0.97, "zoomed to the desired motion:\nsome agents leave the view", transform=ax.transAxes,
                va="top", fontsize=6, color="0.3")
    else:
        ax.set_aspect("equal", adjustable="datalim")
    ax.set(xlabel="x [m]", ylabel="y [m]", title="trajectories")
    ax.legend(handles=[Line2D([], [], color="k", ls=(0, (1, 1.5)), lw=0.8, label="desired $h_i$"),
                       Line2D([], [], color="0.3", marker="o", ls="none", ms=3, label="start")],
              loc="lower right", fontsize=6)


def _index(ax, scenario, t, traj) -> None:
    """The index and its attack-free twin, zoomed to the data."""
    index, ref = np.asarray(traj.index), np.asarray(traj.index_ref)
    _shade(ax, scenario)
    ax.plot(t, index, color="k", lw=1.3, label="index I", zorder=3)
    if scenario.config.reference_twin:
        ax.plot(t, ref, color="0.45", ls="--", lw=0.9, label="attack-free twin I_ref", zorder=2)
        _zoom(ax, index, ref, lo_floor=-0.02, hi_cap=1.02)
    else:
        _zoom(ax, index, lo_floor=-0.02, hi_cap=1.02)
    ax.set(xlabel="t [s]", ylabel="I", title="performance index (eq:perf:index)")
    ax.legend(fontsize=6, loc="best")


def _detector(ax, scenario, t, traj, attacked) -> None:
    """The detector statistic per agent with its threshold (``eq:KLD``)."""
    cfg, p = scenario.config, scenario.params
    _shade(ax, scenario, label=False)
    kl = np.asarray(traj.kl)
    if cfg.mode.uses_estimate or cfg.mode.tunes_gain or np.any(kl > 0):
        _per_agent(ax, t, np.maximum(kl, 1e-6), attacked, log=True)
        ax.axhline(float(p.chi), color="k", ls="--", lw=0.9, label="threshold chi")
        ax.legend(fontsize=6, loc="upper left")
    else:
        _no_data(ax, "the detector statistic is not used in mode none\n(all zero)")
    ax.set(xlabel="t [s]", ylabel="D_KL", title="detector statistic (eq:KLD)")


def _per_agent_panel(ax, scenario, t, traj, attacked, field: str, label: str, ylim) -> None:
    """One recorded per-agent field (GPS quality, tuned gain) against time."""
    _shade(ax, scenario, label=False)
    y = np.asarray(getattr(traj, field))
    _per_agent(ax, t, y, attacked)
    if ylim:
        ax.set_ylim(*ylim)
    else:
        _zoom(ax, y, lo_floor=None, min_span=0.1 * max(float(np.nanmax(np.abs(y))), 1e-3))
    if np.nanmax(y) - np.nanmin(y) < 1e-12:
        ax.text(0.5, 0.9, "constant: every agent at the same value", ha="center", transform=ax.transAxes,
                fontsize=6.5, color="0.35")
    ax.set(xlabel="t [s]", ylabel=field, title=label)


def _agent_legend(fig, attacked, N: int) -> int:
    """One legend naming the agents (attacked ones marked; at most 12 named); returns its entries."""
    shown = [i for i in range(N) if N <= 12 or attacked[i]]
    handles = [Line2D([], [], color=agent_color(i), lw=1.6 if attacked[i] else 1.0,
                          label=f"agent {i + 1}" + (" (attacked)" if attacked[i] else "")) for i in shown]
    if len(shown) < N:
        handles.append(Line2D([], [], color="0.5", lw=0.9, label=f"{N - len(shown)} other agents (thin)"))
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6), fontsize=6.5, frameon=False)
    return len(handles)


@styled
def overview(scenario, traj, path, summary=None) -> None:
    """Trajectories, index, tracking error, KL (with threshold), beta and kappa_g of one run.

    Args:
        scenario: the :class:`~jaxtvfc.scenario.Scenario` that ran.
        traj: its recorded :class:`~jaxtvfc.StepOut` (host arrays; ``None`` or zero records give
            a figure that says so).
        path: the PNG to write.
        summary: the run's :class:`~jaxtvfc.metrics.Summary` (host arrays; optional), for the
            divergence note.
    """
    cfg = scenario.config
    N = cfg.n_agents
    attacked = np.asarray(scenario.params.attack_on) > 0
    t = np.asarray(traj.time) if traj is not None else np.zeros(0)
    fig, axes = plt.subplots(2, 3, figsize=(7.2, 4.8))
    title = f"{scenario.name}: mode {cfg.mode.value}, {N} agents, {cfg.duration:g} s"
    if t.size < 2:
        for ax in axes.ravel():
            _no_data(ax, "no recorded steps\n(record_every = 0 or longer than the run)")
        fig.suptitle(title)
        save_figure(fig, Path(path), dpi=200)
        plt.close(fig)
        return
    assert traj is not None  # t has >= 2 records
    pos, des = np.asarray(traj.position), np.asarray(traj.desired)
    _trajectories(axes[0, 0], pos, des, attacked, N)
    _index(axes[0, 1], scenario, t, traj)
    ax = axes[0, 2]  # tracking error per agent
    _shade(ax, scenario, label=False)
    _per_agent(ax, t, np.linalg.norm(pos - des, axis=-1), attacked, log=True)
    ax.set(xlabel="t [s]", ylabel="|x_i - h_i| [m]", title="tracking error per agent")
    _detector(axes[1, 0], scenario, t, traj, attacked)
    _per_agent_panel(axes[1, 1], scenario, t, traj, attacked, "beta", "GPS quality beta (eq:beta)", (-0.05, 1.05))
    _per_agent_panel(axes[1, 2], scenario, t, traj, attacked, "kappa_g", f"global gain kappa_g (mode {cfg.mode.value})",
                     None)
    for ax in axes.ravel()[1:]:
        ax.set_xlim(float(t[0]), float(t[-1]))
        ax.grid(alpha=0.3)
    if summary is not None and bool(np.asarray(summary.diverged)):
        title += f"; diverged at t = {float(summary.diverged_time):.2f} s (state frozen, index 0 after)"
    n_handles = _agent_legend(fig, attacked, N)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.07 if n_handles > 6 else 0.045, 1, 0.97))
    save_figure(fig, Path(path), dpi=200)
    if Path(path).suffix.lower() == ".png":
        tag_png(path, f"overview of the run: {title}")  # the report page's caption
    plt.close(fig)
