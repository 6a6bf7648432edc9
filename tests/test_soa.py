"""The scalarized structure-of-arrays evaluation (:mod:`jaxtvfc.engine._soa`) and the kernel built on it.

* ``scalarize(f)`` equals ``jax.vmap(f)`` on functions exercising every class of primitive
  (elementwise, reductions, cumulative, ``dot_general``, gathers/scatters with constant
  indices, pads, reversals, calls, custom-JVP calls);
* a primitive it does not handle on a batched input is an error naming it, never a fallback; its
  tables hold the primitive objects of this JAX (no stale names);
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
from jax.extend.core import Primitive

import jaxtvfc
from jaxtvfc import attacks
from jaxtvfc import engine
from jaxtvfc import io as _resources
from jaxtvfc.engine import _batched, _lanes, _soa, _twin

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

    @jax.custom_vjp
    def cube(a):
        return a * a * a

    cube.defvjp(lambda a: (cube(a), a), lambda a, ct: (3.0 * a * a * ct,))

    def calls(x, y):  # nested jit, custom_jvp (logsumexp, softplus), custom_vjp, checkpoint, clip
        inner = jax.jit(lambda a: jnp.tanh(a) * 2.0)
        return (inner(x), jax.nn.logsumexp(x, axis=0), jax.nn.softplus(y), jnp.clip(x, -0.2, y[0]),
                lax.stop_gradient(x) + x, cube(y), jax.checkpoint(lambda a: jnp.sin(a) * a)(x))

    return [mix, reduce, linalg, structure, calls]


@pytest.mark.slow  # 21 s in the measured default run: out of the few-minute suite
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
    """A primitive without a scalarized rule on a batched input is a :class:`JaxtvfcError` naming
    it and the ``JAXTVFC_ENGINE=vmap`` workaround, in one line."""
    x = jr.normal(jr.key(1), (4, B))
    with pytest.raises(engine.UnsupportedPrimitiveError, match="'sort'.*JAXTVFC_ENGINE=vmap") as info:
        _run(lambda a: jnp.sort(a), x)
    assert isinstance(info.value, jaxtvfc.JaxtvfcError) and "\n" not in str(info.value)
    assert info.value.primitive == "sort"
    # on shared inputs any primitive is fine (bound as is)
    out = _run(lambda a, b: jnp.sort(b) + a[0], x, jnp.arange(4.0)[::-1], shared=(1,))
    np.testing.assert_allclose(np.asarray(out), np.asarray(jnp.arange(4.0)[:, None] + x[0][None, :]))


def test_primitive_tables_are_this_jax_s_primitives():
    """Every table entry is a primitive object (so a name JAX dropped fails at import); the
    checkpoint and custom-rule calls are among the inlined calls."""
    handled = _soa.handled_primitives()
    assert handled and all(isinstance(p, Primitive) for p in handled)
    calls = {p.name for p in _soa._CALLS}
    assert {"jit", "remat2", "custom_jvp_call", "custom_vjp_call"} <= calls  # remat2: jax.checkpoint
    f = jax.checkpoint(lambda a: jnp.sin(a) * 2.0)
    assert _soa.unhandled(f, jax.ShapeDtypeStruct((3,), jnp.float64)) == frozenset()
    assert _soa.unhandled(jnp.sort, jax.ShapeDtypeStruct((3,), jnp.float64)) == {lax.sort_p}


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
    p = engine.broadcast_params(sc.params, n)
    scale = np.linspace(0.3, 2.0, n).reshape((n,) + (1,) * (p.attack_bias.ndim - 1))
    gains = (1.0 + (np.arange(n) % n_gains) / n_gains).reshape((n,) + (1,) * (p.kappa_g.ndim - 1))
    return p._replace(attack_bias=p.attack_bias * scale, kappa_g=p.kappa_g * gains)


@pytest.fixture(scope="module")
def short():
    sc = jaxtvfc.load_scenario(_resources.sweeps_dir() / "studies" / "base_sim.toml")
    cfg = dataclasses.replace(sc.config, mode="cl_gain", duration=1.5)
    return sc._replace(config=cfg)


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
def test_twin_groups_host_side(short):
    p = _sweep_params(short, 6, 3)
    vflags = _batched.batched_mask(_batched.varying_fields(p))
    g, rep, gidx = _twin.twin_groups(p, vflags, per_variant_noise=False)
    assert g == 3 and sorted(set(gidx.tolist())) == [0, 1, 2]
    kg = np.asarray(p.kappa_g)
    np.testing.assert_array_equal(kg[rep][gidx], kg)  # every variant maps to its own numbers
    only_attack = p._replace(kappa_g=engine.broadcast_params(short.params, 6).kappa_g)
    only_mask = _batched.batched_mask(_batched.varying_fields(only_attack))
    assert _twin.twin_groups(only_attack, only_mask, False)[0] == 1
    assert _twin.twin_groups(p, vflags, per_variant_noise=True)[0] == 6


@pytest.mark.slow  # 53 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("n_gains", [1, 3])
def test_twin_per_group_equals_twin_per_variant(short, n_gains):
    """Common noise: the grouped twin gives the numbers of ``simulate`` per variant."""
    cfg = short.config
    p = _sweep_params(short, 6, n_gains)
    key = jr.key(7)
    got = engine.run(cfg, p, key, noise="common", engine="soa").summary
    assert attacks.ATTACK_FIELDS  # the grouping relies on the declared attack fields
    for b in (0, 4):
        one = jaxtvfc.simulate(short, key, params=engine.take(p, b, b + 1)._replace(
            **{f: getattr(p, f)[b] for f in p._fields})).summary
        for f in one._fields:
            np.testing.assert_allclose(np.asarray(getattr(got, f))[b], np.asarray(getattr(one, f)),
                                       rtol=1e-9, atol=1e-12, err_msg=f)


@pytest.mark.slow  # 68 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("noise", ["common", "independent"])
def test_engines_agree(short, noise):
    cfg = short.config
    p = _sweep_params(short, 4, 2)
    a = engine.run(cfg, p, jr.key(1), noise=noise, engine="soa").summary
    b = engine.run(cfg, p, jr.key(1), noise=noise, engine="vmap").summary
    for f in a._fields:
        np.testing.assert_allclose(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)),
                                   rtol=1e-9, atol=1e-12, err_msg=f)


@pytest.mark.slow  # 48 s in the measured default run: out of the few-minute suite
def test_soa_table_does_not_depend_on_how_chunks_group(short):
    """Chunks of 2, 3 and 6 variants hold 1, 2 or 3 twin groups: the same numbers bit for bit."""
    p = _sweep_params(short, 6, 3)
    runs = [engine.run(short.config, p, jr.key(3), noise="common", engine="soa", chunks=c).summary
            for c in (2, 3, 6)]
    for r in runs[1:]:
        for f in r._fields:
            np.testing.assert_array_equal(np.asarray(getattr(r, f)), np.asarray(getattr(runs[0], f)), err_msg=f)


def test_stride_friendly_lane_counts():
    """The smallest multiple of 8 at or above n with at most ``twos`` factors of 2 (n < 64 as is)."""
    for twos in (3, 4):
        for n in list(range(1, 200)) + [511, 512, 4096, 8191, 8192, 8199, 16384]:
            m = _lanes.stride_friendly(n, twos)
            if n < 64:
                assert m == n
                continue
            assert m >= n and m % 8 == 0 and m % 2 ** (twos + 1) != 0
            assert all(c % 8 or c % 2 ** (twos + 1) == 0 for c in range(n, m))  # the smallest
    assert _lanes.stride_friendly(8192, 3) == 8200 and _lanes.stride_friendly(8199, 3) == 8200


@pytest.mark.slow  # 107 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("noise", ["common", "independent"])
def test_padding_lanes_change_no_number(short, noise):
    """A chunk of 70 variants runs as 72 (two padding variants) and, under common noise with 3
    twin groups, 72 + 3 + 5 lanes (:func:`_lanes.stride_friendly`); chunks of 35 are not padded.
    Every variant's numbers are the same bit for bit."""
    p = _sweep_params(short, 70, 3)
    key = jr.key(4)
    if noise == "common":
        assert _twin.twin_groups(p, _batched.batched_mask(_batched.varying_fields(p)), False)[0] == 3
        assert _lanes.stride_friendly(72 + 3, 4) == 80
    runs = [engine.run(short.config, p, key, noise=noise, engine="soa", chunks=engine.Chunks(c, jax.devices()[:1]), record=engine.Record(n_steps=40)).summary for c in (70, 35)]
    for f in runs[0]._fields:
        np.testing.assert_array_equal(np.asarray(getattr(runs[0], f)), np.asarray(getattr(runs[1], f)), err_msg=f)


