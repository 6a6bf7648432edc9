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
from typing import Any

import jax
import jax.extend.core.primitives as _prims
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jax import lax
from jax.extend.core import ClosedJaxpr, Jaxpr, Primitive
from jax.extend.source_info_util import current_name_stack, user_context

from jaxtvfc.errors import JaxtvfcError

__all__ = [
    "Elements", "UnsupportedPrimitiveError", "concat_lanes", "constant", "element_count", "from_elements",
    "handled_primitives", "is_batched", "is_elements", "pack", "primitives", "repack", "scalarize", "single",
    "take_lanes", "to_elements", "unhandled", "unpack",
]

Elements = np.ndarray  # an object array of per-element values (``(B,)`` arrays or scalars)


class UnsupportedPrimitiveError(JaxtvfcError, NotImplementedError):
    """The scalarized (``soa``) engine met a primitive it cannot evaluate on a batched input.

    Args:
        primitive: the primitive's name.
    """

    def __init__(self, primitive: str):
        self.primitive = primitive
        super().__init__(
            f"engine: the scalarized 'soa' engine cannot evaluate the JAX primitive {primitive!r} on batched "
            "input (it handles elementwise operations, reductions, dot_general, calls and indexing); "
            "set JAXTVFC_ENGINE=vmap (or engine='vmap') to run this model with jax.vmap instead")


# The tables below are keyed by the primitive objects themselves (``lax.add_p``, ...), so a name that
# a JAX release renames or drops fails at import, not silently at run time.
_P = _prims
_ELEMENTWISE: frozenset[Primitive] = frozenset([
    _P.abs_p, _P.acos_p, _P.acosh_p, _P.add_p, _P.add_jaxvals_p, _P.and_p, _P.asin_p, _P.asinh_p, _P.atan_p,
    _P.atan2_p, _P.atanh_p, _P.cbrt_p, _P.ceil_p, _P.clamp_p, _P.conj_p, _P.cos_p, _P.cosh_p, _P.div_p, _P.eq_p,
    _P.erf_p, _P.erf_inv_p, _P.erfc_p, _P.exp_p, _P.exp2_p, _P.expm1_p, _P.floor_p, _P.ge_p, _P.gt_p, _P.imag_p,
    _P.integer_pow_p, _P.is_finite_p, _P.le_p, _P.lgamma_p, _P.log_p, _P.log1p_p, _P.logistic_p, _P.lt_p,
    _P.max_p, _P.min_p, _P.mul_p, _P.ne_p, _P.neg_p, _P.nextafter_p, _P.not_p, _P.or_p, _P.population_count_p,
    _P.pow_p, _P.real_p, _P.reduce_precision_p, _P.rem_p, _P.round_p, _P.rsqrt_p, _P.select_n_p,
    _P.shift_left_p, _P.shift_right_arithmetic_p, _P.shift_right_logical_p, _P.sign_p, _P.sin_p, _P.sinh_p,
    _P.sqrt_p, _P.square_p, _P.stop_gradient_p, _P.sub_p, _P.tan_p, _P.tanh_p, _P.xor_p,
    _P.convert_element_type_p,
])
# Structural primitives: operands listed here are *data* (positions tracked); any other operand
# (indices, start offsets) must be a constant.
_STRUCTURAL_DATA: dict[Primitive, Any] = {
    _P.reshape_p: (0,), _P.transpose_p: (0,), _P.broadcast_in_dim_p: (0,), _P.squeeze_p: (0,),
    _P.slice_p: (0,), _P.rev_p: (0,), _P.concatenate_p: "all", _P.pad_p: (0, 1), _P.gather_p: (0,),
    _P.dynamic_slice_p: (0,), _P.dynamic_update_slice_p: (0, 1), _P.scatter_p: (0, 2), lax.stack_p: "all",
    lax.split_p: (0,), lax.tile_p: (0,), _P.copy_p: (0,),
}
_REDUCERS: dict[Primitive, Primitive] = {
    _P.reduce_sum_p: _P.add_p, _P.reduce_max_p: _P.max_p, _P.reduce_min_p: _P.min_p,
    _P.reduce_prod_p: _P.mul_p, _P.reduce_and_p: _P.and_p, _P.reduce_or_p: _P.or_p,
    _P.reduce_xor_p: _P.xor_p,
}
_CUMULATIVE: dict[Primitive, Primitive] = {
    _P.cumsum_p: _P.add_p, _P.cumprod_p: _P.mul_p, _P.cummax_p: _P.max_p, _P.cummin_p: _P.min_p,
}
_ARGEXT: dict[Primitive, Primitive] = {_P.argmax_p: _P.gt_p, _P.argmin_p: _P.lt_p}
_CALLS: frozenset[Primitive] = frozenset([
    _P.jit_p, _P.closed_call_p, _P.call_p, _P.remat_p, _P.custom_jvp_call_p, _P.custom_vjp_call_p,
])
"""Call primitives: their one sub-jaxpr (:func:`_sub_jaxprs`) is evaluated inline. ``jax.checkpoint``
(``remat_p``) is only a differentiation policy; ``custom_jvp``/``custom_vjp`` calls are evaluated
through their primal jaxpr (the emitted program differentiates that primal)."""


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
    _P.add_p: np.add, _P.add_jaxvals_p: np.add, _P.sub_p: np.subtract, _P.mul_p: np.multiply,
    _P.div_p: np.divide, _P.neg_p: np.negative, _P.abs_p: np.abs, _P.sqrt_p: np.sqrt,
}
_NP_ANY = {
    _P.gt_p: np.greater, _P.lt_p: np.less, _P.ge_p: np.greater_equal, _P.le_p: np.less_equal,
    _P.eq_p: np.equal, _P.ne_p: np.not_equal,
}
_NP_BOOL = {_P.and_p: np.logical_and, _P.or_p: np.logical_or, _P.not_p: np.logical_not, _P.xor_p: np.logical_xor}


