"""The chunk kernels: one compiled call runs a chunk of variants and returns their summaries.

The one-scenario step functions (:func:`jaxtvfc._simulate.system_step`,
:func:`jaxtvfc._simulate.twin_step`, :func:`jaxtvfc._simulate.attacked_step`,
:func:`jaxtvfc.metrics.metrics_step`) stay the single source of truth; a kernel evaluates them

* :func:`soa_chunk`: *scalarized* (:mod:`jaxtvfc.engine._soa`): every element of every small
  logical array its own ``(B,)`` vector, structural operations resolved at trace time,
  everything that depends on shared numbers alone computed once for the chunk, the scan carry a
  flat tuple of vectors (the layout measured fastest, ``docs/bench.md``);
* :func:`vmap_chunk`: ``jax.vmap`` (batch first inside), for structures so large that unrolling
  every element would explode the compile time.

Both take the chunk laid out by :func:`jaxtvfc.engine._twin.chunk_inputs` (batch last, shared
leaves unbatched, the twin's groups) and one key (``common`` noise) or the chunk's per-variant
keys; time is a ``lax.scan``, each step's noise drawn for the whole chunk at once
(:mod:`jaxtvfc.noise`), only the running summaries carried. :func:`trajectories` is
``jit(vmap(simulate_one))`` for runs that record trajectories.
"""

from __future__ import annotations

import functools
from typing import Optional

import jax
import jax.numpy as jnp
import jax.tree_util as jtu
from jax import lax

from jaxtvfc import attacks, metrics
from jaxtvfc._simulate import attacked_step, init_sim, init_system, simulate_one, system_step, twin_step
from jaxtvfc.config import Config, Params
import jaxtvfc.engine._soa as _soa
from jaxtvfc.engine._batched import batch_size, pad_rows
from jaxtvfc.engine._lanes import stride_friendly, twin_width
from jaxtvfc.engine._twin import Fixed, chunk_inputs, noise_batched
from jaxtvfc.noise import _batch_draw, _batch_sample

__all__ = ["cache_size", "call_chunk", "soa_chunk", "trajectories", "vmap_chunk"]

_STATIC = ("cfg", "batch", "groups", "gather", "batched", "twin_batched", "noise", "draw", "n_steps", "unroll",
           "metric_groups")


def _elements_of(tree, flags):
    return jtu.tree_map(lambda x, b: _soa.to_elements(x, b), tree, flags)


