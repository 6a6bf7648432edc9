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

from jaxtvfc.engine._kernels import chunk, summary_shapes
from jaxtvfc.engine._spec import Kernel

__all__ = ["SHARD_MIN_BATCH", "shard_devices", "sharded_chunk"]

SHARD_MIN_BATCH = 128
"""Smallest chunk that the default dispatch of :func:`jaxtvfc.engine.run` shards over several local
devices: below it the split (a second compiled program, a cross-device gather of the summaries)
costs more than the second core gains (measured: ``docs/bench.md``, "Devices")."""


def _batch_spec(ndim: int):
    """PartitionSpec splitting a kernel array's *last* axis (the batch) over the mesh axis."""
    return jax.sharding.PartitionSpec(*([None] * (ndim - 1)), "batch")


@functools.lru_cache(maxsize=32)
def sharded_chunk(spec: Kernel, devices: tuple):
    """The chunk kernel ``spec`` under ``jax.shard_map`` on a 1-D mesh over ``devices`` (batch axis).

    Every batched kernel array (batched Params leaves, the per-variant keys, ``gidx``, the
    summaries; the twin's Params too when the twin is per variant) carries the batch as its last
    axis, split in ``len(devices)`` equal shards; shared leaves, a ``common`` key and the twin
    groups' Params are replicated (each device computes the few group twins itself). Each device
    runs the one-device kernel on its shard (:meth:`Kernel.per_device`: the same program with
    ``batch / len(devices)``), so every variant's numbers are the same as unsharded (tested).
    Built once per description and device tuple (the 32 most recent kept).
    """
    mesh = jax.sharding.Mesh(np.asarray(devices, dtype=object), ("batch",))
    P = jax.sharding.PartitionSpec
    shard = spec.per_device(len(devices))
    keys_batched = spec.noise.per_variant

    def run(params, twin_params, gidx, key):
        pspec = params._make([_batch_spec(jnp.ndim(x)) if v else P() for x, v in zip(params, spec.batched)])
        tspec = twin_params._make([_batch_spec(jnp.ndim(x)) if v and spec.twin_per_variant else P()
                                   for x, v in zip(twin_params, spec.twin_batched)])
        in_specs = (pspec, tspec, P("batch"), P("batch") if keys_batched else P())
        # The summary's shapes from one scenario (cheap), not by tracing the whole kernel again.
        one = params._make([jax.ShapeDtypeStruct(x.shape[:-1] if v else x.shape, x.dtype)
                            for x, v in zip(params, spec.batched)])
        out_specs = jtu.tree_map(lambda s: _batch_spec(len(s.shape) + 1), summary_shapes(spec, one))
        # check_vma=False: the scalarized step mixes shard-varying and replicated operands
        # without the ``pvary`` casts the check wants; every output is per-shard by construction
        # (the batch is the only sharded axis, nothing is reduced over it).
        return jax.shard_map(functools.partial(chunk, shard), mesh=mesh, in_specs=in_specs, out_specs=out_specs,
                             check_vma=False)(params, twin_params, gidx, key)

    return jax.jit(run)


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
