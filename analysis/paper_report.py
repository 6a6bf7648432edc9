"""The written outputs of ``jaxtvfc paper`` (:mod:`jaxtvfc.analysis.paper`): Table I, the Monte Carlo tables, REPORT.md.

Table I as the paper prints it and beside it the paired and unpaired readings
(:func:`table1_rows`, :func:`table1_reference_rows`), the Monte Carlo tables of every case and
metric (:func:`write_tables`), and the report (:func:`write_report`): Table I, the claims'
verdicts, the disagreements, every choice the paper left open and the realism values. Timings
live only in ``run_info.json``, so a rerun rewrites these files byte for byte.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from jaxtvfc import io as _io

from jaxtvfc.analysis.paper_cases import CASES, PAPER_TABLE1, TABLE1_ROWS, fmt_ci, mc_stats


# ----------------------------------------------------------------------------------------------
# Tables
# ----------------------------------------------------------------------------------------------


def _stat(results, case, metric, scale=1.0, digits=3):
    return fmt_ci(mc_stats(results[case]["summary"][metric]), scale, digits)


def table1_rows(scenarios, results) -> list[dict]:
    """Table I re-created: our Rbar_s^exp (realism off / on) beside the paper's, plus R_s, t_r - t_a, min I."""
    rows = []
    for suf, layer in (("", "off"), ("_real", "on")):
        for base, label, ro in TABLE1_ROWS:
            name = base + suf
            s = results[name]["summary"]
            W = scenarios[name].params.window
            st = mc_stats(s["modified_restoration"])
            rows.append(dict(
                case=name, description=label, resilient_operation=ro, realism=layer,
                paper_rbar_pct=PAPER_TABLE1[base], rbar_pct_mean=100 * st["mean"],
                rbar_pct_ci_lo=100 * st["ci_lo"], rbar_pct_ci_hi=100 * st["ci_hi"],
                rbar_pct_p2_5=100 * st["p2_5"], rbar_pct_p97_5=100 * st["p97_5"],
                restoration_mean=mc_stats(s["restoration"])["mean"],
                time_to_recover_mean=mc_stats(s["time_to_recover"])["mean"],
                recovered_frac=float(np.mean(s["recovered"])),
                min_index_mean=mc_stats(s["min_index"])["mean"],
                nor_integral_mean=mc_stats(
                    s["mean_index_window"] / np.where(s["modified_restoration"] < 1, 1 - s["modified_restoration"], 1)
                )["mean"] * float(W[1] - W[0]),
                seeds=int(s["min_index"].shape[0]),
                derived_from_twin=results[name].get("derived", ""),
            ))
    return rows


TABLE1_REFERENCE_TEXT = (
    "Paired: each run against its attack-free twin on the same noise (the engine's `modified_restoration`, "
    "table1.md). Unpaired: run s against the attack-free run of seed s + 1 (mod S), an independent noise draw, "
    "as the paper's Rbar_s^exp divides two separate flights (`jaxtvfc.engine.unpaired_rbar`). Mean [95 % "
    "interval of the mean] over the seeds; the 2.5-97.5 % column is the spread of single unpaired flights. "
    "Readings: ideal (realism off); realism on (sample-and-hold, latency, saturation, lag); velocity "
    "disturbance (the `_dist` cases: the ideal cases with the velocity-channel noise `noise.vel` raised until "
    "the attack-free index on the window is the experiment's 0.984 = 24.61 / 25, see sweeps/paper/exp_s1_normal_dist.toml).")

#: The readings of the Table I cases: file suffix -> what the case models.
READINGS = [
    ("", "ideal (realism off)"),
    ("_real", "realism on"),
    ("_dist", "velocity disturbance"),
]


def unpaired_rbar_seeds(summary: dict) -> np.ndarray:
    """Per seed, Rbar_s^exp against the attack-free run of the next seed (:func:`jaxtvfc.engine.unpaired_rbar`):
    the paper's two-flight reading. The twin's mean index on the window is recovered from the paired
    number, I_ref = I / (1 - Rbar) (the twin-derived attack-free case: its own index)."""
    from jaxtvfc.engine import unpaired_rbar

    a = np.asarray(summary["mean_index_window"], float)
    r = np.asarray(summary["modified_restoration"], float)
    return unpaired_rbar(a, a / np.where(r < 1, 1 - r, 1.0))


