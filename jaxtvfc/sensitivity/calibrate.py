r"""Calibration: fit free scenario numbers to target metric values through the closed loop.

A *row* is one scenario (its Config and Params) with targets :math:`y_{r,m}` for some of the
differentiable objectives :data:`jaxtvfc.sensitivity.derivatives.OBJECTIVES` (``rbar_exp`` is
Table I's :math:`\bar R_s^{exp}`). The free numbers :math:`\theta \in [lo, hi]` (scenario keys, one
scalar each) are shared by every row. With :math:`J_{r,m}(\theta)` the objective averaged over the
rows' noise seeds and the scale :math:`s_{r,m} =` ``rel_tol`` :math:`\max(|y_{r,m}|,` ``abs_floor``:math:`)`,

.. math:: r_{r,m}(\theta) = (J_{r,m}(\theta) - y_{r,m}) / s_{r,m}, \qquad L(\theta) = \sum r^2 .

**Fit.** :math:`\theta = lo + u\,(hi - lo)`; Adam on :math:`u` (optax:
``chain(clip_by_global_norm, adam)``), each step followed by the projection :math:`u \leftarrow
\mathrm{clip}(u, 0, 1)` (bounds by projection), from ``starts`` points of a scrambled Sobol design
of the box (multi-start; all starts advance together as one ``vmap``). The hard switches of
``cl``/``cl_gain`` (accept/reject, projection) are relaxed when ``relax`` is set (``Config.relax``,
``docs/sensitivity.md``); the objectives themselves are the smooth ones of ``derivatives``.

**Identifiability** at the best start :math:`\hat\theta`: the Jacobian :math:`G = \partial r/\partial\theta`
(forward mode), the Gauss-Newton Hessian / Fisher information :math:`F = G^\top G` (unit noise on the
scaled residuals), its eigen-decomposition (a direction with eigenvalue :math:`\ll 1` is not pinned
down by the targets: moving along it by one bound-width changes :math:`L` by less than 1), and
per free number the profile interval of the quadratic model of :math:`L`:
:math:`\hat\theta_i \pm \sqrt{\chi^2_{1,0.95}\,(F^{+})_{ii}}`, cut to the bounds (the profile of a
quadratic is exact; ``inf`` half-width where :math:`F` is singular along :math:`e_i`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import chdtri

from jaxtvfc.config import Config, Params
from jaxtvfc.errors import ScenarioError
import jaxtvfc.sensitivity.derivatives as S

__all__ = ["CHI2_1_95", "Free", "Row", "apply_free", "calibrate", "make_free", "report_markdown", "residuals_and_jacobian", "run_study", "study_report"]

CHI2_1_95 = float(chdtri(1, 0.05))
"""The 95 % quantile of chi-square with one degree of freedom (profile-likelihood threshold), from
scipy (``chdtri(1, 0.05)`` = ``scipy.stats.chi2.isf(0.05, 1)``, 3.8414588206941285)."""


class Free(NamedTuple):
    """One free number: a scenario key (one scalar), its Params leaf and its bounds."""

    key: str
    leaf: str
    row: int | None
    lo: float
    hi: float
    base: float


class Row(NamedTuple):
    """One scenario with targets: ``targets`` maps objective names to values."""

    name: str
    cfg: Config
    params: Params
    doc: dict
    targets: dict


def make_free(doc: dict, params: Params, key: str, lo: float, hi: float) -> Free:
    """The :class:`Free` of a scenario key (``gains.kappa_g``, ``attack[0].delta``).

    Raises:
        ScenarioError: on ``--free``: bounds not ordered, an unknown key, or a key holding several numbers.
    """
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise ScenarioError("--free", f"{key}: bounds must be finite with LO < HI, got {lo}:{hi}")
    leaf, q = S.check_wrt_key(key)
    arr = np.asarray(getattr(params, leaf), dtype=float)
    if q is not None:
        rows = S.attack_rows(doc, arr.shape[0])
        if q >= len(rows):
            raise ScenarioError("--free", f"{key}: the scenario has {len(rows)} [[attack]] table(s)")
        if arr.ndim != 1:
            raise ScenarioError("--free", f"{key} holds {arr.shape[1]} numbers: free numbers must be scalar keys")
        return Free(key, leaf, rows[q], float(lo), float(hi), float(arr[rows[q]]))
    p0 = float(np.max(np.abs(arr))) if arr.size else 0.0
    return Free(key, leaf, None, float(lo), float(hi), p0)


def apply_free(params: Params, free: Sequence[Free], theta) -> Params:
    """Params with each free number set to ``theta[i]``: an attack key sets its agent's row; any
    other key scales its leaf so that its largest magnitude becomes ``theta[i]`` (a leaf set with one
    number is set to exactly that number), or fills a leaf that is zero everywhere."""
    changes = {}
    for i, f in enumerate(free):
        leaf = changes.get(f.leaf, getattr(params, f.leaf))
        th = theta[i].astype(leaf.dtype)
        if f.row is not None:
            leaf = leaf.at[f.row].set(th)
        elif f.base == 0.0:
            leaf = jnp.full(leaf.shape, th, leaf.dtype)
        else:
            leaf = leaf * (th / f.base)
        changes[f.leaf] = leaf
    return params._replace(**changes)


_ROW_KERNELS: dict = {}
"""(cfg, temperature, seeds, free) -> the jitted forward-mode kernel of one row (shared by every row,
start and call with that Config: one compile per Config)."""


def _row_kernel(cfg: Config, temperature: float, n_seeds: int, free: tuple):
    """``(params0, theta (S, D), keys) -> (values (S, 6), jac (S, 6, D))``: every start's
    objectives (mean over the keys) and their Jacobian in one forward-mode pass."""
    k = (cfg, float(temperature), n_seeds, free)
    if k not in _ROW_KERNELS:
        def one(params, theta, keys):
            def vals(th):
                p = apply_free(params, free, th)
                v = jax.vmap(lambda kk: jnp.asarray(S.run_objectives(cfg, p, kk, temperature=temperature)))(keys)
                return jnp.mean(v, axis=0)

            jac, v = jax.jacfwd(lambda th: (vals(th), vals(th)), has_aux=True)(theta)
            return v, jac

        _ROW_KERNELS[k] = jax.jit(jax.vmap(one, in_axes=(None, 0, None)))
    return _ROW_KERNELS[k]


def _pieces(rows: Sequence[Row], rel_tol: float, abs_floor: float):
    labels, pieces = [], []
    for i, r in enumerate(rows):
        for m, y in r.targets.items():
            if m not in S.OBJECTIVES:
                raise ScenarioError("--target", f"unknown metric {m!r}; allowed: {', '.join(S.OBJECTIVES)}")
            labels.append(f"{r.name}:{m}")
            pieces.append((i, S.OBJECTIVES.index(m), float(y), rel_tol * max(abs(float(y)), abs_floor)))
    return labels, pieces


def residuals_and_jacobian(rows: Sequence[Row], free: Sequence[Free], theta, keys, *, temperature: float = 0.01,
                           rel_tol: float = 0.05, abs_floor: float = 1e-3):
    """Scaled residuals ``r (S, M)`` and their Jacobian ``G (S, M, D)`` at ``S`` points ``theta (S, D)``
    (rows and targets in order), with the labels and ``(target, scale)`` of each residual."""
    labels, pieces = _pieces(rows, rel_tol, abs_floor)
    out = {}
    for i, r in enumerate(rows):
        if any(pc[0] == i for pc in pieces):
            fn = _row_kernel(r.cfg, temperature, int(keys.shape[0]), tuple(free))
            v, jac = fn(r.params, jnp.asarray(theta), keys)
            out[i] = (np.asarray(v), np.asarray(jac))
    res = np.stack([(out[i][0][:, m] - y) / s for i, m, y, s in pieces], axis=1)
    G = np.stack([out[i][1][:, m, :] / s for i, m, y, s in pieces], axis=1)
    return res, G, labels, [(y, s) for _, _, y, s in pieces]


def calibrate(rows: Sequence[Row], free: Sequence[Free], *, starts: int = 4, steps: int = 40, lr: float = 0.05,
              seeds: int = 1, seed: int = 0, temperature: float = 0.01, relax: bool = False,
              rel_tol: float = 0.05, abs_floor: float = 1e-3, log=None) -> dict:
    """Fit the free numbers to the rows' targets (module docstring).

    The gradient of :math:`L` is :math:`2 G^\top r` from the forward-mode Jacobian that the
    identifiability analysis needs anyway (a handful of free numbers: forward mode is the cheap
    direction, and one compile per Config serves the fit and the Fisher information).

    Returns:
        dict with ``free`` (keys, bounds), ``starts`` (start point, fitted point, loss per start),
        ``best`` (fitted numbers, loss), ``targets`` (label, target, fitted value, scaled residual),
        ``identifiability`` (eigenvalues, eigenvectors, profile intervals), ``history`` (loss per
        step of each start).
    """
    import optax
    from scipy.stats import qmc

    if relax:
        rows = [r._replace(cfg=dataclasses.replace(r.cfg, relax=True)) for r in rows]
    D = len(free)
    if D == 0:
        raise ScenarioError("--free", "give at least one free number")
    lo = np.asarray([f.lo for f in free])
    hi = np.asarray([f.hi for f in free])
    keys = S.seeds_keys(seed, seeds)
    m = max(0, int(np.ceil(np.log2(max(1, starts)))))
    # scipy's ``seed=`` (not ``rng=``, which draws other points): the starts of the committed study.
    u0 = qmc.Sobol(D, scramble=True, seed=seed).random_base2(m)[:starts]  # pyright: ignore[reportCallIssue]
    u = jnp.asarray(u0)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(lr))
    state = jax.vmap(opt.init)(u)
    upd = jax.jit(jax.vmap(opt.update))
    history, best_u, best_l = [], np.asarray(u0), np.full(u0.shape[0], np.inf)
    best_r = best_G = np.zeros(0)
    for it in range(steps + 1):
        theta = lo + np.asarray(u) * (hi - lo)
        r, G, labels, ys = residuals_and_jacobian(rows, free, theta, keys, temperature=temperature,
                                                  rel_tol=rel_tol, abs_floor=abs_floor)
        L = np.sum(r * r, axis=1)
        history.append(L.tolist())
        improve = np.isfinite(L) & (L < best_l)
        if it == 0:
            best_r, best_G = r.copy(), G.copy()
        best_l = np.where(improve, L, best_l)
        best_u = np.where(improve[:, None], np.asarray(u), best_u)
        best_r = np.where(improve[:, None], r, best_r)
        best_G = np.where(improve[:, None, None], G, best_G)
        if log is not None:
            log(f"step {it}: loss per start " + ", ".join(f"{x:.4g}" for x in L))
        if it == steps:
            break
        g = 2.0 * np.einsum("sm,smd->sd", r, G) * (hi - lo)  # dL/du
        g = jnp.asarray(np.where(np.isfinite(g), g, 0.0))
        with jax.numpy_dtype_promotion("standard"):  # optax's bias correction: float ** int32 count
            updates, state = upd(g, state, u)
            u = jnp.clip(jnp.asarray(optax.apply_updates(u, updates)), 0.0, 1.0)  # bounds by projection
    b = int(np.argmin(best_l))
    th = lo + best_u[b] * (hi - lo)
    r, G = best_r[b], best_G[b]
    vals = np.asarray([y + s * res for (y, s), res in zip(ys, r)])
    F = G.T @ G
    w, V = np.linalg.eigh(F)
    Finv = np.linalg.pinv(F, rcond=1e-10, hermitian=True)
    rank = w > 1e-10 * max(float(w.max()), 1e-300)
    intervals = []
    for i, f in enumerate(free):
        # e_i outside the range of F (a flat direction of L): no finite interval.
        pinned = float(np.sum(V[i, :] ** 2 * rank)) > 0.999
        half = float(np.sqrt(CHI2_1_95 * max(Finv[i, i], 0.0))) if pinned else np.inf
        intervals.append(dict(key=f.key, value=float(th[i]), half_width=half,
                              lo=float(max(f.lo, th[i] - half)), hi=float(min(f.hi, th[i] + half)),
                              at_bound=bool(np.isclose(th[i], f.lo) or np.isclose(th[i], f.hi))))
    return dict(
        free=[dict(key=f.key, lo=f.lo, hi=f.hi) for f in free],
        starts=[dict(start=(lo + u0[j] * (hi - lo)).tolist(), fitted=(lo + best_u[j] * (hi - lo)).tolist(),
                     loss=float(best_l[j])) for j in range(len(best_l))],
        best=dict(start=b, theta=th.tolist(), loss=float(best_l[b])),
        targets=[dict(label=lab, target=y, scale=s, fitted=float(v), residual=float(res))
                 for lab, (y, s), v, res in zip(labels, ys, vals, r)],
        identifiability=dict(fisher=F.tolist(), eigenvalues=w.tolist(), eigenvectors=V.T.tolist(),
                             intervals=intervals),
        history=history,
        settings=dict(starts=starts, steps=steps, lr=lr, seeds=seeds, seed=seed, temperature=temperature,
                      relax=relax, rel_tol=rel_tol, abs_floor=abs_floor),
    )


def report_markdown(title: str, rep: dict) -> str:
    """One fit as Markdown: fitted numbers with intervals, residual per target, the Fisher eigen-directions."""
    lines = [f"## {title}", "",
             f"Best of {len(rep['starts'])} starts (start {rep['best']['start']}), loss {rep['best']['loss']:.4g}.", "",
             "| free number | bounds | fitted | 95 % profile interval | at a bound |", "|---|---|---|---|---|"]
    for f, iv in zip(rep["free"], rep["identifiability"]["intervals"]):
        ivs = "unbounded (not pinned)" if iv["half_width"] == float("inf") else f"[{iv['lo']:.4g}, {iv['hi']:.4g}]"
        lines.append(f"| `{f['key']}` | [{f['lo']:g}, {f['hi']:g}] | {iv['value']:.4g} | {ivs} | "
                     f"{'yes' if iv['at_bound'] else 'no'} |")
    lines += ["", "| target | value | fitted | scaled residual |", "|---|---|---|---|"]
    for t in rep["targets"]:
        lines.append(f"| {t['label']} | {t['target']:.4g} | {t['fitted']:.4g} | {t['residual']:+.3g} |")
    keys = [f["key"] for f in rep["free"]]
    lines += ["", "Fisher information eigen-directions (eigenvalue: direction over the free numbers):", ""]
    for w, v in zip(rep["identifiability"]["eigenvalues"], rep["identifiability"]["eigenvectors"]):
        comp = ", ".join(f"{c:+.2f} {k}" for c, k in zip(v, keys))
        lines.append(f"* {w:.3g}: {comp}")
    return "\n".join(lines) + "\n"


# --- calibration studies ([calibrate] files) ------------------------------------------------------


def _study_rows(path, doc: dict, mode: str) -> list[Row]:
    """The study's rows with the resilient ones set to the mode reading ``mode``."""
    from jaxtvfc.scenario import build_scenario, read_toml

    rows = []
    for i, r in enumerate(doc["calibrate"].get("row", [])):
        sdoc, _ = read_toml((path.parent / r["scenario"]).resolve())
        if r.get("resilient", False):
            sdoc["scenario"]["mode"] = mode
        sc = build_scenario(sdoc)
        rows.append(Row(r.get("name", sc.name), sc.config, sc.params, sdoc, dict(r["targets"])))
        del i
    if not rows:
        raise ScenarioError("calibrate.row", "a study needs at least one [[calibrate.row]]")
    return rows


