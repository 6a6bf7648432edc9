"""The calibration's reports: :func:`report_markdown` (one fit, ``calibration.md``) and
:func:`study_report` (a ``[calibrate]`` study's ``REPORT.md``), text from the result dicts of
:func:`jaxtvfc.sensitivity.calibrate.calibrate` (what ``calibration.json`` holds), so a report can
be re-rendered from the file without a fit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["report_markdown", "study_report"]


def _fmt(x: float) -> str:
    return f"{x:.4g}"


def report_markdown(title: str, rep: dict) -> str:
    """One fit as Markdown: solver diagnostics per start, fitted numbers, losses on fit and held-out
    seeds, residual per target, the tolerance set."""
    o = rep["options"]
    lines = [f"## {title}", "",
             f"Global design: {o['design']} Sobol points x {o['seeds']} fit seeds (seed {o['seed']}); "
             f"least squares (scipy trf, forward-mode Jacobian, at most {o['max_nfev']} evaluations) from the "
             f"{len(rep['starts'])} best design points; held-out: {o['seeds']} seeds of seed {o['holdout_seed']}.", "",
             "| start (design point, its loss) | status | message | nfev | njev | cost (L/2) | optimality (grad inf-norm) | loss | active bounds |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s in rep["starts"]:
        act = ", ".join(f"`{k}` {'lo' if a < 0 else 'hi'}" for k, a in s["active_bounds"].items() if a) or "none"
        lines.append(f"| {s['design_point']} ({s['design_loss']:.4g}) | {s['status']} | {s['message']} | {s['nfev']} | "
                     f"{s['njev']} | {s['cost']:.4g} | {s['optimality']:.3g} | {s['loss']:.4g} | {act} |")
    b = rep["best"]
    lines += ["", "| free number | bounds | default | best design point | calibrated | fitted by trf |",
              "|---|---|---|---|---|---|"]
    d0 = rep["starts"][b["start"]]["start"]
    for f, v, d in zip(rep["free"], b["theta"], d0):
        lines.append(f"| `{f['key']}` | [{f['lo']:g}, {f['hi']:g}]{' (log)' if f['log'] else ''} | {f['default']:.4g} | "
                     f"{d:.4g} | {v:.4g} | {'yes' if f['fit'] else 'no (held)'} |")
    ck = rep["check"]["loss"]
    lines += ["", "| loss L | default numbers | calibrated numbers |", "|---|---|---|",
              f"| fit seeds | {ck['default_fit']:.4g} | {ck['calibrated_fit']:.4g} |",
              f"| held-out seeds | {ck['default_held_out']:.4g} | {ck['calibrated_held_out']:.4g} |", "",
              "| target | paper | default (held-out, paired) | calibrated (fit seeds) | calibrated (held-out, paired) | "
              "calibrated (held-out, unpaired) | scaled residual (fit) |", "|---|---|---|---|---|---|---|"]
    for t in rep["targets"]:
        v = rep["check"]["values"][t["label"]]
        lines.append(f"| {t['label']} | {_fmt(t['target'])} | {_fmt(v['default_held_out'])} +- {v['default_held_out_se']:.2g} | "
                     f"{_fmt(v['calibrated_fit'])} +- {v['calibrated_fit_se']:.2g} | {_fmt(v['calibrated_held_out'])} +- "
                     f"{v['calibrated_held_out_se']:.2g} | {_fmt(v['calibrated_held_out_unpaired']) if np.isfinite(v['calibrated_held_out_unpaired']) else '-'} | "
                     f"{t['residual']:+.3g} |")
    tol = rep["tolerance"]
    lines += ["", f"Tolerance set: {tol['n_points']} of {tol['n_design']} design points have every target within "
              f"rel_tol = {o['rel_tol']:g}."]
    if tol["n_points"]:
        lines.append("Ranges over them: " + "; ".join(f"`{k}` [{r[0]:.3g}, {r[1]:.3g}]" for k, r in tol["ranges"].items()) + ".")
    sl = tol.get("slice")
    if sl:
        labs = list(sl["within"])
        allw = np.all([sl["within"][lab] for lab in labs], axis=0)
        inside = [v for v, w in zip(sl["values"], allw) if w]
        lines += ["", f"Slice through the calibrated point along `{sl['key']}` ({len(sl['values'])} values, the others "
                  "held; a slice, not a profile): " + (f"every target within tolerance for {sl['key']} in "
                  f"[{min(inside):.3g}, {max(inside):.3g}] (grid values)." if inside else "no value brings every target within tolerance.")]
    return "\n".join(lines) + "\n"


def _pct(x: float) -> str:
    return f"{100 * x:.3g} %"


def _free_table(frees, r0: dict) -> list[str]:
    """The free numbers: bounds, defaults, whether least squares moves them, sources."""
    bounds = ["| free number | bounds | default | fitted by least squares | source |", "|---|---|---|---|---|"]
    for f, fr in zip(frees, r0["free"]):
        bounds.append(f"| `{f['key']}` | [{f['lo']:g}, {f['hi']:g}]{' (log)' if f.get('log') else ''} | {fr['default']:.4g} | "
                      f"{'yes' if fr['fit'] else 'no (design only)'} | {f.get('source', '')} |")

    return bounds


def _summary_table(results: dict, modes, labels, short, r0: dict) -> list[str]:
    """Losses and held-out values per mode reading (default and calibrated numbers)."""
    # Summary table: losses and values per mode reading.
    summ = ["| mode reading | loss default (fit / held-out) | loss calibrated (fit / held-out) | "
            + " | ".join(f"{s} (paper {_pct(t['target'])}): default / calibrated, held-out" for s, t in zip(short, r0["targets"]))
            + " |", "|---|---|---|" + "---|" * len(labels)]
    for m in modes:
        ck = results[m]["check"]
        cells = [f"{_pct(ck['values'][lab]['default_held_out'])} / {_pct(ck['values'][lab]['calibrated_held_out'])}"
                 for lab in labels]
        summ.append(f"| `{m}` | {ck['loss']['default_fit']:.4g} / {ck['loss']['default_held_out']:.4g} | "
                    f"{ck['loss']['calibrated_fit']:.4g} / {ck['loss']['calibrated_held_out']:.4g} | " + " | ".join(cells) + " |")

    return summ


def _reach_table(results: dict, modes, labels, short, r0: dict) -> list[str]:
    """Reach per mechanism: each row over the mechanism's sub-design, per mode reading."""
    # Reach per mechanism.
    reach = ["| mechanism (its numbers alone, others at default) | mode reading | "
             + " | ".join(f"{s} (paper {_pct(t['target'])})" for s, t in zip(short, r0["targets"])) + " |",
             "|---|---|" + "---|" * len(labels)]
    for q, mech in enumerate(r0["mechanisms"]):
        for m in modes:
            mr = results[m]["mechanisms"][q]
            cells = []
            for lab in labels:
                x = mr["rows"][lab]
                at = ", ".join(f"{k.split('.')[-1]}={v:.3g}" for k, v in x["at"].items())
                cells.append(f"{_pct(x['min'])} to {_pct(x['max'])}; {'**reached**' if x['reached'] else 'not reached'} "
                             f"(closest {_pct(x['closest'])} at {at})")
            reach.append(f"| {mech['name']} | `{m}` | " + " | ".join(cells) + " |")

    return reach


