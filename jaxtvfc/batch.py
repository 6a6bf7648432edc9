r"""The batch engine: the one place scenarios are vmapped (STYLE C12, H42).

Public surface:

* :func:`stack_params` / :func:`broadcast_params` build a batched :class:`~jaxtvfc.config.Params`
  (leading batch axis on every leaf); :func:`batch_size`, :func:`take` and :func:`seed_keys` go
  with them.
* :func:`run_batch` runs B scenarios sharing one Config under B noise keys: with trajectories,
  ``jit(vmap(simulate_one))`` with the batch axis first; in summary mode (``record_every=0``) the
  fast kernel below with per-variant keys (same numbers). Memory-bounded chunks; one compiled
  kernel per (Config, chunk size).
* :func:`run_batch_fast` is the fast kernel: batch as the *last* axis (structure of arrays,
  :func:`batch_last` around the one-scenario :func:`jaxtvfc.sim_step`), time scanned outside,
  each step's noise drawn for the whole chunk at once (:mod:`jaxtvfc.noise`, one of
  :data:`~jaxtvfc.noise.NOISE_MODES`), Params leaves equal across the batch and the attack-free
  twin shared, summaries carried in the scan, chunks that never recompile
  (:func:`fast_cache_size`).
* :func:`batch_last` evaluates a one-scenario function with the batch as every value's trailing
  axis (a jaxpr interpreter; forward only).

Tables of the results: :mod:`jaxtvfc.tables`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any, Optional, cast

import jax
import jax.numpy as jnp
import jax.random as jr
import jax.tree_util as jtu
import numpy as np
from jax import lax

from jaxtvfc import attacks, metrics
from jaxtvfc._simulate import SimResult, SimState, init_sim, sim_step, simulate_one
from jaxtvfc.config import Config, Params
from jaxtvfc.noise import NOISE_MODES, _batch_noise, drawn_channels

__all__ = [
    "SHARD_MIN_BATCH",
    "batch_last",
    "batch_size",
    "broadcast_params",
    "fast_cache_size",
    "run_batch",
    "run_batch_fast",
    "seed_keys",
    "stack_params",
    "take",
]


def stack_params(ps: Sequence[Params]) -> Params:
    """Stack Params of one Config on a new leading batch axis."""
    return jtu.tree_map(lambda *x: jnp.stack(x), *ps)


def broadcast_params(p: Params, batch: int) -> Params:
    """Repeat one Params ``batch`` times on a leading axis."""
    return jtu.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), p)


def batch_size(params: Params) -> int:
    """Leading-axis length of a batched Params."""
    return int(params.kappa_f.shape[0])


def take(tree, start: int, stop: int):
    """Slice every leaf's leading axis."""
    return jtu.tree_map(lambda x: x[start:stop], tree)


@functools.partial(jax.jit, static_argnames=("cfg", "record_every"))
def _vmapped(cfg: Config, params: Params, keys, record_every: int):
    return jax.vmap(lambda p, k: simulate_one(cfg, p, k, record_every), in_axes=(0, 0))(params, keys)


def seed_keys(seed: int, batch: int):
    """``batch`` independent keys split from ``jr.key(seed)``."""
    return jr.split(jr.key(seed), batch)


def run_batch(
    cfg: Config,
    params: Params,
    keys=None,
    *,
    seed: int = 0,
    record_every: int = 0,
    chunk_size: Optional[int] = None,
) -> SimResult:
    """Run a batch of scenarios (leading axis B on every Params leaf) under B keys.

    Args:
        cfg: shared static structure.
        params: batched Params.
        keys: ``(B,)`` PRNG keys (default: split from ``seed``).
        record_every: trajectory decimation (0 = summaries only, the sweep default).
        chunk_size: run at most this many scenarios per compiled call (memory bound); the last
            partial chunk is padded so that every call reuses one compiled kernel.

    Returns:
        :class:`~jaxtvfc.SimResult` with host (NumPy) arrays, batch axis first.
    """
    B = batch_size(params)
    if keys is None:
        keys = seed_keys(seed, B)
    if record_every == 0:
        # Summary mode: the fast batch-last kernel with each variant's own key (same numbers as
        # ``jit(vmap(simulate_one))``, tested).
        summary = run_batch_fast(cfg, params, keys, noise="independent", chunk_size=chunk_size)
        return SimResult(summary, None)
    chunk = B if chunk_size is None else max(1, min(int(chunk_size), B))
    outs = []
    for start in range(0, B, chunk):
        stop = min(start + chunk, B)
        p, k = take(params, start, stop), keys[start:stop]
        pad = chunk - (stop - start)
        if pad:
            p = jtu.tree_map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]), p)
            k = jnp.concatenate([k, jnp.repeat(k[-1:], pad, axis=0)])
        res = jax.device_get(_vmapped(cfg, p, k, record_every))
        outs.append(jtu.tree_map(lambda x: np.asarray(x)[: stop - start], res))
    return jtu.tree_map(lambda *x: np.concatenate(x), *outs)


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


