"""The scalarized structure-of-arrays evaluation (:mod:`jaxtvfc.engine._soa`) and the kernel built on it.

* ``scalarize(f)`` equals ``jax.vmap(f)`` on functions exercising every class of primitive
  (elementwise, reductions, cumulative, ``dot_general``, gathers/scatters with constant
  indices, pads, reversals, calls, custom-JVP calls);
* a primitive it does not handle on a batched input is an error naming it, never a fallback;
* ``grad`` through a scalarized function equals ``grad`` of the function;
* the kernel: the twin once per group equals the twin per variant; the engines agree.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
from jax import lax

import jaxtvfc
from jaxtvfc import attacks
from jaxtvfc import io as _resources
from jaxtvfc.engine import _soa
from jaxtvfc.engine import batch

B = 5


def _run(f, *xs, shared=()):
    """``scalarize(f)`` on batch-last inputs (positions in ``shared`` unbatched) -> batch-last."""
    def g(*arrays):
        els = [_soa.to_elements(a, i not in shared) for i, a in enumerate(arrays)]
        out = _soa.scalarize(f, B)(*els)
        return jax.tree.map(lambda e: _soa.from_elements(e, B), out, is_leaf=lambda e: isinstance(e, np.ndarray))
    return jax.jit(g)(*xs)


def _vmap(f, *xs, shared=()):
    axes = tuple(None if i in shared else -1 for i in range(len(xs)))
    return jax.vmap(f, in_axes=axes, out_axes=-1)(*xs)


def _fns():
    def mix(x, y):  # elementwise, broadcasting, selects, integer ops, transcendental
        a = jnp.where(x > 0.1, jnp.sin(x) * y[0], jnp.exp(-x) + 1.0)
        i = (jnp.abs(x) * 10).astype(jnp.int32) % 3
        return a + i.astype(x.dtype) - jnp.maximum(x, y[1]) ** 2

    def reduce(x, y):  # reductions, cumulative, argmax, norms
        return (jnp.sum(x, axis=0), jnp.max(x * y[0], axis=1), jnp.cumsum(x, axis=1),
                jnp.prod(x + 2.0), jnp.argmax(x, axis=0), jnp.linalg.norm(x, axis=-1))

    def linalg(x, y):  # dot_general, einsum with batch dims, transpose
        m = x[:2, :2]
        return (x @ x.T, jnp.einsum("ij,kj->ik", x, y[:, None] * x), m @ y[:2], jnp.trace(m),
                jnp.einsum("aij,ajk->aik", x[None] * 1.5, x.T[None]))

    def structure(x, y):  # gathers/scatters with constant indices, pad, rev, concat, reshape
        idx = jnp.array([[0, 1], [2, 0], [1, 2]])
        g = x[idx, 0] * y[idx[:, :1]]
        s = jnp.zeros((4, 3)).at[jnp.array([0, 2, 2])].add(x[:3]).at[1].set(y[:3])
        p = jnp.pad(x, ((1, 0), (0, 2)), constant_values=y[0])
        return (g, s, p, x[::-1, ::2], jnp.concatenate([x, y[:3, None]], axis=1).reshape(-1),
                jnp.roll(x, 1, axis=0), jnp.tile(y[:2], 3))

    def calls(x, y):  # nested jit, custom_jvp (logsumexp, softplus), clip, stop_gradient
        inner = jax.jit(lambda a: jnp.tanh(a) * 2.0)
        return (inner(x), jax.nn.logsumexp(x, axis=0), jax.nn.softplus(y), jnp.clip(x, -0.2, y[0]),
                lax.stop_gradient(x) + x)

    return [mix, reduce, linalg, structure, calls]


@pytest.mark.parametrize("fn", _fns(), ids=lambda f: f.__name__)
@pytest.mark.parametrize("shared", [(), (1,)])
def test_scalarize_equals_vmap(fn, shared):
    k1, k2 = jr.split(jr.key(0))
    x = jr.normal(k1, (3, 3, B))
    y = jr.normal(k2, (3, B)) if 1 not in shared else jr.normal(k2, (3,))
    got, want = _run(fn, x, y, shared=shared), _vmap(fn, x, y, shared=shared)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        assert g.shape == w.shape
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-12, atol=1e-12)


def test_unknown_primitive_is_an_error():
    x = jr.normal(jr.key(1), (4, B))
    with pytest.raises(NotImplementedError, match="sort"):
        _run(lambda a: jnp.sort(a), x)
    # on shared inputs any primitive is fine (bound as is)
    out = _run(lambda a, b: jnp.sort(b) + a[0], x, jnp.arange(4.0)[::-1], shared=(1,))
    np.testing.assert_allclose(np.asarray(out), np.asarray(jnp.arange(4.0)[:, None] + x[0][None, :]))


def test_grad_through_scalarize():
    def f(x):
        return jnp.sum(jnp.tanh(x) * x[::-1]) + jnp.max(x)

    x = jr.normal(jr.key(4), (4, B))

    def loss(xb):
        out = _soa.scalarize(f, B)(_soa.to_elements(xb, True))
        return jnp.sum(_soa.from_elements(out, B))

    got = jax.grad(loss)(x)
    want = jax.vmap(jax.grad(f), in_axes=-1, out_axes=-1)(x)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-12)


def _sweep_params(sc, n, n_gains):
    p = batch.broadcast_params(sc.params, n)
    scale = np.linspace(0.3, 2.0, n).reshape((n,) + (1,) * (p.attack_bias.ndim - 1))
    gains = (1.0 + (np.arange(n) % n_gains) / n_gains).reshape((n,) + (1,) * (p.kappa_g.ndim - 1))
    return p._replace(attack_bias=p.attack_bias * scale, kappa_g=p.kappa_g * gains)


@pytest.fixture(scope="module")
def short():
    sc = jaxtvfc.load_scenario(_resources.sweeps_dir() / "studies" / "base_sim.toml")
    cfg = dataclasses.replace(sc.config, mode="cl_gain", duration=1.5)
    return sc._replace(config=cfg)


def test_twin_groups_host_side(short):
    p = _sweep_params(short, 6, 3)
    vflags = batch._varying_leaves(p)
    g, rep, gidx = batch._twin_groups(p, vflags, noise_batched=False)
    assert g == 3 and sorted(set(gidx.tolist())) == [0, 1, 2]
    kg = np.asarray(p.kappa_g)
    np.testing.assert_array_equal(kg[rep][gidx], kg)  # every variant maps to its own numbers
    only_attack = p._replace(kappa_g=batch.broadcast_params(short.params, 6).kappa_g)
    assert batch._twin_groups(only_attack, batch._varying_leaves(only_attack), False)[0] == 1
    assert batch._twin_groups(p, vflags, noise_batched=True)[0] == 6


@pytest.mark.parametrize("n_gains", [1, 3])
def test_twin_per_group_equals_twin_per_variant(short, n_gains):
    """Common noise: the grouped twin gives the numbers of ``simulate`` per variant."""
    cfg = short.config
    p = _sweep_params(short, 6, n_gains)
    key = jr.key(7)
    got = batch.run_batch_fast(cfg, p, key, noise="crn", engine="soa")
    assert attacks.ATTACK_FIELDS  # the grouping relies on the declared attack fields
    for b in (0, 4):
        one = jaxtvfc.simulate(short, key, params=batch.take(p, b, b + 1)._replace(
            **{f: getattr(p, f)[b] for f in p._fields})).summary
        for f in one._fields:
            np.testing.assert_allclose(np.asarray(getattr(got, f))[b], np.asarray(getattr(one, f)),
                                       rtol=1e-9, atol=1e-12, err_msg=f)


@pytest.mark.parametrize("noise", ["crn", "independent"])
def test_engines_agree(short, noise):
    cfg = short.config
    p = _sweep_params(short, 4, 2)
    a = batch.run_batch_fast(cfg, p, jr.key(1), noise=noise, engine="soa")
    b = batch.run_batch_fast(cfg, p, jr.key(1), noise=noise, engine="vmap")
    for f in a._fields:
        np.testing.assert_allclose(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)),
                                   rtol=1e-9, atol=1e-12, err_msg=f)


def test_soa_table_does_not_depend_on_how_chunks_group(short):
    """Chunks of 2, 3 and 6 variants hold 1, 2 or 3 twin groups: the same numbers bit for bit."""
    p = _sweep_params(short, 6, 3)
    runs = [batch.run_batch_fast(short.config, p, jr.key(3), noise="crn", engine="soa", chunk_size=c)
            for c in (2, 3, 6)]
    for r in runs[1:]:
        for f in r._fields:
            np.testing.assert_array_equal(np.asarray(getattr(r, f)), np.asarray(getattr(runs[0], f)), err_msg=f)


def test_stride_friendly_lane_counts():
    """The smallest multiple of 8 at or above n with at most ``twos`` factors of 2 (n < 64 as is)."""
    for twos in (3, 4):
        for n in list(range(1, 200)) + [511, 512, 4096, 8191, 8192, 8199, 16384]:
            m = batch._stride_friendly(n, twos)
            if n < 64:
                assert m == n
                continue
            assert m >= n and m % 8 == 0 and m % 2 ** (twos + 1) != 0
            assert all(c % 8 or c % 2 ** (twos + 1) == 0 for c in range(n, m))  # the smallest
    assert batch._stride_friendly(8192, 3) == 8200 and batch._stride_friendly(8199, 3) == 8200


@pytest.mark.parametrize("noise", ["crn", "independent"])
def test_padding_lanes_change_no_number(short, noise):
    """A chunk of 70 variants runs as 72 (two padding variants) and, under common noise with 3
    twin groups, 72 + 3 + 5 lanes (:func:`batch._stride_friendly`); chunks of 35 are not padded.
    Every variant's numbers are the same bit for bit."""
    p = _sweep_params(short, 70, 3)
    key = jr.key(4)
    if noise == "crn":
        assert batch._twin_groups(p, batch._varying_leaves(p), False)[0] == 3
        assert batch._stride_friendly(72 + 3, 4) == 80
    runs = [batch.run_batch_fast(short.config, p, key, noise=noise, engine="soa", chunk_size=c, n_steps=40,
                                 devices=jax.devices()[:1]) for c in (70, 35)]
    for f in runs[0]._fields:
        np.testing.assert_array_equal(np.asarray(getattr(runs[0], f)), np.asarray(getattr(runs[1], f)), err_msg=f)


