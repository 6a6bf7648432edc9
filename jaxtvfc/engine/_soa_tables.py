"""The primitive tables of the scalarized evaluators (:mod:`jaxtvfc.engine._soa`, :mod:`jaxtvfc.engine._swarm`).

Which primitives are elementwise, structural (their data operands' positions tracked), reductions,
calls, identities or indexing; the NumPy evaluation of constants and of position arrays (the same
bits as XLA where used); the sub-jaxprs of call equations; and the coverage queries
(:func:`handled_primitives`, :func:`primitives`, :func:`unhandled`). The tables are keyed by the
primitive objects themselves (``lax.add_p``, ...), so a name that a JAX release renames or drops
fails at import, not silently at run time.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Optional

import jax
import jax.extend.core.primitives as _prims
import numpy as np
from jax import lax
from jax.extend.core import ClosedJaxpr, Jaxpr, Primitive

from jaxtvfc.errors import JaxtvfcError

__all__ = ["UnsupportedPrimitiveError", "handled_primitives", "primitives", "unhandled"]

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
    known to give XLA's bits (then the primitive is evaluated eagerly).

    Subnormal floats, in or out, are left to XLA: its CPU code flushes them to zero (measured:
    float32 ``1.5 / 3e38`` is 0 in XLA, 5.0e-39 in NumPy; ``tests/test_soa_constants.py``)."""
    if any(_subnormal(v) for v in vals):
        return None
    r = _numpy_const_rule(prim, params, vals, out_dtype)
    return None if r is None or _subnormal(r) else r


def _subnormal(x) -> bool:
    x = np.asarray(x)
    if x.dtype.kind != "f":
        return False
    a = np.abs(x)
    return bool(np.any((a > 0) & (a < np.finfo(x.dtype).tiny)))


def _numpy_const_rule(prim: Primitive, params, vals: list, out_dtype):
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
        if prim is _P.convert_element_type_p and dts == {np.dtype(np.bool_)}:  # 0 / 1 in any dtype
            return np.asarray(vals[0]).astype(out_dtype)
        if prim in _NP_INT and len(dts) == 1 and np.issubdtype(next(iter(dts)), np.integer):
            # two's complement: wraps as XLA does
            return np.asarray(_NP_INT[prim](*[np.asarray(v) for v in vals], dtype=out_dtype))
        if prim is _P.is_finite_p and is_float:
            return np.asarray(np.isfinite(vals[0]), np.bool_)
        if prim in _NP_MINMAX and is_float and _minmax_exact(*vals):
            return np.asarray(_NP_MINMAX[prim](*vals), out_dtype)
        if prim is _P.integer_pow_p and is_float and int(params["y"]) > 0:
            return np.asarray(_integer_pow(np.asarray(vals[0]), int(params["y"])), out_dtype)
    return None


_NP_INT = {_P.add_p: np.add, _P.sub_p: np.subtract, _P.mul_p: np.multiply}
_NP_MINMAX = {_P.max_p: np.maximum, _P.min_p: np.minimum}


def _minmax_exact(a, b) -> bool:
    """NumPy's ``maximum`` / ``minimum`` give XLA's bits: no NaN, and no pair of zeros of opposite
    signs (XLA's ``max(0.0, -0.0)`` is ``0.0``, NumPy's ``-0.0``)."""
    a, b = np.asarray(a), np.asarray(b)
    if np.isnan(a).any() or np.isnan(b).any():
        return False
    return not np.any((a == 0) & (b == 0) & (np.signbit(a) != np.signbit(b)))


def _integer_pow(x: np.ndarray, y: int) -> Any:
    """``x ** y`` (``y >= 1``) by the products XLA's lowering of ``integer_pow`` makes (binary
    exponentiation, JAX's ``lax._integer_pow``), so the same roundings."""
    acc = None
    while y > 0:
        if y & 1:
            acc = x if acc is None else np.multiply(acc, x)
        y >>= 1
        if y > 0:
            x = np.multiply(x, x)
    return acc


_ADDS = frozenset([_P.add_p, _P.add_jaxvals_p])


def trivial_operand(prim: Primitive, consts: Sequence) -> Optional[int]:
    """The operand that *is* the result of a binary product or sum with a constant 0 or 1, or None.

    ``consts``: per operand, its constant value (a NumPy array, the whole element) or None where
    it is traced. The rules, each XLA's own or a product by zero:

    * ``x + 0``, ``0 + x``, ``x - 0`` -> ``x`` and ``x * 1``, ``1 * x`` -> ``x``: the identities
      XLA's algebraic simplifier applies itself to a constant operand (measured on this JAX:
      ``jit(lambda x: x + 0.0)(-0.0)`` is ``-0.0``, the sum folded away), so the bits are XLA's.
      ``x / 1`` -> ``x``: exact in IEEE arithmetic for every ``x`` (XLA keeps the division).
    * ``x * 0``, ``0 * x`` -> that constant 0: what XLA computes for every *finite* ``x``, up to
      the zero's sign (``x < 0`` gives ``-0`` in XLA), which any sum with a non-zero value drops;
      for a non-finite ``x`` XLA gives NaN (``tests/test_soa_constants.py`` pins both). A kernel's
      factors are finite while its run has not diverged (``_simulate._system_step`` checks the
      state every step and freezes it at the last finite one), so by reasoning a difference can
      only arise in a step in which a value overflows, and the bits agree with ``vmap`` (which
      keeps every product) on the whole engine matrix, measured by its bit-for-bit tests. This is
      what lets a zero coefficient cost nothing (an attack term the kind does not use, the
      off-diagonal entries of a diagonal gain): the product's other factor, and every operation
      only it needed, are dead and XLA drops them (``docs/bench.md``, "Round 4, fourth pass":
      733 -> 471 element-ops per agent-step on the headline kernel, float64).

    Integer operands follow the same rules (exact there); boolean ones are left alone.
    """
    if len(consts) != 2 or all(c is None for c in consts) or all(c is not None for c in consts):
        return None
    i = 0 if consts[0] is not None else 1
    c = np.asarray(consts[i])
    if c.dtype == np.bool_:
        return None
    zero, one = bool(np.all(c == 0)), bool(np.all(c == 1))
    if prim is _P.mul_p:
        return i if zero else (1 - i if one else None)
    if prim in _ADDS:
        return 1 - i if zero else None
    if prim is _P.sub_p:
        return 0 if zero and i == 1 else None
    if prim is _P.div_p:
        return 0 if one and i == 1 else None
    return None