def table1_reference_rows(scenarios, results) -> list[dict]:
    """Table I under both references, paired (the twin on the same noise) and unpaired (the
    attack-free run of another seed), for every reading of the cases, with the attack-free index."""
    rows = []
    for suf, reading in READINGS:
        for base, label, ro in TABLE1_ROWS:
            s = results[base + suf]["summary"]
            pa, un = mc_stats(s["modified_restoration"]), mc_stats(unpaired_rbar_seeds(s))
            a = np.asarray(s["mean_index_window"], float)
            ref = mc_stats(a / np.where(s["modified_restoration"] < 1, 1 - s["modified_restoration"], 1.0))
            rows.append(dict(case=base + suf, description=label, resilient_operation=ro, reading=reading,
                             paper_rbar_pct=PAPER_TABLE1[base],
                             paired_pct_mean=100 * pa["mean"], paired_pct_ci_lo=100 * pa["ci_lo"],
                             paired_pct_ci_hi=100 * pa["ci_hi"], paired_pct_p2_5=100 * pa["p2_5"],
                             paired_pct_p97_5=100 * pa["p97_5"],
                             unpaired_pct_mean=100 * un["mean"], unpaired_pct_ci_lo=100 * un["ci_lo"],
                             unpaired_pct_ci_hi=100 * un["ci_hi"], unpaired_pct_p2_5=100 * un["p2_5"],
                             unpaired_pct_p97_5=100 * un["p97_5"],
                             attack_free_index_mean=ref["mean"], seeds=pa["n"]))
    return rows


def table1_reference_markdown(scenarios, results) -> str:
    """:func:`table1_reference_rows` as Markdown: one line per case and reading."""
    body = []
    for r in table1_reference_rows(scenarios, results):
        ci = "[{:.3g}, {:.3g}]"
        body.append([r["description"], r["resilient_operation"], r["reading"], f"{r['paper_rbar_pct']:.2f} %",
                     f"{r['paired_pct_mean']:.3g} " + ci.format(r["paired_pct_ci_lo"], r["paired_pct_ci_hi"]) + " %",
                     f"{r['unpaired_pct_mean']:.3g} " + ci.format(r["unpaired_pct_ci_lo"], r["unpaired_pct_ci_hi"]) + " %",
                     ci.format(r["unpaired_pct_p2_5"], r["unpaired_pct_p97_5"]) + " %",
                     f"{r['attack_free_index_mean']:.4f}"])
    header = ["Case (Scenario 1)", "RO", "reading", "paper", "paired Rbar_s^exp", "unpaired Rbar_s^exp",
              "unpaired: 2.5-97.5 % over seeds", "attack-free mean I on [15, 40] s"]
    return _md_table(header, body)


def _md_table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(x).replace("|", "\\|") for x in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def table1_markdown(scenarios, results) -> str:
    """Table I as Markdown (ours: mean [95 % CI of the mean] over seeds)."""
    body = []
    for base, label, ro in TABLE1_ROWS:
        r = [label, ro, f"{PAPER_TABLE1[base]:.2f} %"]
        for suf in ("", "_real"):
            r.append(_stat(results, base + suf, "modified_restoration", 100, 3) + " %")
        r += [_stat(results, base, "restoration"), _stat(results, base, "time_to_recover"),
              _stat(results, base, "min_index", digits=4),
              _stat(results, base + "_real", "restoration"), _stat(results, base + "_real", "time_to_recover"),
              _stat(results, base + "_real", "min_index", digits=4)]
        body.append(r)
    header = ["Case (Scenario 1)", "RO", "paper Rbar_s^exp", "ours, realism off", "ours, realism on",
              "R_s off", "t_r - t_a off [s]", "min I off", "R_s on", "t_r - t_a on [s]", "min I on"]
    return _md_table(header, body)


