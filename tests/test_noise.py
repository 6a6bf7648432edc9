"""Measurement noise (:mod:`jaxtvfc.noise`): the channel layout, one scenario's draws, the batch
engine's draws in every mode, and the generators' moments (STYLE F30, F32).

* layout: :func:`noise_size` normals, split in channel order; trailing batch axes kept last;
* ``crn`` draws are :func:`draw_noise`'s, ``independent`` draws are :func:`draw_noise` per key
  (cut after the last drawn channel: a prefix of the same stream);
* independent mode: different noise per variant, standard-normal moments (threefry and rbg keys);
* zero-std channels are not drawn; the counter-hash generator has standard-normal moments and is
  drawn per variant key too.
"""

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np

import jaxtvfc
from jaxtvfc import noise


def _scenario(**kw):
    return jaxtvfc.make_scenario(
        scenario=dict(n_agents=6, mode="cl_gain", duration=1.0, record_every=0, **kw),
        attack=[dict(agent=1, kind="additive", t_start=0.5, bias=[1.0, -0.5])],
    )


def test_layout_is_the_channel_table_in_order():
    cfg = _scenario().config
    N, n, D = cfg.n_agents, cfg.dim, cfg.max_degree
    assert noise.noise_size(cfg) == N * n * (2 + 2 * D)
    assert noise.NoiseSample._fields == ("gps", "vel", "rel", "relvel", "walk")  # walk: an attack's own stream
    flat = jnp.arange(noise.noise_size(cfg), dtype=jnp.float64)
    z = noise.noise_from_flat(cfg, flat)
    assert z.walk is None  # drawn only with Config.attack_walk, from its own key
    z = z[:4]
    assert [a.shape for a in z] == [(N, n), (N, n), (N, D, n), (N, D, n)]
    np.testing.assert_array_equal(np.concatenate([np.asarray(a).ravel() for a in z]), np.asarray(flat))
    # The batch layout: a trailing batch axis, column b is the one-scenario split of column b.
    cols = jnp.stack([flat, -flat, 2 * flat], axis=-1)
    zb = noise._split_noise(cfg, cols)
    for b in range(3):
        for got, want in zip(zb[:4], noise.noise_from_flat(cfg, cols[:, b])[:4]):
            np.testing.assert_array_equal(np.asarray(got[..., b]), np.asarray(want))


def test_draw_noise_is_a_function_of_key_and_step():
    cfg = _scenario().config
    key = jr.key(5)
    a = noise.draw_noise(cfg, key, jnp.asarray(3), jnp.float64)
    b = jax.jit(noise.draw_noise, static_argnums=(0, 3))(cfg, key, jnp.asarray(3), jnp.float64)
    c = noise.draw_noise(cfg, key, jnp.asarray(4), jnp.float64)
    assert a.walk is None  # the random-walk attack's stream is drawn only with Config.attack_walk
    for x, y, w in zip(a[:4], b[:4], c[:4]):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        assert not np.array_equal(np.asarray(x), np.asarray(w))
    off = _scenario(noise=False).config
    assert all(np.all(np.asarray(x) == 0) for x in noise.draw_noise(off, key, 3, jnp.float32)[:4])
    assert noise.draw_noise(off, key, 3, jnp.float32).gps.dtype == jnp.float32


def test_crn_and_independent_chunk_draws_are_the_one_scenario_draws():
    cfg = _scenario().config
    key, k = jr.key(2), jnp.asarray(7)
    one = noise.draw_noise(cfg, key, k, jnp.float64)
    crn, batched = noise._batch_noise(cfg, key, k, 3, jnp.float64, "crn", (True,) * 4)
    assert not batched
    for x, y in zip(crn[:4], one[:4]):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    keys = jr.split(key, 3)
    pv, batched = noise._batch_noise(cfg, keys, k, 3, jnp.float64, "independent", (True,) * 4)
    assert batched
    # Without the relative-velocity channel: the draw stops after ``rel``, the rest is the same.
    cut, _ = noise._batch_noise(cfg, keys, k, 3, jnp.float64, "independent", (True, True, True, False))
    assert noise._drawn_prefix(cfg, (True, True, True, False)) < noise.noise_size(cfg)
    for b in range(3):
        one_b = noise.draw_noise(cfg, keys[b], k, jnp.float64)
        for x, y in zip(pv[:4], one_b[:4]):
            np.testing.assert_array_equal(np.asarray(x[..., b]), np.asarray(y))
        for x, y in zip(cut[:3], one_b[:3]):
            np.testing.assert_array_equal(np.asarray(x[..., b]), np.asarray(y))
        assert np.all(np.asarray(cut.relvel) == 0.0)
    # hash: variant b's numbers depend on its own key only (not on the chunk around it)
    h3, _ = noise._batch_noise(cfg, keys, k, 3, jnp.float64, "hash", (True,) * 4)
    h1, _ = noise._batch_noise(cfg, keys[1:2], k, 1, jnp.float64, "hash", (True,) * 4)
    for x, y in zip(h3[:4], h1[:4]):
        np.testing.assert_array_equal(np.asarray(x[..., 1]), np.asarray(y[..., 0]))


