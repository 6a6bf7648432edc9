"""Measurement noise (:mod:`jaxtvfc.noise`) and the engine's batch draws (:mod:`jaxtvfc.engine._noise`):
the channel layout, the key rules, one scenario's draws, the batch engine's draws, the noise
scaling and the generators' moments (STYLE F30, F32).

* layout: :func:`noise_size` normals, split in channel order by :func:`noise_from_flat`;
  ``draw_noise(cfg, key, k)`` is ``standard_normal(fold_in(key, k))`` split so (zeros if off);
* the key rule: ``draw_key(k, d, v)`` = threefry2x32 of the counter (v, d), ``fold_in(k, d)`` at v = 0;
  variant v of a batch under a master key runs exactly ``jaxtvfc.simulate`` with
  ``draw_key(master, v)``, and per-variant keys give the same numbers (public ``engine.run`` on
  the tiny ``kinds`` member, whose variants are the attack kinds; the engine skips the zero-std
  ``relvel`` and the zero ``relres`` channels there, so this is also the prefix rule);
* scaling: the sensed noise (``draw_noise`` through ``sensors_step``) has the declared standard
  deviations per axis, ``noise_gps``, ``noise_vel`` and the neighbour sums' :math:`\\sqrt{n_i}`,
  :math:`\\|w_i\\|` factors, within 5 standard errors of a seeded Monte Carlo; variants drawn with
  their own keys are uncorrelated; rbg keys give standard normals too;
* zero-std channels are not drawn; the counter-hash generator has standard-normal moments, and in
  the engine a variant's hash numbers are a function of its own key (not of its place in the chunk);
* the written-out threefry (``engine._noise.threefry_normals``) is ``jax.random.normal`` bit for bit, and
  other key implementations or the non-partitionable scheme take ``jax.random`` itself (the
  engine's own unit test: the one place the private chunk draw is called).
"""

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import attacks, engine, noise, sensors, trajectories
from jaxtvfc.engine import _noise
from tests import tiny


def _scenario(**kw):
    return jaxtvfc.make_scenario(
        scenario=dict(n_agents=6, mode="cl_gain", duration=1.0, record_every=0, **kw),
        attack=[dict(agent=1, kind="additive", t_start=0.5, bias=[1.0, -0.5])],
    )


def test_layout_is_the_channel_table_in_order():
    cfg = tiny.scenario("3d_gain_iso").config
    N, n = cfg.n_agents, cfg.dim
    # relative readings: their neighbour sums' noise, 3 N n normals instead of 2 N D n
    assert noise.noise_size(cfg) == N * n * 5
    assert noise.NoiseSample._fields == ("gps", "vel", "rel", "relvel", "relres", "walk")  # walk: the attack's
    flat = jnp.arange(noise.noise_size(cfg), dtype=jnp.float64)
    z = noise.noise_from_flat(cfg, flat)
    assert z.walk is None  # drawn only with Config.attack_walk, from its own key
    assert [a.shape for a in z[:5]] == [(N, n)] * 5
    np.testing.assert_array_equal(np.concatenate([np.asarray(a).ravel() for a in z[:5]]), np.asarray(flat))


def test_draw_noise_is_a_function_of_key_and_step():
    """``draw_noise(cfg, key, k) == noise_from_flat(standard_normal(fold_in(key, k), (noise_size,)))``,
    jitted or not; another step gives other numbers; ``noise = false`` gives zeros of the dtype."""
    cfg = _scenario().config
    key = jr.key(5)
    a = noise.draw_noise(cfg, key, jnp.asarray(3), jnp.float64)
    b = jax.jit(noise.draw_noise, static_argnums=(0, 3))(cfg, key, jnp.asarray(3), jnp.float64)
    c = noise.draw_noise(cfg, key, jnp.asarray(4), jnp.float64)
    want = noise.noise_from_flat(cfg, noise.standard_normal(jr.fold_in(key, 3), (noise.noise_size(cfg),),
                                                            jnp.float64))
    assert a.walk is None  # the random-walk attack's stream is drawn only with Config.attack_walk
    for x, y, w, r in zip(a[:5], b[:5], c[:5], want[:5]):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        np.testing.assert_array_equal(np.asarray(x), np.asarray(r))
        assert not np.array_equal(np.asarray(x), np.asarray(w))
    off = _scenario(noise=False).config
    assert all(np.all(np.asarray(x) == 0) for x in noise.draw_noise(off, key, 3, jnp.float32)[:5])
    assert noise.draw_noise(off, key, 3, jnp.float32).gps.dtype == jnp.float32


