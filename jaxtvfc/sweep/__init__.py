"""The sweep layer: spec files over attack, gain and topology variants -> tidy tables.

* :mod:`jaxtvfc.sweep.spec`: parse and check a spec, expand it into structure groups of batched
  Params (:func:`load_spec`, :func:`plan`).
* :mod:`jaxtvfc.sweep.run`: run or resume a sweep in chunks (:func:`run_sweep`, :func:`dry_run`),
  locally, over local devices or on a Dask cluster.
* :mod:`jaxtvfc.sweep.session`: the one resumable-run session (manifest, resume rule, interrupt
  rule, sessions, the worker-thread runner) of ``sweep``, the sensitivity sweep and ``paper``.
* :mod:`jaxtvfc.sweep.store`: the run directory (spec, resolved spec, manifest, chunk files,
  ``table.parquet``).

Derivatives at every row of a sweep (the sweep form of ``jaxtvfc sensitivity``) live above this
layer, in :mod:`jaxtvfc.sensitivity.sweep_form`; the commands in :mod:`jaxtvfc.cli.sweep`.

Aggregates and figures of a finished sweep: :mod:`jaxtvfc.views.table` and the figures of
:mod:`jaxtvfc.views` (``heatmap``, ``lines``, ``triangle``).
"""

from jaxtvfc.sweep.run import dry_run as dry_run, run_sweep as run_sweep
from jaxtvfc.sweep.spec import (
    Plan as Plan,
    SweepSpec as SweepSpec,
    load_spec as load_spec,
    parse_override as parse_override,
    plan as plan,
)

__all__ = ["Plan", "SweepSpec", "dry_run", "load_spec", "parse_override", "plan", "run_sweep"]