def _bl_sub_jaxpr(params):
    for name in ("jaxpr", "call_jaxpr", "fun_jaxpr"):
        j = params.get(name)
        if j is None:
            continue
        if hasattr(j, "consts"):
            return j.jaxpr, j.consts
        if hasattr(j, "eqns"):
            return j, ()
    return None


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
        sub = _bl_sub_jaxpr(params)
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
# The fast batched kernel: batch last, batch-level RNG, summaries only, memory-bounded chunks.


def _varying_leaves(params: Params) -> tuple:
    """Per Params field, whether the batched leaf differs across the batch (host-side check).

    Leaves equal for every variant are passed to the kernel *unbatched*: they are read once per
    step instead of once per variant, and everything computed from them alone (e.g. the desired
    trajectory :math:`h(t), \\dot h, \\ddot h` when only attack numbers are swept) is computed once
    per step for the whole batch.
    """
    out = []
    for leaf in params:
        a = np.asarray(leaf)
        out.append(bool(a.shape[0] > 1 and not np.all(a == a[:1])))
    return tuple(out)


def _to_soa(params: Params, vary: tuple) -> Params:
    """Batch-first Params -> kernel layout: varying leaves batch-last, shared leaves unbatched."""
    return Params(*[
        jnp.moveaxis(jnp.asarray(x), 0, -1) if v else jnp.asarray(x)[0] for x, v in zip(params, vary)
    ])


