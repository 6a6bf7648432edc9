"""``jaxtvfc`` console script (argparse subcommands, STYLE G35).

* ``jaxtvfc run SCENARIO.toml --out DIR``: one scenario -> ``metrics.json``,
  ``timeseries.parquet``, ``overview.png``.
* ``jaxtvfc paper [--out results/paper] [--quick]``: reproduce the paper's figures and tables.
* ``jaxtvfc bench [--out results/bench] [--quick]``: throughput benchmark and report.

Every command enables float64 before jaxtvfc touches an array (``--float32`` opts out). A
:class:`~jaxtvfc.errors.JaxtvfcError` is printed as ``ERROR: ...`` with exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _enable_precision(args) -> None:
    import jax

    jax.config.update("jax_enable_x64", not getattr(args, "float32", False))


def _run_analysis(name: str, args) -> int:
    """Enable the precision, then hand ``args`` to ``jaxtvfc.analysis.<name>.main``."""
    import importlib

    _enable_precision(args)
    return importlib.import_module(f"jaxtvfc.analysis.{name}").main(args)


def _to_json(summary) -> dict:
    import numpy as np

    out = {}
    for k, v in summary._asdict().items():
        a = np.asarray(v)
        if a.dtype == bool:
            out[k] = a.tolist()
        else:
            out[k] = np.where(np.isfinite(a), a, 0.0).astype(float).tolist()
    # Per-agent detection delay: null where not detected (JSON has no NaN).
    out["detection_delay"] = [
        (float(d) if det else None) for d, det in zip(out["detection_delay"], out["detected"])
    ]
    return out


class RunCommand:
    """Simulate one scenario file and write metrics.json, timeseries.parquet and overview.png."""

    name = "run"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(RunCommand.name, help=RunCommand.__doc__, description=RunCommand.__doc__)
        p.add_argument("scenario", help="scenario TOML file (schema: docs/scenario.md)")
        p.add_argument("--out", required=True, help="output directory")
        p.add_argument("--seed", type=int, default=None, help="noise seed (default: the file's)")
        p.add_argument("--record-every", type=int, default=None, help="trajectory decimation in steps")
        p.add_argument("--float32", action="store_true", help="single precision (default float64)")
        p.add_argument("--no-plot", action="store_true", help="skip overview.png")
        return p

    @staticmethod
    def run(args) -> int:
        _enable_precision(args)
        import jax
        import jax.random as jr

        import jaxtvfc
        from jaxtvfc import tables

        sc = jaxtvfc.load_scenario(args.scenario)
        if args.float32:
            import jax.numpy as jnp
            import jax.tree_util as jtu

            sc = sc._replace(params=jtu.tree_map(lambda x: jnp.asarray(x, jnp.float32), sc.params))
        every = args.record_every if args.record_every is not None else (sc.config.record_every or 10)
        seed = sc.seed if args.seed is None else args.seed
        t0 = time.perf_counter()
        res = jax.device_get(jaxtvfc.simulate(sc, jr.key(seed), record_every=every))
        wall = time.perf_counter() - t0
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        m = _to_json(res.summary)
        m.update(scenario=sc.name, seed=seed, wall_s=wall, n_steps=sc.config.n_steps,
                 mode=sc.config.mode.value, x64=bool(jax.config.read("jax_enable_x64")))
        (out / "metrics.json").write_text(json.dumps(m, indent=2) + "\n")
        tables.timeseries_frame(res.trajectory).to_parquet(out / "timeseries.parquet", index=False)
        if not args.no_plot:
            from jaxtvfc.analysis import plots

            plots.overview(sc, res.trajectory, out / "overview.png")
        print(
            f"{sc.name}: restoration={m['restoration']:.4g} time_to_recover={m['time_to_recover']:.4g} s "
            f"min_index={m['min_index']:.4g} Rbar_s^exp={100 * m['modified_restoration']:.3g}% "
            f"recovered={m['recovered']} diverged={m['diverged']} ({wall:.1f} s) -> {out}"
        )
        return 0


class PaperCommand:
    """Reproduce the paper's figures, Table I and the claim-by-claim report."""

    name = "paper"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(PaperCommand.name, help=PaperCommand.__doc__, description=PaperCommand.__doc__)
        p.add_argument("--out", default="results/paper", help="output directory (default results/paper)")
        p.add_argument("--quick", action="store_true", help="short horizons and few seeds (smoke test)")
        p.add_argument("--seeds", type=int, default=None, help="Monte Carlo seeds per noisy case")
        return p

    @staticmethod
    def run(args) -> int:
        return _run_analysis("paper", args)


class BenchCommand:
    """Benchmark the closed loop (throughput, ratios to NumPy, compile time, memory, roofline)."""

    name = "bench"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(BenchCommand.name, help=BenchCommand.__doc__, description=BenchCommand.__doc__)
        p.add_argument("--out", default="results/bench", help="output directory (default results/bench)")
        p.add_argument("--quick", action="store_true", help="small sizes (smoke test)")
        return p

    @staticmethod
    def run(args) -> int:
        return _run_analysis("bench", args)


from jaxtvfc.sensitivity_cli import COMMANDS as SENSITIVITY_COMMANDS  # noqa: E402  (sensitivity, attack-search, sobol)

COMMANDS = (RunCommand, PaperCommand, BenchCommand, *SENSITIVITY_COMMANDS)


def make_parser() -> argparse.ArgumentParser:
    """The top-level parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="jaxtvfc",
        description="Resilient time-varying formation tracking under GPS deception attacks (JAX).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for cmd in COMMANDS:
        cmd.register_parser(sub).set_defaults(_run=cmd.run)
    return parser


def main(argv=None) -> int:
    """Console entry point."""
    from jaxtvfc.errors import JaxtvfcError

    args = make_parser().parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except JaxtvfcError as err:
        print(f"ERROR: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
