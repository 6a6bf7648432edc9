r"""The attack family (:mod:`jaxtvfc.attacks`) against its closed forms, in the closed loop of the
tiny family (:mod:`tests.tiny`: every kind is Params of one Config, so one compile serves them all).

* the deception formula (``eq:deception_attack``): inside agent i's window
  :math:`\hat x_i = \delta_i x_i + \Delta_i + r_i (t - t_s) - c_{ai}\xi_i`, outside it
  :math:`\hat x_i = x_i`, for each kind of the formula (additive, hybrid, unstable, U-hybrid,
  ramp), read off ``jaxtvfc.simulate``'s recorded GPS less its own GPS noise
  (``noise_gps`` x the ``gps`` channel of ``draw_noise``: the noise scaling too);
* ``check_kind`` refuses each new kind with its number left neutral; the attack-free twin sets the
  new numbers neutral; Params asking for structure the Config lacks are refused;
* random walk: the GPS bias is :math:`\sum_j q\sqrt{\Delta t}\,z_j` of its own ``walk`` stream
  from the onset (exact), and that stream leaves every measurement-noise draw unchanged;
* replay: inside the window the GPS is the agent's own position ``delay`` earlier (exact);
* stealthy drift: with a noise-free GPS the targeted statistic is ``stealth`` x threshold at every
  attacked step (the attacker's prediction is then exact), no alarm, and the bias grows along its
  direction; at the function level ``stealth_budget`` + ``stealth_step`` put every detector
  kind's statistic on its target (isotropic and general filter);
* dtypes (STYLE D19) of the attack functions. Under vmap and the batch engine the kinds run in
  ``tests/test_noise.py::test_batch_engine_draws_with_the_draw_key_rule`` (engine == simulate on
  this Config) and ``tests/test_engine_matrix.py`` (soa == vmap).
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import attacks, detector, estimator, noise
from jaxtvfc.config import Config
from jaxtvfc.defaults import default_params
from jaxtvfc.errors import ScenarioError
from tests import tiny
from tests.reference import kalman_np as kf

KEY = jr.key(7)


def _run(sc):
    """``jaxtvfc.simulate`` of a ``kinds`` variant, every step recorded, and the GPS less its own
    noise (``noise_gps`` x the ``gps`` channel ``draw_noise`` gives step k with the same key)."""
    res = jaxtvfc.simulate(sc, KEY, record_every=1)
    cfg, p = sc.config, sc.params
    z = jax.vmap(lambda k: noise.draw_noise(cfg, KEY, k, jnp.float64))(jnp.arange(cfg.n_steps))
    tr = {k: np.asarray(v) for k, v in res.trajectory._asdict().items()}
    tr["gps_clean"] = tr["gps"] - np.asarray(p.noise_gps) * np.asarray(z.gps)
    return tr, z, res.summary


@pytest.mark.parametrize("kind,number", [("random_walk", "walk"), ("replay", "delay"), ("stealthy_drift", "stealth")])
def test_new_kinds_need_their_numbers(kind, number):
    """A new kind with its number neutral would be no attack: refused naming the number."""
    with pytest.raises(ScenarioError, match=rf"attack\[0\]\.{number}"):
        jaxtvfc.make_scenario(attack=[dict(agent=1, kind=kind)])
    value = {"walk": 0.1, "delay": 0.5, "stealth": 0.5}[number]
    sc = jaxtvfc.make_scenario(attack=[dict(agent=1, kind=kind, **{number: value})])
    assert (sc.config.attack_walk, sc.config.replay_buffer > 0, sc.config.attack_stealth) == (
        kind == "random_walk", kind == "replay", kind == "stealthy_drift")


def test_attack_free_twin_neutralizes_the_new_numbers():
    sc = jaxtvfc.make_scenario(attack=[dict(agent=1, kind="custom", walk=0.1, delay=0.5, stealth=0.5,
                                            direction=[1.0, -2.0])])
    free = attacks.attack_free(sc.params)
    for f in ("attack_walk_intensity", "attack_delay", "attack_stealth_target"):
        assert f in attacks.ATTACK_FIELDS and np.all(np.asarray(getattr(free, f)) == 0.0)
    assert np.all(np.asarray(free.attack_stealth_dir) == 1.0)


def test_missing_structure_is_refused():
    """Params asking for a walk/replay/stealth the Config does not compile in raise (never silently none)."""
    sc = jaxtvfc.make_scenario(attack=[dict(agent=1, kind="additive", bias=[1.0, 0.0])])
    cfg = sc.config
    p = sc.params
    for field, value in (("attack_walk_intensity", 0.1), ("attack_delay", 0.5), ("attack_stealth_target", 0.5)):
        bad = p._replace(**{field: jnp.asarray(np.where(np.arange(6) == 0, value, 0.0))})
        with pytest.raises(ScenarioError, match=field):
            jaxtvfc.defaults.validate(cfg, bad)


# Agent 1's numbers (delta, Delta, r, c_a) per kind of the deception formula, window [0.07, 0.21) s.
_FORMULA = {
    "additive": dict(attack_bias=[0.8, -0.5]),
    "hybrid": dict(attack_scale=1.3, attack_bias=[-0.4, 0.2]),
    "unstable": dict(attack_ca=0.3),
    "u_hybrid": dict(attack_scale=1.2, attack_bias=[0.3, 0.1], attack_ca=0.35),
    "ramp": dict(attack_rate=[0.6, -0.3], attack_bias=[0.1, 0.0]),
}


@pytest.mark.parametrize("kind", tuple(_FORMULA))
def test_deception_formula_inside_the_window_and_the_truth_outside(kind):
    r"""``eq:deception_attack`` in the closed loop (the ``kinds`` member, cl_gain, noisy): agent 1's
    GPS less its noise is :math:`\delta x + \Delta + r(t - t_s) - c_a\xi` on :math:`[t_s, t_e)` and
    :math:`x` elsewhere; the other agents (attacks off) read their true positions. ``xi_nominal = 0``:
    the attacker's :math:`\xi` uses the current (tuned) gain, the one the recorded ``xi`` uses. The
    agents start 5 cm off their desired positions, so :math:`\xi` (the unstable term) is not small."""
    sc = tiny.scenario("kinds")
    N, n = sc.config.n_agents, sc.config.dim
    x0 = np.asarray(sc.params.x0) + 0.05 * np.cos(np.arange(N * n)).reshape(N, n)
    numbers = dict(attack_scale=1.0, attack_bias=[0.0, 0.0], attack_rate=[0.0, 0.0], attack_ca=0.0)
    numbers.update(_FORMULA[kind])
    row = lambda v, neutral: np.concatenate([np.broadcast_to(np.asarray(v, float), (1, n)),  # noqa: E731
                                             np.full((N - 1, n), neutral)])
    sc = jaxtvfc.with_params(
        sc, x0=x0, xhat0=x0, attack_on=[1.0, 0.0, 0.0, 0.0], attack_t_start=0.07, attack_t_end=0.21, attack_xi_nominal=0.0,
        attack_scale=[numbers["attack_scale"], 1.0, 1.0, 1.0], attack_bias=row(numbers["attack_bias"], 0.0),
        attack_rate=row(numbers["attack_rate"], 0.0), attack_ca=[numbers["attack_ca"], 0.0, 0.0, 0.0])
    tr, _, _ = _run(sc)
    x, t = tr["position"], tr["time"]
    inside = (t >= 0.07) & (t < 0.21)
    assert 0 < inside.sum() < len(t) and inside[-1] == 0  # the window opens and closes inside the run
    np.testing.assert_array_equal(tr["attack_active"][:, 0], inside.astype(float))
    delta, bias = numbers["attack_scale"], np.asarray(numbers["attack_bias"])
    want = delta * x[:, 0] + bias + np.outer(t - 0.07, numbers["attack_rate"]) - numbers["attack_ca"] * tr["xi"][:, 0]
    np.testing.assert_allclose(tr["gps_clean"][:, 0], np.where(inside[:, None], want, x[:, 0]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr["gps_clean"][:, 1:], x[:, 1:], rtol=0, atol=1e-12)
    assert np.linalg.norm(want - x[:, 0], axis=-1)[inside].min() > 1e-2  # the attack does move the reading


def test_random_walk_replay_and_stealthy_drift_in_the_closed_loop():
    """The ``kinds`` member with a noise-free GPS (``noise_gps = 0``, a Param): agent 1 additive,
    agent 2 random walk (q = 1), agent 3 replay (0.05 s), agent 4 stealthy drift (target 0.5, KL).

    * random walk: GPS - x = sum over attacked steps j <= k of q sqrt(dt) z_j, z the ``walk``
      channel of ``draw_noise`` (exact), zero before the onset;
    * replay: inside the window GPS(k) = x(k - 5) (round(0.05 / dt) steps), outside x(k);
    * stealthy drift: KL == 0.5 chi at every attacked step (beta = 0.5, GPS accepted, no alarm),
      the bias's component along its direction grows every step.
    """
    sc = jaxtvfc.with_params(tiny.scenario("kinds"), noise_gps=0.0)
    cfg, p = sc.config, sc.params
    tr, z, summary = _run(sc)
    x, gps, act = tr["position"], tr["gps"], tr["attack_active"]
    assert np.all(act[-1] == 1.0) and np.all(act[0] == 0.0)
    np.testing.assert_array_equal(gps[:, 0] - x[:, 0], act[:, :1] * np.asarray(p.attack_bias)[0])
    # random walk, agent 2
    q = float(p.attack_walk_intensity[1])
    a = act[:, 1:2]
    walk = a * np.cumsum(a * q * np.sqrt(cfg.dt) * np.asarray(z.walk)[:, 1], axis=0)
    np.testing.assert_allclose(gps[:, 1] - x[:, 1], walk, rtol=1e-12, atol=1e-15)
    assert np.abs(walk).max() > 0.1
    # replay, agent 3
    lag = round(float(p.attack_delay[2]) / cfg.dt)
    assert lag == 5 and cfg.replay_buffer > lag
    k = np.arange(cfg.n_steps)
    on = act[:, 2] > 0
    assert k[on].min() == 10
    np.testing.assert_array_equal(gps[on, 2], x[k[on] - lag, 2])
    np.testing.assert_array_equal(gps[~on, 2], x[~on, 2])
    # stealthy drift, agent 4
    on = act[:, 3] > 0
    target = float(p.attack_stealth_target[3]) * float(p.chi)
    np.testing.assert_allclose(tr["kl"][on, 3], target, rtol=1e-9)
    np.testing.assert_allclose(tr["beta"][on, 3], 1.0 - float(p.attack_stealth_target[3]), rtol=1e-9)
    assert np.all(tr["accepted"][:, 3]) and not bool(np.asarray(summary.detected)[3])
    e = np.asarray(p.attack_stealth_dir)[3] / np.linalg.norm(np.asarray(p.attack_stealth_dir)[3])
    along = (gps[:, 3] - x[:, 3]) @ e
    assert np.all(along[~on] == 0.0) and np.all(np.diff(along[on]) > 0), along
    sigma_gps = float(tiny.scenario("kinds").params.noise_gps[0])  # the GPS noise it hides in when noisy
    assert along[-1] > 20 * sigma_gps, (along[-1], sigma_gps)


@pytest.mark.parametrize("kind", ["kl", "nis", "nis_window", "cusum"])
def test_stealth_step_puts_each_detectors_statistic_on_its_target(kind):
    r"""``stealth_budget`` + ``stealth_step``: the bias step makes the innovation :math:`\sigma e`
    (along the unit direction e) and the detector's statistic of it exactly ``stealth`` x threshold,
    with the window's other W - 1 values (nis_window) or :math:`S_{k-1}` (cusum) taken off the
    budget; an agent that is not attacked keeps its bias. Random SPD prior and R, both filters."""
    rng = np.random.default_rng(3)
    target = np.array([0.3, 0.5, 0.8, 0.6])
    active = jnp.asarray([1.0, 1.0, 1.0, 0.0])
    for iso in (True, False):
        cfg = Config(n_agents=4, dim=2, edges=((0, 1), (1, 2), (2, 3)), isotropic_filter=iso,
                     detector=kind, detector_window=4, attack_stealth=True)
        R = 2e-7 * np.eye(2) if iso else kf.random_spd(rng, 2, scale=2e-7)
        p = default_params(cfg, R_gps=R, P0=R, chi=5.0, det_threshold=20.0, cusum_drift=0.5,
                           attack_stealth_target=target, attack_stealth_dir=rng.standard_normal((4, 2)))
        info = rng.uniform(1e6, 1e7, 4) if iso else np.linalg.inv(
            np.stack([kf.random_spd(rng, 2, scale=3e-7) for _ in range(4)]))
        prior = (jnp.asarray(rng.standard_normal((4, 2))), jnp.asarray(info))
        ds = detector.init_detector(cfg, p)
        ds = ds._replace(window=jnp.asarray(rng.uniform(0.0, 1.0, ds.window.shape)),
                         cusum=jnp.asarray(rng.uniform(0.0, 3.0, ds.cusum.shape)))
        clean = prior[0] + 1e-3 * jnp.asarray(rng.standard_normal((4, 2)))  # noise-free spoofed GPS
        drift0 = 1e-3 * jnp.asarray(rng.standard_normal((4, 2)))
        metric, budget = detector.stealth_budget(cfg, p, ds, prior)
        drift = attacks.stealth_step(cfg, p, drift0, clean + drift0 - prior[0], metric, budget, active)
        gps = clean + drift
        trial = estimator.eif_update_gps(cfg, p, *prior, gps)
        _, out = detector.detector_step(cfg, p, ds, prior, trial, gps)
        thr = 5.0 if kind == "kl" else 20.0
        stat = np.asarray(out.statistic)
        np.testing.assert_allclose(stat[:3], target[:3] * thr, rtol=1e-8, err_msg=f"iso={iso}")
        nu = np.asarray(gps - prior[0])[:3]
        e = np.asarray(p.attack_stealth_dir)[:3]
        cos = np.sum(nu * e, -1) / np.linalg.norm(nu, axis=-1) / np.linalg.norm(e, axis=-1)
        np.testing.assert_allclose(cos, 1.0, rtol=1e-9)
        np.testing.assert_array_equal(np.asarray(drift)[3], np.asarray(drift0)[3])
        assert np.all(np.asarray(budget) > 0)


def test_walk_stream_leaves_the_measurement_noise_unchanged():
    """The walk channel is drawn from its own key: with and without ``attack_walk`` every
    measurement-noise channel of ``draw_noise`` is bit-identical (and ``walk`` is None without it)."""
    cfg = tiny.scenario("kinds").config
    assert cfg.attack_walk and cfg.noise
    for k in (0, 7, 123):
        a = noise.draw_noise(cfg, KEY, k, jnp.float64)
        b = noise.draw_noise(cfg.replace(attack_walk=False), KEY, k, jnp.float64)
        assert b.walk is None and a.walk is not None and a.walk.shape == (cfg.n_agents, cfg.dim)
        for f in ("gps", "vel", "rel", "relvel", "relres"):
            np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
        assert not np.array_equal(np.asarray(a.walk), np.asarray(a.gps))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_attack_functions_preserve_dtype(dtype):
    """STYLE D19: ``attack_active``, ``deceive`` (with a replay source), ``init_attack``,
    ``walk_step``, ``replay_step`` and ``stealth_step`` keep f32 / f64 (jitted, tiny inputs)."""
    sc = tiny.scenario("kinds")
    cfg = sc.config
    p = jax.tree_util.tree_map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a,
                               sc.params)
    rng = np.random.default_rng(0)
    arr = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    x, xi, mu0 = (arr(rng.standard_normal((4, 2))) for _ in range(3))

    @jax.jit
    def chain(p, x, xi, mu0, t):
        st = attacks.init_attack(cfg, p)
        active = attacks.attack_active(p, t)
        buf, past = attacks.replay_step(cfg, p, st.replay, jnp.asarray(3), x)
        gps = attacks.deceive(p, t, x, xi, active, past)
        walk = attacks.walk_step(p, st.walk, active, xi, cfg.dt)
        drift = attacks.stealth_step(cfg, p, st.drift, mu0, arr(np.full(4, 2.0)), arr(np.full(4, 0.5)), active)
        return st, active, buf, past, gps, walk, drift

    out = chain(p, x, xi, mu0, arr(0.12))
    leaves = jax.tree_util.tree_leaves(out)
    assert len(leaves) == 9
    for leaf in leaves:
        assert leaf.dtype == dtype
        assert np.all(np.isfinite(np.asarray(leaf)))
    np.testing.assert_array_equal(np.asarray(out[1]), [1.0, 1.0, 1.0, 1.0])  # every window open at 0.12 s
