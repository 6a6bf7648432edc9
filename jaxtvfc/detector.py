r"""GPS attack detection: the one home of the statistic, the threshold test, the alarm, the GPS
quality :math:`\beta`, and the resilient estimator of ``alg:1`` that acts on them.

**Interface** (shared by every detector; the chi-square/NIS and CUSUM detectors to come return
the same containers):

* :func:`init_detector` ``(cfg, params) -> DetectorState``: what the detector carries from step
  to step (empty for the KL test, which is memoryless; a CUSUM carries its running sums);
* :func:`detector_step` ``(cfg, params, state, prior, posterior) -> (DetectorState,
  DetectorOut)``: one test per agent, given the filter's prediction ``prior`` and its trial
  GPS-updated posterior ``posterior``, each a ``(position, info_matrix)`` pair in the information
  form of :mod:`jaxtvfc.estimator`;
* :class:`DetectorOut`: ``statistic`` (the test statistic), ``quality`` (:math:`\beta \in [0, 1]`,
  1 = trusted GPS, fed to gain tuning), ``accepted`` (the GPS update is used this step) and
  ``alarm`` (the statistic crossed its threshold: the alarm the metrics count);
  :func:`idle_output` is the output before the first step.

**The KL test** (``eq:KLD``, ``eq:beta``): :math:`D^k_{KL}(p_1\|p_2)` between the prediction and
the trial posterior (:func:`kl_gaussian`), :math:`\beta = 1 - \mathrm{sat}(D/\chi)`, GPS accepted
if :math:`D < \chi`, alarm if :math:`D \ge \chi` (``params.chi``). The two flags are
complementary except for a non-finite statistic, which is neither trusted nor counted.

**Resilient update** (``alg:1``, :func:`resilient_update`): predict; *try* the GPS update; test;
keep the trial if accepted, otherwise update with every neighbour's relative measurement
predicted from the neighbour's *desired* position (communication-free cooperative localization).
Accept/reject is a ``jnp.where`` selection (both branches are cheap), never a ``lax.cond``
(STYLE H).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxtvfc import _linalg, estimator
from jaxtvfc._types import AgentBool, AgentScalar, AgentVector, ScalarLike
from jaxtvfc.config import Config, Params

__all__ = [
    "DetectorOut",
    "DetectorState",
    "detector_step",
    "gps_quality",
    "idle_output",
    "init_detector",
    "kl_gaussian",
    "resilient_update",
]


class DetectorState(NamedTuple):
    """What a detector carries between steps (nothing for the memoryless KL test)."""


class DetectorOut(NamedTuple):
    """Per-step detector outputs ``(N,)`` (the interface every detector returns).

    Attributes:
        statistic: the test statistic (here :math:`D_{KL}`).
        quality: GPS quality :math:`\\beta \\in [0, 1]`.
        accepted: the GPS update is used this step.
        alarm: the statistic crossed the threshold.
    """

    statistic: AgentScalar
    quality: AgentScalar
    accepted: AgentBool
    alarm: AgentBool


def kl_gaussian(cfg: Config, mean_p, info_p, mean_q, info_q):
    r"""``eq:KLD``: :math:`D(\mathcal N(\mu_p, \Phi_p^{-1}) \| \mathcal N(\mu_q, \Phi_q^{-1}))`

    .. math:: \tfrac12\big[(\mu_q-\mu_p)^T\Phi_q(\mu_q-\mu_p) + \mathrm{tr}(\Phi_q\Phi_p^{-1})
              + \ln\det\Phi_p - \ln\det\Phi_q - n\big]

    in information form, per agent ``(N,)`` (p = prediction, q = GPS-updated posterior).
    """
    d = mean_q - mean_p
    n = cfg.dim
    if cfg.isotropic_filter:
        ratio = info_q / info_p
        return 0.5 * (info_q * _linalg.small_sum(d * d, -1) + n * ratio - n * jnp.log(ratio) - n)
    P_p = _linalg.spd_inv(info_p)
    return 0.5 * (
        _linalg.quad(info_q, d)
        + _linalg.trace_prod(info_q, P_p)
        + _linalg.spd_logdet(info_p)
        - _linalg.spd_logdet(info_q)
        - n
    )


def gps_quality(kl: AgentScalar, chi: ScalarLike) -> AgentScalar:
    r"""``eq:beta``: :math:`\beta = 1 - \mathrm{sat}(D/\chi)` (D >= 0, so in [0, 1])."""
    return 1.0 - jnp.clip(kl / chi, -1.0, 1.0)


def init_detector(cfg: Config, params: Params) -> DetectorState:
    """The detector's state at :math:`t = 0` (empty: the KL test has no memory)."""
    del cfg, params
    return DetectorState()


