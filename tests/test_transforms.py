"""Transforms: vmap(f)(xs)[i] == f(xs[i]); jit == eager; new Params values do not recompile.

On one tiny member (2-D, cl_gain: estimator, detector and tuning all in the loop); ``vmap(grad)``
is in ``tests/test_gradients.py``.
"""

import jax
import jax.monitoring
import jax.random as jr
import jax.tree_util as jtu
import numpy as np

import jaxtvfc
from jaxtvfc.engine import stack_params
from jaxtvfc.noise import draw_noise
from tests import tiny

MEMBER = "2d_cl_gain_iso"


def _variants(sc):
    p = sc.params
    return [jaxtvfc.with_params(sc, attack_scale=p.attack_scale * s, chi=c, kappa_f=kf).params
            for s, c, kf in ((1.0, 5.0, 1.5), (1.2, 3.0, 2.0), (0.7, 50.0, 1.0))]


def test_vmap_over_params_and_keys_equals_one_by_one():
    sc = tiny.scenario(MEMBER)
    cfg = sc.config
    ps = _variants(sc)
    keys = jr.split(jr.key(5), 3)
    batched = jax.jit(jax.vmap(lambda p, k: jaxtvfc.simulate_one(cfg, p, k)))(stack_params(ps), keys)
    differ = 0
    for i in range(3):
        one = jaxtvfc.simulate(sc, keys[i], params=ps[i])
        for a, b in zip(jtu.tree_leaves(one), jtu.tree_leaves(batched)):
            np.testing.assert_allclose(np.asarray(b[i]), np.asarray(a), rtol=1e-10, atol=1e-12)
        differ += not np.array_equal(np.asarray(batched.trajectory.position[i]),
                                     np.asarray(batched.trajectory.position[0]))
    assert differ == 2  # the three variants are three different runs


def test_jit_equals_eager_on_the_first_steps():
    """``sim_step`` run eagerly, op by op, for two steps == the compiled scan of ``simulate``."""
    sc = tiny.scenario(MEMBER)
    cfg, p = sc.config, sc.params
    key = jr.key(0)
    jitted = jaxtvfc.simulate(sc, key).trajectory
    st = jaxtvfc.init_sim(cfg, p)
    for k in range(2):
        st, out = jaxtvfc.sim_step(cfg, p, st, draw_noise(cfg, key, k, p.x0.dtype))
        for name, a in out._asdict().items():
            np.testing.assert_allclose(np.asarray(a), np.asarray(getattr(jitted, name)[k]), rtol=1e-12, atol=1e-14,
                                       err_msg=f"step {k}: {name}")
    assert int(st.step) == 2


def test_new_numbers_do_not_recompile():
    """New Params values, new keys and an equal, separately built Config reuse the compiled kernel:
    nothing at all is traced while they run (JAX's own trace events, a probe showing they fire)."""
    sc = tiny.scenario(MEMBER)
    jaxtvfc.simulate(sc, seed=0)
    variants = _variants(sc)
    again = jaxtvfc.make_scenario(**tiny.sections(MEMBER))
    assert again.config == sc.config and hash(again.config) == hash(sc.config)
    probe = jax.jit(lambda x: x + 1.0)
    x = jax.numpy.zeros(3)
    traced = []

    def listen(event, duration, **kw):
        if event == "/jax/core/compile/jaxpr_trace_duration":
            traced.append(kw.get("fun_name"))

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        for p, s in zip(variants, (1, 2, 3)):
            jaxtvfc.simulate(sc, seed=s, params=p)
        jaxtvfc.simulate(again, seed=4)
        assert traced == []
        probe(x)
        assert traced == ["<lambda>"]
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