@pytest.mark.parametrize("noise", ["crn", "independent"])
def test_baked_shared_numbers_equal_traced_ones(short, noise):
    """``bake_shared``: the shared leaves compiled in as constants give the numbers of the traced
    kernel (the branches on them resolved while tracing); chunks with the same shared values reuse
    one compiled kernel, other values compile another (the documented price)."""
    p = _sweep_params(short, 6, 3)
    traced = batch.run_batch_fast(short.config, p, jr.key(2), noise=noise, engine="soa", chunk_size=3)
    before = batch.fast_cache_size()
    baked = batch.run_batch_fast(short.config, p, jr.key(2), noise=noise, engine="soa", chunk_size=3,
                                 bake_shared=True)
    assert batch.fast_cache_size() == before + 1  # two chunks, one kernel
    for f in traced._fields:
        np.testing.assert_allclose(np.asarray(getattr(baked, f)), np.asarray(getattr(traced, f)),
                                   rtol=1e-12, atol=1e-14, err_msg=f)
    other = p._replace(kappa_f=p.kappa_f * 1.5)  # a shared leaf with another value
    again = batch.run_batch_fast(short.config, other, jr.key(2), noise=noise, engine="soa", chunk_size=3,
                                 bake_shared=True)
    assert batch.fast_cache_size() == before + 2
    want = batch.run_batch_fast(short.config, other, jr.key(2), noise=noise, engine="soa", chunk_size=3)
    np.testing.assert_allclose(np.asarray(again.restoration_window), np.asarray(want.restoration_window),
                               rtol=1e-12, atol=1e-14)


