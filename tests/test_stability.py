"""Stability: the exact reference (``jaxtvfc.stability``) and the in-jit fit
(``growth_rate``, ``growth_rate_se``, ``growth_rate_lo``, ``growth_detect``, ``growth_points``,
``unstable``, ``peak_error``).

* The reference against independent forms: for delta = 1 the attacked agent's xi grows at
  sigma (kappa_g c_a - 1) for any graph, kappa_f and matrix sigma (the paper's Sec. III-B
  derivative); for kappa_f = 0 each agent is the 2x2 loop [[-k, 1], [-k s (delta - 1), s (k c - 1)]]
  (closed-form eigenvalues, boundary k c = delta); and the engine itself: two noise-free runs that
  differ only in the initial state differ by exactly (Phi + Gamma K)^k of the initial difference
  (the loop is affine, so the forcing cancels), for delta = 1 and delta != 1, matrix sigma, kappa_f > 0.
* The fit's arithmetic on hand-made error series through the public ``metrics_step``/``finalize``
  against NumPy: the levels, the top-three-decade fit set, the batch-means error, the lower bound,
  NaN where nothing was fitted, the detection floor.
* ``growth_rate`` of the closed loop (tiny member, 30 steps, noise off) against the exact sampled
  exponent, for delta = 1 and delta != 1, with a forced transient from a bias and an off-mode start.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from scipy import stats

import jaxtvfc
from jaxtvfc import metrics, stability
from tests import tiny

MEMBER = "2d_none_gen"  # mode none, no realism: the raw (attacked) GPS feeds the global term
DT = tiny.DT


# --------------------------------------------------------------------------- the exact reference

def _graph(N=5):
    edges = [(0, 1), (1, 2), (2, 3), (3, 4), (4, 0), (0, 2)]
    w = np.array([1.0, 0.7, 1.3, 0.9, 1.1, 0.5])
    L = np.zeros((N, N))
    for (a, b), x in zip(edges, w):
        L[a, b] -= x
        L[b, a] -= x
        L[a, a] += x
        L[b, b] += x
    return L


SIGMA_M = np.array([[1.3, 0.4], [0.4, 0.8]])  # symmetric PD, eigenvalues 1.52, 0.58


@pytest.mark.parametrize("kg, ca", [(2.0, 3.0), (1.5, 4.0), (3.0, 2.5)])
def test_delta_one_exponent_is_sigma_times_kappa_c_minus_one_for_any_graph_and_matrix_sigma(kg, ca):
    """delta = 1: xi_i' = sigma (kg c - 1) xi_i exactly, so the largest exponent is
    lambda_max(sigma) (kg c - 1) whenever that exceeds the stable modes (here it does)."""
    L = _graph()
    on = np.array([0, 1, 0, 0, 0])
    U_x, U_v = stability.closed_loop_gain(L, SIGMA_M, kg, 1.7, 1.0, ca, on)
    lam = np.linalg.eigvalsh(SIGMA_M).max() * (kg * ca - 1.0)
    np.testing.assert_allclose(stability.continuous_exponent(U_x, U_v), lam, rtol=1e-9)
    # the sampled exponent tends to the continuous one as dt -> 0, at O(dt)
    gaps = [abs(stability.sampled_exponent(U_x, U_v, dt) - lam) for dt in (1e-2, 1e-3)]
    assert gaps[1] < gaps[0] / 5 and gaps[1] < 1e-2 * lam


@pytest.mark.parametrize("delta, kg, ca, s", [(2.0, 2.0, 1.2, 1.0), (0.5, 1.0, 0.8, 1.3), (3.0, 0.7, 5.0, 0.9)])
def test_kappa_f_zero_reduces_to_the_two_by_two_loop_of_each_agent(delta, kg, ca, s):
    L = _graph()
    on = np.array([1, 0, 0, 0, 0])
    U_x, U_v = stability.closed_loop_gain(L, s, kg, 0.0, delta, ca, on)
    # per agent: x' = -k x + xi, xi' = -k s (delta - 1) x + s (k c - 1) xi
    B = np.array([[-kg, 1.0], [-kg * s * (delta - 1.0), s * (kg * ca - 1.0)]])
    want = max(np.linalg.eigvals(B).real.max(), -s, -kg)  # unattacked agents: xi' = -s xi, x' = -k x + xi
    np.testing.assert_allclose(stability.continuous_exponent(U_x, U_v), want, rtol=1e-9, atol=1e-12)


def test_boundary_at_kappa_f_zero_is_kappa_c_equal_delta():
    """det = k s (delta - k c): the loop turns unstable at k c = delta (the trace stays negative
    there for these gains), found by the root finder to 1e-9."""
    sc = tiny.scenario(MEMBER)
    q = jaxtvfc.with_params(sc, kappa_f=0.0, kappa_g=2.0, sigma=np.eye(2), attack_on=[1.0, 0.0, 0.0, 0.0],
                            attack_ca=[1.0, 0.0, 0.0, 0.0], actuator_tau=0.0)
    for delta in (0.5, 1.0, 2.0):
        np.testing.assert_allclose(stability.boundary(q, delta, sampled=False), delta, rtol=1e-9)


def test_unsupported_loops_are_refused_with_their_reason():
    with pytest.raises(ValueError, match="mode 'cl_gain'"):
        stability.scenario_exponents(tiny.scenario("2d_cl_gain_gen"))
    with pytest.raises(ValueError, match="latency_steps|sense_every|command_every|actuator_tau"):
        stability.scenario_exponents(tiny.scenario("2d_none_iso_real"))


def _two_runs(delta, ca, kappa_f):
    sc = tiny.scenario(MEMBER)
    z = jnp.zeros_like(sc.params.noise_gps)
    h0 = np.asarray(jaxtvfc.simulate(sc).trajectory.desired)[0]
    rng = np.random.default_rng(3)
    dx, dv = 1e-3 * rng.standard_normal((4, 2)), 1e-3 * rng.standard_normal((4, 2))
    base = dict(noise_gps=z, noise_vel=z, noise_rel=z, noise_relvel=z, attack_on=[1.0, 0.0, 1.0, 0.0],
                attack_scale=[delta, 1.0, 1.0, 1.0], attack_ca=[ca, 0.0, 0.5, 0.0], attack_t_start=0.0,
                attack_t_end=1e9, sigma=SIGMA_M, kappa_f=kappa_f, kappa_g=[2.0, 1.5, 2.5, 1.0])
    out = []
    for x0, v0 in ((h0, np.zeros((4, 2))), (h0 + dx, dv)):
        q = jaxtvfc.with_params(sc, x0=x0, v0=v0, xhat0=x0, **base)
        out.append(np.asarray(jaxtvfc.simulate(q).trajectory.position))
    return q, out[1] - out[0], np.concatenate([dx.reshape(-1), dv.reshape(-1)])


@pytest.mark.parametrize("delta, ca", [(1.0, 3.0), (2.0, 1.5), (0.5, 0.8)])
def test_the_engine_loop_is_phi_plus_gamma_k(delta, ca):
    """Noise off, every attack on from t = 0 (agents 1 and 3, different c_a), matrix sigma, kappa_f > 0:
    the difference of two runs is M^k d0 with M = Phi + Gamma [U_x U_v] (agent-major states)."""
    q, diff, d0 = _two_runs(delta, ca, 1.3)
    cfg, p = q.config, q.params
    L = stability._laplacian(cfg, p.edge_weights)
    U_x, U_v = stability.closed_loop_gain(L, np.asarray(p.sigma), np.asarray(p.kappa_g), float(p.kappa_f),
                                          np.asarray(p.attack_scale), np.asarray(p.attack_ca),
                                          np.asarray(p.attack_on))
    m = U_x.shape[0]
    eye = np.eye(m)
    M = (np.block([[eye, DT * eye], [np.zeros((m, m)), eye]])
         + np.vstack([0.5 * DT * DT * eye, DT * eye]) @ np.hstack([U_x, U_v]))
    z = d0.copy()
    for k in range(diff.shape[0]):
        np.testing.assert_allclose(diff[k].reshape(-1), z[:m], rtol=0, atol=1e-11 * max(1.0, np.abs(z).max()))
        z = M @ z
    ex = stability.scenario_exponents(q)
    np.testing.assert_allclose(ex.sampled, np.log(np.abs(np.linalg.eigvals(M)).max()) / DT, rtol=1e-12)


# --------------------------------------------------------------------------- the fit's arithmetic

@functools.partial(jax.jit, static_argnums=(0, 5))
def _fold(cfg, params, x_tilde, active, diverged, K):
    """``finalize`` of ``metrics_step`` over a hand-made tracking-error series (index 1, no alarm)."""
    one = jnp.ones((), x_tilde.dtype)

    def body(m, xs):
        k, xt, act, dv = xs
        alarm = jnp.zeros((cfg.n_agents,), bool)
        return metrics.metrics_step(cfg, params, m, k, one, one, alarm, act, dv, xt), None

    ks = jnp.arange(K, dtype=jnp.int32)
    m, _ = lax.scan(body, metrics.init_metrics(cfg, params), (ks, x_tilde, active, diverged))
    return metrics.finalize(cfg, params, m, K)


def _series(K, lam, onset, e0=0.01, seed=0, jitter=0.05):
    rng = np.random.default_rng(seed)
    t = np.arange(K) * DT
    e = e0 * np.exp(lam * (t - onset * DT)) * (1.0 + jitter * rng.standard_normal(K))
    xt = 1e-6 * rng.standard_normal((K, 4, 2))
    xt[:, 1] = e[:, None] * np.array([0.6, 0.8])
    active = np.zeros((K, 4))
    active[onset:, 1] = 1.0
    return t, xt, active


def _summary(K, xt, active, diverged, floor, ceiling, onset):
    sc = tiny.scenario(MEMBER)
    p = jaxtvfc.with_params(sc, attack_on=np.array([0.0, 1.0, 0.0, 0.0]), attack_t_start=np.full(4, onset * DT),
                            attack_t_end=np.full(4, 1e9), growth_floor=floor, growth_ceiling=ceiling,
                            divergence_bound=1e6).params
    f = functools.partial(jnp.asarray, dtype=jnp.float64)
    s = _fold(sc.config, p, f(xt), f(active), jnp.asarray(diverged), K)
    return {k: np.asarray(v) for k, v in s._asdict().items()}


def _numpy_fit(t, e, mask, floor, ceiling, onset, K):
    """The module docstring's fit in NumPy: levels, top-3-decade selection, batch means, t bound."""
    lo, width = np.log(floor), (np.log(ceiling) - np.log(floor)) / metrics.GROWTH_LEVELS
    y = np.log(e)
    lev = np.clip(np.floor((y - lo) / width), 0, metrics.GROWTH_LEVELS - 1)
    top = lev[mask].max()
    span = np.ceil(3 * np.log(10) / width - 1e-9)
    sel = mask & (lev > top - span)
    s = t - onset * DT
    rate = np.polyfit(s[sel], y[sel], 1)[0]
    bs = [np.polyfit(s[sel & (lev == j)], y[sel & (lev == j)], 1)[0] for j in np.unique(lev[sel])
          if (sel & (lev == j)).sum() >= 3]
    m = len(bs)
    se = np.std(bs, ddof=1) / np.sqrt(m)
    return rate, se, rate - stats.t.ppf(0.975, m - 1) * se, sel.sum()


