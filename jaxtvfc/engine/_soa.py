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

Limits (by design, never a silent fallback): a primitive that is neither elementwise, a known
reduction, ``dot_general``, a call, nor indexing raises
:class:`NotImplementedError` naming it when it meets a batched input. Equations whose inputs are
all shared are evaluated as is (any primitive), or folded to constants when their inputs are
constants. Unrolling is linear in the number of elements: :func:`element_count` lets the engine
choose ``jax.vmap`` instead for large structures (e.g. 96 agents).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jax import lax

__all__ = ["Elements", "element_count", "from_elements", "scalarize", "to_elements"]

Elements = np.ndarray  # an object array of per-element values (``(B,)`` arrays or scalars)

_ELEMENTWISE = frozenset(
    """abs acos acosh add add_any and asin asinh atan atan2 atanh cbrt ceil clamp conj copy copy_p
    cos cosh div eq erf erf_inv erfc exp exp2 expm1 floor ge gt imag integer_pow is_finite le lgamma
    log log1p logistic lt max min mul ne neg nextafter not or population_count pow real
    reduce_precision rem round rsqrt select_n shift_left shift_right_arithmetic
    shift_right_logical sign sin sinh sqrt square stop_gradient sub tan tanh xor convert_element_type""".split()
)
# Structural primitives: operands listed here are *data* (positions tracked); any other operand
# (indices, start offsets) must be a constant.
_STRUCTURAL_DATA: dict[str, Any] = {
    "reshape": (0,), "transpose": (0,), "broadcast_in_dim": (0,), "squeeze": (0,),
    "expand_dims": (0,), "slice": (0,), "rev": (0,), "concatenate": "all", "pad": (0, 1),
    "gather": (0,), "dynamic_slice": (0,), "dynamic_update_slice": (0, 1), "scatter": (0, 2),
    "stack": "all", "split": (0,), "tile": (0,), "copy": (0,), "copy_p": (0,),
}
_REDUCERS = {
    "reduce_sum": lax.add_p, "reduce_max": lax.max_p, "reduce_min": lax.min_p,
    "reduce_prod": lax.mul_p, "reduce_and": lax.and_p, "reduce_or": lax.or_p,
    "reduce_xor": lax.xor_p,
}
_CUMULATIVE = {"cumsum": lax.add_p, "cumprod": lax.mul_p, "cummax": lax.max_p, "cummin": lax.min_p}
_CALLS = frozenset("jit pjit closed_call core_call remat checkpoint custom_jvp_call custom_vjp_call".split())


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


# Exactly rounded IEEE operations on constants, evaluated with NumPy at trace time (no eager XLA
# compile per distinct operation): the same bits XLA computes (basic arithmetic, sqrt, comparisons,
# logic, selects and float conversions are correctly rounded or exact in both).
_NP_FLOAT = {
    "add": np.add, "add_any": np.add, "sub": np.subtract, "mul": np.multiply, "div": np.divide,
    "neg": np.negative, "abs": np.abs, "sqrt": np.sqrt,
}
_NP_ANY = {
    "gt": np.greater, "lt": np.less, "ge": np.greater_equal, "le": np.less_equal, "eq": np.equal,
    "ne": np.not_equal,
}
_NP_BOOL = {"and": np.logical_and, "or": np.logical_or, "not": np.logical_not, "xor": np.logical_xor}


def _numpy_const(name: str, params, vals: list, out_dtype):
    """The value of an elementwise primitive on NumPy 0-d constants, or None where NumPy is not
    known to give XLA's bits (then the primitive is evaluated eagerly)."""
    dts = {np.asarray(v).dtype for v in vals}
    is_float = all(np.issubdtype(d, np.floating) for d in dts)
    with np.errstate(all="ignore"):
        if name in _NP_FLOAT and is_float:
            return np.asarray(_NP_FLOAT[name](*vals), out_dtype)
        if name in _NP_ANY and (is_float or all(np.issubdtype(d, np.integer) or d == np.bool_ for d in dts)):
            return np.asarray(_NP_ANY[name](*vals), np.bool_)
        if name in _NP_BOOL and dts == {np.dtype(np.bool_)}:
            return np.asarray(_NP_BOOL[name](*vals), np.bool_)
        if name == "select_n":
            return np.asarray(vals[1 + int(vals[0])], out_dtype)
        if name == "convert_element_type" and np.issubdtype(np.dtype(out_dtype), np.floating) and (
                is_float or dts <= {np.dtype(np.bool_), np.dtype(np.int32), np.dtype(np.int64)}):
            return np.asarray(vals[0]).astype(out_dtype)
    return None


