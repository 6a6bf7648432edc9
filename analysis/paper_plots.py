"""Figures of ``jaxtvfc paper`` (host side, matplotlib): the paper's panels, readable at a glance.

Every ``fig_*`` function takes the loaded scenarios and the in-memory results of
:func:`jaxtvfc.analysis.paper.run_groups` and writes ``<name>.png`` and ``<name>.pdf``. Noisy cases are
drawn as the mean over seeds with a 2.5-97.5 % band; attack windows are shaded per agent. Files are
written by :func:`jaxtvfc.io.save_figure` (atomic, no dates: a rerun gives the same bytes).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxtvfc.io import save_figure  # noqa: E402
from jaxtvfc.analysis.plots import shade_attacks  # noqa: E402

DPI = 80
AGENT_COLORS = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]
MODE_COLORS = {"none": "tab:red", "cl": "tab:blue", "gain": "tab:olive", "cl_gain": "tab:green"}


def _save(fig, out: Path, name: str) -> str:
    """PNG and PDF, each written atomically with fixed metadata (same bytes on every run)."""
    fig.tight_layout()
    for ext in ("png", "pdf"):
        save_figure(fig, out / f"{name}.{ext}", dpi=DPI)
    plt.close(fig)
    return f"{name}.png"


def band(ax, t, y, color, label, lw=1.3, ls="-"):
    """Mean over seeds (axis 0) with a 2.5-97.5 % band."""
    y = np.asarray(y, dtype=float)
    ax.plot(t, y.mean(axis=0), color=color, lw=lw, ls=ls, label=label)
    if y.shape[0] > 1:
        lo, hi = np.percentile(y, [2.5, 97.5], axis=0)
        ax.fill_between(t, lo, hi, color=color, alpha=0.2, lw=0)


def _index_axes(ax, sc, title, ylim=None):
    shade_attacks(ax, sc)
    ax.set(xlabel="t [s]", ylabel="index I", title=title, xlim=(0, sc.config.duration))
    if ylim:
        ax.set_ylim(*ylim)
    ax.grid(alpha=0.3)


def snapshot(ax, sc, traj, t_snap, seed=0, trail=3.0, title=None):
    """Agents (dots), desired formation (open circles), sensing graph (dashed) and a trail, in xy."""
    t = traj["time"][0]
    k = int(np.argmin(np.abs(t - t_snap)))
    pos = traj["position"][seed]
    des = traj["desired"][seed]
    tr = (t >= t_snap - trail) & (t <= t[k])
    for i, j in sc.config.edges:
        ax.plot(pos[k, [i, j], 0], pos[k, [i, j], 1], ls="--", lw=0.7, color="0.5")
    for i in range(pos.shape[1]):
        c = AGENT_COLORS[i % len(AGENT_COLORS)]
        ax.plot(pos[tr, i, 0], pos[tr, i, 1], lw=0.8, color=c, alpha=0.6)
        ax.plot(*des[k, i, :2], "o", mfc="none", mec=c, ms=7)
        ax.plot(*pos[k, i, :2], "o", color=c, ms=4)
        ax.annotate(str(i + 1), pos[k, i, :2], fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set(title=title or f"t = {t[k]:.0f} s", xlabel="x [m]", ylabel="y [m]")
    ax.set_aspect("equal", adjustable="datalim")


def fig3(out, scen, res):
    """Fig. 3: index with snapshot times, and three trajectory snapshots, without/with attack."""
    times = (10.0, 25.0, 50.0)
    fig, axes = plt.subplots(2, 4, figsize=(15, 7))
    for row, name, lab in ((0, "sim_fig3a_no_attack", "(a) no attack"), (1, "sim_fig3b_hybrid1", "(b) hybrid attack on agent 1")):
        sc = scen[name]
        tr = res[name]["traj"]
        src = res["sim_fig3b_hybrid1"]["traj"]  # positions: (a) is the twin of (b), not recorded
        ax = axes[row, 0]
        ax.plot(tr["time"][0], tr["index"][0], color="k", lw=1.2)
        for ts in times:
            ax.axvline(ts, ls="--", color="0.4", lw=0.8)
        _index_axes(ax, sc, f"Fig. 3{lab[1]}: index {lab[3:]}", ylim=(0.0, 1.05) if row else (0.95, 1.002))
        for c, ts in enumerate(times):
            if row == 0:
                snap = dict(src)
                snap["position"] = src["desired"]  # the attack-free twin tracks h to O(dt)
                snapshot(axes[row, c + 1], sc, snap, ts, title=f"t = {ts:.0f} s (attack-free: x = h)")
            else:
                snapshot(axes[row, c + 1], sc, tr, ts)
    return _save(fig, out, "fig3_index_snapshots")


def fig4(out, scen, res):
    """Fig. 4: index under different attacks (left: agent 1 alone; right: agents 1 and 4)."""
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
    ref = res["sim_fig3a_no_attack"]["traj"]
    ax = axes[0]
    ax.plot(ref["time"][0], ref["index"][0], color="0.5", ls=":", label="no attack")
    for name, lab, c in (("sim_fig3b_hybrid1", "agent 1 hybrid", "tab:blue"), ("sim_fig4l_additive1", "agent 1 additive", "tab:red")):
        tr = res[name]["traj"]
        ax.plot(tr["time"][0], tr["index"][0], color=c, label=lab)
    _index_axes(ax, scen["sim_fig3b_hybrid1"], "Fig. 4 left: one attacked agent (from 15 s)", (0, 1.05))
    ax.legend(fontsize=8)
    ax = axes[1]
    tr = res["sim_fig4l_additive1"]["traj"]
    ax.plot(tr["time"][0], tr["index"][0], color="0.5", ls=":", label="agent 1 additive only")
    for name, lab, c in (("sim_fig4r_add1_hybrid4", "+ agent 4 hybrid (25 s)", "tab:blue"),
                         ("sim_fig4r_add1_unstable4", "+ agent 4 unstable c_a = 5 (25 s)", "tab:purple")):
        tr = res[name]["traj"]
        ax.plot(tr["time"][0], tr["index"][0], color=c, label=lab)
        d = res[name]["summary"]["diverged_time"][0]
        if d > 0:
            ax.axvline(d, color=c, ls="--", lw=0.8)
            ax.annotate(f"diverged at {d:.1f} s (index := 0)", (d, 0.05), fontsize=7, color=c, xytext=(4, 0), textcoords="offset points")
    _index_axes(ax, scen["sim_fig4r_add1_hybrid4"], "Fig. 4 right: agents 1 and 4 attacked", (0, 1.05))
    ax.legend(fontsize=8, loc="lower left")
    return _save(fig, out, "fig4_attack_comparison")


def fig9(out, scen, res):
    """Fig. 9: index under the resilient-operation attacks, modes none / cl / cl_gain (MC bands)."""
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
    for ax, kind, lab in ((axes[0], "unstable", "agent 4 unstable (text)"), (axes[1], "uhybrid", "agent 4 U-hybrid (caption)")):
        for m in ("none", "cl", "cl_gain"):
            name = f"sim_res_{kind}_{m}"
            tr = res[name]["traj"]
            band(ax, tr["time"][0], tr["index"], MODE_COLORS[m], f"mode {m}")
        _index_axes(ax, scen[f"sim_res_{kind}_none"], f"Fig. 9: agent 1 additive 15-30 s, {lab} 25-40 s", (0, 1.05))
        ax.legend(fontsize=8, loc="lower left")
    return _save(fig, out, "fig9_resilient_index")


def _per_agent(ax, sc, t, y, ylabel, title, log=False, hline=None):
    for i in range(y.shape[-1]):
        yi = y[..., i]
        if log:
            yi = np.maximum(yi, 1e-3)
        band(ax, t, yi, AGENT_COLORS[i % 6], f"agent {i + 1}", lw=1.0)
    if hline is not None:
        ax.axhline(hline, color="k", ls="--", lw=0.9, label="threshold chi")
    if log:
        ax.set_yscale("log")
    shade_attacks(ax, sc)
    ax.set(xlabel="t [s]", ylabel=ylabel, title=title, xlim=(0, sc.config.duration))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)


def fig10_12(out, scen, res):
    """Figs. 10-12: KL divergence (with chi), beta and kappa_g per agent."""
    names = []
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
    for ax, m in zip(axes, ("cl", "cl_gain")):
        name = f"sim_res_unstable_{m}"
        tr, sc = res[name]["traj"], scen[name]
        _per_agent(ax, sc, tr["time"][0], tr["kl"], "D_KL", f"Fig. 10: KL divergence, mode {m}", log=True,
                   hline=float(sc.params.chi))
    names.append(_save(fig, out, "fig10_kl"))
    for field, title, stem in (("beta", "Fig. 11: GPS quality beta", "fig11_beta"),
                               ("kappa_g", "Fig. 12: kappa_g", "fig12_kappa")):
        fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
        for ax, kind in zip(axes, ("unstable", "uhybrid")):
            name = f"sim_res_{kind}_cl_gain"
            tr, sc = res[name]["traj"], scen[name]
            _per_agent(ax, sc, tr["time"][0], tr[field], field, f"{title} (cl_gain, agent 4 {kind})")
            if field == "beta":
                ax.set_ylim(-0.05, 1.05)
            else:
                ax.axvline(float(sc.params.t_tune), color="0.3", ls=":", lw=0.8)
        names.append(_save(fig, out, stem))
    return names


def fig13(out, scen, res):
    """Fig. 13: Scenario 1, desired formations (top) and index, realism off / on (bottom)."""
    fig = plt.figure(figsize=(14, 8))
    gs = fig.add_gridspec(2, 6)
    tr0 = res["exp_s1_additive_none"]["traj"]
    sc0 = scen["exp_s1_additive_none"]
    for c, ts in enumerate((10.0, 20.0, 30.0)):
        ax = fig.add_subplot(gs[0, 2 * c : 2 * c + 2])
        snap = dict(tr0)
        snap["position"] = tr0["desired"]
        snapshot(ax, sc0, snap, ts, trail=0.0, title=f"desired formation, t = {ts:.0f} s")
    labels = [("exp_s1_normal", "normal", "0.3"), ("exp_s1_additive_none", "additive, no RO", "tab:red"),
              ("exp_s1_additive_clgain", "additive, RO (cl_gain)", "tab:green"),
              ("exp_s1_add_unstable_clgain", "additive + unstable, RO", "tab:blue")]
    for c, (suf, lab) in enumerate((("", "realism off"), ("_real", "realism on (120/100 Hz, 20 ms, lag, saturation)"))):
        ax = fig.add_subplot(gs[1, 3 * c : 3 * c + 3])
        for name, lbl, col in labels:
            tr = res[name + suf]["traj"]
            band(ax, tr["time"][0], tr["index"], col, lbl)
        _index_axes(ax, scen["exp_s1_add_unstable_clgain" + suf], f"Fig. 13 / Table I: Scenario 1, {lab}", (0.5, 1.01))
        ax.legend(fontsize=8, loc="lower left")
    return _save(fig, out, "fig13_exp_s1")


def fig14_16(out, scen, res):
    """Figs. 14-16: Scenario 2 snapshots, index (normal vs attacked) and beta / kappa_g."""
    name = "exp_s2_add_unstable_clgain"
    tr, sc = res[name]["traj"], scen[name]
    fig, axes = plt.subplots(2, 3, figsize=(14, 8))
    for c, ts in enumerate((5.0, 20.0, 35.0)):
        t_end = min(ts, sc.config.duration - 0.1)
        snapshot(axes[0, c], sc, tr, t_end, trail=4.0, title=f"Fig. 14: t = {t_end:.0f} s (attacked run, seed 0)")
    ax = axes[1, 0]
    nor = res["exp_s2_normal"]["traj"]
    band(ax, nor["time"][0], nor["index"], "0.3", "normal")
    band(ax, tr["time"][0], tr["index"], "tab:blue", "additive + unstable, RO")
    _index_axes(ax, sc, "Fig. 15: Scenario 2 index", (0.5, 1.01))
    ax.legend(fontsize=8, loc="lower left")
    _per_agent(axes[1, 1], sc, tr["time"][0], tr["beta"], "beta", "Fig. 16: beta (Scenario 2)")
    _per_agent(axes[1, 2], sc, tr["time"][0], tr["kappa_g"], "kappa_g", "Fig. 16: kappa_g (Scenario 2)")
    return _save(fig, out, "fig14_16_exp_s2")


def fig_growth(out, scen, res, fit):
    """The unstable attack: log|xi_4| (mode none: exponential growth; cl_gain: contained)."""
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
    ax = axes[0]
    name = "sim_res_unstable_none"
    tr, sc = res[name]["traj"], scen[name]
    t = tr["time"][0]
    xi = np.linalg.norm(tr["xi"][:, :, 3, :], axis=-1)
    for s in range(min(8, xi.shape[0])):
        ok = ~tr["diverged"][s]
        ax.semilogy(t[ok], np.maximum(xi[s, ok], 1e-8), lw=0.8, color="tab:purple", alpha=0.6)
    rate, t0, y0 = fit["predicted"], fit["t_ref"], fit["xi_ref"]
    tt = np.linspace(t0 - 1.0, t0 + 1.5, 20)
    ax.semilogy(tt, y0 * np.exp(rate * (tt - t0)), "k--", lw=1.2, label=f"sigma (kappa_g c_a - 1) = {rate:.3g} /s")
    ax.set(xlabel="t [s]", ylabel="|xi_4|", xlim=(20, min(35, sc.config.duration)),
           title=f"mode none: fitted growth {fit['mean']:.4g} /s (seeds: {fit['n']})")
    shade_attacks(ax, sc)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1]
    for m in ("cl", "cl_gain"):
        tr2 = res[f"sim_res_unstable_{m}"]["traj"]
        xi2 = np.linalg.norm(tr2["xi"][:, :, 3, :], axis=-1)
        band(ax, t, np.log10(np.maximum(xi2, 1e-8)), MODE_COLORS[m], f"mode {m}")
    ax.set(xlabel="t [s]", ylabel="log10 |xi_4|", title="modes cl / cl_gain: the unstable attack is contained")
    shade_attacks(ax, sc)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, out, "fig_unstable_growth")


def write_all(out, scen, res, fit) -> list[str]:
    """Write every figure; returns the PNG file names."""
    out = Path(out)
    names = [fig3(out, scen, res), fig4(out, scen, res), fig9(out, scen, res)]
    names += fig10_12(out, scen, res)
    names += [fig13(out, scen, res), fig14_16(out, scen, res), fig_growth(out, scen, res, fit)]
    return names
