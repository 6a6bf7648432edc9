r"""The detector family of :mod:`jaxtvfc.detector` beyond the paper's KL test: NIS, windowed NIS,
CUSUM.

* the KL-NIS relation :math:`D = \tfrac12\nu^T(R^{-1} - S^{-1})\nu + \tfrac12[\mathrm{tr}(R^{-1}P^-)
  - \ln\det(I + R^{-1}P^-)]` on random SPD covariances, its isotropic form
  :math:`D = \tfrac\rho2\epsilon + \tfrac n2(\rho - \ln(1+\rho))`, and the same relation step by step
  in the closed loop;
* under H0 (stationary formation, filter model matching the noise) the NIS false-alarm rate
  matches ``alpha`` within 4 binomial standard errors; the windowed NIS likewise, counting
  non-overlapping windows (every W steps: independent samples of :math:`\chi^2_{nW}`);
* the in-loop window and CUSUM statistics equal the offline recursions on the recorded NIS;
* CUSUM's detection delay for a step bias lies in the textbook range; its reset and cap;
* dtypes are preserved (STYLE D19), every detector kind, isotropic and general filter.

The closed-loop runs share one stationary H0 structure per detector kind (the Config holds the
kind and the window length), 3,000 steps each: the long horizon is what gives the false-alarm
rates their samples, and runs in milliseconds once compiled. Under jit and vmap every detector
kind runs in the batch kernels of ``tests/test_engine_matrix.py`` (soa == vmap, each kind twice).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
import scipy.stats

import jaxtvfc
from jaxtvfc import detector, estimator
from tests.reference import closed_loop_np as ref
from jaxtvfc.config import Config
from jaxtvfc.defaults import default_params
from tests.helpers import run_kernel, tol
from tests.reference import kalman_np as kf

KINDS = ("kl", "nis", "nis_window", "cusum")


def test_default_threshold_from_alpha():
    """The loader derives ``detector.threshold`` from ``alpha``: chi2_n (nis), chi2_{nW} (nis_window)."""
    sc = jaxtvfc.make_scenario(detector=dict(kind="nis", alpha=1e-3))
    assert float(sc.params.det_threshold) == pytest.approx(scipy.stats.chi2.isf(1e-3, 2), rel=1e-13)
    sc = jaxtvfc.make_scenario(scenario=dict(dim=3), detector=dict(kind="nis_window", window=7, alpha=0.01))
    assert float(sc.params.det_threshold) == pytest.approx(scipy.stats.chi2.isf(0.01, 21), rel=1e-13)
    sc = jaxtvfc.make_scenario(detector=dict(kind="cusum", threshold=12.5))
    assert float(sc.params.det_threshold) == 12.5
    assert jaxtvfc.make_scenario().config.detector.value == "kl"
    with pytest.raises(jaxtvfc.ScenarioError, match="detector.kind"):
        jaxtvfc.make_scenario(detector=dict(kind="chi"))
    with pytest.raises(jaxtvfc.ScenarioError, match="detector.alpha"):
        jaxtvfc.make_scenario(detector=dict(kind="nis", alpha=1.5))


# --------------------------------------------------------------------------------------------
# KL vs NIS
# --------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def _cfg(dim, isotropic, kind="kl"):
    return Config(n_agents=4, dim=dim, edges=((0, 1), (1, 2), (2, 3)), isotropic_filter=isotropic, detector=kind)


@functools.partial(jax.jit, static_argnames="cfg")
def _trial_kl_nis(cfg, p, x_pred, info, gps):
    """KL of the trial GPS update and the NIS of the same innovation (one compile per cfg)."""
    prior = (x_pred, info)
    trial = estimator.eif_update_gps(cfg, p, *prior, gps)
    return detector.kl_gaussian(cfg, *prior, *trial), detector.nis_statistic(cfg, p, prior, gps)


@pytest.mark.parametrize("isotropic", [True, False])
@pytest.mark.parametrize("dim", [2, 3])
def test_kl_is_affine_in_a_mahalanobis_form_of_the_innovation(dim, isotropic):
    r"""``eq:KLD`` of the trial GPS update == 1/2 nu^T (R^-1 - S^-1) nu + 1/2 [tr(R^-1 P) - ln det(I + R^-1 P)];
    isotropic: D == rho/2 NIS + n/2 (rho - ln(1 + rho)) exactly (random covariances over 8 decades);
    the NIS is nu^T S^-1 nu with S = P + R (np.linalg)."""
    rng = np.random.default_rng(7 * dim + isotropic)
    cfg = _cfg(dim, isotropic, "nis")
    for _ in range(8):
        scale = 10.0 ** rng.uniform(-8, 0)
        if isotropic:
            P = rng.uniform(0.05, 5.0, 4) * scale
            r = float(rng.uniform(0.1, 10.0) * scale)
            R = r * np.eye(dim)
            info = 1.0 / P
            Pm = P[:, None, None] * np.eye(dim)
        else:
            Pm = np.stack([kf.random_spd(rng, dim, scale=scale) for _ in range(4)])
            R = kf.random_spd(rng, dim, scale=scale)
            info = np.linalg.inv(Pm)
        p = default_params(cfg, R_gps=R, P0=R)
        x_pred = rng.standard_normal((4, dim))
        gps = x_pred + np.sqrt(scale) * rng.standard_normal((4, dim)) * rng.uniform(0.1, 30.0)
        kl, nis = map(np.asarray, _trial_kl_nis(cfg, p, *map(jnp.asarray, (x_pred, info, gps))))
        nu = gps - x_pred
        S = Pm + R
        R_inv = np.linalg.inv(R)
        for i in range(4):
            S_inv = np.linalg.inv(S[i])
            assert nis[i] == pytest.approx(nu[i] @ S_inv @ nu[i], rel=1e-9)
            RP = R_inv @ Pm[i]
            want = 0.5 * nu[i] @ (R_inv - S_inv) @ nu[i] + 0.5 * (np.trace(RP) - np.linalg.slogdet(np.eye(dim) + RP)[1])
            assert kl[i] == pytest.approx(want, rel=1e-8, abs=1e-12)
        if isotropic:
            rho = P / r
            np.testing.assert_allclose(kl, 0.5 * rho * nis + 0.5 * dim * (rho - np.log1p(rho)), rtol=1e-9)


_H0_STEPS = 3000
_BURN_IN = 200
_SEEDS = range(8)


def _h0_scenario(kind, **det):
    """Stationary hexagon, mode none, matched filter (Q = noise_vel^2, R = noise_gps^2), no twin,
    30 s at dt = 0.01; the detector's threshold so large (1e12) that the GPS is accepted every step,
    so every statistic is the one of the pure GPS filter."""
    return jaxtvfc.make_scenario(
        scenario=dict(duration=_H0_STEPS * 0.01, dt=0.01, mode="none", reference_twin=False),
        trajectory=dict(kind="stationary", center=[0.0, 0.0]),
        estimator=dict(chi=1e12),
        detector=dict(kind=kind, threshold=1e12, **det),
        metrics=dict(window=[0.0, 30.0]),
    )


@functools.lru_cache(maxsize=None)
def _h0_runs(kind, **det):
    sc = _h0_scenario(kind, **det)
    outs = []
    for seed in _SEEDS:
        o, _, final = run_kernel(sc.config, sc.params, ref.standard_noise(sc.config, _H0_STEPS, seed=seed), device=True)
        outs.append(o)
    stat = np.stack([np.asarray(o.kl) for o in outs])  # (seeds, T, N): the detector's statistic
    assert all(np.all(np.asarray(o.accepted)) for o in outs)
    return sc, stat, final


def _assert_rate(hits, alpha, n_sd=4.0):
    """A false-alarm rate within ``n_sd`` binomial standard errors of ``alpha``."""
    rate = hits.mean()
    se = np.sqrt(alpha * (1 - alpha) / hits.size)
    assert abs(rate - alpha) < n_sd * se, (rate, alpha, se, hits.size)
    return rate, se


@pytest.mark.parametrize("alpha", [1e-3, 0.01, 0.05])
def test_nis_false_alarm_rate_matches_alpha(alpha):
    """Under H0, P(NIS >= chi2_n quantile(1 - alpha)) == alpha within 4 SE (8 x 2800 x 6 samples)."""
    sc, nis, _ = _h0_runs("nis")
    n = sc.config.dim
    tau = scipy.stats.chi2.isf(alpha, n)
    _assert_rate(nis[:, _BURN_IN:] >= tau, alpha)
    # and the whole distribution: the mean is n, the KS distance to chi2_n small
    x = nis[:, _BURN_IN:].ravel()
    assert abs(x.mean() - n) < 4 * np.sqrt(2 * n / x.size)
    assert scipy.stats.kstest(x[::7], scipy.stats.chi2(n).cdf).pvalue > 1e-3


@pytest.mark.parametrize("alpha", [0.01, 0.05])
def test_windowed_nis_false_alarm_rate_matches_alpha(alpha):
    """The window sum equals the offline rolling sum of the NIS; counted every W steps
    (non-overlapping windows, independent chi2_{nW} samples), its exceedance rate matches alpha."""
    W = 10
    sc_w, win, _ = _h0_runs("nis_window", window=W)
    sc, nis, _ = _h0_runs("nis")
    assert sc_w.config.detector_window == W
    n = sc.config.dim
    roll = np.cumsum(nis, axis=1)
    roll[:, W:] = roll[:, W:] - roll[:, :-W]
    np.testing.assert_allclose(win, roll, rtol=1e-9, atol=1e-9)
    tau = scipy.stats.chi2.isf(alpha, n * W)
    starts = np.arange(_BURN_IN + W - 1, _H0_STEPS, W)
    _assert_rate(win[:, starts] >= tau, alpha)


def test_kl_nis_relation_in_the_closed_loop():
    """Step by step in the H0 loop (same noise, no rejections): D_k == rho/2 NIS_k + n/2 (rho - ln(1 + rho))
    with rho the filter's own steady P(k|k-1)/R."""
    sc, nis, final = _h0_runs("nis")
    _, kl, _ = _h0_runs("kl")
    p, n = sc.params, sc.config.dim
    qd = sc.config.dt**2 * float(p.Q[0, 0])
    P_post = 1.0 / np.asarray(final.system.eif.info_matrix)
    rho = (P_post[0] + qd) / float(p.R_gps[0, 0])
    want = 0.5 * rho * nis + 0.5 * n * (rho - np.log1p(rho))
    np.testing.assert_allclose(kl[:, _BURN_IN:], want[:, _BURN_IN:], rtol=1e-9)
    chi_equiv = 2 * 5.0 / rho - n + n * np.log1p(rho) / rho  # the NIS threshold of the paper's chi = 5
    assert 15 < chi_equiv < 25 and scipy.stats.chi2.sf(chi_equiv, n) < 1e-4  # rho ~ 0.49: ~20, alpha ~ 4e-5


