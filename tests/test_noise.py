"""Measurement noise (:mod:`jaxtvfc.noise`): the channel layout, one scenario's draws, the batch
engine's draws in every mode, and the generators' moments (STYLE F30, F32).

* layout: :func:`noise_size` normals, split in channel order; trailing batch axes kept last;
* ``common`` draws are :func:`draw_noise`'s, ``independent`` draws are :func:`draw_noise` per key
  (cut after the last drawn channel: a prefix of the same stream);
* independent mode: different noise per variant, standard-normal moments (threefry and rbg keys);
* zero-std channels are not drawn; the counter-hash generator has standard-normal moments and is
  drawn per variant key too;
* the written-out threefry (:func:`threefry_normals`) is ``jax.random.normal`` bit for bit, and
  other key implementations or the non-partitionable scheme take ``jax.random`` itself.
"""

import pytest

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
    N, n = cfg.n_agents, cfg.dim
    # relative readings: their neighbour sums' noise, 3 N n normals instead of 2 N D n
    assert noise.noise_size(cfg) == N * n * 5
    assert noise.NoiseSample._fields == ("gps", "vel", "rel", "relvel", "relres", "walk")  # walk: the attack's
    flat = jnp.arange(noise.noise_size(cfg), dtype=jnp.float64)
    z = noise.noise_from_flat(cfg, flat)
    assert z.walk is None  # drawn only with Config.attack_walk, from its own key
    z = z[:5]
    assert [a.shape for a in z] == [(N, n)] * 5
    np.testing.assert_array_equal(np.concatenate([np.asarray(a).ravel() for a in z]), np.asarray(flat))
    # The batch layout: a trailing batch axis, column b is the one-scenario split of column b.
    cols = jnp.stack([flat, -flat, 2 * flat], axis=-1)
    zb = noise._split_noise(cfg, cols)
    for b in range(3):
        for got, want in zip(zb[:5], noise.noise_from_flat(cfg, cols[:, b])[:5]):
            np.testing.assert_array_equal(np.asarray(got[..., b]), np.asarray(want))


def test_draw_noise_is_a_function_of_key_and_step():
    cfg = _scenario().config
    key = jr.key(5)
    a = noise.draw_noise(cfg, key, jnp.asarray(3), jnp.float64)
    b = jax.jit(noise.draw_noise, static_argnums=(0, 3))(cfg, key, jnp.asarray(3), jnp.float64)
    c = noise.draw_noise(cfg, key, jnp.asarray(4), jnp.float64)
    assert a.walk is None  # the random-walk attack's stream is drawn only with Config.attack_walk
    for x, y, w in zip(a[:5], b[:5], c[:5]):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        assert not np.array_equal(np.asarray(x), np.asarray(w))
    off = _scenario(noise=False).config
    assert all(np.all(np.asarray(x) == 0) for x in noise.draw_noise(off, key, 3, jnp.float32)[:5])
    assert noise.draw_noise(off, key, 3, jnp.float32).gps.dtype == jnp.float32


def test_zero_noise_carries_the_attack_channels_the_config_draws():
    """The batch engine's step count (``engine.step_element_ops``) traces one step on ``zero_noise``:
    with ``attack_walk`` the sample must hold the walk channel (zeros), as ``draw_noise`` does."""
    cfg = _scenario(attack_walk=True).config
    z = noise.zero_noise(cfg, jnp.float32)
    assert z.walk is not None and z.walk.shape == (cfg.n_agents, cfg.dim) and z.walk.dtype == jnp.float32
    assert not np.any(np.asarray(z.walk))
    assert noise.zero_noise(_scenario().config, jnp.float64).walk is None
    assert jaxtvfc.engine.step_element_ops(cfg) > 0  # raised AssertionError in sensors_step before


