"""Stability metrics in-jit (issue 23): ``growth_rate``, ``growth_rate_se``, ``growth_points``,
``peak_error``, ``unstable``.

The arithmetic (the least-squares slope of ``ln e`` over the fit band, its standard error, which
steps enter the band) is checked on hand-made error series folded through the public
``metrics.metrics_step`` / ``metrics.finalize`` against NumPy. The physics through the closed loop:
the unstable attack ``x_hat = x - c_a xi`` makes the attacked agent's ``xi`` grow at
``lambda = sigma (kappa_g c_a - 1)`` (NOTES item 1). With ``kappa_f = 0`` (agents decoupled), a
stationary formation and the attacked agent started on the growing mode (``x~(0) = d``,
``v~(0) = lambda d``: no transient), its tracking error is ``|d| e^{lambda t}`` itself, so the
fitted exponent of a 30-step run must equal ``lambda`` up to the explicit step's O(dt lambda^2),
for growing and decaying cells alike. The horizon does not matter once the error has left the
band: more steps add no point to the fit.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

import jaxtvfc
from jaxtvfc import metrics
from tests import tiny

MEMBER = "2d_none_gen"  # mode none, no realism: the raw (attacked) GPS feeds the global term
DT = tiny.DT
FLOOR, CEILING, TOL = 0.02, 5.0, 0.1


@functools.partial(jax.jit, static_argnums=0)
def _fold(cfg, params, x_tilde, active, diverged):
    """``finalize`` of ``metrics_step`` over a hand-made tracking-error series (index 1, no alarm)."""
    K = x_tilde.shape[0]
    one = jnp.ones((), x_tilde.dtype)

    def body(m, xs):
        k, xt, act, dv = xs
        alarm = jnp.zeros((cfg.n_agents,), bool)
        return metrics.metrics_step(cfg, params, m, k, one, one, alarm, act, dv, xt), None

    ks = jnp.arange(K, dtype=jnp.int32)
    m, _ = lax.scan(body, metrics.init_metrics(cfg, params), (ks, x_tilde, active, diverged))
    return metrics.finalize(cfg, params, m, K)


def _series(K: int, lam: float, onset: int, e0: float = 0.01, seed: int = 0, jitter: float = 0.05):
    """Agent 2 attacked from step ``onset``: e = e0 exp(lam s) (1 + jitter z) along a fixed
    direction; the other agents' errors (~1e-3) stay below the band."""
    rng = np.random.default_rng(seed)
    t = np.arange(K) * DT
    s = t - onset * DT
    e = e0 * np.exp(lam * s) * (1.0 + jitter * rng.standard_normal(K))
    xt = 1e-3 * rng.standard_normal((K, 4, 2))
    xt[:, 1] = e[:, None] * np.array([0.6, 0.8])
    active = np.zeros((K, 4))
    active[onset:, 1] = 1.0
    return t, xt, active


def _params(onset: int):
    sc = tiny.scenario(MEMBER)
    on = np.array([0.0, 1.0, 0.0, 0.0])
    return sc.config, jaxtvfc.with_params(
        sc, attack_on=on, attack_t_start=np.full(4, onset * DT), attack_t_end=np.full(4, 1e9),
        growth_floor=FLOOR, growth_ceiling=CEILING, growth_tol=TOL, divergence_bound=1e6).params


def _summary(cfg, p, xt, active, diverged):
    f = functools.partial(jnp.asarray, dtype=jnp.float64)
    s = _fold(cfg, p, f(xt), f(active), jnp.asarray(diverged))
    return {k: np.asarray(v) for k, v in s._asdict().items()}


@pytest.mark.parametrize("lam, e0", [(15.0, 0.01), (-3.0, 1.0), (0.05, 0.1)])
def test_growth_rate_is_the_least_squares_slope_over_the_fit_band(lam, e0):
    """Slope, standard error and count of the fit over exactly the band's steps: inside the attack
    window, not diverged, floor <= e <= ceiling; ``unstable`` iff the slope > growth_tol."""
    K, onset = 60, 10
    t, xt, active = _series(K, lam, onset, e0)
    diverged = np.zeros(K, bool)
    diverged[45:] = True  # steps after a divergence leave the fit (and the peak)
    cfg, p = _params(onset)
    got = _summary(cfg, p, xt, active, diverged)
    e = np.linalg.norm(xt, axis=-1).max(axis=-1)
    fit = (active.max(axis=1) > 0) & ~diverged & (e >= FLOOR) & (e <= CEILING)
    assert 20 <= fit.sum() <= 35  # the band and the divergence cut the attack window's 50 steps
    s, y = t[fit] - onset * DT, np.log(e[fit])
    slope, icpt = np.polyfit(s, y, 1)
    resid = y - (slope * s + icpt)
    se = np.sqrt(np.sum(resid ** 2) / ((fit.sum() - 2) * np.sum((s - s.mean()) ** 2)))
    np.testing.assert_allclose(got["growth_rate"], slope, rtol=1e-9)
    np.testing.assert_allclose(got["growth_rate_se"], se, rtol=1e-7)
    assert got["growth_points"] == fit.sum()
    assert bool(got["unstable"]) == (slope > TOL)
    after = t >= onset * DT
    np.testing.assert_allclose(got["peak_error"], e[after & ~diverged].max(), rtol=1e-15)


