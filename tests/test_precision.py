"""float32 vs float64 on the paper's scenarios, and dtype preservation of the step functions."""

import jax
import jax.numpy as jnp
import jax.random as jr
import jax.tree_util as jtu
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import _simulate, noise

TOL_INDEX = 2e-3  # f32 vs f64 index agreement (absolute), stated in the README


def _paper_like(dim):
    if dim == 2:
        return jaxtvfc.make_scenario(
            scenario=dict(duration=20.0, mode="cl_gain", record_every=1),
            attack=[
                dict(agent=1, kind="additive", bias=[-2.0, -2.0], t_start=5.0, t_end=10.0),
                dict(agent=4, kind="unstable", c_a=5.0, t_start=8.0, t_end=14.0),
            ],
            tuning=dict(t_tune=2.0),
            metrics=dict(window=[5.0, 20.0]),
        )
    return jaxtvfc.make_scenario(
        scenario=dict(dim=3, duration=20.0, mode="cl_gain", record_every=1),
        trajectory=dict(kind="stationary", center=[0.0, 0.0, 0.9]),
        formation=dict(size=0.5, z_wave_amp=0.15, z_wave_omega=0.05 * np.pi),
        gains=dict(kappa_g=0.8, kappa_f=0.4, sigma=0.05),
        index=dict(vartheta=20.0, alpha=3.0),
        estimator=dict(chi=4000.0),
        tuning=dict(kappa_g_max=0.4, t_tune=2.0),
        attack=[
            dict(agent=1, kind="additive", bias=[-1.5, -2.5, -1.0], t_start=5.0),
            dict(agent=4, kind="unstable", c_a=5.0, t_start=10.0),
        ],
        metrics=dict(window=[5.0, 20.0]),
    )


def _run(sc, dtype, key):
    cfg = sc.config
    p = jtu.tree_map(lambda x: jnp.asarray(x, dtype), sc.params)
    size = noise.noise_size(cfg)

    def noise_fn(k):  # identical draws for both precisions: drawn in f64, cast
        z = jr.normal(jr.fold_in(key, k), (size,), jnp.float64)
        return noise.noise_from_flat(cfg, z.astype(dtype))

    @jax.jit
    def go(p):
        st, tr = _simulate.run_scan(cfg, p, jaxtvfc.init_sim(cfg, p), noise_fn, cfg.n_steps, 1)
        return jaxtvfc.metrics.finalize(cfg, p, st.metrics, cfg.n_steps), tr

    return go(p)


@pytest.mark.slow  # 23 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("dim", [2, 3])
def test_float32_agrees_with_float64(dim):
    sc = _paper_like(dim)
    key = jr.key(11)
    s64, t64 = _run(sc, jnp.float64, key)
    s32, t32 = _run(sc, jnp.float32, key)
    assert t32.index.dtype == jnp.float32 and t64.index.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(t32.index), np.asarray(t64.index), atol=TOL_INDEX)
    assert float(s32.modified_restoration) == pytest.approx(float(s64.modified_restoration), abs=TOL_INDEX)
    assert float(s32.min_index) == pytest.approx(float(s64.min_index), abs=TOL_INDEX)
    np.testing.assert_array_equal(np.asarray(s32.detected), np.asarray(s64.detected))
    np.testing.assert_allclose(np.asarray(t32.kappa_g), np.asarray(t64.kappa_g), atol=1e-2)
    # The attacked agents are detected at the same step in both precisions.
    np.testing.assert_allclose(np.asarray(s32.detection_delay), np.asarray(s64.detection_delay), atol=1e-6)


@pytest.mark.slow  # 10 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_sim_step_preserves_dtype(dtype):
    sc = _paper_like(2)
    cfg = sc.config
    p = jtu.tree_map(lambda x: jnp.asarray(x, dtype), sc.params)
    st = jaxtvfc.init_sim(cfg, p)
    z = noise.draw_noise(cfg, jr.key(0), 0, dtype)
    new, out = jax.jit(jaxtvfc.sim_step, static_argnums=0)(cfg, p, st, z)
    for leaf in jtu.tree_leaves((new, out)):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert leaf.dtype == dtype
