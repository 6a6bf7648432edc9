r"""Swarms as rows: a one-scenario function evaluated with its agent axis kept whole.

The scalarized evaluator (:mod:`jaxtvfc.engine._soa`) gives *every* element of every logical array
its own ``(B,)`` vector, so its program grows with the number of agents N (about 1,000 element
operations per agent and step). :func:`rowize` re-evaluates the same one-scenario jaxpr with
every logical array split along its *small* axes only (space, covariance, neighbour slots): an
array of logical shape ``(N, D, n)`` is ``D x n`` elements, each a ``(N, W)`` *row block* (agents
by lanes). The emitted program then has the element count of one agent, whatever N is; each of
its operations is one fused loop over ``N x W`` contiguous numbers.

An element is a 2-D value of shape ``(r, c)``: ``r`` is the row count of its array's agent axis
or 1 (the same value for every agent), ``c`` is the lane count W or 1 (the same value for every
lane); NumPy constants stay constants (``(r, 1)`` arrays: the neighbour masks, degrees and
tables) and everything computed from them alone is folded while tracing. Which axis of a logical
shape is its agent axis: the first one whose length is one of the *row sizes* (the agent count
and the edge count, :func:`jaxtvfc.engine._swarm_chunk.row_sizes`); any other axis, even of the
same length (the pairwise onsets of ``metrics.segment_end`` below 64 agents), is split into
elements. The layout is a function of the logical shape alone, so every operand of an
elementwise equation is laid out alike; a reduction that removes the row axis of an array with
a second one re-lays its result out by position tracking.

Equations:

* elementwise: one operation per element, operands broadcast to the larger ``(r, c)``;
* structural (reshape, slice, transpose, broadcast, concatenate, pad, and gather / scatter /
  dynamic slices with constant indices: the neighbour table ``x[idx]`` is one): *position
  tracking* as in :mod:`jaxtvfc.engine._soa`, with each position naming an element *and a row*:
  an output element is an input element as is, a slice of its rows, a gather of its rows by a
  constant index vector (the neighbour table's column), or the concatenation of such pieces;
* reductions (``sum``, ``max``, ... over agents and over small axes: the metrics' sums and maxima
  over agents): a reduction of each element over its rows, then a left-to-right fold over
  elements;
* calls (``jit``, ``custom_jvp``, ...) are inlined;
* everything else that meets a traced input (a sort over agents in ``metrics.segment_end``,
  ``searchsorted``'s loop, indexing with traced indices such as ring buffers): its operands are
  restacked into whole logical arrays (lanes last) and the primitive is applied under
  ``jax.vmap`` over the lanes, its own batching rule, as the ``vmap`` engine applies it.

The one-scenario functions stay the single source of truth (STYLE C9): nothing here
re-implements the model. Every elementwise operation is the one ``jax.vmap`` evaluates; measured
against the ``vmap`` engine on the engine matrix's cases at N = 24, 96 and 1,000
(``tests/test_swarm_engine.py``): every Summary field bit for bit, but one float of one case one
unit in the last place apart (XLA's code generation differs between the two layouts).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Optional

import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jax import lax
from jax.extend.source_info_util import current_name_stack, user_context

from jaxtvfc.engine._soa_tables import (
    _ELEMENTWISE, _IDENTITY, _P, _REDUCERS, _STRUCTURAL_DATA, _call_body, _const_bind, _numpy_structural,
    fold_binary,
)

__all__ = ["MAX_SLICE_RUNS", "Rows", "concat_lanes", "from_rows", "pack", "repack", "rowize", "take_lanes", "to_rows",
           "unpack"]

MAX_SLICE_RUNS = 16
"""A constant row gather made of at most this many runs of consecutive rows is emitted as slices
and one concatenation (XLA fuses both into the consumer); more runs, as one ``gather``."""

_IDEMPOTENT = frozenset([_P.reduce_max_p, _P.reduce_min_p, _P.reduce_and_p, _P.reduce_or_p])


class Rows(np.ndarray):
    """An object array of row-block elements that remembers its logical shape and dtype."""

    logical: Any = None

    def __array_finalize__(self, obj):
        self.logical = getattr(obj, "logical", None)


def _is_const(e) -> bool:
    return isinstance(e, (np.ndarray, np.generic))


def _shape2(e) -> tuple[int, int]:
    s = np.shape(e)
    return int(s[0]), int(s[1])


class _Ctx:
    """Evaluation context: the lane count W, the row sizes, broadcasts made once, counters."""

    def __init__(self, width: int, rows):
        self.width = width
        self.rows = frozenset(int(r) for r in rows)
        self.n_ops = 0
        self._cache: dict = {}
        self._keep: list = []

    def axis(self, shape) -> Optional[int]:
        """The row axis of a logical shape: its first axis whose length is a row size (or None)."""
        hits = [i for i, d in enumerate(shape) if d in self.rows]
        return hits[0] if hits else None

    def rest(self, shape) -> tuple:
        a = self.axis(shape)
        return tuple(shape) if a is None else tuple(shape[:a]) + tuple(shape[a + 1:])

    def nrows(self, shape) -> int:
        a = self.axis(shape)
        return 1 if a is None else int(shape[a])

    def full(self, e, dtype, shape: tuple[int, int]):
        """Element ``e`` as a traced ``shape`` array of ``dtype`` (each broadcast made once)."""
        dtype = np.dtype(dtype)
        if not _is_const(e) and _shape2(e) == shape and e.dtype == dtype:
            return e
        key = (id(e), shape, dtype.str)
        hit = self._cache.get(key)
        if hit is None:
            x = jnp.asarray(e, dtype)
            hit = x if _shape2(x) == shape else lax.broadcast_in_dim(x, shape, (0, 1))
            self._cache[key] = hit
            self._keep.append(e)  # keeps id(e) unique while cached
        return hit


def _split(ctx: _Ctx, o, shape: tuple, batched: bool) -> np.ndarray:
    """A whole logical array (lanes last when ``batched``) as an object array of elements."""
    a = ctx.axis(shape)
    rest = ctx.rest(shape)
    const = not isinstance(o, jax.core.Tracer)  # pyright: ignore[reportAttributeAccessIssue]
    if const:
        o = np.asarray(o)
    mv = np.moveaxis if const else jnp.moveaxis
    if not batched:
        o = o[..., None]
    o = o[..., None, :] if a is None else mv(o, a, -2)
    out = np.empty(rest, object)
    for idx in np.ndindex(rest):
        out[idx] = o[idx]
    return out


def _materialize(ctx: _Ctx, x: np.ndarray, shape: tuple, dtype, batched: bool):
    """Elements -> one whole logical array (``shape + (W,)`` when ``batched``)."""
    a, R, rest = ctx.axis(shape), ctx.nrows(shape), ctx.rest(shape)
    c = ctx.width if batched else 1
    if x.size == 0:
        return jnp.zeros(tuple(shape) + ((c,) if batched else ()), dtype)
    if all(_is_const(e) for e in x.flat):
        st = np.stack([np.broadcast_to(np.asarray(e, dtype), (R, c)) for e in x.flat]).reshape(rest + (R, c))
        st = st.reshape(rest + (c,)) if a is None else np.moveaxis(st, len(rest), a)
        return st if batched else st.reshape(shape)
    st = jnp.stack([ctx.full(e, dtype, (R, c)) for e in x.flat]).reshape(rest + (R, c))
    st = st.reshape(rest + (c,)) if a is None else jnp.moveaxis(st, len(rest), a)
    return st if batched else st.reshape(shape)


def _const_eval(prim, params, vals: list, out_dtype) -> np.ndarray:
    """An elementwise primitive on constant elements (NumPy where exact, else bound eagerly)."""
    shape = np.broadcast_shapes(*[v.shape for v in vals])
    if shape == (1, 1):
        return np.asarray(_const_bind(prim, params, [v.reshape(()) for v in vals], out_dtype)).reshape(1, 1)
    vals = [np.broadcast_to(v, shape) for v in vals]
    if prim is _P.select_n_p:
        return np.asarray(np.choose(vals[0].astype(np.int32), vals[1:]), out_dtype)
    return np.asarray(_const_bind(prim, params, vals, out_dtype)).reshape(shape)


def _trivial(es: list, dtype, prim):
    """The element a binary equation with a constant operand folds to
    (:func:`~jaxtvfc.engine._soa_tables.fold_binary`), laid out as the output (rows of the larger
    operand), or None."""
    r = fold_binary(prim, [np.asarray(e) if _is_const(e) else None for e in es])
    if r is None:
        return None
    rows = max(_shape2(e)[0] for e in es)
    e = r if isinstance(r, np.ndarray) else es[r]
    if _is_const(e):
        return np.ascontiguousarray(np.broadcast_to(np.asarray(e, dtype), (rows, _shape2(e)[1])))
    return e if _shape2(e)[0] == rows and jnp.result_type(e) == np.dtype(dtype) else None


def _elementwise(ctx: _Ctx, eqn, ins: list[np.ndarray]) -> np.ndarray:
    prim, params = eqn.primitive, eqn.params
    out_aval = eqn.outvars[0].aval
    avals = [v.aval for v in eqn.invars]
    shape = tuple(out_aval.shape)
    rest = ctx.rest(shape)
    args = [_broadcast(ctx, a, tuple(av.shape), shape, av.dtype) for a, av in zip(ins, avals)]
    out = np.empty(rest, object)
    for idx in np.ndindex(rest):
        es = [a[idx] for a in args]
        if all(_is_const(e) for e in es):
            out[idx] = _const_eval(prim, params, [np.asarray(e, av.dtype) for e, av in zip(es, avals)],
                                   out_aval.dtype)
            continue
        if prim is _P.select_n_p and _is_const(es[0]) and np.all(es[0] == es[0].flat[0]):
            out[idx] = es[1 + int(es[0].flat[0])]
            continue
        t = _trivial(es, out_aval.dtype, prim)
        if t is not None:
            out[idx] = t
            continue
        shape = (max(_shape2(e)[0] for e in es), max(_shape2(e)[1] for e in es))
        ctx.n_ops += 1
        out[idx] = prim.bind(*[ctx.full(e, av.dtype, shape) for e, av in zip(es, avals)], **params)
    return out


def _broadcast(ctx: _Ctx, x: np.ndarray, s_in: tuple, s_out: tuple, dtype) -> np.ndarray:
    """An operand of an elementwise equation (a scalar, or an equal-rank shape with unit axes) laid
    out as its output."""
    if s_in == s_out:
        return x
    if not s_in:
        return np.broadcast_to(x, ctx.rest(s_out))
    pos, eid, row = _positions(s_in, ctx.axis(s_in), 0, 0)
    return _gather_positions(ctx, list(x.flat), eid, row, np.broadcast_to(pos, s_out), dtype)


def _fold(ctx: _Ctx, prim, items: list, dtype):
    """Left-to-right reduction of elements with a binary primitive (XLA's order over a short axis)."""
    acc = items[0]
    for b in items[1:]:
        a = acc
        if _is_const(a) and _is_const(b):
            acc = _const_eval(prim, {}, [np.asarray(a, dtype), np.asarray(b, dtype)], dtype)
            continue
        t = _trivial([a, b], dtype, prim)
        if t is not None:
            acc = t
            continue
        shape = (max(_shape2(a)[0], _shape2(b)[0]), max(_shape2(a)[1], _shape2(b)[1]))
        ctx.n_ops += 1
        acc = prim.bind(ctx.full(a, dtype, shape), ctx.full(b, dtype, shape))
    return acc


def _row_reduce(ctx: _Ctx, eqn, e, n_rows: int, dtype):
    """One element reduced over its ``n_rows`` agent rows: a ``(1, c)`` element."""
    r, c = _shape2(e)
    if r == 1 and n_rows > 1:
        if eqn.primitive in _IDEMPOTENT:
            return e
        e = np.broadcast_to(np.asarray(e, dtype), (n_rows, c)) if _is_const(e) else ctx.full(e, dtype, (n_rows, c))
    params = dict(eqn.params, axes=(0,))
    if _is_const(e):
        with jax.ensure_compile_time_eval():
            return np.asarray(eqn.primitive.bind(jnp.asarray(e, dtype), **params)).reshape(1, c)
    ctx.n_ops += 1
    return eqn.primitive.bind(e, **params).reshape(1, c)


def _reduce(ctx: _Ctx, eqn, x: np.ndarray) -> np.ndarray:
    prim = _REDUCERS[eqn.primitive]
    axes = set(eqn.params["axes"])
    shape = tuple(eqn.invars[0].aval.shape)
    dtype = eqn.outvars[0].aval.dtype
    a = ctx.axis(shape)
    a_out = None if a is None or a in axes else a - sum(d < a for d in axes)
    if a is not None and a in axes:
        y = np.empty(x.shape, object)
        for idx in np.ndindex(x.shape):
            y[idx] = _row_reduce(ctx, eqn, x[idx], shape[a], dtype)
        x = y
    dims = [d for d in range(len(shape)) if d != a]  # the logical axis of each of x's axes
    keep = [i for i, d in enumerate(dims) if d not in axes]
    red = [i for i, d in enumerate(dims) if d in axes]
    xt = np.transpose(x, keep + red).reshape([x.shape[i] for i in keep] + [-1])
    out = np.empty(xt.shape[:-1], object)
    for idx in np.ndindex(out.shape):
        items = list(xt[idx])
        if not items:
            with jax.ensure_compile_time_eval():
                out[idx] = np.asarray(eqn.primitive.bind(jnp.zeros((0,), dtype), axes=(0,))).reshape(1, 1)
        else:
            out[idx] = _fold(ctx, prim, items, dtype)
    return _relayout(ctx, out, tuple(eqn.outvars[0].aval.shape), a_out, dtype)


def _take_rows(ctx: _Ctx, e, rows: np.ndarray):
    """Rows ``rows`` of element ``e`` (an element of ``len(rows)`` rows, or of 1 if all equal)."""
    r = _shape2(e)[0]
    n = len(rows)
    if r == 1:
        return e
    if n == r and np.array_equal(rows, np.arange(r)):
        return e
    lo = int(rows[0])
    if np.all(rows == lo):
        n, rows = 1, rows[:1]
    if np.array_equal(rows, lo + np.arange(n)):
        return e[lo:lo + n] if _is_const(e) else lax.slice_in_dim(e, lo, lo + n, axis=0)
    if _is_const(e):
        return np.asarray(e)[rows]
    key = ("take", id(e), rows.tobytes())
    hit = ctx._cache.get(key)
    if hit is None:
        ctx.n_ops += 1
        cuts = [0, *(np.flatnonzero(np.diff(rows) != 1) + 1).tolist(), n]
        if len(cuts) - 1 <= MAX_SLICE_RUNS:  # a few runs of consecutive rows (a ring's neighbours: 2)
            hit = jnp.concatenate([lax.slice_in_dim(e, int(rows[a]), int(rows[a]) + b - a, axis=0)
                                   for a, b in zip(cuts[:-1], cuts[1:])], axis=0)
        else:
            hit = jnp.take(e, jnp.asarray(rows, np.int32), axis=0, mode="clip")
        ctx._cache[key] = hit
        ctx._keep.append(e)
    return hit


def _assemble(ctx: _Ctx, pool: list, ids: np.ndarray, rows: np.ndarray, dtype):
    """An output element from the (element, row) pairs of its positions."""
    if np.all(ids == ids[0]):
        return _take_rows(ctx, pool[int(ids[0])], rows)
    cuts = [0, *(np.flatnonzero(ids[1:] != ids[:-1]) + 1).tolist(), len(ids)]
    pieces = [(_take_rows(ctx, pool[int(ids[s])], rows[s:t]), t - s) for s, t in zip(cuts[:-1], cuts[1:])]
    c = max(_shape2(p)[1] for p, _ in pieces)
    if all(_is_const(p) for p, _ in pieces):
        return np.concatenate([np.broadcast_to(np.asarray(p, dtype), (n, c)) for p, n in pieces])
    ctx.n_ops += 1
    return jnp.concatenate([ctx.full(p, dtype, (n, c)) for p, n in pieces], axis=0)


def _positions(shape: tuple, a: Optional[int], base: int, first_id: int):
    """Positions of a data operand (``base + flat index``) laid out with row axis ``a``, and each
    position's element id and row."""
    size = int(np.prod(shape, dtype=np.int64))
    pos = np.arange(base, base + size, dtype=np.int64).reshape(shape)
    rest = tuple(shape) if a is None else tuple(shape[:a]) + tuple(shape[a + 1:])
    idx = np.indices(shape, dtype=np.int64) if shape else np.zeros((0,), np.int64)
    rest_idx = [idx[d] for d in range(len(shape)) if d != a]
    eid = first_id + (np.ravel_multi_index(rest_idx, rest) if rest else np.zeros(shape, np.int64))
    row = idx[a] if a is not None else np.zeros(shape, np.int64)
    return pos, np.asarray(eid).reshape(-1), np.asarray(row).reshape(-1)


def _structural(ctx: _Ctx, eqn, ins: list[np.ndarray]):
    """A structural equation by position tracking (module docstring), or None (a traced index)."""
    prim, params = eqn.primitive, eqn.params
    spec = _STRUCTURAL_DATA[prim]
    data_idx = range(len(ins)) if spec == "all" else spec
    pool: list = []
    eids, rows, args = [], [], []
    base = 0
    for i, (x, v) in enumerate(zip(ins, eqn.invars)):
        shape = tuple(v.aval.shape)
        if i in data_idx:
            pos, eid, row = _positions(shape, ctx.axis(shape), base, len(pool))
            pool.extend(x.flat)
            eids.append(eid)
            rows.append(row)
            base += pos.size
            args.append(pos)
        else:
            if not all(_is_const(e) for e in x.flat):
                return None
            args.append(_materialize(ctx, x, shape, v.aval.dtype, False))
    eid_of = np.concatenate(eids) if eids else np.zeros((0,), np.int64)
    row_of = np.concatenate(rows) if rows else np.zeros((0,), np.int64)
    outs = _numpy_structural(prim, params, args)
    if outs is None:
        with jax.ensure_compile_time_eval():
            outs = prim.bind(*[jnp.asarray(a) for a in args], **params)
        outs = list(outs) if prim.multiple_results else [outs]
    return [_gather_positions(ctx, pool, eid_of, row_of, np.asarray(o), v.aval.dtype) for o, v in zip(outs, eqn.outvars)]


def _gather_positions(ctx: _Ctx, pool: list, eid_of, row_of, o: np.ndarray, dtype) -> np.ndarray:
    """The elements of a logical array whose entries are the positions ``o`` (element id and row
    of each position: ``eid_of``, ``row_of``), laid out with the row axis of its shape."""
    a = ctx.axis(o.shape)
    P = o[..., None] if a is None else np.moveaxis(o, a, -1)
    r = np.empty(P.shape[:-1], object)
    for idx in np.ndindex(r.shape):
        p = P[idx]
        r[idx] = _assemble(ctx, pool, eid_of[p], row_of[p], dtype)
    return r


def _relayout(ctx: _Ctx, x: np.ndarray, shape: tuple, a_from: Optional[int], dtype) -> np.ndarray:
    """Elements of a logical array laid out with row axis ``a_from`` -> laid out with its own row axis."""
    if ctx.axis(shape) == a_from:
        return x
    pos, eid, row = _positions(shape, a_from, 0, 0)
    return _gather_positions(ctx, list(x.flat), eid, row, pos, dtype)


def _lanes(e) -> int:
    return 1 if _is_const(e) else _shape2(e)[1]


def _generic(ctx: _Ctx, eqn, ins: list[np.ndarray]) -> list[np.ndarray]:
    """Any other equation on whole restacked arrays: bound as is (no lane varies), eagerly on
    constants, else under ``jax.vmap`` over the lanes (the primitive's own batching rule)."""
    flags = [any(_lanes(e) > 1 for e in x.flat) for x in ins]
    consts = all(_is_const(e) for x in ins for e in x.flat)
    arrays = [_materialize(ctx, x, tuple(v.aval.shape), v.aval.dtype, b) for x, v, b in zip(ins, eqn.invars, flags)]
    prim, params = eqn.primitive, eqn.params

    def bind(*a):
        out = prim.bind(*a, **params)
        return list(out) if prim.multiple_results else [out]

    if consts:
        with jax.ensure_compile_time_eval():
            outs = [np.asarray(o) for o in bind(*[jnp.asarray(a) for a in arrays])]
        lanes = False
    elif any(flags):
        ctx.n_ops += len(eqn.outvars)
        outs = jax.vmap(bind, in_axes=[-1 if b else None for b in flags], out_axes=-1,
                        axis_size=ctx.width)(*arrays)
        lanes = True
    else:
        ctx.n_ops += len(eqn.outvars)
        outs, lanes = bind(*arrays), False
    return [_split(ctx, o, tuple(v.aval.shape), lanes) for o, v in zip(outs, eqn.outvars)]


def _eqn(ctx: _Ctx, eqn, ins: list[np.ndarray]) -> list[np.ndarray]:
    prim = eqn.primitive
    if prim in _IDENTITY:
        return list(ins[: len(eqn.outvars)])
    body = _call_body(eqn)
    if body is not None:
        jaxpr, consts = body
        n_in = len(jaxpr.invars)
        return _eval(ctx, jaxpr, [_split(ctx, np.asarray(c), tuple(np.shape(c)), False) for c in consts],
                     ins[len(ins) - n_in:])
    if prim in _STRUCTURAL_DATA:
        out = _structural(ctx, eqn, ins)
        if out is not None:
            return out
    if prim in _ELEMENTWISE:
        return [_elementwise(ctx, eqn, ins)]
    if prim in _REDUCERS:
        return [_reduce(ctx, eqn, ins[0])]
    return _generic(ctx, eqn, ins)


def _eval(ctx: _Ctx, jaxpr, consts: list[np.ndarray], args: list[np.ndarray]) -> list[np.ndarray]:
    from jax.extend.core import Literal

    env: dict = {}

    def read(v):
        if isinstance(v, Literal):
            return _split(ctx, np.asarray(v.val, v.aval.dtype), tuple(v.aval.shape), False)  # pyright: ignore
        return env[v]

    for v, c in zip(jaxpr.constvars, consts):
        env[v] = c
    for v, a in zip(jaxpr.invars, args):
        env[v] = a
    for eqn in jaxpr.eqns:
        # As in jaxtvfc.engine._soa: the row ops carry the model's source location and name stack
        # (HLO metadata, read by the bench's attribution), not the interpreter's.
        with user_context(eqn.source_info.traceback, name_stack=current_name_stack() + eqn.source_info.name_stack):
            outs = _eqn(ctx, eqn, [read(v) for v in eqn.invars])
        for v, o in zip(eqn.outvars, outs):
            env[v] = o
    return [read(v) for v in jaxpr.outvars]


def _tag(x: np.ndarray, logical) -> Rows:
    out = x.view(Rows)
    out.logical = logical
    return out


def to_rows(x, batched: bool, width: int, rows) -> Rows:
    """An array as row-block elements: ``batched`` ``s + (W,)`` (lanes last), else shared ``s``."""
    shape = tuple(x.shape[:-1] if batched else np.shape(x))
    ctx = _Ctx(width, rows)
    return _tag(_split(ctx, x, shape, batched), jax.ShapeDtypeStruct(shape, jnp.result_type(x)))


def from_rows(v: Rows, width: int, rows, dtype=None):
    """Row-block elements -> one ``s + (W,)`` array (shared elements broadcast)."""
    ctx = _Ctx(width, rows)
    dt = v.logical.dtype if dtype is None else dtype
    return jnp.asarray(_materialize(ctx, np.asarray(v), tuple(v.logical.shape), dt, True))


def rowize(fun: Callable, width: int, rows) -> Callable:
    """Evaluate a one-scenario ``fun`` on row-block elements (see the module docstring).

    Args:
        fun: a function of pytrees of arrays describing one scenario.
        width: the lane count W.
        rows: the row sizes (:func:`row_sizes`): an axis of one of these lengths is kept whole.

    Returns:
        A function taking the same pytrees with every array leaf a :class:`Rows` (:func:`to_rows`)
        and returning its outputs the same way; after a call its ``n_ops`` attribute is the number of
        row-block operations emitted.
    """

    def wrapped(*args):
        is_rows = lambda x: isinstance(x, Rows)  # noqa: E731
        flat, treedef = jtu.tree_flatten(args, is_leaf=is_rows)
        closed, out_shape = jax.make_jaxpr(lambda *fl: fun(*jtu.tree_unflatten(treedef, fl)), return_shape=True)(
            *[x.logical for x in flat])
        ctx = _Ctx(width, rows)
        consts = [_split(ctx, np.asarray(c), tuple(np.shape(c)), False) for c in closed.consts]
        outs = _eval(ctx, closed.jaxpr, consts, [np.asarray(x) for x in flat])
        wrapped.n_ops = ctx.n_ops  # pyright: ignore[reportFunctionMemberAccess]
        like = jtu.tree_leaves(out_shape)
        return jtu.tree_unflatten(jtu.tree_structure(out_shape), [_tag(o, s) for o, s in zip(outs, like)])

    return wrapped


def _leaves(tree) -> list:
    return jtu.tree_leaves(tree, is_leaf=lambda x: isinstance(x, Rows))


def pack(tree, width: int, rows) -> tuple[list, Any]:
    """A pytree of :class:`Rows` as a scan carry: the flat list of its elements, each a full
    ``(r, W)`` array of its logical dtype, and what :func:`unpack` needs to rebuild the tree."""
    leaves = _leaves(tree)
    meta = (jtu.tree_structure(tree, is_leaf=lambda x: isinstance(x, Rows)), [x.logical for x in leaves], width,
            frozenset(rows))
    return repack(tree, meta), meta


def repack(tree, meta) -> list:
    """The carry of a tree of the structure :func:`pack` recorded in ``meta`` (a step's output)."""
    ctx = _Ctx(meta[2], meta[3])
    out = []
    for leaf, like in zip(_leaves(tree), meta[1]):
        R = ctx.nrows(like.shape)
        out.extend(ctx.full(e, like.dtype, (R, ctx.width)) for e in np.asarray(leaf).flat)
    return out


def unpack(flat: Sequence, meta) -> Any:
    """The pytree of :class:`Rows` of a carry made by :func:`pack` / :func:`repack`."""
    ctx = _Ctx(meta[2], meta[3])
    leaves, i = [], 0
    for like in meta[1]:
        rest = ctx.rest(like.shape)
        arr = np.empty(rest, object)
        for idx in np.ndindex(rest):
            arr[idx] = flat[i]
            i += 1
        leaves.append(_tag(arr, like))
    return jtu.tree_unflatten(meta[0], leaves)


def concat_lanes(a: Any, t: Any, batch: int, width: int, pad: int = 0) -> Rows:
    """Two :class:`Rows` of one logical array, of ``batch`` and ``width`` lanes, side by side: an
    element that is the same object (or an equal constant) on both sides stays one shared
    element, otherwise it is ``[a, t, pad]`` along the lanes (the ``pad`` lanes copies of ``t``'s
    last lane)."""
    dtype = a.logical.dtype
    ctx_a, ctx_t = _Ctx(batch, ()), _Ctx(width, ())
    out = np.empty(a.shape, object)
    for idx in np.ndindex(a.shape):
        ea, et = a[idx], t[idx]
        same = ea is et or (_is_const(ea) and _is_const(et) and np.shape(ea) == np.shape(et)
                            and np.array_equal(ea, et) and np.asarray(ea).dtype == np.asarray(et).dtype)
        if same:
            out[idx] = ea
            continue
        r = max(_shape2(ea)[0], _shape2(et)[0])
        tw = ctx_t.full(et, dtype, (r, width))
        parts = [ctx_a.full(ea, dtype, (r, batch)), tw] + ([jnp.repeat(tw[:, -1:], pad, axis=1)] if pad else [])
        out[idx] = jnp.concatenate(parts, axis=1)
    return _tag(out, a.logical)


def take_lanes(v: Rows, lo: int, hi: int) -> Rows:
    """Lanes ``lo:hi`` of every element with lanes (shared elements as they are)."""
    out = np.empty(v.shape, object)
    for idx in np.ndindex(v.shape):
        e = v[idx]
        out[idx] = e[:, lo:hi] if _lanes(e) > 1 else e
    return _tag(out, v.logical)