def _noise_batched(cfg: Config, noise: str) -> bool:
    return bool(cfg.noise) and noise != "crn"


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
def _fast_chunk(cfg: Config, params: Params, key, live, *, batch: int, vary: tuple, noise: str,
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


SHARD_MIN_BATCH = 128
"""Smallest chunk that the default dispatch of :func:`run_batch_fast` shards over several local
devices: below it the split (a second compiled program, a cross-device gather of the summaries)
costs more than the second core gains (measured: ``docs/bench.md``, "Devices")."""


def _batch_spec(ndim: int):
    """PartitionSpec splitting a kernel array's *last* axis (the batch) over the mesh axis."""
    return jax.sharding.PartitionSpec(*([None] * (ndim - 1)), "batch")


_SHARDED: dict = {}  # static signature -> jitted sharded kernel


def _sharded_chunk(cfg: Config, devices: tuple, batch: int, vary: tuple, noise: str, draw: tuple,
                   n_steps: int, unroll: int):
    """The chunk kernel under ``jax.shard_map`` on a 1-D mesh over ``devices`` (batch axis).

    Every batched kernel array (varying Params leaves, the per-variant keys, the summaries)
    carries the batch as its last axis, which is split in ``len(devices)`` equal shards; shared
    leaves, a ``crn`` key and the fence predicate are replicated. Each device runs the
    one-device kernel on its shard: the same program as :func:`_fast_chunk` with
    ``batch / len(devices)``, so every variant's numbers are the same as unsharded. Built once
    per static signature.
    """
    sig = (cfg, devices, batch, vary, noise, draw, n_steps, unroll)
    if sig in _SHARDED:
        return _SHARDED[sig]
    mesh = jax.sharding.Mesh(np.asarray(devices, dtype=object), ("batch",))
    P = jax.sharding.PartitionSpec
    per = batch // len(devices)
    kernel = functools.partial(_fast_chunk, cfg, batch=per, vary=vary, noise=noise, draw=draw,
                               n_steps=n_steps, unroll=unroll)
    keys_batched = noise != "crn"

    def run(params, key, live):
        in_specs = (
            params._make([_batch_spec(jnp.ndim(x)) if v else P() for x, v in zip(params, vary)]),
            P("batch") if keys_batched else P(),
            P(),
        )
        shard_shape = lambda x, v: jax.ShapeDtypeStruct(  # noqa: E731
            x.shape[:-1] + (per,) if v else x.shape, x.dtype)
        shapes = jax.eval_shape(
            kernel, params._make([shard_shape(x, v) for x, v in zip(params, vary)]),
            shard_shape(key, keys_batched), live,
        )
        out_specs = jtu.tree_map(lambda s: _batch_spec(len(s.shape)), shapes)
        # check_vma=False: batch_last binds primitives directly, mixing shard-varying and
        # replicated operands without the ``pvary`` casts the check wants; every output is
        # per-shard by construction (the batch is the only sharded axis, nothing is reduced over it).
        return jax.shard_map(kernel, mesh=mesh, in_specs=in_specs, out_specs=out_specs,
                             check_vma=False)(params, key, live)

    _SHARDED[sig] = jax.jit(run)
    return _SHARDED[sig]


def fast_cache_size() -> int:
    """Number of compiled fast kernels (for no-recompile checks), sharded ones included."""
    n = _fast_chunk._cache_size()  # pyright: ignore[reportAttributeAccessIssue]
    return n + sum(f._cache_size() for f in _SHARDED.values())  # pyright: ignore[reportAttributeAccessIssue]


@functools.partial(jax.jit, static_argnames=("n",))
def _variant_keys(key, start, n: int):
    """``jr.fold_in(key, v)`` for the global variant indices ``v = start, ..., start + n - 1``."""
    idx = start + jnp.arange(n, dtype=jnp.uint32)
    return jax.vmap(jr.fold_in, in_axes=(None, 0))(key, idx)


def _shard_devices(devices: Optional[Sequence], chunk: int) -> list:
    """The devices a chunk of ``chunk`` variants runs on: ``devices`` as given, or by default
    every local device when the chunk has at least :data:`SHARD_MIN_BATCH` variants (else the
    first one)."""
    if devices is not None:
        devs = list(devices)
        if not devs:
            raise ValueError("devices: give at least one device (or None for the default)")
        return devs
    local = jax.local_devices()
    return list(local) if len(local) > 1 and chunk >= SHARD_MIN_BATCH else list(local[:1])


def run_batch_fast(
    cfg: Config,
    params,
    key=None,
    *,
    batch: Optional[int] = None,
    seed: int = 0,
    noise: str = "independent",
    rng_impl: Optional[str] = None,
    chunk_size: Optional[int] = None,
    n_steps: Optional[int] = None,
    vary: Optional[Sequence[str]] = None,
    unroll: int = 1,
    devices: Optional[Sequence] = None,
) -> metrics.Summary:
    r"""Summaries of a batch of scenarios with the fast structure-of-arrays kernel.

    Layout: inside the kernel every batched array carries the batch as its *last* axis (SoA) and
    each step of :func:`jaxtvfc.sim_step` is evaluated by :func:`batch_last`, so every
    operation is one vectorized loop over the batch; time is a ``lax.scan`` outside, and only the
    running summaries of :mod:`jaxtvfc.metrics` are carried (no trajectories: memory is
    O(chunk), not O(chunk x steps)).

    Noise (``noise``; the draws of :mod:`jaxtvfc.noise`):

    * ``"independent"`` (default): variant v has its own key, ``key_v = jr.fold_in(key, v)`` for
      its global index v (or ``key[v]`` when ``key`` holds ``(B,)`` keys), and sees exactly the
      noise ``jaxtvfc.simulate(..., key_v)`` sees. A variant's numbers are a pure function of
      (key, v, step): independent of chunk size, its position in a chunk, padding and devices.
    * ``"hash"``: like ``independent`` (same per-variant keys) but drawn by
      :func:`jaxtvfc.noise.hash_normals` (a counter-based integer hash instead of threefry:
      cheaper, not cryptographic, tails cut at ~5.3 sigma; no one-scenario counterpart).
    * ``"crn"``: common random numbers: every variant (in every chunk) sees the same noise,
      exactly the draws :func:`jaxtvfc.simulate` makes with ``key``. Variants are then *not*
      independent: their results are positively correlated, so differences between variants
      (e.g. mode A vs mode B, attack 1 vs attack 2) have a much lower variance than with
      independent noise (classic variance reduction), while a Monte Carlo average over the
      batch does not average noise at all (it is one noise realisation). Use it to compare
      variants; use independent noise (or several CRN seeds) to estimate distributions.

    ``rng_impl`` (e.g. ``"rbg"``) picks the key implementation when ``key`` is None.

    Devices: a chunk runs on one device, or sharded over several (``jax.shard_map``, a 1-D mesh
    over the batch axis, the chunk padded to a multiple of the device count): the tables are the
    same bit for bit (tested). On CPU the entry points create one host device per core
    (:mod:`jaxtvfc._devices`).

    Args:
        cfg: shared static structure.
        params: batched Params (leading batch axis), or a callable ``(start, stop) -> Params``
            batched over ``stop - start`` (then ``batch`` is required): chunks are built on
            demand, so host memory holds one chunk of inputs at a time.
        key: master PRNG key, or ``(B,)`` per-variant keys (``independent``/``hash`` only);
            default ``jr.key(seed)``.
        batch: total number of variants (required with a callable ``params``).
        seed: used when ``key`` is None.
        noise: one of :data:`~jaxtvfc.noise.NOISE_MODES` (``"independent"``, ``"hash"``,
            ``"crn"``).
        rng_impl: PRNG implementation for the default key (``None`` = JAX default, threefry).
        chunk_size: variants per compiled call (memory bound); the last chunk is padded so one
            compiled kernel serves every chunk. Default: the whole batch.
        n_steps: simulate this many steps instead of ``cfg.n_steps`` (benchmarks).
        vary: names of the Params leaves that differ across variants (default: detected from
            the data; with a callable ``params``, from the first chunk). Other leaves are shared.
        unroll: ``lax.scan`` unroll factor.
        devices: devices to shard every chunk over (default: all local devices when the chunk
            has at least :data:`SHARD_MIN_BATCH` variants and there are several, else the first
            local device).

    Returns:
        :class:`~jaxtvfc.metrics.Summary` of NumPy arrays, batch axis first.

    Raises:
        ValueError: unknown noise mode, missing ``batch``, per-variant keys with ``crn`` or of
            the wrong length, or a later chunk varying in a leaf declared shared.
    """
    if noise not in NOISE_MODES:
        raise ValueError(f"noise must be one of {NOISE_MODES}, got {noise!r}")
    get: Callable[[int, int], Params]
    if callable(params):
        if batch is None:
            raise ValueError("batch is required when params is a callable")
        B = int(batch)
        get = cast(Callable[[int, int], Params], params)
    else:
        B = batch_size(params)
        get = lambda a, b: take(params, a, b)  # noqa: E731
    steps = cfg.n_steps if n_steps is None else int(n_steps)
    chunk = B if chunk_size is None else max(1, min(int(chunk_size), B))
    if key is None:
        key = jr.key(seed, impl=rng_impl)
    if not jnp.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        raise ValueError("key: give a typed PRNG key (jax.random.key) or an array of them")
    per_key = jnp.ndim(key) == 1
    if per_key and noise == "crn":
        raise ValueError("key: noise 'crn' takes one key shared by the batch, got an array of keys")
    if per_key and key.shape[0] != B:
        raise ValueError(f"key: {key.shape[0]} per-variant keys for a batch of {B}")
    if jnp.ndim(key) > 1:
        raise ValueError(f"key: one key or a (B,) array of keys, got shape {key.shape}")
    first = get(0, min(chunk, B))
    if vary is None:
        vflags = _varying_leaves(first) if callable(params) else _varying_leaves(params)
    else:
        unknown = set(vary) - set(Params._fields)
        if unknown:
            raise ValueError(f"vary names unknown Params fields: {sorted(unknown)}")
        vflags = tuple(f in vary for f in Params._fields)
    draw = drawn_channels(cfg, first, vflags, noise)
    devs = _shard_devices(devices, chunk)
    # The compiled chunk: a multiple of the device count, at least 2 variants per device (with a
    # batch axis of size 1 XLA drops the axis and one summary rounds differently in the last bit,
    # measured: the padding keeps a variant's numbers the same for every chunk size).
    width = max(2, -(-chunk // len(devs))) * len(devs)
    if len(devs) > 1:
        kernel = _sharded_chunk(cfg, tuple(devs), width, vflags, noise, draw, steps, int(unroll))
        place = lambda x: x  # noqa: E731 - shard_map places the shards
    else:
        kernel = functools.partial(_fast_chunk, cfg, batch=width, vary=vflags, noise=noise, draw=draw,
                                   n_steps=steps, unroll=int(unroll))
        place = lambda x: jax.device_put(x, devs[0])  # noqa: E731
    outs, pending = [], []

    def collect(item):
        res, n_valid = item
        res = jax.device_get(res)
        outs.append(jtu.tree_map(lambda x: np.moveaxis(np.asarray(x), -1, 0)[:n_valid], res))

    for start in range(0, B, chunk):
        stop = min(start + chunk, B)
        p = first if start == 0 else get(start, stop)
        pad = width - (stop - start)
        if pad:
            p = jtu.tree_map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]), p)
        if start > 0:
            for f, v, leaf in zip(Params._fields, vflags, p):
                a = np.asarray(leaf)
                if not v and not np.all(a == np.asarray(getattr(first, f))[:1]):
                    raise ValueError(
                        f"Params leaf {f!r} was shared in the first chunk but differs later; "
                        "pass vary=[...] naming every swept leaf"
                    )
        if noise == "crn":
            k = key
        elif per_key:
            k = key[start:stop]
            if pad:
                k = jnp.concatenate([k, jnp.repeat(k[-1:], pad, axis=0)])
        else:
            # Padding slots get the keys of the indices past the chunk; their rows are dropped.
            k = _variant_keys(key, jnp.uint32(start), width)
        res = kernel(*place((_to_soa(p, vflags), k, jnp.asarray(True))))
        # Dispatch is asynchronous: at most two chunks are in flight, so host memory stays O(chunk).
        pending.append((res, stop - start))
        if len(pending) > 2:
            collect(pending.pop(0))
    for item in pending:
        collect(item)
    return jtu.tree_map(lambda *x: np.concatenate(x), *outs)
