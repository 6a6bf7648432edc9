"""``jaxtvfc`` console script: the parser and ``main`` (argparse subcommands, STYLE G35).

One module per command group, each a set of ``register_parser(subparsers)`` + ``run(args)``
classes whose help is their docstring: :mod:`jaxtvfc.cli.run` (``run``), :mod:`jaxtvfc.cli.paper`
(``paper``, ``bench``), :mod:`jaxtvfc.cli.sweep` (``sweep``, ``table``, ``heatmap``, ``triangle``),
:mod:`jaxtvfc.cli.sensitivity` (``sensitivity``, ``attack-search``), :mod:`jaxtvfc.cli.gsa` (``gsa``,
its alias ``sobol``), :mod:`jaxtvfc.cli.calibrate` (``calibrate``); what they share
(precision, loading with overrides, output checks, progress, the ``ERROR:`` convention) is
:mod:`jaxtvfc.cli._common`.

Every command enables float64 before jaxtvfc touches an array (``--float32`` opts out where
offered) and, on CPU, creates one host device per core for the batch engine to shard over
(:mod:`jaxtvfc.resources`; ``JAXTVFC_HOST_DEVICES=1`` opts out). Every input, file or flag, is
checked before any work: a :class:`~jaxtvfc.errors.JaxtvfcError` (a malformed value, a resource
limit, an unusable ``--out``) and a usage error are printed as ``ERROR: <field>: <what is
allowed>`` with exit code 2, never a traceback. Ctrl-C prints one line and exits with 130
(SIGTERM: 143); outputs are written atomically and their manifest last (:mod:`jaxtvfc.io`), so
an interrupted directory never looks complete.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import sys
import threading

from jaxtvfc.cli._common import EXIT_USAGE, report_error

__all__ = ["COMMANDS", "main", "make_parser"]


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
        sys.exit(EXIT_USAGE)


from jaxtvfc.cli.paper import COMMANDS as PAPER_COMMANDS  # noqa: E402  (paper, bench)
from jaxtvfc.cli.run import COMMANDS as RUN_COMMANDS  # noqa: E402  (run)
from jaxtvfc.cli.sensitivity import COMMANDS as SENSITIVITY_COMMANDS  # noqa: E402  (sensitivity, attack-search, gsa, ...)
from jaxtvfc.cli.sweep import COMMANDS as SWEEP_COMMANDS  # noqa: E402  (sweep, table, heatmap, triangle)

from jaxtvfc.cli.report import COMMANDS as REPORT_COMMANDS  # noqa: E402  (plot, report)

COMMANDS = (*RUN_COMMANDS, *PAPER_COMMANDS, *SWEEP_COMMANDS, *SENSITIVITY_COMMANDS, *REPORT_COMMANDS)


def make_parser() -> argparse.ArgumentParser:
    """The top-level parser with every subcommand registered."""
    parser = _Parser(
        prog="jaxtvfc",
        description="Resilient time-varying formation tracking under GPS deception attacks (JAX).",
    )
    parser.add_argument("--version", action="version", version=f"jaxtvfc {_version()}")
    parser.add_argument("--plugin", action="append", default=[], metavar="MODULE",
                        help="import a plug-in module (its detector, attack or control-law kinds; "
                             "docs/extending.md) before the command runs; repeatable")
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
        from jaxtvfc.resources import configure_process

        configure_process()  # one host device per core and the SIMD width, before JAX's backend starts
        from jaxtvfc import extend

        extend.load_entry_points()  # installed packages' plug-ins (group jaxtvfc.plugins)
        extend.load_plugins(getattr(args, "plugin", []), field="--plugin")
        return int(args._run(args) or 0)
    except JaxtvfcError as err:
        return report_error(err)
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
        return report_error("--memory: the process ran out of memory (the estimate of jaxtvfc.resources was too "
                            "low); record fewer steps (--record-every), use fewer seeds, or run on a machine with "
                            "more memory")
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
