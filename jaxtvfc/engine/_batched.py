r"""Batched Params: building them, slicing them, which leaves vary, and the kernels' layout.

A batched :class:`~jaxtvfc.config.Params` carries the batch as the *leading* axis of every leaf
(:func:`stack_params`, :func:`broadcast_params`). The kernels take the batch *last*, and only on
the leaves that vary (:func:`kernel_layout`): a leaf equal for every variant is passed unbatched,
read once per step instead of once per variant, and everything computed from such leaves alone
(e.g. the desired trajectory :math:`h(t), \dot h, \ddot h` when only attack numbers are swept) is
computed once per step for the whole batch.

``vary`` means one thing in the engine: the *names* of the Params fields that differ across the
variants. The kernels' per-field mask of it is called ``batched`` (:func:`batched_mask`).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Optional

import jax
import jax.core
import jax.numpy as jnp
import jax.random as jr
import jax.tree_util as jtu
import numpy as np

from jaxtvfc.config import Params
from jaxtvfc.engine._options import EngineError
from jaxtvfc.noise import draw_key

__all__ = [
    "batch_size", "batched_mask", "broadcast_params", "kernel_layout", "pad_rows", "seed_keys", "stack_params",
    "take", "variant_keys", "varying_fields",
]


def stack_params(ps: Sequence[Params]) -> Params:
    """Stack Params of one Config on a new leading batch axis.

    Concrete leaves are stacked on the host (``np.stack``, then one transfer per leaf): an eager
    ``jnp.stack`` of B arrays compiles a B-operand kernel per leaf shape, minutes for B = 1,024
    on a loaded 2-core machine. Traced leaves (a caller under ``jit``) use ``jnp.stack``.
    """
    def stack(*x):
        if any(isinstance(v, jax.core.Tracer) for v in x):
            return jnp.stack(x)
        return jnp.asarray(np.stack([np.asarray(v) for v in x]), dtype=jnp.result_type(x[0]))

    return jtu.tree_map(stack, *ps)


def broadcast_params(p: Params, batch: int) -> Params:
    """Repeat one Params ``batch`` times on a leading axis."""
    return jtu.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), p)


def batch_size(params: Params) -> int:
    """Leading-axis length of a batched Params."""
    return int(params.kappa_f.shape[0])


def take(tree, start: int, stop: int):
    """Slice every leaf's leading axis."""
    return jtu.tree_map(lambda x: x[start:stop], tree)


def seed_keys(seed: int, batch: int):
    """``batch`` independent keys split from ``jr.key(seed)``."""
    return jr.split(jr.key(seed), batch)


@functools.partial(jax.jit, static_argnames=("n",))
def variant_keys(key, start, n: int):
    """:func:`jaxtvfc.noise.draw_key` of the batch's global rows ``r = start, ..., start + n - 1``
    (``jr.fold_in(key, r)``: the rows of a Monte Carlo run of one scenario are its draws)."""
    return draw_key(key, start + jnp.arange(n, dtype=jnp.uint32))


def pad_rows(tree, n: int):
    """Every leaf of ``tree`` (arrays or key arrays, batch first) extended to ``n`` rows by
    repeating its last row: the padding of a chunk, whose rows past the real ones are dropped.

    Concrete arrays are padded on the host (NumPy: the same values, and no small compiled
    program per leaf shape before the kernel's own compile); key arrays and traced values with
    ``jnp``."""
    def pad(x):
        extra = n - x.shape[0]
        if extra <= 0:
            return x
        if isinstance(x, jax.core.Tracer) or jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)])
        a = np.asarray(x)
        return np.concatenate([a, np.repeat(a[-1:], extra, axis=0)])
    return jtu.tree_map(pad, tree)


def varying_fields(params: Params) -> tuple[str, ...]:
    """The names of the batched Params leaves that differ across the batch (host-side check)."""
    out = []
    for name, leaf in zip(Params._fields, params):
        a = np.asarray(leaf)
        if a.shape[0] > 1 and not np.all(a == a[:1]):
            out.append(name)
    return tuple(out)


def batched_mask(vary: Optional[Sequence[str]]) -> tuple[bool, ...]:
    """Per Params field (in field order), whether it is named in ``vary``.

    Raises:
        EngineError: ``vary`` names a field Params does not have.
    """
    names = set(vary or ())
    unknown = names - set(Params._fields)
    if unknown:
        raise EngineError(f"vary names unknown Params fields: {sorted(unknown)}; allowed: {', '.join(Params._fields)}")
    return tuple(f in names for f in Params._fields)


def kernel_layout(params: Params, batched: tuple) -> Params:
    """Batch-first Params -> the kernels' layout: batched leaves batch-last, shared leaves unbatched."""
    # On the host (NumPy arrays, transferred by the kernel's call): no small compiled program per
    # leaf shape.
    return Params._make([
        np.array(np.moveaxis(np.asarray(x), 0, -1) if v else np.asarray(x)[0], order="C")
        for x, v in zip(params, batched)
    ])
