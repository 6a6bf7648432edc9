"""Closed-loop theory: Theorem 1 (xi decay), local-only / global-only limits, unstable threshold."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import jaxtvfc


def _scenario(duration=4.0, dt=0.01, mode="none", gains=None, attack=(), offset_seed=0, **extra):
    rng = np.random.default_rng(offset_seed)
    base = dict(
        scenario=dict(duration=duration, dt=dt, mode=mode, noise=False, record_every=1),
        gains=gains or dict(kappa_f=2.0, kappa_g=2.0, sigma=[[1.0, 0.3], [0.0, 0.6]]),
        formation=dict(keyframes=[dict(shape="hexagon", reach=0.0, leave=1.0), dict(shape="rectangle", reach=2.5)]),
        attack=list(attack),
    )
    sc0 = jaxtvfc.make_scenario(**base)
    x0 = np.asarray(sc0.params.x0) + 0.3 * rng.standard_normal(np.shape(sc0.params.x0))
    v0 = np.asarray(sc0.params.v0) + 0.2 * rng.standard_normal(np.shape(sc0.params.v0))
    base["initial"] = dict(x0=x0.tolist(), v0=v0.tolist())
    base.update(extra)
    return jaxtvfc.make_scenario(**base)


def _xi_error(dt, sigma=None):
    sc = _scenario(dt=dt) if sigma is None else _scenario(
        dt=dt, gains=dict(kappa_f=2.0, kappa_g=2.0, sigma=sigma))
    tr = jaxtvfc.simulate(sc).trajectory
    t = np.asarray(tr.time)
    xi = np.asarray(tr.xi)
    sigma = np.asarray(sc.params.sigma)  # (N, n, n): sigma_fi of agent i
    pred = np.stack([
        np.stack([scipy.linalg.expm(-sigma[i] * s) @ xi[0, i] for i in range(xi.shape[1])]) for s in t
    ])
    return np.max(np.abs(xi - pred)) / np.max(np.abs(xi[0]))


# One sigma_fi per agent (eq:control:input): non-symmetric, different speeds.
SIGMA_PER_AGENT = [
    [[1.0, 0.3], [0.0, 0.6]],
    [[0.5, 0.0], [0.2, 1.5]],
    [[2.0, -0.3], [0.3, 2.0]],
    [[0.8, 0.0], [0.0, 0.8]],
    [[1.2, 0.4], [-0.1, 0.7]],
    [[0.4, 0.1], [0.1, 0.9]],
]


@pytest.mark.slow  # 12 s in the measured default run: out of the few-minute suite
def test_theorem1_holds_per_agent_with_one_sigma_per_agent():
    """eq:dxi:cls with sigma_fi per agent: xi_i(t) = expm(-sigma_fi t) xi_i(0), first order in dt."""
    e1, e2 = _xi_error(0.01, SIGMA_PER_AGENT), _xi_error(0.005, SIGMA_PER_AGENT)
    assert e2 < 2e-2
    assert 1.7 < e1 / e2 < 2.3


def test_per_agent_sigma_equal_to_one_matrix_is_bit_identical():
    """sigma given once (shared) and as N equal per-agent matrices: the same run, bit for bit."""
    one = [[1.0, 0.3], [0.0, 0.6]]
    a = jaxtvfc.simulate(_scenario(gains=dict(kappa_f=2.0, kappa_g=2.0, sigma=one)))
    b = jaxtvfc.simulate(_scenario(gains=dict(kappa_f=2.0, kappa_g=2.0, sigma=[one] * 6)))
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_per_agent_sigma_forms_load_and_mismatch_is_refused():
    """Scalar, n-vector (diagonal), n x n, or one per agent; a wrong count names the field."""
    eye = np.eye(2)
    for value, want in (
        (0.5, 0.5 * eye), ([1.0, 2.0], np.diag([1.0, 2.0])), ([[1.0, 0.1], [0.0, 1.0]], [[1.0, 0.1], [0.0, 1.0]]),
    ):
        sig = np.asarray(jaxtvfc.make_scenario(gains=dict(sigma=value)).params.sigma)
        assert sig.shape == (6, 2, 2)
        np.testing.assert_array_equal(sig, np.broadcast_to(want, (6, 2, 2)))
    per = [[[float(i + 1), 0.0], [0.0, 1.0]] for i in range(6)]
    sig = np.asarray(jaxtvfc.make_scenario(gains=dict(sigma=per)).params.sigma)
    np.testing.assert_array_equal(sig[:, 0, 0], np.arange(1, 7))
    scalars = np.asarray(jaxtvfc.make_scenario(gains=dict(sigma=[1, 2, 3, 4, 5, 6])).params.sigma)
    np.testing.assert_array_equal(scalars[:, 1, 1], np.arange(1, 7))  # N scalars: s_i I per agent
    with pytest.raises(jaxtvfc.ScenarioError) as info:
        jaxtvfc.make_scenario(gains=dict(sigma=per[:4]))
    assert info.value.field == "gains.sigma"
    bad = [row for row in per]
    bad[2] = [[-1.0, 0.0], [0.0, 1.0]]
    with pytest.raises(jaxtvfc.ScenarioError) as info:
        jaxtvfc.make_scenario(gains=dict(sigma=bad))
    assert info.value.field == "gains.sigma" and "agent 3" in info.value.message


@pytest.mark.slow  # 6 s in the measured default run: out of the few-minute suite
def test_theorem1_xi_follows_expm_and_error_is_first_order_in_dt():
    """eq:dxi:cls: xi(t) = expm(-sigma t) xi(0) with exact GPS; ZOH error shrinks ~linearly in dt."""
    e1, e2, e3 = _xi_error(0.02), _xi_error(0.01), _xi_error(0.005)
    assert e3 < 2e-2
    assert 1.7 < e1 / e2 < 2.3 and 1.7 < e2 / e3 < 2.3


@pytest.mark.slow  # 4 s in the measured default run: out of the few-minute suite
def test_local_only_reaches_consensus_on_tracking_error():
    """kappa_g = 0: the local formation is reached (x~_i -> common value), global offset remains."""
    sc = _scenario(duration=12.0, gains=dict(kappa_f=2.0, kappa_g=0.0, sigma=1.0))
    tr = jaxtvfc.simulate(sc).trajectory
    xt = np.asarray(tr.position - tr.desired)
    spread_end = np.max(np.abs(xt[-1] - xt[-1].mean(axis=0)))
    spread_start = np.max(np.abs(xt[0] - xt[0].mean(axis=0)))
    assert spread_end < 1e-3 * spread_start
    assert np.linalg.norm(xt[-1].mean(axis=0)) > 1e-2  # no global tracking without kappa_g


@pytest.mark.slow  # 4 s in the measured default run: out of the few-minute suite
def test_global_only_decouples_agents():
    """kappa_f = 0: perturbing agent 1 leaves every other agent exactly on its desired path."""
    sc = jaxtvfc.make_scenario(
        scenario=dict(duration=3.0, noise=False, record_every=1),
        gains=dict(kappa_f=0.0, kappa_g=2.0, sigma=1.0),
    )
    base = np.asarray(jaxtvfc.simulate(sc).trajectory.position)
    x0 = np.asarray(sc.params.x0).copy()
    x0[0] += [0.5, -0.3]
    tr = jaxtvfc.simulate(jaxtvfc.with_params(sc, x0=x0, xhat0=x0)).trajectory
    pos = np.asarray(tr.position)
    assert np.max(np.abs(pos[:, 1:] - base[:, 1:])) < 1e-12
    err = np.linalg.norm(pos - np.asarray(tr.desired), axis=-1)
    assert err[0, 0] > 0.5 and err[-1, 0] < 0.15 * err[0, 0]


@pytest.mark.slow  # 6 s in the measured default run: out of the few-minute suite
def test_index_is_one_on_the_desired_motion_and_below_one_off_it():
    sc = jaxtvfc.make_scenario(scenario=dict(duration=1.0, noise=False, record_every=1))
    tr = jaxtvfc.simulate(sc).trajectory
    assert np.min(np.asarray(tr.index)) > 0.995  # O(dt) ZOH bias only (NOTES item 11)
    p = sc.params
    idx = jaxtvfc.metrics.performance_index(sc.config, p, jnp.ones((6, 2), p.x0.dtype) * 0.1)
    # all agents shifted alike: e_bar = 0, I = vartheta / (vartheta + alpha * 6 * 0.1 sqrt 2)
    assert float(idx) == pytest.approx(10.0 / (10.0 + 5.0 * 6 * 0.1 * np.sqrt(2.0)), rel=1e-12)


def _log_xi_slope(c_a, kappa_g=2.0, duration=3.0):
    sc = _scenario(
        duration=duration,
        gains=dict(kappa_f=2.0, kappa_g=kappa_g, sigma=1.0),
        attack=[dict(agent=4, kind="unstable", c_a=c_a, t_start=0.5)],
    )
    tr = jaxtvfc.simulate(sc).trajectory
    t = np.asarray(tr.time)
    xi4 = np.linalg.norm(np.asarray(tr.xi)[:, 3], axis=-1)
    ok = (t > 0.7) & ~np.asarray(tr.diverged) & (xi4 < 1e5)
    slope = np.polyfit(t[ok], np.log(xi4[ok]), 1)[0]
    return slope, jaxtvfc.simulate(sc).summary


@pytest.mark.slow  # 6 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("c_a", [0.25, 0.45, 1.0, 2.0])
def test_unstable_attack_growth_rate_is_sigma_times_kappa_c_minus_one(c_a):
    """Unstable attack x - c_a xi: d log|xi_4|/dt = sigma (kappa_g c_a - 1) (NOTES item 1)."""
    slope, _ = _log_xi_slope(c_a)
    expected = 1.0 * (2.0 * c_a - 1.0)
    assert slope == pytest.approx(expected, rel=0.03, abs=0.02)


@pytest.mark.slow  # 5 s in the measured default run: out of the few-minute suite
def test_unstable_attack_diverges_iff_kappa_c_above_one():
    """Above the threshold the run is flagged diverged with finite metrics; below it stays bounded."""
    sc_hi = _scenario(
        duration=6.0,
        gains=dict(kappa_f=2.0, kappa_g=2.0, sigma=1.0),
        attack=[dict(agent=4, kind="unstable", c_a=5.0, t_start=0.5)],
        metrics=dict(divergence_bound=1e3),
    )
    sc_lo = _scenario(
        duration=6.0,
        gains=dict(kappa_f=2.0, kappa_g=2.0, sigma=1.0),
        attack=[dict(agent=4, kind="unstable", c_a=0.4, t_start=0.5)],
        metrics=dict(divergence_bound=1e3),
    )
    hi, lo = jaxtvfc.simulate(sc_hi), jaxtvfc.simulate(sc_lo)
    assert bool(hi.summary.diverged) and not bool(lo.summary.diverged)
    for leaf in jax.tree_util.tree_leaves(hi):
        assert np.all(np.isfinite(np.asarray(leaf, dtype=float)))
    idx = np.asarray(hi.trajectory.index)
    div = np.asarray(hi.trajectory.diverged)
    assert np.all(idx[div] == 0.0)
    assert float(hi.summary.min_index) == 0.0 and not bool(hi.summary.recovered)
    err = np.linalg.norm(np.asarray(lo.trajectory.position - lo.trajectory.desired), axis=-1)
    assert err[-1].max() < err[0].max()


@pytest.mark.slow  # 9 s in the measured default run: out of the few-minute suite
def test_cl_contains_the_unstable_attack():
    """With the resilient estimator in the loop (mode cl) the same attack stays bounded."""
    sc = _scenario(
        duration=6.0,
        mode="cl",
        gains=dict(kappa_f=2.0, kappa_g=2.0, sigma=1.0),
        attack=[dict(agent=4, kind="unstable", c_a=5.0, t_start=2.0)],
        estimator=dict(chi=5.0),
        scenario=dict(duration=6.0, mode="cl", noise=True, record_every=1),
    )
    res = jaxtvfc.simulate(sc)
    assert not bool(res.summary.diverged)
    assert float(res.summary.min_index) > 0.5