def test_zero_noise_carries_the_attack_channels_the_config_draws():
    """The batch engine's step count (``engine.step_element_ops``) traces one step on ``zero_noise``:
    with ``attack_walk`` the sample must hold the walk channel (zeros), as ``draw_noise`` does."""
    cfg = tiny.scenario("kinds").config
    assert cfg.attack_walk
    z = noise.zero_noise(cfg, jnp.float32)
    assert z.walk is not None and z.walk.shape == (cfg.n_agents, cfg.dim) and z.walk.dtype == jnp.float32
    assert not np.any(np.asarray(z.walk))
    assert noise.zero_noise(cfg.replace(attack_walk=False), jnp.float64).walk is None
    # raised AssertionError in sensors_step before; the walk adds its own operations to the step
    assert engine.step_element_ops(cfg) > engine.step_element_ops(cfg.replace(attack_walk=False))


def test_draw_key_rule():
    """``draw_key(k, d) = fold_in(k, d) = split(k, K)[d]`` (variant 0); ``draw_key(k, d, v)`` is the
    threefry hash of the counter ``(v, d)`` written out in NumPy (an independent reference), distinct
    for (d, v) and (v, d); broadcast index arrays give the grid of those keys."""
    master = jr.key(5)
    same = lambda a, b: np.testing.assert_array_equal(jr.key_data(a), jr.key_data(b))  # noqa: E731
    same(noise.draw_key(master, 3), jr.fold_in(master, 3))
    same(noise.draw_key(master, np.arange(6)), jr.split(master, 6))
    same(noise.draw_key(master, 3, 0), jr.fold_in(master, 3))
    grid = noise.draw_key(master, np.array([[0], [1]]), np.arange(3))  # (draw, variant) broadcast
    assert grid.shape == (2, 3)
    kd = np.asarray(jr.key_data(master), np.uint32)
    for d in range(2):
        for v in range(3):
            np.testing.assert_array_equal(jr.key_data(grid[d, v]), _threefry2x32(kd, v, d))
    assert not np.array_equal(jr.key_data(noise.draw_key(master, 2, 7)), jr.key_data(noise.draw_key(master, 7, 2)))


def _threefry2x32(key, x0, x1):
    """Threefry-2x32 (20 rounds, Salmon et al. 2011) of one counter pair, in NumPy."""
    rot = [13, 15, 26, 6, 17, 29, 16, 24]
    m = 0xFFFFFFFF
    ks = [int(key[0]), int(key[1]), (int(key[0]) ^ int(key[1]) ^ 0x1BD11BDA) & m]
    x = [(x0 + ks[0]) & m, (x1 + ks[1]) & m]
    for i in range(5):
        for r in rot[(i % 2) * 4:(i % 2) * 4 + 4]:
            x[0] = (x[0] + x[1]) & m
            x[1] = ((x[1] << r) | (x[1] >> (32 - r))) & m
            x[1] ^= x[0]
        x[0] = (x[0] + ks[(i + 1) % 3]) & m
        x[1] = (x[1] + ks[(i + 2) % 3] + i + 1) & m
    return np.array(x, np.uint32)


