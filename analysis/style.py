"""The one matplotlib style of every jaxtvfc figure (host side).

The shipped style ``paper`` is package data (``jaxtvfc/styles/paper.mplstyle``): paper-sized fonts
(7-8 pt), thin lines, a light grid and the Okabe-Ito colour-blind-safe colour cycle, sized for a
two-column paper (7.2 in full width). Every figure function of :mod:`jaxtvfc.analysis` is drawn
under :func:`context` (the :func:`styled` decorator), so a figure looks the same from the CLI, the
paper run, the studies and a notebook. ``--style NAME|FILE`` (or :func:`set_style`) picks another:
a shipped name, one of matplotlib's (``matplotlib.style.available``) or a ``.mplstyle`` file.

Colours that carry meaning across figures (one per agent, one per resilience mode) come from
:data:`PALETTE`, the same cycle, so the style's cycle and the named colours agree.
"""

from __future__ import annotations

import contextlib
import functools
from pathlib import Path
from collections.abc import Callable, Iterator
from typing import Optional, TypeVar

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

__all__ = ["PALETTE", "STYLE_DIR", "agent_color", "available", "context", "current", "resolve", "set_style",
           "styled"]

import jaxtvfc  # noqa: E402

STYLE_DIR = Path(jaxtvfc.__file__).resolve().parent / "styles"
"""Where the shipped styles live (``jaxtvfc/styles``, package data)."""

PALETTE = ("#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#F0E442", "#000000")
"""Okabe-Ito (colour-blind safe), the order of ``paper.mplstyle``'s cycle."""

_state = {"style": "paper"}
F = TypeVar("F", bound=Callable)


def agent_color(i: int) -> str:
    """The colour of agent ``i`` (0-based) in every figure."""
    return PALETTE[i % len(PALETTE)]


def available() -> list[str]:
    """The shipped style names (``paper``, ...)."""
    return sorted(p.stem for p in STYLE_DIR.glob("*.mplstyle"))


def resolve(style: Optional[str] = None) -> str:
    """A style name or file as a path or name matplotlib accepts.

    Raises:
        ScenarioError: (field ``--style``) neither a shipped style, a matplotlib style nor a file.
    """
    from jaxtvfc.errors import ScenarioError

    style = _state["style"] if style is None else str(style)
    shipped = STYLE_DIR / f"{style}.mplstyle"
    if shipped.is_file():
        return str(shipped)
    if style in plt.style.available or style == "default":
        return style
    if Path(style).is_file():
        return str(Path(style))
    raise ScenarioError("--style", f"unknown style {style!r}: one of the shipped styles {', '.join(available())}, "
                        "a matplotlib style (matplotlib.style.available) or a .mplstyle file")


def set_style(style: Optional[str]) -> None:
    """Draw every later figure with ``style`` (``None``: the shipped ``paper``); checked at once."""
    style = style or "paper"
    resolve(style)
    _state["style"] = style


def current() -> str:
    """The style figures are drawn with now."""
    return _state["style"]


@contextlib.contextmanager
def context(style: Optional[str] = None) -> Iterator[None]:
    """Draw inside with ``style`` (default :func:`current`); rcParams restored on the way out."""
    with plt.style.context(resolve(style), after_reset=True):
        yield


def styled(fn: F) -> F:
    """Decorate a figure function so that it draws under :func:`context`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with context():
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