def test_engine_choice_and_bad_engine(short, monkeypatch):
    monkeypatch.delenv(batch.ENGINE_ENV, raising=False)
    assert batch.choose_engine(short.config) == "soa"
    assert batch.choose_engine(short.config, work=batch.SOA_MIN_WORK / 2) == "vmap"  # compile > savings
    assert batch.choose_engine(short.config, work=batch.SOA_MIN_WORK * 2) == "soa"
    monkeypatch.setenv(batch.ENGINE_ENV, "vmap")
    assert batch.choose_engine(short.config) == "vmap"
    monkeypatch.setenv(batch.ENGINE_ENV, "fast")
    with pytest.raises(ValueError, match=batch.ENGINE_ENV):
        batch.choose_engine(short.config)
    monkeypatch.delenv(batch.ENGINE_ENV)
    big = jaxtvfc.make_scenario(scenario=dict(n_agents=96, dim=2, duration=1.0, mode="cl_gain"),
                                graph=dict(kind="ring_with_chords"))
    assert batch.step_element_ops(big.config) > batch.SOA_MAX_ELEMENT_OPS
    assert batch.choose_engine(big.config) == "vmap"
    with pytest.raises(ValueError, match="engine"):
        batch.run_batch_fast(short.config, _sweep_params(short, 2, 1), jr.key(0), engine="fast")



def test_traced_indices_ring_buffer():
    """A ring buffer written and read at a traced step index (replay attacks) equals vmap."""
    def f(buf, x, k):
        buf = buf.at[k % 4].set(x)
        return buf, lax.dynamic_slice_in_dim(buf, (k + 1) % 4, 2, axis=0), buf[(k + 3) % 4]

    buf = jr.normal(jr.key(5), (4, 3, B))
    x = jr.normal(jr.key(6), (3, B))
    for k in (0, 2, 5):
        kk = jnp.asarray(k, jnp.int32)
        got = _run(f, buf, x, kk, shared=(2,))
        want = _vmap(f, buf, x, kk, shared=(2,))
        for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
            np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
