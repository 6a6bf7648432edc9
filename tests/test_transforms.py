"""Transforms: vmap(f)(xs)[i] == f(xs[i]); jit == eager; new Params values do not recompile."""

import jax
import jax.numpy as jnp
import jax.random as jr
import jax.tree_util as jtu
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import _simulate
from jaxtvfc.engine import stack_params
from jaxtvfc.noise import draw_noise


def _scenario():
    return jaxtvfc.make_scenario(
        scenario=dict(duration=1.5, mode="cl_gain", record_every=5),
        attack=[dict(agent=2, kind="hybrid", delta=1.5, bias=[0.5, -0.5], t_start=0.5)],
        tuning=dict(t_tune=0.2),
        metrics=dict(window=[0.5, 1.5]),
    )


@pytest.mark.slow  # 22 s in the measured default run: out of the few-minute suite
def test_vmap_over_params_and_keys_equals_one_by_one():
    sc = _scenario()
    cfg = sc.config
    ps = [
        jaxtvfc.with_params(sc, attack_scale=sc.params.attack_scale * s, chi=c).params
        for s, c in ((1.0, 5.0), (1.2, 3.0), (0.7, 50.0))
    ]
    keys = jr.split(jr.key(5), 3)
    batched = jax.jit(jax.vmap(lambda p, k: jaxtvfc.simulate_one(cfg, p, k, 5)))(stack_params(ps), keys)
    for i in range(3):
        one = jaxtvfc.simulate(sc, keys[i], params=ps[i])
        for a, b in zip(jtu.tree_leaves(one), jtu.tree_leaves(batched)):
            np.testing.assert_allclose(np.asarray(b[i]), np.asarray(a), rtol=1e-10, atol=1e-12)


@pytest.mark.slow  # 14 s in the measured default run: out of the few-minute suite
def test_jit_equals_eager_on_a_step():
    sc = _scenario()
    cfg, p = sc.config, sc.params
    st = jaxtvfc.init_sim(cfg, p)
    noise = draw_noise(cfg, jr.key(0), 0, jnp.float64)
    eager = jaxtvfc.sim_step(cfg, p, st, noise)
    jitted = jax.jit(jaxtvfc.sim_step, static_argnums=0)(cfg, p, st, noise)
    for a, b in zip(jtu.tree_leaves(eager), jtu.tree_leaves(jitted)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-14)


def test_new_numbers_do_not_recompile():
    sc = _scenario()
    jaxtvfc.simulate(sc, seed=0)
    before = _simulate._simulate_jit._cache_size()
    for s in (0.5, 2.0, 3.0):
        sc2 = jaxtvfc.with_params(sc, attack_scale=sc.params.attack_scale * s, kappa_f=1.0 + s)
        jaxtvfc.simulate(sc2, seed=int(s * 10))
    assert _simulate._simulate_jit._cache_size() == before
    # An equal but separately built Config hashes equal and reuses the kernel.
    again = _scenario()
    assert again.config == sc.config and hash(again.config) == hash(sc.config)
    jaxtvfc.simulate(again, seed=1)
    assert _simulate._simulate_jit._cache_size() == before
