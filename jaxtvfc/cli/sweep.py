"""Command-line commands of the sweep layer (registered in :mod:`jaxtvfc.cli`, STYLE G35).

* ``jaxtvfc sweep SPEC [KEY=VALUE ...] [--out DIR]``: run or resume a sweep
  (:func:`jaxtvfc.sweep.run.run_sweep`); ``--dry-run`` prints the plan and estimates;
* ``jaxtvfc table OUT --by KEY,KEY --metric M,M``: aggregates over draws (Markdown, CSV, Parquet);
* ``jaxtvfc heatmap OUT --x KEY --y KEY --metric M [--facet KEY]``: a labelled heatmap (PNG + PDF);
* ``jaxtvfc triangle SCENARIO [KEY=VALUE ...] [--seeds K]``: the resilience triangle of one run.

Dotted overrides (``gains.kappa_g=0.5 "attack[0].delta=3"``, Hydra-style, STYLE G39) are parsed
by :func:`jaxtvfc.sweep.spec.parse_override` and checked like the file, by the loaders of
:mod:`jaxtvfc.cli._common` (:func:`~jaxtvfc.cli._common.load_scenario` for scenario files,
:func:`~jaxtvfc.cli._common.load_spec` for sweep specs).
"""

from __future__ import annotations

import shlex
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jaxtvfc.cli.report as _fig  # the figure flags: --where, --figsize, --style
from jaxtvfc.cli._common import (
    add_precision,
    enable_precision,
    load_scenario,
    load_spec,
    memory_flag,
    overrides_help,
    warn,
)
from jaxtvfc.sweep.session import Interrupted

__all__ = [
    "SweepCommand",
    "TableCommand",
    "HeatmapCommand",
    "TriangleCommand",
    "COMMANDS",
    "run_interruptible",
]



_warn = warn  # a sanity warning of ``jaxtvfc run``'s rules, as ``run`` prints it


# --- Ctrl-C ------------------------------------------------------------------------------------------


def run_interruptible(fn: Callable[[threading.Event], Any], message: Callable[[], str]) -> Any:
    """Run ``fn(stop)`` (a resumable run of :mod:`jaxtvfc.sweep.session`) under the CLI's Ctrl-C rule.

    The first Ctrl-C sets ``stop``: the run finishes the chunk in progress and raises
    :class:`~jaxtvfc.sweep.session.Interrupted` (the caller prints the resume line and exits 130).
    A second one raises ``KeyboardInterrupt`` where the run waits: the session is recorded as
    interrupted, this prints ``message()`` and re-raises a plain ``KeyboardInterrupt``, so that
    :func:`jaxtvfc.cli.main` exits 130 at once (the chunk in progress is dropped; finished chunk
    files are complete, so a rerun resumes). SIGTERM (:func:`jaxtvfc.cli.main`'s handler) reaches
    the run the same way and exits 143. Outside the main thread (no signal handlers there) ``fn``
    runs as it is.
    """
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        return fn(stop)

    def handler(signum, frame):
        del signum, frame
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()
        print("\nCtrl-C: finishing the chunks in progress (Ctrl-C again to stop now)", file=sys.stderr, flush=True)

    previous = signal.signal(signal.SIGINT, handler)
    try:
        return fn(stop)
    except Interrupted as err:
        if not err.dropped:
            raise
        print(f"\nstopped; the chunk in progress is dropped. {message()}", file=sys.stderr, flush=True)
        raise KeyboardInterrupt from err
    finally:
        signal.signal(signal.SIGINT, previous)


def _resume_command(args, out) -> list[str]:
    """The command line that resumes this sweep (the same spec, overrides and precision)."""
    argv = ["jaxtvfc", "sweep", str(args.spec), *args.overrides, "--out", str(out)]
    if args.devices:
        argv += ["--devices", str(args.devices)]
    if args.executor != "local":
        argv += ["--executor", args.executor] + (["--scheduler", args.scheduler] if args.scheduler else [])
    argv += [flag for flag, on in (("--csv", args.csv), ("--quiet", args.quiet), ("--float32", args.float32)) if on]
    return argv


