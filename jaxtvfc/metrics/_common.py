r"""What every metric group shares: the performance index, the attack onset, the attack windows'
segments, one step's inputs (:class:`StepInputs`) and the record of a group (:class:`Group`).

Index (``eq:perf:index``), from the *true* tracking errors :math:`\tilde x_i = x_i - h_i`:

.. math:: I = \frac{\vartheta + \sum_i\|\bar e_i\|}{\vartheta + \sum_i\|\bar e_i\| + \alpha\sum_i\|\tilde x_i\|},
          \qquad \bar e_i = \frac1{n_i}\sum_{j\in\mathcal N_i}(\tilde x_i - \tilde x_j).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax.numpy as jnp

import jaxtvfc.graph as graph
from jaxtvfc._linalg import reached, safe_norm, small_sum
from jaxtvfc._types import AgentBool, AgentScalar, AgentVector, Array, Bool, Int, Scalar
from jaxtvfc.config import Config, Params

__all__ = ["Group", "SEGMENT_SORT_MIN_AGENTS", "StepInputs", "attack_onset", "performance_index", "segment_end",
           "step_inputs"]


def performance_index(cfg: Config, params: Params, x_tilde: AgentVector) -> Scalar:
    r"""``eq:perf:index`` of one configuration of tracking errors ``(N, n)``.

    Unit weights, averaged over the *present* neighbours (edge weight > 0); an agent with none
    (refused host-side) scores :math:`\bar e_i = 0` (its sum is exactly 0 and is divided by 1: no NaN,
    no NaN gradient).
    """
    deg = graph.present_degrees(cfg, params.edge_weights).astype(x_tilde.dtype)
    rel = graph.displacement(cfg, x_tilde, params.edge_weights)  # x~_j - x~_i, 0 if padded or absent
    # With no present neighbour the sum is exactly 0, so 0 / 1 = 0: one select, on (N,) only.
    e_bar = -small_sum(rel, 1) / jnp.where(deg > 0, deg, 1.0)[:, None]
    local = jnp.sum(safe_norm(e_bar))
    glob = jnp.sum(safe_norm(x_tilde))
    num = params.vartheta + local
    return num / (num + params.alpha * glob)


def attack_onset(params: Params) -> Scalar:
    """:math:`t_a`: earliest onset among attacked agents, the window start if none."""
    big = jnp.asarray(jnp.finfo(params.attack_t_start.dtype).max, params.attack_t_start.dtype)
    t = jnp.min(jnp.where(params.attack_on > 0, params.attack_t_start, big))
    return jnp.where(jnp.any(params.attack_on > 0), t, params.window[0])


SEGMENT_SORT_MIN_AGENTS = 64
"""From this many agents on, :func:`segment_end` sorts the onsets (O(N log N) per step) instead of
comparing every pair (an ``(N, N)`` temporary per step: 800 MB and 1e8 comparisons at N = 10,000)."""


def _segment_end_pairs(ts, on, big) -> AgentScalar:
    later = on[None, :] & (ts[None, :] > ts[:, None])
    return jnp.min(jnp.where(later, ts[None, :], big), axis=1)


def _segment_end_sorted(ts, on, big) -> AgentScalar:
    # The attacked onsets ascending (the others at ``big``); the first one strictly later than
    # each agent's own onset is the pairwise minimum above, the same number.
    srt = jnp.sort(jnp.where(on, ts, big))
    i = jnp.searchsorted(srt, ts, side="right")
    n = ts.shape[0]
    # (at most ``big``, as the pairwise minimum is: it always meets the agent's own ``big``)
    return jnp.where(i < n, jnp.minimum(srt[jnp.minimum(i, n - 1)], big), big)


def segment_end(params: Params) -> AgentScalar:
    """End of each attack window's segment: the next later onset of another attacked agent
    (the largest float when none; agents not attacked get it too).

    Pairwise for up to :data:`SEGMENT_SORT_MIN_AGENTS` agents (the scalarized engine evaluates it
    as elementwise operations), by a sort above (the same numbers; it is used only in comparisons,
    so no gradient flows through it either way)."""
    dtype = params.attack_t_start.dtype
    big = jnp.asarray(jnp.finfo(dtype).max, dtype)
    ts, on = params.attack_t_start, params.attack_on > 0
    if ts.shape[0] < SEGMENT_SORT_MIN_AGENTS:
        return _segment_end_pairs(ts, on, big)
    return _segment_end_sorted(ts, on, big)


class StepInputs(NamedTuple):
    """What one step hands every metric group (:func:`step_inputs`).

    Attributes:
        k: the step; ``t`` its time ``k dt`` and ``dt`` the step, in the index's dtype.
        index: this step's index (already 0 if diverged); ``index_ref`` the attack-free twin's
            (1 without a twin).
        alarm: the detector's alarm per agent (``DetectorOut.alarm``; the KL test: ``D >= chi``).
        active: attack indicator per agent.
        diverged: the run's diverged flag at this step.
        x_tilde: the true tracking errors :math:`x_i - h_i` at :math:`t_k` (the index's input).
        after: :math:`t_k \\ge t_a` (:func:`attack_onset`, by :func:`jaxtvfc._linalg.reached`).
    """

    k: Int[Array, ""]
    t: Scalar
    dt: Scalar
    index: Scalar
    index_ref: Scalar
    alarm: AgentBool
    active: AgentScalar
    diverged: Bool[Array, ""]
    x_tilde: AgentVector
    after: Bool[Array, ""]


def step_inputs(cfg: Config, params: Params, k, index, index_ref, alarm, active, diverged, x_tilde) -> StepInputs:
    """The shared inputs of step k (time ``k dt`` in the index's dtype)."""
    dtype = index.dtype
    t = k.astype(dtype) * cfg.dt
    return StepInputs(k, t, jnp.asarray(cfg.dt, dtype), index, index_ref, alarm, active, diverged, x_tilde,
                      reached(t, attack_onset(params)))


class Group(NamedTuple):
    """One metric group: the :class:`~jaxtvfc.metrics.Summary` fields it produces and how.

    Attributes:
        name: the group's name (a member of a metric-group selection).
        fields: the Summary fields it produces.
        needs: the groups computed whenever it is (a selection is closed over them).
        init: ``(cfg, params) -> state``, its running summaries (a NamedTuple of fixed-shape arrays).
        step: ``(cfg, params, state, StepInputs) -> state``, one step folded in.
        finalize: ``(cfg, params, state, n_steps) -> {field: value}`` for every name in ``fields``.
        doc: one line on what it measures.
        reads_state: whether its step reads what the closed loop computes after a divergence
            without selecting it away by the diverged flag (the detector's alarm, the tracking
            errors). A summary kernel whose groups all answer False does not freeze the closed
            loop at its last finite state (:func:`jaxtvfc.metrics.needs_freeze`): every index
            they read is already 0 once diverged, so their fields are the same bits either way.
            True (the default) keeps the freeze: the safe answer for a group one registers.
    """

    name: str
    fields: tuple
    needs: tuple
    init: Callable[..., Any]
    step: Callable[..., Any]
    finalize: Callable[..., dict]
    doc: str
    reads_state: bool = True
