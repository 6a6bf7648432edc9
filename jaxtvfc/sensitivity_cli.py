"""Console commands of the sensitivity tools (registered in :mod:`jaxtvfc.cli`).

* ``jaxtvfc sensitivity SCENARIO --wrt KEY,KEY --objective NAME [--seeds K] [--check-fd] [--json FILE]``:
  value, derivative and elasticity per key (:mod:`jaxtvfc.sensitivity`);
* ``jaxtvfc attack-search SCENARIO --agent 1 --budget B --stealth 0.9``: the worst GPS bias
  profile the detector cannot see (:mod:`jaxtvfc.attack_search`);
* ``jaxtvfc sobol SCENARIO --vary KEY=LO:HI ... --objective NAME``: SALib Sobol indices with the
  model evaluations batched through the kernel.

Each command enables float64 first (as every command of :mod:`jaxtvfc.cli`).
"""

from __future__ import annotations

import json
import time
from pathlib import Path


def _x64() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)


def _load(path, overrides):
    """(doc, scenario) with dotted overrides applied."""
    from jaxtvfc.scenario import build_scenario, read_toml
    from jaxtvfc.sweep.spec import parse_override, set_key

    doc, _ = read_toml(Path(path))
    for text in overrides or ():
        key, value = parse_override(text)
        set_key(doc, key, value, key)
    return doc, build_scenario(doc)


def _interval(x, axis=0):
    """Mean and 95 % interval of the mean over draws (Student t); a single draw: (x, x, x)."""
    import numpy as np
    from scipy import stats

    x = np.asarray(x, dtype=float)
    k = x.shape[axis]
    m = x.mean(axis)
    if k < 2:
        return m, m, m
    half = stats.t.ppf(0.975, k - 1) * x.std(axis, ddof=1) / np.sqrt(k)
    return m, m - half, m + half


