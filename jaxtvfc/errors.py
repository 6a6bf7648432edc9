"""Errors raised eagerly (host side, before tracing) for bad scenarios and specs.

Every error names the offending field and, where it is a choice, the allowed values, so that a
user never sees a traceback from deep inside JAX for a malformed scenario.
"""

from __future__ import annotations

__all__ = ["GraphError", "JaxtvfcError", "ScenarioError", "SweepError"]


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


class SweepError(ScenarioError):
    """A sweep spec (or a command-line override) is malformed: ``field`` is its place in the spec
    (``sweep.grid[1].values[3]``) or the override's key."""
