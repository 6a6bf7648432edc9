"""Gradients: jax.grad of the windowed restoration w.r.t. attack numbers matches central differences."""

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxtvfc
from jaxtvfc import controller, dynamics


def _scenario(mode="none"):
    return jaxtvfc.make_scenario(
        scenario=dict(duration=3.0, dt=0.01, mode=mode, noise=True, record_every=0, reference_twin=True),
        attack=[dict(agent=1, kind="u_hybrid", delta=1.3, bias=[-0.4, 0.3], c_a=0.2, t_start=1.0, t_end=2.5)],
        metrics=dict(window=[1.0, 3.0]),
    )


def _metrics_fn(sc):
    """(delta, Delta, c_a) -> (windowed restoration, modified restoration), one compiled kernel."""
    cfg, p0 = sc.config, sc.params
    key = jr.key(3)

    def f(scale, bias, ca):
        p = p0._replace(attack_scale=scale, attack_bias=bias, attack_ca=ca)
        s = jaxtvfc.simulate_one(cfg, p, key, 0).summary
        return jnp.stack([s.restoration_window, s.modified_restoration])

    return f


@pytest.mark.slow  # 12 s in the measured default run: out of the few-minute suite
def test_grad_of_restoration_matches_central_differences():
    """d/d(delta, Delta, c_a) of R_s over a fixed window and of Rbar_s^exp vs central differences."""
    sc = _scenario()
    f = _metrics_fn(sc)
    args = (sc.params.attack_scale, sc.params.attack_bias, sc.params.attack_ca)
    jac = jax.jit(jax.jacrev(f, argnums=(0, 1, 2)))(*args)
    fwd = jax.jit(f)
    h = 1e-5
    for arg, index in ((0, 0), (1, (0, 1)), (1, (0, 0)), (2, 0)):
        g = np.asarray(jac[arg])
        assert np.all(np.isfinite(g))
        plus, minus = list(args), list(args)
        plus[arg] = plus[arg].at[index].add(h)
        minus[arg] = minus[arg].at[index].add(-h)
        fd = (np.asarray(fwd(*plus)) - np.asarray(fwd(*minus))) / (2 * h)
        got = g[(slice(None),) + (index if isinstance(index, tuple) else (index,))]
        np.testing.assert_allclose(got, fd, rtol=1e-4, atol=1e-8)
        assert np.all(np.abs(fd) > 1e-6)  # the attack really moves both metrics
        # Unattacked agents' numbers do not matter.
        other = g[(slice(None), 2) + ((0,) if arg == 1 else ())]
        assert np.all(np.abs(other) < 1e-12)


@pytest.mark.slow  # 18 s in the measured default run: out of the few-minute suite
def test_grad_under_vmap_equals_per_item_grad():
    sc = _scenario()
    f = _metrics_fn(sc)
    p = sc.params

    def loss(scale):
        return f(scale, p.attack_bias, p.attack_ca)[0]

    xs = jnp.stack([sc.params.attack_scale * s for s in (0.9, 1.0, 1.1)])
    batched = jax.jit(jax.vmap(jax.grad(loss)))(xs)
    single = jax.jit(jax.grad(loss))
    for i in range(3):
        np.testing.assert_allclose(batched[i], single(xs[i]), rtol=1e-10, atol=1e-14)


@pytest.mark.slow  # 8 s in the measured default run: out of the few-minute suite
def test_check_grads_on_smooth_step_functions():
    """check_grads (fwd and rev) on the controller, attack formula and actuator."""
    sc = _scenario()
    cfg, p = sc.config, sc.params
    rng = np.random.default_rng(0)
    N, n, D = 6, 2, cfg.max_degree
    h, hd, hdd, v, xg = (jnp.asarray(rng.standard_normal((N, n))) for _ in range(5))
    rel, relv = jnp.asarray(rng.standard_normal((N, D, n))), jnp.asarray(rng.standard_normal((N, D, n)))

    def ctrl(kappa_g, sigma, w):
        q = p._replace(sigma=jnp.asarray(sigma), edge_weights=jnp.asarray(w))
        return controller.control_input(cfg, q, jnp.asarray(kappa_g), h, hd, hdd, v, xg, rel, relv)

    check_grads(ctrl, (p.kappa_g, p.sigma, p.edge_weights), order=1, modes=("fwd", "rev"))

    def att(scale, bias, ca):
        q = p._replace(attack_scale=jnp.asarray(scale), attack_bias=jnp.asarray(bias), attack_ca=jnp.asarray(ca))
        return jaxtvfc.attacks.deceive(q, 1.5, h, hd, jnp.ones((N,)))

    check_grads(att, (p.attack_scale, p.attack_bias, p.attack_ca), order=1, modes=("fwd", "rev"))
    check_grads(lambda u: dynamics.actuator_step(h, jnp.asarray(u), 0.05, 0.01), (hd,), order=1, modes=("fwd", "rev"))