@pytest.mark.slow  # 86 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("noise", ["common", "independent"])
def test_baked_shared_numbers_equal_traced_ones(short, noise):
    """``bake_shared``: the shared leaves compiled in as constants give the numbers of the traced
    kernel (the branches on them resolved while tracing); chunks with the same shared values reuse
    one compiled kernel, other values compile another (the documented price)."""
    p = _sweep_params(short, 6, 3)
    traced = engine.run(short.config, p, jr.key(2), noise=noise, engine="soa", chunks=3).summary
    before = engine.cache_size()
    baked = engine.run(short.config, p, jr.key(2), noise=noise, engine=engine.Engine("soa", bake_shared=True), chunks=3).summary
    assert engine.cache_size() == before + 1  # two chunks, one kernel
    for f in traced._fields:
        np.testing.assert_allclose(np.asarray(getattr(baked, f)), np.asarray(getattr(traced, f)),
                                   rtol=1e-12, atol=1e-14, err_msg=f)
    other = p._replace(kappa_f=p.kappa_f * 1.5)  # a shared leaf with another value
    again = engine.run(short.config, other, jr.key(2), noise=noise, engine=engine.Engine("soa", bake_shared=True), chunks=3).summary
    assert engine.cache_size() == before + 2
    want = engine.run(short.config, other, jr.key(2), noise=noise, engine="soa", chunks=3).summary
    np.testing.assert_allclose(np.asarray(again.restoration_window), np.asarray(want.restoration_window),
                               rtol=1e-12, atol=1e-14)


