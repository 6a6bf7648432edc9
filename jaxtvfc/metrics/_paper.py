r"""The paper's metric groups: the run's status, restoration, the fixed-window measures, detection.

Let :math:`t_a` be the earliest attack onset (the window start when nothing is attacked) and
:math:`I_{ref}` the index of the attack-free twin run with the same noise (or 1 when the twin is
off). A step is *recovered* when :math:`I \ge I_{ref} - \varepsilon` — robust to the O(dt) bias of a
fixed step (NOTES item 11). The recovery instant :math:`t_r` is the first time after :math:`t_a` from
which every step stays recovered to the end; a run not recovered at its last step is flagged
``recovered = False`` and integrated to the end. Integrals are left Riemann sums with the step dt;
a diverged run scores index 0 from its divergence on.

* ``core``: ``diverged``, ``diverged_time`` (the first step flagged, times dt; -1 when none) and
  ``attack_onset`` :math:`t_a`;
* ``restoration`` (``eq:def:RS``): :math:`R_s = \int_{t_a}^{t_r}(1 - I)\,dt`, ``time_to_recover``
  :math:`t_r - t_a`, ``recovered``, ``min_index`` :math:`\min_{t\ge t_a} I`;
* ``window`` (``eq:def:RS:exp``): ``modified_restoration`` :math:`\bar R_s^{exp} = \int_W (I_{ref} -
  I)\,dt / \int_W I_{ref}\,dt` over the fixed window W (``Params.window``, [15, 40] s in Table I),
  ``restoration_window`` :math:`\int_W (1 - I)\,dt` (smooth in the attack numbers: the target of
  gradient studies), ``mean_index_window`` :math:`\int_W I\,dt / |W|`;
* ``detection``: per agent ``detection_delay``, steps from the first step inside its attack window
  to the first :math:`D \ge \chi` inside it, times dt (-1 and ``detected = False`` when never
  detected or not attacked); ``false_alarm_rate``, alarms over *unattacked* agent-steps: agents
  never attacked, and attacked agents before their onset (after an attack the detector still sees
  its after-effects, which are not false alarms); steps after a divergence are not counted.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxtvfc._linalg import reached
from jaxtvfc._types import AgentInt, Array, Int, Scalar
from jaxtvfc.config import Config, Params
from jaxtvfc.metrics._common import Group, StepInputs, attack_onset

__all__ = ["CORE", "DETECTION", "RESTORATION", "WINDOW"]


class CoreState(NamedTuple):
    diverged_step: Int[Array, ""]


def _core_init(cfg: Config, params: Params) -> CoreState:
    return CoreState(diverged_step=jnp.asarray(-1, jnp.int32))


def _core_step(cfg: Config, params: Params, m: CoreState, s: StepInputs) -> CoreState:
    return CoreState(diverged_step=jnp.where(s.diverged & (m.diverged_step < 0), s.k, m.diverged_step))


def _core_finalize(cfg: Config, params: Params, m: CoreState, n_steps: int) -> dict:
    dtype = params.kappa_f.dtype
    dt = jnp.asarray(cfg.dt, dtype)
    diverged = m.diverged_step >= 0
    return dict(diverged=diverged, diverged_time=jnp.where(diverged, m.diverged_step.astype(dtype) * dt, -1.0),
                attack_onset=attack_onset(params))


CORE = Group("core", ("diverged", "diverged_time", "attack_onset"), (), _core_init, _core_step, _core_finalize,
             "the run's status: divergence and the attack onset", reads_state=False)


class RestorationState(NamedTuple):
    cum_loss: Scalar
    restoration: Scalar
    last_unrecovered: Int[Array, ""]
    min_index: Scalar


def _restoration_init(cfg: Config, params: Params) -> RestorationState:
    z = jnp.zeros((), params.kappa_f.dtype)
    return RestorationState(cum_loss=z, restoration=z, last_unrecovered=jnp.asarray(-1, jnp.int32),
                            min_index=jnp.ones((), params.kappa_f.dtype))


def _restoration_step(cfg: Config, params: Params, m: RestorationState, s: StepInputs) -> RestorationState:
    loss = 1.0 - s.index
    cum = m.cum_loss + jnp.where(s.after, loss * s.dt, 0.0)
    unrec = s.after & (s.index < s.index_ref - params.recover_eps)
    return RestorationState(
        cum_loss=cum,
        restoration=jnp.where(unrec, cum, m.restoration),
        last_unrecovered=jnp.where(unrec, s.k, m.last_unrecovered),
        min_index=jnp.where(s.after, jnp.minimum(m.min_index, s.index), m.min_index),
    )


def _restoration_finalize(cfg: Config, params: Params, m: RestorationState, n_steps: int) -> dict:
    dtype = params.kappa_f.dtype
    dt = jnp.asarray(cfg.dt, dtype)
    t_a = attack_onset(params)
    t_last = (m.last_unrecovered.astype(dtype) + 1.0) * dt
    t_r = jnp.where(m.last_unrecovered >= 0, t_last, t_a)
    return dict(restoration=m.restoration, time_to_recover=jnp.maximum(t_r - t_a, 0.0),
                recovered=m.last_unrecovered < n_steps - 1, min_index=m.min_index)


RESTORATION = Group("restoration", ("restoration", "time_to_recover", "recovered", "min_index"), ("core",),
                    _restoration_init, _restoration_step, _restoration_finalize,
                    "eq:def:RS: the restoration R_s, the time to recover, the minimum index", reads_state=False)


class WindowState(NamedTuple):
    window_index: Scalar
    window_ref: Scalar
    window_loss: Scalar


def _window_init(cfg: Config, params: Params) -> WindowState:
    z = jnp.zeros((), params.kappa_f.dtype)
    return WindowState(window_index=z, window_ref=z, window_loss=z)


def _window_step(cfg: Config, params: Params, m: WindowState, s: StepInputs) -> WindowState:
    in_w = (reached(s.t, params.window[0]) & ~reached(s.t, params.window[1])).astype(s.index.dtype) * s.dt
    return WindowState(window_index=m.window_index + in_w * s.index, window_ref=m.window_ref + in_w * s.index_ref,
                       window_loss=m.window_loss + in_w * (1.0 - s.index))


def _window_finalize(cfg: Config, params: Params, m: WindowState, n_steps: int) -> dict:
    w_len = params.window[1] - params.window[0]
    ref_safe = jnp.where(m.window_ref > 0, m.window_ref, 1.0)
    return dict(
        modified_restoration=jnp.where(m.window_ref > 0, (m.window_ref - m.window_index) / ref_safe, 0.0),
        restoration_window=m.window_loss,
        mean_index_window=m.window_index / jnp.where(w_len > 0, w_len, 1.0),
    )


WINDOW = Group("window", ("modified_restoration", "restoration_window", "mean_index_window"), ("core",),
               _window_init, _window_step, _window_finalize,
               "eq:def:RS:exp: the modified restoration and the index over the fixed window", reads_state=False)


class DetectionState(NamedTuple):
    first_alarm: AgentInt
    first_active: AgentInt
    false_alarms: Scalar
    clean_steps: Scalar


def _detection_init(cfg: Config, params: Params) -> DetectionState:
    z = jnp.zeros((), params.kappa_f.dtype)
    return DetectionState(first_alarm=jnp.full((cfg.n_agents,), -1, jnp.int32),
                          first_active=jnp.full((cfg.n_agents,), -1, jnp.int32), false_alarms=z, clean_steps=z)


def _detection_step(cfg: Config, params: Params, m: DetectionState, s: StepInputs) -> DetectionState:
    dtype = s.index.dtype
    clean = (((params.attack_on <= 0) | ~reached(s.t, params.attack_t_start)) & ~s.diverged).astype(dtype)
    return DetectionState(
        first_alarm=jnp.where((m.first_alarm < 0) & s.alarm & (s.active > 0), s.k, m.first_alarm),
        first_active=jnp.where((m.first_active < 0) & (s.active > 0), s.k, m.first_active),
        false_alarms=m.false_alarms + jnp.sum(clean * s.alarm.astype(dtype)),
        clean_steps=m.clean_steps + jnp.sum(clean),
    )


def _detection_finalize(cfg: Config, params: Params, m: DetectionState, n_steps: int) -> dict:
    dtype = params.kappa_f.dtype
    dt = jnp.asarray(cfg.dt, dtype)
    detected = m.first_alarm >= 0
    # Counted in steps from the first step inside the window (exact 0 for an immediate alarm).
    delay = jnp.where(detected, (m.first_alarm - m.first_active).astype(dtype) * dt, -1.0)
    return dict(detection_delay=delay, detected=detected,
                false_alarm_rate=m.false_alarms / jnp.maximum(m.clean_steps, 1.0))


DETECTION = Group("detection", ("detection_delay", "detected", "false_alarm_rate"), ("core",),
                  _detection_init, _detection_step, _detection_finalize,
                  "the detector's bookkeeping: delays per agent and the false-alarm rate")