def _numpy_const(prim: Primitive, params, vals: list, out_dtype):
    """The value of an elementwise primitive on NumPy 0-d constants, or None where NumPy is not
    known to give XLA's bits (then the primitive is evaluated eagerly)."""
    dts = {np.asarray(v).dtype for v in vals}
    is_float = all(np.issubdtype(d, np.floating) for d in dts)
    with np.errstate(all="ignore"):
        if prim in _NP_FLOAT and is_float:
            return np.asarray(_NP_FLOAT[prim](*vals), out_dtype)
        if prim in _NP_ANY and (is_float or all(np.issubdtype(d, np.integer) or d == np.bool_ for d in dts)):
            return np.asarray(_NP_ANY[prim](*vals), np.bool_)
        if prim in _NP_BOOL and dts == {np.dtype(np.bool_)}:
            return np.asarray(_NP_BOOL[prim](*vals), np.bool_)
        if prim is _P.select_n_p:
            return np.asarray(vals[1 + int(vals[0])], out_dtype)
        if prim is _P.convert_element_type_p and np.issubdtype(np.dtype(out_dtype), np.floating) and (
                is_float or dts <= {np.dtype(np.bool_), np.dtype(np.int32), np.dtype(np.int64)}):
            return np.asarray(vals[0]).astype(out_dtype)
    return None


def _const_bind(prim, params, vals: list, out_dtype) -> np.ndarray:
    """An elementwise primitive on constants: NumPy where it gives XLA's bits, else bound eagerly."""
    r = _numpy_const(prim, params, vals, out_dtype)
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
        if prim is _P.select_n_p and _is_const(es[0]):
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


_SCATTER_COMBINE: dict[Primitive, Primitive] = {
    _P.scatter_add_p: _P.add_p, _P.scatter_mul_p: _P.mul_p, _P.scatter_min_p: _P.min_p, _P.scatter_max_p: _P.max_p,
}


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


def single(e) -> np.ndarray:
    """One value (a ``(B,)`` vector or a scalar) as a 0-d element array."""
    o = _objarray(())
    o[()] = e
    return o


def _numpy_structural(prim: Primitive, params, args: list):
    """The common structural primitives on NumPy position arrays (no eager XLA compile per shape),
    or None for the others (then bound eagerly)."""
    a = np.asarray(args[0])
    if prim is _P.reshape_p and params.get("dimensions") is None:
        return [a.reshape(tuple(params["new_sizes"]))]
    if prim is _P.transpose_p:
        return [np.transpose(a, tuple(params["permutation"]))]
    if prim is _P.broadcast_in_dim_p:
        shape, bdims = tuple(params["shape"]), tuple(params["broadcast_dimensions"])
        expanded = a.reshape([a.shape[bdims.index(d)] if d in bdims else 1 for d in range(len(shape))])
        return [np.broadcast_to(expanded, shape)]
    if prim is _P.squeeze_p:
        return [np.squeeze(a, axis=tuple(params["dimensions"]))]
    if prim is _P.slice_p:
        strides = params.get("strides") or (1,) * a.ndim
        return [a[tuple(slice(lo, hi, st) for lo, hi, st in
                        zip(params["start_indices"], params["limit_indices"], strides))]]
    if prim is _P.rev_p:
        return [np.flip(a, axis=tuple(params["dimensions"]))]
    if prim is _P.concatenate_p:
        return [np.concatenate([np.asarray(x) for x in args], axis=params["dimension"])]
    if prim is _P.dynamic_slice_p:  # constant starts, clamped into range as XLA does
        sizes = tuple(params["slice_sizes"])
        starts = [int(np.clip(int(np.asarray(i)), 0, d - z)) for i, d, z in zip(args[1:], a.shape, sizes)]
        return [a[tuple(slice(st, st + z) for st, z in zip(starts, sizes))]]
    if prim is _P.copy_p:
        return [a]
    return None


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


