"""Console commands of the sensitivity tools (registered in :mod:`jaxtvfc.cli`).

* ``jaxtvfc sensitivity SCENARIO --wrt KEY,KEY --objective NAME [--seeds K] [--check-fd] [--json FILE]``:
  value, derivative and elasticity per key (:mod:`jaxtvfc.sensitivity`); with a sweep spec
  instead of a scenario (a file with a ``[sweep]`` table), the same at every row of the sweep's
  grid, written as a sweep run directory (``--out``) that ``jaxtvfc table`` and
  ``jaxtvfc heatmap`` read (:mod:`jaxtvfc.sensitivity.gradients`);
* ``jaxtvfc attack-search SCENARIO --agent 1 --budget B --stealth 0.9``: the worst GPS bias
  profile the detector cannot see (:mod:`jaxtvfc.sensitivity.attack_search`);
* ``jaxtvfc sobol SCENARIO --vary KEY=LO:HI ... --objective NAME``: SALib Sobol indices with the
  model evaluations batched through the kernel.

Each command enables float64 first (as every command of :mod:`jaxtvfc.cli`).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from jaxtvfc import io
from jaxtvfc.cli._common import enable_precision, load_scenario_doc, load_spec, memory_flag


def _positive(flag: str, value, integer: bool = False, upper=None) -> None:
    """A flag that must be a finite number > 0 (an integer >= 1 with ``integer``; at most ``upper``).

    Raises:
        ScenarioError: on ``flag``.
    """
    import math

    from jaxtvfc.errors import ScenarioError

    ok = (isinstance(value, int) and value >= 1) if integer else (math.isfinite(value) and value > 0)
    if not ok or (upper is not None and value > upper):
        what = "an integer >= 1" if integer else "a finite number > 0"
        raise ScenarioError(flag, f"must be {what}{f' and at most {upper:g}' if upper is not None else ''}, "
                            f"got {value!r}")


def _check_objective(objective: str) -> None:
    """An objective of :data:`jaxtvfc.sensitivity.derivatives.OBJECTIVES` (else the closest named)."""
    from jaxtvfc.errors import ScenarioError, did_you_mean
    import jaxtvfc.sensitivity.derivatives as S

    if objective not in S.OBJECTIVES:
        raise ScenarioError("--objective", f"unknown objective {objective!r}{did_you_mean(objective, S.OBJECTIVES)}; "
                            f"allowed: {', '.join(S.OBJECTIVES)}")


def _check_figure(flag: str, path) -> None:
    """A figure path the one figure saver (:func:`jaxtvfc.io.save_figure`) can write."""
    from jaxtvfc.errors import ScenarioError

    if path is not None and Path(path).suffix.lower() not in (".png", ".pdf", ".svg"):
        raise ScenarioError(flag, f"must end in .png, .pdf or .svg, got {str(path)!r}")


def parse_vary(items, flag: str = "--vary") -> tuple[list[str], list[list[float]]]:
    """``["gains.kappa_g=0.4:1.2", ...]`` -> keys and ``[lo, hi]`` bounds (``jaxtvfc sobol --vary``).

    Raises:
        ScenarioError: on ``--vary``: not ``KEY=LO:HI``, an unknown key (did you mean), bounds that
            are not finite numbers with ``LO < HI``, or a key given twice.
    """
    import math

    from jaxtvfc.errors import ScenarioError
    from jaxtvfc.sweep.spec import parse_key

    keys, bounds = [], []
    for item in items:
        key, eq, rng = item.partition("=")
        key = key.strip()
        lo_text, colon, hi_text = rng.partition(":")
        if not eq or not colon or not key:
            raise ScenarioError(flag, f"{item!r} is not KEY=LO:HI (e.g. attack[0].delta=1:3)")
        try:
            parse_key(key, flag)
        except ScenarioError as err:
            raise ScenarioError(flag, err.message) from None
        try:
            lo, hi = float(lo_text), float(hi_text)
        except ValueError:
            raise ScenarioError(flag, f"{item!r}: LO and HI must be numbers (KEY=LO:HI)") from None
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ScenarioError(flag, f"{item!r}: the bounds must be finite")
        if not lo < hi:
            raise ScenarioError(flag, f"{item!r}: needs LO < HI (a uniform range), got {lo:g} >= {hi:g}"
                                + (f"; did you mean {key}={hi:g}:{lo:g}?" if lo > hi else ""))
        if key in keys:
            raise ScenarioError(flag, f"{key!r} is given twice")
        keys.append(key)
        bounds.append([lo, hi])
    return keys, bounds


def _write_timings(path: Path, command: str, wall_s: float) -> None:
    """Timings and provenance beside a committed result, never in it (``<stem>.run_info.json``,
    gitignored): a rerun that computes the same numbers leaves the result files byte-identical."""
    io.write_manifest(path, io.finish_manifest(io.new_manifest(command, wall_s=round(wall_s, 3))))


def _plots():
    """:mod:`jaxtvfc.views.sensitivity_plots` (host-side figures; imported only when drawing)."""
    from jaxtvfc.views import sensitivity_plots

    return sensitivity_plots


def _interval(x, axis=0):
    """Mean and 95 % interval of the mean over draws (:func:`jaxtvfc.tables.mean_interval`,
    Student t); a single draw: (x, x, x)."""
    import numpy as np

    from jaxtvfc.tables import mean_interval

    x = np.asarray(x, dtype=float)
    if x.shape[axis] < 2:
        m = x.mean(axis)
        return m, m, m
    return mean_interval(x, 0.95, axis)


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

    import jaxtvfc.sensitivity.derivatives as S

    _check_objective(objective)
    idx = S.OBJECTIVES.index(objective)
    cfg, p0 = sc.config, sc.params
    inputs = S.resolve_keys(doc, p0, keys, cfg=cfg)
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
        p.add_argument("scenario", help="scenario TOML file, or a sweep spec (a [sweep] table: the sweep form)")
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                       help="dotted overrides (values are TOML; on a spec as for jaxtvfc sweep)")
        p.add_argument("--wrt", required=True, help="comma-separated keys: attack[0].bias,gains.kappa_g")
        p.add_argument("--objective", default="restoration_window",
                       help="restoration_window | rbar_exp | soft_min_index | final_error | mean_error | mean_kl")
        p.add_argument("--seeds", type=int, default=None,
                       help="noise draws (mean and 95 %% interval; default 1); sweep form: the spec's draws "
                            "(override sweep.seeds=K)")
        p.add_argument("--seed", type=int, default=None,
                       help="first seed (default 0); sweep form: the spec's (override sweep.seed=S)")
        p.add_argument("--check-fd", action="store_true",
                       help="add central finite differences (sweep form: at --fd-points rows, fd.parquet)")
        p.add_argument("--temperature", type=float, default=0.01, help="T of soft_min_index")
        p.add_argument("--mode", choices=("auto", "forward", "reverse"), default="auto")
        p.add_argument("--json", default=None, help="write the report as JSON (scenario form)")
        p.add_argument("--plot", default=None, help="write a figure of the elasticities (png/pdf; scenario form)")
        sw = p.add_argument_group("sweep form (SCENARIO is a sweep spec)")
        sw.add_argument("--out", default=None, help="run directory (default results/sweeps/NAME-sensitivity)")
        size = sw.add_mutually_exclusive_group()
        size.add_argument("--chunk-size", type=int, default=None, help="rows per chunk (default: from --memory)")
        size.add_argument("--memory", default=None, help="memory budget, e.g. 4GiB (default: half the available)")
        sw.add_argument("--fd-points", type=int, default=None,
                        help="rows checked by --check-fd, spread over the table (default 16; 0 = every row)")
        sw.add_argument("--force", action="store_true", help="delete a previous run in --out and start over")
        sw.add_argument("--csv", action="store_true", help="also write table.csv")
        return p

    @staticmethod
    def run(args) -> int:
        enable_precision(args)
        if _is_sweep_spec(args.scenario):
            return _run_sweep_form(args)
        from jaxtvfc.errors import ScenarioError

        for flag, value in (("--out", args.out), ("--chunk-size", args.chunk_size), ("--memory", args.memory),
                            ("--fd-points", args.fd_points), ("--force", args.force or None),
                            ("--csv", args.csv or None)):
            if value is not None:
                raise ScenarioError(flag, "applies to a sweep spec (the sweep form); the scenario form prints its "
                                    "report (--json FILE, --plot FILE)")
        _check_objective(args.objective)
        if args.seeds is not None:
            _positive("--seeds", args.seeds, integer=True)
        if args.seed is not None and args.seed < 0:
            raise ScenarioError("--seed", f"must be an integer >= 0, got {args.seed}")
        _positive("--temperature", args.temperature)
        _check_figure("--plot", args.plot)
        keys = [k.strip() for k in args.wrt.split(",") if k.strip()]
        if not keys:
            raise ScenarioError("--wrt", f"names no key, got {args.wrt!r} (e.g. --wrt attack[0].bias,gains.kappa_g)")
        doc, sc = load_scenario_doc(args.scenario, args.overrides)
        t0 = time.perf_counter()
        rep = sensitivity_report(doc, sc, keys, args.objective, seeds=1 if args.seeds is None else args.seeds,
                                 seed=0 if args.seed is None else args.seed,
                                 check_fd=args.check_fd, temperature=args.temperature, mode=args.mode)
        print(format_report(rep))
        if args.json:
            # The report without its wall time (printed above; kept in <stem>.run_info.json, gitignored): a
            # rerun that computes the same numbers writes the same bytes.
            path = Path(args.json)
            io.atomic_write_text(path, json.dumps({k: v for k, v in rep.items() if k != "wall_s"}, indent=2) + "\n")
            _write_timings(path.with_name(f"{path.stem}.run_info.json"), "sensitivity", time.perf_counter() - t0)
        if args.plot:
            sensitivity_plots = _plots()

            _save_fig(sensitivity_plots.sensitivity_figure(rep), args.plot)
        return 0


def _is_sweep_spec(path) -> bool:
    """Whether a file is a sweep spec (it has a ``[sweep]`` table) rather than a scenario; an
    unreadable file is left to the scenario loader's error."""
    import tomllib

    try:
        doc = tomllib.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False
    return isinstance(doc.get("sweep"), dict)


