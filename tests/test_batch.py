"""The batch engine :func:`jaxtvfc.engine.run` (batch-last SoA, batch-level RNG, chunks).

* ``independent`` noise with ``(B,)`` keys, with a master key (variant v gets ``fold_in(key, v)``)
  and :func:`jaxtvfc.engine.run_batch` give each variant the numbers :func:`jaxtvfc.simulate`
  gives it with that key (~1e-10); ``common`` noise: ``tests/test_soa.py``;
* independent streams do not depend on chunk size, padding or a variant's position (item 3 of
  issue 11; hash noise: its generator's own test in ``tests/test_noise.py``);
* a second chunk / call with new numbers does not recompile (STYLE F29); chunks built on demand
  from a callable give the same table.

The batch here (:func:`batch`) is shared with ``tests/test_soa.py``, ``tests/test_devices.py`` and
``tests/test_engine_api.py``: one tiny member (``tests/tiny.py``), 70 variants, the same ``vary``
and the same chunk sizes everywhere, so those files compile the same few kernels.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import engine
from tests import tiny
from tests.helpers import tol

MEMBER = "2d_cl_gain_iso"  # 2-D, cooperative localization and gain tuning: the attack-free twin is on
B = 70  # past 64 variants: the chunk runs as 72 lanes (its twin's lanes padded too, tests/test_soa.py)
SPLIT = 24  # chunks of at most 24: three equal calls of 24 lanes, the last holding variants 48-69 and 2 padding lanes
CHUNK = 4  # chunks of 4 (another kernel): 2 twin groups each, the last 2 variants and 2 padding lanes
VARY = ("attack_t_start", "kappa_f")
KEY = jr.key(4)
BAKED = engine.Engine("soa", bake_shared=True)  # the common-noise kernel here: what a sweep runs


def scenario() -> jaxtvfc.Scenario:
    return tiny.scenario(MEMBER)


@functools.lru_cache(maxsize=None)
def batch() -> jaxtvfc.Params:
    """B variants of one Config: agent 1's attack onset over 20 steps (attack numbers: the twin
    does not read them), and kappa_f in pairs over three values (0, 0, 1, 1, 2, 2, 0, 0, ...:
    three twin groups in the batch, two in a chunk of 4, one in the last); 60 distinct variants.
    (The member's attack bias would not do: GPS rejection keeps it out of every summary.)"""
    p = engine.broadcast_params(scenario().params, B)
    i = np.arange(B)
    onset = np.asarray(p.attack_t_start).copy()
    onset[:, 0] = 0.015 + tiny.DT * (i % 20)
    return p._replace(attack_t_start=jnp.asarray(onset), kappa_f=jnp.asarray(1.5 + 0.25 * ((i // 2) % 3)))


def one(b: int, p: jaxtvfc.Params | None = None) -> jaxtvfc.Params:
    """Variant b's own (unbatched) Params."""
    return jax.tree.map(lambda x: x[b], batch() if p is None else p)


@functools.lru_cache(maxsize=None)
def summary(noise: str, kind: engine.Engine | str | None = None, chunk: int | None = None):
    """The batch's summaries (host arrays, batch first) under ``KEY``, run once per (noise, engine,
    chunk size) for every test that asks for them."""
    return engine.run(scenario().config, batch(), KEY, vary=VARY, noise=noise, engine=kind, chunks=chunk).summary


def simulated(b: int, key, p: jaxtvfc.Params | None = None):
    """``jaxtvfc.simulate`` of variant b with ``key`` (the member's one compiled run)."""
    return jax.device_get(jaxtvfc.simulate(scenario(), key, params=one(b, p)).summary)


def assert_row(got, b: int, want, err: str = "") -> None:
    """Row b of a batch Summary equals a one-scenario Summary (floats to rounding)."""
    for name in want._fields:
        x, y = np.asarray(getattr(got, name))[b], np.asarray(getattr(want, name))
        if np.issubdtype(y.dtype, np.floating):
            np.testing.assert_allclose(x, y, **tol(np.float64), err_msg=f"{err} variant {b}: {name}")
        else:
            np.testing.assert_array_equal(x, y, err_msg=f"{err} variant {b}: {name}")


def assert_same(a, b, err: str = "") -> None:
    """Two batch Summaries are the same bit for bit."""
    for name in a._fields:
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)),
                                      err_msg=f"{err} {name}")


SAMPLE = (0, 1, 2, 5, 37, 69)  # both members of a pair, every kappa_f and twin group, the last variant


def test_independent_keys_and_run_batch_equal_simulate():
    """``independent`` with ``(B,)`` keys reproduces ``simulate(key_b)``, and so does ``run_batch``
    (summary mode); a master key gives variant v the key ``fold_in(master, v)``."""
    cfg, p = scenario().config, batch()
    keys = engine.seed_keys(3, B)
    per_key = engine.run(cfg, p, keys, vary=VARY, noise="independent").summary
    by_batch = engine.run_batch(cfg, p, keys).summary
    master = summary("independent", "vmap")
    assert_same(by_batch, per_key, "run_batch")
    for b in SAMPLE:
        assert_row(per_key, b, simulated(b, keys[b]), "(B,) keys")
        assert_row(master, b, simulated(b, jr.fold_in(KEY, b)), "master key")
    # variants 0 and 60 have the same numbers, not the same draw
    assert master.restoration_window[0] != master.restoration_window[60]


def test_independent_streams_do_not_depend_on_chunk_size_or_position():
    """Variant v's noise is a function of (master key, v, step): the same summaries bit for bit in
    one chunk of 70 (2 padding lanes) and in chunks of at most 24 (three calls of 24 lanes:
    variants 48-69 in lanes 0-21 of the last, then 2 padding lanes), and a variant moved to
    another position with its key keeps its numbers.
    (Other lane counts: the 35 per device of ``tests/test_devices.py``.)"""
    whole, split = summary("independent", "vmap"), summary("independent", "vmap", SPLIT)
    assert_same(split, whole, f"chunks of {SPLIT}")
    # The same variants in reversed order; the per-variant keys travel with them.
    keys = jax.vmap(jr.fold_in, in_axes=(None, 0))(KEY, jnp.arange(B, dtype=jnp.uint32))
    rev_p = jax.tree.map(lambda x: x[::-1], batch())
    rev = engine.run(scenario().config, rev_p, keys[::-1], vary=VARY, noise="independent", chunks=SPLIT).summary
    assert_same(jax.tree.map(lambda x: x[::-1], rev), whole, "reversed")


def test_second_chunk_and_call_do_not_recompile():
    """Three chunks (the last padded from 22), then new numbers and a new key: the one kernel."""
    summary("independent", "vmap", SPLIT)  # compiled (or reused) once
    before = engine.cache_size()
    p2 = batch()._replace(attack_t_start=batch().attack_t_start + tiny.DT, kappa_f=batch().kappa_f + 1.0)
    r2 = engine.run(scenario().config, p2, jr.key(5), vary=VARY, noise="independent", chunks=SPLIT).summary
    assert engine.cache_size() == before
    assert r2.restoration.shape == (B,)
    # the new numbers did run: variants 0 and 69 are simulate of their new Params with their keys
    for b in (0, B - 1):
        assert_row(r2, b, simulated(b, jr.fold_in(jr.key(5), b), p2), "new numbers")


def test_a_chunked_run_makes_equal_calls(monkeypatch):
    """``engine.run`` with chunks of at most 24 runs the 70 variants as three calls of 24 lanes."""
    from jaxtvfc.engine import _run

    widths = []
    real = _run.chunk

    def spy(spec, *args):
        widths.append(spec.batch)
        return real(spec, *args)

    monkeypatch.setattr(_run, "chunk", spy)
    got = engine.run(scenario().config, batch(), KEY, vary=VARY, noise="independent", engine="vmap",
                     chunks=SPLIT).summary
    assert widths == [24, 24, 24]
    assert_same(got, summary("independent", "vmap", SPLIT), "the spied run")


def test_calls_are_as_few_as_the_chunk_size_allows_and_equal():
    """A batch runs in ``ceil(B / size)`` calls, no call over ``size`` variants, and the calls
    equal: the padding is under one variant per call (chunks of 51 for 64 variants were two calls
    of 51, 38 of the 102 lanes padding; now two of 32)."""
    from jaxtvfc.engine._lanes import balanced_chunk

    for size in (1, 2, 3, 7, 24, 35, 51, 64, 65, 69, 70, 500):
        for n in (1, 2, 5, 64, B, 1000, 10_001):
            per = balanced_chunk(n, size)
            calls = -(-n // per)
            assert per <= min(size, n) and calls == -(-n // min(size, n)), (n, size, per)
            assert calls * per - n < calls, (n, size, per)
    assert balanced_chunk(64, 51) == 32


def test_callable_params_chunks_built_on_demand():
    cfg, p = scenario().config, batch()
    lazy = engine.run(cfg, lambda a, b: engine.take(p, a, b), KEY, batch=B, vary=VARY, noise="independent",
                      chunks=SPLIT).summary
    assert_same(lazy, summary("independent", "vmap", SPLIT), "callable")
    with pytest.raises(engine.EngineError, match="batch: required"):
        engine.run(cfg, lambda a, b: engine.take(p, a, b), KEY, noise="independent")


class _Compiles:
    """XLA compiles (``jax.monitoring``'s backend-compile event) while the block runs."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.n = 0

    def __call__(self, event, duration_secs, **kwargs):
        self.n += event == self.EVENT

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self)


def test_chunk_preparation_compiles_no_small_programs():
    """The host-side steps before a kernel (padding a chunk's rows, a sweep chunk's Params, the
    engine choice's op count, the noise keys, the twin's attack-free Params) compile nothing: each small program compiled op by op cost the first
    chunk of a sweep about 2 s of its compile time (measured, docs/bench.md)."""
    from jaxtvfc.engine import _batched, _choice
    from jaxtvfc.params import Params

    p = batch()
    host = jax.tree.map(np.asarray, p)
    dev = jax.tree.map(jnp.asarray, host)
    jax.block_until_ready(dev)
    with _Compiles() as c:
        for tree in (host, dev):
            padded = _batched.pad_rows(tree, B + 3)
            for f in Params._fields:
                got, src = np.asarray(getattr(padded, f)), np.asarray(getattr(tree, f))
                assert got.shape == (B + 3,) + src.shape[1:] and got.dtype == src.dtype, f
                np.testing.assert_array_equal(got[:B], src)
                np.testing.assert_array_equal(got[B:], np.repeat(src[-1:], 3, axis=0))
    assert c.n == 0
    keys = jr.split(jr.key(1), 4)
    assert _batched.pad_rows(keys, 6).shape == (6,)  # key arrays: padded with jnp
    cfg = tiny.scenario("3d_cl_gain_iso_real").config
    _choice.step_element_ops.cache_clear()
    from jaxtvfc.defaults import default_params
    default_params(cfg)  # its derived defaults' own compiled helpers, once
    with _Compiles() as c:
        assert _choice.step_element_ops(cfg) > 0
    assert c.n == 0
    # a sweep chunk's keys (master key, per-row keys) and the twin's neutral attack fields
    from jaxtvfc import attacks, noise

    with _Compiles() as c:
        keys = noise.draw_key(noise.master_key(3), np.arange(5), np.arange(5) * 7)
        free = attacks.attack_free(host)
    assert c.n == 0
    assert keys.shape == (5,) and isinstance(free.attack_bias, np.ndarray)