def test_host_keys_are_jaxs_keys_bit_for_bit():
    """Concrete keys and indices are hashed on the host (NumPy, no compiled program): the same key
    data as the traced path (the same call under ``jit``) for many keys, draws and variants
    (indices up to 2**32 - 1), and ``master_key(s)`` is ``jr.key(s)``'s data; a traced call still
    takes JAX's path."""
    for seed in (0, 1, 5, 12345, 2**31 - 1):
        np.testing.assert_array_equal(jr.key_data(noise.master_key(seed)), jr.key_data(jr.key(seed)))
        master = jr.key(seed)
        d = np.arange(200, dtype=np.int64)
        v = (d * 2654435761) % 2**32  # the whole uint32 range of variants
        host = noise.draw_key(master, d, v)
        traced = jax.jit(noise.draw_key)(master, jnp.asarray(d, jnp.uint32), jnp.asarray(v, jnp.uint32))
        np.testing.assert_array_equal(jr.key_data(host), jr.key_data(traced))
        np.testing.assert_array_equal(jr.key_data(noise.draw_key(master, 2**32 - 1, 2**32 - 1)),
                                      _threefry2x32(np.asarray(jr.key_data(master), np.uint32), 2**32 - 1, 2**32 - 1))
    with pytest.raises(OverflowError):  # past the counter's range: JAX's own error, as before
        noise.draw_key(jr.key(0), 2**32)


def test_batch_engine_draws_with_the_draw_key_rule():
    """``engine.run`` (independent noise) on the ``kinds`` member, one variant per attack slot (agent 1
    additive, 2 random walk, 3 replay, 4 stealthy drift: ``attack_on`` one-hot, the attack state of
    every kind under vmap): variant v under a master key is ``jaxtvfc.simulate`` with
    ``draw_key(master, v)``, and the keys ``draw_key(master, 0..3)`` given per variant give the same."""
    sc = tiny.scenario("kinds")
    cfg = sc.config
    variants = [sc.params._replace(attack_on=jnp.asarray(np.eye(cfg.n_agents)[v])) for v in range(4)]
    pb = engine.stack_params(variants)
    shared = (False,) * len(jaxtvfc.Params._fields)
    # relvel (zero std) and relres (equal weights) are not drawn by the engine: a cut draw
    assert _noise.IndependentNoise().drawn(cfg, pb, shared) == (True, True, True, False, False)
    master = jr.key(5)
    got = engine.run(cfg, pb, master, noise="independent").summary
    per_key = engine.run(cfg, pb, noise.draw_key(master, np.arange(4)), noise="independent").summary
    for v, p in enumerate(variants):
        one = jax.device_get(jaxtvfc.simulate(sc, noise.draw_key(master, v), params=p, record_every=1).summary)
        for name, a in one._asdict().items():
            np.testing.assert_allclose(np.asarray(getattr(got, name))[v], np.asarray(a), rtol=1e-9, atol=1e-12,
                                       err_msg=f"{name} of variant {v}")
            np.testing.assert_array_equal(np.asarray(getattr(per_key, name))[v], np.asarray(getattr(got, name))[v])
    assert np.ptp(np.asarray(got.min_index)) > 0  # the four kinds act differently
    assert np.all(np.asarray(got.detected)[[0, 1, 2], [0, 1, 2]])  # additive, walk and replay are seen


def test_hash_noise_of_a_variant_is_a_function_of_its_own_key():
    """``engine.run(noise="hash")`` on the same batch as above: reversing the variants and their keys
    reverses the summaries bit for bit (a variant's numbers do not depend on its place in the
    chunk), and the hash generator's numbers are not threefry's."""
    sc = tiny.scenario("kinds")
    cfg = sc.config
    variants = [sc.params._replace(attack_on=jnp.asarray(np.eye(cfg.n_agents)[v])) for v in range(4)]
    keys = noise.draw_key(jr.key(5), np.arange(4))
    fwd = engine.run(cfg, engine.stack_params(variants), keys, noise="hash").summary
    rev = engine.run(cfg, engine.stack_params(variants[::-1]), keys[::-1], noise="hash").summary
    for name in fwd._fields:
        np.testing.assert_array_equal(np.asarray(getattr(rev, name))[::-1], np.asarray(getattr(fwd, name)), err_msg=name)
    ind = engine.run(cfg, engine.stack_params(variants), keys, noise="independent").summary
    assert not np.array_equal(np.asarray(ind.min_index), np.asarray(fwd.min_index))