def _const_bind(prim, params, vals: list, out_dtype) -> np.ndarray:
    """An elementwise primitive on constants: NumPy where it gives XLA's bits, else bound eagerly."""
    r = _numpy_const(prim.name, params, vals, out_dtype)
    if r is None:
        with jax.ensure_compile_time_eval():
            r = prim.bind(*vals, **params)
    return np.asarray(r)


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
        if name == "select_n" and _is_const(es[0]):
            out[idx] = es[1 + int(es[0])]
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
    prim = _REDUCERS[eqn.primitive.name]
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
    better = lax.gt_p if eqn.primitive.name == "argmax" else lax.lt_p
    xt = np.moveaxis(x, axis, -1)
    out = _objarray(xt.shape[:-1])
    sd = jax.ShapeDtypeStruct((), dtype)
    bd = jax.ShapeDtypeStruct((), np.bool_)
    idt = jax.ShapeDtypeStruct((), itype)

    def el(prim, args, avals, out_aval):
        return _bind_elementwise(ctx, prim, {}, avals, [_scalar(a) for a in args], out_aval)[()]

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


_SCATTER_COMBINE = {"scatter-add": lax.add_p, "scatter_add": lax.add_p, "scatter-mul": lax.mul_p,
                    "scatter_mul": lax.mul_p, "scatter-min": lax.min_p, "scatter_min": lax.min_p,
                    "scatter-max": lax.max_p, "scatter_max": lax.max_p}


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
    prim = _SCATTER_COMBINE[eqn.primitive.name]
    dtype = eqn.outvars[0].aval.dtype
    flat_up = list(updates.flat)
    out = _objarray(operand.shape)
    for o in np.ndindex(operand.shape):
        items = [operand[o]] + [flat_up[j] for j in range(U) for _ in range(int(land[(j,) + o]))]
        out[o] = _fold(ctx, prim, items, dtype)
    return [out]


def _cumulative(ctx: _Ctx, eqn, x: np.ndarray):
    prim = _CUMULATIVE[eqn.primitive.name]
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
        ctx, lax.mul_p, {}, [la, ra], [_scalar(a), _scalar(b)], jax.ShapeDtypeStruct((), dtype)
    )[()]
    for bi in np.ndindex(bshape):
        for i in np.ndindex(lfs):
            for j in np.ndindex(rfs):
                terms = [mul(L[bi + i + (k,)], R[bi + j + (k,)]) for k in range(K)]
                out[bi + i + j] = _fold(ctx, lax.add_p, terms, dtype) if terms else np.asarray(0, dtype)
    return out


def _scalar(e) -> np.ndarray:
    o = _objarray(())
    o[()] = e
    return o


def _numpy_structural(name: str, params, args: list):
    """The common structural primitives on NumPy position arrays (no eager XLA compile per shape),
    or None for the others (then bound eagerly)."""
    a = np.asarray(args[0])
    if name == "reshape" and params.get("dimensions") is None:
        return [a.reshape(tuple(params["new_sizes"]))]
    if name == "transpose":
        return [np.transpose(a, tuple(params["permutation"]))]
    if name == "broadcast_in_dim":
        shape, bdims = tuple(params["shape"]), tuple(params["broadcast_dimensions"])
        expanded = a.reshape([a.shape[bdims.index(d)] if d in bdims else 1 for d in range(len(shape))])
        return [np.broadcast_to(expanded, shape)]
    if name == "squeeze":
        return [np.squeeze(a, axis=tuple(params["dimensions"]))]
    if name == "slice":
        strides = params.get("strides") or (1,) * a.ndim
        return [a[tuple(slice(lo, hi, st) for lo, hi, st in
                        zip(params["start_indices"], params["limit_indices"], strides))]]
    if name == "rev":
        return [np.flip(a, axis=tuple(params["dimensions"]))]
    if name == "concatenate":
        return [np.concatenate([np.asarray(x) for x in args], axis=params["dimension"])]
    if name == "dynamic_slice":  # constant starts, clamped into range as XLA does
        sizes = tuple(params["slice_sizes"])
        starts = [int(np.clip(int(np.asarray(i)), 0, d - z)) for i, d, z in zip(args[1:], a.shape, sizes)]
        return [a[tuple(slice(st, st + z) for st, z in zip(starts, sizes))]]
    if name in ("copy", "copy_p"):
        return [a]
    return None


