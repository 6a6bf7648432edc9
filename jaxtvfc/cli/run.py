"""``jaxtvfc run SCENARIO.toml --out DIR``: one scenario -> ``metrics.json``, ``timeseries.parquet``,
``overview.png`` (the last two only when steps are recorded), and ``run_info.json`` last;
``--export-resmetric [FILE]`` also writes the index series in resmetric's input format
(:func:`jaxtvfc.tables.resmetric_figure`; default ``DIR/resmetric.json``; every step recorded).

Every input, file or flag, is checked before any work (:class:`jaxtvfc.single.RunOptions`); the
work is :func:`jaxtvfc.single.run_scenario` (its docstring: how ``metrics.json`` writes "did not
happen"); this module parses, draws the overview figure and prints the result line.
"""

from __future__ import annotations

import sys
from pathlib import Path

from jaxtvfc.cli._common import (
    Progress,
    add_precision,
    enable_precision,
    integer,
    load_scenario_doc,
    memory_flag,
    out_dir,
    overrides_help,
    run_in_worker,
    warn,
)

__all__ = ["COMMANDS", "RunCommand"]


def _draw_overview(sc, res, out: Path) -> list[str]:
    """``overview.png`` of a recorded run (the view layer)."""
    from jaxtvfc.views.overview import overview

    overview(sc, res.trajectory, out / "overview.png", summary=res.summary)
    return ["overview.png"]


class RunCommand:
    """Simulate one scenario file and write metrics.json, timeseries.parquet, overview.png and run_info.json."""

    name = "run"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(RunCommand.name, help=RunCommand.__doc__, description=RunCommand.__doc__)
        p.add_argument("scenario", help="scenario TOML file (schema: docs/scenario.md)")
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help=overrides_help())
        p.add_argument("--out", required=True, help="output directory (created; checked writable before the run)")
        p.add_argument("--seed", type=integer, default=None, help="noise seed (default: the file's)")
        p.add_argument("--record-every", type=integer, default=None,
                       help="trajectory decimation in steps (default: the file's; 0 = summary only: "
                            "metrics.json, no timeseries or overview)")
        p.add_argument("--memory", default=None,
                       help="memory budget, e.g. 4GiB (default: the memory available on this machine)")
        add_precision(p)
        p.add_argument("--no-plot", action="store_true", help="skip overview.png")
        p.add_argument("--export-resmetric", nargs="?", const="", default=None, metavar="FILE",
                       help="also write the index series in resmetric's input format (a Plotly figure JSON, with "
                            "our dips and resilience family in layout.meta; default OUT/resmetric.json); records "
                            "every step (needs --record-every 1 or unset)")
        p.add_argument("--quiet", action="store_true", help="no progress line, no warnings")
        return p

    @staticmethod
    def run(args) -> int:
        enable_precision(args)
        from jaxtvfc import resources
        from jaxtvfc.single import RunOptions, run_scenario

        opts = RunOptions(out=args.out, seed=args.seed, record_every=args.record_every, memory=memory_flag(args.memory),
                          float32=args.float32, plot=not args.no_plot, export_resmetric=args.export_resmetric,
                          quiet=args.quiet, scenario_file=str(args.scenario), overrides=tuple(args.overrides))
        out_dir(args.out, create=False)
        resources.enable_compile_cache()  # JAXTVFC_XLA_CACHE (off by default); before anything compiles
        doc, sc = load_scenario_doc(args.scenario, args.overrides)
        # One kernel call, no chunks to count: the two stages as a bar on a terminal only (a log
        # gets the result line; an interrupted run, one line).
        progress = Progress(2, desc=f"{sc.name}: compiling ({sc.config.n_agents} agents, mode {sc.config.mode.value})",
                            unit="stages", quiet=args.quiet or not sys.stderr.isatty())
        with progress:
            res = run_in_worker(lambda: run_scenario(sc, opts, doc=doc, draw=_draw_overview, progress=progress,
                                                     warn=warn), progress)
        m = res.metrics
        note = "" if res.record_every > 0 else " (record_every = 0: summary only, no timeseries or overview)"
        print(
            f"{sc.name}: restoration={m['restoration']:.4g} time_to_recover={m['time_to_recover']:.4g} s "
            f"min_index={m['min_index']:.4g} Rbar_s^exp={100 * m['modified_restoration']:.3g}% "
            f"recovered={m['recovered']} diverged={m['diverged']} ({res.compile_s + res.simulate_s:.1f} s) -> "
            f"{res.out}{note}"
        )
        return 0


COMMANDS = (RunCommand,)