def _sensed(cfg, p, keys, k):
    """Readings' noise of ``sensors_step`` on ``draw_noise(cfg, key_b, k)`` per key (vmapped):
    ``(gps - x, vel - v, rel_sum_noise, rel_wsum_noise, relvel_wsum_noise)``, each ``(B, N, n)``."""
    t = jnp.asarray(k * cfg.dt)
    des = trajectories.desired(cfg, p, t)
    st = sensors.init_sensors(cfg, p)

    def one(key):
        z = noise.draw_noise(cfg, key, jnp.asarray(k), jnp.float64)
        new, _ = sensors.sensors_step(cfg, p, st, p.x0, p.v0, p.kappa_g, jnp.asarray(k), des, z)
        r = new.readings
        return r.gps - p.x0, r.vel - p.v0, r.rel_sum_noise, r.rel_wsum_noise, r.relvel_wsum_noise

    return [np.asarray(a) for a in jax.jit(jax.vmap(one))(keys)]


def test_sensed_noise_has_the_declared_std():
    """Noise scaling, Monte Carlo over B = 4000 variant keys ``draw_key(master, v)`` (the batch
    engine's keys) on the general-filter member, attack-free: per axis the GPS and velocity errors
    have std ``noise_gps``, ``noise_vel``; the neighbour sums std ``sqrt(n_i) noise_rel`` (presence),
    ``||w_i|| noise_rel`` and ``||w_i|| noise_relvel`` (weights); all means 0; tolerance 5
    standard errors (std: sigma / sqrt(2 N), N = 4000 x 4 agents per axis). Unequal stds per axis
    and per channel, so a swapped or squared sigma shows. Different variants are uncorrelated and
    another step draws other numbers."""
    sc = tiny.scenario("2d_cl_gen")
    cfg = sc.config
    sig = dict(noise_gps=[0.1, 0.3], noise_vel=[0.2, 0.05], noise_rel=[0.3, 0.15], noise_relvel=[0.05, 0.4])
    p = jaxtvfc.with_params(sc, **sig).params
    p = attacks.attack_free(p)
    B = 4000
    keys = noise.draw_key(jr.key(0), np.arange(B))
    gps, vel, rel_s, rel_w, relvel_w = _sensed(cfg, p, keys, 3)
    w = np.asarray(p.edge_weights)
    deg = np.zeros(cfg.n_agents)
    w2 = np.zeros(cfg.n_agents)
    for (i, j), we in zip(cfg.edges, w):
        deg[[i, j]] += 1.0
        w2[[i, j]] += we**2
    assert len(set(w2)) > 1  # unequal weights: the weighted sums differ from the presence sums
    want = {
        "gps": (gps, np.ones(4)[:, None] * sig["noise_gps"]),
        "vel": (vel, np.ones(4)[:, None] * sig["noise_vel"]),
        "rel_sum": (rel_s, np.sqrt(deg)[:, None] * sig["noise_rel"]),
        "rel_wsum": (rel_w, np.sqrt(w2)[:, None] * sig["noise_rel"]),
        "relvel_wsum": (relvel_w, np.sqrt(w2)[:, None] * sig["noise_relvel"]),
    }
    n_samples = B * cfg.n_agents
    for name, (x, std) in want.items():
        u = (x / std).reshape(-1, cfg.dim)  # standardized per agent and axis, pooled over agents
        assert np.all(np.abs(u.mean(0)) < 5 / np.sqrt(n_samples)), (name, u.mean(0))
        assert np.all(np.abs(u.std(0) - 1.0) < 5 / np.sqrt(2 * n_samples)), (name, u.std(0))
    # Variants are different draws: neighbouring variants uncorrelated (pooled over the numbers),
    # and the numbers of one variant uncorrelated with each other (across the variants).
    u = np.concatenate([(x / std).reshape(B, -1) for x, std in want.values()], axis=1)  # (B, 40)
    assert abs(np.mean(u[1:] * u[:-1])) < 5 / np.sqrt(u[1:].size)
    c = np.corrcoef(u[:, :24].T)  # gps, vel and the presence sums: 24 independent numbers
    assert np.all(np.abs(c[~np.eye(24, dtype=bool)]) < 5 / np.sqrt(B))
    gps4 = _sensed(cfg, p, keys[:50], 4)[0]
    assert np.all(gps4 != gps[:50])  # another step, other numbers


