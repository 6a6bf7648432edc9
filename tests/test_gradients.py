"""Gradients: ``vmap(grad)`` of the closed loop's step equals the per-item grad, and
``check_grads`` (fwd and rev, f64) passes on each smooth step function.

Every objective of ``jaxtvfc.sensitivity`` (whole runs through the public kernel) against central
differences, forward and reverse mode, is ``tests/test_sensitivity.py``.
"""

import functools

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jax.test_util import check_grads

import jaxtvfc
from jaxtvfc import attacks, controller, detector, dynamics, estimator, metrics
from jaxtvfc.noise import draw_noise
from tests import tiny

MEMBER = "2d_none_gen"
VMAPPED = "2d_cl_gain_iso"  # estimator, detector and tuning in the loop


def _member():
    sc = tiny.scenario(MEMBER)
    return jaxtvfc.with_params(sc, attack_ca=[0.2, 0.0, 0.3, 0.0])  # the u_hybrid numbers of both attacks


def _step_loss(cfg, state, noise, p, scale, kappa_f, chi):
    """A scalar of one whole ``sim_step`` (system, twin, detector, tuning, metrics) w.r.t. numbers."""
    q = p._replace(attack_scale=scale, kappa_f=kappa_f, chi=chi)
    new, out = jaxtvfc.sim_step(cfg, q, state, noise)
    return (jnp.sum(new.system.position ** 2) + jnp.sum(new.system.kappa_g) + jnp.sum(out.beta)
            + new.metrics.restoration.cum_loss + jnp.sum(new.system.eif.position) + jnp.sum(jnp.log1p(out.kl)))


def test_grad_under_vmap_equals_per_item_grad():
    """vmap(grad) of one step of the resilient loop (cl_gain) == the per-item grad; the
    unattacked agents' attack numbers have no effect at all."""
    sc = tiny.scenario(VMAPPED)
    cfg, p = sc.config, sc.params
    key = jr.key(1)
    st = jaxtvfc.init_sim(cfg, p)
    step = jax.jit(jaxtvfc.sim_step, static_argnums=0)
    for k in range(9):  # into both attack windows (onsets 0.05 and 0.08 s); the filter, detector and tuning have state
        st, _ = step(cfg, p, st, draw_noise(cfg, key, k, p.x0.dtype))
    noise = draw_noise(cfg, key, 9, p.x0.dtype)
    grad = jax.grad(functools.partial(_step_loss, cfg, st, noise, p), argnums=(0, 1, 2))
    xs = (jnp.stack([p.attack_scale * s for s in (0.9, 1.0, 1.1)]), jnp.asarray([1.5, 1.2, 1.8]),
          jnp.asarray([5.0, 3.0, 50.0]))
    batched = jax.jit(jax.vmap(grad))(*xs)
    single = jax.jit(grad)
    for i in range(3):
        one = single(xs[0][i], xs[1][i], xs[2][i])
        for a, b in zip(batched, one):
            np.testing.assert_allclose(a[i], b, rtol=1e-10, atol=1e-14)
    assert np.all(np.asarray(batched[0])[:, [1, 3]] == 0.0) and np.all(np.asarray(batched[0])[:, [0, 2]] != 0.0)
    assert all(np.all(np.asarray(g) != 0.0) for g in batched[1:])  # kappa_f and chi move the step


def _check(f, args):
    check_grads(jax.jit(f), args, order=1, modes=("fwd", "rev"))


def _spd(rng, n, scale):
    a = rng.standard_normal((4, n, n))
    return jnp.asarray(scale * (a @ np.swapaxes(a, 1, 2) + n * np.eye(n)))


def test_check_grads_on_smooth_step_functions():
    """check_grads (fwd and rev) on the controller, the tuning law off its bounds, the attack
    formula, the actuator lag, saturation where it binds, the index, the filter's predict/update
    (general filter) and the KL statistic."""
    sc = _member()
    cfg, p = sc.config, sc.params
    rng = np.random.default_rng(0)
    N, n, D = cfg.n_agents, cfg.dim, cfg.max_degree
    h, hd, hdd, v, xg = (jnp.asarray(rng.standard_normal((N, n))) for _ in range(5))
    rel, relv = jnp.asarray(rng.standard_normal((N, D, n))), jnp.asarray(rng.standard_normal((N, D, n)))

    def ctrl(kappa_g, sigma, w, kappa_f):
        q = p._replace(sigma=sigma, edge_weights=w, kappa_f=kappa_f)
        return controller.control_input(cfg, q, kappa_g, h, hd, hdd, v, xg, rel, relv)

    _check(ctrl, (p.kappa_g, p.sigma, p.edge_weights, p.kappa_f))

    def tune(kappa, beta, gamma, sigma_beta):
        q = p._replace(gamma=gamma, sigma_beta=sigma_beta, kappa_g_max=jnp.asarray(10.0))
        return controller.tune_gain(q, kappa, beta, 1.0, 0.01)

    _check(tune, (p.kappa_g, jnp.asarray([0.1, 0.4, 0.6, 0.9]), p.gamma, p.sigma_beta))

    def att(scale, bias, ca):
        q = p._replace(attack_scale=scale, attack_bias=bias, attack_ca=ca)
        return attacks.deceive(q, 0.1, h, hd, jnp.ones((N,)))

    _check(att, (p.attack_scale, p.attack_bias, p.attack_ca))
    _check(lambda a, u, tau: dynamics.actuator_step(a, u, tau, 0.01), (h, hd, jnp.asarray(0.5)))
    _check(lambda u: dynamics.saturate(u, 0.5), (3.0 * hd,))  # every |u_i| > u_max: the binding branch
    _check(lambda xt: metrics.performance_index(cfg, p, xt), (h,))

    gen = tiny.scenario("2d_cl_gain_gen")  # the general (matrix) filter
    gcfg, gp = gen.config, gen.params
    info = _spd(rng, n, 1.0)
    _check(lambda x, inf, vv: estimator.eif_predict(gcfg, gp, x, inf, vv, 0.01), (h, info, hd))
    _check(lambda x, inf, z: estimator.eif_update_gps(gcfg, gp, x, inf, z), (h, info, xg))
    _check(lambda m_p, i_p, m_q, i_q: detector.kl_gaussian(gcfg, m_p, i_p, m_q, i_q),
           (h, info, xg, info + _spd(rng, n, 0.5)))