def _design_reach(results: dict, modes, o: dict, short) -> list[str]:
    """Each row's range over the global design (every number free at once), per mode reading."""
    lines_g = []
    for m in modes:
        dv = np.asarray(results[m]["design"]["values"])
        rng = "; ".join(f"{s} {_pct(dv[:, j].min())} to {_pct(dv[:, j].max())}" for j, s in enumerate(short))
        lines_g.append(f"* `{m}`: over the {o['design']} design points (every number free at once): {rng}.")
    return lines_g


def _design_hypothesis(results: dict, modes, labels, res_rows, o: dict) -> list[str]:
    """The design points that bring every resilient row within tolerance, per mode reading."""
    hyp = []
    ri = [labels.index(lab) for lab in res_rows]
    for m in modes:
        dv = np.asarray(results[m]["design"]["values"])
        ys = np.asarray([t["target"] for t in results[m]["targets"]])
        ok = np.all(np.abs(dv[:, ri] - ys[ri]) <= o["rel_tol"] * np.abs(ys[ri]), axis=1) if ri else np.zeros(0, bool)
        pts = np.asarray(results[m]["design"]["points"])
        rng = "; ".join(f"`{f['key']}` [{pts[ok, j].min():.3g}, {pts[ok, j].max():.3g}]"
                        for j, f in enumerate(results[m]["free"])) if ok.any() else ""
        hyp.append(f"* `{m}`, design: {int(ok.sum())} of {len(ok)} design points bring both resilient rows within "
                   f"tolerance (every number free){': ' + rng if rng else ''}.")
    return hyp


def _slice_hypothesis(results: dict, modes, res_rows, o: dict) -> list[str]:
    """The tolerance slice through each calibrated point (a slice, not a profile)."""
    hyp = []
    for m in modes:
        sl = results[m]["tolerance"].get("slice")
        if not sl:
            continue
        within = np.all([sl["within"][lab] for lab in res_rows], axis=0) if res_rows else np.zeros(0, bool)
        inside = [v for v, w in zip(sl["values"], within) if w]
        th = results[m]["best"]["theta"]
        gi = next(i for i, f in enumerate(results[m]["free"]) if f["key"] == sl["key"])
        txt = (f"both resilient rows within {o['rel_tol']:g} of the paper for `{sl['key']}` in "
               f"[{min(inside):.3g}, {max(inside):.3g}] /s (grid of {len(sl['values'])} values, log-uniform over "
               f"[{sl.get('lo', min(sl['values'])):.3g}, {sl.get('hi', max(sl['values'])):.3g}])"
               if inside else "no value brings both resilient rows within tolerance")
        flat = ""
        if res_rows:
            span = max(float(np.ptp(sl["fitted"][lab])) for lab in res_rows)
            se = max(float(np.max(sl["se"][lab])) for lab in res_rows)
            if span < 2 * se:
                flat = (f" The resilient rows do not depend on `{sl['key']}` there (their range along the slice, "
                        f"{100 * span:.2g} percentage points, is below two standard errors): at this point the "
                        "tuning does not act, so the fit reaches the rows' size by another route (measured: the "
                        "slice; what blocks the tuning is not measured here).")
        hyp.append(f"* `{m}`, slice: calibrated `{sl['key']}` = {th[gi]:.3g}; along the slice, {txt}.{flat}")

    return hyp