def test_growth_rate_fits_the_top_three_decades_with_a_batch_means_error():
    """floor 1e-3, ceiling 1e5 (16 levels of 0.72 in ln e); an exponential with 5 % jitter from 1e-3
    past 1e5: the fit set is the top levels within 3 decades, the slope, the batch-means se over those
    levels and the t lower bound are NumPy's; steps after a divergence leave the fit."""
    K, onset, floor, ceiling = 120, 10, 1e-3, 1e5
    t, xt, active = _series(K, 12.0, onset, e0=1e-3, jitter=0.05)
    diverged = np.zeros(K, bool)
    diverged[110:] = True
    got = _summary(K, xt, active, diverged, floor, ceiling, onset)
    e = np.linalg.norm(xt, axis=-1).max(axis=-1)
    mask = (active.max(axis=1) > 0) & ~diverged & (e >= floor) & (e <= ceiling)
    rate, se, lo, n = _numpy_fit(t, e, mask, floor, ceiling, onset, K)
    assert n < mask.sum()  # the low decades are left out
    np.testing.assert_allclose(got["growth_rate"], rate, rtol=1e-9)
    np.testing.assert_allclose(got["growth_rate_se"], se, rtol=1e-7)
    np.testing.assert_allclose(got["growth_rate_lo"], lo, rtol=1e-7)
    assert got["growth_points"] == n and bool(got["unstable"]) == (lo > 0)
    after = t >= onset * DT
    np.testing.assert_allclose(got["peak_error"], e[after & ~diverged].max(), rtol=1e-15)
    # detection floor: ln(floor r^2 / e(t_a)) / (T - t_a)
    width = np.log(ceiling / floor) / metrics.GROWTH_LEVELS
    want = max(np.log(floor) + 2 * width - np.log(e[onset]), 0.0) / (K * DT - onset * DT)
    np.testing.assert_allclose(got["growth_detect"], want, rtol=1e-9)