def write_tables(out, scenarios, results, rows) -> None:
    """metrics_mc.{csv,md}, table1.{csv,md}."""
    import pandas as pd

    with _io.atomic_path(out / "metrics_mc.csv") as tmp:
        pd.DataFrame(rows).to_csv(tmp, index=False, float_format="%.6g")
    with _io.atomic_path(out / "table1.csv") as tmp:
        pd.DataFrame(table1_rows(scenarios, results)).to_csv(tmp, index=False, float_format="%.6g")
    with _io.atomic_path(out / "table1_reference.csv") as tmp:
        pd.DataFrame(table1_reference_rows(scenarios, results)).to_csv(tmp, index=False, float_format="%.6g")
    _io.atomic_write_text(out / "table1_reference.md",
        "# Table I, paired and unpaired reference (Scenario 1, Rbar_s^exp over [15, 40] s)\n\n"
        + TABLE1_REFERENCE_TEXT + "\n\n" + table1_reference_markdown(scenarios, results))
    _io.atomic_write_text(out / "table1.md",
        "# Table I re-created (Scenario 1, Rbar_s^exp over [15, 40] s)\n\n"
        "Ours: mean [95 % interval of the mean] over the noise seeds; R_s, t_r - t_a and min I use the\n"
        "attack-free twin as reference (recovered when I >= I_ref - 1e-3). RO = resilient operation\n"
        "(CL-based gain tuning, mode cl_gain).\n\n" + table1_markdown(scenarios, results))
    body = []
    for c in CASES:
        s = results[c.name]["summary"]
        n = s["min_index"].shape[0]
        body.append([c.name, c.figure, n, _stat(results, c.name, "modified_restoration", 100) + " %",
                     _stat(results, c.name, "restoration"), _stat(results, c.name, "time_to_recover"),
                     f"{np.mean(s['recovered']):.2f}", _stat(results, c.name, "min_index", digits=4),
                     _stat(results, c.name, "mean_index_window", digits=4),
                     f"{np.mean(s['diverged']):.2f}",
                     "-" if c.twin_of else _stat(results, c.name, "false_alarm_rate", digits=2)])
    header = ["case", "figure", "seeds", "Rbar_s^exp", "R_s", "t_r - t_a [s]", "recovered", "min I",
              "mean I on window", "diverged", "false-alarm rate"]
    _io.atomic_write_text(out / "metrics_mc.md",
        "# Every case: Monte Carlo summary (mean [95 % CI of the mean])\n\n"
        "Full statistics of every metric (mean, CI, 2.5/97.5 % spread over seeds, per-agent detection\n"
        "delays) are in `metrics_mc.csv`. Attack-free cases marked by `-` are read from the attack-free\n"
        "twin of an attacked case (same noise).\n\n" + _md_table(header, body))


# ----------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------