_DYNAMIC: frozenset[Primitive] = frozenset([
    _P.gather_p, _P.scatter_p, _P.scatter_add_p, _P.scatter_mul_p, _P.scatter_min_p, _P.scatter_max_p,
    _P.dynamic_slice_p, _P.dynamic_update_slice_p,
])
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


def _sub_jaxprs(params) -> list[tuple[Any, Sequence]]:
    """Every sub-jaxpr an equation's params hold, as ``(jaxpr, consts)``: any param value (or item
    of a tuple/list value) that is a :class:`~jax.extend.core.ClosedJaxpr` or a
    :class:`~jax.extend.core.Jaxpr`, whatever the param's name."""
    out = []
    for value in params.values():
        for j in value if isinstance(value, (tuple, list)) else (value,):
            if isinstance(j, ClosedJaxpr):
                out.append((j.jaxpr, j.consts))
            elif isinstance(j, Jaxpr):
                out.append((j, ()))
    return out


def _call_body(eqn):
    """The one sub-jaxpr of a call equation (:data:`_CALLS`), or None."""
    if eqn.primitive not in _CALLS:
        return None
    subs = _sub_jaxprs(eqn.params)
    return subs[0] if len(subs) == 1 else None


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


def _private_primitives(*where: tuple[str, str]) -> list[Primitive]:
    """Primitive objects JAX 0.10.1 has no public name for (``reshard`` under a mesh, ``pvary`` in
    ``shard_map``, ``copy``): looked up by module and attribute, skipped where a JAX version lacks
    one (never by the primitive's string name)."""
    import importlib

    found = []
    for module, attr in where:
        try:
            prim = getattr(importlib.import_module(module), attr, None)
        except ImportError:  # pragma: no cover - a JAX without the module
            prim = None
        if isinstance(prim, Primitive):
            found.append(prim)
    return found


_IDENTITY: frozenset[Primitive] = frozenset(
    [_P.sharding_constraint_p, _P.device_put_p, lax.optimization_barrier_p]
    + _private_primitives(
        ("jax._src.pjit", "reshard_p"),
        ("jax._src.pjit", "layout_constraint_p"),
        ("jax._src.core", "pvary_p"),
        ("jax._src.lax.lax", "copy_p"),
    )
)
"""Primitives that only place, copy or annotate values (``device_put``, sharding and layout
constraints, ``reshard``, ``pvary``, ``copy``, barriers): identities on the elements of one shard."""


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


def handled_primitives() -> frozenset:
    """The primitives :func:`scalarize` evaluates on batched inputs (any primitive is evaluated as
    is when all its inputs are shared)."""
    return (_ELEMENTWISE | frozenset(_STRUCTURAL_DATA) | frozenset(_REDUCERS) | frozenset(_CUMULATIVE)
            | frozenset(_ARGEXT) | frozenset(_SCATTER_COMBINE) | _DYNAMIC | _CALLS | _IDENTITY
            | {_P.dot_general_p})


def primitives(fun: Callable, *args, with_operands: bool = False) -> frozenset:
    """Every primitive of ``fun``'s jaxpr on ``args`` (abstract values suffice), the bodies of
    calls included (as :func:`scalarize` inlines them); ``with_operands``: only those of equations
    that have operands (an equation without any, e.g. ``iota``, can never meet a batched input)."""
    found: set = set()

    def walk(jx):
        for eqn in jx.eqns:
            if eqn.invars or not with_operands:
                found.add(eqn.primitive)
            body = _call_body(eqn)
            if body is not None:
                walk(body[0])

    walk(jax.make_jaxpr(fun)(*args).jaxpr)
    return frozenset(found)


def unhandled(fun: Callable, *args) -> frozenset:
    """The primitives of ``fun`` (:func:`primitives`) that :func:`scalarize` could meet on a
    batched input and cannot evaluate there (empty: every equation runs scalarized whatever is
    batched)."""
    return primitives(fun, *args, with_operands=True) - handled_primitives()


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
            body = _call_body(eqn)
            if body is not None:
                walk(body[0])
            elif eqn.primitive not in _STRUCTURAL_DATA:
                total += sum(int(np.prod(v.aval.shape, dtype=int)) for v in eqn.outvars)

    walk(closed.jaxpr)
    return total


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
