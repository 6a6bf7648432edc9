"""Command-line commands of the sweep layer (registered in :mod:`jaxtvfc.cli`, STYLE G35).

* ``jaxtvfc sweep SPEC [KEY=VALUE ...] [--out DIR]``: run or resume a sweep
  (:func:`jaxtvfc.sweep.run.run_sweep`); ``--dry-run`` prints the plan and estimates;
* ``jaxtvfc table OUT --by KEY,KEY --metric M,M``: aggregates over draws (Markdown, CSV, Parquet);
* ``jaxtvfc heatmap OUT --x KEY --y KEY --metric M [--facet KEY]``: a labelled heatmap (PNG + PDF);
* ``jaxtvfc triangle SCENARIO [KEY=VALUE ...] [--seeds K]``: the resilience triangle of one run.

Dotted overrides (``gains.kappa_g=0.5 "attack[0].delta=3"``, Hydra-style, STYLE G39) are parsed
by :func:`jaxtvfc.sweep.spec.parse_override` and checked like the file: :func:`load_scenario`
for scenario files (``run``, ``triangle``), :func:`load_spec` for sweep specs (a scenario key
joins ``sweep.set``; ``sweep.seeds``, ``sweep.seed``, ``sweep.noise``, ``sweep.name`` and
``sweep.metrics`` set the spec's own keys).
"""

from __future__ import annotations

import copy
import shlex
import sys
from pathlib import Path
from collections.abc import Sequence

__all__ = [
    "SweepCommand",
    "TableCommand",
    "HeatmapCommand",
    "TriangleCommand",
    "COMMANDS",
    "load_scenario",
    "load_spec",
]

_SPEC_KEYS = ("seeds", "seed", "noise", "name", "metrics")


def _enable_precision(args) -> None:
    import jax

    jax.config.update("jax_enable_x64", not getattr(args, "float32", False))


def load_scenario(path, overrides: Sequence[str] = ()):
    """Load a scenario file with dotted overrides applied (checked like the file).

    Raises:
        ScenarioError: the file or an override is invalid (an override's error names its key).
    """
    from jaxtvfc.scenario import build_scenario, read_toml
    from jaxtvfc.scenario import load_scenario as load_file
    from jaxtvfc.sweep.spec import parse_override, set_key

    if not overrides:
        return load_file(path)
    p = Path(path)
    doc, _ = read_toml(p)
    for text in overrides:
        key, value = parse_override(text)
        set_key(doc, key, value, key)
    sc = build_scenario(doc)
    return sc._replace(name=p.stem) if sc.name == "scenario" else sc


def load_spec(path, overrides: Sequence[str] = ()):
    """Load a sweep spec with dotted overrides applied (see the module docstring).

    Raises:
        SweepError: the spec or an override is invalid.
    """
    import tomllib

    from jaxtvfc.errors import SweepError
    from jaxtvfc.sweep import spec as specmod

    if not overrides:
        return specmod.load_spec(path)
    p = Path(path)
    try:
        text = p.read_text()
        doc = tomllib.loads(text)
    except OSError as err:
        raise SweepError(str(p), f"cannot read sweep spec ({err.strerror})") from None
    except tomllib.TOMLDecodeError as err:
        raise SweepError(str(p), f"TOML syntax error: {err}") from None
    sw = doc.setdefault("sweep", {})
    if not isinstance(sw, dict):
        raise SweepError("sweep", "required: a [sweep] table")
    for item in overrides:
        head = item.split("=", 1)[0].strip()
        if head.startswith("sweep."):
            name = head[len("sweep."):]
            if name not in _SPEC_KEYS or "=" not in item:
                raise SweepError(head, f"an override of the spec sets one of sweep.{', sweep.'.join(_SPEC_KEYS)} "
                                 "(KEY=VALUE); axes are edited in the file")
            sw[name] = _toml_value(item.split("=", 1)[1])
            continue
        key, value = specmod.parse_override(item)
        sw.setdefault("set", {})
        if not isinstance(sw["set"], dict):
            raise SweepError("sweep.set", 'must be a table of "key" = value')
        sw["set"][key] = copy.deepcopy(value)
    return specmod.parse_spec(doc, p.parent, p.stem, text)


def _toml_value(raw: str):
    """A command-line value as TOML (``8``, ``[1, 2]``, ``"x"``), else the bare string."""
    import tomllib

    try:
        return tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        return raw.strip()


def _resume_command(args, out) -> list[str]:
    """The command line that resumes this sweep (the same spec, overrides and precision)."""
    argv = ["jaxtvfc", "sweep", str(args.spec), *args.overrides, "--out", str(out)]
    if args.devices:
        argv += ["--devices", str(args.devices)]
    if args.executor != "local":
        argv += ["--executor", args.executor] + (["--scheduler", args.scheduler] if args.scheduler else [])
    argv += [flag for flag, on in (("--csv", args.csv), ("--quiet", args.quiet), ("--float32", args.float32)) if on]
    return argv


def _analysis(name: str):
    """``jaxtvfc.analysis.<name>`` (the repository's ``analysis/`` folder, installed as a subpackage)."""
    import importlib

    return importlib.import_module(f"jaxtvfc.analysis.{name}")


def _add_precision(p) -> None:
    p.add_argument("--float32", action="store_true", help="single precision (default float64)")


def _overrides_help() -> str:
    return 'dotted overrides KEY=VALUE, e.g. gains.kappa_g=0.5 "attack[0].delta=3" (values are TOML)'