def test_a_bounded_error_is_not_called_unstable_and_no_fit_is_nan():
    K, onset = 120, 10
    # rises like a forced response 1 - exp(-t) to 2 m and stays: positive early slopes, then flat
    t = np.arange(K) * DT
    e = 2.0 * (1.0 - np.exp(-8.0 * np.clip(t - onset * DT, 0.0, None))) + 1e-4
    xt = np.zeros((K, 4, 2))
    xt[:, 1, 0] = e
    active = np.zeros((K, 4))
    active[onset:, 1] = 1.0
    got = _summary(K, xt, active, np.zeros(K, bool), 1e-2, 1e4, onset)
    assert np.isfinite(got["growth_rate"]) and not bool(got["unstable"])
    small = _summary(K, 1e-3 * xt, active, np.zeros(K, bool), 1e-2, 1e4, onset)
    for f in ("growth_rate", "growth_rate_se", "growth_rate_lo"):
        assert np.isnan(small[f]), f
    assert small["growth_points"] == 0 and not bool(small["unstable"]) and small["growth_detect"] > 0


# --------------------------------------------------------------------------- the closed loop

STUDY_CELLS = [(1.0, 1.0), (2.0, 1.0), (2.0, 2.0), (0.5, 0.8)]


def test_growth_rate_of_the_closed_loop_is_the_exact_sampled_exponent():
    """The unstable study's base (its own Config: the 30 s after onset the error needs to cross the
    band; one compile, ~5 s), seed 0, noise on, U-hybrid cells with the study's bias [-2, -2]: the
    fit matches the exact sampled exponent to 0.1 %, the 95 % interval is finite, and the old band
    [0.05, 1e4] m (the whole band, forced transient inside) would be > 0.5 % off for delta != 1."""
    sc = jaxtvfc.load_scenario(jaxtvfc.io.scenario_file("studies/base_unstable.toml"))
    for delta, ca in STUDY_CELLS:
        bias = np.zeros((6, 2))
        if delta != 1.0:
            bias[0] = -2.0
        kw = dict(attack_scale=[delta] + [1.0] * 5, attack_ca=[ca] + [0.0] * 5, attack_bias=bias)
        q = jaxtvfc.with_params(sc, **kw)
        ex = stability.scenario_exponents(q)
        s = jaxtvfc.simulate(q, seed=0, record_every=0).summary
        rate = float(s.growth_rate)
        assert abs(rate - ex.sampled) <= 1e-3 * ex.sampled, (delta, ca, rate, ex)
        assert float(s.growth_rate_lo) < rate and bool(s.unstable)
        if delta != 1.0:
            old = jaxtvfc.with_params(sc, growth_ceiling=1e4, **kw)
            # growth_ceiling 1e4 over 16 levels: 3 decades are ~all of it (the earlier fit)
            r_old = float(jaxtvfc.simulate(old, seed=0, record_every=0).summary.growth_rate)
            assert abs(r_old - ex.sampled) > 0.005 * ex.sampled, (delta, ca, r_old, ex)