def run_study(path, doc: dict, args, out) -> str:
    """Run a ``[calibrate]`` study under each mode reading; write ``calibration.json`` and
    ``REPORT.md`` into ``out``; return the report's text."""
    import json as _json

    from jaxtvfc import io

    cal = doc["calibrate"]
    modes = cal.get("modes", ["cl_gain"])
    opts = dict(starts=args.starts or cal.get("starts", 2), steps=args.steps or cal.get("steps", 10),
                lr=args.lr or cal.get("lr", 0.1), seeds=args.seeds or cal.get("seeds", 1), seed=args.seed,
                relax=bool(args.relax or cal.get("relax", False)), rel_tol=cal.get("rel_tol", 0.05))
    frees = cal.get("free", [])
    results = {}
    for mode in modes:
        rows = _study_rows(path, doc, mode)
        free = [make_free(rows[0].doc, rows[0].params, f["key"], f["lo"], f["hi"]) for f in frees]
        results[mode] = calibrate(rows, free, log=print, **opts)
    io.atomic_write_text(Path(out) / "calibration.json", _json.dumps(results, indent=1) + "\n")
    return study_report(path, doc, out, results)


def study_report(path, doc: dict, out, results: dict) -> str:
    """``REPORT.md`` of a study from its results (``calibration.json``); returns the text."""
    import json as _json

    from jaxtvfc import io

    cal = doc["calibrate"]
    frees = cal.get("free", [])
    modes = list(results)
    opts = results[modes[0]]["settings"]
    parts = [report_markdown(f"mode reading `{mode}`", results[mode]) for mode in modes]
    verdict = ["| mode reading | " + " | ".join(t["label"] for t in results[modes[0]]["targets"]) + " |",
               "|---|" + "---|" * len(results[modes[0]]["targets"])]
    for mode in modes:
        cells = []
        for t in results[mode]["targets"]:
            ok = abs(t["residual"]) <= 1.0
            cells.append(f"{t['fitted']:.4g} vs {t['target']:.4g}: {'reproduced' if ok else 'not reached'}")
        verdict.append(f"| `{mode}` | " + " | ".join(cells) + " |")
    summary = []
    for mode in modes:
        rep = results[mode]
        ok = [t["label"].split(":")[0] for t in rep["targets"] if abs(t["residual"]) <= 1.0]
        miss = [t for t in rep["targets"] if abs(t["residual"]) > 1.0]
        at_b = [iv["key"] for iv in rep["identifiability"]["intervals"] if iv["at_bound"]]
        n_all = len(rep["targets"])
        what = "all" if len(ok) == n_all else ("none" if not ok else "some")
        line = f"* `{mode}`: reproduces {what} of the {n_all} rows ({len(ok)}: {', '.join(ok) or '-'})."
        if miss:
            line += " Not reached: " + "; ".join(f"{t['label'].split(':')[0]} (best {100 * t['fitted']:.3g} % against "
                                               f"{100 * t['target']:.3g} %)" for t in miss) + "."
            if at_b:
                line += (" The best fit sits at the bound of " + ", ".join(f"`{k}`" for k in at_b)
                         + ": the descent pushes out of the plausible box, so within it these numbers do not "
                         "close the gap (a local statement: the best of the starts after the given steps).")
        summary.append(line)
    # What the verdicts imply (every number below is read off the fits).
    ro = [lab for lab, row in zip([t["label"] for t in results[modes[0]]["targets"]], cal.get("row", []))
          if row.get("resilient", False)]
    ro_best = {m: max((t["fitted"] for t in results[m]["targets"] if t["label"] in ro), default=float("nan"))
               for m in modes}
    ro_hit = [m for m in modes if all(abs(t["residual"]) <= 1.0 for t in results[m]["targets"] if t["label"] in ro)]
    free_keys = ", ".join(f"`{f['key']}`" for f in frees)
    if ro and not ro_hit:
        summary += ["", f"No mode reading brings the resilient rows to the paper's size with {free_keys} free in "
                    "their plausible boxes: the largest resilient-row value any fit reached is "
                    + ", ".join(f"{100 * v:.3g} % (`{m}`)" for m, v in ro_best.items())
                    + ". These mechanisms (inner-loop lag and sensing noise) therefore do not explain the paper's "
                    + " / ".join(f"{100 * t['target']:.3g} %" for t in results[modes[0]]["targets"] if t["label"] in ro)
                    + " under resilient operation in this model; the paper's experiment must hold something "
                    "outside them (the structural numbers not fitted here: sensing and command rates, latency; "
                    "the tuning schedule; or a different evaluation of the index), or the local descent "
                    "(few steps, few starts) missed a region of the box."]
    bounds = ["| free number | bounds | source |", "|---|---|---|"]
    for f in frees:
        bounds.append(f"| `{f['key']}` | [{f['lo']:g}, {f['hi']:g}] | {f.get('source', '')} |")
    text = "\n".join([
        f"# Calibration study `{cal.get('name', path.stem)}`", "",
        f"Regenerate: `jaxtvfc calibrate {path.as_posix()} --out {Path(out).as_posix()}`. "
        f"Settings: {_json.dumps(opts)}. A target counts as reproduced when its fitted value is within "
        f"rel_tol = {opts['rel_tol']:g} of it (|scaled residual| <= 1).", "",
        "## Free numbers", "", *bounds, "",
        "## Which rows each mode reading reproduces", "", *verdict, "", *summary, "",
        "![calibration](calibration.png)", "", *parts])
    io.atomic_write_text(Path(out) / "REPORT.md", text + "\n")
    return text
