"""``jaxtvfc paper`` and ``jaxtvfc bench``: the paper's reproduction and the throughput benchmark.

* ``jaxtvfc paper [--out results/paper] [--quick]``: reproduce the paper's figures and tables
  (``--quick`` writes to ``results/quick/paper``); an interrupted run resumes.
* ``jaxtvfc bench [--out results/bench] [--quick | --preset full|quick|device] [--max-batch B]
  [--yardstick PATH]``: throughput benchmark and report (``--preset device``: on an accelerator only).

Both hand their arguments to :mod:`jaxtvfc.analysis` (``paper.main``, ``bench.main``) after the
precision set-up of :mod:`jaxtvfc.cli._common`.
"""

from __future__ import annotations

from jaxtvfc.cli._common import enable_precision, integer

__all__ = ["BenchCommand", "COMMANDS", "PaperCommand"]


def _run_analysis(name: str, args) -> int:
    """Enable the precision, then hand ``args`` to ``jaxtvfc.analysis.<name>.main`` (imported after)."""
    enable_precision(args)
    if name == "bench":
        from jaxtvfc.analysis import bench as study  # pyright: ignore[reportMissingImports]  (analysis/ in a checkout)
    else:
        from jaxtvfc.analysis import paper as study  # pyright: ignore[reportMissingImports]  (analysis/ in a checkout)
    return study.main(args)


class PaperCommand:
    """Reproduce the paper's figures, Table I and the claim-by-claim report (an interrupted run resumes)."""

    name = "paper"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(PaperCommand.name, help=PaperCommand.__doc__, description=PaperCommand.__doc__)
        p.add_argument("--out", default=None,
                       help="output directory (default results/paper; with --quick results/quick/paper)")
        p.add_argument("--quick", action="store_true", help="short horizons and few seeds (smoke test)")
        p.add_argument("--seeds", type=integer, default=None, help="Monte Carlo seeds per noisy case")
        p.add_argument("--memory", default=None,
                       help="memory budget, e.g. 8GiB (default: the memory available on this machine)")
        p.add_argument("--force", action="store_true",
                       help="let a --quick run overwrite a directory that holds a full run")
        p.add_argument("--quiet", action="store_true", help="no progress lines")
        return p

    @staticmethod
    def run(args) -> int:
        """Run ``paper.main``; a ``KeyboardInterrupt`` (SIGINT: the finished groups are kept,
        :class:`jaxtvfc.sweep.session.Interrupted`) and SIGTERM's exception reach :func:`jaxtvfc.cli.main`,
        which prints the resume hint set here and exits 130 (143)."""
        enable_precision(args)
        from jaxtvfc.analysis import paper  # pyright: ignore[reportMissingImports]  (analysis/ in a checkout)

        parts = paper._resolve_out(args, bool(args.quick)) / paper.PARTIAL
        args._resume_hint = f"finished groups are kept in {parts}: rerun the same command to resume"
        return paper.main(args)


class BenchCommand:
    """Benchmark the shipped strength x gain sweep beside NumPy, the yardstick and the targets."""

    name = "bench"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(BenchCommand.name, help=BenchCommand.__doc__, description=BenchCommand.__doc__)
        p.add_argument("--out", default=None,
                       help="output directory (default results/bench; with --quick results/quick/bench)")
        p.add_argument("--quick", action="store_true", help="small sizes (smoke test; = --preset quick)")
        p.add_argument("--preset", choices=("full", "quick", "device"), default=None,
                       help="sizes: full (default), quick (= --quick), device (a GPU/TPU: the headline at "
                            "B = 1e5 and 1e6, the yardstick and memory in about 5 minutes; refused on CPU; "
                            "default --out results/device/bench)")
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


COMMANDS = (PaperCommand, BenchCommand)