def _run_sweep_form(args) -> int:
    """``jaxtvfc sensitivity SPEC.toml ...``: derivatives at every row of a sweep (resumable)."""
    import shlex
    import sys

    from jaxtvfc.errors import ScenarioError
    import jaxtvfc.sensitivity.gradients as gradients
    import jaxtvfc.sweep.run as runmod

    for flag, value in (("--json", args.json), ("--plot", args.plot), ("--seeds", args.seeds),
                        ("--seed", args.seed)):
        if value is not None:
            hint = {"--seeds": "sweep.seeds=K", "--seed": "sweep.seed=S"}.get(flag)
            raise ScenarioError(flag, "applies to a scenario file; " + (
                f"the sweep form takes its draws from the spec (override: {hint})" if hint else
                "the sweep form writes a run directory (--out): draw it with jaxtvfc heatmap"))
    if args.fd_points is not None and args.fd_points < 0:
        raise ScenarioError("--fd-points", f"must be >= 0 (0: every row), got {args.fd_points}")
    spec = load_spec(args.scenario, args.overrides)
    keys = [k.strip() for k in args.wrt.split(",") if k.strip()]
    memory = memory_flag(args.memory)
    out = Path(args.out) if args.out else Path("results") / "sweeps" / f"{spec.name}-sensitivity"
    argv = ["jaxtvfc", "sensitivity", str(args.scenario), *args.overrides, "--wrt", args.wrt,
            "--objective", args.objective, "--out", str(out)]
    if args.temperature != 0.01:
        argv += ["--temperature", repr(args.temperature)]
    if args.mode != "auto":
        argv += ["--mode", args.mode]
    resume = shlex.join(argv)
    args._resume_hint = f"finished chunks are kept; resume with: {resume}"  # read by cli.main on a signal

    def work(stop):
        return gradients.run_gradients(
            spec, out, keys, args.objective, temperature=args.temperature, mode=args.mode,
            chunk_size=args.chunk_size, memory=memory, force=args.force, csv=args.csv, check_fd=args.check_fd,
            fd_points=gradients.FD_POINTS if args.fd_points is None else args.fd_points, stop=stop,
            command=argv, overrides=args.overrides)

    try:
        res = runmod.run_interruptible(work, lambda: f"Resume with: {resume}")
    except runmod.Interrupted as err:
        print(f"{err}; finished chunks are kept in {out}/chunks.\nResume with: {resume}", file=sys.stderr)
        return 130
    print(format_sweep_report(res, spec.name, args.objective))
    return 0


