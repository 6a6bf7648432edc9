"""Figures of ``jaxtvfc paper`` (host side, matplotlib): the paper's panels, readable at a glance.

Every ``fig_*`` function takes the loaded scenarios and the in-memory results of
:func:`jaxtvfc.analysis.paper.run_groups` and writes ``<name>.png`` and ``<name>.pdf``, sized for a
two-column paper (7.2 in wide) in the shipped style (:mod:`jaxtvfc.views.style`). Noisy cases
are drawn as the mean over seeds with a 2.5-97.5 % band. Rules that make each point visible:

* **Shading only where it belongs.** An attack window every attacked case of a panel shares is
  shaded over the whole height; a window only some cases have is a strip along the top in the
  colour of the case it belongs to, named in the legend (:func:`shade_cases`).
* **Zoomed insets where curves coincide** at the scale of the main axis (Figs. 9, 13, 15): the
  inset's y-range is fitted to the curves it shows, and the zoomed region is outlined.
* **Healthy agents pooled.** Per-agent panels (Figs. 10-12, 16) draw each attacked agent in its
  colour and the unattacked agents as one grey mean with one band over seeds and agents, so the
  per-seed noise of six agents does not swamp the attacked ones.
* **Every mark in a legend**, and a note in words where a curve shows nothing (Fig. 16, agent 4).

Files are written by :func:`jaxtvfc.io.save_figure` (atomic, no dates: a rerun gives the same bytes).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D

from jaxtvfc.io import save_figure
from jaxtvfc.tables import mean_interval, t_half_width
from jaxtvfc.views.style import PALETTE, agent_color, fig_title, fit_width, styled, tag_png, tidy

DPI = 200
WIDTH = 7.2  # inches: a two-column paper's full width
MODE_COLORS = {"none": PALETTE[3], "cl": PALETTE[0], "gain": PALETTE[1], "cl_gain": PALETTE[2]}
HEALTHY = "0.45"


def _save(fig, out: Path, name: str) -> str:
    """PNG and PDF, each written atomically with fixed metadata (same bytes on every run), at most
    7.2 in wide, the PNG tagged with the figure's title (the report page's caption)."""
    fit_width(fig)
    tidy(fig)
    for ext in ("png", "pdf"):
        save_figure(fig, out / f"{name}.{ext}", dpi=DPI)
    tag_png(out / f"{name}.png", fig_title(fig))
    plt.close(fig)
    return f"{name}.png"


def legend_below(fig, axes, ncol=4):
    """One figure legend below the panels (never over a curve) with every distinct label of ``axes``."""
    seen, handles, labels = set(), [], []
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in seen:
                seen.add(lab)
                handles.append(h)
                labels.append(lab)
    return fig.legend(handles, labels, loc="outside lower center", ncol=min(ncol, len(labels)), frameon=False)


def band(ax, t, y, color, label, lw=1.1, ls="-", alpha=0.2, zorder=2, ci=False):
    """Mean over seeds (axis 0) with a 2.5-97.5 % band (``ci``: the 95 % t interval of the mean
    instead); returns the mean."""
    y = np.asarray(y, dtype=float)
    mean = y.mean(axis=0)
    ax.plot(t, mean, color=color, lw=lw, ls=ls, label=label, zorder=zorder + 1)
    n = y.shape[0]
    if n > 1:
        if ci:
            _, lo, hi = mean_interval(y)
        else:
            lo, hi = np.percentile(y, [2.5, 97.5], axis=0)
        ax.fill_between(t, lo, hi, color=color, alpha=alpha, lw=0, zorder=zorder)
    return mean


def _windows(sc) -> set:
    """The attack windows of a scenario: {(agent, t0, t1)}, clipped to the run."""
    p = sc.params
    out = set()
    for i in np.nonzero(np.asarray(p.attack_on) > 0)[0]:
        t0 = float(max(p.attack_t_start[i], 0.0))
        t1 = float(min(p.attack_t_end[i], sc.config.duration))
        if t1 > t0:
            out.add((int(i), t0, t1))
    return out


def shade_cases(ax, cases) -> None:
    """Shade attack windows for the cases drawn on ``ax`` (see the module docstring).

    Args:
        ax: the time axis.
        cases: ``[(scenario, colour, label), ...]`` of the curves on the axis.
    """
    per = [(_windows(sc), color, label) for sc, color, label in cases]
    attacked = [w for w, _, _ in per if w]
    if not attacked:
        return
    shared = set.intersection(*attacked)
    for i, t0, t1 in sorted(shared):
        ax.axvspan(t0, t1, color=agent_color(i), alpha=0.12, lw=0, zorder=0, label=f"attack on {i + 1}")
    strips = [(w - shared, color, label) for w, color, label in per if w - shared]
    for k, (rest, color, label) in enumerate(strips):
        for i, t0, t1 in sorted(rest):
            top = 1.0 - 0.035 * k
            ax.axvspan(t0, t1, ymin=top - 0.03, ymax=top, color=color, alpha=0.75, lw=0, zorder=4,
                       label=f"attack on {i + 1} ({label} only)")


def _index_axes(ax, sc, title, ylim=None):
    ax.set(xlabel="t [s]", ylabel="index $I$", title=title, xlim=(0, sc.config.duration))
    if ylim:
        ax.set_ylim(*ylim)


def _fit_ylim(ax, t, curves, xlim, pad=0.12, top=None):
    """y-limits fitted to ``curves`` (arrays over ``t``) inside ``xlim``."""
    sel = (t >= xlim[0]) & (t <= xlim[1])
    vals = np.concatenate([np.asarray(c, float)[..., sel].ravel() for c in curves])
    vals = vals[np.isfinite(vals)]
    lo, hi = float(vals.min()), float(vals.max())
    span = max(hi - lo, 1e-4)
    hi = hi + pad * span if top is None else min(hi + pad * span, top)
    ax.set_ylim(lo - pad * span, hi)


def _inset(ax, bounds, t, series, xlim, title=None):
    """A zoomed inset: ``series`` = ``[(y (S, T), colour), ...]`` means and bands inside ``xlim``."""
    ins = ax.inset_axes(bounds)
    curves = []
    for y, color in series:
        y = np.asarray(y, float)
        band(ins, t, y, color, None, lw=0.9)
        curves.append(y.mean(axis=0))
        if y.shape[0] > 1:
            curves += list(np.percentile(y, [2.5, 97.5], axis=0))
    ins.set_xlim(*xlim)
    _fit_ylim(ins, t, curves, xlim)
    ins.tick_params(labelsize=5.5, length=1.5, pad=1)
    ins.grid(alpha=0.3)
    if title:
        ins.set_title(title, fontsize=6, pad=2)
    zoom = ax.indicate_inset_zoom(ins, edgecolor="0.35", lw=0.6)
    for c in getattr(zoom, "connectors", None) or ():
        c.set_visible(False)  # the outlined region is enough; connector lines cross the curves
    return ins


def _diff_inset(ax, bounds, t, a, b, xlim, color, title):
    """An inset of the paired difference ``a - b`` over seeds (same noise): mean and 95 % t interval
    of the mean, with the zero line; where two curves coincide this shows which is higher, and
    whether the gap is more than noise."""
    d = np.asarray(a, float) - np.asarray(b, float)
    n = d.shape[0]
    mean = d.mean(axis=0)
    half = t_half_width(d.std(axis=0, ddof=1), n) if n > 1 else np.zeros_like(mean)
    sel = (t >= xlim[0]) & (t <= xlim[1])
    peak = float(np.max(np.abs(mean[sel]) + half[sel])) or 1.0
    e = int(np.floor(np.log10(peak)))
    scale = 10.0 ** e
    ins = ax.inset_axes(bounds)
    ins.axhline(0.0, color="0.3", lw=0.6)
    ins.plot(t, mean / scale, color=color, lw=0.9)
    if n > 1:
        ins.fill_between(t, (mean - half) / scale, (mean + half) / scale, color=color, alpha=0.3, lw=0)
    ins.set_xlim(*xlim)
    _fit_ylim(ins, t, [(mean - half) / scale, (mean + half) / scale, np.zeros_like(mean)], xlim)
    ins.tick_params(labelsize=5.5, length=1.5, pad=1)
    unit = f" [$10^{{{e}}}$]" if e else ""
    ins.set_title(title + unit + (f"\nmean, 95 % CI over {n} seeds" if n > 1 else ""), fontsize=5.5, pad=2)
    return ins


def _snap_legend_handles():
    return [Line2D([], [], marker="o", ls="none", color="0.2", ms=3.5, label="agent position $x_i$"),
            Line2D([], [], marker="o", ls="none", mfc="none", mec="0.2", ms=5, label="desired position $h_i$"),
            Line2D([], [], ls="--", lw=0.7, color="0.5", label="sensing graph"),
            Line2D([], [], lw=0.8, color="0.2", alpha=0.6, label="trail (last 3 s)")]


def snapshot(ax, sc, traj, t_snap, seed=0, trail=3.0, title=None, desired=True):
    """Agents (dots), desired formation (open circles), sensing graph (dashed) and a trail, in xy."""
    t = traj["time"][0]
    k = int(np.argmin(np.abs(t - t_snap)))
    pos = traj["position"][seed]
    des = traj["desired"][seed]
    tr = (t >= t_snap - trail) & (t <= t[k])
    for i, j in sc.config.edges:
        ax.plot(pos[k, [i, j], 0], pos[k, [i, j], 1], ls="--", lw=0.6, color="0.55", zorder=1)
    for i in range(pos.shape[1]):
        c = agent_color(i)
        if trail > 0:
            ax.plot(pos[tr, i, 0], pos[tr, i, 1], lw=0.7, color=c, alpha=0.6, zorder=2)
        if desired:
            ax.plot(*des[k, i, :2], "o", mfc="none", mec=c, ms=5, mew=0.8, zorder=3)
        ax.plot(*pos[k, i, :2], "o", color=c, ms=3, zorder=4)
        ax.annotate(str(i + 1), pos[k, i, :2], fontsize=6, xytext=(2.5, 2.5), textcoords="offset points")
    ax.set(title=title or f"t = {t[k]:.0f} s", xlabel="x [m]", ylabel="y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.tick_params(labelsize=6)


@styled
def fig3(out, scen, res):
    """Fig. 3: index with snapshot times, and three trajectory snapshots, without/with attack."""
    times = (10.0, 25.0, 50.0)
    fig, axes = plt.subplots(2, 4, figsize=(WIDTH, 4.1), layout="constrained")
    for row, name, lab in ((0, "sim_fig3a_no_attack", "(a) no attack"), (1, "sim_fig3b_hybrid1", "(b) hybrid attack on agent 1")):
        sc = scen[name]
        tr = res[name]["traj"]
        src = res["sim_fig3b_hybrid1"]["traj"]  # positions: (a) is the twin of (b), not recorded
        ax = axes[row, 0]
        shade_cases(ax, [(sc, "k", lab[4:])])
        ax.plot(tr["time"][0], tr["index"][0], color="k", lw=1.0)
        for ts in times:
            ax.axvline(ts, ls="--", color="0.4", lw=0.6)
        _index_axes(ax, sc, f"Fig. 3{lab[1]}: {lab[4:]}")
        _fit_ylim(ax, tr["time"][0], [tr["index"][0]], (1.0, sc.config.duration), top=1.004)
        if row:
            ax.legend(loc="lower right")
        for c, ts in enumerate(times):
            if row == 0:
                snap = dict(src)
                snap["position"] = src["desired"]  # the attack-free twin tracks h to O(dt)
                snapshot(axes[row, c + 1], sc, snap, ts, title=f"t = {ts:.0f} s (no attack)",
                         desired=False)
            else:
                snapshot(axes[row, c + 1], sc, tr, ts)
    fig.legend(handles=_snap_legend_handles(), loc="outside lower center", ncol=4, frameon=False)
    return _save(fig, out, "fig3_index_snapshots")


@styled
def fig4(out, scen, res):
    """Fig. 4: index under different attacks (left: agent 1 alone; right: agents 1 and 4)."""
    fig, axes = plt.subplots(1, 2, figsize=(WIDTH, 2.7), layout="constrained")
    ref = res["sim_fig3a_no_attack"]["traj"]
    ax = axes[0]
    ax.plot(ref["time"][0], ref["index"][0], color="0.5", ls=":", label="no attack")
    cases = []
    for name, lab, c in (("sim_fig3b_hybrid1", "agent 1 hybrid", PALETTE[0]), ("sim_fig4l_additive1", "agent 1 additive", PALETTE[3])):
        tr = res[name]["traj"]
        ax.plot(tr["time"][0], tr["index"][0], color=c, label=lab)
        cases.append((scen[name], c, lab))
    shade_cases(ax, cases)
    _index_axes(ax, scen["sim_fig3b_hybrid1"], "Fig. 4 left: one attacked agent (from 15 s)", (0, 1.05))
    ax.legend(loc="lower left")
    ax = axes[1]
    tr = res["sim_fig4l_additive1"]["traj"]
    ax.plot(tr["time"][0], tr["index"][0], color="0.5", ls=":", label="agent 1 additive only")
    cases = [(scen["sim_fig4l_additive1"], "0.5", "agent 1 additive only")]
    for name, lab, c in (("sim_fig4r_add1_hybrid4", "+ agent 4 hybrid (25 s)", PALETTE[0]),
                         ("sim_fig4r_add1_unstable4", "+ agent 4 unstable $c_a$ = 5 (25 s)", PALETTE[4])):
        tr = res[name]["traj"]
        ax.plot(tr["time"][0], tr["index"][0], color=c, label=lab)
        cases.append((scen[name], c, lab))
        d = res[name]["summary"]["diverged_time"][0]
        if d > 0:
            ax.axvline(d, color=c, ls="--", lw=0.7)
            ax.annotate(f"diverged at {d:.1f} s\n(index := 0)", (d, 0.08), fontsize=6, color=c, xytext=(3, 0),
                        textcoords="offset points")
    shade_cases(ax, cases)
    _index_axes(ax, scen["sim_fig4r_add1_hybrid4"], "Fig. 4 right: agents 1 and 4 attacked", (0, 1.05))
    ax.legend(loc="upper right", bbox_to_anchor=(1.0, 0.9), fontsize=5.5)
    return _save(fig, out, "fig4_attack_comparison")


@styled
def fig9(out, scen, res):
    """Fig. 9: index under the resilient-operation attacks, modes none / cl / cl_gain (MC bands),
    with an inset zoomed to ``cl`` and ``cl_gain`` (both near I = 1 on the full axis)."""
    fig, axes = plt.subplots(1, 2, figsize=(WIDTH, 2.9), layout="constrained")
    for ax, kind, lab in ((axes[0], "unstable", "agent 4 unstable (text)"), (axes[1], "uhybrid", "agent 4 U-hybrid (caption)")):
        cases, zoom = [], []
        t = None
        for m in ("none", "cl", "cl_gain"):
            name = f"sim_res_{kind}_{m}"
            tr = res[name]["traj"]
            t = tr["time"][0]
            band(ax, t, tr["index"], MODE_COLORS[m], f"mode {m}")
            cases.append((scen[name], MODE_COLORS[m], f"mode {m}"))
            if m != "none":
                zoom.append((tr["index"], MODE_COLORS[m]))
        shade_cases(ax, cases)
        _index_axes(ax, scen[f"sim_res_{kind}_none"], f"Fig. 9: agent 1 additive 15-30 s,\n{lab} 25-40 s", (-0.02, 1.05))
        _diff_inset(ax, [0.5, 0.22, 0.47, 0.46], t, zoom[1][0], zoom[0][0], (10.0, float(t[-1])),
                    MODE_COLORS["cl_gain"], r"$I_{cl\_gain} - I_{cl}$ (same seeds)")
        ax.legend(loc="lower left")
    return _save(fig, out, "fig9_resilient_index")


def _per_agent(ax, sc, t, y, ylabel, title, log=False, hline=None, legend=True):
    """Attacked agents in their colours, the unattacked agents pooled into one grey curve; each the
    mean over seeds (and agents) with the 95 % interval of that mean (the per-seed spread of beta
    spans most of [0, 1] and would hide the curves)."""
    attacked = np.asarray(sc.params.attack_on) > 0
    y = np.asarray(y, float)
    if log:
        y = np.maximum(y, 1e-3)
    healthy = np.nonzero(~attacked)[0]
    if healthy.size:
        pooled = np.moveaxis(y[..., healthy], -1, 1).reshape(-1, y.shape[1])  # (seeds x agents, T)
        names = ", ".join(str(i + 1) for i in healthy)
        band(ax, t, pooled, HEALTHY, f"agents {names} (not attacked)", lw=0.9, alpha=0.25, ci=True)
    for i in np.nonzero(attacked)[0]:
        band(ax, t, y[..., i], agent_color(int(i)), f"agent {i + 1} (attacked)", lw=1.2, alpha=0.3, zorder=3, ci=True)
    if y.shape[0] > 1:
        ax.plot([], [], " ", label=f"mean of {y.shape[0]} seeds, 95 % CI")
    if hline is not None:
        ax.axhline(hline, color="k", ls="--", lw=0.8, label=r"threshold $\chi$")
    if log:
        ax.set_yscale("log")
    shade_cases(ax, [(sc, "k", sc.name)])
    ax.set(xlabel="t [s]", ylabel=ylabel, title=title, xlim=(0, sc.config.duration))
    if legend:
        ax.legend(loc="best", fontsize=5.5)


@styled
def fig10_12(out, scen, res):
    """Figs. 10-12: KL divergence (with chi), beta and kappa_g per agent."""
    names = []
    fig, axes = plt.subplots(1, 2, figsize=(WIDTH, 3.0), layout="constrained")
    for ax, m in zip(axes, ("cl", "cl_gain")):
        name = f"sim_res_unstable_{m}"
        tr, sc = res[name]["traj"], scen[name]
        _per_agent(ax, sc, tr["time"][0], tr["kl"], r"$D_{KL}$", f"Fig. 10: KL divergence, mode {m}", log=True,
                   hline=float(sc.params.chi), legend=False)
    legend_below(fig, axes)
    names.append(_save(fig, out, "fig10_kl"))
    for field, title, stem, ylabel in (("beta", "Fig. 11: GPS quality", "fig11_beta", r"$\beta$"),
                                       ("kappa_g", "Fig. 12: global gain", "fig12_kappa", r"$\kappa_g$")):
        fig, axes = plt.subplots(1, 2, figsize=(WIDTH, 3.0), layout="constrained")
        for ax, kind in zip(axes, ("unstable", "uhybrid")):
            name = f"sim_res_{kind}_cl_gain"
            tr, sc = res[name]["traj"], scen[name]
            _per_agent(ax, sc, tr["time"][0], tr[field], ylabel, f"{title} {ylabel} (cl_gain, agent 4 {kind})",
                       legend=False)
            if field == "beta":
                ax.set_ylim(-0.05, 1.05)
            else:
                ax.axvline(float(sc.params.t_tune), color="0.3", ls=":", lw=0.7, label="tuning starts")
        legend_below(fig, axes)
        names.append(_save(fig, out, stem))
    return names


@styled
def fig13(out, scen, res):
    """Fig. 13: Scenario 1, desired formations (top) and index, realism off / on (bottom), each
    with an inset zoomed to the resilient-mode (RO) curves."""
    fig = plt.figure(figsize=(WIDTH, 5.0), layout="constrained")
    gs = fig.add_gridspec(2, 6, height_ratios=(1.0, 1.35))
    tr0 = res["exp_s1_additive_none"]["traj"]
    sc0 = scen["exp_s1_additive_none"]
    for c, ts in enumerate((10.0, 20.0, 30.0)):
        ax = fig.add_subplot(gs[0, 2 * c : 2 * c + 2])
        snap = dict(tr0)
        snap["position"] = tr0["desired"]
        snapshot(ax, sc0, snap, ts, trail=0.0, title=f"desired formation, t = {ts:.0f} s", desired=False)
    labels = [("exp_s1_normal", "normal", "0.3"), ("exp_s1_additive_none", "additive, no RO", MODE_COLORS["none"]),
              ("exp_s1_additive_clgain", "additive, RO (cl_gain)", MODE_COLORS["cl_gain"]),
              ("exp_s1_add_unstable_clgain", "additive + unstable, RO", PALETTE[4])]
    for c, (suf, lab) in enumerate((("", "realism off"), ("_real", "realism on"))):
        ax = fig.add_subplot(gs[1, 3 * c : 3 * c + 3])
        cases, zoom, curves = [], [], []
        t = None
        for name, lbl, col in labels:
            tr = res[name + suf]["traj"]
            t = tr["time"][0]
            curves.append(band(ax, t, tr["index"], col, lbl))
            cases.append((scen[name + suf], col, lbl))
            if "RO" in lbl and "no RO" not in lbl or name == "exp_s1_normal":
                zoom.append((tr["index"], col))
        shade_cases(ax, cases)
        _index_axes(ax, scen["exp_s1_add_unstable_clgain" + suf], f"Fig. 13 / Table I: Scenario 1, {lab}")
        _fit_ylim(ax, t, curves, (0.0, float(t[-1])), pad=0.25, top=1.006)
        _inset(ax, [0.07, 0.07, 0.5, 0.5], t, zoom, (12.0, float(t[-1])), title="normal and RO cases (zoom)")
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncol=3)
    return _save(fig, out, "fig13_exp_s1")


def _agent4_note(sc, tr) -> str:
    """Why agent 4's beta and kappa_g show nothing in Scenario 2 (numbers from the run)."""
    p = sc.params
    i = 3
    t = tr["time"][0]
    t0 = float(p.attack_t_start[i])
    xi = np.linalg.norm(tr["xi"][:, :, i, :], axis=-1).mean(axis=0)
    k0, k1 = int(np.argmin(np.abs(t - t0))), len(t) - 1
    rate = float(p.sigma[i, 0, 0]) * (float(p.kappa_g[i]) * float(p.attack_ca[i]) - 1.0)
    beta_min = float(np.asarray(tr["beta"])[:, t >= t0, i].mean(axis=0).min())
    return (f"agent 4 (unstable, $c_a$ = {float(p.attack_ca[i]):g} from {t0:g} s): its error grows as "
            f"$e^{{{rate:.2g}\\,t}}$,\n$|\\xi_4|$ {xi[k0]:.1e} m $\\to$ {xi[k1]:.1e} m by {t[k1]:.0f} s: "
            f"too small to flag (mean $\\beta_4$ $\\geq$ {beta_min:.2f})")


