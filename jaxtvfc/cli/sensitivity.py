"""Console commands of the local sensitivity tools (registered in :mod:`jaxtvfc.cli`).

* ``jaxtvfc sensitivity SCENARIO --wrt KEY,KEY --objective NAME [--seeds K] [--check-fd] [--json FILE]``:
  value, derivative and elasticity per key (:func:`jaxtvfc.sensitivity.local.local_sensitivity`);
  with a sweep spec instead of a scenario (a file with a ``[sweep]`` table), the same at every
  row of the sweep's grid, written as a sweep run directory (``--out``) that ``jaxtvfc table``
  and ``jaxtvfc heatmap`` read (:mod:`jaxtvfc.sensitivity.sweep_form`);
* ``jaxtvfc attack-search SCENARIO --agent 1 --budget B --stealth 0.9``: the worst GPS bias
  profile the detector cannot see, or ``--numbers KEY=LO:HI`` the scenario's own attack numbers
  (:mod:`jaxtvfc.sensitivity.attack_report`).

The global tools are :mod:`jaxtvfc.cli.gsa` (``gsa``, its alias ``sobol``) and
:mod:`jaxtvfc.cli.calibrate`. Each command parses its flags into the library's typed options,
calls one library function, prints (and draws its figure); each enables float64 first (as every
command of :mod:`jaxtvfc.cli`).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from jaxtvfc import io
from jaxtvfc.cli._common import enable_precision, load_scenario_doc, load_spec, memory_flag, parse_ranges


def _check_figure(flag: str, path) -> None:
    """A figure path the one figure saver (:func:`jaxtvfc.io.save_figure`) can write."""
    from jaxtvfc.errors import ScenarioError

    if path is not None and Path(path).suffix.lower() not in (".png", ".pdf", ".svg"):
        raise ScenarioError(flag, f"must end in .png, .pdf or .svg, got {str(path)!r}")


def _write_timings(path: Path, command: str, wall_s: float) -> None:
    """Timings and provenance beside a committed result, never in it (``<stem>.run_info.json``,
    gitignored): a rerun that computes the same numbers leaves the result files byte-identical."""
    io.write_manifest(path, io.finish_manifest(io.new_manifest(command, wall_s=round(wall_s, 3))))


def _plots():
    """:mod:`jaxtvfc.views.sensitivity_plots` (host-side figures; imported only when drawing)."""
    from jaxtvfc.views import sensitivity_plots

    return sensitivity_plots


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
        from jaxtvfc.sensitivity.local import LocalOptions, format_report, local_sensitivity

        opts = LocalOptions(objective=args.objective, seeds=1 if args.seeds is None else args.seeds,
                            seed=0 if args.seed is None else args.seed, check_fd=args.check_fd,
                            temperature=args.temperature, mode=args.mode)
        _check_figure("--plot", args.plot)
        keys = [k.strip() for k in args.wrt.split(",") if k.strip()]
        if not keys:
            raise ScenarioError("--wrt", f"names no key, got {args.wrt!r} (e.g. --wrt attack[0].bias,gains.kappa_g)")
        doc, sc = load_scenario_doc(args.scenario, args.overrides)
        t0 = time.perf_counter()
        rep = local_sensitivity(doc, sc, keys, opts)
        print(format_report(rep))
        if args.json:
            # The report without its wall time (printed above; kept in <stem>.run_info.json, gitignored): a
            # rerun that computes the same numbers writes the same bytes.
            path = Path(args.json)
            io.atomic_write_text(path, json.dumps(rep.to_json(wall=False), indent=2) + "\n")
            _write_timings(path.with_name(f"{path.stem}.run_info.json"), "sensitivity", time.perf_counter() - t0)
        if args.plot:
            sensitivity_plots = _plots()

            _save_fig(sensitivity_plots.sensitivity_figure(rep.to_json()), args.plot)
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
    import jaxtvfc.sensitivity.sweep_form as sweep_form
    import jaxtvfc.sweep.run as runmod
    from jaxtvfc.cli.sweep import run_interruptible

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
        return sweep_form.run_gradients(
            spec, out, keys, args.objective, temperature=args.temperature, mode=args.mode,
            chunk_size=args.chunk_size, memory=memory, force=args.force, csv=args.csv, check_fd=args.check_fd,
            fd_points=sweep_form.FD_POINTS if args.fd_points is None else args.fd_points, stop=stop,
            command=argv, overrides=args.overrides)

    try:
        res = run_interruptible(work, lambda: f"Resume with: {resume}")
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
        from jaxtvfc.errors import ScenarioError
        from jaxtvfc.sensitivity import attack_report as R

        R._positive("--stealth", args.stealth, upper=1.0)
        if args.numbers:
            opts = R.NumberSearchOptions(stealth=args.stealth, steps=args.steps, lr=args.lr, seed=args.seed)
            for flag, val in (("--agent", args.agent), ("--budget", args.budget),
                              ("--chi-table", args.chi_table or None)):
                if val is not None:
                    raise ScenarioError(flag, "belongs to the bias-profile search; --numbers searches the scenario's "
                                        "attacks")
            doc, sc = load_scenario_doc(args.scenario, args.overrides)  # first: it loads the plug-ins its keys need
            print(R.number_search(doc, sc, parse_ranges(args.numbers, "--numbers"), opts, args.out))
            return 0
        for flag, val in (("--agent", args.agent), ("--budget", args.budget)):
            if val is None:
                raise ScenarioError(flag, "is required by the bias-profile search (or give --numbers KEY=LO:HI)")
        try:
            chis = tuple(float(x) for x in args.chi_table.split(",")) if args.chi_table else ()
        except ValueError:
            raise ScenarioError("--chi-table", f"must be comma-separated numbers (e.g. 20,100,500), got "
                                f"{args.chi_table!r}") from None
        opts = R.ProfileSearchOptions(agent=args.agent, budget=args.budget, stealth=args.stealth, knots=args.knots,
                                      steps=args.steps, lr=args.lr, start=args.start, t_start=args.t_start,
                                      seed=args.seed, chi_table=chis)
        _, sc = load_scenario_doc(args.scenario, args.overrides)
        rep = R.profile_search(sc, opts, args.out)
        print(rep.text)
        fig = _plots().attack_search_figure(rep.result, rep.reference, sc.config.dt, args.stealth)
        _save_fig(fig, Path(args.out) / "attack_search.png")
        return 0


from jaxtvfc.cli.calibrate import CalibrateCommand  # noqa: E402  (calibrate)
from jaxtvfc.cli.gsa import GsaCommand, SobolCommand  # noqa: E402  (gsa, and its alias sobol)

COMMANDS = (SensitivityCommand, AttackSearchCommand, SobolCommand, CalibrateCommand, GsaCommand)
