"""The shipped studies (``sweeps/studies/``): run them, draw their figures, write the report.

``python -m jaxtvfc.analysis.studies [--runs DIR] [--out results/studies] [--skip-run]``

Each study is an ordinary sweep spec, run with :func:`jaxtvfc.sweep.run.run_sweep` into
``--runs`` (default ``results/sweeps``, gitignored: the tables are large); the figures (PNG + PDF,
deterministic bytes) and ``REPORT.md`` with every number computed from the tables go to
``--out`` (committed). A rerun resumes finished sweeps (same tables), so ``--skip-run`` only
redraws. The report holds no timings: each study's wall time (or ``resumed``, when every chunk
was already on disk) goes to ``--out``/``run_info.json`` (gitignored), so a rerun that computes
the same numbers leaves the committed files byte-identical.

* ``strength_x_gain``: where does resilient operation pay off? ``modified_restoration`` over
  attack strength x kappa_g, one panel per mode;
* ``unstable_map``: the fitted exponent over c_a x kappa_g (mode none, delta = 1) with the exact
  boundary of the engine's sampled-data loop (:mod:`jaxtvfc.stability`) drawn over it, and how the
  fit and the ``unstable`` test agree with the exact exponent;
* ``unstable_uhybrid``: the same over delta x c_a for the U-hybrid attack (the boundary moves off
  kappa_g c_a = 1);
* ``unstable_points``: 12 points x 64 seeds: exact sampled and continuous exponents against the
  fitted one with its interval over seeds, and the coverage of the 95 % intervals;
* ``topology_random`` + ``topology_families``: restoration against lambda_2 and against the
  attacked agent's degree;
* ``detector_chi``: the KL detector's operating curve: detection rate, false-alarm rate and
  detection delay against chi, per attack magnitude.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from jaxtvfc.views import style as views_style
from jaxtvfc.views.figure import close, place_legend, save_figure
from jaxtvfc.views.heatmap import heatmap
from jaxtvfc.views.table import load

STUDIES = ("strength_x_gain", "unstable_map", "unstable_uhybrid", "unstable_points", "topology_random",
           "topology_families", "detector_chi")


def _bias_magnitude(table, key: str = "attack[0].bias"):
    """The per-axis magnitude |Delta| of a list-valued bias column (its TOML text)."""
    import tomllib

    out = table.copy()
    out[key] = [abs(tomllib.loads(f"v = {v}")["v"][0]) for v in table[key]]
    return out


def run_all(runs: Path, quiet: bool = True) -> dict:
    """Run (or resume) every study; returns study -> ``{wall_s, chunks_run, chunks_skipped}`` of
    this call (a resumed study ran no chunk: its wall time is not the study's)."""
    from jaxtvfc.io import sweeps_dir
    from jaxtvfc.sweep.run import run_sweep
    from jaxtvfc.sweep.spec import load_spec

    walls = {}
    for name in STUDIES:
        spec = load_spec(sweeps_dir() / "studies" / f"{name}.toml")
        t0 = time.perf_counter()
        res = run_sweep(spec, out=runs / name, quiet=quiet)
        walls[name] = dict(wall_s=round(time.perf_counter() - t0, 3), chunks_run=res.ran, chunks_skipped=res.skipped,
                           resumed=res.ran == 0)
    return walls


def strength_x_gain(runs: Path, out: Path) -> list[str]:
    table, manifest = load(runs / "strength_x_gain")
    t = _bias_magnitude(table)
    fig = heatmap(t, "attack[0].bias", "gains.kappa_g", "modified_restoration", facet="scenario.mode",
                  scales={"attack[0].bias": "log", "gains.kappa_g": "log"}, scale="log",
                  title="strength_x_gain: modified restoration (mean over draws); x = |Delta| per axis")
    save_figure(fig, out / "strength_x_gain")
    close(fig)
    cell = t.groupby(["scenario.mode", "attack[0].bias", "gains.kappa_g"])["modified_restoration"].mean()
    modes = cell.unstack("scenario.mode")
    lines = ["## Attack strength x global gain per resilience mode (`strength_x_gain`)", "",
             "![strength_x_gain](strength_x_gain.png)", "",
             f"{len(modes)} cells (|Delta| x kappa_g), {table['draw'].nunique()} common-noise draws each. "
             "Mean `modified_restoration` (Rbar_s^exp over [15, 40] s, lower is better) per mode:", "",
             "| mode | mean | max | cells where it beats `none` by > 1e-3 |", "|---|---|---|---|"]
    for m in modes.columns:
        better = int(((modes["none"] - modes[m]) > 1e-3).sum()) if m != "none" else 0
        lines.append(f"| {m} | {modes[m].mean():.4g} | {modes[m].max():.4g} | {better} / {len(modes)} |")
    gain = (modes["none"] - modes["cl_gain"])
    weak = modes.index.get_level_values(0) <= 0.5
    wins = int((gain > 1e-3).sum())
    lines += ["", f"`cl_gain` beats `none` by more than 1e-3 in {wins} of {len(gain)} cells, and the saving grows "
              f"with the attack: {gain[~weak].mean():.4g} on average for |Delta| > 0.5 m against "
              f"{gain[weak].mean():.4g} for |Delta| <= 0.5 m; the largest single saving is {gain.max():.4g} "
              f"(|Delta| = {gain.idxmax()[0]:g} m, kappa_g = {gain.idxmax()[1]:.3g}). Gain tuning on raw GPS "
              f"(`gain`) recovers most of it ({(modes['none'] - modes['gain']).mean():.4g} on average) but not all.", ""]
    return lines


def _base_unstable():
    import jaxtvfc

    return jaxtvfc.load_scenario(jaxtvfc.io.scenario_file("studies/base_unstable.toml"))


def _with_attack(sc, **kw):
    """The base with agent 1's attack numbers replaced (``delta``, ``c_a``, ``kappa_g``)."""
    import jaxtvfc

    p = sc.params
    scale, ca, kg = (np.asarray(p.attack_scale).copy(), np.asarray(p.attack_ca).copy(),
                     np.asarray(p.kappa_g).copy())
    if "delta" in kw:
        scale[0] = kw["delta"]
    if "c_a" in kw:
        ca[0] = kw["c_a"]
    if "kappa_g" in kw:
        kg[:] = kw["kappa_g"]
    return jaxtvfc.with_params(sc, attack_scale=scale, attack_ca=ca, kappa_g=kg)


def _fit_vs_exact(cell, fit: str = "growth_rate", exact: str = "growth_exact") -> dict:
    """Agreement of the fitted exponent and the ``unstable`` test with the exact sampled exponent
    over a table's cells (one row per cell)."""
    fitted = cell[fit].notna()
    unst = cell[exact] > 0
    above = fitted & unst & (cell[exact] > cell["growth_detect"])
    rel = ((cell[fit] - cell[exact]).abs() / cell[exact].abs())[above]
    called = cell["unstable"] > 0.5
    detectable = unst & (cell[exact] > cell["growth_detect"])
    return dict(n=len(cell), n_unst=int(unst.sum()), n_fit_unst=int(above.sum()),
                rel_med=float(rel.median()), rel_p90=float(rel.quantile(0.9)), rel_max=float(rel.max()),
                worst=cell.loc[rel.idxmax()] if len(rel) else None,
                false_pos=int((called & ~unst).sum()), n_stable=int((~unst).sum()),
                missed_det=int((~called & detectable).sum()), n_det=int(detectable.sum()),
                missed_floor=int((~called & unst & ~detectable).sum()),
                detect=float(cell["growth_detect"].median()))


def _span(x) -> str:
    return f"{min(x):.2g}..{max(x):.2g}" if len(x) else "none"


def _cell_text(row, keys) -> str:
    if row is None:
        return "none"
    where = ", ".join(f"{k.split('.')[-1]} = {row[k]:.3g}" for k in keys)
    return f"{where}: fitted {row['growth_rate']:.4g} against exact {row['growth_exact']:.4g} /s"


def unstable_map(runs: Path, out: Path) -> list[str]:
    """The stability map drawn from the fitted exponent ``growth_rate``, with the exact boundary of
    the engine's sampled-data loop for the base's delta (:func:`jaxtvfc.stability.boundary`, per
    kappa_g) and the iso-exponent lines sigma (kappa_g c_a - 1) = 1, 5 /s (exact for delta = 1)."""
    from jaxtvfc import stability

    table, manifest = load(runs / "unstable_map")
    fig = heatmap(table, "attack[0].c_a", "gains.kappa_g", "growth_rate",
                  scales={"attack[0].c_a": "log", "gains.kappa_g": "log"}, label="growth rate [1/s]",
                  title="unstable_map: fitted growth rate, mode none, delta = 1")
    ax = fig.axes[0]
    ca = np.sort(table["attack[0].c_a"].unique())
    base = _base_unstable()
    delta = float(np.asarray(base.params.attack_scale)[0])
    # sigma of the base scenario (every cell shares it): the exponent sigma (kappa_g c_a - 1) of delta = 1.
    sigma = float(np.asarray(base.params.sigma).reshape(-1)[0])
    kg = np.geomspace(float(table["gains.kappa_g"].min()), float(table["gains.kappa_g"].max()), 41)
    c_star = np.array([stability.boundary(_with_attack(base, kappa_g=k), delta) / k for k in kg])
    # black: the stable cells left of it are blank (nothing fitted)
    ax.plot(c_star, kg, "k--", lw=2.0, label=rf"exact boundary ($\delta = {delta:g}$, sampled-data loop)")
    for lam, style in ((1.0, ":"), (5.0, "-.")):
        ax.plot(ca, (1.0 + lam / sigma) / ca, "w" + style, lw=1.2,
                label=rf"$\sigma(\kappa_g c_a - 1) = {lam:g}$ /s")
    cols = ["growth_rate", "unstable", "growth_exact", "growth_exact_ct", "growth_detect"]
    cell = table.groupby(["attack[0].c_a", "gains.kappa_g"])[cols].mean().reset_index()
    a = _fit_vs_exact(cell)
    product = cell["attack[0].c_a"] * cell["gains.kappa_g"]
    lyap = sigma * (product - 1.0)
    dev_ct = float((cell["growth_exact_ct"] - lyap).abs().max())
    gap = ((cell["growth_exact_ct"] - cell["growth_exact"]) / cell["growth_exact"])[cell["growth_exact"] > 0]
    kc_star = c_star * kg
    ax.set_ylim(float(table["gains.kappa_g"].min()), float(table["gains.kappa_g"].max()))
    place_legend(ax)  # the heatmap's marks and the lines, below the panel
    save_figure(fig, out / "unstable_map")
    close(fig)
    return ["## Unstable-attack stability map (`unstable_map`)", "", "![unstable_map](unstable_map.png)", "",
            f"{len(cell)} cells (c_a x kappa_g, log-spaced 0.1..10), mode `none`, delta = {delta:g}, 30 s after the "
            "onset, coloured by the fitted exponent `growth_rate` (least-squares slope of ln max_i |x_i - h_i| over "
            "the top three decades of the band the run reached; blank: nothing fitted; docs/metrics.md). The "
            "reference is the exact exponent of the engine's sampled-data loop, ln rho(Phi + Gamma K)/dt "
            "(`growth_exact`, `jaxtvfc.stability`). For delta = 1 it is Sec. III-B's Lyapunov derivative: the "
            "continuous exponent equals sigma (kappa_g c_a - 1) where that is the slowest-decaying mode "
            f"(largest |continuous - sigma (kappa_g c_a - 1)| over the cells: {dev_ct:.3g} /s, the stable cells, "
            "where a formation mode decays slower), and the exact boundary found by the root finder is kappa_g c_a "
            f"= {kc_star.min():.6f}..{kc_star.max():.6f} over kappa_g. The sampled exponent sits below the "
            f"continuous one by {100 * float(gap.median()):.2g} % (median) to {100 * float(gap.max()):.2g} % (max) "
            f"over the {a['n_unst']} unstable cells (dt lambda is not small in the top right corner).", "",
            f"Over the {a['n_fit_unst']} fitted unstable cells whose exact exponent is above the detection floor, "
            f"`growth_rate` is within {100 * a['rel_med']:.2g} % (median), {100 * a['rel_p90']:.2g} % (90th "
            f"percentile) and {100 * a['rel_max']:.2g} % (max) of the exact sampled exponent "
            f"(the worst: {_cell_text(a['worst'], ('attack[0].c_a', 'gains.kappa_g'))}). "
            f"`unstable` is now a test (the lower 95 % bound `growth_rate_lo` > 0): it calls {a['false_pos']} of the "
            f"{a['n_stable']} stable cells unstable, misses {a['missed_det']} of the {a['n_det']} unstable cells "
            f"whose exact exponent is above the run's detection floor `growth_detect` (median {a['detect']:.3g} /s: "
            "the slowest growth that fills two levels of the band from the error at onset by the end of the run), "
            f"and does not call the {a['missed_floor']} unstable cells below that floor.", ""]


def unstable_uhybrid(runs: Path, out: Path) -> list[str]:
    """The U-hybrid map delta x kappa_g c_a: fitted exponent, exact boundary (sampled-data and
    continuous) and the paper's delta = 1 rule kappa_g c_a = 1."""
    from jaxtvfc import stability

    table, manifest = load(runs / "unstable_uhybrid")
    base = _base_unstable()
    kg = float(np.asarray(base.params.kappa_g)[0])
    fig = heatmap(table, "attack[0].c_a", "attack[0].delta", "growth_rate",
                  scales={"attack[0].c_a": "log", "attack[0].delta": "linear"}, label="growth rate [1/s]",
                  title=f"unstable_uhybrid: fitted growth rate, kappa_g = {kg:g}")
    ax = fig.axes[0]
    deltas = np.linspace(float(table["attack[0].delta"].min()), float(table["attack[0].delta"].max()), 45)
    kc = np.array([stability.boundary(base, d) for d in deltas])
    ax.plot(kc / kg, deltas, "w--", lw=2.0, label="exact boundary (sampled-data loop)")
    ax.axvline(1.0 / kg, color="w", ls=":", lw=1.2, label=r"$\kappa_g c_a = 1$ (the $\delta = 1$ rule)")
    ax.set_xlabel(rf"attack[0].c_a  ($\kappa_g c_a = {kg:g}\,c_a$)")
    ax.set_ylim(float(table["attack[0].delta"].min()), float(table["attack[0].delta"].max()))
    place_legend(ax)
    save_figure(fig, out / "unstable_uhybrid")
    close(fig)
    cols = ["growth_rate", "unstable", "growth_exact", "growth_exact_ct", "growth_detect"]
    cell = table.groupby(["attack[0].delta", "attack[0].c_a"])[cols].mean().reset_index()
    a = _fit_vs_exact(cell)
    product = kg * cell["attack[0].c_a"]
    rule = product > 1.0
    unst = cell["growth_exact"] > 0
    wrong = int((rule != unst).sum())
    lines = ["## U-hybrid stability map (`unstable_uhybrid`)", "", "![unstable_uhybrid](unstable_uhybrid.png)", "",
             f"{len(cell)} cells (delta 0.25..3 x c_a 0.05..5 log-spaced, kappa_g = {kg:g}), the U-hybrid attack of "
             "Figs. 9-12 (x_hat = delta x + Delta - c_a xi, Delta = [-2, -2]) on agent 1 from 10 s, mode `none`, one "
             "seed. With delta != 1 the tracking error feeds back into xi (`jaxtvfc.stability`), so the boundary "
             f"is not kappa_g c_a = 1: the paper's rule misclassifies {wrong} of the {len(cell)} cells. Exact "
             "boundary (root of the sampled-data exponent; continuous in brackets):", "",
             "| delta | kappa_g c_a at the boundary |", "|---|---|"]
    for d in (0.25, 0.5, 1.0, 1.5, 2.0, 3.0):
        lines.append(f"| {d:g} | {stability.boundary(base, d):.4f} ({stability.boundary(base, d, sampled=False):.4f}) |")
    lines += ["", f"Over the {a['n_fit_unst']} fitted unstable cells whose exact exponent is above the detection "
              f"floor, `growth_rate` is within {100 * a['rel_med']:.2g} % (median), {100 * a['rel_p90']:.2g} % (90th "
              f"percentile) and {100 * a['rel_max']:.2g} % (max) of the exact sampled exponent (the worst: "
              f"{_cell_text(a['worst'], ('attack[0].delta', 'attack[0].c_a'))}; the cells near the boundary, whose "
              "slow growth does not carry the error to the ceiling within the run, so the fit keeps part of the "
              "forced response of Delta and (delta - 1) h: docs/metrics.md). `unstable` "
              f"calls {a['false_pos']} of the {a['n_stable']} stable cells unstable, misses {a['missed_det']} of the "
              f"{a['n_det']} unstable cells above the detection floor (median {a['detect']:.3g} /s), and does not call "
              f"the {a['missed_floor']} unstable cells below it.", ""]
    return lines


def unstable_points(runs: Path, out: Path) -> list[str]:
    """The stability table (12 points x 64 seeds): exact sampled and continuous exponents, fitted
    exponent with its t interval over seeds, and the coverage of the 95 % intervals."""
    from jaxtvfc.tables import mean_interval

    table, manifest = load(runs / "unstable_points")
    base = _base_unstable()
    kg = float(np.asarray(base.params.kappa_g)[0])
    keys = ["attack[0].delta", "attack[0].c_a"]
    lines = ["## Stability reference points (`unstable_points`)", "",
             f"{table['variant'].nunique()} attacks on agent 1 (kappa_g = {kg:g}, mode `none`; delta = 1: the unstable "
             "attack, Delta = 0; delta != 1: U-hybrid, Delta = [-2, -2]) x "
             f"{table['draw'].nunique()} independent noise seeds (1000..1063, fresh: no test uses them). Exact: "
             "`jaxtvfc.stability` (sampled = the engine's ZOH loop; continuous = max Re of the ODE's eigenvalues). "
             "Fitted: mean `growth_rate` over the seeds with a fit, with the 95 % Student-t interval of that mean; "
             "`se` the median per-run batch-means error; `unstable` the fraction of seeds the test calls unstable.",
             "", "| delta | kappa_g c_a | exact sampled [1/s] | exact continuous [1/s] | fitted mean [95 % CI over seeds] "
             "| seeds fitted | median se | per-run 95 % interval covers | unstable | detection floor [1/s] |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    cover_run, cover_grp, n_grp_pts = [], [], 0
    cover_by: dict = {True: [], False: []}
    bias_top: list = []
    sd_top: list = []
    K = 8
    for (d, c), g in table.groupby(keys, sort=False):
        ex, ct = float(g["growth_exact"].iloc[0]), float(g["growth_exact_ct"].iloc[0])
        f = g["growth_rate"].dropna()
        if len(f) >= 2:
            m, lo, hi = mean_interval(f.to_numpy())
            fit = f"{m:.5g} [{lo:.5g}, {hi:.5g}]"
        else:
            fit = "not fitted"
        se = g["growth_rate_se"].median()
        ok = g["growth_rate_lo"].notna()
        r, lo_r = g.loc[ok, "growth_rate"], g.loc[ok, "growth_rate_lo"]
        cov = ((lo_r <= ex) & (ex <= 2 * r - lo_r)).to_numpy()
        cov_txt = f"{100 * cov.mean():.0f} %" if ok.any() else "-"
        lines.append(f"| {d:g} | {kg * c:.3g} | {ex:.5g} | {ct:.5g} | {fit} | {len(f)} / {len(g)} | "
                     f"{se:.2g} | {cov_txt} | {g['unstable'].mean():.2f} | {g['growth_detect'].median():.3g} |")
        if ex > 0 and ok.any():
            cover_run += list(cov)
        if ex > 0 and len(f) == len(g):
            n_grp_pts += 1
            arr = g.sort_values("draw")["growth_rate"].to_numpy()
            for k in range(len(arr) // K):
                _, lo, hi = mean_interval(arr[k * K:(k + 1) * K])
                cover_grp.append(lo <= ex <= hi)
                cover_by[d == 1.0].append(lo <= ex <= hi)
            if d != 1.0 and float(g["peak_error"].min()) >= float(np.asarray(base.params.growth_ceiling)):
                bias_top.append(abs(float(arr.mean()) - ex) / ex)
                sd_top.append(float(arr.std(ddof=1)) / ex)
    cr, cg = np.mean(cover_run), np.mean(cover_grp)
    se_r, se_g = np.sqrt(cr * (1 - cr) / len(cover_run)), np.sqrt(cg * (1 - cg) / len(cover_grp))
    lines += ["", "**Coverage** of the 95 % intervals of the exact sampled exponent, over the unstable points:", "",
              f"* per run (`growth_rate` +- t_{{0.975, m-1}} `growth_rate_se`, batch means over the fit's levels): "
              f"{100 * cr:.1f} % of {len(cover_run)} runs (binomial se {100 * se_r:.1f} %);",
              f"* over seeds (Student-t interval of the mean of {K} seeds): {100 * cg:.1f} % of {len(cover_grp)} "
              f"intervals ({n_grp_pts} points x {len(cover_grp) // max(n_grp_pts, 1)} disjoint groups; binomial se "
              f"{100 * se_g:.1f} %).", "",
              f"By delta: {100 * np.mean(cover_by[True]):.0f} % of the {len(cover_by[True])} seed intervals of the "
              f"delta = 1 points contain the exact value, {100 * np.mean(cover_by[False]):.0f} % of the "
              f"{len(cover_by[False])} of the delta != 1 points. Once the error is metres to kilometres the noise "
              "(millimetres) no longer moves ln e, so the seed spread is tiny, and an interval over seeds measures "
              "only that spread. For delta != 1 the fit keeps a deterministic bias from the forced response of "
              "Delta and (delta - 1) h, common to every seed: "
              f"{_span(bias_top)} relative where every run reached the ceiling (seed spread {_span(sd_top)}), "
              "more at the slow points whose band stops short of it (the table). The per-run batch-means "
              "interval sees that curvature (the levels' slopes differ) and covers the exact value; it is "
              "conservative (it over-covers). Cite a delta != 1 exponent with the per-run interval; the seed "
              "interval is the Monte Carlo error of the mean fit, not of the exponent.", ""]
    return lines


def topology(runs: Path, out: Path) -> list[str]:
    rnd, _ = load(runs / "topology_random")
    fam, _ = load(runs / "topology_families")
    metric = "modified_restoration"
    deg = "degree[1]" if "degree[1]" in rnd.columns else next(c for c in rnd.columns if str(c).startswith("degree"))
    per = rnd.groupby("variant").agg({metric: "mean", "lambda_2": "first", deg: "first"})
    fig, axes = plt.subplots(1, 3, figsize=(13.5, 4.0), constrained_layout=True)
    axes[0].scatter(per["lambda_2"], per[metric], s=6, alpha=0.5)
    axes[0].set_xlabel(r"algebraic connectivity $\lambda_2$")
    axes[0].set_ylabel(r"modified restoration $\bar R_s^{exp}$")
    axes[0].set_title("1,000 random connected graphs, N = 6")
    groups = [per.loc[per[deg] == d, metric].to_numpy() for d in sorted(per[deg].unique())]
    axes[1].boxplot(groups, tick_labels=[str(int(d)) for d in sorted(per[deg].unique())])
    axes[1].set_xlabel("degree of the attacked agent (agent 1)")
    axes[1].set_ylabel(r"modified restoration $\bar R_s^{exp}$")
    axes[1].set_title("same graphs, by the attacked agent's degree")
    famc = fam.groupby(["graph.kind", "scenario.n_agents"])[metric].mean().unstack("graph.kind")
    for kind in famc.columns:
        axes[2].plot(famc.index, famc[kind], "o-", label=kind)
    axes[2].set_xscale("log", base=2)
    axes[2].set_xlabel("team size N")
    axes[2].set_ylabel(r"modified restoration $\bar R_s^{exp}$")
    axes[2].set_title("graph families (star hub = agent 1)")
    axes[2].legend(fontsize=8)
    save_figure(fig, out / "topology")
    close(fig)
    r = np.corrcoef(per["lambda_2"], per[metric])[0, 1]
    rd = np.corrcoef(per[deg], per[metric])[0, 1]
    by_deg = per.groupby(deg)[metric].agg(["mean", "count"])
    lines = ["## Topology (`topology_random`, `topology_families`)", "", "![topology](topology.png)", "",
             f"1,000 seeded random connected graphs of N = 6 (Erdős–Rényi p = 0.4), mode `cl_gain`, additive attack "
             f"on agent 1, {rnd['draw'].nunique()} draws, one compiled kernel (edges as data). Correlation of the "
             f"loss with lambda_2: {r:.3f}; with the attacked agent's degree: {rd:.3f}.", "",
             "| degree of agent 1 | graphs | mean Rbar_s^exp |", "|---|---|---|"]
    for d, row in by_deg.iterrows():
        lines.append(f"| {int(d)} | {int(row['count'])} | {row['mean']:.4g} |")
    lines += ["", "Graph families, mean Rbar_s^exp (values within about 1e-4 of 0 are at the noise level of two "
              "common-noise draws; a negative value means the attacked run tracked better than its twin):", "", "| N | " + " | ".join(famc.columns) + " |",
              "|---" * (len(famc.columns) + 1) + "|"]
    for n, row in famc.iterrows():
        lines.append(f"| {n} | " + " | ".join(f"{v:.4g}" for v in row) + " |")
    lines.append("")
    return lines


def detector_chi(runs: Path, out: Path) -> list[str]:
    table, _ = load(runs / "detector_chi")
    t = _bias_magnitude(table)
    g = t.groupby(["attack[0].bias", "estimator.chi"])
    agg = g.agg(detection=("detected", "mean"), false_alarm=("false_alarm_rate", "mean"),
                delay=("detection_delay", "median")).reset_index()
    fig, axes = plt.subplots(1, 3, figsize=(13.5, 4.0), constrained_layout=True)
    for b, sub in agg.groupby("attack[0].bias"):
        axes[0].plot(sub["estimator.chi"], sub["detection"], "o-", label=f"|Delta| = {b:g} m")
        axes[2].plot(sub["estimator.chi"], sub["delay"], "o-", label=f"|Delta| = {b:g} m")
    fa = agg.groupby("estimator.chi")["false_alarm"].mean()
    axes[1].plot(fa.index, fa.values, "ko-")
    for ax, lab in zip(axes, ("detection rate (attacked agent flagged)", "false-alarm rate per agent-step",
                              "median detection delay [steps]")):
        ax.set_xscale("log")
        ax.set_xlabel(r"KL threshold $\chi$")
        ax.set_ylabel(lab)
    axes[1].set_yscale("log")
    axes[0].legend(fontsize=7)
    save_figure(fig, out / "detector_chi")
    close(fig)
    lines = ["## The KL detector's operating curve (`detector_chi`)", "", "![detector_chi](detector_chi.png)", "",
             f"{t['estimator.chi'].nunique()} thresholds x {t['attack[0].bias'].nunique()} additive magnitudes, "
             f"{table['draw'].nunique()} independent draws each, mode `cl_gain`, 30 s (attack from 15 s).", "",
             "| chi | false alarms / agent-step | " + " | ".join(f"P_D at {b:g} m" for b in sorted(t['attack[0].bias'].unique()))
             + " |", "|---" * (2 + t['attack[0].bias'].nunique()) + "|"]
    piv = agg.pivot(index="estimator.chi", columns="attack[0].bias", values="detection")
    for chi, row in piv.iterrows():
        lines.append(f"| {chi:.3g} | {fa[chi]:.3g} | " + " | ".join(f"{v:.2f}" for v in row) + " |")
    lines.append("")
    return lines


def main(argv=None) -> int:
    """Run the studies (resumable) and write figures and REPORT.md."""
    ap = argparse.ArgumentParser(prog="python -m jaxtvfc.analysis.studies", description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default="results/sweeps", help="where the sweeps run (default results/sweeps)")
    ap.add_argument("--out", default="results/studies", help="figures and REPORT.md (default results/studies)")
    ap.add_argument("--skip-run", action="store_true", help="only redraw from finished runs")
    ap.add_argument("--walls", default=None,
                    help="a file of 'study wall_s' lines (measured elsewhere) for run_info.json")
    args = ap.parse_args(argv)
    from jaxtvfc.resources import configure_process

    views_style.apply()  # the shipped style and the Agg backend for every figure of the run, pyplot's ones too
    configure_process()  # one host device per core and the SIMD width, before JAX's backend starts
    import jax

    jax.config.update("jax_enable_x64", True)
    runs, out = Path(args.runs), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    walls = {} if args.skip_run else run_all(runs)
    if args.walls:
        for line in Path(args.walls).read_text().split("\n"):
            if line.strip():
                name, rest = line.split(None, 1)
                walls[name] = dict(wall_s=float(rest.split("wall=")[-1]) if "wall=" in rest else float(rest),
                                   measured_elsewhere=True)
    lines = ["# Shipped studies", "",
             "Generated by `python -m jaxtvfc.analysis.studies` from the sweeps in `sweeps/studies/`; every number "
             "below is computed from their tables (wall times: README, and `run_info.json` beside this report "
             "after a run).", ""]
    for fn in (strength_x_gain, unstable_map, unstable_uhybrid, unstable_points, topology, detector_chi):
        lines += fn(runs, out)
    from jaxtvfc import io

    io.atomic_write_text(out / "REPORT.md", "\n".join(lines))
    io.write_manifest(out / io.MANIFEST, io.finish_manifest(io.new_manifest("studies", studies=walls)))
    for name, w in walls.items():
        print(f"{name}: " + ("resumed (every chunk was on disk)" if w.get("resumed") else f"{w['wall_s']:.0f} s"))
    print(f"wrote {out / 'REPORT.md'} (timings: {out / io.MANIFEST})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
