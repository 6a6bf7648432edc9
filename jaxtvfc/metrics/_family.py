r"""The ``family`` group: the resilience family per attack window (resmetric, arXiv 2501.18245; Sansavini's IRM;
Bruneau's triangle; ``docs/metrics.md``). Window w is attacked agent w's: its *segment* runs from its
onset :math:`t_{s,w}` to the next later onset of another attacked agent (or the end of the run). The
*dip* is :math:`[t_d, t_{ns}]`: :math:`t_d` the last step before the onset, :math:`t_{ns}` the first step
from which the segment stays recovered (:math:`I \ge I_{ref} - \varepsilon`, as above; the segment's
end if it never does; the onset step if it never leaves). With :math:`Q = I` on the dip's n samples:

* ``time_below`` :math:`dt\,\#\{k \in \text{segment}: I_k < \theta\}` (``index_threshold``);
* ``robustness`` :math:`Q_{t_r} = \min_{dip} Q` (first minimum at :math:`t_r`);
* ``robustness_mdd`` :math:`1 - \mathrm{MDD}`, :math:`\mathrm{MDD} = \max_k (P_k - Q_k)/P_k` with
  :math:`P_k` the running peak of the dip from :math:`t_d` (resmetric's robustness: ``mdd_to_robustness``
  of its maximum drawdown ``calculate_max_drawdown``);
* ``auc`` the trapezoid mean :math:`\bar Q = (\sum Q - (Q_{t_d} + Q_{t_{ns}})/2)/(n-1)`;
* ``recovery_rate`` :math:`1/(t_{ns} - t_d)` (1/s; resmetric's ``dip_to_recovery_rate``);
* ``irm`` :math:`Q_{t_r}\,(\mathrm{RAPI}_{RP}/\mathrm{RAPI}_{DP})\,(\mathrm{TAPL} + 1)^{-1}\,\mathrm{RA}` with
  :math:`\mathrm{RAPI}_{DP} = (Q_{t_d} - Q_{t_r})/(t_r - t_d)`, :math:`\mathrm{RAPI}_{RP} = (Q_{t_{ns}} -
  Q_{t_r})/(t_{ns} - t_r)` (0 if :math:`t_{ns} = t_r`), :math:`\mathrm{TAPL} = Q_{t_d} - \bar Q`,
  :math:`\mathrm{RA} = |(Q_{t_{ns}} - Q_{t_r})/(Q_{t_d} - Q_{t_r})|`; where there is no decline
  (:math:`Q_{t_r} = Q_{t_d}`, which resmetric refuses) ``irm`` is :math:`Q_{t_d}/(\mathrm{TAPL}+1)`;
* ``dip_start``, ``dip_end`` :math:`t_d`, :math:`t_{ns}` (s).

Significance gate: where the dip's depth :math:`Q_{t_d} - Q_{t_r}` is below ``dip_min_depth``
(``metrics.dip_min_depth``) ``irm`` and ``recovery_rate`` are NaN (:data:`GATED`; IRM carries the
depth squared in its denominator, so a dip at the noise level scatters it). Agents not attacked
hold 0 (``dip_start``, ``dip_end`` -1). Sweep tables reduce the family to the worst window
(:data:`PER_WINDOW_WORST`). Conventions against resmetric's: ``docs/metrics.md``.

Every time switch (:math:`t \ge t_a`, the fixed window's edges, the segments, the dip's first
sample, the unattacked steps of the false-alarm rate) compares the step time :math:`k\,dt` with its
instant by :func:`jaxtvfc._linalg.reached` (64 ulps of tolerance), as the attack window does: a
switch on the step grid lands on its step in float32 and float64 alike.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxtvfc._linalg import reached
from jaxtvfc._types import AgentBool, AgentInt, AgentScalar
from jaxtvfc.config import Config, Params
from jaxtvfc.metrics._common import Group, StepInputs, segment_end

__all__ = ["FAMILY", "GATED", "PER_WINDOW", "PER_WINDOW_WORST"]

PER_WINDOW = ("time_below", "robustness", "robustness_mdd", "recovery_rate", "auc", "irm", "dip_start", "dip_end")
"""Summary fields with one entry per attack window (agent), like ``detection_delay``."""
PER_WINDOW_WORST = {"time_below": "max", "robustness": "min", "robustness_mdd": "min", "recovery_rate": "min",
                    "auc": "min", "irm": "min", "dip_start": "min", "dip_end": "max"}
"""How a table reduces a family field over a run's attack windows to one number: its worst window
(the longest time below, the lowest robustness, AUC and IRM, the slowest recovery; the first dip
start and the last dip end), NaN windows (below the significance gate) left out."""
GATED = ("irm", "recovery_rate")
"""Family fields that are NaN on a dip shallower than ``metrics.dip_min_depth`` (the gate)."""


class FamilyState(NamedTuple):
    """Per attack window (agent): the segment's running sums (``w_*``) and their snapshot at the
    last step from which the segment stayed recovered (``d_*``)."""

    w_below: AgentScalar
    w_qd: AgentScalar
    w_kd: AgentInt
    w_sum: AgentScalar
    w_n: AgentScalar
    w_min: AgentScalar
    w_kmin: AgentInt
    w_last: AgentScalar
    w_klast: AgentInt
    w_prev_unrec: AgentBool
    w_unrec_end: AgentBool
    w_cmax: AgentScalar
    w_mdd: AgentScalar
    d_sum: AgentScalar
    d_n: AgentScalar
    d_min: AgentScalar
    d_kmin: AgentInt
    d_qe: AgentScalar
    d_ke: AgentInt
    d_mdd: AgentScalar


def _family_init(cfg: Config, params: Params) -> FamilyState:
    dt = params.kappa_f.dtype
    za = jnp.zeros((cfg.n_agents,), dt)
    neg = jnp.full((cfg.n_agents,), -1, jnp.int32)
    return FamilyState(
        w_below=za, w_qd=jnp.ones((cfg.n_agents,), dt), w_kd=neg, w_sum=za, w_n=za,
        w_min=jnp.ones((cfg.n_agents,), dt), w_kmin=neg, w_last=za, w_klast=neg,
        w_prev_unrec=jnp.zeros((cfg.n_agents,), bool), w_unrec_end=jnp.zeros((cfg.n_agents,), bool),
        w_cmax=za, w_mdd=za,
        d_sum=za, d_n=za, d_min=jnp.ones((cfg.n_agents,), dt), d_kmin=neg, d_qe=za, d_ke=neg, d_mdd=za,
    )


def _family_step(cfg: Config, params: Params, m: FamilyState, s: StepInputs) -> FamilyState:
    dtype, t, dt, k, index, index_ref = s.index.dtype, s.t, s.dt, s.k, s.index, s.index_ref
    # Resilience family per attack window (module docstring).
    ts = params.attack_t_start
    attacked = params.attack_on > 0
    in_seg = attacked & reached(t, ts) & ~reached(t, segment_end(params))
    # The dip's first sample t_d: the step before the onset (the onset step itself at t_s <= 0),
    # both steps on the grid by the same rule as the window (t_{k+1} = (k + 1) dt, not t + dt).
    t_next = (k + 1).astype(dtype) * cfg.dt
    pre = attacked & ((~reached(t, ts) & reached(t_next, ts)) | (in_seg & (m.w_kd < 0)))
    unrec_now = in_seg & (index < index_ref - params.recover_eps)
    kk = jnp.broadcast_to(k, (cfg.n_agents,)).astype(jnp.int32)
    idx = jnp.broadcast_to(index, (cfg.n_agents,))
    w_sum = jnp.where(pre, idx, m.w_sum + jnp.where(in_seg, idx, 0.0))
    w_n = jnp.where(pre, 1.0, m.w_n + in_seg.astype(dtype))
    lower = pre | (in_seg & (idx < m.w_min))
    w_min = jnp.where(lower, idx, m.w_min)
    w_kmin = jnp.where(lower, kk, m.w_kmin)
    w_kd = jnp.where(pre, kk, m.w_kd)
    # Maximum drawdown over the dip: the running peak from t_d and the deepest relative fall below it.
    cmax = jnp.where(pre, idx, jnp.maximum(m.w_cmax, idx))
    fall = jnp.where(cmax > 0, (cmax - idx) / jnp.where(cmax > 0, cmax, 1.0), 0.0)
    w_cmax = jnp.where(pre | in_seg, cmax, m.w_cmax)
    w_mdd = jnp.where(pre, 0.0, jnp.where(in_seg, jnp.maximum(m.w_mdd, fall), m.w_mdd))
    snap = in_seg & (m.w_prev_unrec | (m.d_ke <= w_kd))
    return FamilyState(
        w_below=m.w_below + (in_seg & (idx < params.index_threshold)).astype(dtype) * dt,
        w_qd=jnp.where(pre, idx, m.w_qd),
        w_kd=w_kd,
        w_sum=w_sum,
        w_n=w_n,
        w_min=w_min,
        w_kmin=w_kmin,
        w_last=jnp.where(in_seg, idx, m.w_last),
        w_klast=jnp.where(in_seg, kk, m.w_klast),
        w_prev_unrec=jnp.where(in_seg, unrec_now, m.w_prev_unrec),
        w_unrec_end=jnp.where(in_seg, unrec_now, m.w_unrec_end),
        w_cmax=w_cmax,
        w_mdd=w_mdd,
        d_sum=jnp.where(snap, w_sum, m.d_sum),
        d_n=jnp.where(snap, w_n, m.d_n),
        d_min=jnp.where(snap, w_min, m.d_min),
        d_kmin=jnp.where(snap, w_kmin, m.d_kmin),
        d_qe=jnp.where(snap, idx, m.d_qe),
        d_ke=jnp.where(snap, kk, m.d_ke),
        d_mdd=jnp.where(snap, w_mdd, m.d_mdd),
    )


def _resilience_family(cfg: Config, params: Params, m: FamilyState):
    """Per-window ``time_below, robustness, robustness_mdd, recovery_rate, auc, irm, dip_start, dip_end``
    (module docstring); ``irm`` and ``recovery_rate`` NaN on a dip shallower than ``dip_min_depth``."""
    dtype = m.w_sum.dtype
    dt = jnp.asarray(cfg.dt, dtype)
    # The dip ends at the segment's end when the last segment step is unrecovered.
    full = m.w_unrec_end
    q_sum = jnp.where(full, m.w_sum, m.d_sum)
    n = jnp.where(full, m.w_n, m.d_n)
    q_min = jnp.where(full, m.w_min, m.d_min)
    k_min = jnp.where(full, m.w_kmin, m.d_kmin)
    q_e = jnp.where(full, m.w_last, m.d_qe)
    k_e = jnp.where(full, m.w_klast, m.d_ke)
    mdd = jnp.where(full, m.w_mdd, m.d_mdd)
    k_d, q_d = m.w_kd, m.w_qd
    ok = (params.attack_on > 0) & (k_e >= 0) & (n >= 2.0)
    n_safe = jnp.where(ok, n, 2.0)
    auc = (q_sum - 0.5 * (q_d + q_e)) / (n_safe - 1.0)
    span = (k_e - k_d).astype(dtype) * dt
    rate = 1.0 / jnp.where(span > 0, span, 1.0)
    t_dec = (k_min - k_d).astype(dtype) * dt
    t_rec = (k_e - k_min).astype(dtype) * dt
    decline = (t_dec > 0) & (q_d > q_min)
    rapi_dp = (q_d - q_min) / jnp.where(decline, t_dec, 1.0)
    rapi_rp = jnp.where(t_rec > 0, (q_e - q_min) / jnp.where(t_rec > 0, t_rec, 1.0), 0.0)
    ratio = rapi_rp / jnp.where(decline, rapi_dp, 1.0)
    ra = jnp.abs((q_e - q_min) / jnp.where(decline, q_d - q_min, 1.0))
    tapl = q_d - auc
    irm = jnp.where(decline, q_min * ratio * ra / (tapl + 1.0), q_d / (tapl + 1.0))
    # The significance gate: a dip no deeper than the index's own fluctuation has no meaningful
    # decline and recovery rates (IRM ~ 1 / depth^2): NaN, so tables count it instead of averaging it.
    significant = (q_d - q_min) >= params.dip_min_depth
    nan = jnp.full_like(auc, jnp.nan)
    zero = jnp.zeros_like(auc)
    return (
        jnp.where(ok, m.w_below, zero),
        jnp.where(ok, q_min, zero),
        jnp.where(ok, 1.0 - mdd, zero),
        jnp.where(ok, jnp.where(significant, rate, nan), zero),
        jnp.where(ok, auc, zero),
        jnp.where(ok, jnp.where(significant, irm, nan), zero),
        jnp.where(ok, k_d.astype(dtype) * dt, -1.0),
        jnp.where(ok, k_e.astype(dtype) * dt, -1.0),
    )


def _family_finalize(cfg: Config, params: Params, m: FamilyState, n_steps: int) -> dict:
    return dict(zip(PER_WINDOW, _resilience_family(cfg, params, m)))


FAMILY = Group("family", PER_WINDOW, ("core",), _family_init, _family_step, _family_finalize,
               "the resilience family per attack window (resmetric's IRM, robustness, AUC, ...)", reads_state=False)