class SweepCommand:
    """Run a sweep spec (resumable): OUT/ gets spec.toml, resolved.toml, manifest.json, chunks/, table.parquet."""

    name = "sweep"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(SweepCommand.name, help=SweepCommand.__doc__, description=SweepCommand.__doc__)
        p.add_argument("spec", help="sweep spec TOML file (docs/sweep.md)")
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                       help=overrides_help() + "; scenario keys join sweep.set, sweep.seeds=N etc. set the spec")
        p.add_argument("--out", default=None, help="run directory (default results/sweeps/NAME)")
        size = p.add_mutually_exclusive_group()
        size.add_argument("--chunk-size", type=int, default=None, help="runs per chunk (default: from --memory)")
        size.add_argument("--memory", default=None,
                          help="memory budget, e.g. 4GiB (default: half of the available memory)")
        p.add_argument("--devices", default=None,
                       help="local devices to shard each chunk over: 'all' or N (default: every local device, one "
                            "per core unless JAXTVFC_HOST_DEVICES says otherwise, for chunks of at least "
                            "jaxtvfc.engine.SHARD_MIN_BATCH runs; smaller chunks run on one)")
        p.add_argument("--executor", choices=("local", "dask"), default="local", help="where chunks run")
        p.add_argument("--scheduler", default=None, help="Dask scheduler address (with --executor dask)")
        p.add_argument("--dry-run", action="store_true",
                       help="print the variants, groups, chunk plan and memory estimate (in seconds), then the "
                            "time estimate from a short warm run of the largest group; run nothing")
        p.add_argument("--no-time", action="store_true",
                       help="with --dry-run: skip the warm run (and so the time estimate)")
        p.add_argument("--force", action="store_true", help="delete a previous run in --out and start over")
        p.add_argument("--csv", action="store_true", help="also write table.csv")
        p.add_argument("--quiet", action="store_true",
                       help="no progress (default: a bar on a terminal, else one line per chunk on stderr)")
        add_precision(p)
        return p

    @staticmethod
    def run(args) -> int:
        enable_precision(args)
        import jaxtvfc.sweep.run as runmod

        spec = load_spec(args.spec, args.overrides)
        memory = memory_flag(args.memory)
        if args.dry_run:
            runmod.dry_run(spec, chunk_size=args.chunk_size, memory=memory, measure=not args.no_time,
                           devices=args.devices if args.executor == "local" else None, warn=_warn,
                           emit=lambda text: print(text, flush=True))
            return 0
        out = Path(args.out) if args.out else Path("results") / "sweeps" / spec.name
        from jaxtvfc.resources import enable_compile_cache

        enable_compile_cache()  # JAXTVFC_XLA_CACHE (off by default): reruns and resumes skip the compile
        argv = _resume_command(args, out)
        resume = shlex.join(argv)
        args._resume_hint = f"finished chunks are kept; resume with: {resume}"  # read by cli.main on a signal

        def work(stop):
            return runmod.run_sweep(
                spec, out, chunk_size=args.chunk_size, memory=memory, devices=args.devices,
                executor=args.executor, scheduler=args.scheduler, force=args.force, csv=args.csv,
                quiet=args.quiet, stop=stop, command=argv, overrides=args.overrides, warn=_warn,
            )

        try:
            res = run_interruptible(work, lambda: f"Resume with: {resume}")
        except Interrupted as err:
            print(f"{err}; finished chunks are kept in {out}/chunks.\nResume with: {resume}", file=sys.stderr)
            return 130
        print(f"{spec.name}: {len(res.table):,} rows ({res.ran} chunk(s) run, {res.skipped} already done; chunks of "
              f"{runmod.describe_chunk_sizes(res.chunk_sizes)}) in {res.wall_s:.1f} s -> {out / 'table.parquet'}")
        return 0


class TableCommand:
    """Aggregate a sweep's table over draws: mean, std, confidence interval of the mean, fractions recovered/diverged."""

    name = "table"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(TableCommand.name, help=TableCommand.__doc__, description=TableCommand.__doc__)
        p.add_argument("out", help="a sweep's run directory (or its table.parquet)")
        p.add_argument("--by", default=None, help="comma-separated keys to group by (default: every swept key)")
        p.add_argument("--metric", default=None, help="comma-separated metrics (default: the scalar metrics)")
        p.add_argument("--level", type=float, default=0.95, help="confidence level of the interval (default 0.95)")
        p.add_argument("--csv", default=None, metavar="FILE", help="write the aggregate table as CSV")
        p.add_argument("--parquet", default=None, metavar="FILE", help="write the aggregate table as Parquet")
        p.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                       help="the aggregate table as JSON records: to FILE, or with no FILE to stdout instead of Markdown")
        _fig.add_where(p)
        return p

    @staticmethod
    def run(args) -> int:
        from jaxtvfc import io
        import jaxtvfc.sweep.store as store

        from jaxtvfc.views import rows
        from jaxtvfc.views import table as st

        table, manifest = st.load(args.out)
        table = rows.select(table, args.where) if args.where else table
        by = _split(args.by)
        agg = st.aggregate(table, by=by, metrics=_split(args.metric), level=args.level, manifest=manifest)
        agg = rows.order_by(agg, by, reference=table) if by else agg  # --by order: the first key varies slowest
        meta = _table_meta(table, manifest, agg, by, args, st)
        print(meta["note"], file=sys.stderr)
        if args.json is not None:
            import json

            doc = {"meta": meta, "rows": json.loads(agg.to_json(orient="records", double_precision=15))}  # pyright: ignore[reportArgumentType]  (to_json without a path returns str)
            text = json.dumps(doc, indent=1) + "\n"
            if args.json == "-":
                sys.stdout.write(text)
            else:
                io.atomic_write_text(args.json, text)
        if args.json != "-":
            print(st.to_markdown(agg))
        if args.csv:
            with io.atomic_open(args.csv, "w", newline="") as f:
                agg.to_csv(f, index=False)
        if args.parquet:
            store.write_parquet(args.parquet, agg)
        return 0


