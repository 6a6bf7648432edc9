r"""KL detector of ``alg:1``: the statistic, its null distribution in the closed loop, the GPS
quality :math:`\beta`, and detection of a large additive attack (STYLE F27, F30, F32). The dtypes of
``resilient_update``, ``detector_step`` and ``gps_quality`` (STYLE D19, every detector kind) are
checked in ``tests/test_detectors.py::test_detectors_preserve_dtype``.

Null distribution (isotropic filter, GPS accepted every step, H0 = no attack, filter model matching
the simulated noise): with prediction variance :math:`P^-` and :math:`\rho = P^-/R`, the trial
posterior has variance :math:`P^-/(1+\rho)` and mean shift :math:`K\nu`, :math:`K = \rho/(1+\rho)`,
innovation :math:`\nu \sim \mathcal N(0, (P^- + R)I_n)`. Substituting into ``eq:KLD``:

.. math:: D = \tfrac12\big(\rho(\chi^2_n + n) - n\ln(1+\rho)\big),\qquad
          E[D] = n\rho - \tfrac n2\ln(1+\rho),\qquad
          P(D \ge \chi) = P\big(\chi^2_n \ge (2\chi - n\rho + n\ln(1+\rho))/\rho\big).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

import jaxtvfc
from jaxtvfc import detector
from jaxtvfc.config import Config
from tests.helpers import run_kernel
from tests.reference import closed_loop_np as ref
from tests.reference import kalman_np as kf

STOCHASTIC_SAMPLES = 20
N_AGENTS = 4

kl_jit = jax.jit(detector.kl_gaussian, static_argnames="cfg")


@functools.lru_cache(maxsize=None)
def _cfg(dim, isotropic):
    return Config(n_agents=N_AGENTS, dim=dim, edges=((0, 1), (1, 2), (2, 3)), isotropic_filter=isotropic)


def _random_pair(rng, dim, isotropic):
    """Means and information matrices (or scalars) of two Gaussians per agent."""
    scale = 10.0 ** rng.uniform(-7, 0)
    mu_p = rng.standard_normal((N_AGENTS, dim))
    mu_q = mu_p + np.sqrt(scale) * rng.standard_normal((N_AGENTS, dim))
    if isotropic:
        P_p = rng.uniform(0.2, 5.0, N_AGENTS) * scale
        P_q = rng.uniform(0.2, 5.0, N_AGENTS) * scale
        cov = lambda s: s[:, None, None] * np.eye(dim)  # noqa: E731
        return mu_p, 1.0 / P_p, cov(P_p), mu_q, 1.0 / P_q, cov(P_q)
    P_p = np.stack([kf.random_spd(rng, dim, scale=scale) for _ in range(N_AGENTS)])
    P_q = np.stack([kf.random_spd(rng, dim, scale=scale) for _ in range(N_AGENTS)])
    return mu_p, np.linalg.inv(P_p), P_p, mu_q, np.linalg.inv(P_q), P_q


@pytest.mark.parametrize("isotropic", [True, False])
@pytest.mark.parametrize("dim", [2, 3])
def test_kl_equals_closed_form(dim, isotropic):
    """``eq:KLD`` in information form == the textbook covariance-form Gaussian KL (np.linalg)."""
    cfg = _cfg(dim, isotropic)
    rng = np.random.default_rng(10 * dim + isotropic)
    for _ in range(STOCHASTIC_SAMPLES):
        mu_p, info_p, P_p, mu_q, info_q, P_q = _random_pair(rng, dim, isotropic)
        got = np.asarray(kl_jit(cfg, *map(jnp.asarray, (mu_p, info_p, mu_q, info_q))))
        want = np.array([kf.kl_gaussian_cov(mu_p[i], P_p[i], mu_q[i], P_q[i]) for i in range(N_AGENTS)])
        np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-10)
        assert np.all(got >= -1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_kl_equals_monte_carlo(dim):
    """``eq:KLD`` == a Monte Carlo estimate of :math:`E_p[\\log p/q]`, within 5 standard errors."""
    cfg = _cfg(dim, False)
    rng = np.random.default_rng(50 + dim)
    n_mc = 100_000
    for _ in range(4):
        mu_p, info_p, P_p, mu_q, info_q, P_q = _random_pair(rng, dim, False)
        got = np.asarray(kl_jit(cfg, *map(jnp.asarray, (mu_p, info_p, mu_q, info_q))))
        for i in range(N_AGENTS):
            x = rng.multivariate_normal(mu_p[i], P_p[i], size=n_mc)
            log_p = scipy.stats.multivariate_normal(mu_p[i], P_p[i]).logpdf(x)
            log_q = scipy.stats.multivariate_normal(mu_q[i], P_q[i]).logpdf(x)
            log_ratio = log_p - log_q
            se = log_ratio.std() / np.sqrt(n_mc)
            assert abs(log_ratio.mean() - got[i]) < 5 * se + 1e-12, (log_ratio.mean(), got[i], se)


def test_gps_quality_is_saturated_and_in_unit_interval():
    """``eq:beta``: beta = 1 - sat(D/chi), in [0, 1] for D >= 0; 1 at D = 0, 0 from D = chi on."""
    rng = np.random.default_rng(3)
    chi = 5.0
    kl = np.concatenate([[0.0, chi, 2 * chi, 1e300], rng.exponential(chi, 200)])
    beta = np.asarray(jax.jit(detector.gps_quality)(jnp.asarray(kl), jnp.asarray(chi)))
    np.testing.assert_allclose(beta, 1.0 - np.minimum(kl / chi, 1.0), rtol=0, atol=1e-15)
    assert np.all((beta >= 0) & (beta <= 1))
    assert beta[0] == 1.0 and beta[1] == 0.0 and beta[3] == 0.0


# --------------------------------------------------------------------------------------------
# Closed loop under H0 and under a large additive attack (one compiled structure)
# --------------------------------------------------------------------------------------------

_H0_STEPS = 3000
_BURN_IN = 200


def _loop_scenario(**extra):
    """Stationary hexagon, mode none, isotropic filter, the experiments' noise (filter model matches
    the simulated noise: Q = noise_vel^2, R = noise_gps^2), no twin, 30 s at dt = 0.01, chi = 50."""
    spec = dict(
        scenario=dict(duration=_H0_STEPS * 0.01, dt=0.01, mode="none", reference_twin=False),
        trajectory=dict(kind="stationary", center=[0.0, 0.0]),
        estimator=dict(chi=50.0),  # P(D >= 50 | H0) ~ 1e-40: the GPS is accepted every step
        metrics=dict(window=[0.0, 30.0]),
    )
    spec.update(extra)
    return jaxtvfc.make_scenario(**spec)


@functools.lru_cache(maxsize=None)
def _h0_run(seed=0):
    sc = _loop_scenario()
    noise = ref.standard_noise(sc.config, _H0_STEPS, seed=seed)
    outs, summary, final = run_kernel(sc.config, sc.params, noise, device=True)
    return sc, noise, outs, summary, final


def _steady_rho(sc, final):
    """rho = P(k|k-1) / R from the filter's own steady-state information (isotropic path)."""
    p = sc.params
    dt, q, r = sc.config.dt, float(p.Q[0, 0]), float(p.R_gps[0, 0])
    P_post = 1.0 / np.asarray(final.system.eif.info_matrix)
    # Cross-check: the steady state solves the Riccati fixed point P^2 + q' P - q' R = 0, q' = dt^2 Q.
    qd = dt * dt * q
    np.testing.assert_allclose(P_post, (-qd + np.sqrt(qd * qd + 4 * qd * r)) / 2, rtol=1e-9)
    return (P_post[0] + qd) / r


