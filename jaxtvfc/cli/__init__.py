"""``jaxtvfc`` console script (argparse subcommands, STYLE G35).

* ``jaxtvfc run SCENARIO.toml --out DIR``: one scenario -> ``metrics.json``,
  ``timeseries.parquet``, ``overview.png`` (the last two only when steps are recorded), and
  ``run_info.json`` last.
* ``jaxtvfc paper [--out results/paper] [--quick]``: reproduce the paper's figures and tables
  (``--quick`` writes to ``results/quick/paper``); an interrupted run resumes.
* ``jaxtvfc bench [--out results/bench] [--quick] [--max-batch B] [--yardstick PATH]``: throughput
  benchmark and report.

Every command enables float64 before jaxtvfc touches an array (``--float32`` opts out) and, on
CPU, creates one host device per core for the batch engine to shard over
(:mod:`jaxtvfc.resources`; ``JAXTVFC_HOST_DEVICES=1`` opts out). Every
input, file or flag, is checked before any work: a :class:`~jaxtvfc.errors.JaxtvfcError` (a
malformed value, a resource limit of :mod:`jaxtvfc.limits`, an unusable ``--out``) and a usage
error are printed as ``ERROR: <field>: <what is allowed>`` with exit code 2, never a traceback.
Ctrl-C prints one line and exits with 130 (SIGTERM: 143); outputs are written atomically and
``run_info.json`` last (:mod:`jaxtvfc.io`), so an interrupted directory never looks complete.

``metrics.json`` and the Python API write "did not happen" the same way, by one rule: the API's
fixed-shape :class:`~jaxtvfc.metrics.Summary` holds ``-1`` beside a false flag
(``detection_delay`` with ``detected``, ``diverged_time`` with ``diverged``); ``metrics.json``
holds ``null`` in exactly those places and nowhere else. Every other number is finite in both.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("jaxtvfc")
    except metadata.PackageNotFoundError:  # pragma: no cover - a checkout on sys.path, not installed
        return "unknown"


class _Parser(argparse.ArgumentParser):
    """argparse, with usage errors in the house format: ``ERROR: <field>: <message>``, exit 2."""

    def error(self, message):  # noqa: D401 - argparse's hook
        self.print_usage(sys.stderr)
        m = re.match(r"argument ([^:]+): (.*)", message, re.S)
        if m:
            field, text = m.group(1).split("/")[0], m.group(2)
        elif message.startswith("the following arguments are required: "):
            field, text = message.split(": ", 1)[1].split(",")[0].strip(), "required"
        elif message.startswith("unrecognized arguments: "):
            field, text = message.split(": ", 1)[1].split()[0], "unrecognized argument; see --help"
        else:
            field, text = "usage", message
        print(f"ERROR: {field}: {text}", file=sys.stderr)
        sys.exit(2)


def _integer(text: str) -> int:
    """An integer flag (its bounds are checked by the declaration of the key it stands for)."""
    try:
        return int(text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None


def _enable_precision(args) -> None:
    import jax

    jax.config.update("jax_enable_x64", not getattr(args, "float32", False))


def _run_analysis(name: str, args) -> int:
    """Enable the precision, then hand ``args`` to ``jaxtvfc.analysis.<name>.main``."""
    import importlib

    _enable_precision(args)
    return importlib.import_module(f"jaxtvfc.analysis.{name}").main(args)


def _warn(lines) -> None:
    for line in lines:
        print(f"WARNING: {line}", file=sys.stderr)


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


class _Progress:
    """A one-line status on stderr while ``fn`` runs in a worker thread (TTY only, not ``quiet``).

    The main thread only waits (interruptibly: Ctrl-C reaches it at once, even while XLA runs a
    long program in the worker); the status appears after ``delay`` seconds.
    """

    def __init__(self, quiet: bool, delay: float = 2.0):
        self.show = not quiet and sys.stderr.isatty()
        self.delay = delay
        self.stage = ""

    def run(self, fn):
        box: dict = {}

        def target():
            try:
                box["value"] = fn(self)
            except BaseException as err:  # handed to the main thread
                box["error"] = err

        worker = threading.Thread(target=target, name="jaxtvfc-worker", daemon=True)
        t0 = time.perf_counter()
        worker.start()
        shown = False
        while worker.is_alive():
            worker.join(0.25)
            wall = time.perf_counter() - t0
            if self.show and wall >= self.delay and worker.is_alive():
                sys.stderr.write(f"\r  {self.stage} ... {wall:5.0f} s ")
                sys.stderr.flush()
                shown = True
        if shown:
            sys.stderr.write("\r" + " " * 72 + "\r")
            sys.stderr.flush()
        if "error" in box:
            raise box["error"]
        return box["value"]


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
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                       help='dotted overrides, e.g. gains.kappa_g=0.5 "attack[0].delta=3" (values are TOML)')
        p.add_argument("--out", required=True, help="output directory (created; checked writable before the run)")
        p.add_argument("--seed", type=_integer, default=None, help="noise seed (default: the file's)")
        p.add_argument("--record-every", type=_integer, default=None,
                       help="trajectory decimation in steps (default: the file's; 0 = summary only: "
                            "metrics.json, no timeseries or overview)")
        p.add_argument("--memory", default=None,
                       help="memory budget, e.g. 4GiB (default: the memory available on this machine)")
        p.add_argument("--float32", action="store_true", help="single precision (default float64)")
        p.add_argument("--no-plot", action="store_true", help="skip overview.png")
        p.add_argument("--quiet", action="store_true", help="no progress line, no warnings")
        return p

    @staticmethod
    def run(args) -> int:
        _enable_precision(args)
        import jax
        import jax.random as jr

        from jaxtvfc import limits, tables
        from jaxtvfc import io as _io
        from jaxtvfc.config import Config
        from jaxtvfc.defaults import validate
        from jaxtvfc.params import check_plain
        from jaxtvfc.scenario import INPUT_KEYS
        from jaxtvfc.cli.sweep import load_scenario

        # 1. Flags, by the declarations of the file keys they stand for; the output path.
        if args.seed is not None:
            check_plain("--seed", INPUT_KEYS["scenario.seed"], args.seed)
            limits.check_seed("--seed", args.seed)
        if args.record_every is not None:
            check_plain("--record-every", Config.decls()["record_every"], args.record_every)
        memory = limits.parse_size(args.memory) if args.memory is not None else None
        _io.check_out_dir(args.out, create=False)
        from jaxtvfc.engine._xla_cache import enable_compile_cache

        enable_compile_cache()  # JAXTVFC_XLA_CACHE (off by default); before anything compiles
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
        seed = limits.check_seed("scenario.seed", sc.seed) if args.seed is None else args.seed
        # 3. Sanity and resources (refused or warned), then the output directory, then work.
        estimate, warnings = limits.check_run(cfg, params, record_every=every, record_field=every_field,
                                              memory=memory, attack_names=_attack_tables(args.scenario, sc))
        if not args.quiet:
            _warn(warnings)
        out = _io.check_out_dir(args.out)
        _io.begin_outputs(out)
        for stale in ("timeseries.parquet",) * (every == 0) + ("overview.png",) * (every == 0 or args.no_plot):
            (out / stale).unlink(missing_ok=True)  # a previous run's file this run will not rewrite
        validate(cfg, params)

        def simulate(progress):
            import functools

            from jaxtvfc import simulate_one

            progress.stage = f"compiling ({cfg.n_agents} agents, mode {cfg.mode.value})"
            t0 = time.perf_counter()
            step = jax.jit(functools.partial(simulate_one, cfg, record_every=every))
            compiled = step.lower(params, jr.key(seed)).compile()
            t1 = time.perf_counter()
            progress.stage = f"simulating {cfg.n_steps:,} steps"
            res = jax.device_get(compiled(params, jr.key(seed)))
            return res, t1 - t0, time.perf_counter() - t1

        res, compile_s, sim_s = _Progress(args.quiet).run(simulate)
        m = _to_json(res.summary)
        m.update(scenario=sc.name, seed=seed, n_steps=cfg.n_steps, record_every=every, mode=cfg.mode.value,
                 x64=bool(jax.config.read("jax_enable_x64")))
        _io.atomic_write_json(out / "metrics.json", m)
        written = ["metrics.json"]
        if every > 0:
            with _io.atomic_path(out / "timeseries.parquet") as tmp:
                tables.timeseries_frame(res.trajectory).to_parquet(tmp, index=False)
            written.append("timeseries.parquet")
            if not args.no_plot:
                plots = importlib.import_module("jaxtvfc.analysis.plots")  # package-dir mapped: see pyproject

                plots.overview(sc, res.trajectory, out / "overview.png", summary=res.summary)
                written.append("overview.png")
        info = dict(
            command="run", scenario_file=str(Path(args.scenario).resolve()), overrides=list(args.overrides),
            scenario=_resolved(sc), seed=seed, record_every=every, outputs=written,
            memory_estimate_bytes=estimate.total, compile_s=round(compile_s, 3), simulate_s=round(sim_s, 3),
            **_io.provenance(),
        )
        _io.atomic_write_json(out / _io.MANIFEST, info)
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


class PaperCommand:
    """Reproduce the paper's figures, Table I and the claim-by-claim report (an interrupted run resumes)."""

    name = "paper"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(PaperCommand.name, help=PaperCommand.__doc__, description=PaperCommand.__doc__)
        p.add_argument("--out", default=None,
                       help="output directory (default results/paper; with --quick results/quick/paper)")
        p.add_argument("--quick", action="store_true", help="short horizons and few seeds (smoke test)")
        p.add_argument("--seeds", type=_integer, default=None, help="Monte Carlo seeds per noisy case")
        p.add_argument("--memory", default=None,
                       help="memory budget, e.g. 8GiB (default: the memory available on this machine)")
        p.add_argument("--force", action="store_true",
                       help="let a --quick run overwrite a directory that holds a full run")
        p.add_argument("--quiet", action="store_true", help="no progress lines")
        return p

    @staticmethod
    def run(args) -> int:
        return _run_analysis("paper", args)