class HeatmapCommand:
    """Draw a metric of a sweep over two keys (PNG + PDF): diverged cells hatched, recovery boundary contoured."""

    name = "heatmap"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(HeatmapCommand.name, help=HeatmapCommand.__doc__, description=HeatmapCommand.__doc__)
        p.add_argument("out", help="a sweep's run directory")
        p.add_argument("--x", required=True, help="swept key on the x axis")
        p.add_argument("--y", required=True, help="swept key on the y axis")
        p.add_argument("--metric", default="restoration", help="metric (default restoration)")
        p.add_argument("--facet", default=None, help="one panel per value of this key")
        p.add_argument("--scale", choices=("shared", "panel", "log"), default="shared",
                       help="colour scale: one for all panels (default), one per panel, or shared logarithmic")
        p.add_argument("--relative-to", default=None, metavar="KEY=VALUE",
                       help="draw each cell minus the baseline rows KEY=VALUE at the same cell (e.g. scenario.mode=none)")
        _fig.add_where(p)
        _fig.add_figsize(p)
        _fig.add_style(p)
        p.add_argument("--out", dest="path", default=None,
                       help="figure path, .png/.pdf or a stem (default OUT/figures/heatmap_...)")
        return p

    @staticmethod
    def run(args) -> int:
        _fig.use_style(args)
        from jaxtvfc.views import figure as sp
        from jaxtvfc.views.heatmap import heatmap_run

        fig, paths = heatmap_run(args.out, x=args.x, y=args.y, metric=args.metric, facet=args.facet,
                                 path=args.path, scale=args.scale, relative_to=args.relative_to,
                                 where=args.where, figsize=sp.parse_figsize(args.figsize))
        sp.close(fig)
        print("wrote " + ", ".join(str(p) for p in paths))
        return 0


class TriangleCommand:
    """Draw the resilience triangle of one scenario: index over time, attack window, loss area R_s, t_a, t_r, min I."""

    name = "triangle"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(TriangleCommand.name, help=TriangleCommand.__doc__, description=TriangleCommand.__doc__)
        p.add_argument("scenario", help="scenario TOML file (docs/scenario.md)")
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help=overrides_help())
        p.add_argument("--seeds", type=int, default=None,
                       help="K noise draws (as a sweep's draws): the mean index and a 5-95 %% band")
        p.add_argument("--seed", type=int, default=None, help="noise seed (default: the file's)")
        p.add_argument("--record-every", type=int, default=None, help="trajectory decimation in steps")
        p.add_argument("--out", dest="path", default=None,
                       help="figure path, .png/.pdf or a stem (default results/runs/NAME/triangle)")
        _fig.add_figsize(p)
        _fig.add_style(p)
        add_precision(p)
        return p

    @staticmethod
    def run(args) -> int:
        enable_precision(args)
        from jaxtvfc.errors import ScenarioError

        from jaxtvfc.views import figure as sp
        from jaxtvfc.views.triangle import triangle

        if args.seeds is not None and args.seeds < 1:
            raise ScenarioError("--seeds", f"must be >= 1, got {args.seeds}")
        _fig.use_style(args)
        if args.path:
            sp.figure_stem(args.path)  # a wrong suffix (x.jpg) is refused before the run
        sc = load_scenario(args.scenario, args.overrides)
        path = args.path or Path("results") / "runs" / sc.name / "triangle"
        fig = triangle(sc, seeds=args.seeds, seed=args.seed, record_every=args.record_every,
                       figsize=sp.parse_figsize(args.figsize))
        paths = sp.save_figure(fig, path)
        sp.close(fig)
        print("wrote " + ", ".join(str(p) for p in paths))
        return 0


def _table_meta(table, manifest, agg, by, args, st) -> dict:
    """What ``jaxtvfc table`` computed: level, filters, keys, the averaged keys and what the two
    spreads are (``_std`` over the cell's runs, ``_ci_*`` over its draws)."""
    keys = st.swept_keys(table, manifest)
    by = keys if by is None else by
    averaged = [k for k in keys if k not in by and table[k].nunique(dropna=False) > 1]
    draws = int(table["draw"].nunique())
    over = ", ".join(f"{k} ({table[k].nunique()} values)" for k in averaged)
    note = (f"<m>_std: the standard deviation of each cell's runs (over its {draws} draw(s)"
            + (f" and the averaged keys {over}" if averaged else "") + f"); <m>_ci_low/high: the "
            f"{100 * args.level:g} % t interval of the mean over the {draws} draws (per draw the cell's mean)"
            + (f"; rows where {', '.join(args.where)}" if args.where else "") + ".")
    return {"level": args.level, "where": list(args.where or []), "by": list(by), "averaged_keys": averaged,
            "n_draws": draws, "n_rows": int(len(table)), "std": "over the cell's runs (draws and averaged keys)",
            "ci": f"t interval of the mean over the {draws} draws", "note": note}


def _split(text):
    return None if text is None else [t.strip() for t in text.split(",") if t.strip()]


COMMANDS = (SweepCommand, TableCommand, HeatmapCommand, TriangleCommand)