def idle_output(cfg: Config, dtype) -> DetectorOut:
    """The output held before the first test: statistic 0, quality 1, GPS accepted, no alarm."""
    N = cfg.n_agents
    return DetectorOut(
        statistic=jnp.zeros((N,), dtype),
        quality=jnp.ones((N,), dtype),
        accepted=jnp.ones((N,), bool),
        alarm=jnp.zeros((N,), bool),
    )


def detector_step(
    cfg: Config, params: Params, state: DetectorState, prior: tuple, posterior: tuple
) -> tuple[DetectorState, DetectorOut]:
    r"""Test every agent's trial GPS update (``eq:KLD``, ``eq:beta``).

    Args:
        state: detector state at k-1.
        prior: ``(position, info_matrix)`` of the prediction :math:`p_1`.
        posterior: ``(position, info_matrix)`` of the trial GPS-updated posterior :math:`p_2`.

    Returns:
        ``(new_state, DetectorOut)``.
    """
    kl = kl_gaussian(cfg, *prior, *posterior)
    out = DetectorOut(
        statistic=kl,
        quality=gps_quality(kl, params.chi),
        accepted=kl < params.chi,
        alarm=kl >= params.chi,
    )
    return state, out


def resilient_update(
    cfg: Config,
    params: Params,
    state: estimator.EIFState,
    det_state: DetectorState,
    velocity: AgentVector,
    gps: AgentVector,
    pseudo_sum: AgentVector,
    n_neighbours: AgentScalar,
    dt: ScalarLike,
):
    r"""One step of ``alg:1`` for every agent.

    Args:
        state: filter state at k-1.
        det_state: detector state at k-1.
        velocity: velocity reading :math:`\dot x_i(k)` ``(N, n)``; the prediction uses
            ``velocity_blend * velocity + (1 - velocity_blend) * state.velocity_prev``.
        gps: GPS readings :math:`s^{GPS}_i(k)` ``(N, n)``.
        pseudo_sum: :math:`\sum_j (h^d_j - s_{ij})` ``(N, n)``.
        n_neighbours: :math:`n_i` ``(N,)``.
        dt: filter step [s].

    Returns:
        ``(new_filter_state, new_detector_state, DetectorOut)``.
    """
    b = params.velocity_blend
    v_used = b * velocity + (1.0 - b) * state.velocity_prev
    prior = estimator.eif_predict(cfg, params, state.position, state.info_matrix, v_used, dt)
    trial = estimator.eif_update_gps(cfg, params, *prior, gps)
    det_state, det = detector_step(cfg, params, det_state, prior, trial)
    pos_cl, info_cl = estimator.eif_update_relative(cfg, params, *prior, pseudo_sum, n_neighbours)
    if getattr(cfg, "relax", False):
        # Opt-in smooth relaxation (docs/sensitivity.md): blend with w = sigmoid((threshold - D)/tau).
        thr = params.chi if getattr(cfg, "detector", "kl") == "kl" else params.det_threshold
        w = jax.nn.sigmoid((thr - det.statistic) / params.relax_tau_accept)
        pos = w[:, None] * trial[0] + (1.0 - w[:, None]) * pos_cl
        wi = w if cfg.isotropic_filter else w[:, None, None]
        return estimator.EIFState(pos, wi * trial[1] + (1.0 - wi) * info_cl, velocity), det_state, det
    accepted = det.accepted
    pos = jnp.where(accepted[:, None], trial[0], pos_cl)
    sel = accepted if cfg.isotropic_filter else accepted[:, None, None]
    info = jnp.where(sel, trial[1], info_cl)
    return estimator.EIFState(pos, info, velocity), det_state, det