class BenchCommand:
    """Benchmark the shipped strength x gain sweep beside NumPy, the yardstick and the targets."""

    name = "bench"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(BenchCommand.name, help=BenchCommand.__doc__, description=BenchCommand.__doc__)
        p.add_argument("--out", default=None,
                       help="output directory (default results/bench; with --quick results/quick/bench)")
        p.add_argument("--quick", action="store_true", help="small sizes (smoke test)")
        p.add_argument("--force", action="store_true",
                       help="let a --quick run overwrite a directory that holds a full benchmark")
        p.add_argument("--max-batch", type=int, default=None, metavar="B",
                       help="largest batch of the batch-size scan (default 1e4 on CPU, 1e6 with a GPU; "
                            "--quick: 1e3 / 1e5); checked against the device's memory before the run")
        p.add_argument("--yardstick", default=None, metavar="PATH",
                       help="the yardstick proto_jax.py (default ../shared/perf/proto_jax.py from the "
                            "repository root; absent: the report says so)")
        return p

    @staticmethod
    def run(args) -> int:
        return _run_analysis("bench", args)


from jaxtvfc.cli.sweep import COMMANDS as SWEEP_COMMANDS  # noqa: E402  (sweep, table, heatmap, triangle)

from jaxtvfc.cli.sensitivity import COMMANDS as SENSITIVITY_COMMANDS  # noqa: E402  (sensitivity, attack-search, sobol)

