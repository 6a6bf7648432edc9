"""The sweep layer: spec files over attack, gain and topology variants -> tidy tables.

* :mod:`jaxtvfc.sweep.spec`: parse and check a spec, expand it into structure groups of batched
  Params (:func:`load_spec`, :func:`plan`).
"""

from jaxtvfc.sweep.spec import (
    Plan as Plan,
    SweepSpec as SweepSpec,
    load_spec as load_spec,
    parse_override as parse_override,
    plan as plan,
)

__all__ = ["Plan", "SweepSpec", "load_spec", "parse_override", "plan"]
