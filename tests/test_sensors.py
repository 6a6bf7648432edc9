"""Sensing (:mod:`jaxtvfc.sensors`): latency buffer, deceived GPS, noise scaling, padded neighbour
slots, sample-and-hold, and dtypes (STYLE D19). The closed loop's use of it is checked against
the NumPy reference in ``test_reference.py``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import attacks, graph, noise, sensors, trajectories

sensors_jit = jax.jit(sensors.sensors_step, static_argnames="cfg")


def _scenario(**realism):
    return jaxtvfc.make_scenario(
        scenario=dict(n_agents=4, duration=1.0, dt=0.01),
        graph=dict(kind="path"),  # end agents have one neighbour: padded slots
        attack=[dict(agent=2, kind="additive", t_start=0.05, bias=[0.5, -0.25])],
        noise=dict(gps=0.1, vel=0.2, rel=0.3, relvel=0.4),
        realism=realism,
    )


def _inputs(sc, k, seed=0, dtype=jnp.float64, p=None):
    cfg, p = sc.config, sc.params if p is None else p
    rng = np.random.default_rng(seed)
    arr = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    x = arr(np.asarray(p.x0) + 0.1 * rng.standard_normal(p.x0.shape))
    v = arr(rng.standard_normal(p.x0.shape))
    t = arr(k * cfg.dt)
    des = trajectories.desired(cfg, p, t)
    z = noise.draw_noise(cfg, jax.random.key(seed), jnp.asarray(k), dtype)
    return x, v, des, z


def test_fresh_readings_are_the_true_state_plus_scaled_noise():
    sc = _scenario()
    cfg, p = sc.config, sc.params
    st = sensors.init_sensors(cfg, p)
    k = jnp.asarray(20, jnp.int32)  # inside agent 2's attack window
    x, v, des, z = _inputs(sc, 20)
    new, active = sensors_jit(cfg, p, st, x, v, p.kappa_g, k, des, z)
    r = new.readings
    np.testing.assert_array_equal(np.asarray(active), [0.0, 1.0, 0.0, 0.0])
    mask = graph.neighbour_mask(cfg)[..., None]
    np.testing.assert_allclose(r.vel, v + 0.2 * z.vel, rtol=0, atol=1e-15)
    # Relative readings per slot are the true displacements; their noise rides as neighbour sums.
    np.testing.assert_allclose(r.rel, np.where(mask, graph.displacement(cfg, x), 0.0), atol=1e-15)
    np.testing.assert_allclose(r.relvel, np.where(mask, graph.displacement(cfg, v), 0.0), atol=1e-15)
    assert np.all(np.asarray(r.rel)[~graph.neighbour_mask(cfg)] == 0.0)  # padding slots read 0
    deg = np.asarray(graph.degrees(cfg))[:, None]  # unit weights: every sum is sqrt(n_i) sigma z
    np.testing.assert_allclose(r.rel_sum_noise, np.sqrt(deg) * 0.3 * z.rel, rtol=1e-14)
    np.testing.assert_allclose(r.rel_wsum_noise, np.sqrt(deg) * 0.3 * z.rel, rtol=1e-14)
    np.testing.assert_allclose(r.relvel_wsum_noise, np.sqrt(deg) * 0.4 * z.relvel, rtol=1e-14)
    gps_err = np.asarray(r.gps - x - 0.1 * z.gps)
    np.testing.assert_allclose(gps_err[[0, 2, 3]], 0.0, atol=1e-15)
    np.testing.assert_allclose(gps_err[1], [0.5, -0.25], atol=1e-12)  # the additive attack
    np.testing.assert_array_equal(new.hist_position, st.hist_position)  # no latency: no buffer


def test_latency_buffer_delivers_the_state_l_steps_old():
    L = 3
    sc = _scenario(latency_steps=L)
    cfg, p = sc.config, attacks.attack_free(sc.params)
    st = sensors.init_sensors(cfg, p)
    assert st.hist_position.shape == (L, cfg.n_agents, cfg.dim)
    off = noise.zero_noise(cfg, jnp.float64)
    xs = [np.asarray(p.x0) + 0.01 * (k + 1) for k in range(6)]
    for k, x in enumerate(xs):
        st, _ = sensors_jit(cfg, p, st, jnp.asarray(x), p.v0, p.kappa_g, jnp.asarray(k), (x, p.v0), off)
        want = np.asarray(p.x0) if k < L else xs[k - L]
        np.testing.assert_allclose(st.readings.vel, p.v0, atol=0)
        np.testing.assert_allclose(st.readings.gps, want, atol=1e-15)


def test_sample_and_hold():
    sc = _scenario(sense_every=3)
    cfg, p = sc.config, sc.params
    st = sensors.init_sensors(cfg, p)
    held = None
    for k in range(7):
        x, v, des, z = _inputs(sc, k, seed=k)
        st, _ = sensors_jit(cfg, p, st, x, v, p.kappa_g, jnp.asarray(k), des, z)
        if k % 3 == 0:
            held = st.readings
            np.testing.assert_allclose(held.vel, v + 0.2 * z.vel, atol=1e-15)
        for a, b in zip(st.readings, held):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_sensors_step_preserves_dtype(dtype):
    """STYLE D19: ``init_sensors`` and ``sensors_step`` (latency buffer and sample-and-hold on) keep f32 / f64."""
    sc = _scenario(latency_steps=2, sense_every=2)
    cfg = sc.config
    p = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, sc.params)
    st = sensors.init_sensors(cfg, p)
    x, v, des, z = _inputs(sc, 4, dtype=dtype, p=p)
    new, active = sensors_jit(cfg, p, st, x, v, p.kappa_g, jnp.asarray(4), des, z)
    for leaf in jax.tree_util.tree_leaves((st, new, active)):
        assert leaf.dtype == dtype
    assert jax.tree_util.tree_structure(new) == jax.tree_util.tree_structure(st)