OPEN_CHOICES = [
    ("Formation schedule (NOTES 4)", "Simulation: hexagon held to 12 s, quintic C2 change to the rectangle reached at 15 s, rectangle 15-30 s, change 30-45 s to the triangle. Experiments: start in the hexagon; S1 changes 10-20 s and 20-30 s, S2 5-20 s and 20-35 s."),
    ("Formation size", "Circumradius 1 m (simulation), 0.5 m (experiments); rectangle 2 size x size; agents numbered counter-clockwise from +x."),
    ("Sensing topology (NOTES 5)", "Ring 1-2-...-6-1 plus chords 2-6 and 3-5 (connected, degrees 2-3, agents 1 and 4 not adjacent)."),
    ("Simulation Q, R and noise (NOTES 6)", "The experiments' Q = 0.02^2 I, R_gps = R_rel = (5e-4)^2 I with matching sensor noise; Figs. 3-4 (mode none, estimator not in the loop) are run noise-free."),
    ("Velocity in the prediction (NOTES 8)", "velocity_blend = 0.5: mean of xdot(k-1) (alg:1) and xdot(k) (eq:state_estimate), exact under the zero-order hold."),
    ("Dimension of the EIF (NOTES 9)", "n-dimensional (2-D simulation, 3-D experiments), isotropic covariances."),
    ("Gain tuning (NOTES 10)", "Projection 0 <= kappa_g <= nominal kappa_g (2 in the simulation, 0.8 in S1, 0.4 in S2 = the caption's bound); tuning from 10 s in every case (not given for the experiments); the attacker's xi uses the nominal kappa_g; explicit Euler at the command period."),
    ("Agent 4's attack in Figs. 9-12 (NOTES 7)", "Both shipped: unstable (text) and U-hybrid delta = 2, Delta = [-2, -2], c_a = 5 (caption)."),
    ("'Additive' with delta_x1 = 2 in the captions", "Additive means delta = 1 (Sec. III-B), so agent 1's additive attack is x + [-2, -2]."),
    ("Unstable onset (NOTES 2)", "Attacks start at xi ~ 0; noise (or, noise-free, the O(dt) residue) sets the growth off. Rates, not trajectories, are compared."),
    ("Restoration tolerance (NOTES 11)", "Recovered when I >= I_ref - 1e-3 against the attack-free twin with the same noise; R_s integrates 1 - I from t_a to the last unrecovered step (to the end when never recovered)."),
    ("Rbar_s^exp reference", "Nor = attack-free twin of the same case (same noise, same mode), window [15, 40] s; duration of the experiments 40 s. The paper divides two separate flights: table1_reference.md also gives the unpaired reading (the twin of the next seed)."),
    ("Attack-free level (Table I caption: 0.985)", "The `_dist` cases raise the velocity-channel noise (noise.vel, the filter's Q unchanged) until the attack-free index on the window is 24.61 / 25, fitted by `jaxtvfc calibrate` (results/calibration/disturbance)."),
    ("Divergence (NOTES 16)", "A run whose tracking error exceeds 1e6 m is frozen and scored I = 0 from then on (flagged diverged)."),
    ("Scenario 2 attack and index weights", "Not given: S1's Delta = [-1.5, -2.5, -1.0] m at 15 s, unstable c_a = 5 at 20 s, vartheta = 20, alpha = 3."),
    ("Scenario 1 trajectory", "Stationary h^d = [0, 0, 0.9] m written as a zero-amplitude lemniscate so that Scenarios 1 and 2 share a compiled kernel (identical h, hdot = hddot = 0)."),
    ("Time step and integrator", "dt = 0.01 s, exact ZOH of the double integrator; realism runs use a 1/600 s base step."),
    ("Monte Carlo", "Noisy cases over the seeds 0..S-1 (the same keys in every case: paired comparisons); mean, 95 % Student-t interval of the mean and the 2.5-97.5 % spread."),
]

REALISM = [
    ("sense_every = 5 at dt = 1/600 s", "MOCAP sample-and-hold at 120 Hz", "paper, Sec. V"),
    ("command_every = 6", "commands (estimator, tuning, controller) at 100 Hz, held", "paper, Sec. V"),
    ("latency_steps = 12 (20 ms)", "one 120-Hz frame + processing + one 100-Hz radio slot", "assumed; order of the crazyswarm end-to-end latency (Preiss et al., ICRA 2017)"),
    ("u_max = 3.5 m/s^2", "g tan(20 deg): the firmware's roll/pitch limit", "bitcraze/crazyflie-firmware position_controller_pid.c (rLimit = pLimit = 20 deg)"),
    ("actuator_tau = 0.1 s", "first-order lag standing in for the on-board inner loop", "assumed order of magnitude (cf. Foerster 2015, Crazyflie 2.0 system identification, ETH)"),
]


#: The committed calibration study whose numbers the "why not closer" paragraph quotes (a checkout only; the
#: scenario folder resolved, so that a linked ``jaxtvfc/data`` finds the checkout too).
CALIBRATION_JSON = _io.sweeps_dir().resolve().parent / "results" / "calibration" / "calibration.json"


def _mean_pct(results, case: str) -> float:
    return 100 * float(np.mean(results[case]["summary"]["modified_restoration"]))