def _structural(eqn, ins: list[np.ndarray]):
    """Evaluate a structural equation by position tracking (see the module docstring)."""
    prim, params = eqn.primitive, eqn.params
    spec = _STRUCTURAL_DATA[prim.name]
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
    outs = _numpy_structural(prim.name, params, args)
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


_DYNAMIC = frozenset("""gather scatter scatter-add scatter_add scatter-mul scatter_mul scatter-min scatter_min
    scatter-max scatter_max dynamic_slice dynamic_update_slice""".split())
"""Indexing primitives whose indices may be traced (a ring buffer written at step k): evaluated on
arrays restacked from the elements, with the primitive's own batching rule over the trailing batch
axis, then split again."""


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


def _sub_jaxpr(params):
    for name in ("jaxpr", "call_jaxpr", "fun_jaxpr"):
        j = params.get(name)
        if j is None:
            continue
        if hasattr(j, "consts"):
            return j.jaxpr, j.consts
        if hasattr(j, "eqns"):
            return j, ()
    return None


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


_IDENTITY = frozenset("reshard sharding_constraint pvary mesh_cast device_put optimization_barrier".split())
"""Primitives that only place or annotate values (under ``shard_map``, ``device_put``): identities on
the elements of one shard."""


def _eqn(ctx: _Ctx, eqn, ins: list[np.ndarray]) -> list[np.ndarray]:
    prim, params = eqn.primitive, eqn.params
    name = prim.name
    if name in _IDENTITY:
        return list(ins[: len(eqn.outvars)])
    if name in _CALLS:
        sub = _sub_jaxpr(params)
        if sub is not None:
            jaxpr, consts = sub
            n_in = len(jaxpr.invars)
            return _eval(ctx, jaxpr, [_split_const(c) for c in consts], ins[len(ins) - n_in:])
    if name in _STRUCTURAL_DATA:
        out = _structural(eqn, ins)
        if out is not None:
            return out
    if name in _ELEMENTWISE:
        return [_bind_elementwise(ctx, prim, params, [v.aval for v in eqn.invars], ins, eqn.outvars[0].aval)]
    if name in _REDUCERS:
        return [_reduce(ctx, eqn, ins[0])]
    if name in _CUMULATIVE:
        return [_cumulative(ctx, eqn, ins[0])]
    if name in ("argmax", "argmin"):
        return [_argext(ctx, eqn, ins[0])]
    if name in _SCATTER_COMBINE:
        out = _scatter_combine(ctx, eqn, ins)
        if out is not None:
            return out
    if name == "dot_general":
        return [_dot_general(ctx, eqn, ins[0], ins[1])]
    if not any(_batched(e) for x in ins for e in x.flat):
        return _whole(eqn, ins)
    if name in _DYNAMIC:
        return _dynamic(ctx, eqn, ins)
    raise NotImplementedError(
        f"scalarize: primitive {name!r} with a batched input is not supported (elementwise, "
        "reductions, dot_general, calls and structural ops with constant indices are); "
        "use the vmap engine for this function"
    )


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
        outs = _eqn(ctx, eqn, [read(v) for v in eqn.invars])
        for v, o in zip(eqn.outvars, outs):
            if o.size == 0:
                o = _objarray(o.shape, v.aval.dtype)
            env[v] = o
    return [read(v) for v in jaxpr.outvars]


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
            sub = _sub_jaxpr(eqn.params) if eqn.primitive.name in _CALLS else None
            if sub is not None:
                walk(sub[0])
            elif eqn.primitive.name not in _STRUCTURAL_DATA:
                total += sum(int(np.prod(v.aval.shape, dtype=int)) for v in eqn.outvars)

    walk(closed.jaxpr)
    return total