def test_an_exact_exponential_fits_its_exponent_with_zero_error():
    K, onset = 60, 5
    t, xt, active = _series(K, 2.5, onset, jitter=0.0)
    cfg, p = _params(onset)
    got = _summary(cfg, p, xt, active, np.zeros(K, bool))
    np.testing.assert_allclose(got["growth_rate"], 2.5, rtol=1e-10)
    assert got["growth_rate_se"] < 1e-6 and bool(got["unstable"])


def test_fewer_than_three_points_fit_nothing():
    K, onset = 60, 10
    t, xt, active = _series(K, 4.0, onset)
    cfg, p = _params(onset)
    xt[:, 1] *= 1e-3  # below the floor everywhere but two steps
    xt[[20, 30], 1] = [0.03, 0.04]
    got = _summary(cfg, p, xt, active, np.zeros(K, bool))
    assert got["growth_points"] == 2 and got["growth_rate"] == 0.0 and got["growth_rate_se"] == 0.0
    assert not bool(got["unstable"])


def test_the_fit_does_not_depend_on_the_horizon_once_the_error_left_the_band():
    """The error passes the ceiling after step 41: 60 or 90 steps, and whatever the error does above
    the ceiling, the fit's numbers are the same."""
    cfg, p = _params(10)
    out = []
    for K in (60, 90):
        t, xt, active = _series(K, 20.0, 10, jitter=0.0)
        xt[60:, 1] *= np.linspace(1.0, 3.0, K - 60)[:, None]  # beyond step 60: only above the ceiling
        out.append(_summary(cfg, p, xt, active, np.zeros(K, bool)))
    for f in ("growth_rate", "growth_rate_se", "growth_points", "unstable"):
        np.testing.assert_array_equal(out[0][f], out[1][f], err_msg=f)
    assert out[0]["growth_points"] == 42 - 14  # steps 14 (the floor) to 41 (the ceiling)
    np.testing.assert_allclose(out[0]["growth_rate"], 20.0, rtol=1e-10)


# (kappa_g, c_a): growing and decaying cells; sigma = 1.2 I
GRID = [(2.0, 1.0), (2.0, 0.8), (1.0, 1.5), (1.5, 2.0), (2.5, 2.0), (0.5, 1.0), (1.0, 0.5), (0.8, 1.0)]
SIGMA = 1.2


def test_fitted_exponent_of_the_closed_loop_is_sigma_times_kappa_c_minus_one():
    """Through ``jaxtvfc.simulate`` (tiny member, 30 steps, noise off): growth_rate == lambda within
    dt lambda^2 / 2 + 3 se (the explicit step's bias), ``unstable`` iff lambda > growth_tol, and the
    peak error is the run's largest tracking error."""
    sc = tiny.scenario(MEMBER)
    z = jnp.zeros_like(sc.params.noise_gps)
    stationary = jaxtvfc.with_params(sc, traj_amplitude=jnp.zeros(2))
    h0 = np.asarray(jaxtvfc.simulate(stationary).trajectory.desired)[0]
    d = np.array([0.06, 0.08])
    for kg, ca in GRID:
        lam = SIGMA * (kg * ca - 1.0)
        x0 = h0.copy()
        x0[0] += d
        v0 = np.zeros((4, 2))
        v0[0] = lam * d  # on the growing (or decaying) mode: xi_1 = (lambda + kappa_g) x~_1
        q = jaxtvfc.with_params(
            stationary, noise_gps=z, noise_vel=z, noise_rel=z, noise_relvel=z,
            attack_on=[1.0, 0.0, 0.0, 0.0], attack_scale=1.0, attack_bias=0.0, attack_ca=[ca, 0.0, 0.0, 0.0],
            attack_t_start=0.0, attack_t_end=1e9, sigma=SIGMA * np.eye(2), kappa_f=0.0, kappa_g=kg,
            x0=x0, v0=v0, xhat0=x0, growth_floor=1e-3, growth_tol=TOL)
        res = jaxtvfc.simulate(q)
        s, tr = res.summary, res.trajectory
        err = np.linalg.norm(np.asarray(tr.position - tr.desired), axis=-1)
        assert np.max(err[:, 1:]) < 1e-12  # kappa_f = 0: the unattacked agents stay on their paths
        tol = DT * lam * lam / 2 + 3 * float(s.growth_rate_se)
        assert abs(float(s.growth_rate) - lam) <= tol, (kg, ca, float(s.growth_rate), lam, tol)
        assert float(s.growth_points) == 30
        assert bool(s.unstable) == (lam > TOL)
        np.testing.assert_allclose(float(s.peak_error), err.max(), rtol=1e-12)