def format_sweep_report(res, name: str, objective: str) -> str:
    """What the sweep form prints: the run, then per input the range of dJ/dp and d log J / d log p
    over the grid (and the central-difference agreement)."""
    import numpy as np

    t = res.table
    head = (f"{name}: {objective} and its derivative at {len(t):,} rows ({res.mode} mode"
            + (f", checkpoint={res.checkpoint}" if res.checkpoint else "")
            + f", {len(res.labels)} input(s); {res.ran} chunk(s) run, {res.skipped} already done, chunk size "
            f"{res.chunk_size}) in {res.wall_s:.1f} s -> {res.out / 'table.parquet'}")
    J = t["J"].to_numpy(float)
    lines = [head, "", f"J over the grid: min {np.nanmin(J):.6g}, mean {np.nanmean(J):.6g}, max {np.nanmax(J):.6g}",
             ""]
    cols = ["input", "dJ/dp min", "dJ/dp mean", "dJ/dp max", "d log J / d log p mean"]
    fd = res.fd
    if fd is not None:
        n_pts = fd[["variant", "draw"]].drop_duplicates().shape[0]
        cols += [f"FD rel. err (max over {n_pts} rows)", "rows within 1e-4"]
    lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for lab in res.labels:
        d = t[f"dJ/d{lab}"].to_numpy(float)
        e = t[f"elasticity/{lab}"].to_numpy(float)
        cells = [f"`{lab}`", f"{np.nanmin(d):.6g}", f"{np.nanmean(d):.6g}", f"{np.nanmax(d):.6g}",
                 f"{np.nanmean(e):.4g}" if np.isfinite(e).any() else "nan"]
        if fd is not None:
            r = fd.loc[fd["input"] == lab, "rel_err"].to_numpy(float)
            cells += [f"{np.max(r):.1e}", f"{int(np.sum(r <= 1e-4))}/{r.size}"]
        lines.append("| " + " | ".join(cells) + " |")
    if fd is not None:
        lines.append(f"\ncentral differences: {res.out / 'fd.parquet'}")
    return "\n".join(lines)