def why_not_closer(results, calibration: Optional[Path] = None) -> str:
    """The Table I discussion, every number measured: this run's readings (ideal, realism, velocity
    disturbance; paired and unpaired) and the calibration study's reach (``results/calibration``)."""

    base = ("exp_s1_additive_none", "exp_s1_additive_clgain", "exp_s1_add_unstable_clgain")
    unp = {c + suf: 100 * float(np.mean(unpaired_rbar_seeds(results[c + suf]["summary"])))
           for c in base for suf, _ in READINGS}
    nor_dist = float(np.mean(results["exp_s1_normal_dist"]["summary"]["mean_index_window"]))
    parts = [
        "Our no-resilience row is {:.3g} % (paper 23.78 %), the resilient rows {:.3g} % and {:.3g} % (paper 8.48 % "
        "and 8.99 %), realism off, paired. The reference does not explain the gap: unpaired (the attack-free run of "
        "another seed, as the paper's two flights) the rows are {:.3g} %, {:.3g} % and {:.3g} %. Neither does the "
        "attack-free level: the velocity disturbance that brings the attack-free index to {:.4f} (the experiment's "
        "0.984) moves the no-resilience row to {:.3g} % paired / {:.3g} % unpaired, away from the paper (the attacked "
        "flight's index falls with the reference's), and the resilient rows to {:.3g} % / {:.3g} %; the realism layer "
        "moves every row by at most {:.2g} percentage points.".format(
            _mean_pct(results, base[0]), _mean_pct(results, base[1]), _mean_pct(results, base[2]),
            unp[base[0]], unp[base[1]], unp[base[2]], nor_dist,
            _mean_pct(results, base[0] + "_dist"), unp[base[0] + "_dist"],
            _mean_pct(results, base[1] + "_dist"), _mean_pct(results, base[2] + "_dist"), _realism_shift(results))]
    path = CALIBRATION_JSON if calibration is None else calibration
    if not path.is_file():
        parts.append("The calibration study's numbers: `jaxtvfc calibrate sweeps/studies/calibrate_table1.toml`.")
        return " ".join(parts)
    cal = json.loads(path.read_text())
    if not all("design" in cal[m] and "mechanisms" in cal[m] for m in cal):  # a study of the earlier format
        parts.append("The calibration study's numbers: `jaxtvfc calibrate sweeps/studies/calibrate_table1.toml`.")
        return " ".join(parts)
    none_hi = max(max(v[0] for v in cal[m]["design"]["values"]) for m in cal)
    mech: dict = {}
    for m in cal:
        for q in cal[m]["mechanisms"]:
            labs = [k for k in q["rows"] if k.endswith(":rbar_exp")][1:]  # the resilient rows
            lo, hi = min(q["rows"][k]["min"] for k in labs), max(q["rows"][k]["max"] for k in labs)
            reached = any(q["rows"][k]["reached"] for k in labs)
            old = mech.get(q["name"], (np.inf, -np.inf, False))
            mech[q["name"]] = (min(old[0], lo), max(old[1], hi), old[2] or reached)
    gam, fits = [], []
    for m in cal:
        sl = cal[m]["tolerance"].get("slice")
        if not sl:
            continue
        labs = list(sl["within"])[1:]
        ok = np.all([sl["within"][k] for k in labs], axis=0)
        vals = [v for v, w in zip(sl["values"], ok) if w]
        ck = cal[m]["check"]["values"]
        cal_rows = " / ".join(f"{100 * ck[k]['calibrated_held_out']:.3g}" for k in ck)
        span = max(float(np.ptp(sl["fitted"][k])) for k in labs)
        se = max(float(np.max(sl["se"][k])) for k in labs)
        if vals:
            fits.append(f"`{m}`")
            gam.append(f"`{m}`: calibrated rows {cal_rows} % on held-out seeds, both resilient rows within 10 % for "
                       f"gamma in [{min(vals):.3g}, {max(vals):.3g}] /s along the slice")
        else:
            gam.append(f"`{m}`: calibrated rows {cal_rows} % on held-out seeds"
                       + (", at a point where the resilient rows do not depend on gamma (the tuning does not act)"
                          if span < 2 * se else "") + ", no gamma on the slice keeps both within 10 %")
    parts.append(
        "The calibration study (results/calibration/REPORT.md: a Sobol design of every unstated number, 16 seeds per "
        "point, bounded least squares, held-out seeds) gives the numbers behind this: no point of its design moves the "
        "no-resilience row above {:.3g} %. Alone (8-point sub-designs, the other numbers at their defaults) the "
        "mechanisms move the resilient rows over {}. Jointly: {}. That a tuning rate far below the stated 1 /s fits "
        "both resilient rows (reading {}) is a hypothesis about the experiment, not a finding.".format(
            100 * none_hi,
            ", ".join(f"{100 * lo:.2g}-{100 * hi:.3g} % ({n}; {'within' if r else 'never within'} 10 % of the paper)"
                      for n, (lo, hi, r) in mech.items()),
            "; ".join(gam), ", ".join(fits) or "none"))
    return " ".join(parts)


