"""Figure and report commands (registered in :mod:`jaxtvfc.cli`, STYLE G35), and the figure flags
the sweep commands share.

* ``jaxtvfc plot line RUN_DIR --x KEY --metric NAME [--hue KEY] [--where KEY=VALUE ...]``: a metric
  against one swept key, the mean over draws with its t confidence band, one line per value of
  ``--hue`` (:func:`jaxtvfc.views.lines.line_run`);
* ``jaxtvfc report RUN_DIR [--out FILE]``: one self-contained static ``report.html``
  (:func:`jaxtvfc.views.report.write_report`).

:func:`add_where`, :func:`add_style` and :func:`add_figsize` are the flags every figure command
takes (``table``, ``heatmap``, ``triangle`` of :mod:`jaxtvfc.cli.sweep` too); :func:`use_style`
applies ``--style`` (:mod:`jaxtvfc.views.style`). The views layer is imported when a command runs
(the CLI starts fast).
"""

from __future__ import annotations

__all__ = ["COMMANDS", "PlotCommand", "ReportCommand", "add_figsize", "add_style", "add_where", "use_style"]


def add_where(p) -> None:
    """Add ``--where KEY=VALUE`` (repeatable; also ``!=``, ``<``, ``<=``, ``>``, ``>=``)."""
    p.add_argument("--where", action="append", default=None, metavar="KEY=VALUE",
                   help="keep only rows with KEY=VALUE (repeatable, all apply; also KEY!=V, KEY<V, KEY<=V, KEY>V, "
                        "KEY>=V; values are TOML or bare text, numbers match to 1e-6)")


def add_style(p) -> None:
    """Add ``--style NAME|FILE`` (default the shipped ``paper`` style)."""
    p.add_argument("--style", default=None, metavar="NAME|FILE",
                   help="matplotlib style: the shipped 'paper' (default), a matplotlib style name or a .mplstyle file")


def add_figsize(p) -> None:
    """Add ``--figsize W,H`` (inches)."""
    p.add_argument("--figsize", default=None, metavar="W,H", help="figure size in inches (e.g. 7.2,3)")


def use_style(args) -> None:
    """Apply ``args.style`` to every figure drawn after this call (checked first: ``ERROR: --style``)."""
    from jaxtvfc.views.style import set_style

    set_style(getattr(args, "style", None))


class PlotCommand:
    """Draw a figure of a sweep: ``plot line`` = a metric against one key, mean and t confidence band over draws."""

    name = "plot"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(PlotCommand.name, help=PlotCommand.__doc__, description=PlotCommand.__doc__)
        kinds = p.add_subparsers(dest="kind", metavar="KIND")
        kinds.required = True
        q = kinds.add_parser("line", help="a metric against --x, one line per --hue value (mean, t band over draws)",
                             description="A metric of a sweep against one key: per draw the mean over the "
                                         "cell's variants, then the mean over draws and its t confidence band.")
        q.add_argument("out", metavar="RUN_DIR", help="a sweep's run directory")
        q.add_argument("--x", required=True, help="swept key on the x axis")
        q.add_argument("--metric", required=True, help="metric column (booleans: fraction of runs)")
        q.add_argument("--hue", default=None, help="one line per value of this key")
        q.add_argument("--level", type=float, default=0.95, help="confidence level of the band (default 0.95)")
        add_where(q)
        add_figsize(q)
        add_style(q)
        q.add_argument("--out", dest="path", default=None,
                       help="figure path, .png/.pdf or a stem (default RUN_DIR/figures/line_...)")
        return p

    @staticmethod
    def run(args) -> int:
        use_style(args)
        from jaxtvfc.views import figure as sp
        from jaxtvfc.views.lines import line_run

        if not 0 < args.level < 1:
            from jaxtvfc.errors import SweepError

            raise SweepError("--level", f"must be in (0, 1), got {args.level}")
        fig, paths = line_run(args.out, x=args.x, metric=args.metric, hue=args.hue, where=args.where,
                              level=args.level, path=args.path, figsize=sp.parse_figsize(args.figsize))
        sp.close(fig)
        print("wrote " + ", ".join(str(p) for p in paths))
        return 0


class ReportCommand:
    """Write one self-contained static report.html of a run directory: spec, provenance, sortable summary, figures, data links."""

    name = "report"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(ReportCommand.name, help=ReportCommand.__doc__, description=ReportCommand.__doc__)
        p.add_argument("out", metavar="RUN_DIR", help="a run directory of jaxtvfc sweep, sensitivity, paper or run")
        p.add_argument("--out", dest="path", default=None, help="the page (default RUN_DIR/report.html)")
        return p

    @staticmethod
    def run(args) -> int:
        from jaxtvfc.views.report import write_report

        path = write_report(args.out, args.path)
        print(f"wrote {path}")
        return 0


COMMANDS = (PlotCommand, ReportCommand)