def _save_fig(fig, path):
    """The sensitivity figures: :func:`jaxtvfc.io.save_figure` at 120 dpi."""
    io.save_figure(fig, path, dpi=120)


class AttackSearchCommand:
    """The worst GPS bias profile (bounded by B m) that keeps the detector's statistic below stealth x chi."""

    name = "attack-search"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(AttackSearchCommand.name, help=AttackSearchCommand.__doc__,
                           description=AttackSearchCommand.__doc__)
        p.add_argument("scenario", help="scenario TOML file (its own attacks are replaced)")
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="dotted overrides (values are TOML)")
        p.add_argument("--agent", type=int, default=None, help="attacked agent (1-based; the profile search)")
        p.add_argument("--budget", type=float, default=None, help="B: bound on |bias| [m] (the profile search)")
        p.add_argument("--numbers", action="append", default=[], metavar="KEY=LO:HI",
                       help="search the scenario's own attack numbers instead of a bias profile (built-in or a "
                            "plug-in's, e.g. attack[0].osc_amplitude=0:0.02; repeat): the most damaging values in "
                            "the box that stay below stealth x threshold; the scenario's attacks are kept")
        p.add_argument("--stealth", type=float, default=0.9, help="s: keep D <= s chi at every step")
        p.add_argument("--knots", type=int, default=8, help="K knots of the piecewise-linear profile")
        p.add_argument("--steps", type=int, default=40, help="optax steps")
        p.add_argument("--lr", type=float, default=0.005, help="Adam step on knots / B")
        p.add_argument("--start", type=float, default=0.02, help="start: ramp to start x B")
        p.add_argument("--t-start", type=float, default=None, help="onset (default: the metrics window start)")
        p.add_argument("--seed", type=int, default=0, help="noise seed")
        p.add_argument("--chi-table", default="", help="comma-separated chi values: repeat the search per chi")
        p.add_argument("--out", default="results/sensitivity", help="output folder (json, figure)")
        return p

    @staticmethod
    def run(args) -> int:
        enable_precision(args)
        import jax.numpy as jnp
        import jax.random as jr
        import numpy as np

        from jaxtvfc.errors import ScenarioError
        import jaxtvfc.sensitivity.attack_search as A

        _positive("--stealth", args.stealth, upper=1.0)
        if args.numbers:
            return AttackSearchCommand.run_numbers(args)
        for flag, val in (("--agent", args.agent), ("--budget", args.budget)):
            if val is None:
                raise ScenarioError(flag, "is required by the bias-profile search (or give --numbers KEY=LO:HI)")
        _positive("--budget", args.budget)
        _positive("--knots", args.knots, integer=True)
        _positive("--steps", args.steps, integer=True)
        _positive("--lr", args.lr)
        _positive("--start", args.start, upper=1.0)
        if args.seed < 0:
            raise ScenarioError("--seed", f"must be an integer >= 0, got {args.seed}")
        try:
            chis = [float(x) for x in args.chi_table.split(",")] if args.chi_table else []
        except ValueError:
            raise ScenarioError("--chi-table", f"must be comma-separated numbers (e.g. 20,100,500), got "
                                f"{args.chi_table!r}") from None
        for c in chis:
            _positive("--chi-table", c)
        doc, sc = load_scenario_doc(args.scenario, args.overrides)
        cfg, p = sc.config, sc.params
        if not 1 <= args.agent <= cfg.n_agents:
            raise ScenarioError("--agent", f"must be an agent of the scenario, 1..{cfg.n_agents}, got {args.agent}")
        t_end = cfg.n_steps * cfg.dt
        if args.t_start is not None and not 0 <= args.t_start < t_end:
            raise ScenarioError("--t-start", f"must lie in the run [0, {t_end:g}) s, got {args.t_start:g}")
        agent = args.agent - 1
        key = jr.key(args.seed)
        t_start = float(p.window[0]) if args.t_start is None else args.t_start

        def one(params):
            r = A.search(cfg, params, key, agent, args.budget, args.stealth, n_knots=args.knots, steps=args.steps,
                         lr=args.lr, start_fraction=args.start, t_start=t_start)
            peak = r.knots[int(np.argmax(np.linalg.norm(r.knots, axis=1)))]
            ref = A.reference_attacks(cfg, params, key, agent, peak, t_start)
            return r, ref, peak

        t0 = time.perf_counter()
        r, ref, peak = one(p)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        rep = dict(scenario=sc.name, mode=cfg.mode.value, agent=args.agent, budget=args.budget,
                   stealth=args.stealth, knots=args.knots, steps=args.steps, chi=r.chi,
                   constraint="projection (budget) + exterior quadratic penalty (stealth) + exact certification",
                   times=r.times.tolist(), profile=r.knots.tolist(), damage=r.damage, damage_start=r.damage_start,
                   kl_max_over_chi=r.kl_max / r.chi, detected=r.detected, certify_scale=r.scale,
                   peak=float(np.linalg.norm(peak)),
                   reference={k: dict(damage=v[0], kl_max_over_chi=v[1] / r.chi, detected=v[2]) for k, v in ref.items()})
        lines = [f"{sc.name} ({cfg.mode.value}), agent {args.agent}, B = {args.budget} m, stealth {args.stealth}",
                 "", "| attack | peak [m] | damage int_W (1-I) dt | max D / chi | detected |", "|---|---|---|---|---|",
                 f"| found profile (K={args.knots}) | {np.linalg.norm(peak):.3g} | {r.damage:.4g} | "
                 f"{r.kl_max / r.chi:.3f} | {r.detected} |",
                 f"| start (ramp to {args.start:g} B) | {args.start * args.budget:.3g} | {r.damage_start:.4g} | | |"]
        for k, v in ref.items():
            lines.append(f"| {k} (same peak) | {np.linalg.norm(peak):.3g} | {v[0]:.4g} | {v[1] / r.chi:.3g} | {v[2]} |")
        if chis:
            lines += ["", "| chi | damage (undetected) | max D / chi | peak [m] | detected |", "|---|---|---|---|---|"]
            rep["chi_table"] = []
            for c in chis:
                rc, _, pk = one(p._replace(chi=jnp.asarray(c, p.chi.dtype)))
                rep["chi_table"].append(dict(chi=c, damage=rc.damage, kl_max_over_chi=rc.kl_max / c,
                                             peak=float(np.linalg.norm(pk)), detected=rc.detected))
                lines.append(f"| {c:g} | {rc.damage:.4g} | {rc.kl_max / c:.3f} | {np.linalg.norm(pk):.3g} | "
                             f"{rc.detected} |")
        text = "\n".join(lines)
        print(text)
        # The numbers only (the wall time goes to attack_search.run_info.json, gitignored): a rerun that finds
        # the same profile writes the same bytes.
        io.atomic_write_text(out / "attack_search.json", json.dumps(rep, indent=2) + "\n")
        io.atomic_write_text(out / "attack_search.md", text + "\n")
        _write_timings(out / "attack_search.run_info.json", "attack-search", time.perf_counter() - t0)
        sensitivity_plots = _plots()

        fig = sensitivity_plots.attack_search_figure(r, ref, cfg.dt, args.stealth)
        _save_fig(fig, out / "attack_search.png")
        return 0

    @staticmethod
    def run_numbers(args) -> int:
        """``--numbers``: :func:`jaxtvfc.sensitivity.attack_search.search_numbers` on the scenario's attacks."""
        import jax.random as jr
        import numpy as np

        from jaxtvfc.errors import ScenarioError
        import jaxtvfc.sensitivity.attack_search as A
        import jaxtvfc.sensitivity.derivatives as S

        _positive("--steps", args.steps, integer=True)
        _positive("--lr", args.lr)
        if args.seed < 0:
            raise ScenarioError("--seed", f"must be an integer >= 0, got {args.seed}")
        for flag, val in (("--agent", args.agent), ("--budget", args.budget), ("--chi-table", args.chi_table or None)):
            if val is not None:
                raise ScenarioError(flag, "belongs to the bias-profile search; --numbers searches the scenario's attacks")
        doc, sc = load_scenario_doc(args.scenario, args.overrides)  # first: it loads the plug-ins its keys need
        keys, bounds = parse_vary(args.numbers, "--numbers")
        for k in keys:
            if not k.startswith("attack["):
                raise ScenarioError("--numbers", f"{k!r}: only attack numbers (attack[q].NAME) are searched; the "
                                    "detector, gains and filter are the defence under test")
        cfg, p = sc.config, sc.params
        inputs = S.resolve_keys(doc, p, keys, cfg)
        lo, hi = [], []
        for k, (a, b) in zip(inputs, bounds):
            if k.how != "row":
                raise ScenarioError("--numbers", f"{k.key!r} is not one attack table's number")
            lo += [a] * k.value.size
            hi += [b] * k.value.size
        t0 = time.perf_counter()
        r = A.search_numbers(cfg, p, jr.key(args.seed), inputs, np.array(lo), np.array(hi), args.stealth,
                             steps=args.steps, lr=args.lr)
        rep = dict(scenario=sc.name, mode=cfg.mode.value, stealth=args.stealth, steps=args.steps, threshold=r.chi,
                   constraint="box (projection) + exterior quadratic penalty (stealth) + exact certification",
                   numbers={lab: dict(lo=float(a), hi=float(b), start=float(s0), found=float(f))
                            for lab, a, b, s0, f in zip(r.labels, r.lo, r.hi, r.start, r.found)},
                   damage=r.damage, damage_start=r.damage_start, max_statistic_over_threshold=r.kl_max / r.chi,
                   detected=r.detected, certify_scale=r.scale)
        lines = [f"{sc.name} ({cfg.mode.value}): the scenario's attack numbers, stealth {args.stealth} "
                 f"(threshold {r.chi:.4g})", "", "| number | box | start | found |", "|---|---|---|---|"]
        lines += [f"| {lab} | [{a:.4g}, {b:.4g}] | {s0:.4g} | {f:.4g} |"
                  for lab, a, b, s0, f in zip(r.labels, r.lo, r.hi, r.start, r.found)]
        lines += ["", f"damage int_W (1-I) dt: {r.damage_start:.4g} at the start -> {r.damage:.4g} found; "
                  f"max D / threshold {r.kl_max / r.chi:.3f}; detected {r.detected}"]
        text = "\n".join(lines)
        print(text)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        io.atomic_write_text(out / "attack_numbers.json", json.dumps(rep, indent=2) + "\n")
        io.atomic_write_text(out / "attack_numbers.md", text + "\n")
        _write_timings(out / "attack_numbers.run_info.json", "attack-search --numbers", time.perf_counter() - t0)
        return 0