def _realism_shift(results) -> float:
    """Largest |Rbar_s^exp(realism on) - Rbar_s^exp(off)| over the Table I rows, in percentage points."""
    d = [abs(np.mean(results[b + "_real"]["summary"]["modified_restoration"])
             - np.mean(results[b]["summary"]["modified_restoration"])) for b, _, _ in TABLE1_ROWS]
    return 100 * max(d)


def write_report(out, scenarios, results, rows, claims_list, figs, info) -> None:
    """REPORT.md: Table I, claim-by-claim verdicts, disagreements, open choices, realism values."""
    seeds = info["seeds"]
    fit = info.get("growth_fit", {})
    t1 = table1_markdown(scenarios, results)
    lines = [
        "# Reproduction report: Resilient TVFC under GPS deception attacks",
        "",
        f"Generated by `jaxtvfc paper{' --quick' if info['quick'] else ''}` ({seeds} noise seeds per noisy case, "
        "float64). Every number below is computed by this run; timings, versions and the git revision are in "
        "[`run_info.json`](run_info.json).",
        "",
        "Figures: " + ", ".join(f"[`{f}`]({f})" for f in figs) + ". Tables: [`table1.md`](table1.md), "
        "[`metrics_mc.md`](metrics_mc.md) (every case and metric; full statistics in `metrics_mc.csv`).",
        "",
        "![Table I cases, Scenario 1](fig13_exp_s1.png)",
        "",
        "## Table I (Scenario 1, Rbar_s^exp over [15, 40] s)",
        "",
        "Ours: mean [95 % interval of the mean] over the seeds. Realism on: " + "; ".join(f"{a} ({b})" for a, b, _ in REALISM) + ".",
        "",
        t1,
        "",
        "**How close, and why not closer.** " + why_not_closer(results),
        "",
        "### Table I, paired and unpaired reference",
        "",
        TABLE1_REFERENCE_TEXT,
        "",
        table1_reference_markdown(scenarios, results),
        "",
        "## Claims of the paper vs this reproduction",
        "",
        _md_table(["id", "figure", "claim (paper)", "ours", "verdict"],
                  [[c["id"], c["figure"], c["claim"], c["ours"], c["verdict"]] for c in claims_list]),
        "",
        "## Disagreements explained",
        "",
    ]
    for c in claims_list:
        if c["verdict"] != "supported" and c["note"]:
            lines.append(f"* **{c['id']} ({c['figure']}), {c['verdict']}.** {c['note']}")
    lines += [
        f"* **Unstable attack.** With kappa_g c_a = {fit.get('kgca', 10):g} > 1 the closed loop obeys "
        f"xi' = sigma (kappa_g c_a - 1) xi: we fit d log|xi_4|/dt = {fit.get('mean', float('nan')):.4g} /s against the "
        f"predicted {fit.get('predicted', float('nan')):.4g} /s. In mode none the run leaves every bound within seconds; in "
        "modes cl/cl_gain the GPS is rejected once D_KL > chi and the loop is contained (C12). The paper's "
        "'oscillation' is not what its own model produces.",
        "* **Detection lock-in.** alg:1 predicts the cooperative-localization update from the neighbours' *desired* "
        "positions (NOTES 14): after a rejection, an agent whose neighbours are displaced keeps an estimate biased "
        "by their tracking errors, and may keep rejecting a healthy GPS. The false-alarm rates in `metrics_mc.md` "
        "show where this happens.",
        "* **Theorem 2** claims a strict decrease; its proof shows V(k|k) <= V(k|k-1) (NOTES 13). Not tested numerically here.",
        "",
        "## Every choice the paper left open",
        "",
    ]
    lines += [f"* **{a}.** {b}" for a, b in OPEN_CHOICES]
    lines += [
        "",
        "## Realism layer (Table I 'realism on')",
        "",
        _md_table(["setting", "meaning", "source"], [list(r) for r in REALISM]),
        "",
        "## Run",
        "",
        _md_table(["group (one compiled kernel)", "mode", "dim", "steps", "batch"],
                  [[", ".join(g["group"]), g["mode"], g["dim"], g["n_steps"], g["batch"]] for g in info["groups"]]),
        "",
        "Wall time per group and in total, the machine and the compilation cache: `run_info.json` (this report "
        "holds no timings, so that a rerun reproduces it byte for byte).",
        "",
    ]
    _io.atomic_write_text(out / "REPORT.md", "\n".join(lines))
