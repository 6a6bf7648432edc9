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

Stability (issues 23, 28). The exact exponent these fits measure is :mod:`jaxtvfc.stability`'s
(the engine's sampled-data loop; :math:`\sigma(\kappa_g c_a - 1)` only for :math:`\delta = 1`, Sec.
III-B's Lyapunov derivative, NOTES item 1). With :math:`e_k = \max_i\|\tilde x_i(t_k)\|` the largest true
tracking error, a step is *in the band* when it is inside an attack window (some agent attacked), the run
has not diverged, and ``growth_floor`` :math:`\le e_k \le c` with :math:`c = \min(` ``growth_ceiling``,
``divergence_bound``, :math:`10^{12})`. The band is cut into :data:`GROWTH_LEVELS` levels of equal
width in :math:`\ln e`; each level carries its own regression sums of :math:`y = \ln e` on
:math:`s = t - t_a` (memory does not grow with the horizon). At the end:

* **the fit set** is the levels within :data:`GROWTH_FIT_DECADES` decades below the top of the highest
  level the run reached. The forced transient is what keeps the early error off the asymptotic
  exponential: an attack's forcing :math:`(\delta - 1)h + \Delta + r(t - t_s)` (see
  :mod:`jaxtvfc.stability`) drives a bounded response of the size of the attack (metres in the
  studies), and slower modes decay relative to the dominant one as the error grows. Fitting only the
  top three decades of a run that reaches the default ceiling (1e6 m) keeps every point at >= 1e3 m,
  where a metre-sized forced response is <= 1e-3 of the error (reasoning). Measured on the study base
  (seed 0, U-hybrid, Delta = [-2, -2]): +0.008..+0.03 % off the exact exponent, against +7.8..+13.6 %
  with the earlier whole band [0.05, 1e4] m (docs/metrics.md; the U-hybrid map in
  ``results/studies/REPORT.md``);
* ``growth_rate`` :math:`\hat\lambda = S_{sy}/S_{ss}` over the fit set (1/s; NaN with fewer than 3 points),
  ``growth_points`` its n;
* ``growth_rate_se``: the *batch-means* error of :math:`\hat\lambda`. The levels are consecutive
  stretches of the trajectory; a level's slope :math:`b_j` is the mean of :math:`d\ln e/dt` over its
  stretch, and over equal-width levels the fit is close to the mean of the :math:`b_j`, so
  :math:`\mathrm{se} = \mathrm{sd}(b_j)/\sqrt m` over the :math:`m` fitted levels with >= 3 points
  (NaN with m < 2). Unlike the iid least-squares error it sees the serial correlation of the steps and
  any curvature left in the band;
* ``growth_rate_lo`` :math:`\hat\lambda - t_{0.975, m-1}\,\mathrm{se}` (the lower 95 % bound) and
  ``unstable`` :math:`=` ``growth_rate_lo`` :math:`>` ``growth_tol`` (default 0): a test, False where
  nothing was fitted;
* ``growth_detect`` the detection floor (1/s): the smallest exponent that, from the error at the
  first onset :math:`e(t_a)`, fills two levels (the least a batch-means interval needs) by the end of
  the run, :math:`\ln(\text{floor}\cdot r^2/e(t_a))/(T - t_a)`, :math:`r` the level ratio (0 when
  the error starts above it). Slower growth cannot be called unstable by this run;
* ``peak_error`` :math:`\max_{t\ge t_a} e` (m).

