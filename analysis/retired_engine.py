r"""The retired batch engine, kept only so that the engine comparison of ``docs/bench.md`` can be
rerun (``jaxtvfc bench``, section "engines"). The library does not use it.

:func:`batch_last` evaluated the jaxpr of the one-scenario step with the batch as every value's
*trailing* axis (structural ops with the axis appended, elementwise ops broadcast); it relied on
JAX internals, supported no gradients, and fell back to each primitive's vmap rule on primitives it
did not know. :func:`fast_chunk` is the kernel that used it (the twin shared by the whole chunk
only when no non-attack number varied). It was replaced by the scalarized engine
(:mod:`jaxtvfc.engine._soa`, :func:`jaxtvfc.engine.batch.run_batch_fast`) after the measured comparison.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jax import lax

from jaxtvfc import attacks, metrics
from jaxtvfc.engine._soa import _sub_jaxpr
from jaxtvfc._simulate import SimState, init_sim, sim_step
from jaxtvfc.engine.batch import _noise_batched
from jaxtvfc.config import Config, Params
from jaxtvfc.noise import _batch_noise

# ----------------------------------------------------------------------------------------------
# Batch-last evaluation of a one-scenario function (structure of arrays).
#
# ``jax.vmap(f, in_axes=-1, out_axes=-1)`` is batch-last only at its boundary: the batching rule
# of nearly every primitive moves the batch axis to the front (``bdim_at_front``), so XLA receives
# a program full of transposes, lays most intermediates out batch-major and ends up with inner
# loops of length 2 (the spatial axis) instead of the batch. :func:`batch_last` evaluates the
# jaxpr of the *one-scenario* function with every batched value carrying its batch as the
# trailing axis: elementwise ops broadcast the unbatched operands, structural ops (slice, reshape,
# broadcast, reduce, gather with constant indices, ...) get the trailing axis appended to their
# parameters, and any other primitive falls back to its ordinary vmap rule. The library keeps
# describing one scenario (STYLE C9); the result equals ``vmap`` (tested) and every op of the step
# is a SIMD loop over the contiguous batch.
#
# Fences. XLA's CPU fusion happily fuses a transcendental producer into a consumer that
# broadcasts it, recomputing e.g. the sin/cos of the desired trajectory for every element of a
# (2, N, D, n, B) loop (measured: the largest single cost of the step). Optimization barriers do
# not stop this on CPU (they are expanded before fusion), so a value that was computed with a
# transcendental op and is about to be broadcast (or gathered) is passed through a
# ``lax.cond`` on a runtime-true predicate: a conditional is never fused, so its operand is
# materialized once and the loop reads it.

_ELEMENTWISE = frozenset(
    """abs acos acosh add add_any and asin asinh atan atan2 atanh cbrt ceil clamp conj copy copy_p
    cos cosh div eq erf erf_inv erfc exp exp2 expm1 floor ge gt imag integer_pow is_finite le lgamma
    log log1p logistic lt max min mul ne neg nextafter not or population_count pow real
    reduce_precision rem round rsqrt select_n shift_left shift_right_arithmetic
    shift_right_logical sign sin sinh sqrt square sub tan tanh xor""".split()
)
_EXPENSIVE = frozenset(
    """acos acosh asin asinh atan atan2 atanh cbrt cos cosh erf erf_inv erfc exp exp2 expm1 lgamma
    log log1p logistic pow rsqrt sin sinh sqrt tan tanh""".split()
)
_FENCE_GROWTH = 4  # fence a dirty value only when broadcasting multiplies its size by >= this
_SAME_AXES = frozenset(
    """reduce_sum reduce_max reduce_min reduce_prod reduce_and reduce_or reduce_xor argmax argmin
    squeeze stack unstack rev cumsum cumprod cummax cummin cumlogsumexp split""".split()
)
_CALLS = frozenset(
    """jit pjit closed_call core_call custom_jvp_call custom_vjp_call custom_vjp_call_jaxpr remat
    checkpoint""".split()
)


class _Val:
    """A value during batch-last evaluation: array, batched flag, and "dirty" (computed with a
    transcendental op since it was last materialized)."""

    __slots__ = ("x", "b", "dirty")

    def __init__(self, x, b: bool, dirty: bool = False):
        self.x, self.b, self.dirty = x, b, dirty


class _BL:
    """Evaluation context: batch size and the runtime-true fence predicate (None = no fences)."""

    def __init__(self, batch: int, pred):
        self.batch, self.pred = batch, pred
        self.n_fences = 0

    def fence(self, val: _Val):
        if self.pred is None or not val.dirty:
            return val.x
        x = val.x
        self.n_fences += 1
        out = lax.cond(self.pred, lambda v: v, lambda v: jnp.zeros_like(v), x)
        val.x, val.dirty = out, False  # later uses share the materialized value
        return out

    def broadcast(self, val: _Val, logical_shape, dtype):
        """An unbatched value (logical shape ``s`` or scalar) as a batched ``s + (B,)`` array."""
        x = jnp.asarray(self.fence(val), dtype)
        target = tuple(logical_shape) + (self.batch,)
        return lax.broadcast_in_dim(x, target, tuple(range(x.ndim)) if x.ndim else ())

    def promote(self, val: _Val, logical_shape):
        """A batched value (same, size-1-broadcastable or scalar logical shape) as ``s + (B,)``."""
        target = tuple(logical_shape) + (self.batch,)
        if val.x.shape == target:
            return val.x
        grow = np.prod(target) / max(1, np.prod(val.x.shape))
        x = self.fence(val) if grow >= _FENCE_GROWTH else val.x
        r = x.ndim - 1
        dims = tuple(range(r)) + (len(logical_shape),) if r == len(logical_shape) else (len(logical_shape),)
        return lax.broadcast_in_dim(x, target, dims)


def _bl_eqn(ctx: _BL, eqn, ins):
    """Evaluate one equation with some inputs batched (trailing axis); returns output values."""
    prim, params = eqn.primitive, eqn.params
    name = prim.name
    out_avals = [v.aval for v in eqn.outvars]
    multi = prim.multiple_results
    dirty = any(v.dirty for v in ins)
    B = ctx.batch

    def done(outs, d=dirty):
        outs = list(outs) if multi else [outs]
        return [_Val(o, True, d) for o in outs]

    if name in _CALLS:
        sub = _sub_jaxpr(params)
        if sub is not None:
            jaxpr, consts = sub
            n_in = len(jaxpr.invars)
            return _bl_eval(ctx, jaxpr, [_Val(c, False) for c in consts], ins[len(ins) - n_in:])
    if name in _ELEMENTWISE:
        logical = out_avals[0].shape
        args = [
            ctx.promote(v, logical) if v.b else ctx.broadcast(v, logical, a.aval.dtype)
            for v, a in zip(ins, eqn.invars)
        ]
        return done(prim.bind(*args, **params), dirty or name in _EXPENSIVE)
    if name in _SAME_AXES or name == "concatenate":
        args = [v.x if v.b else ctx.broadcast(v, a.aval.shape, a.aval.dtype) for v, a in zip(ins, eqn.invars)]
        return done(prim.bind(*args, **params))
    v0 = ins[0]
    x = v0.x
    if len(ins) == 1 and v0.b:
        if name == "broadcast_in_dim":
            shape = tuple(params["shape"])
            grow = np.prod(shape) / max(1, np.prod(eqn.invars[0].aval.shape))
            src = ctx.fence(v0) if grow >= _FENCE_GROWTH else x
            out = lax.broadcast_in_dim(src, shape + (B,), tuple(params["broadcast_dimensions"]) + (len(shape),))
            return done(out, v0.dirty)
        if name == "reshape" and params.get("dimensions") is None:
            return done(lax.reshape(x, tuple(params["new_sizes"]) + (B,)))
        if name == "slice":
            strides = params["strides"]
            out = lax.slice(
                x,
                tuple(params["start_indices"]) + (0,),
                tuple(params["limit_indices"]) + (B,),
                None if strides is None else tuple(strides) + (1,),
            )
            return done(out)
        if name == "transpose":
            perm = tuple(params["permutation"])
            return done(lax.transpose(x, perm + (len(perm),)))
        if name == "convert_element_type":
            return done(prim.bind(x, **params))
    if name == "gather" and v0.b and not ins[1].b:
        dn = params["dimension_numbers"]
        out_rank = len(out_avals[0].shape)
        new_dn = dn._replace(offset_dims=tuple(dn.offset_dims) + (out_rank,))
        new_params = dict(params, dimension_numbers=new_dn, slice_sizes=tuple(params["slice_sizes"]) + (B,))
        return done(prim.bind(ctx.fence(v0), ins[1].x, **new_params), False)
    if name == "pad" and v0.b and not ins[1].b:
        cfgp = tuple(params["padding_config"]) + ((0, 0, 0),)
        return done(lax.pad(x, ins[1].x, cfgp))
    # Fallback: the primitive's own vmap rule, batch axis moved back to the end.
    in_axes = [-1 if v.b else None for v in ins]
    bind_params = prim.get_bind_params(params)

    def call(*a):
        return prim.bind(*a, **bind_params)

    return done(jax.vmap(call, in_axes=in_axes, out_axes=-1)(*[v.x for v in ins]))


def _bl_unbatched(ctx: _BL, eqn, ins):
    """An equation with no batched input: evaluated as is (tracks dirtiness for fences)."""
    prim, params = eqn.primitive, eqn.params
    dirty = any(v.dirty for v in ins)
    if prim.name == "broadcast_in_dim" and dirty:
        if np.prod(params["shape"]) / max(1, np.prod(eqn.invars[0].aval.shape)) >= _FENCE_GROWTH:
            ins = [_Val(ctx.fence(ins[0]), False)]
            dirty = False
    if prim.name == "gather" and ins[0].dirty:
        ins = [_Val(ctx.fence(ins[0]), False)] + list(ins[1:])
        dirty = False
    out = prim.bind(*[v.x for v in ins], **prim.get_bind_params(params))
    outs = list(out) if prim.multiple_results else [out]
    d = dirty or prim.name in _EXPENSIVE
    if prim.name in _CALLS:
        d = True  # conservatively: the callee may contain transcendental ops
    return [_Val(o, False, d) for o in outs]


def _bl_eval(ctx: _BL, jaxpr, consts, args):
    """Interpret ``jaxpr`` on :class:`_Val` inputs; batched values carry a trailing batch axis."""
    from jax.extend.core import Literal

    env = {}

    def read(v):
        if isinstance(v, Literal):
            return _Val(v.val, False)
        return env[v]

    for v, c in zip(jaxpr.constvars, consts):
        env[v] = c
    for v, a in zip(jaxpr.invars, args):
        env[v] = a
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        outs = _bl_eqn(ctx, eqn, ins) if any(v.b for v in ins) else _bl_unbatched(ctx, eqn, ins)
        for v, o in zip(eqn.outvars, outs):
            env[v] = o
    return [read(v) for v in jaxpr.outvars]


def batch_last(fun, batch: int, in_batched, out_batched: Any = True, fence_pred=None):
    r"""Batch a one-scenario function over a *trailing* axis of size ``batch`` (SoA layout).

    Like ``jax.vmap(fun, in_axes=..., out_axes=-1)`` with the batch axis last, but without moving
    it to the front inside (see the comment above). Forward evaluation only: transform the result
    with ``jit``/``scan``, not with ``grad``.

    Args:
        fun: function of pytrees describing one scenario.
        batch: batch size B.
        in_batched: pytree prefix of the arguments (a tuple, one entry per positional argument) of
            bools: True where the leaf carries a trailing batch axis, False where it is shared by
            the whole batch.
        out_batched: pytree prefix of the outputs: True forces a trailing batch axis (broadcast if
            the value happens to be shared), False requires an unbatched output, None leaves each
            leaf as computed.
        fence_pred: a runtime boolean scalar that is True (e.g. a jit argument); when given,
            transcendental results are materialized before being broadcast (see "Fences").

    Returns:
        The batched function.
    """

    def wrapped(*args):
        flags = _prefix_flags(in_batched, args)
        flat, treedef = jtu.tree_flatten(args)
        logical = [
            jax.ShapeDtypeStruct(x.shape[:-1] if b else jnp.shape(x), jnp.result_type(x))
            for x, b in zip(flat, flags)
        ]
        closed, out_shape = jax.make_jaxpr(
            lambda *fl: fun(*jtu.tree_unflatten(treedef, fl)), return_shape=True
        )(*logical)
        ctx = _BL(batch, fence_pred)
        outs = _bl_eval(
            ctx, closed.jaxpr, [_Val(c, False) for c in closed.consts],
            [_Val(x, bool(b)) for x, b in zip(flat, flags)],
        )
        out_tree = jtu.tree_structure(out_shape)
        want = _prefix_flags(out_batched, jtu.tree_unflatten(out_tree, [o.x for o in outs]))
        final = []
        for o, w, aval in zip(outs, want, jtu.tree_leaves(out_shape)):
            if w is True and not o.b:
                final.append(ctx.broadcast(_Val(o.x, False), aval.shape, aval.dtype))
            elif w is False and o.b:
                raise ValueError("batch_last: an output declared unbatched depends on batched inputs")
            else:
                final.append(o.x)
        return jtu.tree_unflatten(out_tree, final)

    return wrapped


def _prefix_flags(prefix, tree):
    """Broadcast a pytree prefix of flags to one flag per leaf of ``tree``."""
    out = []

    def expand(p, t):
        out.extend([p] * len(jtu.tree_leaves(t)))

    jtu.tree_map(expand, prefix, tree, is_leaf=lambda x: x is None or isinstance(x, bool))
    return out


# ----------------------------------------------------------------------------------------------
# The kernel that used it.


def _twin_batched(cfg: Config, vary: tuple, noise: str) -> bool:
    """Whether the attack-free twin differs across the chunk (static, host-side).

    The twin runs with neutral attack fields (:func:`jaxtvfc.attacks.attack_free`), so it varies
    only with batched noise or a varying non-attack leaf. Otherwise (common random numbers and
    only attack numbers swept, the typical attack sweep) it is computed once per step for the
    whole chunk instead of once per variant.
    """
    if _noise_batched(cfg, noise):
        return True
    return any(v for name, v in zip(Params._fields, vary) if name not in attacks.ATTACK_FIELDS)


def _state_flags(cfg: Config, vary: tuple, noise: str) -> SimState:
    twin = _twin_batched(cfg, vary, noise) if cfg.reference_twin else None
    # A pytree of batching flags shaped like the state (flags, not arrays: hence the ignore).
    return SimState(True, twin, True, False)  # pyright: ignore[reportArgumentType]


@functools.partial(
    jax.jit, static_argnames=("cfg", "batch", "vary", "noise", "draw", "n_steps", "unroll")
)
def fast_chunk(cfg: Config, params: Params, key, live, *, batch: int, vary: tuple, noise: str,
                draw: tuple, n_steps: int, unroll: int):
    """One chunk of the fast kernel: ``Summary`` with a trailing batch axis.

    ``live`` is a runtime ``True`` (the predicate of the fences of :func:`batch_last`).
    """
    pflags = Params(*vary)
    dtype = params.x0.dtype
    flags = _state_flags(cfg, vary, noise)
    state = batch_last(lambda p: init_sim(cfg, p), batch, (pflags,), flags)(params)

    def body(st, _):
        z, zb = _batch_noise(cfg, key, st.step, batch, dtype, noise, draw)
        # Materialize the draws once (a conditional is never fused): otherwise XLA fuses the
        # generator into each consumer and regenerates the numbers there (twin included).
        z = lax.cond(live, lambda a: a, lambda a: jtu.tree_map(jnp.zeros_like, a), z)
        step = batch_last(
            lambda p, s, zz: sim_step(cfg, p, s, zz)[0], batch, (pflags, flags, zb), flags,
            fence_pred=live,
        )
        return step(params, st, z), None

    final, _ = lax.scan(body, state, None, length=n_steps, unroll=unroll)
    return batch_last(
        lambda p, m: metrics.finalize(cfg, p, m, n_steps), batch, (pflags, True), True
    )(params, final.metrics)