@styled
def fig14_16(out, scen, res):
    """Figs. 14-16: Scenario 2 snapshots, index (normal vs attacked, zoomed) and beta / kappa_g."""
    name = "exp_s2_add_unstable_clgain"
    tr, sc = res[name]["traj"], scen[name]
    fig, axes = plt.subplots(2, 3, figsize=(WIDTH, 5.0), layout="constrained")
    for c, ts in enumerate((5.0, 20.0, 35.0)):
        t_end = min(ts, sc.config.duration - 0.1)
        snapshot(axes[0, c], sc, tr, t_end, trail=4.0, title=f"Fig. 14: t = {t_end:.0f} s (attacked, seed 0)")
    ax = axes[1, 0]
    nor = res["exp_s2_normal"]["traj"]
    t = tr["time"][0]
    m0 = band(ax, nor["time"][0], nor["index"], "0.3", "normal")
    m1 = band(ax, t, tr["index"], MODE_COLORS["cl"], "additive + unstable, RO")
    shade_cases(ax, [(scen["exp_s2_normal"], "0.3", "normal"), (sc, MODE_COLORS["cl"], "attacked")])
    _index_axes(ax, sc, "Fig. 15: Scenario 2 index")
    _fit_ylim(ax, t, [m0, m1, np.percentile(tr["index"], 2.5, axis=0)], (1.0, float(t[-1])), pad=0.3, top=1.004)
    _per_agent(axes[1, 1], sc, t, tr["beta"], r"$\beta$", r"Fig. 16: $\beta$ (Scenario 2)", legend=False)
    axes[1, 1].set_ylim(-0.05, 1.05)
    _per_agent(axes[1, 2], sc, t, tr["kappa_g"], r"$\kappa_g$", r"Fig. 16: $\kappa_g$ (Scenario 2)", legend=False)
    # One legend for the bottom row, below it (not over the curves), with the note on agent 4 as its title.
    leg = legend_below(fig, axes[1], ncol=4)
    leg.set_title(_agent4_note(sc, tr), prop={"size": 6})
    leg.get_title().set_color("0.2")
    return _save(fig, out, "fig14_16_exp_s2")


