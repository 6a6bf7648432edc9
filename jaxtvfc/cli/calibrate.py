"""``jaxtvfc calibrate``: fit free scenario numbers to target metric values.

Two forms:

* ``jaxtvfc calibrate SCENARIO.toml --target METRIC=VALUE ... --free KEY=LO:HI ... --out DIR``:
  one scenario, the targets and free numbers on the command line;
* ``jaxtvfc calibrate STUDY.toml --out DIR``: a calibration study (a file with a ``[calibrate]``
  table: rows of scenarios with their targets, the free numbers with bounds and sources, and the
  mode readings to try), e.g. ``sweeps/studies/calibrate_table1.toml``.

Writes ``calibration.json`` (every number), ``calibration.md`` (the report; ``REPORT.md`` for a
study) and, for a study, ``calibration.png``. The maths is :mod:`jaxtvfc.sensitivity.calibrate` (the studies:
:mod:`jaxtvfc.sensitivity.calibrate_study`); this module only turns the command line into its
typed :class:`~jaxtvfc.sensitivity.calibrate.CalibrateOptions` and calls one of them.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from jaxtvfc.cli._common import enable_precision, load_scenario_doc, parse_ranges

__all__ = ["CalibrateCommand"]


def _targets(items) -> dict:
    """``--target METRIC=VALUE`` items -> ``{metric: value}`` (a differentiable objective each)."""
    from jaxtvfc.errors import ScenarioError
    from jaxtvfc.sensitivity.derivatives import check_objective

    out = {}
    for it in items or ():
        k, eq, v = str(it).partition("=")
        k = k.strip()
        if not eq:
            raise ScenarioError("--target", f"expected METRIC=VALUE, got {it!r}")
        check_objective(k, "--target")
        try:
            out[k] = float(v)
        except ValueError:
            raise ScenarioError("--target", f"{k}: {v.strip()!r} is not a number") from None
    if not out:
        raise ScenarioError("--target", "give at least one METRIC=VALUE")
    return out


class CalibrateCommand:
    """Fit free scenario numbers to target metric values: global Sobol design, then bounded least squares."""

    name = "calibrate"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(CalibrateCommand.name, help=CalibrateCommand.__doc__,
                           description=__doc__)
        p.add_argument("spec", help="scenario TOML (with --target/--free) or a calibration study TOML ([calibrate])")
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="dotted scenario overrides (values are TOML)")
        p.add_argument("--target", action="append", metavar="METRIC=VALUE",
                       help="a differentiable objective and its target (repeat): rbar_exp, restoration_window, ...")
        p.add_argument("--free", action="append", metavar="KEY=LO:HI",
                       help="a free scalar key and its bounds (repeat); KEY=LO:HI:log designs it in log10")
        p.add_argument("--design", type=int, default=None, help="Sobol points of the global design (power of 2; default 64)")
        p.add_argument("--starts", type=int, default=None, help="least-squares starts: the best design points (default 2)")
        p.add_argument("--steps", type=int, default=None, dest="max_nfev",
                       help="least-squares evaluations per start (scipy max_nfev; default 8)")
        p.add_argument("--seeds", type=int, default=None, help="common noise seeds per evaluation (default 16)")
        p.add_argument("--seed", type=int, default=None, help="master seed of the fit seeds (default 0)")
        p.add_argument("--holdout-seed", type=int, default=None, help="master seed of the held-out seeds (default 1)")
        p.add_argument("--relax", action="store_true", default=None,
                       help="smooth relaxation of the estimator's switches")
        p.add_argument("--report-only", action="store_true",
                       help="study: re-render REPORT.md and the figure from OUT/calibration.json (no fit)")
        p.add_argument("--slice-only", action="store_true",
                       help="study: recompute only the tolerance slices of OUT/calibration.json (the study's slice settings)")
        p.add_argument("--out", default="results/calibration", help="output folder")
        return p

    @staticmethod
    def options(args, table: dict | None = None):
        """The typed options: a study's ``[calibrate]`` table (if any), the flags given on top."""
        from jaxtvfc.errors import ScenarioError
        from jaxtvfc.sensitivity.calibrate_study import study_options

        for flag in ("design", "starts", "max_nfev", "seeds"):
            v = getattr(args, flag)
            if v is not None and v < 1:
                name = "--steps" if flag == "max_nfev" else f"--{flag}"
                raise ScenarioError(name, f"must be an integer >= 1, got {v}")
        over = dict(design=args.design, starts=args.starts, max_nfev=args.max_nfev, seeds=args.seeds,
                    seed=args.seed, holdout_seed=args.holdout_seed, relax=args.relax)
        return study_options(table or {}, **over)

    @staticmethod
    def run(args) -> int:
        enable_precision(args)
        from jaxtvfc.scenario import read_toml
        from jaxtvfc.sensitivity import calibrate_report, calibrate_study

        doc0, _ = read_toml(Path(args.spec))
        out = Path(args.out)
        t0 = time.perf_counter()
        if "calibrate" in doc0:
            if args.report_only:  # re-render REPORT.md and the figure from calibration.json
                text = calibrate_report.study_report(Path(args.spec), doc0, out, _results(out))
            elif args.slice_only:
                opts = CalibrateCommand.options(args, doc0["calibrate"])
                text = calibrate_study.refine_slices(Path(args.spec), doc0, opts, out)
            else:
                opts = CalibrateCommand.options(args, doc0["calibrate"])
                text = calibrate_study.run_study(Path(args.spec), doc0, opts, out)
            from jaxtvfc.views.calibration_plots import calibration_figure
            from jaxtvfc.views.figure import save_figure

            save_figure(calibration_figure(_results(out)), out / "calibration")
            print(text)
        else:
            targets = _targets(args.target)
            free = [tuple(r) for r in parse_ranges(args.free, "--free", allow_log=True)]
            opts = CalibrateCommand.options(args)
            doc, sc = load_scenario_doc(args.spec, args.overrides)
            print(calibrate_study.calibrate_scenario(args.spec, doc, sc, targets, free, opts, out))
        print(f"calibrate: {time.perf_counter() - t0:.1f} s, wrote {out}")
        return 0


def _results(out: Path) -> dict:
    """A study's ``calibration.json``."""
    return json.loads((out / "calibration.json").read_text())