def zero_quotient(prim: Primitive, consts: Sequence) -> Optional[np.ndarray]:
    """The constant a traced ``x`` divided by a constant infinity is, or None: ``x / inf`` ->
    ``+0``, ``x / -inf`` -> ``-0`` (``np.copysign(0, c)``, the divisor's shape).

    Like the product by zero (:func:`trivial_operand`): what XLA computes for every *finite* ``x``
    up to the zero's sign (XLA's is ``sign(x) * sign(c)``; for ``x >= 0`` they agree), NaN for a
    non-finite ``x`` (``tests/test_soa_constants.py`` pins both). It is what makes an infinite
    bound cost nothing: the actuator saturation :func:`jaxtvfc.dynamics.saturate` with its default
    ``u_max = inf`` divides the command by ``max(|u| / u_max, 1)``, which then folds to ``u / 1``
    -> ``u``, and the norm of the command is dead (``docs/bench.md``, "Round 4, fifth pass").
    A command is finite while its run has not diverged, so by reasoning a difference can only
    arise in the step in which it overflows (the state is non-finite from that step on either
    way, and the divergence flag reads only finiteness).
    """
    if prim is not _P.div_p or len(consts) != 2 or consts[0] is not None or consts[1] is None:
        return None
    c = np.asarray(consts[1])
    if not np.issubdtype(c.dtype, np.floating) or not bool(np.all(np.isinf(c))):
        return None
    return np.asarray(np.copysign(np.zeros_like(c), c))


def fold_binary(prim: Primitive, consts: Sequence) -> Optional[int | np.ndarray]:
    """What a binary equation with one constant operand folds to while scalarizing, or None: the
    index of the operand that is the result (:func:`trivial_operand`) or the constant result
    (:func:`zero_quotient`). ``consts``: per operand, its constant value or None where traced.
    Both element engines (:mod:`~jaxtvfc.engine._soa`, :mod:`~jaxtvfc.engine._swarm`) fold by this
    one rule and only lay its result out their own way."""
    z = zero_quotient(prim, consts)
    return z if z is not None else trivial_operand(prim, consts)


def _const_bind(prim, params, vals: list, out_dtype) -> np.ndarray:
    """An elementwise primitive on constants: NumPy where it gives XLA's bits, else bound eagerly."""
    r = _numpy_const(prim, params, vals, out_dtype)
    if r is None:
        with jax.ensure_compile_time_eval():
            r = prim.bind(*vals, **params)
    return np.asarray(r)
_SCATTER_COMBINE: dict[Primitive, Primitive] = {
    _P.scatter_add_p: _P.add_p, _P.scatter_mul_p: _P.mul_p, _P.scatter_min_p: _P.min_p, _P.scatter_max_p: _P.max_p,
}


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
    if prim is lax.stack_p:
        return [np.stack([np.asarray(x) for x in args], axis=params["axis"])]
    if prim is _P.gather_p:
        return _numpy_take(a, np.asarray(args[1]), params)
    return None


def _numpy_take(a: np.ndarray, idx: np.ndarray, params):
    """A gather that takes whole rows of the leading axis at constant in-range indices
    (``x[i]`` with an index array ``i``, the rows in the trailing axes), else None."""
    dn = params["dimension_numbers"]
    if (idx.ndim < 1 or idx.shape[-1] != 1 or a.ndim < 1 or tuple(dn.collapsed_slice_dims) != (0,)
            or tuple(dn.start_index_map) != (0,) or tuple(dn.operand_batching_dims)
            or tuple(dn.start_indices_batching_dims) or tuple(params["slice_sizes"]) != (1,) + a.shape[1:]
            or tuple(dn.offset_dims) != tuple(range(idx.ndim - 1, idx.ndim - 2 + a.ndim))):
        return None
    rows = idx[..., 0]
    if not np.issubdtype(rows.dtype, np.integer) or rows.size == 0 or rows.min() < 0 or rows.max() >= a.shape[0]:
        return None  # out-of-range indices follow the gather's mode: XLA's own rule
    return [a[rows]]
_DYNAMIC: frozenset[Primitive] = frozenset([
    _P.gather_p, _P.scatter_p, _P.scatter_add_p, _P.scatter_mul_p, _P.scatter_min_p, _P.scatter_max_p,
    _P.dynamic_slice_p, _P.dynamic_update_slice_p,
])
"""Indexing primitives whose indices may be traced (a ring buffer written at step k): evaluated on
arrays restacked from the elements, with the primitive's own batching rule over the trailing batch
axis, then split again."""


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