COMMANDS = (RunCommand, PaperCommand, BenchCommand, *SWEEP_COMMANDS, *SENSITIVITY_COMMANDS)


def make_parser() -> argparse.ArgumentParser:
    """The top-level parser with every subcommand registered."""
    parser = _Parser(
        prog="jaxtvfc",
        description="Resilient time-varying formation tracking under GPS deception attacks (JAX).",
    )
    parser.add_argument("--version", action="version", version=f"jaxtvfc {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for cmd in COMMANDS:
        cmd.register_parser(sub).set_defaults(_run=cmd.run)
    return parser


class _Terminated(BaseException):
    """SIGTERM, raised in the main thread like Ctrl-C's KeyboardInterrupt."""


def _on_sigterm(signum, frame):
    raise _Terminated()


def _stop(code: int, what: str, args) -> int:
    """One line, then exit ``code`` at once (worker threads may still be inside XLA)."""
    hint = getattr(args, "_resume_hint", None) or "no output of this run is marked complete (no run_info.json)"
    print(f"\njaxtvfc {getattr(args, 'command', '')}: {what}; {hint}", file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    if threading.active_count() > 1:
        os._exit(code)  # joining a worker that is running a compiled program would wait for it
    return code


def main(argv=None) -> int:
    """Console entry point."""
    from jaxtvfc.errors import JaxtvfcError

    args = make_parser().parse_args(argv)
    on_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if on_main else None
    try:
        from jaxtvfc.resources import configure_host_devices

        configure_host_devices()  # one host device per core, before JAX's backend starts
        return int(args._run(args) or 0)
    except JaxtvfcError as err:
        print(f"ERROR: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return _stop(130, "interrupted (Ctrl-C)", args)
    except _Terminated:
        return _stop(143, "terminated (SIGTERM)", args)
    except BrokenPipeError:  # `jaxtvfc table ... | head`: the reader left; no traceback
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as err:  # out of memory despite the estimate: one line, not a traceback
        if not (isinstance(err, MemoryError) or "RESOURCE_EXHAUSTED" in str(err)):
            raise
        print("ERROR: --memory: the process ran out of memory (the estimate of jaxtvfc.limits was too low); "
              "record fewer steps (--record-every), use fewer seeds, or run on a machine with more memory",
              file=sys.stderr)
        return 2
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
