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


# --- sums and products with a constant 0 or 1 (``trivial_operand``) ------------------------------


def _xla_with_constant(prim, c, x, c_first: bool, dtype):
    """XLA's compiled result of ``prim`` on a traced ``x`` and the constant ``c`` inlined (so that
    XLA's algebraic simplifier sees the constant, as it does in the kernel)."""
    cc = np.asarray(c, dtype)
    fn = jax.jit(lambda v: prim.bind(cc, v) if c_first else prim.bind(v, cc))
    return np.asarray(fn(jnp.asarray(x, dtype)))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_identities_are_xlas_own_folds_bit_for_bit(dtype):
    """``x + 0``, ``0 + x``, ``x - 0``, ``x * 1``, ``1 * x``, ``x / 1`` -> ``x``: on every edge value
    (signed zeros, NaN, infinities) the result is what XLA computes with the constant in the program."""
    cases = [(P.add_p, 0.0, True), (P.add_p, 0.0, False), (P.add_p, -0.0, True), (P.add_p, -0.0, False),
             (P.sub_p, 0.0, False), (P.sub_p, -0.0, False), (P.mul_p, 1.0, True), (P.mul_p, 1.0, False),
             (P.div_p, 1.0, False)]
    for prim, c, c_first in cases:
        consts = [np.asarray(c, dtype), None] if c_first else [None, np.asarray(c, dtype)]
        t = T.trivial_operand(prim, consts)
        assert t == (1 if c_first else 0), (prim, c, c_first)
        for x in FLOATS:
            want = _xla_with_constant(prim, c, x, c_first, dtype)
            np.testing.assert_array_equal(bits(np.asarray(x, dtype)), bits(want), err_msg=f"{prim} {c} {x}")


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_a_product_by_zero_is_the_zero_for_every_finite_factor(dtype):
    """``0 * x`` -> the constant zero: the value XLA computes for every finite ``x`` (the zero's sign
    aside, which a sum with any non-zero value drops); for a non-finite ``x`` XLA gives NaN, the
    documented difference (``trivial_operand``)."""
    for c_first in (True, False):
        consts = [np.asarray(0.0, dtype), None] if c_first else [None, np.asarray(0.0, dtype)]
        assert T.trivial_operand(P.mul_p, consts) == (0 if c_first else 1)
        for x in FLOATS:
            want = _xla_with_constant(P.mul_p, 0.0, x, c_first, dtype)
            if np.isfinite(x):
                assert want == 0
                # in a sum with a non-zero value the zero's sign is gone: a + 0*x == a, bit for bit
                for a in (1.5, -2.25, 3.0e38):
                    s = np.asarray(np.asarray(a, dtype) + want, dtype)
                    np.testing.assert_array_equal(bits(s), bits(np.asarray(a, dtype)))
            else:
                assert np.isnan(want)



@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_a_quotient_by_infinity_is_the_zero_for_every_finite_dividend(dtype):
    """``x / inf`` -> ``+0``, ``x / -inf`` -> ``-0``: XLA's value for every finite ``x`` (its sign
    too for ``x >= 0``, and gone in a sum with any non-zero value); for a non-finite ``x`` XLA
    gives NaN, the documented difference (``zero_quotient``)."""
    for c in (np.inf, -np.inf):
        z = T.zero_quotient(P.div_p, [None, np.asarray(c, dtype)])
        assert z is not None and z.dtype == dtype and z == 0 and np.signbit(z) == (c < 0)
        for x in FLOATS:
            want = _xla_with_constant(P.div_p, c, x, False, dtype)
            if not np.isfinite(x):
                assert np.isnan(want), (c, x)
                continue
            assert want == 0, (c, x)
            if not np.signbit(np.asarray(x, dtype)):
                np.testing.assert_array_equal(bits(z), bits(want), err_msg=f"{c} {x}")
            for a in (1.5, -2.25, 3.0e38):
                s = np.asarray(np.asarray(a, dtype) + want, dtype)
                np.testing.assert_array_equal(bits(np.asarray(np.asarray(a, dtype) + z, dtype)), bits(s))
    # a row of infinities of both signs: each entry's zero
    row = T.zero_quotient(P.div_p, [None, np.asarray([np.inf, -np.inf], dtype)])
    assert row is not None and list(np.signbit(row)) == [False, True]


def test_quotients_that_are_not_by_an_infinity_are_left_alone():
    for consts in ([np.asarray(np.inf), None],  # inf / x: not zero
                   [None, np.asarray(2.0)], [None, np.asarray([np.inf, 1.0])],  # a finite divisor in the row
                   [None, np.asarray(np.nan)], [None, None], [np.asarray(1.0), np.asarray(np.inf)],
                   [None, np.asarray(7, np.int32)]):
        assert T.zero_quotient(P.div_p, consts) is None, consts
    for prim in (P.mul_p, P.add_p, P.sub_p, P.max_p):
        assert T.zero_quotient(prim, [None, np.asarray(np.inf)]) is None, prim


