"""The scalarizer's trace-time evaluation of constants with NumPy (``engine._soa_tables``): where
it answers, it gives XLA's bits; where NumPy would not, it declines (None) and the primitive is
bound eagerly. Each rule is checked against the primitive bound by JAX on the same inputs, edge
values included (signed zeros, NaN, infinities, integer overflow)."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from jaxtvfc.engine import _soa_tables as T

P = T._P
FLOATS = [0.0, -0.0, 1.5, -2.25, 3.0e38, -1.0e-30, np.inf, -np.inf, np.nan, 7.0, 1.0 / 3.0]
INTS = [0, 1, -1, 7, 2**31 - 1, -(2**31), 123456789]


def bits(x) -> np.ndarray:
    x = np.asarray(x)
    return x.view(np.dtype(f"u{x.dtype.itemsize}")) if x.dtype.kind == "f" else x


def eager(prim, params, vals, out_dtype):
    with jax.ensure_compile_time_eval():
        return np.asarray(prim.bind(*[jnp.asarray(v) for v in vals], **params)).astype(out_dtype)


def check(prim, params, vals, out_dtype):
    got = T._numpy_const(prim, params, vals, out_dtype)
    if got is not None:
        want = eager(prim, params, vals, out_dtype)
        np.testing.assert_array_equal(bits(got), bits(want), err_msg=f"{prim} {vals}")
    return got is not None


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_float_rules_give_xlas_bits_or_decline(dtype):
    answered = 0
    for a, b in itertools.product(FLOATS, FLOATS):
        va, vb = np.asarray(a, dtype), np.asarray(b, dtype)
        for prim in (P.max_p, P.min_p, P.add_p, P.mul_p, P.div_p):
            answered += check(prim, {}, [va, vb], dtype)
    for a in FLOATS:
        va = np.asarray(a, dtype)
        answered += check(P.is_finite_p, {}, [va], np.bool_)
        for y in (1, 2, 3, 5, 8, 13):
            answered += check(P.integer_pow_p, {"y": y}, [va], dtype)
    assert answered > 500
    # the declined cases: max / min of zeros of opposite signs, or with a NaN
    for prim in (P.max_p, P.min_p):
        assert T._numpy_const(prim, {}, [np.asarray(0.0, dtype), np.asarray(-0.0, dtype)], dtype) is None
        assert T._numpy_const(prim, {}, [np.asarray(np.nan, dtype), np.asarray(1.0, dtype)], dtype) is None
    assert T._numpy_const(P.integer_pow_p, {"y": -2}, [np.asarray(2.0, dtype)], dtype) is None


@pytest.mark.parametrize("dtype", [np.int32, np.int64])
def test_integer_arithmetic_wraps_as_xla_does(dtype):
    for a, b in itertools.product(INTS, INTS):
        for prim in (P.add_p, P.sub_p, P.mul_p):
            assert check(prim, {}, [np.asarray(a, dtype), np.asarray(b, dtype)], dtype)


def test_bool_conversions():
    for v in (True, False):
        for dt in (np.int32, np.float32, np.float64):
            params = dict(new_dtype=np.dtype(dt), weak_type=False, sharding=None)
            assert check(P.convert_element_type_p, params, [np.asarray(v)], dt)


def test_structural_stack_and_row_gathers_match_jax():
    a = np.arange(8, dtype=np.int64)
    rows = np.asarray([[0, 1, 5], [3, 3, 2]], np.int32)[..., None]
    jaxpr = jax.make_jaxpr(lambda x, i: x[i[..., 0]])(a, rows)
    eqn = next(e for e in jaxpr.eqns if e.primitive is P.gather_p)
    got = T._numpy_structural(P.gather_p, eqn.params, [a, rows])
    assert got is not None
    np.testing.assert_array_equal(got[0], a[rows[..., 0]])
    m = np.arange(12, dtype=np.int64).reshape(6, 2)
    jaxpr = jax.make_jaxpr(lambda x, i: x[i[..., 0]])(m, rows)
    eqn = next(e for e in jaxpr.eqns if e.primitive is P.gather_p)
    got = T._numpy_structural(P.gather_p, eqn.params, [m, rows])
    want = np.asarray(jax.jit(lambda x, i: x[i[..., 0]])(m, rows))
    np.testing.assert_array_equal(got[0], want)
    # an out-of-range index follows the gather's mode: left to XLA
    assert T._numpy_structural(P.gather_p, eqn.params, [m, np.full_like(rows, 9)]) is None
    # a gather of a column (not whole rows): left to XLA
    jaxpr = jax.make_jaxpr(lambda x, i: x[:, i[..., 0]])(m.T, rows)
    eqn = next(e for e in jaxpr.eqns if e.primitive is P.gather_p)
    assert T._numpy_structural(P.gather_p, eqn.params, [m.T, rows]) is None
    for axis in (0, 1):
        xs = [np.arange(3, dtype=np.int64) + 10 * k for k in range(4)]
        got = T._numpy_structural(lax.stack_p, {"axis": axis}, xs)
        np.testing.assert_array_equal(got[0], np.asarray(jnp.stack(xs, axis=axis)))
