r"""Performance index and resilience metrics, carried as running summaries in the scan.

Index (``eq:perf:index``), from the *true* tracking errors :math:`\tilde x_i = x_i - h_i`:

.. math:: I = \frac{\vartheta + \sum_i\|\bar e_i\|}{\vartheta + \sum_i\|\bar e_i\| + \alpha\sum_i\|\tilde x_i\|},
          \qquad \bar e_i = \frac1{n_i}\sum_{j\in\mathcal N_i}(\tilde x_i - \tilde x_j).

Resilience (``eq:def:RS``, ``eq:def:RS:exp``). Let :math:`t_a` be the earliest attack onset (the
window start when nothing is attacked) and :math:`I_{ref}` the index of the attack-free twin run
with the same noise (or 1 when the twin is off). A step is *recovered* when
:math:`I \ge I_{ref} - \varepsilon` — robust to the O(dt) bias of a fixed step (NOTES item 11).
The recovery instant :math:`t_r` is the first time after :math:`t_a` from which every step stays
recovered to the end; a run not recovered at its last step is flagged ``recovered = False`` and
integrated to the end. Then

* ``restoration`` :math:`R_s = \int_{t_a}^{t_r}(1 - I)\,dt`, ``time_to_recover`` :math:`t_r - t_a`;
* ``min_index`` :math:`\min_{t\ge t_a} I`;
* ``modified_restoration`` :math:`\bar R_s^{exp} = \int_W (I_{ref} - I)\,dt / \int_W I_{ref}\,dt`
  over the fixed window W (``Params.window``, [15, 40] s in Table I);
* ``restoration_window`` :math:`\int_W (1 - I)\,dt` (smooth in the attack numbers: the target of
  gradient studies);
* per agent ``detection_delay``: steps from the first step inside its attack window to the first
  :math:`D \ge \chi` inside it, times dt (-1 and ``detected = False`` when never detected or not
  attacked);
* ``false_alarm_rate``: alarms over *unattacked* agent-steps: agents never attacked, and attacked
  agents before their onset (after an attack the detector still sees its after-effects, which are
  not false alarms); steps after a divergence are not counted.

Integrals are left Riemann sums with the step dt. A diverged run scores index 0 from its
divergence on.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxtvfc import graph
from jaxtvfc._linalg import safe_norm, small_sum
from jaxtvfc._types import AgentBool, AgentInt, AgentScalar, AgentVector, Array, Bool, Int, Scalar
from jaxtvfc.config import Config, Params

__all__ = [
    "MetricState",
    "Summary",
    "attack_onset",
    "finalize",
    "init_metrics",
    "metrics_step",
    "performance_index",
]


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


class MetricState(NamedTuple):
    """Running summaries carried in the scan (all fixed-shape arrays)."""

    cum_loss: Scalar
    restoration: Scalar
    last_unrecovered: Int[Array, ""]
    min_index: Scalar
    window_index: Scalar
    window_ref: Scalar
    window_loss: Scalar
    first_alarm: AgentInt
    first_active: AgentInt
    false_alarms: Scalar
    clean_steps: Scalar
    diverged_step: Int[Array, ""]


class Summary(NamedTuple):
    """Per-scenario result of a run (see the module docstring for definitions)."""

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


def init_metrics(cfg: Config, params: Params) -> MetricState:
    """Empty running summaries."""
    dt = params.kappa_f.dtype
    z = jnp.zeros((), dt)
    return MetricState(
        cum_loss=z,
        restoration=z,
        last_unrecovered=jnp.asarray(-1, jnp.int32),
        min_index=jnp.ones((), dt),
        window_index=z,
        window_ref=z,
        window_loss=z,
        first_alarm=jnp.full((cfg.n_agents,), -1, jnp.int32),
        first_active=jnp.full((cfg.n_agents,), -1, jnp.int32),
        false_alarms=z,
        clean_steps=z,
        diverged_step=jnp.asarray(-1, jnp.int32),
    )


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
) -> MetricState:
    """Fold step k (time ``k dt``) into the running summaries.

    Args:
        index: this step's index (already 0 if diverged).
        index_ref: attack-free twin's index (1 without a twin).
        alarm: the detector's alarm per agent (``DetectorOut.alarm``; the KL test: ``D >= chi``).
        active: attack indicator per agent.
        diverged: the run's diverged flag at this step.
    """
    dtype = index.dtype
    t = k.astype(dtype) * cfg.dt
    dt = jnp.asarray(cfg.dt, dtype)
    after = t >= attack_onset(params)
    loss = 1.0 - index
    cum = m.cum_loss + jnp.where(after, loss * dt, 0.0)
    unrec = after & (index < index_ref - params.recover_eps)
    restoration = jnp.where(unrec, cum, m.restoration)
    last = jnp.where(unrec, k, m.last_unrecovered)
    min_index = jnp.where(after, jnp.minimum(m.min_index, index), m.min_index)
    in_w = ((t >= params.window[0]) & (t < params.window[1])).astype(dtype) * dt
    first = jnp.where((m.first_alarm < 0) & alarm & (active > 0), k, m.first_alarm)
    first_active = jnp.where((m.first_active < 0) & (active > 0), k, m.first_active)
    clean = (((params.attack_on <= 0) | (t < params.attack_t_start)) & ~diverged).astype(dtype)
    return MetricState(
        cum_loss=cum,
        restoration=restoration,
        last_unrecovered=last,
        min_index=min_index,
        window_index=m.window_index + in_w * index,
        window_ref=m.window_ref + in_w * index_ref,
        window_loss=m.window_loss + in_w * loss,
        first_alarm=first,
        first_active=first_active,
        false_alarms=m.false_alarms + jnp.sum(clean * alarm.astype(dtype)),
        clean_steps=m.clean_steps + jnp.sum(clean),
        diverged_step=jnp.where(diverged & (m.diverged_step < 0), k, m.diverged_step),
    )


def finalize(cfg: Config, params: Params, m: MetricState, n_steps: int) -> Summary:
    """Turn running summaries into a :class:`Summary` (no NaN or inf by construction)."""
    dtype = m.cum_loss.dtype
    dt = jnp.asarray(cfg.dt, dtype)
    t_a = attack_onset(params)
    recovered = m.last_unrecovered < n_steps - 1
    t_last = (m.last_unrecovered.astype(dtype) + 1.0) * dt
    t_r = jnp.where(m.last_unrecovered >= 0, t_last, t_a)
    w_len = params.window[1] - params.window[0]
    ref_safe = jnp.where(m.window_ref > 0, m.window_ref, 1.0)
    detected = m.first_alarm >= 0
    # Counted in steps from the first step inside the window (exact 0 for an immediate alarm).
    delay = jnp.where(detected, (m.first_alarm - m.first_active).astype(dtype) * dt, -1.0)
    diverged = m.diverged_step >= 0
    return Summary(
        restoration=m.restoration,
        time_to_recover=jnp.maximum(t_r - t_a, 0.0),
        recovered=recovered,
        min_index=m.min_index,
        modified_restoration=jnp.where(
            m.window_ref > 0, (m.window_ref - m.window_index) / ref_safe, 0.0
        ),
        restoration_window=m.window_loss,
        mean_index_window=m.window_index / jnp.where(w_len > 0, w_len, 1.0),
        detection_delay=delay,
        detected=detected,
        false_alarm_rate=m.false_alarms / jnp.maximum(m.clean_steps, 1.0),
        diverged=diverged,
        diverged_time=jnp.where(diverged, m.diverged_step.astype(dtype) * dt, -1.0),
        attack_onset=t_a,
    )
