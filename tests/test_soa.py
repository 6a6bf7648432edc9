"""The scalarized structure-of-arrays evaluation (:mod:`jaxtvfc.engine._soa`) and the kernel built on it.

* ``scalarize(f)`` equals ``jax.vmap(f)`` on functions exercising every class of primitive
  (elementwise, reductions, cumulative, ``dot_general``, gathers/scatters with constant
  indices, pads, reversals, calls, custom-JVP calls, a ring buffer at a traced index);
* a primitive it does not handle on a batched input is an error naming it, never a fallback; its
  tables hold the primitive objects of this JAX (no stale names);
* ``grad`` through a scalarized function equals ``grad`` of the function;
* the kernel (``common`` noise, the batch of ``tests/test_batch.py``): the twin once per group
  equals the twin per variant (``simulate``); the table does not depend on how chunks group nor
  on the padding lanes; shared numbers baked in give the traced numbers; the engine choice.

soa == vmap over the Configs of the engine matrix: ``tests/test_engine_matrix.py``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
from jax import lax
from jax.extend.core import Primitive

import jaxtvfc
from jaxtvfc import engine
from jaxtvfc.engine import _batched, _choice, _lanes, _soa, _twin
from tests.test_batch import (
    B, BAKED, CHUNK, KEY, SAMPLE, VARY, assert_row, assert_same, batch, scenario, simulated, summary,
)

L = 5  # lanes of the scalarize unit tests


def _scalarized(f, shared=()):
    """``scalarize(f)`` on batch-last inputs (positions in ``shared`` unbatched) -> batch-last."""
    def g(*arrays):
        els = [_soa.to_elements(a, i not in shared) for i, a in enumerate(arrays)]
        out = _soa.scalarize(f, L)(*els)
        return jax.tree.map(lambda e: _soa.from_elements(e, L), out, is_leaf=lambda e: isinstance(e, np.ndarray))
    return g


def _run(f, *xs, shared=()):
    """Eagerly: ``scalarize`` traces ``f`` to its jaxpr and applies its rules either way; a ``jit``
    would compile each unrolled test function (seconds here)."""
    return _scalarized(f, shared)(*xs)


def _vmap(f, *xs, shared=()):
    """The reference: ``jit(vmap(f))`` (eager, every primitive would compile on its own)."""
    axes = tuple(None if i in shared else -1 for i in range(len(xs)))
    return jax.jit(jax.vmap(f, in_axes=axes, out_axes=-1))(*xs)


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


@pytest.mark.parametrize("shared", [(), (1,)], ids=["batched", "y_shared"])
def test_scalarize_equals_vmap(shared):
    """Every function of :func:`_fns` at once (one compile per case), output by output."""
    fns = _fns()

    def every(x, y):
        return {f.__name__: f(x, y) for f in fns}

    k1, k2 = jr.split(jr.key(0))
    x = jr.normal(k1, (3, 3, L))
    y = jr.normal(k2, (3, L)) if 1 not in shared else jr.normal(k2, (3,))
    got, want = _run(every, x, y, shared=shared), _vmap(every, x, y, shared=shared)
    assert set(got) == {f.__name__ for f in fns}
    for name in got:
        leaves_got, leaves_want = jax.tree.leaves(got[name]), jax.tree.leaves(want[name])
        assert len(leaves_got) == len(leaves_want), name
        for i, (g, w) in enumerate(zip(leaves_got, leaves_want)):
            assert g.shape == w.shape, (name, i)
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-12, atol=1e-12, err_msg=f"{name}[{i}]")


def test_traced_indices_ring_buffer():
    """A ring buffer written and read at a traced step index (replay attacks) equals vmap."""
    def f(buf, x, k):
        buf = buf.at[k % 4].set(x)
        return buf, lax.dynamic_slice_in_dim(buf, (k + 1) % 4, 2, axis=0), buf[(k + 3) % 4]

    buf = jr.normal(jr.key(5), (4, 3, L))
    x = jr.normal(jr.key(6), (3, L))
    run = jax.jit(_scalarized(f, shared=(2,)))  # one compile, the index traced
    for k in (0, 2, 5):
        kk = jnp.asarray(k, jnp.int32)
        got, want = run(buf, x, kk), _vmap(f, buf, x, kk, shared=(2,))
        for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
            np.testing.assert_array_equal(np.asarray(g), np.asarray(w))


def test_unknown_primitive_is_an_error():
    """A primitive without a scalarized rule on a batched input is a :class:`JaxtvfcError` naming
    it and the ``JAXTVFC_ENGINE=vmap`` workaround, in one line."""
    x = jr.normal(jr.key(1), (4, L))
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

    x = jr.normal(jr.key(4), (4, L))

    def loss(xb):
        out = _soa.scalarize(f, L)(_soa.to_elements(xb, True))
        return jnp.sum(_soa.from_elements(out, L))

    got = jax.grad(loss)(x)
    want = jax.vmap(jax.grad(f), in_axes=-1, out_axes=-1)(x)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-12)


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


# --------------------------------------------------------------------------------------------
# The kernel: twin groups, chunks, padding lanes, baked shared numbers (common noise)
# --------------------------------------------------------------------------------------------


def test_twin_groups_and_lanes_host_side():
    """The batch holds 3 twin groups (kappa_f in pairs over three values), a chunk of 4 two, the
    last chunk (2 variants and 2 padding rows) one, run as two (at least 2, the last repeated);
    one chunk of 70 runs as 72 lanes, its twin's 72 + 3 as 80; attack numbers alone share one
    twin; per-variant noise gives each variant its own."""
    p, cfg = batch(), scenario().config
    vflags = _batched.batched_mask(VARY)
    g, rep, gidx = _twin.twin_groups(p, vflags, per_variant_noise=False)
    assert g == 3 and gidx.tolist() == [(i // 2) % 3 for i in range(B)]
    kf = np.asarray(p.kappa_f)
    np.testing.assert_array_equal(kf[rep][gidx], kf)  # every variant maps to its own numbers
    only_attack = p._replace(kappa_f=engine.broadcast_params(scenario().params, B).kappa_f)
    assert _twin.twin_groups(only_attack, _batched.batched_mask(_batched.varying_fields(only_attack)), False)[0] == 1
    assert _twin.twin_groups(p, vflags, per_variant_noise=True)[0] == B
    host = jax.tree.map(np.asarray, p)  # (NumPy: no small eager kernel per slice)
    for start in range(0, B, CHUNK):
        chunk = jax.tree.map(lambda x: np.concatenate([x[start:start + CHUNK]] + [x[B - 1:]] * (start + CHUNK - B)),
                             host)  # the last chunk padded by its last row, as the engine does
        assert _twin.twin_groups(chunk, vflags, False)[0] == (2 if start + CHUNK <= B else 1)
        _, (groups, gather, _, _) = _twin.chunk_inputs(cfg, chunk, vflags, "common")
        assert groups == 2 and gather
    assert _lanes.chunk_width(B, 1) == 72 and _lanes.twin_width(72, 3) == (5, 80)
    assert _lanes.chunk_width(CHUNK, 1) == CHUNK and _lanes.twin_width(CHUNK, 2) == (0, CHUNK + 2)


def test_twin_per_group_equals_twin_per_variant():
    """Common noise: the twin computed once per group (3 groups over 70 variants, gathered) gives
    every variant the numbers of ``simulate``, whose twin is its own; so do the shared numbers
    compiled in as constants (``bake_shared``: the branches on them resolved while tracing)."""
    got = summary("common", BAKED)
    for b in SAMPLE:
        assert_row(got, b, simulated(b, KEY), "soa common")
    assert len(np.unique(got.restoration_window)) == 60  # the 60 distinct variants


def test_soa_table_does_not_depend_on_how_chunks_group_nor_on_padding_lanes():
    """One chunk of 70 (3 twin groups, 2 padding variants, 5 padding twin lanes) and 18 chunks of 4
    (2 groups each, the last 1 group run as 2 and 2 padding variants): the same numbers bit for
    bit; the 18 chunks, which share their shared numbers, run one compiled kernel."""
    before = engine.cache_size()
    chunked = engine.run(scenario().config, batch(), KEY, vary=VARY, noise="common", engine=BAKED,
                         chunks=CHUNK).summary
    assert engine.cache_size() - before <= 1
    assert_same(chunked, summary("common", BAKED), f"chunks of {CHUNK}")


def test_baked_kernels_are_keyed_by_the_shared_values():
    """A baked kernel's static key (:class:`_twin.Fixed`) is the shared values: equal (and equally
    hashed) for two chunks of one batch, different when a shared leaf has another value (the
    documented price: another compile)."""
    cfg, p = scenario().config, batch()
    vflags = _batched.batched_mask(VARY)

    def fixed(q, start):
        chunk = jax.tree.map(lambda x: np.asarray(x)[start:start + CHUNK], q)
        return _twin.chunk_inputs(cfg, chunk, vflags, "common", bake=True)[1][3]

    assert fixed(p, 0) == fixed(p, 8) and hash(fixed(p, 0)) == hash(fixed(p, 8))
    assert fixed(p, 0) != fixed(p._replace(gamma=p.gamma * 1.5), 0)
    assert _twin.chunk_inputs(cfg, jax.tree.map(np.asarray, p), vflags, "common")[1][3] is None  # traced


def test_engine_choice_and_bad_engine(monkeypatch):
    cfg = scenario().config
    monkeypatch.delenv(engine.ENGINE_ENV, raising=False)
    assert engine.step_element_ops(cfg) < engine.SOA_MAX_ELEMENT_OPS
    assert engine.choose_engine(cfg) == "soa"
    assert engine.choose_engine(cfg, work=engine.SOA_MIN_WORK / 2) == "vmap"  # compile > savings
    assert engine.choose_engine(cfg, work=engine.SOA_MIN_WORK * 2) == "soa"
    monkeypatch.setenv(engine.ENGINE_ENV, "vmap")
    assert engine.choose_engine(cfg) == "vmap"
    monkeypatch.setenv(engine.ENGINE_ENV, "fast")
    with pytest.raises(ValueError, match=engine.ENGINE_ENV):
        engine.choose_engine(cfg)
    monkeypatch.delenv(engine.ENGINE_ENV)
    # A step past the element-op limit compiles too long unrolled: the row-block swarm kernel from
    # SWARM_MIN_AGENTS agents on, vmap below (a small team with a large step) or for a short call.
    monkeypatch.setattr(_choice, "SOA_MAX_ELEMENT_OPS", engine.step_element_ops(cfg) - 1)
    assert engine.choose_engine(cfg, work=engine.SOA_MIN_WORK * 2) == "vmap"
    monkeypatch.setattr(_choice, "SWARM_MIN_AGENTS", cfg.n_agents)
    assert engine.choose_engine(cfg, work=engine.SOA_MIN_WORK * 2) == "swarm"
    assert engine.choose_engine(cfg, work=engine.SOA_MIN_WORK / 2) == "vmap"
    assert _choice.swarm_lanes(cfg) == _choice.SWARM_MAX_LANES
    monkeypatch.setattr(_choice, "SWARM_MAX_ROW_LANES", cfg.n_agents * 51 + 1)
    assert _choice.swarm_lanes(cfg) == 51  # agents x lanes capped
    with pytest.raises(engine.EngineError, match="engine: one of soa, swarm, vmap"):
        engine.run(cfg, batch(), KEY, engine="fast")
