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
* ``unstable_map``: simulated divergence over c_a x kappa_g (mode none) with the theoretical
  boundary kappa_g c_a = 1 drawn over it, and the fraction of cells where they agree;
* ``topology_random`` + ``topology_families``: restoration against lambda_2 and against the
  attacked agent's degree;
* ``detector_chi``: the KL detector's operating curve: detection rate, false-alarm rate and
  detection delay against chi, per attack magnitude.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxtvfc.analysis.sweep_plots import close, heatmap, place_legend, save_figure  # noqa: E402
from jaxtvfc.analysis.sweep_tables import load  # noqa: E402

STUDIES = ("strength_x_gain", "unstable_map", "topology_random", "topology_families", "detector_chi")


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


def unstable_map(runs: Path, out: Path) -> list[str]:
    """The stability map drawn from the fitted exponent ``growth_rate`` (issue 23), with the theory's
    boundary kappa_g c_a = 1 and its iso-exponent lines sigma (kappa_g c_a - 1) = 1, 5 /s."""
    table, manifest = load(runs / "unstable_map")
    fig = heatmap(table, "attack[0].c_a", "gains.kappa_g", "growth_rate",
                  scales={"attack[0].c_a": "log", "gains.kappa_g": "log"}, label="growth rate [1/s]",
                  title="unstable_map: fitted growth rate of the tracking error, mode none")
    ax = fig.axes[0]
    ca = np.sort(table["attack[0].c_a"].unique())
    import jaxtvfc

    # sigma of the base scenario (every cell shares it): the theory's exponent sigma (kappa_g c_a - 1).
    base = jaxtvfc.load_scenario(jaxtvfc.io.scenario_file("studies/base_unstable.toml"))
    sigma = float(np.asarray(base.params.sigma).reshape(-1)[0])
    ax.plot(ca, 1.0 / ca, "w--", lw=2.0, label=r"$\kappa_g c_a = 1$ (theory: growth 0)")
    for lam, style in ((1.0, ":"), (5.0, "-.")):
        ax.plot(ca, (1.0 + lam / sigma) / ca, "w" + style, lw=1.2,
                label=rf"theory $\sigma(\kappa_g c_a - 1) = {lam:g}$ /s")
    cell = table.groupby(["attack[0].c_a", "gains.kappa_g"])[["growth_rate", "unstable"]].mean().reset_index()
    product = cell["attack[0].c_a"] * cell["gains.kappa_g"]
    theory = sigma * (product - 1.0)
    unstable_th = product > 1.0 + 1e-9
    on_diag = np.isclose(product, 1.0)
    sim = cell["unstable"] > 0.5
    agree = float((unstable_th == sim)[~on_diag].mean())
    rel = ((cell["growth_rate"] - theory).abs() / theory)[unstable_th]
    # The fixed step's own exponent: x_{k+1} = (1 + dt lambda) x_k grows at ln(1 + dt lambda) / dt.
    discrete = np.log1p(base.config.dt * theory.clip(lower=0.0)) / base.config.dt
    rel_d = ((cell["growth_rate"] - discrete).abs() / discrete)[unstable_th]
    stable_max = float(cell["growth_rate"][~unstable_th & ~on_diag].abs().max())
    ax.set_ylim(float(table["gains.kappa_g"].min()), float(table["gains.kappa_g"].max()))
    place_legend(ax)  # the heatmap's marks and the theoretical lines, below the panel
    save_figure(fig, out / "unstable_map")
    close(fig)
    return ["## Unstable-attack stability map (`unstable_map`)", "", "![unstable_map](unstable_map.png)", "",
            f"{len(cell)} cells (c_a x kappa_g, log-spaced 0.1..10), mode `none`, 30 s after the onset, coloured by "
            "the fitted exponent `growth_rate` (least-squares slope of ln max_i |x_i - h_i| over the attack window, "
            "between `metrics.growth_floor` and `metrics.growth_ceiling`: independent of the horizon and of "
            "`divergence_bound`; docs/metrics.md). "
            f"Off the diagonal kappa_g c_a = 1 (where the theory's exponent is 0), `unstable` (growth rate > "
            f"`metrics.growth_tol`) agrees with kappa_g c_a > 1 in {100 * agree:.1f} % of the cells. Over the "
            f"{int(unstable_th.sum())} cells with kappa_g c_a > 1 the fitted exponent is within "
            f"{100 * float(rel.median()):.2g} % (median) and {100 * float(rel.max()):.2g} % (max) of the theory's "
            f"sigma (kappa_g c_a - 1), and within {100 * float(rel_d.median()):.2g} % (median) and "
            f"{100 * float(rel_d.max()):.2g} % (max) of the fixed step's own exponent ln(1 + dt lambda)/dt (the large "
            f"exponents of the top right corner are where the two differ: dt lambda is not small there); the largest "
            f"|growth rate| of a stable cell is {stable_max:.3g} /s.", ""]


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
    for fn in (strength_x_gain, unstable_map, topology, detector_chi):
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