def study_report(path, doc: dict, out, results: dict) -> str:
    """``REPORT.md`` of a study from its results (``calibration.json``); returns the text."""
    from jaxtvfc import io

    cal = doc["calibrate"]
    frees = cal.get("free", [])
    modes = list(results)
    r0 = results[modes[0]]
    o = r0["options"]
    labels = [t["label"] for t in r0["targets"]]
    short = [lab.split(":")[0] for lab in labels]
    res_rows = [lab for lab, row in zip(labels, cal.get("row", [])) if row.get("resilient", False)]
    bounds = _free_table(frees, r0)
    summ = _summary_table(results, modes, labels, short, r0)
    reach = _reach_table(results, modes, labels, short, r0)
    lines_g = _design_reach(results, modes, o, short)
    hyp = _design_hypothesis(results, modes, labels, res_rows, o) + _slice_hypothesis(results, modes, res_rows, o)
    wall = sum(results[m].get("wall_s", 0.0) for m in modes)
    n_mech = len(r0["mechanisms"])
    n_pts = 1 + o["design"] + n_mech * o["mechanism_points"]
    text = "\n".join([
        f"# Calibration study `{cal.get('name', path.stem)}`", "",
        f"Regenerate: `jaxtvfc calibrate {path.as_posix()} --out {Path(out).as_posix()}` "
        f"({wall:.0f} s wall for the {len(modes)} mode readings on this run's machine, in `calibration.json`). "
        f"Per mode reading: {n_pts} points (the defaults, a {o['design']}-point Sobol design of all "
        f"{len(frees)} free numbers, {n_mech} mechanism sub-designs of {o['mechanism_points']} points) x "
        f"{o['seeds']} common fit seeds (seed {o['seed']}) in one batched engine call per Config; then "
        f"scipy `least_squares` (trf, bounded, forward-mode Jacobian) from the {o['starts']} best design points "
        f"(at most {o['max_nfev']} evaluations each); the default and calibrated numbers re-evaluated on "
        f"{o['seeds']} held-out seeds (seed {o['holdout_seed']}, disjoint keys).", "",
        f"Loss L = sum of squared scaled residuals (J - y) / ({o['rel_tol']:g} y): a target is *reached* when "
        f"|J - y| <= {o['rel_tol']:g} y. This is a tolerance, not a likelihood (the paper gives one flight per row). "
        "Values are means over seeds +- their standard error; *paired* = against the attack-free twin on the "
        "same noise (our Rbar_s^exp), *unpaired* = against the attack-free run of another seed (the paper's two "
        "flights, `jaxtvfc.engine.unpaired_rbar`).", "",
        "## Free numbers", "", *bounds, "",
        "`realism.actuator_tau` starts at 2 ms, not 0: the lag enters as exp(-dt/tau), which has a branch at "
        "tau = 0 and is flat to all orders as tau -> 0+, so its derivative there is structurally 0 (not a sign "
        "that the lag is unidentifiable); the design, not the gradient, covers the region near 0.", "",
        "## Default and calibrated numbers, fit and held-out seeds", "", *summ, "",
        "## Reach per mechanism", "",
        f"Each mechanism's numbers over a {o['mechanism_points']}-point Sobol sub-design of their box, every other "
        "number at its default; range of each row over it, whether some point is within tolerance, and the closest "
        "point (fit seeds).", "", *reach, "", *lines_g, "",
        "## The tuning-rate hypothesis", "",
        "Hypothesis (not a finding of the paper, which states gamma = 1 /s): the resilient rows of Table I "
        "reflect a tuning rate far below 1 /s, i.e. the tuned kappa_g falls slowly after detection. Its "
        "interval below is a tolerance interval along a slice through the calibrated point (the other "
        "numbers held at their calibrated values), fit seeds; it is not a confidence interval and not a "
        "re-optimised profile.", "", *hyp, "",
        "![calibration](calibration.png)", "",
        *[report_markdown(f"mode reading `{m}`", results[m]) for m in modes]])
    io.atomic_write_text(Path(out) / "REPORT.md", text + "\n")
    return text
