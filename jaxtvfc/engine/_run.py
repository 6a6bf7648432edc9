r"""The engine's entry: :func:`run` (and the :func:`run_batch` convenience).

A run is B scenarios sharing one Config under B noise streams. Summaries (the default) come
from the fast chunk kernels (:mod:`jaxtvfc.engine._kernels`: batch last, the twin once per group,
each step's noise drawn for the whole chunk, only the running summaries carried, chunks that
never recompile, sharded over host devices); trajectories (``record=Record(every=k)``) from
``jit(vmap(simulate_one))`` with the batch first. Both give a variant the numbers
:func:`jaxtvfc.simulate` gives it with its key (tested).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Optional, Union, cast

import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np

from jaxtvfc import metrics
from jaxtvfc._simulate import SimResult
from jaxtvfc.config import Config, Params
from jaxtvfc.engine._batched import (
    batch_size, batched_mask, pad_rows, seed_keys, take, variant_keys, varying_fields,
)
from jaxtvfc.engine._choice import choose_engine, engine_for
from jaxtvfc.engine._kernels import soa_chunk, trajectories, vmap_chunk
from jaxtvfc.engine._lanes import chunk_width
from jaxtvfc.engine._options import Chunks, Engine, EngineError, Record, as_chunks, as_engine
from jaxtvfc.engine._shard import shard_devices, sharded_chunk
from jaxtvfc.engine._twin import chunk_inputs
from jaxtvfc.noise import NOISE_MODES, drawn_channels

__all__ = ["run", "run_batch"]


def run(
    cfg: Config,
    params: Union[Params, Callable[[int, int], Params]],
    key,
    *,
    vary: Optional[Sequence[str]] = None,
    batch: Optional[int] = None,
    noise: str = "independent",
    engine: Union[None, str, Engine] = None,
    chunks: Union[None, int, Chunks] = None,
    record: Optional[Record] = None,
    metric_groups: Optional[Sequence[str]] = None,
) -> SimResult:
    r"""Run a batch of scenarios of one Config: their summaries (and, on request, trajectories).

    Noise (``noise``, one of :data:`~jaxtvfc.noise.NOISE_MODES`; the draws of :mod:`jaxtvfc.noise`):

    * ``"independent"`` (default): variant v has its own key, ``key_v = fold_key(key, v)`` for
      its global index v (or ``key[v]`` when ``key`` holds ``(B,)`` keys), and sees exactly the
      noise ``jaxtvfc.simulate(..., key_v)`` sees. A variant's numbers are a pure function of
      (key, v, step): independent of chunk size, its position in a chunk, padding and devices.
    * ``"hash"``: like ``independent`` (same per-variant keys) but drawn by
      :func:`jaxtvfc.noise.hash_normals` (a counter-based integer hash instead of threefry:
      cheaper, not cryptographic, tails cut at ~5.3 sigma; no one-scenario counterpart, so
      summaries only).
    * ``"common"``: common random numbers: every variant (in every chunk) sees the same noise,
      exactly the draws :func:`jaxtvfc.simulate` makes with ``key``. Variants are then *not*
      independent: their results are positively correlated, so differences between variants
      (e.g. mode A vs mode B, attack 1 vs attack 2) have a much lower variance than with
      independent noise (classic variance reduction), while a Monte Carlo average over the
      batch does not average noise at all (it is one noise realisation). Use it to compare
      variants; use independent noise (or several common-noise seeds) to estimate distributions.

    A batch in which no number varies (``broadcast_params(p, B)``: a Monte Carlo run of one
    scenario) is an ordinary batch on both engines.

    Args:
        cfg: shared static structure.
        params: batched Params (leading batch axis), or a callable ``(start, stop) -> Params``
            batched over ``stop - start`` (then ``batch`` is required): chunks are built on
            demand, so host memory holds one chunk of inputs at a time (summaries only).
        key: typed PRNG key (``jax.random.key``), or ``(B,)`` per-variant keys
            (``independent``/``hash`` only).
        vary: the names of the Params fields that differ across variants; the others are passed
            to the kernel shared, once for the batch. Default: found from the data (with a
            callable ``params``, from the first chunk).
        batch: total number of variants (required with a callable ``params``).
        noise: the noise mode (above).
        engine: an :class:`~jaxtvfc.engine.Engine` (kind, ``bake_shared``, ``unroll``), or its
            kind as a string (``"soa"``, ``"vmap"``), or None (chosen by size and work).
        chunks: a :class:`~jaxtvfc.engine.Chunks` (size, devices), or the chunk size, or None
            (the whole batch in one call, default devices).
        record: a :class:`~jaxtvfc.engine.Record` (trajectory decimation, a shorter horizon for
            summaries), or None (summaries of the whole run).
        metric_groups: the metric groups to compute (names of :data:`jaxtvfc.metrics.GROUPS`, e.g.
            :func:`jaxtvfc.metrics.groups_for` of the metrics wanted), or None (every group); the
            Summary fields of the others hold :data:`jaxtvfc.metrics.BLANK`. A static choice: one
            compiled kernel per selection.

    Returns:
        :class:`~jaxtvfc.SimResult` of host (NumPy) arrays, batch axis first: the
        :class:`~jaxtvfc.metrics.Summary`, and the trajectory when ``record.every > 0`` (else None).

    Raises:
        EngineError: an unknown noise mode or engine, a malformed option, a missing ``batch``,
            per-variant keys with ``common`` noise or of the wrong length, ``vary`` naming unknown
            fields, a later chunk varying in a leaf declared shared, or trajectories asked of
            ``hash`` noise, a callable ``params``, explicit devices or the ``soa`` engine.
        jaxtvfc.metrics.MetricGroupError: an unknown metric group.
        UnsupportedPrimitiveError: the ``soa`` engine met a primitive it cannot scalarize (one
            line naming it and the ``JAXTVFC_ENGINE=vmap`` workaround).
    """
    eng = as_engine(engine)
    chk = as_chunks(chunks)
    sel = metrics.selection(metric_groups)
    rec = Record() if record is None else record
    if not isinstance(rec, Record):
        raise EngineError(f"record: a Record or None, got {record!r}")
    if noise not in NOISE_MODES:
        raise EngineError(f"noise: one of {', '.join(NOISE_MODES)}, got {noise!r}")
    get: Callable[[int, int], Params]
    if callable(params):
        if batch is None:
            raise EngineError("batch: required when params is a callable")
        B = int(batch)
        get = cast(Callable[[int, int], Params], params)
    else:
        B = batch_size(params)
        get = lambda a, b: take(params, a, b)  # noqa: E731
    if B < 1:
        raise EngineError(f"batch: at least one variant, got {B}")
    if not jnp.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        raise EngineError("key: give a typed PRNG key (jax.random.key) or an array of them")
    if jnp.ndim(key) > 1:
        raise EngineError(f"key: one key or a (B,) array of keys, got shape {key.shape}")
    per_key = jnp.ndim(key) == 1
    if per_key and noise == "common":
        raise EngineError("key: noise 'common' takes one key shared by the batch, got an array of keys")
    if per_key and key.shape[0] != B:
        raise EngineError(f"key: {key.shape[0]} per-variant keys for a batch of {B}")
    chunk = B if chk.size is None else min(chk.size, B)
    if rec.every:
        return _run_trajectories(cfg, params, key, B, chunk, noise, eng, chk, rec, sel)
    if vary is None:  # found from the data: the whole batch, or the first chunk of a callable
        vary = varying_fields(get(0, min(chunk, B)) if callable(params) else params)
    return SimResult(_run_summaries(cfg, get, key, B, chunk, vary, noise, eng, chk, rec, sel), None)


def _run_trajectories(cfg: Config, params, key, B: int, chunk: int, noise: str, eng: Engine, chk: Chunks,
                      rec: Record, sel: tuple) -> SimResult:
    """``jit(vmap(simulate_one))`` in chunks of ``chunk`` (the last padded: one compiled kernel)."""
    if callable(params):
        raise EngineError("params: trajectories (record.every > 0) take batched Params, not a callable")
    if noise == "hash":
        raise EngineError("noise: 'hash' has no one-scenario counterpart; record trajectories with "
                          "'independent' or 'common' noise")
    if eng.kind == "soa":
        raise EngineError("engine: trajectories (record.every > 0) run on the vmap kernel; give "
                          "engine=None or 'vmap'")
    if chk.devices is not None:
        raise EngineError("chunks.devices: trajectories (record.every > 0) run on the default device")
    if noise == "common":
        keys = jnp.broadcast_to(key, (B,))
    elif jnp.ndim(key) == 1:
        keys = key
    else:
        keys = variant_keys(key, jnp.uint32(0), B)
    outs = []
    for start in range(0, B, chunk):
        stop = min(start + chunk, B)
        p, k = pad_rows((take(params, start, stop), keys[start:stop]), chunk)
        res = jax.device_get(trajectories(cfg, p, k, rec.every, sel))
        outs.append(jtu.tree_map(lambda x: np.asarray(x)[: stop - start], res))
    return jtu.tree_map(lambda *x: np.concatenate(x), *outs)


def _run_summaries(cfg: Config, get: Callable[[int, int], Params], key, B: int, chunk: int,
                   vary: Sequence[str], noise: str, eng: Engine, chk: Chunks, rec: Record, sel: tuple):
    """The fast kernels chunk by chunk: the Summary of preallocated ``(B, ...)`` host arrays."""
    steps = cfg.n_steps if rec.n_steps is None else rec.n_steps
    per_key = jnp.ndim(key) == 1
    first = get(0, min(chunk, B))
    batched = batched_mask(vary)
    draw = drawn_channels(cfg, first, batched, noise)
    kind = choose_engine(cfg, work=float(B) * cfg.n_agents * steps) if eng.kind is None else engine_for(cfg, eng.kind)
    devs = shard_devices(chk.devices, chunk)
    width = chunk_width(chunk, len(devs))
    bake = eng.bake_shared and kind == "soa"

    def kernel(p, k):
        arrays, (groups, gather, tbatched, fixed) = chunk_inputs(cfg, p, batched, noise, bake=bake)
        if len(devs) > 1:  # shard_map places the shards
            return sharded_chunk(cfg, tuple(devs), kind, width, groups, gather, batched, tbatched, noise, draw,
                                 steps, eng.unroll, fixed, sel)(*arrays, k)
        kw = dict(batch=width, groups=groups, gather=gather, batched=batched, twin_batched=tbatched, noise=noise,
                  draw=draw, n_steps=steps, unroll=eng.unroll, metric_groups=sel)
        if kind == "vmap":
            return vmap_chunk(cfg, *jax.device_put((*arrays, k), devs[0]), **kw)
        return soa_chunk(cfg, *jax.device_put((*arrays, k), devs[0]), fixed=fixed, **kw)

    pending: list = []
    out: list = []  # [Summary of preallocated (B, ...) host arrays], filled chunk by chunk

    def collect(item):
        # Copied into the preallocated table (no list of chunks, no final concatenation): host
        # memory holds the table once plus the chunks in flight.
        res, lo, hi = item
        res = jax.device_get(res)
        if not out:
            out.append(jtu.tree_map(lambda x: np.empty((B,) + np.shape(x)[:-1], np.asarray(x).dtype), res))
        jtu.tree_map(lambda dst, x: dst.__setitem__(slice(lo, hi), np.moveaxis(np.asarray(x), -1, 0)[: hi - lo]),
                     out[0], res)

    for start in range(0, B, chunk):
        stop = min(start + chunk, B)
        p = first if start == 0 else get(start, stop)
        p = pad_rows(p, width)
        if start > 0:
            for f, v, leaf in zip(Params._fields, batched, p):
                a = np.asarray(leaf)
                if not v and not np.all(a == np.asarray(getattr(first, f))[:1]):
                    raise EngineError(
                        f"vary: Params leaf {f!r} was shared in the first chunk but differs later; "
                        "pass vary=[...] naming every swept leaf"
                    )
        if noise == "common":
            k = key
        elif per_key:
            k = pad_rows(key[start:stop], width)
        else:
            # Padding slots get the keys of the indices past the chunk; their rows are dropped.
            k = variant_keys(key, jnp.uint32(start), width)
        res = kernel(p, k)
        # Dispatch is asynchronous: at most two chunks are in flight, so host memory stays O(chunk).
        pending.append((res, start, stop))
        if len(pending) > 2:
            collect(pending.pop(0))
    for item in pending:
        collect(item)
    return out[0]


def run_batch(
    cfg: Config,
    params: Params,
    keys=None,
    *,
    seed: int = 0,
    record_every: int = 0,
    chunk_size: Optional[int] = None,
) -> SimResult:
    """The Monte Carlo convenience: :func:`run` with independent noise, one key per variant.

    Args:
        cfg: shared static structure.
        params: batched Params (e.g. :func:`~jaxtvfc.engine.broadcast_params` of one scenario's).
        keys: ``(B,)`` PRNG keys (default: :func:`~jaxtvfc.engine.seed_keys` of ``seed``).
        seed: used when ``keys`` is None.
        record_every: trajectory decimation (0 = summaries only).
        chunk_size: at most this many scenarios per compiled call (memory bound).

    Returns:
        :class:`~jaxtvfc.SimResult` with host (NumPy) arrays, batch axis first.
    """
    if keys is None:
        keys = seed_keys(seed, batch_size(params))
    return run(cfg, params, keys, noise="independent", chunks=chunk_size, record=Record(every=record_every))
