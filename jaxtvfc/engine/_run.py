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
from jaxtvfc.engine._choice import choose_engine, engine_for, swarm_lanes
from jaxtvfc.engine._kernels import chunk, trajectories
from jaxtvfc.engine._lanes import balanced_chunk, chunk_width
from jaxtvfc.engine._noise import NoiseMode, as_noise
from jaxtvfc.engine._options import Chunks, Engine, EngineError, Record, as_chunks, as_engine
from jaxtvfc.engine._shard import shard_devices, sharded_chunk
from jaxtvfc.engine._spec import Kernel
from jaxtvfc.engine._twin import chunk_inputs, twin_skip_exact

__all__ = ["run", "run_batch"]


def run(
    cfg: Config,
    params: Union[Params, Callable[[int, int], Params]],
    key,
    *,
    vary: Optional[Sequence[str]] = None,
    batch: Optional[int] = None,
    noise: Union[str, NoiseMode] = "independent",
    engine: Union[None, str, Engine] = None,
    chunks: Union[None, int, Chunks] = None,
    record: Optional[Record] = None,
    metric_groups: Optional[Sequence[str]] = None,
) -> SimResult:
    r"""Run a batch of scenarios of one Config: their summaries (and, on request, trajectories).

    Noise (``noise``: a name of :data:`~jaxtvfc.engine.NOISE_MODES` or its
    :class:`~jaxtvfc.engine.NoiseMode` object, whose docstring has its rules):
    ``"independent"`` (default, :class:`~jaxtvfc.engine.IndependentNoise`): variant v has the key
    ``draw_key(key, v)`` (``jr.fold_in(key, v)``) of its global row v (or ``key[v]`` for ``(B,)`` keys) and sees exactly
    the noise ``jaxtvfc.simulate(..., key_v)`` sees, whatever the chunking, padding and devices;
    ``"hash"`` (:class:`~jaxtvfc.engine.HashNoise`): the same keys, a cheaper counter hash (no
    one-scenario counterpart: summaries only); ``"common"`` (:class:`~jaxtvfc.engine.CommonNoise`):
    every variant sees the draws :func:`jaxtvfc.simulate` makes with ``key`` (common random
    numbers: lower-variance differences between variants, but one noise realisation).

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
    mode = as_noise(noise)
    B, get = _batch_source(params, batch)
    _check_key(key, mode, B)
    size = B if chk.size is None else min(chk.size, B)
    if rec.every:
        return _run_trajectories(cfg, params, key, B, size, mode, eng, chk, rec, sel)
    if vary is None:  # found from the data: the whole batch, or the first chunk of a callable
        vary = varying_fields(get(0, min(size, B)) if callable(params) else params)
    return SimResult(_run_summaries(cfg, get, key, B, size, vary, mode, eng, chk, rec, sel), None)


def _batch_source(params, batch: Optional[int]) -> tuple[int, Callable[[int, int], Params]]:
    """The batch size and a ``(start, stop) -> Params`` source of batched Params (or a callable)."""
    if callable(params):
        if batch is None:
            raise EngineError("batch: required when params is a callable")
        B, get = int(batch), cast(Callable[[int, int], Params], params)
    else:
        B, get = batch_size(params), (lambda a, b: take(params, a, b))
    if B < 1:
        raise EngineError(f"batch: at least one variant, got {B}")
    return B, get


def _check_key(key, mode: NoiseMode, B: int) -> None:
    """A typed PRNG key, or ``(B,)`` of them, as the noise mode allows (:class:`EngineError`)."""
    if not jnp.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        raise EngineError("key: give a typed PRNG key (jax.random.key) or an array of them")
    if jnp.ndim(key) > 1:
        raise EngineError(f"key: one key or a (B,) array of keys, got shape {key.shape}")
    mode.check_key(key, B)


def _run_trajectories(cfg: Config, params, key, B: int, size: int, noise: NoiseMode, eng: Engine,
                      chk: Chunks, rec: Record, sel: Optional[tuple]) -> SimResult:
    """``jit(vmap(simulate_one))`` in chunks of ``size`` (the last padded: one compiled kernel)."""
    if callable(params):
        raise EngineError("params: trajectories (record.every > 0) take batched Params, not a callable")
    if not noise.one_scenario:
        raise EngineError(f"noise: {noise.name!r} has no one-scenario counterpart; record trajectories with "
                          "'independent' or 'common' noise")
    if eng.kind in ("soa", "swarm"):
        raise EngineError("engine: trajectories (record.every > 0) run on the vmap kernel; give "
                          "engine=None or 'vmap'")
    if chk.devices is not None:
        raise EngineError("chunks.devices: trajectories (record.every > 0) run on the default device")
    keys = noise.variant_keys(key, B)
    size = balanced_chunk(B, size)  # equal calls: the last one not mostly padding
    outs = []
    for start in range(0, B, size):
        stop = min(start + size, B)
        p, k = pad_rows((take(params, start, stop), keys[start:stop]), size)
        res = jax.device_get(trajectories(cfg, p, k, rec.every, sel))
        outs.append(jtu.tree_map(lambda x: np.asarray(x)[: stop - start], res))
    return jtu.tree_map(lambda *x: np.concatenate(x), *outs)


def _run_summaries(cfg: Config, get: Callable[[int, int], Params], key, B: int, size: int,
                   vary: Sequence[str], noise: NoiseMode, eng: Engine, chk: Chunks, rec: Record,
                   sel: Optional[tuple]):
    """The fast kernels chunk by chunk: the Summary of preallocated ``(B, ...)`` host arrays."""
    steps = cfg.n_steps if rec.n_steps is None else rec.n_steps
    kind = choose_engine(cfg, work=float(B) * cfg.n_agents * steps) if eng.kind is None else engine_for(cfg, eng.kind)
    if kind == "swarm":  # row blocks of at most swarm_lanes(cfg) lanes (measured, _choice.swarm_lanes)
        size = min(size, swarm_lanes(cfg))
    size = balanced_chunk(B, size)  # equal calls: the last one not mostly padding
    first = get(0, min(size, B))
    batched = batched_mask(vary)
    devs = shard_devices(chk.devices, size)
    width = chunk_width(size, len(devs))
    bake = eng.bake_shared and kind in ("soa", "swarm")
    skip = eng.twin_skip and kind != "swarm" and twin_skip_exact(cfg, noise, baked=bake)
    draw = noise.drawn(cfg, first, batched)

    def kernel(p, k):
        arrays, (groups, gather, tbatched, fixed) = chunk_inputs(cfg, p, batched, noise, bake=bake)
        spec = Kernel(cfg, kind, width, groups, gather, batched, tbatched, noise, draw, steps, unroll=eng.unroll,
                      fixed=fixed, twin_skip=skip, metric_groups=sel)
        if len(devs) > 1:  # shard_map places the shards
            return sharded_chunk(spec, tuple(devs))(*arrays, k)
        return chunk(spec, *jax.device_put((*arrays, k), devs[0]))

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

    for start in range(0, B, size):
        stop = min(start + size, B)
        p = first if start == 0 else _check_shared(get(start, stop), first, batched)
        res = kernel(pad_rows(p, width), _chunk_key(noise, key, start, stop, width))
        # Dispatch is asynchronous: at most two chunks are in flight, so host memory stays O(chunk).
        pending.append((res, start, stop))
        if len(pending) > 2:
            collect(pending.pop(0))
    for item in pending:
        collect(item)
    return out[0]


def _check_shared(p: Params, first: Params, batched: tuple) -> Params:
    """A later chunk's Params, checked to hold the first chunk's value in every shared leaf."""
    for f, v, leaf in zip(Params._fields, batched, p):
        if not v and not np.all(np.asarray(leaf) == np.asarray(getattr(first, f))[:1]):
            raise EngineError(f"vary: Params leaf {f!r} was shared in the first chunk but differs later; "
                              "pass vary=[...] naming every swept leaf")
    return p


def _chunk_key(noise: NoiseMode, key, start: int, stop: int, width: int):
    """The key of the chunk ``start:stop`` (``width`` lanes): the batch's one key, the given
    per-variant keys, or the keys ``draw_key(key, v)`` of its global variant indices (padding slots
    get the indices past the chunk; their rows are dropped)."""
    if not noise.per_variant:
        return key
    if jnp.ndim(key) == 1:
        return pad_rows(key[start:stop], width)
    return variant_keys(key, jnp.uint32(start), width)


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