def test_both_element_engines_fold_by_one_rule():
    """``fold_binary`` is the one folding rule of the ``soa`` and ``swarm`` engines: the operand's
    index where the other is an identity or a zero factor, the signed zero of a quotient by an
    infinity, None otherwise; and each engine lays that result out as its elements."""
    from jaxtvfc.engine import _soa, _swarm

    f = np.float64
    assert T.fold_binary(P.mul_p, [None, np.asarray(1.0, f)]) == 0
    assert T.fold_binary(P.add_p, [np.asarray(0.0, f), None]) == 1
    assert T.fold_binary(P.mul_p, [np.asarray(0.0, f), None]) == 0
    z = T.fold_binary(P.div_p, [None, np.asarray(-np.inf, f)])
    assert isinstance(z, np.ndarray) and z == 0.0 and np.signbit(z)
    for prim, consts in ((P.div_p, [None, np.asarray(2.0, f)]), (P.mul_p, [None, None]),
                         (P.max_p, [None, np.asarray(0.0, f)])):
        assert T.fold_binary(prim, consts) is None, prim
    x = jnp.arange(4.0)
    assert _soa._trivial([x, np.asarray(1.0, f)], np.float64, P.mul_p) is x
    row = _swarm._trivial([x[None, :], np.asarray([[np.inf], [-np.inf]], f)], np.float64, P.div_p)
    assert row.shape == (2, 1) and list(np.signbit(row[:, 0])) == [False, True]
    assert _soa._trivial([x, np.asarray(3.0, f)], np.float64, P.mul_p) is None


def test_an_infinite_bound_drops_the_norm_it_divides():
    """The actuator saturation ``u / max(|u| / u_max, 1)`` (``dynamics.saturate``), scalarized with
    ``u_max`` a constant: for ``u_max = 2`` the compiled program keeps the norm (its ``sqrt``), for
    ``u_max = inf`` nothing of it (the quotient folds to 0, the divisor to 1, ``u / 1`` to ``u``);
    both give the plain JAX function's values (bit for bit where it folds)."""
    from jaxtvfc import dynamics
    from jaxtvfc.engine import _soa

    us = jnp.asarray(np.random.default_rng(0).normal(size=(3, 2, 4)) * 3.0)  # (agents, space, lanes)
    for u_max, kept in [(2.0, True), (np.inf, False)]:
        def run(v, u_max=u_max):
            out = _soa.scalarize(dynamics.saturate, 4)(_soa.to_elements(v, True), _soa.constant(np.asarray(u_max)))
            return _soa.from_elements(out, 4)

        hlo = jax.jit(run).lower(us).compile().as_text()
        assert (" sqrt(" in hlo) == kept and (" divide(" in hlo) == kept, (u_max, hlo[-600:])
        want = jax.jit(jax.vmap(lambda v, u_max=u_max: dynamics.saturate(v, u_max), in_axes=-1, out_axes=-1))(us)
        if kept:  # XLA compiles the two programs' divisions alike up to the last bit (measured: 1 ulp)
            np.testing.assert_allclose(np.asarray(jax.jit(run)(us)), np.asarray(want), rtol=4e-16, atol=0)
        else:  # the fold: exactly the command
            np.testing.assert_array_equal(np.asarray(jax.jit(run)(us)), np.asarray(want))
            np.testing.assert_array_equal(np.asarray(jax.jit(run)(us)), np.asarray(us))

def test_other_operations_and_non_trivial_constants_are_left_alone():
    f = np.asarray(2.0)
    for prim, consts in [
        (P.mul_p, [f, None]), (P.add_p, [np.asarray(1.0), None]), (P.sub_p, [np.asarray(0.0), None]),
        (P.div_p, [np.asarray(1.0), None]), (P.max_p, [np.asarray(0.0), None]), (P.mul_p, [None, None]),
        (P.mul_p, [np.asarray(0.0), np.asarray(1.0)]), (P.and_p, [np.asarray(True), None]),
        (P.mul_p, [np.asarray([0.0, 1.0]), None]),
    ]:
        assert T.trivial_operand(prim, consts) is None, (prim, consts)
    # a row of constants folds when every entry is the neutral value (the swarm engine's rows)
    assert T.trivial_operand(P.mul_p, [None, np.zeros((3, 1))]) == 1
    assert T.trivial_operand(P.add_p, [np.zeros((3, 1)), None]) == 1
    assert T.trivial_operand(P.mul_p, [np.asarray(0, np.int32), None]) == 0


def test_a_zero_coefficient_removes_the_work_only_it_needed():
    """Scalarized with the coefficient baked in: ``c * expensive(x) + x`` compiles the expensive
    chain for ``c = 0.5`` and nothing of it for ``c = 0`` (the product's other factor is dead and
    XLA drops it); both give the plain JAX function's values."""
    from jaxtvfc.engine import _soa

    def fun(c, x):
        return c * jnp.tanh(jnp.exp(x) * 3.0 + jnp.sin(x)) + x

    xs = jnp.arange(4.0) - 1.5
    for c, kept in [(0.5, True), (0.0, False)]:
        def run(v, c=c):
            out = _soa.scalarize(fun, 4)(_soa.constant(np.asarray(c)), _soa.to_elements(v, True))
            return _soa.from_elements(out, 4)

        hlo = jax.jit(run).lower(xs).compile().as_text()
        assert (" tanh(" in hlo) == kept and (" exponential(" in hlo) == kept, (c, hlo[-600:])
        np.testing.assert_array_equal(np.asarray(jax.jit(run)(xs)), np.asarray(fun(c, xs)))