def test_kl_null_distribution_mean_in_closed_loop():
    """Under H0 the mean KL over agent-steps matches :math:`n\\rho - (n/2)\\ln(1+\\rho)`."""
    sc, _, outs, _, final = _h0_run()
    n = sc.config.dim
    rho = _steady_rho(sc, final)
    assert np.all(np.asarray(outs.accepted)), "a GPS rejection perturbed the filter"
    kl = np.asarray(outs.kl)[_BURN_IN:].ravel()
    analytic = n * rho - 0.5 * n * np.log1p(rho)
    sd = 0.5 * rho * np.sqrt(2 * n)  # std of 0.5 rho chi2_n
    se = sd / np.sqrt(kl.size)
    assert abs(kl.mean() - analytic) < 5 * se, (kl.mean(), analytic, se)
    assert abs(kl.std() - sd) < 0.05 * sd, (kl.std(), sd)


@pytest.mark.parametrize("alpha", [0.2, 0.05])
def test_kl_false_alarm_rate_matches_chi2_tail(alpha):
    r"""For a small threshold chosen so that the predicted false-alarm rate is ``alpha``, the rate of
    :math:`D \ge \chi_{small}` in the H0 closed loop matches :math:`P(\chi^2_n \ge c)`.

    The statistic comes from a run with the default :math:`\chi` (no rejections), so the filter is
    the pure GPS filter the formula describes; a run with :math:`\chi_{small}` in the loop would
    switch to cooperative localization after each alarm and change the next steps' statistic.
    The in-loop counter ``false_alarm_rate`` is checked against the recorded alarms exactly.
    """
    sc, noise, outs, _, final = _h0_run()
    n = sc.config.dim
    rho = _steady_rho(sc, final)
    c = scipy.stats.chi2.isf(alpha, n)
    chi_small = 0.5 * (rho * c + n * rho - n * np.log1p(rho))
    assert chi_small < 0.5 * float(sc.params.chi)
    predicted = scipy.stats.chi2.sf((2 * chi_small - n * rho + n * np.log1p(rho)) / rho, n)
    np.testing.assert_allclose(predicted, alpha, rtol=1e-12)
    kl = np.asarray(outs.kl)[_BURN_IN:].ravel()
    rate = np.mean(kl >= chi_small)
    se = np.sqrt(alpha * (1 - alpha) / kl.size)
    assert abs(rate - predicted) < 5 * se, (rate, predicted, se)

    # The in-loop metric counts alarms over (all, unattacked) agent-steps.
    p_small = sc.params._replace(chi=jnp.asarray(chi_small, sc.params.chi.dtype))
    outs_s, summary_s, _ = run_kernel(sc.config, p_small, noise, device=True)
    alarms = np.asarray(outs_s.kl) >= chi_small
    assert 0 < alarms.mean() < 1
    np.testing.assert_allclose(float(summary_s.false_alarm_rate), alarms.mean(), rtol=1e-12)
    beta = np.asarray(outs_s.beta)
    assert np.all((beta >= 0) & (beta <= 1))


