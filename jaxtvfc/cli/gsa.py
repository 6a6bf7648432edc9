"""``jaxtvfc gsa``: global sensitivity, Morris screening or Sobol indices (first, total and
second order), the sample matrix and outputs saved in the run directory; ``jaxtvfc sobol`` is its
alias for ``--method sobol --elasticity`` in the ``sobol.*`` layout.

``jaxtvfc gsa SCENARIO.toml --vary KEY=LO:HI ... --method morris|sobol [--second-order]
[--elasticity] [--seeds K] --out DIR`` writes ``DIR/gsa.json`` (the indices, SALib's key names),
``DIR/gsa.md``, ``DIR/samples.npz`` (``X``, ``Y``, names, bounds: re-analyse with SALib directly)
and ``DIR/run_info.json`` (the command, wall time). The noise is averaged over ``--seeds`` draws
(common to every sample; default 1, one fixed draw): the indices are those of the seed-averaged
objective, not of the noise. The work is :func:`jaxtvfc.sensitivity.gsa.global_sensitivity`;
this module turns the command line into its :class:`~jaxtvfc.sensitivity.gsa.GsaOptions`.
"""

from __future__ import annotations

import sys

from jaxtvfc.cli._common import enable_precision, load_scenario_doc, parse_ranges

__all__ = ["GsaCommand", "SobolCommand"]


def _run(args, method: str, second_order: bool, elasticity: bool, layout: str) -> int:
    """Parse ``--vary`` and the options, load the scenario, run :func:`global_sensitivity`, print."""
    enable_precision(args)
    from jaxtvfc.sensitivity.gsa import GsaOptions, global_sensitivity

    ranges = parse_ranges(args.vary, "--vary")
    opts = GsaOptions(method=method, objective=args.objective, n=args.n, r=getattr(args, "r", 10),
                      levels=getattr(args, "levels", 4), seeds=getattr(args, "seeds", 1), seed=args.seed,
                      second_order=second_order, elasticity=elasticity, layout=layout)
    doc, sc = load_scenario_doc(args.scenario, args.overrides)
    res = global_sensitivity(doc, sc, ranges, opts, args.out,
                             provenance=dict(scenario=args.scenario, overrides=args.overrides, argv=sys.argv))
    if layout == "sobol":
        from pathlib import Path

        from jaxtvfc import io

        print(f"{len(res.Y)} runs in {res.wall_s:.1f} s")
        print(res.text)
        from jaxtvfc.views.sensitivity_plots import sobol_figure

        io.save_figure(sobol_figure(res.rows), Path(args.out) / "sobol.png", dpi=120)
    else:
        print(res.text)
    return 0


def _common_flags(p, n_default: int) -> None:
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="dotted overrides (values are TOML)")
    p.add_argument("--vary", action="append", required=True, metavar="KEY=LO:HI",
                   help="a scalar key and its uniform range, e.g. attack[0].delta=1:3 (repeat)")
    p.add_argument("--objective", default="restoration_window")
    p.add_argument("--n", type=int, default=n_default, help="sobol: SALib base sample size (a power of 2)")
    p.add_argument("--seed", type=int, default=0, help="SALib's seed and the noise seed")


class GsaCommand:
    """Morris screening or Sobol indices (first, total, second order) of an objective over scenario keys."""

    name = "gsa"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(GsaCommand.name, help=GsaCommand.__doc__, description=__doc__)
        _common_flags(p, 64)
        p.add_argument("--method", choices=("morris", "sobol"), default="morris")
        p.add_argument("--second-order", action="store_true", help="sobol: also S2 (n (2D + 2) runs)")
        p.add_argument("--elasticity", action="store_true",
                       help="also the local elasticity d log J / d log p at the box centre (jaxtvfc sensitivity)")
        p.add_argument("--r", type=int, default=10, help="morris: trajectories")
        p.add_argument("--levels", type=int, default=4, help="morris: grid levels")
        p.add_argument("--seeds", type=int, default=1, help="noise draws averaged per sample")
        p.add_argument("--out", required=True, help="run directory")
        return p

    @staticmethod
    def run(args) -> int:
        return _run(args, args.method, args.second_order, args.elasticity, "gsa")


class SobolCommand:
    """Alias of ``jaxtvfc gsa --method sobol --elasticity`` writing sobol.json, sobol.md and sobol.png."""

    name = "sobol"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(SobolCommand.name, help=SobolCommand.__doc__, description=SobolCommand.__doc__)
        _common_flags(p, 256)
        p.add_argument("--out", default="results/sensitivity", help="output folder (json, figure)")
        return p

    @staticmethod
    def run(args) -> int:
        print("jaxtvfc sobol: an alias of `jaxtvfc gsa --method sobol --elasticity` (first and total indices, "
              "the local elasticities at the box centre; sobol.json, sobol.md, sobol.png in --out)", file=sys.stderr)
        return _run(args, "sobol", False, True, "sobol")


COMMANDS = (GsaCommand, SobolCommand)