def test_sweep_columns_are_each_rows_exact_exponents():
    """The host-side sweep columns (``metrics = ["growth_exact", "growth_exact_ct"]``): per row the
    reference of that row's numbers (a batched kappa_g and c_a, shared graph), NaN for a loop the
    reference does not cover; a spec may ask for them."""
    sc = tiny.scenario(MEMBER)
    p = jaxtvfc.with_params(sc, attack_on=[1.0, 0.0, 0.0, 0.0], attack_ca=[2.0, 0.0, 0.0, 0.0]).params
    leaves = {k: np.asarray(v) for k, v in p._asdict().items()}
    kg = np.array([[2.0, 1.5, 2.0, 2.5], [1.0, 1.0, 1.0, 1.0], [2.0, 1.5, 2.0, 2.5]])
    ca = np.array([[2.0, 0, 0, 0], [0.5, 0, 0, 0], [2.0, 0, 0, 0]])
    leaves.update(kappa_g=kg, attack_ca=ca)
    cols = stability.sweep_columns(sc.config, leaves, 3, {"kappa_g", "attack_ca"}, ("growth_exact", "growth_exact_ct"))
    for r in range(3):
        ex = stability.scenario_exponents((sc.config, p._replace(kappa_g=jnp.asarray(kg[r]), attack_ca=jnp.asarray(ca[r]))))
        assert cols["growth_exact"][r] == ex.sampled and cols["growth_exact_ct"][r] == ex.continuous
    assert cols["growth_exact"][0] > 0 > cols["growth_exact"][1]
    other = tiny.scenario("2d_cl_gen")
    assert np.isnan(stability.sweep_columns(other.config, leaves, 3, {"kappa_g"}, ("growth_exact",))["growth_exact"]).all()
    assert stability.sweep_columns(sc.config, leaves, 3, set(), ("growth_rate",)) == {}
    from jaxtvfc.sweep.spec import METRICS

    assert set(stability.SWEEP_COLUMNS) <= set(METRICS)