def test_beta_in_unit_interval_in_closed_loop():
    """Recorded beta stays in [0, 1] and equals 1 - sat(D/chi), with and without an attack."""
    sc, _, outs, _, _ = _h0_run()
    sc_a = _loop_scenario(attack=[dict(agent=2, kind="ramp", t_start=5.0, rate=[0.5, 0.0])])
    assert sc_a.config == sc.config
    noise = ref.standard_noise(sc.config, _H0_STEPS, seed=1)
    outs_a, _, _ = run_kernel(sc_a.config, sc_a.params, noise, device=True)
    for o, s in ((outs, sc), (outs_a, sc_a)):
        kl, beta = np.asarray(o.kl), np.asarray(o.beta)
        assert np.all((beta >= 0) & (beta <= 1))
        np.testing.assert_allclose(beta, 1 - np.minimum(kl / float(s.params.chi), 1), atol=1e-15)
    beta_a = np.asarray(outs_a.beta)[:, 1]
    assert beta_a.min() == 0.0 and beta_a.max() > 0.8  # the ramp drives beta through the whole range


def test_large_additive_attack_detected_at_first_step():
    """A 2 m additive GPS offset is flagged at its onset step (``detection_delay == 0``), nobody else is."""
    t_on = 10.0
    sc = _loop_scenario(attack=[dict(agent=3, kind="additive", t_start=t_on, bias=[2.0, 0.0])])
    assert sc.config == _h0_run()[0].config
    noise = ref.standard_noise(sc.config, _H0_STEPS, seed=2)
    outs, summary, _ = run_kernel(sc.config, sc.params, noise, device=True)
    chi = float(sc.params.chi)
    kl = np.asarray(outs.kl)[:, 2]
    k_on = int(np.argmax(np.asarray(outs.attack_active)[:, 2]))
    assert k_on * sc.config.dt == pytest.approx(t_on)
    assert kl[k_on] >= chi and np.all(kl[:k_on] < chi)
    delay, detected = np.asarray(summary.detection_delay), np.asarray(summary.detected)
    assert detected[2] and delay[2] == 0.0
    assert not np.any(np.delete(detected, 2)) and np.all(np.delete(delay, 2) == -1.0)