Resilience family per attack window (issue 23; resmetric, arXiv 2501.18245; Sansavini's IRM;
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

import jaxtvfc.graph as graph
from jaxtvfc._linalg import reached, safe_norm, small_sum
from jaxtvfc._types import AgentBool, AgentInt, AgentScalar, AgentVector, Array, Bool, Float, Int, Scalar
from jaxtvfc.config import Config, Params

__all__ = [
    "MetricState",
    "Summary",
    "attack_onset",
    "finalize",
    "init_metrics",
    "metrics_step",
    "performance_index",
    "SEGMENT_SORT_MIN_AGENTS",
    "segment_end",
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
    # stability: regression sums of y = ln e per level of the band, s = t - t_a
    g_n: Float[Array, " levels"]
    g_s: Float[Array, " levels"]
    g_ss: Float[Array, " levels"]
    g_y: Float[Array, " levels"]
    g_sy: Float[Array, " levels"]
    g_yy: Float[Array, " levels"]
    g_e0: Scalar
    peak_error: Scalar
    # resilience family, one entry per attack window (agent)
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


NEW_SCALARS = ("growth_rate", "growth_rate_se", "growth_rate_lo", "growth_detect", "growth_points", "unstable",
               "peak_error")
"""Summary scalars added by issues 23 and 28 (tables list them only where asked)."""

GROWTH_NAN = ("growth_rate", "growth_rate_se", "growth_rate_lo", "growth_detect")
"""The Summary fields that are NaN where nothing was fitted (every other field is finite)."""
GROWTH_LEVELS = 16
"""Levels of equal width in ln e between ``growth_floor`` and the ceiling (module docstring)."""
GROWTH_FIT_DECADES = 3.0
"""The fit set: the levels within this many decades below the top of the highest level reached."""
GROWTH_CEILING_MAX = 1e12
"""The band's ceiling is capped here (float64 keeps every digit of x - h far below 1e15)."""


def _t975() -> tuple:
    # Student's t 0.975 quantiles for 1..GROWTH_LEVELS - 1 degrees of freedom (scipy.stats.t.ppf).
    from scipy import stats

    return tuple(float(stats.t.ppf(0.975, df)) for df in range(1, GROWTH_LEVELS))


_T975 = _t975()
PER_WINDOW = ("time_below", "robustness", "robustness_mdd", "recovery_rate", "auc", "irm", "dip_start", "dip_end")
"""Summary fields with one entry per attack window (agent), like ``detection_delay``."""
PER_WINDOW_WORST = {"time_below": "max", "robustness": "min", "robustness_mdd": "min", "recovery_rate": "min",
                    "auc": "min", "irm": "min", "dip_start": "min", "dip_end": "max"}
"""How a table reduces a family field over a run's attack windows to one number: its worst window
(the longest time below, the lowest robustness, AUC and IRM, the slowest recovery; the first dip
start and the last dip end), NaN windows (below the significance gate) left out."""
GATED = ("irm", "recovery_rate")
"""Family fields that are NaN on a dip shallower than ``metrics.dip_min_depth`` (the gate)."""


def init_metrics(cfg: Config, params: Params) -> MetricState:
    """Empty running summaries."""
    dt = params.kappa_f.dtype
    z = jnp.zeros((), dt)
    za = jnp.zeros((cfg.n_agents,), dt)
    zl = jnp.zeros((GROWTH_LEVELS,), dt)
    neg = jnp.full((cfg.n_agents,), -1, jnp.int32)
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
        g_n=zl, g_s=zl, g_ss=zl, g_y=zl, g_sy=zl, g_yy=zl, g_e0=z, peak_error=z,
        w_below=za, w_qd=jnp.ones((cfg.n_agents,), dt), w_kd=neg, w_sum=za, w_n=za,
        w_min=jnp.ones((cfg.n_agents,), dt), w_kmin=neg, w_last=za, w_klast=neg,
        w_prev_unrec=jnp.zeros((cfg.n_agents,), bool), w_unrec_end=jnp.zeros((cfg.n_agents,), bool),
        w_cmax=za, w_mdd=za,
        d_sum=za, d_n=za, d_min=jnp.ones((cfg.n_agents,), dt), d_kmin=neg, d_qe=za, d_ke=neg, d_mdd=za,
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
    x_tilde: AgentVector,
) -> MetricState:
    """Fold step k (time ``k dt``) into the running summaries.

    Args:
        index: this step's index (already 0 if diverged).
        index_ref: attack-free twin's index (1 without a twin).
        alarm: the detector's alarm per agent (``DetectorOut.alarm``; the KL test: ``D >= chi``).
        active: attack indicator per agent.
        diverged: the run's diverged flag at this step.
        x_tilde: the true tracking errors :math:`x_i - h_i` at :math:`t_k` (the index's input).
    """
    dtype = index.dtype
    t = k.astype(dtype) * cfg.dt
    dt = jnp.asarray(cfg.dt, dtype)
    after = reached(t, attack_onset(params))
    loss = 1.0 - index
    cum = m.cum_loss + jnp.where(after, loss * dt, 0.0)
    unrec = after & (index < index_ref - params.recover_eps)
    restoration = jnp.where(unrec, cum, m.restoration)
    last = jnp.where(unrec, k, m.last_unrecovered)
    min_index = jnp.where(after, jnp.minimum(m.min_index, index), m.min_index)
    in_w = (reached(t, params.window[0]) & ~reached(t, params.window[1])).astype(dtype) * dt
    first = jnp.where((m.first_alarm < 0) & alarm & (active > 0), k, m.first_alarm)
    first_active = jnp.where((m.first_active < 0) & (active > 0), k, m.first_active)
    clean = (((params.attack_on <= 0) | ~reached(t, params.attack_t_start)) & ~diverged).astype(dtype)

    # Stability: regression sums of y = ln e per level of the band (module docstring).
    e = jnp.max(safe_norm(x_tilde))
    lo_ln, width = _growth_levels(params)
    fit = jnp.any(active > 0) & ~diverged & (e >= params.growth_floor) & (e <= jnp.exp(lo_ln + GROWTH_LEVELS * width))
    y = jnp.log(jnp.where(fit, e, 1.0))
    level = jnp.clip(jnp.floor((y - lo_ln) / width), 0, GROWTH_LEVELS - 1)
    t_a = attack_onset(params)
    sr = t - t_a
    w = (fit & (jnp.arange(GROWTH_LEVELS, dtype=dtype) == level)).astype(dtype)
    onset_step = after & (t - dt < t_a)
    peak = jnp.where(after & ~diverged, jnp.maximum(m.peak_error, e), m.peak_error)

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
        g_n=m.g_n + w,
        g_s=m.g_s + w * sr,
        g_ss=m.g_ss + w * sr * sr,
        g_y=m.g_y + w * y,
        g_sy=m.g_sy + w * sr * y,
        g_yy=m.g_yy + w * y * y,
        g_e0=jnp.where(onset_step, e, m.g_e0),
        peak_error=peak,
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


def _resilience_family(cfg: Config, params: Params, m: MetricState):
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


def _growth_levels(params: Params):
    """``(ln floor, level width in ln e)`` of the stability band (module docstring)."""
    ceiling = jnp.minimum(jnp.minimum(params.growth_ceiling, params.divergence_bound), GROWTH_CEILING_MAX)
    lo_ln = jnp.log(params.growth_floor)
    width = jnp.maximum(jnp.log(ceiling) - lo_ln, 1e-12) / GROWTH_LEVELS
    return lo_ln, width


def _slope(n, s, ss, y, sy):
    """Least-squares slope of y on s from raw sums (centred: S_ss = sum s^2 - (sum s)^2/n), NaN with
    fewer than 3 points or no spread."""
    ok = n >= 3.0
    n_safe = jnp.where(ok, n, 3.0)
    sss = ss - s * s / n_safe
    ssy = sy - s * y / n_safe
    good = ok & (sss > 0)
    return jnp.where(good, ssy / jnp.where(good, sss, 1.0), jnp.nan), good


def _growth_fit(cfg: Config, params: Params, m: MetricState, n_steps: int) -> dict:
    r"""``growth_rate`` and its batch-means interval from the per-level sums (module docstring)."""
    dtype = m.g_n.dtype
    lo_ln, width = _growth_levels(params)
    j = jnp.arange(GROWTH_LEVELS, dtype=dtype)
    reached = m.g_n > 0
    top = jnp.max(jnp.where(reached, j, -1.0))
    span = jnp.ceil(GROWTH_FIT_DECADES * jnp.log(10.0) / width - 1e-9)
    sel = reached & (j > top - span)
    sel_w = sel.astype(dtype)
    tot = [jnp.sum(sel_w * a) for a in (m.g_n, m.g_s, m.g_ss, m.g_y, m.g_sy)]
    rate, _ = _slope(*tot)
    b, good = _slope(m.g_n, m.g_s, m.g_ss, m.g_y, m.g_sy)
    use = sel & good
    k = jnp.sum(use.astype(dtype))
    b0 = jnp.where(use, b, 0.0)
    mean_b = jnp.sum(b0) / jnp.maximum(k, 1.0)
    var_b = jnp.sum(jnp.where(use, (b0 - mean_b) ** 2, 0.0)) / jnp.maximum(k - 1.0, 1.0)
    se = jnp.where(k >= 2.0, jnp.sqrt(var_b / jnp.maximum(k, 1.0)), jnp.nan)
    tq = jnp.asarray(_T975, dtype)[jnp.clip(k.astype(jnp.int32) - 2, 0, GROWTH_LEVELS - 2)]
    lo = jnp.where(k >= 2.0, rate - tq * se, jnp.nan)
    # Detection floor: the exponent that grows e(t_a) to the top of the second level by the end.
    t_a = attack_onset(params)
    left = n_steps * jnp.asarray(cfg.dt, dtype) - t_a
    need = lo_ln + 2.0 * width - jnp.log(jnp.maximum(m.g_e0, jnp.finfo(dtype).tiny))
    detect = jnp.where(left > 0, jnp.maximum(need, 0.0) / jnp.where(left > 0, left, 1.0), jnp.nan)
    return dict(rate=rate, se=se, lo=lo, detect=detect, n=tot[0])


def finalize(cfg: Config, params: Params, m: MetricState, n_steps: int) -> Summary:
    """Turn running summaries into a :class:`Summary` (no inf by construction; NaN only in the
    growth fields where nothing was fitted and in the gated ``irm`` and ``recovery_rate`` of a dip
    below ``metrics.dip_min_depth``)."""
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
    growth = _growth_fit(cfg, params, m, n_steps)
    fam = _resilience_family(cfg, params, m)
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
        growth_rate=growth["rate"],
        growth_rate_se=growth["se"],
        growth_rate_lo=growth["lo"],
        growth_detect=growth["detect"],
        growth_points=growth["n"],
        unstable=growth["lo"] > params.growth_tol,
        peak_error=m.peak_error,
        time_below=fam[0],
        robustness=fam[1],
        robustness_mdd=fam[2],
        recovery_rate=fam[3],
        auc=fam[4],
        irm=fam[5],
        dip_start=fam[6],
        dip_end=fam[7],
    )
