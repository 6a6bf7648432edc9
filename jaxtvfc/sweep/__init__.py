"""The sweep layer: spec files over attack, gain and topology variants -> tidy tables.

* :mod:`jaxtvfc.sweep.keys`: the dotted-key grammar (``attack[0].bias``) and the one reading of a
  typed value (TOML, else bare text), for specs, overrides and filters.
* :mod:`jaxtvfc.sweep.spec`: the spec's keys as a declaration table, parsed and checked into a
  :class:`SweepSpec` (:func:`load_spec`).
* :mod:`jaxtvfc.sweep.variants`: each variant's scenario document, the check of every axis point,
  the size refusals from the counts.
* :mod:`jaxtvfc.sweep.planner`: structure groups of batched Params (:func:`plan`), in one
  vectorized path equal to building every variant.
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

from jaxtvfc.sweep.keys import parse_key as parse_key, parse_override as parse_override, parse_value as parse_value
from jaxtvfc.sweep.keys import set_key as set_key
from jaxtvfc.sweep.spec import (
    DEFAULT_METRICS as DEFAULT_METRICS,
    METRICS as METRICS,
    SweepSpec as SweepSpec,
    load_spec as load_spec,
    parse_spec as parse_spec,
)
from jaxtvfc.sweep.variants import check_counts as check_counts, table_bytes as table_bytes
from jaxtvfc.sweep.variants import point_indices as point_indices, variant_document as variant_document
from jaxtvfc.sweep.planner import Group as Group, Plan as Plan, plan as plan
from jaxtvfc.sweep.run import dry_run as dry_run, run_sweep as run_sweep

__all__ = ["DEFAULT_METRICS", "Group", "METRICS", "Plan", "SweepSpec", "check_counts", "dry_run", "load_spec", "parse_key",
           "parse_override", "parse_spec", "parse_value", "plan", "point_indices", "run_sweep", "set_key", "table_bytes",
           "variant_document"]