@functools.partial(jax.jit, static_argnames=_STATIC + ("fixed",))
def soa_chunk(cfg: Config, params: Params, twin_params: Params, gidx, key, *, batch: int,
              groups: int, gather: bool, batched: tuple, twin_batched: tuple, noise: str, draw: tuple,
              n_steps: int, unroll: int, fixed: Optional[Fixed] = None, metric_groups: Optional[tuple] = None):
    """One chunk of the scalarized kernel: the ``Summary`` with a trailing batch axis (of the
    metric groups ``metric_groups``, :func:`jaxtvfc.metrics.selection`; None = every group).

    ``params``: batched leaves ``(..., batch)``, shared leaves unbatched. ``twin_params``: the
    twin's numbers, batched leaves ``(..., groups)`` (none when the chunk shares one twin); with
    ``gather`` (common noise), ``gidx`` ``(batch,)`` maps each variant to its twin group
    (``groups >= 2``, the last group repeated if need be, :func:`~jaxtvfc.engine._twin.chunk_inputs`);
    otherwise the twin is per variant (``groups == batch``). ``fixed``: the shared leaves as
    constants (:class:`~jaxtvfc.engine._twin.Fixed`), or None (traced).

    The twin runs as ``groups`` extra *lanes* of the attacked system's vectors: one scalarized
    program (:func:`jaxtvfc._simulate.system_step`) advances ``batch + groups`` closed loops, the
    last ``groups`` with every attack field neutral (:func:`jaxtvfc.attacks.attack_free`), so
    the twin costs ``groups / batch`` of a step and nothing to compile. An element equal in both
    parts stays shared (:func:`~jaxtvfc.engine._soa.concat_lanes`); the metrics then read the
    first ``batch`` lanes and the twin's index gathered from the others. Every lane is a vector
    element whatever the group count, so a sweep's numbers do not depend on how its chunks group
    (tested).
    """
    dtype = params.x0.dtype
    if fixed is not None:
        params, twin_params = fixed.apply(params, twin_params)
    pe = _elements_of(params, Params(*batched))
    twin_on = bool(cfg.reference_twin)
    G = groups if twin_on else 0
    P, W = twin_width(batch, G) if twin_on else (0, batch)
    if twin_on:
        # The twin's numbers: the attack fields neutral constants, every leaf shared by both
        # parts the attacked system's own element (one shared value, not two).
        te = _elements_of(twin_params, Params(*twin_batched))
        shapes = jtu.tree_map(lambda x, v: jnp.zeros(x.shape[:-1] if v else x.shape, x.dtype),
                              twin_params, Params(*twin_batched))
        with jax.ensure_compile_time_eval():
            free = attacks.attack_free(shapes)
        te = Params._make([
            _soa.constant(getattr(free, f)) if f in attacks.ATTACK_FIELDS
            else (pa if not (v or tv) else ta)
            for f, pa, ta, v, tv in zip(Params._fields, pe, te, batched, twin_batched)
        ])
        le = Params._make([_soa.concat_lanes(a, t, batch, G, x.dtype, P) for a, t, x in zip(pe, te, params)])
    else:
        le = pe
    one = jax.eval_shape(lambda p: init_sim(cfg, p, metric_groups), jtu.tree_map(
        lambda x, v: jax.ShapeDtypeStruct(x.shape[:-1] if v else x.shape, x.dtype), params, Params(*batched)))
    sys0, sys_meta = _soa.pack(_soa.scalarize(lambda p: init_system(cfg, p), W)(le), one.system, W)
    met0, met_meta = _soa.pack(_soa.scalarize(lambda p: metrics.init_metrics(cfg, p, metric_groups), batch)(pe),
                               one.metrics,
                               batch)
    k0 = jnp.zeros((), jnp.int32)
    carry0 = (sys0, met0, k0, _batch_draw(cfg, key, k0, noise, draw))

    step = _soa.scalarize(lambda p, s, kk, zz: system_step(cfg, p, s, kk, zz), W)
    met_step = _soa.scalarize(
        lambda p, m, kk, i, r, a, act, dv, pos, des: metrics.metrics_step(cfg, p, m, kk, i, r, a, act, dv,
                                                                           pos - des, metric_groups), batch)

    def body(carry, _):
        sys_c, met_c, k, raw = carry
        z, zb = _batch_sample(cfg, raw, batch, dtype, noise)
        if zb and G:  # per-variant noise: the twin lanes are the variants' own twins (G == batch)
            z = jtu.tree_map(lambda x: jnp.concatenate([x, x] + ([x[..., -P:]] if P else []), axis=-1), z)
        ze = jtu.tree_map(lambda x: _soa.to_elements(x, zb), z)
        ke = _soa.to_elements(k, False)
        sys_new, out, alarm = step(le, _soa.unpack(sys_c, sys_meta), ke, ze)
        if G:
            idx = out.index[()]
            if not _soa.is_batched(idx):  # (not reached: the twin lanes differ from the others)
                ref = idx
            elif gather:
                ref = jnp.take(idx[batch:batch + G], gidx)  # (groups,) -> (batch,)
            else:
                ref = idx[batch:batch + G]  # the twin per variant
            ref_e = _soa.single(ref)
        else:
            ref_e = _soa.to_elements(jnp.ones((), dtype), False)
        att = [_soa.take_lanes(x, 0, batch)
               for x in (out.index, alarm, out.attack_active, out.diverged, out.position, out.desired)]
        met_new = met_step(pe, _soa.unpack(met_c, met_meta), ke, att[0], ref_e, *att[1:])
        sys_c = _soa.repack(sys_new, sys_meta)
        met_c = _soa.repack(met_new, met_meta)
        return (sys_c, met_c, k + 1, _batch_draw(cfg, key, k + 1, noise, draw)), None

    (_, met_c, _, _), _ = lax.scan(body, carry0, None, length=n_steps, unroll=unroll)
    summ = _soa.scalarize(lambda p, m: metrics.finalize(cfg, p, m, n_steps, metric_groups), batch)(
        pe, _soa.unpack(met_c, met_meta))
    return jtu.tree_map(lambda e: _soa.from_elements(e, batch), summ, is_leaf=_soa.is_elements)