def test_cusum_statistic_is_pages_recursion():
    """The in-loop CUSUM (threshold never reached) == max(0, S + NIS - n - d) on the recorded NIS."""
    sc_c, cus, _ = _h0_runs("cusum", drift=0.5)
    sc, nis, _ = _h0_runs("nis")
    n = sc.config.dim
    S = np.zeros(nis.shape[::2])
    want = np.zeros_like(nis)
    for k in range(nis.shape[1]):
        S = np.maximum(S + nis[:, k] - n - 0.5, 0.0)
        want[:, k] = S
    np.testing.assert_allclose(cus, want, rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------------------------
# CUSUM detection delay for a step bias (function level, many replicas)
# --------------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames="n_steps")
def _first_alarms(p, bias, S, keys, n_steps):
    """First alarm step (1-based, -1 = none) per replica and agent of ``detector_step`` (CUSUM, prior
    fixed at 0 with covariance P0) fed GPS = bias + N(0, S): one compile for every threshold,
    drift and shift (they are traced numbers)."""
    cfg = _cfg(2, True, "cusum")
    info = jnp.full((4,), 1.0) / p.P0[0, 0]

    def run(k):
        def body(st, z):
            gps = bias + jnp.sqrt(S) * z
            st, out = detector.detector_step(cfg, p, st, (jnp.zeros((4, 2)), info), (None, None), gps)
            return st, out.alarm

        z = jr.normal(k, (n_steps, 4, 2))
        _, alarm = jax.lax.scan(body, detector.init_detector(cfg, p), z)
        return jnp.where(jnp.any(alarm, 0), jnp.argmax(alarm, 0) + 1, -1)

    return jax.vmap(run)(keys)


def _cusum_first_alarm(h, drift, shift, n_rep, n_steps, key, reset=0.0):
    """First alarm steps of Page's CUSUM fed NIS ~ noncentral chi2_n(lambda = ``shift``):
    S = P0 + R (= 2 R), GPS = bias + N(0, S) with bias^T S^-1 bias = lambda."""
    p = default_params(_cfg(2, True, "cusum"), det_threshold=h, cusum_drift=drift, cusum_reset=reset)
    S = p.P0[0, 0] + p.R_gps[0, 0]
    bias = jnp.stack([jnp.sqrt(shift * S), jnp.zeros_like(S)])[None]
    return np.asarray(_first_alarms(p, bias, S, jr.split(key, n_rep), n_steps)).ravel()


def test_cusum_detection_delay_within_textbook_range():
    r"""Mean delay N (attacked steps to the first alarm) of Page's CUSUM after a step bias of
    noncentrality lambda, increments z = NIS - n - d with mean mu1 = lambda - d > 0, threshold h:

    * Wald's approximation of the CUSUM's mean delay, without the overshoot (Basseville &
      Nikiforov 1993, *Detection of Abrupt Changes*, ch. 5): ADD ~ h / mu1;
    * rigorous range: S_k <= sum z_j^+ gives E N >= h / E[z^+] (Wald's identity on the positive
      parts), and the reflected walk crosses no later than the free walk, whose E N = (h + E R)/mu1
      with Lorden's overshoot bound E R <= E[(z^+)^2]/mu1 (Lorden 1970).
    """
    n, h, drift = 2, 20.0, 2.0
    rng = np.random.default_rng(0)
    for shift in (6.0, 12.0, 30.0):
        delays = _cusum_first_alarm(h, drift, shift, 500, 100, jr.key(int(shift)))
        assert np.all(delays > 0)
        z = scipy.stats.ncx2(n, shift).rvs(400_000, random_state=rng) - n - drift
        mu1, zp, zp2 = z.mean(), np.maximum(z, 0).mean(), (np.maximum(z, 0) ** 2).mean()
        lo, hi = h / zp, (h + zp2 / mu1) / mu1
        mean, se = delays.mean(), delays.std() / np.sqrt(delays.size)
        assert lo - 4 * se <= mean <= hi + 4 * se, (shift, lo, mean, hi, h / mu1)
        assert abs(mean - h / mu1) < 0.5 * h / mu1 + 1.0  # Wald's approximation, within its overshoot
    # measured (500 x 4 replicas): lambda = 6, 12, 30 -> mean 6.13, 2.74, 1.26 steps; Wald 5.00,
    # 2.00, 0.71; range [4.53, 7.68], [1.99, 3.52], [0.71, 1.87]


def test_cusum_reset_and_cap():
    """Without reset S is capped at cap x h and the alarm persists; with reset it restarts at 0."""
    cfg = _cfg(2, True, "cusum")
    for reset in (0.0, 1.0):
        p = default_params(cfg, det_threshold=10.0, cusum_drift=1.0, cusum_reset=reset, cusum_cap=2.0)
        st = detector.init_detector(cfg, p)
        info = jnp.full((4,), 1.0 / float(p.P0[0, 0]))
        gps = jnp.full((4, 2), 1.0)  # a huge innovation every step
        stats = []
        for _ in range(3):
            st, out = detector.detector_step(cfg, p, st, (jnp.zeros((4, 2)), info), (None, None), gps)
            stats.append(float(out.statistic[0]))
            assert bool(out.alarm[0]) and float(out.quality[0]) == 0.0
        assert stats == [20.0, 20.0, 20.0]
        assert float(st.cusum[0]) == (0.0 if reset else 20.0)


# --------------------------------------------------------------------------------------------
# Transforms and dtypes
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_detectors_preserve_dtype(dtype):
    """STYLE D19: ``resilient_update`` (prediction, trial update, ``detector_step``, relative update),
    ``stealth_budget``, ``gps_quality`` and ``idle_output`` keep f32 / f64, for every detector kind
    on the isotropic and the general filter (one jitted program holding the eight structures: one
    compile per dtype); both branches of the GPS test are taken (agent 2's GPS is 1 m off)."""
    arr = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    rng = np.random.default_rng(0)
    cfgs = [_cfg(2, iso, kind) for iso in (True, False) for kind in KINDS]
    ps = [default_params(c, dtype=dtype, attack_stealth_target=0.5) for c in cfgs]
    x0 = np.asarray(ps[0].x0, np.float64)
    gps = arr(x0 + np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 0.0]]))
    vel = arr(rng.standard_normal((4, 2)))
    pseudo, n_nbr, dt = arr(2 * x0), arr([1.0, 2.0, 2.0, 1.0]), arr(0.01)

    @jax.jit
    def chain(ps):
        outs = []
        for cfg, p in zip(cfgs, ps):
            st, ds = estimator.init_eif(cfg, p), detector.init_detector(cfg, p)
            new, ds, out = detector.resilient_update(cfg, p, st, ds, vel, gps, pseudo, n_nbr, dt)
            prior = estimator.eif_predict(cfg, p, st.position, st.info_matrix, vel, dt)
            outs.append((new, ds, out, detector.stealth_budget(cfg, p, ds, prior)))
        return outs, detector.gps_quality(arr([0.0, 3.0, 9.0]), arr(5.0))

    outs, beta = chain(ps)
    for cfg, (new, ds, out, budget) in zip(cfgs, outs):
        what = f"{cfg.detector.value}, isotropic={cfg.isotropic_filter}"
        assert not bool(out.accepted[1]) and bool(out.accepted[0]), what
        np.testing.assert_array_equal(np.asarray(out.alarm), ~np.asarray(out.accepted), err_msg=what)
        for leaf in jax.tree_util.tree_leaves((new, ds, out.statistic, out.quality, budget)):
            assert leaf.dtype == dtype, what
            assert np.all(np.isfinite(np.asarray(leaf))), what
        assert out.accepted.dtype == out.alarm.dtype == jnp.bool_
        q = np.asarray(out.quality)
        assert np.all((q >= 0) & (q <= 1)), what
        np.testing.assert_array_less(-tol(dtype)["atol"], np.asarray(budget[1]))
        idle = detector.idle_output(cfg, dtype)
        assert jax.tree_util.tree_structure(idle) == jax.tree_util.tree_structure(out)
        for a, b in zip(idle, out):
            assert (a.shape, a.dtype) == (b.shape, b.dtype), what
    assert all(leaf.size == 0 for leaf in jax.tree_util.tree_leaves(outs[0][1]))  # the KL test carries nothing
    assert beta.dtype == dtype
    np.testing.assert_allclose(np.asarray(beta), [1.0, 0.4, 0.0], **tol(dtype))
