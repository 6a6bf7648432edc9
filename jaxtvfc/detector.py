r"""GPS attack detection: the one home of the statistic, the threshold test, the alarm, the GPS
quality :math:`\beta`, and the resilient estimator of ``alg:1`` that acts on them.

**Kinds as a table.** Every detector is one record of :data:`jaxtvfc.kinds.DETECTORS`
(:class:`jaxtvfc.kinds.DetectorKind`: ``init``, ``step``, its numbers, its threshold rule, the
derived default of ``detector.threshold`` and its stealth rule); the four built-ins are
registered at the end of this module, a plug-in through :mod:`jaxtvfc.extend`, and nothing here
branches on a kind's name. The interface the loop calls:

* :func:`init_detector` ``(cfg, params) -> state``: what the kind carries from step to step
  (:class:`DetectorState` for the built-ins: zero-size for the memoryless KL and NIS tests; the
  window and CUSUM carry theirs);
* :func:`detector_step` ``(cfg, params, state, prior, posterior, gps, t) -> (state,
  DetectorOut)``: the kind's ``step`` gives one statistic per agent from a
  :class:`jaxtvfc.kinds.DetectorInput` (the filter's prediction ``prior`` and its trial
  GPS-updated posterior ``posterior``, each a ``(position, info_matrix)`` pair in the information
  form of :mod:`jaxtvfc.estimator`, the GPS reading, the innovation, time), then the one
  threshold rule :func:`decide` with the kind's threshold;
* :class:`DetectorOut`: ``statistic`` (the test statistic), ``quality`` (:math:`\beta \in [0, 1]`,
  1 = trusted GPS, fed to gain tuning), ``accepted`` (the GPS update is used this step) and
  ``alarm`` (the statistic crossed its threshold: the alarm the metrics count);
  :func:`idle_output` is the output before the first step.

**The KL test** (``eq:KLD``, ``eq:beta``): :math:`D^k_{KL}(p_1\|p_2)` between the prediction and
the trial posterior (:func:`kl_gaussian`), :math:`\beta = 1 - \mathrm{sat}(D/\chi)`, GPS accepted
if :math:`D < \chi`, alarm if :math:`D \ge \chi` (``params.chi``). The two flags are
complementary except for a non-finite statistic, which is neither trusted nor counted.

**The NIS family** (``Config.detector``; numbers ``det_*``/``cusum_*`` of Params, section
``[detector]``). With the GPS innovation :math:`\nu = s^{GPS} - \hat x(k|k-1)` and its covariance
:math:`S = H P^- H^T + R_{gps} = P^- + R_{gps}` (:math:`H = I`, :math:`P^- = \Phi(k|k-1)^{-1}`):

* ``nis``: :math:`\epsilon_k = \nu^T S^{-1}\nu` (:func:`nis_statistic`), :math:`\chi^2_n` under H0
  when the filter's model matches the noise; threshold :math:`\tau` = ``det_threshold``, by default
  the exact :math:`\chi^2_n` quantile at :math:`1 - \alpha` (``det_alpha``, ``scipy.stats.chi2.isf`` in :mod:`jaxtvfc.defaults`);
* ``nis_window``: :math:`\sum_{j=0}^{W-1}\epsilon_{k-j}` over the last W = ``Config.detector_window``
  steps (a shift register of W values in :class:`DetectorState`, zeros before the first W steps),
  :math:`\chi^2_{nW}` under H0 (innovations of a matched filter are white);
* ``cusum``: Page's CUSUM :math:`S_k = \max(0, S_{k-1} + \epsilon_k - n - d)` (``cusum_drift`` d:
  under H0 :math:`E\epsilon = n`, so the increments drift down by d), alarm when
  :math:`S_k \ge h` (``det_threshold``). **Reset**: with ``cusum_reset = 1`` S restarts at 0 after
  each alarm (each alarm a fresh test, the textbook form); with 0 (default) S is kept but capped at
  ``cusum_cap`` x h, so the alarm persists through an attack and clears within
  :math:`\approx (\mathrm{cap} - 1)h/d` steps of its end (an uncapped S would take as many steps
  as the attack's huge NIS values added).

Each returns the same :class:`DetectorOut` through :func:`decide`: GPS accepted iff statistic <
threshold, alarm iff >=, quality :math:`\beta = 1 - \mathrm{sat}(\text{statistic}/\tau)`
(:func:`gps_quality`, as ``eq:beta``).

**How KL and NIS relate** (linear-Gaussian GPS update, :math:`H = I`). The trial posterior is
:math:`\hat x^+ = \hat x^- + K\nu`, :math:`K = P^-S^{-1}`, :math:`\Phi^+ = \Phi^- + R^{-1}`. Then
:math:`K^T\Phi^+K = S^{-1}P^-(\Phi^- + R^{-1})P^-S^{-1} = S^{-1}P^-R^{-1}(R + P^-)S^{-1}
= S^{-1}P^-R^{-1} = R^{-1} - S^{-1}`, :math:`\mathrm{tr}(\Phi^+P^-) - n = \mathrm{tr}(R^{-1}P^-)` and
:math:`\ln\det\Phi^- - \ln\det\Phi^+ = -\ln\det(I + R^{-1}P^-)`, so ``eq:KLD`` is

.. math:: D = \tfrac12\,\nu^T(R^{-1} - S^{-1})\,\nu
          + \tfrac12\big[\mathrm{tr}(R^{-1}P^-) - \ln\det(I + R^{-1}P^-)\big]:

an affine function of a Mahalanobis form of the innovation plus a covariance term that does not
depend on the data. Its weight :math:`R^{-1} - S^{-1} = S^{-1/2}(S^{1/2}R^{-1}S^{1/2} - I)S^{-1/2}`
has the generalized eigenvalues :math:`\rho_j` of :math:`(P^-, R)`, so
:math:`\rho_{min}\,\epsilon \le \nu^T(R^{-1}-S^{-1})\nu \le \rho_{max}\,\epsilon`. With isotropic
covariances (:math:`P^- = pI`, :math:`R = rI`, :math:`\rho = p/r`) it is exact:

.. math:: D = \tfrac{\rho}{2}\,\epsilon + \tfrac n2\big(\rho - \ln(1 + \rho)\big),

so the KL test :math:`D \ge \chi` *is* a NIS test with threshold
:math:`(2\chi - n\rho + n\ln(1+\rho))/\rho` -- a threshold that moves with :math:`\rho`, i.e. with
dt, Q and R (NOTES item 6), where the NIS test's false-alarm rate is fixed by :math:`\alpha`. (At the
defaults, dt = 0.01 s, :math:`Q = 0.02^2 I`, :math:`R = (5\cdot10^{-4})^2 I`, the steady
:math:`\rho \approx 0.49` and :math:`\chi = 5` is a NIS threshold of about 20, a false-alarm
probability near :math:`4\cdot10^{-5}` per test for n = 2.) Checked numerically in
``tests/test_detectors.py``.

**The attacker's inverse** (:func:`stealth_budget`): for a stealthy drift the statistic of a
predicted innovation :math:`\mu` is kept at ``stealth`` x threshold; each detector's condition is a
quadratic form :math:`\mu^T M\mu \le m` (KL: :math:`M = R^{-1} - S^{-1}`; NIS family:
:math:`M = S^{-1}`, with the window's other W - 1 values or :math:`S_{k-1}` taken off the budget).

**Resilient update** (``alg:1``, :func:`resilient_update`): predict; *try* the GPS update; test;
keep the trial if accepted, otherwise update with every neighbour's relative measurement
predicted from the neighbour's *desired* position (communication-free cooperative localization).
Accept/reject is a ``jnp.where`` selection (both branches are cheap), never a ``lax.cond``
(STYLE H).
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

import jaxtvfc._linalg as _linalg
import jaxtvfc.estimator as estimator
import jaxtvfc.kinds as kinds
from jaxtvfc._types import AgentBool, AgentScalar, AgentVector, Array, Float, ScalarLike
from jaxtvfc.config import Config, Params
from jaxtvfc.errors import ScenarioError

__all__ = [
    "DetectorOut",
    "DetectorState",
    "StealthForms",
    "decide",
    "detector_step",
    "gps_quality",
    "idle_output",
    "init_detector",
    "kl_gaussian",
    "nis_statistic",
    "resilient_update",
    "stealth_budget",
]


class DetectorState(NamedTuple):
    """What a detector carries between steps (zero-size arrays for the memoryless KL and NIS tests).

    Attributes:
        window: ``nis_window``: the last W NIS values, oldest first ``(W, N)`` (else ``(0, N)``).
        cusum: ``cusum``: :math:`S_{k}` ``(N,)`` (else ``(0,)``).
    """

    window: Float[Array, "window n_agents"]
    cusum: Float[Array, " cusum"]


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


class StealthForms(NamedTuple):
    r"""The quadratic forms a stealth rule is built from (per agent; see :func:`stealth_budget`).

    Attributes:
        S_inv: :math:`S^{-1}` ``(N,)`` (isotropic: :math:`S^{-1} = s_i I`) or ``(N, n, n)``.
        kl_metric: :math:`R^{-1} - S^{-1}` (same shapes).
        kl_const: the KL test's covariance term :math:`c` ``(N,)``.
        target: ``attack_stealth_target`` ``(N,)``.
    """

    S_inv: Array
    kl_metric: Array
    kl_const: Array
    target: Array


def init_detector(cfg: Config, params: Params):
    """The detector's state at :math:`t = 0`: its kind's ``init`` (:data:`jaxtvfc.kinds.DETECTORS`)."""
    return kinds.detector_kind(cfg).init(cfg, kinds.numbers(cfg, params))


def _innovation_cov(cfg: Config, params: Params, info_pred):
    """:math:`S = P^- + R_{gps}`: ``(N,)`` (isotropic) or ``(N, n, n)``."""
    if cfg.isotropic_filter:
        return 1.0 / info_pred + params.R_gps[0, 0]
    return _linalg.spd_inv(info_pred) + params.R_gps[None]


def nis_statistic(cfg: Config, params: Params, prior: tuple, gps: AgentVector) -> AgentScalar:
    r"""Normalized innovation squared :math:`\epsilon = \nu^T S^{-1}\nu`, :math:`\nu = s^{GPS} - \hat x^-`,
    :math:`S = P^- + R_{gps}` (closed-form 2x2/3x3 algebra; exact scalar path when isotropic).

    Args:
        prior: ``(position, info_matrix)`` of the prediction.
        gps: GPS readings ``(N, n)``.
    """
    nu = gps - prior[0]
    S = _innovation_cov(cfg, params, prior[1])
    if cfg.isotropic_filter:
        return _linalg.small_sum(nu * nu, -1) / S
    return _linalg.quad(_linalg.spd_inv(S), nu)


def _window_sum(buf):
    return _linalg.small_sum(buf, 0) if buf.shape[0] <= 64 else jnp.sum(buf, axis=0)


def stealth_budget(cfg: Config, params: Params, state, prior: tuple):
    r"""The stealthy attacker's condition on a predicted innovation :math:`\mu`: the detector's
    statistic is ``attack_stealth_target`` x threshold exactly when :math:`\mu^T M \mu = m`
    (each kind's ``stealth`` rule, from the forms of :class:`StealthForms`):

    * ``kl``: :math:`M = R^{-1} - S^{-1}`, :math:`m = 2(s\chi - c)` with the covariance term
      :math:`c = \tfrac12[\mathrm{tr}(R^{-1}P^-) - \ln\det(I + R^{-1}P^-)]` (see the module docstring);
    * ``nis``: :math:`M = S^{-1}`, :math:`m = s\tau`;
    * ``nis_window``: :math:`m = s\tau - \sum` (the other W - 1 values of the window);
    * ``cusum``: :math:`m = s h - S_{k-1} + n + d`.

    Returns:
        ``(M, m)``: ``M`` ``(N,)`` (isotropic: :math:`M = M_i I`) or ``(N, n, n)``; ``m >= 0`` ``(N,)``.

    Raises:
        ScenarioError: the detector kind declares no stealth rule.
    """
    n = cfg.dim
    info_pred = prior[1]
    S = _innovation_cov(cfg, params, info_pred)
    if cfg.isotropic_filter:
        r = params.R_gps[0, 0]
        S_inv = 1.0 / S
        rho = 1.0 / (info_pred * r)
        kl_metric = 1.0 / r - S_inv
        kl_const = 0.5 * n * (rho - jnp.log1p(rho))
    else:
        S_inv = _linalg.spd_inv(S)
        R_inv = _linalg.spd_inv(params.R_gps)
        kl_metric = R_inv[None] - S_inv
        kl_const = 0.5 * (
            _linalg.trace_prod(R_inv[None], _linalg.spd_inv(info_pred))
            - _linalg.spd_logdet(S) + _linalg.spd_logdet(params.R_gps)
        )
    kind = kinds.detector_kind(cfg)
    if kind.stealth is None:
        raise ScenarioError("attack[].stealth", f"detector {kind.name!r} declares no stealth rule, so a "
                            "stealthy drift cannot be aimed at it")
    metric, budget = kind.stealth(cfg, kinds.numbers(cfg, params), state,
                                  StealthForms(S_inv, kl_metric, kl_const, params.attack_stealth_target))
    return metric, jnp.maximum(budget, 0.0)


def idle_output(cfg: Config, dtype) -> DetectorOut:
    """The output held before the first test: statistic 0, quality 1, GPS accepted, no alarm."""
    N = cfg.n_agents
    return DetectorOut(
        statistic=jnp.zeros((N,), dtype),
        quality=jnp.ones((N,), dtype),
        accepted=jnp.ones((N,), bool),
        alarm=jnp.zeros((N,), bool),
    )


def decide(statistic: AgentScalar, threshold: ScalarLike) -> DetectorOut:
    r"""The threshold rule every kind shares: GPS accepted iff statistic < threshold, alarm iff
    >= threshold, quality :math:`\beta = 1 - \mathrm{sat}(\text{statistic}/\tau)` (``eq:beta``)."""
    return DetectorOut(statistic=statistic, quality=gps_quality(statistic, threshold),
                       accepted=statistic < threshold, alarm=statistic >= threshold)


def detector_step(
    cfg: Config, params: Params, state, prior: tuple, posterior: tuple,
    gps: Optional[AgentVector] = None, t: Optional[ScalarLike] = None,
) -> tuple[Any, DetectorOut]:
    r"""Test every agent's trial GPS update with the detector ``cfg.detector`` (its record's
    ``step``, then its threshold rule, :func:`decide`).

    Args:
        state: detector state at k-1.
        prior: ``(position, info_matrix)`` of the prediction :math:`p_1`.
        posterior: ``(position, info_matrix)`` of the trial GPS-updated posterior :math:`p_2`.
        gps: the GPS readings ``(N, n)`` (needed by the NIS family; the KL test reads ``posterior``).
        t: time :math:`t_k` [s] (for kinds that read it).

    Returns:
        ``(new_state, DetectorOut)``.
    """
    kind = kinds.detector_kind(cfg)
    p = kinds.numbers(cfg, params)
    state, stat = kind.step(cfg, p, state, kinds.DetectorInput(prior, posterior, gps, t))
    return state, decide(stat, kind.threshold(cfg, p))


# --- the built-in kinds: one record each ----------------------------------------------------------


def _memoryless(cfg: Config, params: Params) -> DetectorState:
    N, dtype = cfg.n_agents, params.det_threshold.dtype
    return DetectorState(window=jnp.zeros((0, N), dtype), cusum=jnp.zeros((0,), dtype))


def _window_init(cfg: Config, params: Params) -> DetectorState:
    N, dtype = cfg.n_agents, params.det_threshold.dtype
    return DetectorState(window=jnp.zeros((cfg.detector_window, N), dtype), cusum=jnp.zeros((0,), dtype))


def _cusum_init(cfg: Config, params: Params) -> DetectorState:
    N, dtype = cfg.n_agents, params.det_threshold.dtype
    return DetectorState(window=jnp.zeros((0, N), dtype), cusum=jnp.zeros((N,), dtype))


def _gps(cfg: Config, inp: kinds.DetectorInput):
    if inp.gps is None:
        raise ValueError(f"detector {kinds.detector_name(cfg)!r} needs the GPS readings (gps=...)")
    return inp.gps


def _kl_step(cfg, params, state, inp):
    return state, kl_gaussian(cfg, *inp.prior, *inp.posterior)


def _nis_step(cfg, params, state, inp):
    return state, nis_statistic(cfg, params, inp.prior, _gps(cfg, inp))


def _window_step(cfg, params, state, inp):
    nis = nis_statistic(cfg, params, inp.prior, _gps(cfg, inp))
    window = jnp.concatenate([state.window[1:], nis[None]], axis=0)
    return state._replace(window=window), _window_sum(window)


def _cusum_step(cfg, params, state, inp):
    nis = nis_statistic(cfg, params, inp.prior, _gps(cfg, inp))
    tau = params.det_threshold
    s = jnp.maximum(state.cusum + nis - cfg.dim - params.cusum_drift, 0.0)
    stat = jnp.minimum(s, params.cusum_cap * tau)
    after = jnp.where((params.cusum_reset > 0) & (stat >= tau), 0.0, stat)
    return state._replace(cusum=jnp.where(jnp.isfinite(after), after, state.cusum)), stat


def _chi2_threshold(dof_fn):
    """The default threshold: the exact :math:`\\chi^2` quantile at 1 - ``det_alpha`` with
    ``dof_fn(cfg)`` degrees of freedom."""

    def rule(cfg, base) -> float:
        # chi2.isf(alpha, dof) is chdtri(dof, alpha) (the same bits); scipy.special, imported
        # here, costs ~0.3 s, scipy.stats at import time ~0.7 s of every command's start.
        from scipy.special import chdtri

        return float(chdtri(dof_fn(cfg), float(np.asarray(base["det_alpha"], dtype=float))))

    return rule


def _tau(cfg, params):
    return params.det_threshold


for _kind in (
    kinds.DetectorKind(
        "kl", _memoryless, _kl_step, lambda cfg, params: params.chi, ("chi",),
        _chi2_threshold(lambda cfg: cfg.dim),
        lambda cfg, params, state, f: (f.kl_metric, 2.0 * (f.target * params.chi - f.kl_const)),
        "the paper's KL divergence `eq:KLD` of the prediction and the trial posterior against `estimator.chi`"),
    kinds.DetectorKind(
        "nis", _memoryless, _nis_step, _tau, ("det_alpha", "det_threshold"),
        _chi2_threshold(lambda cfg: cfg.dim),
        lambda cfg, params, state, f: (f.S_inv, f.target * params.det_threshold),
        "normalized innovation squared, chi2_n under H0"),
    kinds.DetectorKind(
        "nis_window", _window_init, _window_step, _tau, ("det_alpha", "det_threshold"),
        _chi2_threshold(lambda cfg: cfg.dim * int(getattr(cfg, "detector_window", 1))),
        lambda cfg, params, state, f: (f.S_inv, f.target * params.det_threshold - _window_sum(state.window[1:])),
        "the NIS summed over the last `detector.window` steps, chi2_{nW} under H0"),
    kinds.DetectorKind(
        "cusum", _cusum_init, _cusum_step, _tau, ("det_threshold", "cusum_drift", "cusum_reset", "cusum_cap"),
        lambda cfg, base: 20.0,
        lambda cfg, params, state, f: (
            f.S_inv, f.target * params.det_threshold - state.cusum + cfg.dim + params.cusum_drift),
        "Page's CUSUM on the NIS"),
):
    kinds.DETECTORS[_kind.name] = _kind


def resilient_update(
    cfg: Config,
    params: Params,
    state: estimator.EIFState,
    det_state: Any,
    velocity: AgentVector,
    gps: AgentVector,
    pseudo_sum: AgentVector,
    n_neighbours: AgentScalar,
    dt: ScalarLike,
    t: Optional[ScalarLike] = None,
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
        t: time :math:`t_k` [s] (passed to the detector).

    Returns:
        ``(new_filter_state, new_detector_state, DetectorOut)``.
    """
    b = params.velocity_blend
    v_used = b * velocity + (1.0 - b) * state.velocity_prev
    prior = estimator.eif_predict(cfg, params, state.position, state.info_matrix, v_used, dt)
    trial = estimator.eif_update_gps(cfg, params, *prior, gps)
    det_state, det = detector_step(cfg, params, det_state, prior, trial, gps, t)
    pos_cl, info_cl = estimator.eif_update_relative(cfg, params, *prior, pseudo_sum, n_neighbours)
    if getattr(cfg, "relax", False):
        # Opt-in smooth relaxation (docs/sensitivity.md): blend with w = sigmoid((threshold - D)/tau).
        thr = kinds.detector_kind(cfg).threshold(cfg, kinds.numbers(cfg, params))
        w = jax.nn.sigmoid((thr - det.statistic) / params.relax_tau_accept)
        pos = w[:, None] * trial[0] + (1.0 - w[:, None]) * pos_cl
        wi = w if cfg.isotropic_filter else w[:, None, None]
        return estimator.EIFState(pos, wi * trial[1] + (1.0 - wi) * info_cl, velocity), det_state, det
    accepted = det.accepted
    pos = jnp.where(accepted[:, None], trial[0], pos_cl)
    sel = accepted if cfg.isotropic_filter else accepted[:, None, None]
    info = jnp.where(sel, trial[1], info_cl)
    return estimator.EIFState(pos, info, velocity), det_state, det
