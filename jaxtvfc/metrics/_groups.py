"""The metric groups as one table, the static selection of groups, and the three functions the
closed loop calls (:func:`init_metrics`, :func:`metrics_step`, :func:`finalize`)."""

from __future__ import annotations

import typing
from collections.abc import Iterable
from typing import NamedTuple, Optional, Union

import jax.numpy as jnp

from jaxtvfc._types import AgentBool, AgentScalar, AgentVector, Array, Bool, Int, Scalar
from jaxtvfc.config import Config, Params
from jaxtvfc.errors import JaxtvfcError, did_you_mean
from jaxtvfc.metrics._common import Group, step_inputs
from jaxtvfc.metrics._family import FAMILY, FamilyState
from jaxtvfc.metrics._growth import GROWTH, GrowthState
from jaxtvfc.metrics._paper import (
    CORE, DETECTION, RESTORATION, WINDOW, CoreState, DetectionState, RestorationState, WindowState,
)

__all__ = ["ALL_GROUPS", "BLANK", "GROUPS", "MetricGroupError", "MetricState", "Summary", "computed_fields", "finalize",
           "groups_for", "init_metrics", "metrics_step", "needs_freeze", "selection"]


class MetricGroupError(JaxtvfcError, ValueError):
    """An unknown metric group or metric name (the message names the allowed values)."""


class MetricState(NamedTuple):
    """Running summaries carried in the scan: one state per metric group, ``None`` for a group
    not computed (an empty subtree: nothing carried)."""

    core: Optional[CoreState]
    restoration: Optional[RestorationState]
    window: Optional[WindowState]
    detection: Optional[DetectionState]
    growth: Optional[GrowthState]
    family: Optional[FamilyState]


class Summary(NamedTuple):
    """Per-scenario result of a run (definitions: :mod:`jaxtvfc.metrics` and its group modules).

    The fields of a group not computed hold NaN (floats) or False (flags): :data:`BLANK`."""

    restoration: Scalar
    time_to_recover: Scalar
    recovered: Bool[Array, ""]
    min_index: Scalar
    modified_restoration: Scalar
    restoration_window: Scalar
    mean_index_window: Scalar
    detection_delay: AgentScalar
    detected: AgentBool
    false_alarm_rate: Scalar
    diverged: Bool[Array, ""]
    diverged_time: Scalar
    attack_onset: Scalar
    growth_rate: Scalar
    growth_rate_se: Scalar
    growth_rate_lo: Scalar
    growth_detect: Scalar
    growth_points: Scalar
    unstable: Bool[Array, ""]
    peak_error: Scalar
    time_below: AgentScalar
    robustness: AgentScalar
    robustness_mdd: AgentScalar
    recovery_rate: AgentScalar
    auc: AgentScalar
    irm: AgentScalar
    dip_start: AgentScalar
    dip_end: AgentScalar


GROUPS: dict[str, Group] = {g.name: g for g in (CORE, RESTORATION, WINDOW, DETECTION, GROWTH, FAMILY)}
"""The metric groups by name, one record each (:class:`~jaxtvfc.metrics.Group`: the Summary fields it
produces, the groups it needs, its init/step/finalize parts), in :class:`MetricState`'s order."""
assert tuple(GROUPS) == MetricState._fields
assert sorted(f for g in GROUPS.values() for f in g.fields) == sorted(Summary._fields)

ALL_GROUPS = tuple(sorted(GROUPS))
"""The selection of every group (what ``None`` stands for)."""

_GROUP_OF = {f: g.name for g in GROUPS.values() for f in g.fields}
_HINTS = typing.get_type_hints(Summary)
BLANK = {f: (False if "bool" in _HINTS[f].dtypes else float("nan")) for f in Summary._fields}
"""The value a Summary field holds where its group is not computed: NaN for numbers, False for the
flags (``recovered``, ``detected``, ``diverged``, ``unstable``), in the field's shape and dtype."""


def selection(groups: Union[None, str, Iterable[str]] = None) -> tuple:
    """The static selection of metric groups: a sorted tuple of names, closed over the groups they
    need (``core`` always); ``None`` is every group (:data:`ALL_GROUPS`). Hashable: one compiled
    kernel per selection.

    Raises:
        MetricGroupError: a name that is not a group (naming the groups), or a bare string.
    """
    if groups is None:
        return ALL_GROUPS
    if isinstance(groups, str):
        raise MetricGroupError(f"metric_groups: a sequence of group names (one of {', '.join(ALL_GROUPS)}) or None, "
                               f"got the string {groups!r}")
    todo, out = list(groups), set()
    while todo:
        name = todo.pop()
        if name not in GROUPS:
            raise MetricGroupError(f"metric_groups: unknown group {name!r}{did_you_mean(name, ALL_GROUPS)}; "
                                   f"one of {', '.join(ALL_GROUPS)}")
        if name not in out:
            out.add(name)
            todo.extend(GROUPS[name].needs)
    out.add("core")
    return tuple(sorted(out))