@pytest.mark.slow  # 6 s in the measured default run: out of the few-minute suite
def test_crn_and_independent_chunk_draws_are_the_one_scenario_draws():
    cfg = _scenario().config
    key, k = jr.key(2), jnp.asarray(7)
    one = noise.draw_noise(cfg, key, k, jnp.float64)
    crn, batched = noise._batch_noise(cfg, key, k, 3, jnp.float64, "common", (True,) * 5)
    assert not batched
    for x, y in zip(crn[:5], one[:5]):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    keys = jr.split(key, 3)
    pv, batched = noise._batch_noise(cfg, keys, k, 3, jnp.float64, "independent", (True,) * 5)
    assert batched
    # Without the relative-velocity channel: the draw stops after ``rel``, the rest is the same.
    cut, _ = noise._batch_noise(cfg, keys, k, 3, jnp.float64, "independent", (True, True, True, False, False))
    assert noise._drawn_prefix(cfg, (True, True, True, False, False)) < noise.noise_size(cfg)
    for b in range(3):
        one_b = noise.draw_noise(cfg, keys[b], k, jnp.float64)
        for x, y in zip(pv[:5], one_b[:5]):
            np.testing.assert_array_equal(np.asarray(x[..., b]), np.asarray(y))
        for x, y in zip(cut[:3], one_b[:3]):
            np.testing.assert_array_equal(np.asarray(x[..., b]), np.asarray(y))
        assert np.all(np.asarray(cut.relvel) == 0.0)
    # hash: variant b's numbers depend on its own key only (not on the chunk around it)
    h3, _ = noise._batch_noise(cfg, keys, k, 3, jnp.float64, "hash", (True,) * 5)
    h1, _ = noise._batch_noise(cfg, keys[1:2], k, 1, jnp.float64, "hash", (True,) * 5)
    for x, y in zip(h3[:5], h1[:5]):
        np.testing.assert_array_equal(np.asarray(x[..., 1]), np.asarray(y[..., 0]))


def test_drawn_channels_skip_zero_std_channels_and_a_zero_residual():
    sc = _scenario()
    cfg = sc.config
    pb = jaxtvfc.engine.broadcast_params(sc.params._replace(noise_vel=jnp.zeros_like(sc.params.noise_vel)), 2)
    shared = (False,) * len(jaxtvfc.Params._fields)
    # unit weights: every agent's present weights are equal, so the residual channel is not drawn
    assert noise.drawn_channels(cfg, pb, shared, "independent") == (True, False, True, False, False)
    assert noise.drawn_channels(cfg, pb, shared, "common") == (True,) * 5
    varies = tuple(f == "noise_vel" for f in jaxtvfc.Params._fields)
    assert noise.drawn_channels(cfg, pb, varies, "hash")[1]
    w = np.asarray(sc.params.edge_weights).copy()
    w[0] = 0.5  # agents 0 and 1 now see unequal weights
    pw = jaxtvfc.engine.broadcast_params(sc.params._replace(edge_weights=jnp.asarray(w)), 2)
    assert noise.drawn_channels(cfg, pw, shared, "independent")[4]
    w_vary = tuple(f == "edge_weights" for f in jaxtvfc.Params._fields)
    assert noise.drawn_channels(cfg, pb, w_vary, "independent")[4]
    w[:] = 0.7  # equal again (not 1): exactly zero residual in the kernel too
    pe = jaxtvfc.engine.broadcast_params(sc.params._replace(edge_weights=jnp.asarray(w)), 2)
    assert not noise.drawn_channels(cfg, pe, shared, "independent")[4]
    ones = jnp.ones((cfg.n_agents, cfg.dim))
    S, W, V = jaxtvfc.sensors.relative_noise(cfg, sc.params._replace(edge_weights=jnp.asarray(w)),
                                             noise.NoiseSample(ones, ones, ones, ones, relres=1e6 * ones))
    np.testing.assert_allclose(np.asarray(W), 0.7 * np.asarray(S), rtol=1e-15)  # relres (x 1e6) has coefficient 0


