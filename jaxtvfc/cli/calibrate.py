"""``jaxtvfc calibrate``: fit free scenario numbers to target metric values (issue 23).

Two forms:

* ``jaxtvfc calibrate SCENARIO.toml --target METRIC=VALUE ... --free KEY=LO:HI ... --out DIR``:
  one scenario, the targets and free numbers on the command line;
* ``jaxtvfc calibrate STUDY.toml --out DIR``: a calibration study (a file with a ``[calibrate]``
  table: rows of scenarios with their targets, the free numbers with bounds and sources, and the
  mode readings to try), e.g. ``sweeps/studies/calibrate_table1.toml``.

Writes ``calibration.json`` (every number), ``calibration.md`` (the report) and, for a study,
``calibration.png``. The maths is :mod:`jaxtvfc.sensitivity.calibrate`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from jaxtvfc import io
from jaxtvfc.cli._common import enable_precision, load_scenario_doc

__all__ = ["CalibrateCommand"]


def _pairs(items, flag: str, sep: str) -> list[tuple[str, str]]:
    from jaxtvfc.errors import ScenarioError

    out = []
    for it in items or ():
        if sep not in it:
            raise ScenarioError(flag, f"expected KEY{sep}VALUE, got {it!r}")
        k, v = it.split(sep, 1) if sep == "=" else it.rsplit(sep, 1)
        out.append((k.strip(), v.strip()))
    return out


def _targets(items) -> dict:
    from jaxtvfc.errors import ScenarioError
    from jaxtvfc.sensitivity.derivatives import OBJECTIVES

    out = {}
    for k, v in _pairs(items, "--target", "="):
        if k not in OBJECTIVES:
            raise ScenarioError("--target", f"unknown metric {k!r}; allowed: {', '.join(OBJECTIVES)}")
        try:
            out[k] = float(v)
        except ValueError:
            raise ScenarioError("--target", f"{k}: {v!r} is not a number") from None
    if not out:
        raise ScenarioError("--target", "give at least one METRIC=VALUE")
    return out


def _bounds(items, flag: str = "--free") -> list[tuple[str, float, float]]:
    from jaxtvfc.errors import ScenarioError

    out = []
    for k, v in _pairs(items, flag, "="):
        try:
            lo, hi = (float(x) for x in v.split(":"))
        except ValueError:
            raise ScenarioError(flag, f"{k}: expected LO:HI, got {v!r}") from None
        if not lo < hi:
            raise ScenarioError(flag, f"{k}: bounds must satisfy LO < HI, got {v}")
        out.append((k, lo, hi))
    if not out:
        raise ScenarioError(flag, "give at least one KEY=LO:HI")
    return out


class CalibrateCommand:
    """Fit free scenario numbers to target metric values by gradient descent through the closed loop."""

    name = "calibrate"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(CalibrateCommand.name, help=CalibrateCommand.__doc__,
                           description=__doc__)
        p.add_argument("spec", help="scenario TOML (with --target/--free) or a calibration study TOML ([calibrate])")
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="dotted scenario overrides (values are TOML)")
        p.add_argument("--target", action="append", metavar="METRIC=VALUE",
                       help="a differentiable objective and its target (repeat): rbar_exp, restoration_window, ...")
        p.add_argument("--free", action="append", metavar="KEY=LO:HI", help="a free scalar key and its bounds (repeat)")
        p.add_argument("--starts", type=int, default=None, help="multi-start points (Sobol design of the box)")
        p.add_argument("--steps", type=int, default=None, help="Adam steps per start")
        p.add_argument("--lr", type=float, default=None, help="Adam learning rate (on the unit box)")
        p.add_argument("--seeds", type=int, default=None, help="noise seeds averaged per evaluation")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--relax", action="store_true", help="smooth relaxation of the estimator's switches")
        p.add_argument("--report-only", action="store_true",
                       help="study: re-render REPORT.md and the figure from OUT/calibration.json (no fit)")
        p.add_argument("--out", default="results/calibration", help="output folder")
        return p

    @staticmethod
    def run(args) -> int:
        enable_precision(args)
        from jaxtvfc.errors import ScenarioError
        from jaxtvfc.scenario import read_toml
        import jaxtvfc.sensitivity.calibrate as C

        for flag in ("starts", "steps", "seeds"):
            v = getattr(args, flag)
            if v is not None and v < 1:
                raise ScenarioError(f"--{flag}", f"must be an integer >= 1, got {v}")
        doc0, _ = read_toml(Path(args.spec))
        out = Path(args.out)
        t0 = time.perf_counter()
        if "calibrate" in doc0:
            if args.report_only:  # re-render REPORT.md and the figure from calibration.json
                results = json.loads((out / "calibration.json").read_text())
                text = C.study_report(Path(args.spec), doc0, out, results)
            else:
                text = C.run_study(Path(args.spec), doc0, args, out)
                results = json.loads((out / "calibration.json").read_text())
            from jaxtvfc.cli._common import analysis

            fig = analysis("calibration_plots").calibration_figure(results)
            analysis("sweep_plots").save_figure(fig, out / "calibration")
            print(text)
        else:
            targets = _targets(args.target)
            bounds = _bounds(args.free)
            doc, sc = load_scenario_doc(args.spec, args.overrides)
            free = [C.make_free(doc, sc.params, k, lo, hi) for k, lo, hi in bounds]
            rows = [C.Row(sc.name, sc.config, sc.params, doc, targets)]
            rep = C.calibrate(rows, free, starts=args.starts or 4, steps=args.steps or 40, lr=args.lr or 0.05,
                              seeds=args.seeds or 1, seed=args.seed, relax=args.relax)
            out.mkdir(parents=True, exist_ok=True)
            io.atomic_write_text(out / "calibration.json", json.dumps(rep, indent=1) + "\n")
            io.atomic_write_text(out / "calibration.md", f"# Calibration of `{args.spec}`\n\n"
                                 + C.report_markdown(sc.name, rep))
            print(C.report_markdown(sc.name, rep))
        print(f"calibrate: {time.perf_counter() - t0:.1f} s, wrote {out}")
        return 0