def needs_freeze(groups: Union[None, str, Iterable[str]] = None) -> bool:
    """Whether a summary kernel computing the selection ``groups`` (:func:`selection`; None =
    every group) must freeze the closed loop at its last finite state once it diverges: True when
    any selected group reads the state after a divergence (:attr:`~jaxtvfc.metrics.Group.reads_state`).

    With False the kernel lets a diverged closed loop run on (``_simulate._system_step``'s
    ``freeze``): nothing the groups read depends on it, because the index is 0 from the step the
    run diverged on whatever the state is, and the diverged flag stays set. The saving is the
    freeze's select on every leaf of the state, one pass over the state per step that XLA cannot
    fuse with the step (its predicate needs the whole step's finiteness check): 1.27x the rate of
    the headline kernel in float64, 1.10x in float32, paired medians over alternating runs
    (``docs/bench.md``, "Round 4, fourth pass").
    """
    return any(GROUPS[n].reads_state for n in selection(groups))


def groups_for(columns: Iterable[str], ignore: Iterable[str] = ()) -> tuple:
    """The selection a list of metric names needs: the group of each :class:`Summary` field named,
    their dependencies included (:func:`selection`).

    Args:
        columns: metric names (Summary fields).
        ignore: names that need no group (a sweep's host-side columns, e.g. the exact stability
            reference's :data:`jaxtvfc.stability.SWEEP_COLUMNS`).

    Raises:
        MetricGroupError: a name that is neither a Summary field nor in ``ignore``.
    """
    skip = tuple(ignore)
    names = []
    for c in columns:
        if c in skip:
            continue
        if c not in _GROUP_OF:
            known = tuple(Summary._fields) + skip
            raise MetricGroupError(f"metrics: unknown metric {c!r}{did_you_mean(c, known)}; one of {', '.join(known)}")
        names.append(_GROUP_OF[c])
    return selection(names)


def computed_fields(groups: Union[None, Iterable[str]] = None) -> tuple:
    """The Summary fields a selection computes, in :class:`Summary`'s order."""
    sel = selection(groups)
    return tuple(f for f in Summary._fields if _GROUP_OF[f] in sel)


def _states(m: MetricState, sel: tuple, where: str) -> dict:
    """The states of the selected groups (a selected group missing from ``m`` is refused)."""
    out = {}
    for name in sel:
        st = getattr(m, name)
        if st is None:
            raise MetricGroupError(f"metric_groups: {where} computes group {name!r} but the state does not carry "
                                   "it; build the state with init_metrics(..., groups) of the same selection")
        out[name] = st
    return out


def init_metrics(cfg: Config, params: Params, groups: Optional[Iterable[str]] = None) -> MetricState:
    """Empty running summaries of the selected groups (:func:`selection`; None = every group)."""
    sel = selection(groups)
    return MetricState(**{n: (g.init(cfg, params) if n in sel else None) for n, g in GROUPS.items()})


def metrics_step(
    cfg: Config,
    params: Params,
    m: MetricState,
    k: Int[Array, ""],
    index: Scalar,
    index_ref: Scalar,
    alarm: AgentBool,
    active: AgentScalar,
    diverged: Bool[Array, ""],
    x_tilde: AgentVector,
    groups: Optional[Iterable[str]] = None,
) -> MetricState:
    """Fold step k (time ``k dt``) into the running summaries of the selected groups (None = every
    group); the other groups' states pass through.

    Args:
        index: this step's index (already 0 if diverged).
        index_ref: attack-free twin's index (1 without a twin).
        alarm: the detector's alarm per agent (``DetectorOut.alarm``; the KL test: ``D >= chi``).
        active: attack indicator per agent.
        diverged: the run's diverged flag at this step.
        x_tilde: the true tracking errors :math:`x_i - h_i` at :math:`t_k` (the index's input).
        groups: the metric-group selection (:func:`selection`), the one ``m`` was built with.
    """
    sel = selection(groups)
    s = step_inputs(cfg, params, k, index, index_ref, alarm, active, diverged, x_tilde)
    states = _states(m, sel, "metrics_step")
    return m._replace(**{n: GROUPS[n].step(cfg, params, st, s) for n, st in states.items()})


def finalize(cfg: Config, params: Params, m: MetricState, n_steps: int,
             groups: Optional[Iterable[str]] = None) -> Summary:
    """Turn running summaries into a :class:`Summary` (no inf by construction; NaN only in the
    growth fields where nothing was fitted, in the gated ``irm`` and ``recovery_rate`` of a dip
    below ``metrics.dip_min_depth``, and in the fields of groups not selected, :data:`BLANK`)."""
    sel = selection(groups)
    dtype = params.kappa_f.dtype
    out = {}
    for name, st in _states(m, sel, "finalize").items():
        out.update(GROUPS[name].finalize(cfg, params, st, n_steps))
    for f in Summary._fields:
        if f not in out:
            shape = (cfg.n_agents,) if _HINTS[f].dim_str.strip() == "n_agents" else ()
            out[f] = jnp.full(shape, BLANK[f], bool if BLANK[f] is False else dtype)
    return Summary(**out)