def test_relative_noise_sums_have_the_per_edge_covariance():
    """The drawn sums (presence sum S, weighted sum W, weighted velocity sum V) have exactly the
    covariance of the sums of one independent error per present neighbour slot (computed from
    the definition), for unequal weights with an absent edge."""
    sc = _scenario()
    cfg = sc.config
    N, n = cfg.n_agents, cfg.dim
    rng = np.random.default_rng(0)
    w = rng.uniform(0.3, 2.0, len(cfg.edges))
    w[3] = 0.0  # an absent edge
    p = sc.params._replace(edge_weights=jnp.asarray(w), noise_rel=jnp.asarray([0.3, 0.5]),
                           noise_relvel=jnp.asarray([0.2, 0.1]))
    zero, one = jnp.zeros((N, n)), jnp.ones((N, n))

    def coeffs(**unit):  # each output's coefficient on one unit input channel
        z = dict(gps=zero, vel=zero, rel=zero, relvel=zero, relres=zero)
        z.update({k: one for k in unit})
        return [np.asarray(a) for a in jaxtvfc.sensors.relative_noise(cfg, p, noise.NoiseSample(**z))]

    S_u, W_u, _ = coeffs(rel=1)
    S_v, W_v, _ = coeffs(relres=1)
    _, _, V_r = coeffs(relvel=1)
    assert np.all(S_v == 0)
    sig, sig_v = np.asarray(p.noise_rel), np.asarray(p.noise_relvel)
    for i in range(N):
        nbrs = [(e, wi) for e, wi in zip(cfg.edges, w) if i in e and wi > 0]
        m = np.ones(len(nbrs))
        ws = np.array([wi for _, wi in nbrs])
        np.testing.assert_allclose(S_u[i] ** 2, sig**2 * (m @ m), rtol=1e-13)
        np.testing.assert_allclose(S_u[i] * W_u[i], sig**2 * (m @ ws), rtol=1e-13)
        np.testing.assert_allclose(W_u[i] ** 2 + W_v[i] ** 2, sig**2 * (ws @ ws), rtol=1e-13)
        np.testing.assert_allclose(V_r[i] ** 2, sig_v**2 * (ws @ ws), rtol=1e-13)
    assert np.all(np.abs(W_v) > 1e-3)  # unequal weights: the residual channel is used


def test_independent_noise_differs_per_variant_with_standard_moments():
    cfg = _scenario().config
    B = 4000
    keys = jr.split(jr.key(0), B)
    z, batched = noise._batch_noise(cfg, keys, jnp.asarray(3), B, jnp.float64, "independent",
                                    (True,) * 5)
    assert batched
    flat = np.concatenate([np.asarray(a).reshape(-1, B) for a in z[:5]])  # (size, B)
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
                               (True,) * 5)
    assert not np.allclose(np.asarray(z2.gps), np.asarray(z.gps))


def test_rbg_keys_give_standard_normals():
    cfg = _scenario().config
    z, _ = noise._batch_noise(cfg, jr.split(jr.key(0, impl="rbg"), 3000), jnp.asarray(2), 3000, jnp.float64,
                              "independent", (True, True, True, False, False))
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


@pytest.mark.slow  # 10 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_threefry_normals_are_jax_random_normal_bit_for_bit(dtype):
    """The written-out hash, uniform map and erf-inverse give ``jax.random.normal``'s very bits
    for every key, step and size (jitted, with the step traced as the engine traces it), and a
    2-D batch of keys keeps its shape."""
    keys = jr.split(jr.key(11), 257)
    words = jnp.moveaxis(jr.key_data(keys), -1, 0)
    fast = jax.jit(noise.threefry_normals, static_argnums=(2, 3))
    for k in (0, 1, 5999, 2**31 - 1):
        for size in (1, 36, 61):
            ref = jax.vmap(lambda kv: noise.standard_normal(jr.fold_in(kv, k), (size,), dtype), out_axes=-1)(keys)
            got = fast(words, jnp.asarray(k, jnp.int32), size, dtype)
            assert got.dtype == dtype and got.shape == (size, 257)
            np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
    grid = jr.split(jr.key(5), (3, 4))
    got = noise.threefry_normals(jnp.moveaxis(jr.key_data(grid), -1, 0), 9, 5, dtype)
    ref = jax.vmap(jax.vmap(lambda kv: noise.standard_normal(jr.fold_in(kv, 9), (5,), dtype), out_axes=-1),
                   out_axes=1)(grid)  # (5, 3, 4)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))


