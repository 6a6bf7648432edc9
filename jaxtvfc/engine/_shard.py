"""Sharding a chunk over several devices (``jax.shard_map`` on a 1-D mesh over the batch axis).

A chunk runs on one device, or split in equal shards over several: each device runs the
one-device kernel (:mod:`jaxtvfc.engine._kernels`) on its shard, so every variant's numbers are
the same bit for bit (tested). On CPU the entry points create one host device per core
(:mod:`jaxtvfc.resources`).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Optional

import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np

from jaxtvfc import metrics
from jaxtvfc.config import Config
from jaxtvfc.engine._kernels import soa_chunk, vmap_chunk
from jaxtvfc.engine._twin import Fixed, noise_batched

__all__ = ["SHARD_MIN_BATCH", "shard_devices", "sharded_chunk"]

SHARD_MIN_BATCH = 128
"""Smallest chunk that the default dispatch of :func:`jaxtvfc.engine.run` shards over several local
devices: below it the split (a second compiled program, a cross-device gather of the summaries)
costs more than the second core gains (measured: ``docs/bench.md``, "Devices")."""


def _batch_spec(ndim: int):
    """PartitionSpec splitting a kernel array's *last* axis (the batch) over the mesh axis."""
    return jax.sharding.PartitionSpec(*([None] * (ndim - 1)), "batch")


_SHARDED: dict = {}  # static signature -> jitted sharded kernel


def sharded_chunk(cfg: Config, devices: tuple, engine: str, batch: int, groups: int, gather: bool,
                  batched: tuple, twin_batched: tuple, noise: str, draw: tuple, n_steps: int, unroll: int,
                  fixed: Optional[Fixed] = None, metric_groups: Optional[tuple] = None):
    """The chunk kernel under ``jax.shard_map`` on a 1-D mesh over ``devices`` (batch axis).

    Every batched kernel array (batched Params leaves, the per-variant keys, ``gidx``, the
    summaries; the twin's Params too when the twin is per variant) carries the batch as its last
    axis, split in ``len(devices)`` equal shards; shared leaves, a ``common`` key and the twin
    groups' Params are replicated (each device computes the few group twins itself). Each device
    runs the one-device kernel on its shard: the same program with ``batch / len(devices)``, so
    every variant's numbers are the same as unsharded (tested). Built once per static signature.
    """
    sig = (cfg, devices, engine, batch, groups, gather, batched, twin_batched, noise, draw, n_steps, unroll, fixed,
           metric_groups)
    if sig in _SHARDED:
        return _SHARDED[sig]
    mesh = jax.sharding.Mesh(np.asarray(devices, dtype=object), ("batch",))
    P = jax.sharding.PartitionSpec
    n = len(devices)
    per = batch // n
    twin_per_variant = groups == batch and not gather and noise_batched(cfg, noise)
    fn = vmap_chunk if engine == "vmap" else functools.partial(soa_chunk, fixed=fixed)
    kernel = functools.partial(fn, cfg, batch=per, groups=per if twin_per_variant else groups, gather=gather,
                               batched=batched, twin_batched=twin_batched, noise=noise, draw=draw,
                               n_steps=n_steps, unroll=unroll, metric_groups=metric_groups)
    keys_batched = noise != "common"

    def run(params, twin_params, gidx, key):
        pspec = params._make([_batch_spec(jnp.ndim(x)) if v else P() for x, v in zip(params, batched)])
        tspec = twin_params._make([_batch_spec(jnp.ndim(x)) if v and twin_per_variant else P()
                                   for x, v in zip(twin_params, twin_batched)])
        in_specs = (pspec, tspec, P("batch"), P("batch") if keys_batched else P())
        # The summary's shapes from one scenario (cheap), not by tracing the whole kernel again.
        one = params._make([jax.ShapeDtypeStruct(x.shape[:-1] if v else x.shape, x.dtype)
                            for x, v in zip(params, batched)])
        shapes = jax.eval_shape(lambda p: metrics.finalize(cfg, p, metrics.init_metrics(cfg, p, metric_groups), n_steps,
                                                           metric_groups), one)
        out_specs = jtu.tree_map(lambda s: _batch_spec(len(s.shape) + 1), shapes)
        # check_vma=False: the scalarized step mixes shard-varying and replicated operands
        # without the ``pvary`` casts the check wants; every output is per-shard by construction
        # (the batch is the only sharded axis, nothing is reduced over it).
        return jax.shard_map(kernel, mesh=mesh, in_specs=in_specs, out_specs=out_specs,
                             check_vma=False)(params, twin_params, gidx, key)

    _SHARDED[sig] = jax.jit(run)
    return _SHARDED[sig]


def shard_devices(devices: Optional[Sequence], chunk: int) -> list:
    """The devices a chunk of ``chunk`` variants runs on: ``devices`` as given, or by default
    every local device when the chunk has at least :data:`SHARD_MIN_BATCH` variants (else the
    first one)."""
    if devices is not None:
        devs = list(devices)
        if not devs:
            raise ValueError("devices: give at least one device (or None for the default)")
        return devs
    local = jax.local_devices()
    return list(local) if len(local) > 1 and chunk >= SHARD_MIN_BATCH else list(local[:1])
