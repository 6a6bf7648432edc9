"""``jaxtvfc run SCENARIO.toml --out DIR``: one scenario -> ``metrics.json``, ``timeseries.parquet``,
``overview.png`` (the last two only when steps are recorded), and ``run_info.json`` last;
``--export-resmetric [FILE]`` also writes the index series in resmetric's input format
(:func:`jaxtvfc.tables.resmetric_figure`; default ``DIR/resmetric.json``; every step recorded).

Every input, file or flag, is checked before any work (:mod:`jaxtvfc.cli._common`); the outputs
are written atomically and ``run_info.json`` (the manifest of :mod:`jaxtvfc.io`) last, so an
interrupted directory never looks complete.

``metrics.json`` and the Python API write "did not happen" the same way, by one rule: the API's
fixed-shape :class:`~jaxtvfc.metrics.Summary` holds ``-1`` beside a false flag
(``detection_delay`` with ``detected``, ``diverged_time`` with ``diverged``); ``metrics.json``
holds ``null`` in exactly those places and where the significance gate made ``irm`` or
``recovery_rate`` NaN (a dip shallower than ``metrics.dip_min_depth``). Every other number is
finite in both.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from jaxtvfc.cli._common import (
    Progress,
    add_precision,
    enable_precision,
    integer,
    load_scenario,
    memory_flag,
    out_dir,
    overrides_help,
    run_in_worker,
    warn,
)

__all__ = ["COMMANDS", "RunCommand"]


def _to_json(summary) -> dict:
    """A :class:`~jaxtvfc.metrics.Summary` as JSON values, "did not happen" as ``null``.

    The API's ``-1`` beside a false flag becomes ``null`` (``detection_delay`` where not
    ``detected``, ``diverged_time`` where not ``diverged``); a non-finite value (none is produced
    by construction) would be ``null`` too, never a made-up number.
    """
    import numpy as np

    out = {}
    for k, v in summary._asdict().items():
        a = np.asarray(v)
        if a.dtype == bool:
            out[k] = a.tolist()
        else:
            a = a.astype(float)
            out[k] = np.where(np.isfinite(a), a, np.nan).tolist()
    flags = {"detection_delay": "detected", "diverged_time": "diverged"}
    for key, flag in flags.items():
        if isinstance(out[key], list):
            out[key] = [(d if f else None) for d, f in zip(out[key], out[flag])]
        else:
            out[key] = out[key] if out[flag] else None

    def clean(x):
        if isinstance(x, list):
            return [clean(y) for y in x]
        return None if isinstance(x, float) and not np.isfinite(x) else x

    return {k: clean(v) for k, v in out.items()}


def _attack_tables(path, sc) -> dict:
    """Agent index -> its ``[[attack]]`` table as the file writes it (``"attack[0]"``)."""
    from jaxtvfc.scenario import read_toml

    try:
        doc, _ = read_toml(path)
    except Exception:  # already read once by the loader; naming is best effort
        return {}
    tables = doc.get("attack", [])
    tables = [tables] if isinstance(tables, dict) else tables
    names = {}
    for q, a in enumerate(tables if isinstance(tables, list) else []):
        if isinstance(a, dict) and isinstance(a.get("agent"), int):
            names[a["agent"] - 1] = f"attack[{q}]"
    return names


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
        import jax
        import jax.random as jr

        from jaxtvfc.io import now

        started = now()

        from jaxtvfc import io, limits, resources, tables
        from jaxtvfc.config import Config
        from jaxtvfc.defaults import validate
        from jaxtvfc.errors import ScenarioError
        from jaxtvfc.params import check_plain
        from jaxtvfc.scenario import INPUT_KEYS

        # 1. Flags, by the declarations of the file keys they stand for; the output path.
        if args.seed is not None:
            check_plain("--seed", INPUT_KEYS["scenario.seed"], args.seed)
            limits.check_seed("--seed", args.seed)
        if args.record_every is not None:
            check_plain("--record-every", Config.decls()["record_every"], args.record_every)
        memory = memory_flag(args.memory)
        out_dir(args.out, create=False)
        resources.enable_compile_cache()  # JAXTVFC_XLA_CACHE (off by default); before anything compiles
        # 2. The scenario (the loader caps the sizes before building anything).
        sc = load_scenario(args.scenario, args.overrides)
        if args.float32:
            import jax.numpy as jnp
            import jax.tree_util as jtu

            sc = sc._replace(params=jtu.tree_map(lambda x: jnp.asarray(x, jnp.float32), sc.params))
        cfg, params = sc.config, sc.params
        if args.record_every is not None:
            every, every_field = args.record_every, "--record-every"
        else:
            every, every_field = cfg.record_every, "scenario.record_every"
        if args.export_resmetric is not None:
            if args.record_every not in (None, 1):
                raise ScenarioError("--export-resmetric", f"needs every step recorded: --record-every 1 or no "
                                    f"--record-every (got --record-every {args.record_every})")
            every, every_field = 1, "--export-resmetric"
            parent = Path(args.export_resmetric).resolve().parent if args.export_resmetric else None
            if parent is not None and not parent.is_dir():
                raise ScenarioError("--export-resmetric", f"the folder of {args.export_resmetric!r} does not exist")
            if args.export_resmetric and Path(args.export_resmetric).is_dir():
                raise ScenarioError("--export-resmetric", f"{args.export_resmetric!r} is a folder; give a file name "
                                    "(e.g. resmetric.json) or no value (OUT/resmetric.json)")
        seed = limits.check_seed("scenario.seed", sc.seed) if args.seed is None else args.seed
        # 3. Sanity and resources (refused or warned), then the output directory, then work.
        estimate, warnings = resources.check_run(cfg, params, record_every=every, record_field=every_field,
                                              memory=memory, attack_names=_attack_tables(args.scenario, sc),
                                              timeseries=True)
        if not args.quiet:
            warn(warnings)
        out = out_dir(args.out)
        io.begin_outputs(out)
        for stale in ("timeseries.parquet",) * (every == 0) + ("overview.png",) * (every == 0 or args.no_plot):
            (out / stale).unlink(missing_ok=True)  # a previous run's file this run will not rewrite
        validate(cfg, params)

        import functools

        from jaxtvfc import simulate_one

        # One kernel call, no chunks to count: the two stages as a bar on a terminal only (a log
        # gets the result line; an interrupted run, one line).
        progress = Progress(2, desc=f"{sc.name}: compiling ({cfg.n_agents} agents, mode {cfg.mode.value})",
                            unit="stages", quiet=args.quiet or not sys.stderr.isatty())

        def simulate():
            t0 = time.perf_counter()
            step = jax.jit(functools.partial(simulate_one, cfg, record_every=every))
            compiled = step.lower(params, jr.key(seed)).compile()
            t1 = time.perf_counter()
            progress.update(1, desc=f"{sc.name}: simulating {cfg.n_steps:,} steps")
            res = jax.device_get(compiled(params, jr.key(seed)))
            progress.update(1)
            return res, t1 - t0, time.perf_counter() - t1

        with progress:
            res, compile_s, sim_s = run_in_worker(simulate, progress)
        m = _to_json(res.summary)
        m.update(scenario=sc.name, seed=seed, n_steps=cfg.n_steps, record_every=every, mode=cfg.mode.value,
                 x64=bool(jax.config.read("jax_enable_x64")))
        io.atomic_write_json(out / "metrics.json", m)
        written = ["metrics.json"]
        if args.export_resmetric is not None:
            path = Path(args.export_resmetric) if args.export_resmetric else out / "resmetric.json"
            fig = tables.resmetric_figure(res.summary, res.trajectory, cfg.dt,
                                          index_threshold=float(params.index_threshold), name=sc.name,
                                          path=str(path))
            io.atomic_write_json(path, fig)
            written.append(str(path) if args.export_resmetric else "resmetric.json")
        if every > 0:
            with io.atomic_path(out / "timeseries.parquet") as tmp:
                tables.timeseries_frame(res.trajectory).to_parquet(tmp, index=False)
            written.append("timeseries.parquet")
            if not args.no_plot:
                from jaxtvfc.views.overview import overview

                overview(sc, res.trajectory, out / "overview.png", summary=res.summary)
                written.append("overview.png")
        info = io.new_manifest(
            "run", started=started, scenario_file=str(Path(args.scenario).resolve()), overrides=list(args.overrides),
            scenario=_resolved(sc), seed=seed, record_every=every, outputs=written,
            memory_estimate_bytes=estimate.total, peak_rss_bytes=resources.peak_rss(), compile_s=round(compile_s, 3),
            simulate_s=round(sim_s, 3),
        )
        io.write_manifest(out / io.MANIFEST, io.finish_manifest(info))  # last: the directory is complete
        note = "" if every > 0 else " (record_every = 0: summary only, no timeseries or overview)"
        print(
            f"{sc.name}: restoration={m['restoration']:.4g} time_to_recover={m['time_to_recover']:.4g} s "
            f"min_index={m['min_index']:.4g} Rbar_s^exp={100 * m['modified_restoration']:.3g}% "
            f"recovered={m['recovered']} diverged={m['diverged']} ({compile_s + sim_s:.1f} s) -> {out}{note}"
        )
        return 0


def _resolved(sc) -> dict:
    """The resolved scenario (every Config field and Params leaf) as JSON values."""
    import dataclasses
    import enum

    import numpy as np

    def plain(v):
        if isinstance(v, enum.Enum):
            return v.value
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        return v

    def number(x):  # JSON has no inf: written as TOML spells it, "inf"
        if isinstance(x, list):
            return [number(y) for y in x]
        return x if np.isfinite(x) else str(x)

    config = {f.name: plain(getattr(sc.config, f.name)) for f in dataclasses.fields(sc.config)}
    params = {k: number(np.asarray(v, dtype=float).tolist()) for k, v in sc.params._asdict().items()}
    return dict(name=sc.name, description=sc.description, config=config, params=params)


COMMANDS = (RunCommand,)