def sensitivity_report(doc, sc, keys, objective: str, seeds: int = 1, seed: int = 0, check_fd: bool = False,
                       temperature: float = 0.01, mode: str = "auto") -> dict:
    """Value, derivative, elasticity (and central differences) of one objective per key input.

    Returns:
        A JSON-able dict: ``objective``, ``mode`` (forward/reverse), ``checkpoint``, ``seeds``,
        ``value`` (mean, lo, hi) and ``rows`` (one per scalar input).
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxtvfc import sensitivity as S
    from jaxtvfc.errors import ScenarioError

    if objective not in S.OBJECTIVES:
        raise ScenarioError("--objective", f"unknown objective {objective!r}; allowed: {', '.join(S.OBJECTIVES)}")
    idx = S.OBJECTIVES.index(objective)
    cfg, p0 = sc.config, sc.params
    inputs = S.resolve_keys(doc, p0, keys)
    theta0 = jnp.concatenate([jnp.asarray(k.value, p0.x0.dtype) for k in inputs])
    n_in = int(theta0.size)
    used = S.choose_mode(n_in, 1) if mode == "auto" else mode
    ckpt = "nested" if used == "reverse" else None
    k_seeds = seeds if cfg.noise else 1
    keys_ = S.seeds_keys(seed, k_seeds)

    def f(theta, key):
        v = S.run_objectives(cfg, S.apply_inputs(p0, inputs, theta), key, temperature=temperature, checkpoint=ckpt)
        return v[idx]

    def vg(theta, key):
        g = (jax.jacfwd if used == "forward" else jax.jacrev)(lambda th: (f(th, key), f(th, key)), has_aux=True)
        jac, val = g(theta)
        return val, jac

    t0 = time.perf_counter()
    vals, grads = jax.device_get(jax.jit(jax.vmap(vg, in_axes=(None, 0)))(theta0, keys_))
    wall = time.perf_counter() - t0
    vals, grads = np.asarray(vals), np.asarray(grads)  # (S,), (S, n_in)
    th = np.asarray(theta0)
    elast = grads * th[None, :] / np.where(vals == 0, np.nan, vals)[:, None]
    fd = None
    if check_fd:
        hs = np.array([S.fd_step(v) for v in th])
        pert = np.concatenate([th[None] + np.diag(hs), th[None] - np.diag(hs)])
        fb = jax.jit(jax.vmap(jax.vmap(f, in_axes=(None, 0)), in_axes=(0, None)))
        ys = np.asarray(jax.device_get(fb(jnp.asarray(pert), keys_)))  # (2 n_in, S)
        fd = ((ys[:n_in] - ys[n_in:]) / (2 * hs[:, None])).T  # (S, n_in)
    labels = [lab for k in inputs for lab in k.labels]
    rows = []
    for j, lab in enumerate(labels):
        row = dict(input=lab, p=float(th[j]))
        m, lo, hi = _interval(grads[:, j])
        row.update(derivative=float(m), derivative_lo=float(lo), derivative_hi=float(hi))
        m, lo, hi = _interval(elast[:, j])
        row.update(elasticity=float(m), elasticity_lo=float(lo), elasticity_hi=float(hi))
        if fd is not None:
            err = np.abs(grads[:, j] - fd[:, j])
            scale = np.maximum(np.abs(fd[:, j]), 1e-12)
            row.update(fd=float(fd[:, j].mean()), fd_step=float(hs[j]), fd_rel_err=float(np.max(err / scale)),
                       fd_abs_err=float(np.max(err)))
        rows.append(row)
    m, lo, hi = _interval(vals)
    return dict(objective=objective, mode=used, checkpoint=ckpt, n_inputs=n_in, seeds=int(k_seeds),
                value=float(m), value_lo=float(lo), value_hi=float(hi), wall_s=wall, rows=rows,
                scenario=sc.name, temperature=temperature, relax=bool(getattr(cfg, "relax", False)))


def format_report(rep: dict) -> str:
    """The report as a Markdown table."""
    ci = rep["seeds"] > 1
    head = f"{rep['objective']} = {rep['value']:.6g}"
    if ci:
        head += f" [{rep['value_lo']:.6g}, {rep['value_hi']:.6g}] (95 %, {rep['seeds']} seeds)"
    head += f"; {rep['mode']} mode" + (f", checkpoint={rep['checkpoint']}" if rep["checkpoint"] else "")
    head += f", {rep['n_inputs']} inputs, {rep['wall_s']:.1f} s"
    cols = ["input", "p", "dJ/dp", "d log J / d log p"]
    has_fd = "fd" in rep["rows"][0]
    if has_fd:
        cols += ["central FD", "rel. err"]
    lines = [head, "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rep["rows"]:
        d = f"{r['derivative']:.6g}"
        e = f"{r['elasticity']:.4g}"
        if ci:
            d += f" [{r['derivative_lo']:.4g}, {r['derivative_hi']:.4g}]"
            e += f" [{r['elasticity_lo']:.3g}, {r['elasticity_hi']:.3g}]"
        cells = [f"`{r['input']}`", f"{r['p']:.4g}", d, e]
        if has_fd:
            cells += [f"{r['fd']:.6g}", f"{r['fd_rel_err']:.1e}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


class SensitivityCommand:
    """Value, derivative and elasticity d log J / d log p of an objective w.r.t. scenario keys."""

    name = "sensitivity"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(SensitivityCommand.name, help=SensitivityCommand.__doc__,
                           description=SensitivityCommand.__doc__)
        p.add_argument("scenario", help="scenario TOML file")
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="dotted overrides (values are TOML)")
        p.add_argument("--wrt", required=True, help="comma-separated keys: attack[0].bias,gains.kappa_g")
        p.add_argument("--objective", default="restoration_window",
                       help="restoration_window | rbar_exp | soft_min_index | final_error | mean_error | mean_kl")
        p.add_argument("--seeds", type=int, default=1, help="noise draws (mean and 95 %% interval)")
        p.add_argument("--seed", type=int, default=0, help="first seed")
        p.add_argument("--check-fd", action="store_true", help="add central finite differences")
        p.add_argument("--temperature", type=float, default=0.01, help="T of soft_min_index")
        p.add_argument("--mode", choices=("auto", "forward", "reverse"), default="auto")
        p.add_argument("--json", default=None, help="write the report as JSON")
        return p

    @staticmethod
    def run(args) -> int:
        _x64()
        doc, sc = _load(args.scenario, args.overrides)
        keys = [k.strip() for k in args.wrt.split(",") if k.strip()]
        rep = sensitivity_report(doc, sc, keys, args.objective, seeds=args.seeds, seed=args.seed,
                                 check_fd=args.check_fd, temperature=args.temperature, mode=args.mode)
        print(format_report(rep))
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(rep, indent=2) + "\n")
        return 0


COMMANDS = (SensitivityCommand,)