@pytest.mark.slow  # 7 s in the measured default run: out of the few-minute suite
def test_the_written_out_threefry_is_used_only_where_it_is_exact():
    """Threefry keys under the partitionable scheme take :func:`threefry_normals`; rbg keys and
    the non-partitionable scheme (other bits) take ``jax.random`` itself, and under both
    threefry schemes the chunk's draws are :func:`draw_noise`'s per key. (rbg keys are drawn
    under ``vmap``, whose RngBitGenerator bits differ from one key's alone: moments only,
    :func:`test_rbg_keys_give_standard_normals`.)"""
    cfg = _scenario().config
    k = jnp.asarray(4)
    assert noise._written_out_threefry(jr.split(jr.key(0), 2))
    assert not noise._written_out_threefry(jr.split(jr.key(0, impl="rbg"), 2))
    keys = jr.split(jr.key(3), 4)
    pv, _ = noise._batch_noise(cfg, keys, k, 4, jnp.float64, "independent", (True,) * 5)
    for b in range(4):
        for x, y in zip(pv[:5], noise.draw_noise(cfg, keys[b], k, jnp.float64)[:5]):
            np.testing.assert_array_equal(np.asarray(x[..., b]), np.asarray(y))
    with jax.threefry_partitionable(False):
        keys = jr.split(jr.key(3), 4)
        assert not noise._written_out_threefry(keys)
        pv, _ = noise._batch_noise(cfg, keys, k, 4, jnp.float64, "independent", (True,) * 5)
        for x, y in zip(pv[:5], noise.draw_noise(cfg, keys[2], k, jnp.float64)[:5]):
            np.testing.assert_array_equal(np.asarray(x[..., 2]), np.asarray(y))


@pytest.mark.slow  # 34 s in the measured default run: out of the few-minute suite
def test_fold_key_is_the_key_both_engines_and_the_sweep_draw_with():
    """One rule for per-draw and per-variant keys: ``fold_key(k, i, j) = fold_in(fold_in(k, i), j)``
    (scalars and broadcast arrays); a master key gives variant v of a batch exactly the run of
    ``jaxtvfc.simulate`` with ``fold_key(master, v)``, under both batch engines."""
    from jaxtvfc import engine

    master = jr.key(5)
    same = lambda a, b: np.testing.assert_array_equal(jr.key_data(a), jr.key_data(b))  # noqa: E731
    same(noise.fold_key(master), master)
    same(noise.fold_key(master, 3), jr.fold_in(master, 3))
    same(noise.fold_key(master, 2, 7), jr.fold_in(jr.fold_in(master, 2), 7))
    grid = noise.fold_key(master, np.array([[0], [1]]), np.arange(3))  # (draw, variant) broadcast
    assert grid.shape == (2, 3)
    for d in range(2):
        for v in range(3):
            same(grid[d, v], jr.fold_in(jr.fold_in(master, d), v))
    sc = jaxtvfc.make_scenario(
        scenario=dict(n_agents=3, mode="cl_gain", duration=0.2, record_every=0),
        attack=[dict(agent=1, kind="additive", t_start=0.05, bias=[1.0, -0.5])])
    from jaxtvfc.engine import stack_params

    pb = stack_params([sc.params._replace(kappa_f=sc.params.kappa_f * (1 + 0.1 * v)) for v in range(3)])
    for kind in engine.ENGINES:
        got = engine.run(sc.config, pb, master, noise="independent", engine=kind).summary
        for v in range(3):
            one = sc._replace(params=jax.tree_util.tree_map(lambda x: x[v], pb))
            ref = jax.device_get(jaxtvfc.simulate(one, noise.fold_key(master, v), record_every=0).summary)
            np.testing.assert_allclose(got.min_index[v], ref.min_index, rtol=1e-10, err_msg=kind)
            np.testing.assert_allclose(got.restoration_window[v], ref.restoration_window, rtol=1e-10, atol=1e-12)