def test_rbg_keys_give_standard_normals():
    """``draw_noise`` under vmap with rbg keys (the batch engine's path for non-threefry keys)."""
    cfg = _scenario().config
    z = jax.vmap(lambda kv: noise.draw_noise(cfg, kv, 2, jnp.float64))(jr.split(jr.key(0, impl="rbg"), 3000))
    g = np.asarray(z.gps)
    assert abs(g.mean()) < 5 / np.sqrt(g.size) and abs(g.var() - 1) < 5 * np.sqrt(2 / g.size)
    assert abs(np.mean(g[1:] * g[:-1])) < 5 / np.sqrt(g[1:].size)  # neighbouring variants


def test_drawn_channels_skip_zero_std_channels_and_a_zero_residual():
    sc = _scenario()
    cfg = sc.config
    pb = jaxtvfc.engine.broadcast_params(sc.params._replace(noise_vel=jnp.zeros_like(sc.params.noise_vel)), 2)
    shared = (False,) * len(jaxtvfc.Params._fields)
    # unit weights: every agent's present weights are equal, so the residual channel is not drawn
    assert _noise.IndependentNoise().drawn(cfg, pb, shared) == (True, False, True, False, False)
    assert _noise.CommonNoise().drawn(cfg, pb, shared) == (True,) * 5
    varies = tuple(f == "noise_vel" for f in jaxtvfc.Params._fields)
    assert _noise.HashNoise().drawn(cfg, pb, varies)[1]
    w = np.asarray(sc.params.edge_weights).copy()
    w[0] = 0.5  # agents 0 and 1 now see unequal weights
    pw = jaxtvfc.engine.broadcast_params(sc.params._replace(edge_weights=jnp.asarray(w)), 2)
    assert _noise.IndependentNoise().drawn(cfg, pw, shared)[4]
    w_vary = tuple(f == "edge_weights" for f in jaxtvfc.Params._fields)
    assert _noise.IndependentNoise().drawn(cfg, pb, w_vary)[4]
    w[:] = 0.7  # equal again (not 1): exactly zero residual in the kernel too
    pe = jaxtvfc.engine.broadcast_params(sc.params._replace(edge_weights=jnp.asarray(w)), 2)
    assert not _noise.IndependentNoise().drawn(cfg, pe, shared)[4]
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