class SweepCommand:
    """Run a sweep spec (resumable): OUT/ gets spec.toml, resolved.toml, manifest.json, chunks/, table.parquet."""

    name = "sweep"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(SweepCommand.name, help=SweepCommand.__doc__, description=SweepCommand.__doc__)
        p.add_argument("spec", help="sweep spec TOML file (docs/sweep.md)")
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                       help=_overrides_help() + "; scenario keys join sweep.set, sweep.seeds=N etc. set the spec")
        p.add_argument("--out", default=None, help="run directory (default results/sweeps/NAME)")
        size = p.add_mutually_exclusive_group()
        size.add_argument("--chunk-size", type=int, default=None, help="runs per chunk (default: from --memory)")
        size.add_argument("--memory", default=None,
                          help="memory budget, e.g. 4GiB (default: half of the available memory)")
        p.add_argument("--devices", default=None, help="local devices to spread chunks over: 'all' or N (default 1)")
        p.add_argument("--executor", choices=("local", "dask"), default="local", help="where chunks run")
        p.add_argument("--scheduler", default=None, help="Dask scheduler address (with --executor dask)")
        p.add_argument("--dry-run", action="store_true",
                       help="print the variants, groups, chunk plan and time/memory estimates; run nothing")
        p.add_argument("--force", action="store_true", help="delete a previous run in --out and start over")
        p.add_argument("--csv", action="store_true", help="also write table.csv")
        p.add_argument("--quiet", action="store_true", help="no progress bar")
        _add_precision(p)
        return p

    @staticmethod
    def run(args) -> int:
        _enable_precision(args)
        from jaxtvfc.sweep import run as runmod

        spec = load_spec(args.spec, args.overrides)
        memory = runmod.parse_memory(args.memory) if args.memory is not None else None
        if args.dry_run:
            print(runmod.dry_run(spec, chunk_size=args.chunk_size, memory=memory,
                                 devices=args.devices if args.executor == "local" else None))
            return 0
        out = Path(args.out) if args.out else Path("results") / "sweeps" / spec.name
        from jaxtvfc.engine._xla_cache import enable_compile_cache

        enable_compile_cache()  # JAXTVFC_XLA_CACHE (off by default): reruns and resumes skip the compile
        argv = _resume_command(args, out)
        resume = shlex.join(argv)
        args._resume_hint = f"finished chunks are kept; resume with: {resume}"  # read by cli.main on a signal

        def work(stop):
            return runmod.run_sweep(
                spec, out, chunk_size=args.chunk_size, memory=memory, devices=args.devices,
                executor=args.executor, scheduler=args.scheduler, force=args.force, csv=args.csv,
                quiet=args.quiet, stop=stop, command=argv, overrides=args.overrides,
            )

        try:
            res = runmod.run_interruptible(work, lambda: f"Resume with: {resume}")
        except runmod.Interrupted as err:
            print(f"{err}; finished chunks are kept in {out}/chunks.\nResume with: {resume}", file=sys.stderr)
            return 130
        print(f"{spec.name}: {len(res.table):,} rows ({res.ran} chunk(s) run, {res.skipped} already done, "
              f"chunk size {res.chunk_size}) in {res.wall_s:.1f} s -> {out / 'table.parquet'}")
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
        return p

    @staticmethod
    def run(args) -> int:
        from jaxtvfc.sweep import store

        st = _analysis("sweep_tables")

        table, manifest = st.load(args.out)
        agg = st.aggregate(table, by=_split(args.by), metrics=_split(args.metric), level=args.level,
                           manifest=manifest)
        print(st.to_markdown(agg))
        if args.csv:
            with store.atomic_write(args.csv, "w") as f:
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
        p.add_argument("--facet", default=None, help="one panel per value of this key (shared colour scale)")
        p.add_argument("--out", dest="path", default=None,
                       help="figure path, .png/.pdf or a stem (default OUT/figures/heatmap_...)")
        return p

    @staticmethod
    def run(args) -> int:
        sp = _analysis("sweep_plots")
        fig, paths = sp.heatmap_run(args.out, x=args.x, y=args.y, metric=args.metric, facet=args.facet,
                                    path=args.path)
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
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help=_overrides_help())
        p.add_argument("--seeds", type=int, default=None,
                       help="K noise draws (as a sweep's draws): the mean index and a 5-95 %% band")
        p.add_argument("--seed", type=int, default=None, help="noise seed (default: the file's)")
        p.add_argument("--record-every", type=int, default=None, help="trajectory decimation in steps")
        p.add_argument("--out", dest="path", default=None,
                       help="figure path, .png/.pdf or a stem (default results/runs/NAME/triangle)")
        _add_precision(p)
        return p

    @staticmethod
    def run(args) -> int:
        _enable_precision(args)
        from jaxtvfc.errors import ScenarioError

        sp = _analysis("sweep_plots")

        if args.seeds is not None and args.seeds < 1:
            raise ScenarioError("--seeds", f"must be >= 1, got {args.seeds}")
        sc = load_scenario(args.scenario, args.overrides)
        path = args.path or Path("results") / "runs" / sc.name / "triangle"
        fig = sp.triangle(sc, seeds=args.seeds, seed=args.seed, record_every=args.record_every)
        paths = sp.save_figure(fig, path)
        sp.close(fig)
        print("wrote " + ", ".join(str(p) for p in paths))
        return 0


def _split(text):
    return None if text is None else [t.strip() for t in text.split(",") if t.strip()]


COMMANDS = (SweepCommand, TableCommand, HeatmapCommand, TriangleCommand)
