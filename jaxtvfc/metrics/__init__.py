r"""Performance index and resilience metrics, carried as running summaries in the scan, in groups.

The index (``eq:perf:index``, :func:`performance_index`) of the true tracking errors is scored at
every step; the summaries of a run (:class:`Summary`) come in *metric groups*, one record each in
:data:`GROUPS` (the Summary fields it produces, the groups it needs, its init/step/finalize parts):

========================  =========================================================================
group                     Summary fields (definitions in the group's module)
========================  =========================================================================
``core``                  ``diverged``, ``diverged_time``, ``attack_onset`` (always computed)
``restoration``           ``restoration``, ``time_to_recover``, ``recovered``, ``min_index``
                          (``eq:def:RS``; :mod:`jaxtvfc.metrics._paper`)
``window``                ``modified_restoration``, ``restoration_window``, ``mean_index_window``
                          (``eq:def:RS:exp``; :mod:`jaxtvfc.metrics._paper`)
``detection``             ``detection_delay``, ``detected``, ``false_alarm_rate``
                          (:mod:`jaxtvfc.metrics._paper`)
``growth``                the stability exponents: ``growth_rate`` and its interval, ``growth_detect``,
                          ``growth_points``, ``unstable``, ``peak_error`` (:mod:`jaxtvfc.metrics._growth`)
``family``                the resilience family per attack window: ``time_below``, ``robustness``,
                          ``robustness_mdd``, ``recovery_rate``, ``auc``, ``irm``, ``dip_start``,
                          ``dip_end`` (:mod:`jaxtvfc.metrics._family`)
========================  =========================================================================

A *selection* (:func:`selection`: a sorted tuple of group names, closed over their needs; None =
every group) is static: :func:`init_metrics`, :func:`metrics_step` and :func:`finalize` compute only
the selected groups, carry nothing for the others, and fill their Summary fields with
:data:`BLANK` (NaN, False for flags), so the Summary keeps its shape. :func:`groups_for` is the
selection a list of metric names needs (what a sweep computes for its ``metrics``). A computed
field does not depend on which other groups are computed (tested bit for bit, both engines).

Every time switch (:math:`t \ge t_a`, the fixed window's edges, the segments, the dip's first
sample, the unattacked steps of the false-alarm rate) compares the step time :math:`k\,dt` with its
instant by :func:`jaxtvfc._linalg.reached` (64 ulps of tolerance), as the attack window does: a
switch on the step grid lands on its step in float32 and float64 alike.
"""

from __future__ import annotations

from jaxtvfc.metrics._common import (
    SEGMENT_SORT_MIN_AGENTS,
    Group,
    StepInputs,
    _segment_end_pairs as _segment_end_pairs,  # the two forms the swarm tests compare
    _segment_end_sorted as _segment_end_sorted,
    attack_onset,
    performance_index,
    segment_end,
)
from jaxtvfc.metrics._family import GATED, PER_WINDOW, PER_WINDOW_WORST
from jaxtvfc.metrics._groups import (
    ALL_GROUPS,
    BLANK,
    GROUPS,
    MetricGroupError,
    MetricState,
    Summary,
    computed_fields,
    finalize,
    groups_for,
    init_metrics,
    metrics_step,
    needs_freeze,
    selection,
)
from jaxtvfc.metrics._growth import GROWTH_CEILING_MAX, GROWTH_FIT_DECADES, GROWTH_LEVELS, GROWTH_NAN

__all__ = [
    "ALL_GROUPS",
    "BLANK",
    "GATED",
    "GROUPS",
    "GROWTH_CEILING_MAX",
    "GROWTH_FIT_DECADES",
    "GROWTH_LEVELS",
    "GROWTH_NAN",
    "Group",
    "MetricGroupError",
    "MetricState",
    "PER_WINDOW",
    "PER_WINDOW_WORST",
    "SEGMENT_SORT_MIN_AGENTS",
    "StepInputs",
    "Summary",
    "attack_onset",
    "computed_fields",
    "finalize",
    "groups_for",
    "init_metrics",
    "metrics_step",
    "needs_freeze",
    "performance_index",
    "segment_end",
    "selection",
]
