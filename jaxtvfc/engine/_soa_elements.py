"""The element API of the scalarized evaluator (:mod:`jaxtvfc.engine._soa`).

An *element array* is a NumPy object array of the logical shape holding one value per element:
a ``(B,)`` vector when it varies across the batch, a scalar (a NumPy 0-d constant or a traced
0-d array) when it is shared. :func:`to_elements` / :func:`from_elements` go between arrays and
elements, :func:`constant` and :func:`single` build elements, :func:`is_elements` /
:func:`is_batched` inspect them, :func:`pack` / :func:`repack` / :func:`unpack` turn a pytree of
elements into a scan carry of vectors and back, :func:`concat_lanes` / :func:`take_lanes` join and
cut the lanes of two batches.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jax import lax

__all__ = [
    "Elements", "concat_lanes", "constant", "from_elements", "is_batched", "is_elements", "pack", "repack",
    "single", "take_lanes", "to_elements", "unpack",
]

Elements = np.ndarray  # an object array of per-element values (``(B,)`` arrays or scalars)


def _is_const(e) -> bool:
    return isinstance(e, (np.ndarray, np.generic))


def _batched(e) -> bool:
    return not _is_const(e) and jnp.ndim(e) == 1


class _Ctx:
    """Evaluation context: the batch size, and counters for the engine's report."""

    def __init__(self, batch: int):
        self.batch = batch
        self.n_ops = 0
        self.hist: dict = {}
        self._full: dict = {}
        self._keep: list = []

    def full(self, e, dtype):
        """A shared element as a ``(B,)`` vector of ``dtype`` (each broadcast made once)."""
        if _batched(e):
            return e
        dtype = np.dtype(dtype)
        key = (("c", np.asarray(e).item(), str(np.asarray(e).dtype)) if _is_const(e) else ("t", id(e)), dtype)
        hit = self._full.get(key)
        if hit is None:
            hit = lax.broadcast_in_dim(jnp.asarray(e, dtype), (self.batch,), ())
            self._full[key] = hit
            self._keep.append(e)  # keeps id(e) unique while cached
        return hit


class _Empty(np.ndarray):
    """An empty element array that remembers its logical dtype (it has no element to say it)."""

    dtype_: Any = None

    def __array_finalize__(self, obj):
        self.dtype_ = getattr(obj, "dtype_", None)


def _objarray(shape, dtype=None) -> np.ndarray:
    out = np.empty(tuple(shape), dtype=object)
    if out.size == 0 and dtype is not None:
        out = out.view(_Empty)
        out.dtype_ = np.dtype(dtype)
    return out


def _split_const(x) -> np.ndarray:
    """A concrete array as an object array of NumPy 0-d scalars."""
    a = np.asarray(x)
    out = _objarray(a.shape)
    for idx in np.ndindex(a.shape):
        out[idx] = a[idx]
    return out


def _stack(elems: np.ndarray, dtype):
    """Object array of shared elements -> one array of the logical shape (for a whole-array bind)."""
    if all(_is_const(e) for e in elems.flat):
        return np.array([np.asarray(e, dtype) for e in elems.flat], dtype=dtype).reshape(elems.shape)
    flat = [jnp.asarray(e, dtype) for e in elems.flat]
    if not flat:
        return jnp.zeros(elems.shape, dtype)
    return jnp.stack(flat).reshape(elems.shape)


def _unstack(x) -> np.ndarray:
    if _is_const(x) or not isinstance(x, jax.core.Tracer):  # pyright: ignore[reportAttributeAccessIssue]
        return _split_const(np.asarray(x))
    out = _objarray(x.shape)
    if x.ndim == 0:
        out[()] = x
        return out
    flat = x.reshape(-1)
    for i, idx in enumerate(np.ndindex(x.shape)):
        out[idx] = flat[i]
    return out


def single(e) -> np.ndarray:
    """One value (a ``(B,)`` vector or a scalar) as a 0-d element array."""
    o = _objarray(())
    o[()] = e
    return o


def to_elements(x, batched: bool) -> np.ndarray:
    """An array as per-element values: batched ``s + (B,)`` -> ``(B,)`` vectors; shared -> scalars."""
    shape = x.shape[:-1] if batched else jnp.shape(x)
    out = _objarray(shape, jnp.result_type(x))
    for idx in np.ndindex(shape):
        out[idx] = x[idx]
    return out