def test_drawn_channels_skip_zero_std_channels():
    sc = _scenario()
    pb = jaxtvfc.batch.broadcast_params(sc.params._replace(noise_vel=jnp.zeros_like(sc.params.noise_vel)), 2)
    shared = (False,) * len(jaxtvfc.Params._fields)
    assert noise.drawn_channels(pb, shared, "independent") == (True, False, True, False)
    assert noise.drawn_channels(pb, shared, "crn") == (True,) * 4
    varies = tuple(f == "noise_vel" for f in jaxtvfc.Params._fields)
    assert noise.drawn_channels(pb, varies, "hash")[1]


def test_independent_noise_differs_per_variant_with_standard_moments():
    cfg = _scenario().config
    B = 4000
    keys = jr.split(jr.key(0), B)
    z, batched = noise._batch_noise(cfg, keys, jnp.asarray(3), B, jnp.float64, "independent",
                                    (True,) * 4)
    assert batched
    flat = np.concatenate([np.asarray(a).reshape(-1, B) for a in z[:4]])  # (size, B)
    assert flat.shape == (noise.noise_size(cfg), B)
    n = flat.size
    assert abs(flat.mean()) < 5 / np.sqrt(n)
    assert abs(flat.var() - 1.0) < 5 * np.sqrt(2.0 / n)
    # variants are different draws, uncorrelated with each other
    c = np.corrcoef(flat[:, :50].T)
    off = c[~np.eye(50, dtype=bool)]
    assert np.all(np.abs(off) < 5 / np.sqrt(flat.shape[0]))
    # another step gives other numbers
    z2, _ = noise._batch_noise(cfg, keys, jnp.asarray(4), B, jnp.float64, "independent",
                               (True,) * 4)
    assert not np.allclose(np.asarray(z2.gps), np.asarray(z.gps))


def test_rbg_keys_give_standard_normals():
    cfg = _scenario().config
    z, _ = noise._batch_noise(cfg, jr.split(jr.key(0, impl="rbg"), 3000), jnp.asarray(2), 3000, jnp.float64,
                              "independent", (True, True, True, False))
    g = np.asarray(z.gps)
    assert abs(g.mean()) < 5 / np.sqrt(g.size) and abs(g.var() - 1) < 5 * np.sqrt(2 / g.size)
    assert np.all(np.asarray(z.relvel) == 0.0)  # a zero-std channel is not drawn


def test_hash_normals_moments_and_independence():
    """The ``hash`` generator: standard-normal moments, no correlation across index, step or key."""
    key = jr.key(7)
    n = 200_000
    z = np.asarray(noise.hash_normals(key, 3, (n,), jnp.float64))
    se = 1 / np.sqrt(n)
    assert abs(z.mean()) < 5 * se
    assert abs(z.var() - 1) < 5 * np.sqrt(2) * se
    assert abs(np.mean(z**4) - 3) < 5 * np.sqrt(96) * se
    assert abs(np.mean(z[1:] * z[:-1])) < 5 * se  # neighbouring counters
    z_next = np.asarray(noise.hash_normals(key, 4, (n,), jnp.float64))
    z_key = np.asarray(noise.hash_normals(jr.fold_in(key, 1), 3, (n,), jnp.float64))
    assert abs(np.mean(z * z_next)) < 5 * se and abs(np.mean(z * z_key)) < 5 * se
    np.testing.assert_array_equal(z, np.asarray(noise.hash_normals(key, 3, (n,), jnp.float64)))
    # Tail probabilities of a standard normal (within Monte Carlo error).
    p2 = np.mean(np.abs(z) > 2.0)
    assert abs(p2 - 0.0455) < 5 * np.sqrt(0.0455 * 0.9545 / n)