class SobolCommand:
    """Sobol first-order and total indices (SALib) of an objective over box-uniform scenario keys."""

    name = "sobol"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(SobolCommand.name, help=SobolCommand.__doc__, description=SobolCommand.__doc__)
        p.add_argument("scenario", help="scenario TOML file")
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="dotted overrides (values are TOML)")
        p.add_argument("--vary", action="append", required=True, metavar="KEY=LO:HI",
                       help="a scalar key and its uniform range, e.g. attack[0].delta=1:3 (repeat)")
        p.add_argument("--objective", default="restoration_window")
        p.add_argument("--n", type=int, default=256, help="SALib base sample size (a power of 2)")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--out", default="results/sensitivity", help="output folder (json, figure)")
        return p

    @staticmethod
    def run(args) -> int:
        enable_precision(args)
        import jax.random as jr
        import numpy as np

        from jaxtvfc.errors import ScenarioError
        import jaxtvfc.sensitivity.sobol as G

        keys, bounds = parse_vary(args.vary)
        _check_objective(args.objective)
        _positive("--n", args.n, integer=True)
        if args.seed < 0:
            raise ScenarioError("--seed", f"must be an integer >= 0, got {args.seed}")
        doc, sc = load_scenario_doc(args.scenario, args.overrides)
        f, _ = G.scenario_model(doc, sc, keys, args.objective, jr.key(args.seed))
        problem = dict(num_vars=len(keys), names=keys, bounds=bounds)
        t0 = time.perf_counter()
        Si, X, Y = G.sobol_indices(problem, f, args.n, seed=args.seed)
        wall = time.perf_counter() - t0
        # Local elasticities at the box centre, beside the global indices.
        centre = [f"{k}={0.5 * (lo + hi)!r}" for k, (lo, hi) in zip(keys, bounds)]
        doc_c, sc_c = load_scenario_doc(args.scenario, list(args.overrides or ()) + centre)
        loc = sensitivity_report(doc_c, sc_c, keys, args.objective, seed=args.seed)
        rows = []
        print(f"{len(Y)} runs in {wall:.1f} s")
        lines = [f"Sobol indices of {args.objective} ({len(Y)} runs), local elasticity at the centre",
                 "", "| key | range | S1 [95 % conf] | ST [95 % conf] | d log J / d log p (centre) |",
                 "|---|---|---|---|---|"]
        for j, k in enumerate(keys):
            r = dict(key=k, bounds=bounds[j], S1=float(Si["S1"][j]), S1_conf=float(Si["S1_conf"][j]),
                     ST=float(Si["ST"][j]), ST_conf=float(Si["ST_conf"][j]), elasticity=loc["rows"][j]["elasticity"])
            rows.append(r)
            lines.append(f"| `{k}` | [{bounds[j][0]:g}, {bounds[j][1]:g}] | {r['S1']:.3f} ± {r['S1_conf']:.3f} | "
                         f"{r['ST']:.3f} ± {r['ST_conf']:.3f} | {r['elasticity']:.3g} |")
        text = "\n".join(lines)
        print(text)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        # The numbers only; the wall time goes to sobol.run_info.json (gitignored).
        io.atomic_write_text(out / "sobol.json", json.dumps(dict(objective=args.objective, n=args.n, runs=int(len(Y)),
                                                                 rows=rows, y_mean=float(np.mean(Y))), indent=2) + "\n")
        io.atomic_write_text(out / "sobol.md", text + "\n")
        _write_timings(out / "sobol.run_info.json", "sobol", wall)
        sensitivity_plots = _plots()

        _save_fig(sensitivity_plots.sobol_figure(rows), out / "sobol.png")
        return 0


from jaxtvfc.cli.calibrate import CalibrateCommand  # noqa: E402  (issue 23: its own module)
from jaxtvfc.cli.gsa import GsaCommand  # noqa: E402  (issue 23: Morris, second-order Sobol)

COMMANDS = (SensitivityCommand, AttackSearchCommand, SobolCommand, CalibrateCommand, GsaCommand)
