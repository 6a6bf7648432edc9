r"""Scalarized structure-of-arrays evaluation of a one-scenario function (the batch engine's core).

A one-scenario step of the closed loop works on *small* logical arrays: positions ``(N, n)``,
covariances ``(N, n, n)``, neighbour slots ``(N, D, n)``. Batched with ``jax.vmap`` each becomes
an array with a batch axis, and XLA spends its time moving and re-laying out those small axes
(transposes, slices, concatenations, short inner loops). :func:`scalarize` instead evaluates the
step's jaxpr with **every element of every logical array its own value**: a ``(B,)`` vector when
it varies across the batch, a scalar when it is shared. Then

* every arithmetic equation becomes one SIMD loop over the contiguous batch per element;
* every *structural* equation (reshape, slice, transpose, broadcast, concatenate, gather and
  scatter with constant indices, pad, select with a constant predicate, ...) is resolved at trace
  time: it only re-arranges Python references to elements, so XLA never sees it;
* everything that depends on shared inputs only is computed once for the whole batch;
* the scan carry is a flat tuple of ``(B,)`` vectors (the layout the measured yardstick found
  fastest, ``docs/bench.md``).

The one-scenario functions stay the single source of truth (STYLE C9): this module never
re-implements the model, it re-evaluates its jaxpr. The result equals ``jax.vmap`` of the same
function up to floating-point reassociation inside reductions (tested in
``tests/test_soa.py``). The emitted program is ordinary JAX, so ``grad`` of a scalarized
function works.

Structural equations are evaluated by *position tracking*: the primitive itself is applied, at
trace time, to integer arrays holding each element's position, and the output positions say
which element lands where. Any structural primitive is therefore handled with its own exact
semantics (gather modes, padding, negative strides) without re-implementing it here.

Indexing with *traced* indices (a ring buffer written at step k: ``gather``, ``scatter``,
``dynamic_slice``, ``dynamic_update_slice``) restacks its operands into ``s + (B,)`` arrays and
applies the primitive's own batching rule over the trailing axis, then splits the result again.

Primitives are recognised by their objects (``lax.add_p``, ...; :func:`handled_primitives`), not
by name. Calls (``jit``, ``closed_call``, ``jax.checkpoint``, ``custom_jvp``/``custom_vjp``) are
inlined: their one sub-jaxpr, found in whichever equation param holds it, is evaluated in place
(a custom rule's primal; the emitted program differentiates that primal).

Limits (by design, never a silent fallback): a primitive that is neither elementwise, a known
reduction, ``dot_general``, a call, nor indexing raises :class:`UnsupportedPrimitiveError` (a
:class:`~jaxtvfc.errors.JaxtvfcError`: one ``ERROR:`` line at the CLI) naming it and the
``JAXTVFC_ENGINE=vmap`` workaround when it meets a batched input. Equations whose inputs are all
shared are evaluated as is (any primitive), or folded to constants when their inputs are
constants. Unrolling is linear in the number of elements: :func:`element_count` lets the engine
choose ``jax.vmap`` instead for large structures (e.g. 96 agents).

The element API (what the batch kernels use, never the internals): :func:`to_elements` /
:func:`from_elements` between arrays and elements, :func:`constant` and :func:`single` build
elements, :func:`is_elements` / :func:`is_batched` inspect them, :func:`pack` / :func:`unpack`
turn a pytree of elements into a scan carry of vectors and back, :func:`concat_lanes` /
:func:`take_lanes` join and cut the lanes of two batches.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jax import lax
from jax.extend.source_info_util import current_name_stack, user_context

from jaxtvfc.engine._soa_elements import (  # noqa: F401  (the element API, re-exported)
    Elements, _Ctx, _batched, _is_const, _logical, _objarray, _split_const, _stack, _unstack, concat_lanes, constant,
    from_elements, is_batched, is_elements, pack, repack, single, take_lanes, to_elements, unpack,
)
from jaxtvfc.engine._soa_tables import (  # noqa: F401  (the primitive tables, re-exported)
    _ARGEXT, _CALLS, _CUMULATIVE, _DYNAMIC, _ELEMENTWISE, _IDENTITY, _P, _REDUCERS, _SCATTER_COMBINE,
    _STRUCTURAL_DATA, UnsupportedPrimitiveError, _call_body, _const_bind, _numpy_structural, handled_primitives,
    fold_binary, primitives, unhandled,
)

__all__ = [
    "Elements", "UnsupportedPrimitiveError", "concat_lanes", "constant", "element_count", "from_elements",
    "handled_primitives", "is_batched", "is_elements", "pack", "primitives", "repack", "scalarize", "single",
    "take_lanes", "to_elements", "unhandled", "unpack",
]


def _trivial(es: list, dtype, prim):
    """The element a binary equation with a constant operand folds to
    (:func:`~jaxtvfc.engine._soa_tables.fold_binary`: a traced operand of the output's dtype, or a
    constant), or None."""
    r = fold_binary(prim, [np.asarray(e) if _is_const(e) else None for e in es])
    if r is None:
        return None
    e = r if isinstance(r, np.ndarray) else es[r]
    if _is_const(e):
        return np.asarray(e, dtype)
    return e if jnp.result_type(e) == np.dtype(dtype) else None


def _bind_elementwise(ctx: _Ctx, prim, params, avals, args: Sequence[np.ndarray], out_aval):
    """Apply an elementwise primitive element by element (operands broadcast to the output shape)."""
    shape = out_aval.shape
    args = [np.broadcast_to(a, shape) if a.shape != shape else a for a in args]
    out = _objarray(shape)
    name = prim.name
    for idx in np.ndindex(shape):
        es = [a[idx] for a in args]
        if all(_is_const(e) for e in es):
            out[idx] = _const_bind(prim, params, [np.asarray(e, av.dtype) for e, av in zip(es, avals)],
                                   out_aval.dtype)
            continue
        if prim is _P.select_n_p and _is_const(es[0]):
            out[idx] = es[1 + int(es[0])]
            continue
        t = _trivial(es, out_aval.dtype, prim)
        if t is not None:
            out[idx] = t
            continue
        if any(_batched(e) for e in es):
            es = [ctx.full(e, av.dtype) for e, av in zip(es, avals)]
        else:
            es = [jnp.asarray(e, av.dtype) if _is_const(e) else e for e, av in zip(es, avals)]
        ctx.n_ops += 1
        ctx.hist[name] = ctx.hist.get(name, 0) + 1
        out[idx] = prim.bind(*es, **params)
    return out


def _fold(ctx: _Ctx, prim, items: list, dtype):
    """Pairwise reduction of a list of elements with a binary primitive."""
    while len(items) > 1:
        nxt = []
        for i in range(0, len(items) - 1, 2):
            a, b = items[i], items[i + 1]
            if _is_const(a) and _is_const(b):
                nxt.append(_const_bind(prim, {}, [np.asarray(a, dtype), np.asarray(b, dtype)], dtype))
                continue
            t = _trivial([a, b], dtype, prim)
            if t is not None:
                nxt.append(t)
                continue
            if _batched(a) or _batched(b):
                a, b = ctx.full(a, dtype), ctx.full(b, dtype)
            else:
                a, b = jnp.asarray(a, dtype), jnp.asarray(b, dtype)
            ctx.n_ops += 1
            nxt.append(prim.bind(a, b))
        if len(items) % 2:
            nxt.append(items[-1])
        items = nxt
    return items[0]


def _reduce(ctx: _Ctx, eqn, x: np.ndarray):
    prim = _REDUCERS[eqn.primitive]
    axes = tuple(eqn.params["axes"])
    dtype = eqn.outvars[0].aval.dtype
    keep = [d for d in range(x.ndim) if d not in axes]
    xt = np.transpose(x, keep + list(axes)).reshape([x.shape[d] for d in keep] + [-1])
    out = _objarray(xt.shape[:-1])
    for idx in np.ndindex(out.shape):
        items = list(xt[idx])
        out[idx] = _fold(ctx, prim, items, dtype) if items else np.asarray(0, dtype)
    return out


def _argext(ctx: _Ctx, eqn, x: np.ndarray):
    """``argmax``/``argmin`` along one axis: a running (value, index) pair; the first extreme
    wins, as in XLA (NaN counts as the extreme, as ``jnp.argmax`` does)."""
    (axis,) = eqn.params["axes"]
    itype = eqn.params["index_dtype"]
    dtype = eqn.invars[0].aval.dtype  # pyright: ignore[reportAttributeAccessIssue]
    better = _ARGEXT[eqn.primitive]
    xt = np.moveaxis(x, axis, -1)
    out = _objarray(xt.shape[:-1])
    sd = jax.ShapeDtypeStruct((), dtype)
    bd = jax.ShapeDtypeStruct((), np.bool_)
    idt = jax.ShapeDtypeStruct((), itype)

    def el(prim, args, avals, out_aval):
        return _bind_elementwise(ctx, prim, {}, avals, [single(a) for a in args], out_aval)[()]

    for idx in np.ndindex(out.shape):
        row = list(xt[idx])
        best, arg = row[0], np.asarray(0, itype)
        for i, v in enumerate(row[1:], start=1):
            take = el(better, [v, best], [sd, sd], bd)
            if np.issubdtype(dtype, np.floating):  # NaN wins (and the first NaN stays)
                vnan = el(lax.ne_p, [v, v], [sd, sd], bd)
                bnan = el(lax.ne_p, [best, best], [sd, sd], bd)
                take = el(lax.or_p, [take, vnan], [bd, bd], bd)
                take = el(lax.and_p, [take, el(lax.not_p, [bnan], [bd], bd)], [bd, bd], bd)
            best = el(lax.select_n_p, [take, best, v], [bd, sd, sd], sd)
            arg = el(lax.select_n_p, [take, arg, np.asarray(i, itype)], [bd, idt, idt], idt)
        out[idx] = arg
    return out


def _scatter_combine(ctx: _Ctx, eqn, ins: list[np.ndarray]):
    """``scatter-add`` (and mul/min/max) with constant indices: where each update lands is found
    by scattering one-hot updates with the primitive itself; each output element then folds its
    operand with the updates landing on it."""
    operand, indices, updates = ins
    if not all(_is_const(e) for e in indices.flat):
        return None
    idx = _stack(indices, eqn.invars[1].aval.dtype)
    U = updates.size
    onehot = np.eye(U, dtype=np.int32).reshape((U,) + updates.shape)
    params = dict(eqn.params)
    params["update_jaxpr"], params["update_consts"] = None, ()
    zeros = np.zeros(operand.shape, np.int32)
    with jax.ensure_compile_time_eval():
        land = np.asarray(jax.vmap(lambda u: lax.scatter_add(
            zeros, idx, u, params["dimension_numbers"], indices_are_sorted=params["indices_are_sorted"],
            unique_indices=params["unique_indices"], mode=params["mode"]))(onehot))
    prim = _SCATTER_COMBINE[eqn.primitive]
    dtype = eqn.outvars[0].aval.dtype
    flat_up = list(updates.flat)
    out = _objarray(operand.shape)
    for o in np.ndindex(operand.shape):
        items = [operand[o]] + [flat_up[j] for j in range(U) for _ in range(int(land[(j,) + o]))]
        out[o] = _fold(ctx, prim, items, dtype)
    return [out]


def _cumulative(ctx: _Ctx, eqn, x: np.ndarray):
    prim = _CUMULATIVE[eqn.primitive]
    axis, reverse = eqn.params["axis"], eqn.params["reverse"]
    dtype = eqn.outvars[0].aval.dtype
    xt = np.moveaxis(x, axis, -1)
    out = _objarray(xt.shape)
    for idx in np.ndindex(xt.shape[:-1]):
        row = list(xt[idx])
        order = range(len(row) - 1, -1, -1) if reverse else range(len(row))
        acc = None
        for i in order:
            acc = row[i] if acc is None else _fold(ctx, prim, [acc, row[i]], dtype)
            out[idx + (i,)] = acc
    return np.moveaxis(out, -1, axis)


def _dot_general(ctx: _Ctx, eqn, lhs: np.ndarray, rhs: np.ndarray):
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    dtype = eqn.outvars[0].aval.dtype
    lf = [d for d in range(lhs.ndim) if d not in lc and d not in lb]
    rf = [d for d in range(rhs.ndim) if d not in rc and d not in rb]
    L = np.transpose(lhs, list(lb) + lf + list(lc))
    R = np.transpose(rhs, list(rb) + rf + list(rc))
    bshape = L.shape[: len(lb)]
    lfs, rfs = L.shape[len(lb): len(lb) + len(lf)], R.shape[len(rb): len(rb) + len(rf)]
    K = int(np.prod(L.shape[len(lb) + len(lf):], dtype=int))
    L = L.reshape(bshape + lfs + (K,))
    R = R.reshape(bshape + rfs + (K,))
    out = _objarray(bshape + lfs + rfs)
    la, ra = eqn.invars[0].aval, eqn.invars[1].aval
    mul = lambda a, b: _bind_elementwise(  # noqa: E731
        ctx, lax.mul_p, {}, [la, ra], [single(a), single(b)], jax.ShapeDtypeStruct((), dtype)
    )[()]
    for bi in np.ndindex(bshape):
        for i in np.ndindex(lfs):
            for j in np.ndindex(rfs):
                terms = [mul(L[bi + i + (k,)], R[bi + j + (k,)]) for k in range(K)]
                out[bi + i + j] = _fold(ctx, lax.add_p, terms, dtype) if terms else np.asarray(0, dtype)
    return out


def _structural(eqn, ins: list[np.ndarray]):
    """Evaluate a structural equation by position tracking (see the module docstring)."""
    prim, params = eqn.primitive, eqn.params
    spec = _STRUCTURAL_DATA[prim]
    data_idx = range(len(ins)) if spec == "all" else spec
    pool: list = []
    args = []
    for i, (x, v) in enumerate(zip(ins, eqn.invars)):
        if i in data_idx:
            pos = np.arange(len(pool), len(pool) + x.size, dtype=np.int64).reshape(x.shape)
            pool.extend(x.flat)
            args.append(pos)
        else:
            if not all(_is_const(e) for e in x.flat):
                return None  # a traced index: not structural here
            args.append(_stack(x, v.aval.dtype))
    # Positions in a float slot would lose exactness beyond 2**53; sizes here are tiny.
    outs = _numpy_structural(prim, params, args)
    if outs is None:
        with jax.ensure_compile_time_eval():
            outs = prim.bind(*[jnp.asarray(a) for a in args], **params)
        outs = list(outs) if prim.multiple_results else [outs]
    res = []
    for o in outs:
        o = np.asarray(o)
        r = _objarray(o.shape)
        for idx in np.ndindex(o.shape):
            r[idx] = pool[int(o[idx])]
        res.append(r)
    return res


def _dynamic(ctx: _Ctx, eqn, ins: list[np.ndarray]):
    batched = [any(_batched(e) for e in x.flat) for x in ins]
    arrays = [
        (jnp.stack([ctx.full(e, v.aval.dtype) for e in x.flat], axis=0).reshape(x.shape + (ctx.batch,))
         if x.size else jnp.zeros(x.shape + (ctx.batch,), v.aval.dtype))
        if b else _stack(x, v.aval.dtype)
        for x, v, b in zip(ins, eqn.invars, batched)
    ]
    params = eqn.primitive.get_bind_params(eqn.params)
    ctx.n_ops += sum(int(np.prod(v.aval.shape, dtype=int)) for v in eqn.outvars)
    out = jax.vmap(lambda *a: eqn.primitive.bind(*a, **params), in_axes=[-1 if b else None for b in batched],
                   out_axes=-1)(*arrays)
    outs = list(out) if eqn.primitive.multiple_results else [out]
    return [to_elements(o, True) for o in outs]


def _whole(eqn, ins: list[np.ndarray]):
    """An equation with only shared inputs: bound as is on whole arrays (folded when constant)."""
    arrays = [_stack(x, v.aval.dtype) for x, v in zip(ins, eqn.invars)]
    params = eqn.primitive.get_bind_params(eqn.params) if hasattr(eqn.primitive, "get_bind_params") else eqn.params
    if all(isinstance(a, np.ndarray) for a in arrays):
        with jax.ensure_compile_time_eval():
            out = eqn.primitive.bind(*arrays, **params)
    else:
        out = eqn.primitive.bind(*arrays, **params)
    outs = list(out) if eqn.primitive.multiple_results else [out]
    return [_unstack(o) for o in outs]


def _eqn(ctx: _Ctx, eqn, ins: list[np.ndarray]) -> list[np.ndarray]:
    prim, params = eqn.primitive, eqn.params
    if prim in _IDENTITY:
        return list(ins[: len(eqn.outvars)])
    body = _call_body(eqn)
    if body is not None:
        jaxpr, consts = body
        n_in = len(jaxpr.invars)
        return _eval(ctx, jaxpr, [_split_const(c) for c in consts], ins[len(ins) - n_in:])
    if prim in _STRUCTURAL_DATA:
        out = _structural(eqn, ins)
        if out is not None:
            return out
    if prim in _ELEMENTWISE:
        return [_bind_elementwise(ctx, prim, params, [v.aval for v in eqn.invars], ins, eqn.outvars[0].aval)]
    if prim in _REDUCERS:
        return [_reduce(ctx, eqn, ins[0])]
    if prim in _CUMULATIVE:
        return [_cumulative(ctx, eqn, ins[0])]
    if prim in _ARGEXT:
        return [_argext(ctx, eqn, ins[0])]
    if prim in _SCATTER_COMBINE:
        out = _scatter_combine(ctx, eqn, ins)
        if out is not None:
            return out
    if prim is _P.dot_general_p:
        return [_dot_general(ctx, eqn, ins[0], ins[1])]
    if not any(_batched(e) for x in ins for e in x.flat):
        return _whole(eqn, ins)
    if prim in _DYNAMIC:
        return _dynamic(ctx, eqn, ins)
    raise UnsupportedPrimitiveError(prim.name)


def _eval(ctx: _Ctx, jaxpr, consts: list[np.ndarray], args: list[np.ndarray]) -> list[np.ndarray]:
    from jax.extend.core import Literal

    env: dict = {}

    def read(v):
        if isinstance(v, Literal):
            return _split_const(np.asarray(v.val, v.aval.dtype))  # pyright: ignore[reportAttributeAccessIssue]
        return env[v]

    for v, c in zip(jaxpr.constvars, consts):
        env[v] = c
    for v, a in zip(jaxpr.invars, args):
        env[v] = a
    for eqn in jaxpr.eqns:
        # As jax.core.eval_jaxpr binds: the element ops carry the model's source location and name
        # stack (HLO metadata), not the interpreter's.
        with user_context(eqn.source_info.traceback, name_stack=current_name_stack() + eqn.source_info.name_stack):
            outs = _eqn(ctx, eqn, [read(v) for v in eqn.invars])
        for v, o in zip(eqn.outvars, outs):
            if o.size == 0:
                o = _objarray(o.shape, v.aval.dtype)
            env[v] = o
    return [read(v) for v in jaxpr.outvars]


def scalarize(fun: Callable, batch: int) -> Callable:
    r"""Evaluate a one-scenario ``fun`` on per-element values (see the module docstring).

    Args:
        fun: a function of pytrees of arrays describing one scenario.
        batch: the batch size B of the ``(B,)`` element vectors.

    Returns:
        A function taking the same pytrees with every array leaf replaced by an object array of
        elements (:func:`to_elements`) and returning the outputs the same way. After a call, its
        ``n_ops`` attribute is the number of element operations it emitted and ``hist`` those per
        primitive.
    """

    def wrapped(*args):
        flat, treedef = jtu.tree_flatten(args, is_leaf=lambda x: isinstance(x, np.ndarray) and x.dtype == object)
        logical = [_logical(x) for x in flat]
        closed, out_shape = jax.make_jaxpr(
            lambda *fl: fun(*jtu.tree_unflatten(treedef, fl)), return_shape=True
        )(*logical)
        ctx = _Ctx(batch)
        outs = _eval(ctx, closed.jaxpr, [_split_const(np.asarray(c)) for c in closed.consts], list(flat))
        wrapped.n_ops = ctx.n_ops  # pyright: ignore[reportFunctionMemberAccess]
        wrapped.hist = ctx.hist  # pyright: ignore[reportFunctionMemberAccess]
        return jtu.tree_unflatten(jtu.tree_structure(out_shape), outs)

    return wrapped


def element_count(fun: Callable, *args) -> int:
    """Elements written by the arithmetic equations of ``fun``'s jaxpr (the unrolled program size)."""
    closed = jax.make_jaxpr(fun)(*args)
    total = 0

    def walk(jx):
        nonlocal total
        for eqn in jx.eqns:
            body = _call_body(eqn)
            if body is not None:
                walk(body[0])
            elif eqn.primitive not in _STRUCTURAL_DATA:
                total += sum(int(np.prod(v.aval.shape, dtype=int)) for v in eqn.outvars)

    walk(closed.jaxpr)
    return total