def from_elements(e: np.ndarray, batch: int, dtype=None):
    """Per-element values -> one ``s + (B,)`` array (shared elements broadcast)."""
    ctx = _Ctx(batch)
    flat = [ctx.full(v, dtype if dtype is not None else jnp.result_type(v)) for v in e.flat]
    if not flat:
        return jnp.zeros(e.shape + (batch,), dtype)
    return jnp.stack(flat).reshape(e.shape + (batch,))


def _logical(e: np.ndarray):
    if e.size == 0:
        dt = getattr(e, "dtype_", None)
        if dt is None:
            raise ValueError("scalarize: an empty input needs its dtype (use to_elements)")
        return jax.ShapeDtypeStruct(e.shape, dt)
    dtypes = {jnp.result_type(v) for v in e.flat}
    dtype = dtypes.pop() if len(dtypes) == 1 else jnp.result_type(*dtypes)
    return jax.ShapeDtypeStruct(e.shape, dtype)


def constant(x) -> np.ndarray:
    """A concrete array as elements (NumPy 0-d constants: everything computed from them alone is
    folded while tracing)."""
    return _split_const(np.asarray(x))


def is_elements(x) -> bool:
    """Whether ``x`` is an element array (an object array of per-element values)."""
    return isinstance(x, np.ndarray) and x.dtype == object


def is_batched(e) -> bool:
    """Whether one element is a ``(B,)`` vector (else a shared scalar or constant)."""
    return _batched(e)


def pack(tree, like, batch: int) -> tuple[list, Any]:
    """A pytree of element arrays as a scan carry: the flat list of its elements, each a
    ``(batch,)`` vector of its logical dtype (from ``like``, the tree's shapes and dtypes, e.g.
    from :func:`jax.eval_shape`), and what :func:`unpack` needs to rebuild the tree."""
    leaves, treedef = jtu.tree_flatten(tree, is_leaf=is_elements)
    meta = (treedef, [(leaf.shape, getattr(leaf, "dtype_", None)) for leaf in leaves],
            [leaf.dtype for leaf in jtu.tree_leaves(like) for _ in range(int(np.prod(leaf.shape, dtype=int)))],
            batch)
    return repack(tree, meta), meta


def repack(tree, meta) -> list:
    """The carry of a tree of the structure :func:`pack` recorded in ``meta`` (a step's output)."""
    flat = [e for leaf in jtu.tree_leaves(tree, is_leaf=is_elements) for e in leaf.flat]
    out = []
    for e, dt in zip(flat, meta[2]):
        x = jnp.asarray(e, dt)
        if x.ndim == 0:
            x = lax.broadcast_in_dim(x, (meta[3],), ())
        out.append(x)
    return out


def unpack(flat: Sequence, meta) -> Any:
    """The pytree of element arrays of a carry made by :func:`pack` / :func:`repack`."""
    treedef, shapes = meta[0], meta[1]
    leaves, i = [], 0
    for shape, dt in shapes:
        n = int(np.prod(shape, dtype=int))
        arr = _objarray(shape, dt)
        for j, idx in enumerate(np.ndindex(shape)):
            arr[idx] = flat[i + j]
        leaves.append(arr)
        i += n
    return jtu.tree_unflatten(treedef, leaves)


def concat_lanes(a: Any, t: Any, batch: int, width: int, dtype, pad: int = 0) -> np.ndarray:
    """Two element arrays of one logical shape, of ``batch`` and ``width`` lanes, side by side: an
    element equal on both sides (the same value, or the same constant) stays one shared element,
    otherwise it is the ``(batch + width + pad,)`` vector ``[a, t, pad]``, the ``pad`` lanes
    copies of ``t``'s last lane."""
    ctx_a, ctx_t = _Ctx(batch), _Ctx(width)
    out = _objarray(a.shape, dtype)
    for idx in np.ndindex(a.shape):
        ea, et = a[idx], t[idx]
        same = ea is et or (_is_const(ea) and _is_const(et) and np.asarray(ea) == np.asarray(et)
                            and np.asarray(ea).dtype == np.asarray(et).dtype)
        if same:
            out[idx] = ea
        else:
            tw = ctx_t.full(et, dtype)
            out[idx] = jnp.concatenate([ctx_a.full(ea, dtype), tw] + ([jnp.repeat(tw[-1:], pad)] if pad else []))
    return out


def take_lanes(e: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """Lanes ``lo:hi`` of every batched element (shared elements as they are)."""
    out = _objarray(e.shape, getattr(e, "dtype_", None))
    for idx in np.ndindex(e.shape):
        out[idx] = e[idx][lo:hi] if _batched(e[idx]) else e[idx]
    return out