@pytest.mark.slow
def test_per_run_intervals_cover_the_exact_exponent_over_fresh_seeds():
    """Coverage: 3 unstable points (delta = 1, 2, 0.5) x 16 fresh seeds (2000..2015, used nowhere
    else) on the study base: the per-run 95 % interval growth_rate +- (growth_rate - growth_rate_lo)
    contains the exact sampled exponent in >= 90 % of the runs (measured on 64 other seeds x 10
    points: 99.8 %, results/studies/REPORT.md), and the test calls every run unstable."""
    sc = jaxtvfc.load_scenario(jaxtvfc.io.scenario_file("studies/base_unstable.toml"))
    hits, n = 0, 0
    for delta, ca in ((1.0, 0.75), (2.0, 1.0), (0.5, 1.0)):
        bias = np.zeros((6, 2))
        if delta != 1.0:
            bias[0] = -2.0
        q = jaxtvfc.with_params(sc, attack_scale=[delta] + [1.0] * 5, attack_ca=[ca] + [0.0] * 5, attack_bias=bias)
        ex = stability.scenario_exponents(q).sampled
        for seed in range(2000, 2016):
            s = jaxtvfc.simulate(q, seed=seed, record_every=0).summary
            r, lo = float(s.growth_rate), float(s.growth_rate_lo)
            hits += int(lo <= ex <= 2 * r - lo)
            n += 1
            assert bool(s.unstable)
    assert hits / n >= 0.9, (hits, n)
