"""Errors raised eagerly (host side, before tracing) for bad scenarios and specs.

Every error names the offending field and, where it is a choice, the allowed values, so that a
user never sees a traceback from deep inside JAX for a malformed scenario.
"""

from __future__ import annotations

__all__ = ["GraphError", "JaxtvfcError", "ResourceError", "ScenarioError", "SweepError", "did_you_mean"]


class JaxtvfcError(Exception):
    """Base class of every error jaxtvfc raises on purpose (the CLI maps it to exit code 2)."""


class ScenarioError(JaxtvfcError, ValueError):
    """A scenario field is missing, malformed or out of range.

    Args:
        field: dotted name of the offending field (e.g. ``"attack.agent1.t_end"``).
        message: what is wrong and what is allowed.
    """

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


class GraphError(ScenarioError):
    """The sensing graph is malformed or disconnected."""


class ResourceError(ScenarioError):
    """A run would exceed a resource limit (steps, sizes, memory); ``field`` is the setting to change."""


class SweepError(ScenarioError):
    """A sweep spec (or a command-line override) is malformed: ``field`` is its place in the spec
    (``sweep.grid[1].values[3]``) or the override's key."""


def did_you_mean(word: object, choices, prefix: str = "") -> str:
    """``" (did you mean 'gains.kappa_g'?)"`` for the closest of ``choices`` to ``word`` (standard
    library ``difflib``, cutoff 0.6; shown with ``prefix``), else ``""``: appended to an "unknown
    key" message."""
    import difflib

    if not isinstance(word, str):
        return ""
    close = difflib.get_close_matches(word, [str(c) for c in choices], n=1, cutoff=0.6)
    return f" (did you mean {prefix + close[0]!r}?)" if close else ""