@pytest.mark.slow  # 4 s in the measured default run: out of the few-minute suite
def test_engine_choice_and_bad_engine(short, monkeypatch):
    monkeypatch.delenv(engine.ENGINE_ENV, raising=False)
    assert engine.choose_engine(short.config) == "soa"
    assert engine.choose_engine(short.config, work=engine.SOA_MIN_WORK / 2) == "vmap"  # compile > savings
    assert engine.choose_engine(short.config, work=engine.SOA_MIN_WORK * 2) == "soa"
    monkeypatch.setenv(engine.ENGINE_ENV, "vmap")
    assert engine.choose_engine(short.config) == "vmap"
    monkeypatch.setenv(engine.ENGINE_ENV, "fast")
    with pytest.raises(ValueError, match=engine.ENGINE_ENV):
        engine.choose_engine(short.config)
    monkeypatch.delenv(engine.ENGINE_ENV)
    big = jaxtvfc.make_scenario(scenario=dict(n_agents=96, dim=2, duration=1.0, mode="cl_gain"),
                                graph=dict(kind="ring_with_chords"))
    assert engine.step_element_ops(big.config) > engine.SOA_MAX_ELEMENT_OPS
    assert engine.choose_engine(big.config) == "vmap"
    with pytest.raises(ValueError, match="engine"):
        engine.run(short.config, _sweep_params(short, 2, 1), jr.key(0), engine="fast").summary



@pytest.mark.slow  # 16 s in the measured default run: out of the few-minute suite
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