@styled
def fig_growth(out, scen, res, fit):
    """The unstable attack: log|xi_4| (mode none: exponential growth; cl_gain: contained)."""
    fig, axes = plt.subplots(1, 2, figsize=(WIDTH, 3.0), layout="constrained")
    ax = axes[0]
    name = "sim_res_unstable_none"
    tr, sc = res[name]["traj"], scen[name]
    t = tr["time"][0]
    xi = np.linalg.norm(tr["xi"][:, :, 3, :], axis=-1)
    for s in range(min(8, xi.shape[0])):
        ok = ~tr["diverged"][s]
        ax.semilogy(t[ok], np.maximum(xi[s, ok], 1e-8), lw=0.7, color=PALETTE[4], alpha=0.6,
                    label="seeds (first 8)" if s == 0 else None)
    rate, t0, y0 = fit["predicted"], fit["t_ref"], fit["xi_ref"]
    tt = np.linspace(t0 - 1.0, t0 + 1.5, 20)
    ax.semilogy(tt, y0 * np.exp(rate * (tt - t0)), "k--", lw=1.0, label=rf"$\sigma(\kappa_g c_a - 1)$ = {rate:.3g} /s")
    ax.set(xlabel="t [s]", ylabel=r"$|\xi_4|$ [m]", xlim=(20, min(35, sc.config.duration)),
           title=f"mode none: fitted growth {fit['mean']:.4g} /s ({fit['n']} seeds)")
    shade_cases(ax, [(sc, PALETTE[4], "none")])
    ax = axes[1]
    cases = []
    n_seeds = 1
    for m in ("cl", "cl_gain"):
        tr2 = res[f"sim_res_unstable_{m}"]["traj"]
        xi2 = np.linalg.norm(tr2["xi"][:, :, 3, :], axis=-1)
        n_seeds = xi2.shape[0]
        # The 95 % t interval of the mean over seeds (the per-seed spread spans a decade and hid the means).
        band(ax, t, np.log10(np.maximum(xi2, 1e-8)), MODE_COLORS[m], f"mode {m}", ci=True, alpha=0.3)
        cases.append((scen[f"sim_res_unstable_{m}"], MODE_COLORS[m], m))
    if n_seeds > 1:
        ax.plot([], [], " ", label=f"mean of {n_seeds} seeds, 95 % CI")
    ax.set(xlabel="t [s]", ylabel=r"$\log_{10} |\xi_4|$", title="modes cl / cl_gain: the unstable attack is contained",
           xlim=(5.0, float(t[-1])))
    _fit_ylim(ax, t, [np.log10(np.maximum(np.linalg.norm(res[f"sim_res_unstable_{m}"]["traj"]["xi"][:, :, 3, :], axis=-1), 1e-8))
                      .mean(axis=0) for m in ("cl", "cl_gain")], (5.0, float(t[-1])), pad=0.6)
    shade_cases(ax, cases)
    legend_below(fig, axes, ncol=4)
    return _save(fig, out, "fig_unstable_growth")


def write_all(out, scen, res, fit) -> list[str]:
    """Write every figure; returns the PNG file names."""
    out = Path(out)
    names = [fig3(out, scen, res), fig4(out, scen, res), fig9(out, scen, res)]
    names += fig10_12(out, scen, res)
    names += [fig13(out, scen, res), fig14_16(out, scen, res), fig_growth(out, scen, res, fit)]
    return names