def test_hash_normals_moments_and_independence():
    """The ``hash`` generator: standard-normal moments, no correlation across index, step or key."""
    key = jr.key(7)
    n = 200_000
    z = np.asarray(_noise.hash_normals(key, 3, (n,), jnp.float64))
    se = 1 / np.sqrt(n)
    assert abs(z.mean()) < 5 * se
    assert abs(z.var() - 1) < 5 * np.sqrt(2) * se
    assert abs(np.mean(z**4) - 3) < 5 * np.sqrt(96) * se
    assert abs(np.mean(z[1:] * z[:-1])) < 5 * se  # neighbouring counters
    z_next = np.asarray(_noise.hash_normals(key, 4, (n,), jnp.float64))
    z_key = np.asarray(_noise.hash_normals(jr.fold_in(key, 1), 3, (n,), jnp.float64))
    assert abs(np.mean(z * z_next)) < 5 * se and abs(np.mean(z * z_key)) < 5 * se
    np.testing.assert_array_equal(z, np.asarray(_noise.hash_normals(key, 3, (n,), jnp.float64)))
    # Tail probabilities of a standard normal (within Monte Carlo error).
    p2 = np.mean(np.abs(z) > 2.0)
    assert abs(p2 - 0.0455) < 5 * np.sqrt(0.0455 * 0.9545 / n)


def test_threefry_normals_are_jax_random_normal_bit_for_bit():
    """The written-out hash, uniform map and erf-inverse give ``jax.random.normal``'s very bits
    for every key and step (jitted, with the step traced as the engine traces it), a shorter draw
    is a prefix of a longer one (the engine's cut draws), float64 is the float32 draw cast, and a
    2-D batch of keys keeps its shape."""
    keys = jr.split(jr.key(11), 64)
    words = jnp.moveaxis(jr.key_data(keys), -1, 0)
    fast = jax.jit(_noise.threefry_normals, static_argnums=(2, 3))

    @jax.jit
    def ref(keys, k):
        return jax.vmap(lambda kv: noise.standard_normal(jr.fold_in(kv, k), (61,), jnp.float32), out_axes=-1)(keys)

    for k in (0, 1, 5999, 2**31 - 1):
        kk = jnp.asarray(k, jnp.int32)
        got = fast(words, kk, 61, jnp.float32)
        assert got.dtype == jnp.float32 and got.shape == (61, 64)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(ref(keys, kk)))
    k = jnp.asarray(5999, jnp.int32)
    short = fast(words, k, 36, jnp.float64)
    assert short.dtype == jnp.float64 and short.shape == (36, 64)
    np.testing.assert_array_equal(np.asarray(short), np.asarray(ref(keys, k))[:36].astype(np.float64))
    grid = jr.split(jr.key(5), (3, 4))
    got = fast(jnp.moveaxis(jr.key_data(grid), -1, 0), jnp.asarray(9, jnp.int32), 5, jnp.float32)
    want = jax.vmap(jax.vmap(lambda kv: noise.standard_normal(jr.fold_in(kv, 9), (5,), jnp.float32), out_axes=-1),
                    out_axes=1)(grid)  # (5, 3, 4)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_the_written_out_threefry_is_used_only_where_it_is_exact():
    """The engine's own unit test (a noise mode's chunk draw, no public path): threefry
    keys under the partitionable scheme take :func:`threefry_normals`; rbg keys and the
    non-partitionable scheme (other bits) take ``jax.random`` itself, and under both threefry
    schemes the chunk's draws are :func:`draw_noise`'s per key. (rbg keys are drawn under
    ``vmap``, whose RngBitGenerator bits differ from one key's alone: moments only,
    :func:`test_rbg_keys_give_standard_normals`.)"""
    cfg = _scenario().config
    k = jnp.asarray(4)
    assert _noise.written_out_threefry(jr.split(jr.key(0), 2))
    assert not _noise.written_out_threefry(jr.split(jr.key(0, impl="rbg"), 2))
    with jax.threefry_partitionable(False):
        keys = jr.split(jr.key(3), 4)
        assert not _noise.written_out_threefry(keys)
        mode = _noise.IndependentNoise()
        pv, batched = mode.sample(cfg, mode.draw(cfg, keys, k, (True,) * 5), 4, jnp.float64)
        assert batched
        for b in (0, 2):
            for x, y in zip(pv[:5], noise.draw_noise(cfg, keys[b], k, jnp.float64)[:5]):
                np.testing.assert_array_equal(np.asarray(x[..., b]), np.asarray(y))