@functools.partial(jax.jit, static_argnames=_STATIC + ("layout",))
def vmap_chunk(cfg: Config, params: Params, twin_params: Params, gidx, key, *, batch: int, groups: int,
               gather: bool, batched: tuple, twin_batched: tuple, noise: str, draw: tuple, n_steps: int,
               unroll: int, layout: str = "first", metric_groups: Optional[tuple] = None):
    """The same chunk as :func:`soa_chunk` with ``jax.vmap``: for large structures, where
    unrolling every element would explode the compile time. ``layout``: the carried state's batch
    axis first (``"first"``, the engine) or last (``"last"``, ``in_axes=out_axes=-1``; compared in
    ``docs/bench.md``).

    Every ``vmap`` names its ``axis_size``: a chunk in which no number varies (a Monte Carlo run
    of one scenario under common noise) has no batched input at all, and its state is still one
    per variant."""
    ax = 0 if layout == "first" else -1
    dtype = params.x0.dtype
    pax = Params(*[-1 if v else None for v in batched])  # pyright: ignore[reportArgumentType]
    tax = Params(*[-1 if v else None for v in twin_batched])  # pyright: ignore[reportArgumentType]
    twin_on = bool(cfg.reference_twin)
    nb = noise_batched(cfg, noise)
    # The twin is vmapped over its groups (at least 2 under common noise,
    # :func:`~jaxtvfc.engine._twin.chunk_inputs`) or per variant, and its index gathered to the variants.
    n_twin = batch if nb else groups
    state = jax.vmap(lambda p: init_sim(cfg, p, metric_groups)._replace(twin=None, step=None), in_axes=(pax,),
                     out_axes=ax, axis_size=batch)(params)
    if twin_on:
        twin = jax.vmap(lambda p: init_system(cfg, attacks.attack_free(p)), in_axes=(tax,), out_axes=ax,
                        axis_size=n_twin)(twin_params)
    else:
        twin = None

    def body(carry, _):
        st, tw, k, raw = carry
        z, zb = _batch_sample(cfg, raw, batch, dtype, noise)
        zax = -1 if zb else None
        if twin_on:
            tw, ref = jax.vmap(lambda p, s, zz: twin_step(cfg, p, s, k, zz), in_axes=(tax, ax, zax),
                               out_axes=(ax, 0), axis_size=n_twin)(twin_params, tw, z)
            if gather:
                ref = jnp.take(ref, gidx)
        else:
            ref = jnp.ones((), dtype)
        rax = 0 if jnp.ndim(ref) == 1 else None
        sys_, m = jax.vmap(
            lambda p, s, mm, zz, r: attacked_step(cfg, p, s, mm, k, zz, r, metric_groups)[:2],
            in_axes=(pax, ax, ax, zax, rax), out_axes=ax, axis_size=batch,
        )(params, st.system, st.metrics, z, ref)
        return (st._replace(system=sys_, metrics=m), tw, k + 1, _batch_draw(cfg, key, k + 1, noise, draw)), None

    k0 = jnp.zeros((), jnp.int32)
    carry0 = (state, twin, k0, _batch_draw(cfg, key, k0, noise, draw))
    (final, _, _, _), _ = lax.scan(body, carry0, None, length=n_steps, unroll=unroll)
    summ = jax.vmap(lambda p, m: metrics.finalize(cfg, p, m, n_steps, metric_groups), in_axes=(pax, ax),
                    axis_size=batch)(params, final.metrics)
    return jtu.tree_map(lambda x: jnp.moveaxis(x, 0, -1), summ)


@functools.partial(jax.jit, static_argnames=("cfg", "record_every", "metric_groups"))
def trajectories(cfg: Config, params: Params, keys, record_every: int, metric_groups: Optional[tuple] = None):
    """``jit(vmap(simulate_one))`` over batch-first Params and ``(B,)`` keys (STYLE C12)."""
    return jax.vmap(lambda p, k: simulate_one(cfg, p, k, record_every, metric_groups), in_axes=(0, 0))(params, keys)


def cache_size() -> int:
    """Number of compiled chunk kernels (for no-recompile checks)."""
    return sum(f._cache_size() for f in (soa_chunk, vmap_chunk))  # pyright: ignore[reportAttributeAccessIssue]


def call_chunk(cfg: Config, p: Params, key, batched: tuple, noise: str, draw: tuple, n_steps: int,
               unroll: int = 1, engine: str = "soa", layout: str = "first", bake_shared: bool = False,
               metric_groups: Optional[tuple] = None):
    """Run one chunk of batch-first Params (and its key, or ``(B,)`` keys) on the default device
    (asynchronously): the Summary with a trailing batch axis. The scalarized engine runs it
    padded to :func:`~jaxtvfc.engine._lanes.stride_friendly` variants, as :func:`jaxtvfc.engine.run`
    does (the benchmark's entry to one kernel; ``layout`` picks the ``vmap`` kernel's carry layout)."""
    n = batch_size(p)
    m = stride_friendly(n, 3) if engine == "soa" else n
    p = pad_rows(p, m)
    if jnp.ndim(key) == 1:
        key = pad_rows(key, m)
    (pp, tp, gidx), (groups, gather, tbatched, fixed) = chunk_inputs(cfg, p, batched, noise,
                                                                      bake=bake_shared and engine == "soa")
    kw = dict(batch=m, groups=groups, gather=gather, batched=batched, twin_batched=tbatched, noise=noise,
              draw=draw, n_steps=n_steps, unroll=unroll, metric_groups=metrics.selection(metric_groups))
    if engine == "vmap":
        return vmap_chunk(cfg, pp, tp, gidx, key, layout=layout, **kw)
    out = soa_chunk(cfg, pp, tp, gidx, key, fixed=fixed, **kw)
    return out if m == n else jtu.tree_map(lambda x: x[..., :n], out)

