"""The chunk kernels: one compiled call runs a chunk of variants and returns their summaries.

The one-scenario step functions (:func:`jaxtvfc._simulate.system_step`,
:func:`jaxtvfc._simulate.twin_step`, :func:`jaxtvfc.metrics.metrics_step`) stay the single source
of truth; a kernel evaluates them

* :func:`soa_chunk`: *scalarized* (:mod:`jaxtvfc.engine._soa`): every element of every small
  logical array its own ``(B,)`` vector, structural operations resolved at trace time,
  everything that depends on shared numbers alone computed once for the chunk, the scan carry a
  flat tuple of vectors (the layout measured fastest, ``docs/bench.md``);
* :func:`vmap_chunk`: ``jax.vmap`` (batch first inside), for structures so large that unrolling
  every element would explode the compile time.

Each takes one static argument, the chunk's :class:`~jaxtvfc.engine._spec.Kernel` description
(:func:`chunk` picks the kernel by its ``kind``), and the chunk laid out by
:func:`jaxtvfc.engine._twin.chunk_inputs` (batch last, shared leaves unbatched, the twin's groups)
with one key (``common`` noise) or the chunk's per-variant keys; time is a loop over steps, each
step's noise drawn for the whole chunk at once by the noise mode
(:mod:`jaxtvfc.engine._noise`), only the running summaries carried. With ``twin_skip`` the loop
has two phases: the attacked lanes alone up to the chunk's first attack onset (a dynamic bound:
onsets are Params numbers, so no recompile per onset), then the attacked system with its twin
(:func:`jaxtvfc.engine._twin.twin_skip_exact`). The metrics functions are called in one place,
:func:`~jaxtvfc.engine._spec.init_metrics`, :func:`~jaxtvfc.engine._spec.metrics_step` and
:func:`~jaxtvfc.engine._spec.finalize_metrics` (the summaries the description
asks for). :func:`trajectories` is ``jit(vmap(simulate_one))`` for runs that record trajectories.
"""

from __future__ import annotations

import functools
from typing import Optional

import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jax import lax

from jaxtvfc import attacks
from jaxtvfc._simulate import init_sim, init_system, simulate_one, system_step, twin_step
from jaxtvfc.config import Config, Params
import jaxtvfc.engine._soa as _soa
from jaxtvfc.engine._lanes import twin_width
from jaxtvfc.engine._spec import Kernel, finalize_metrics, init_metrics, metrics_step
from jaxtvfc.engine._swarm_chunk import swarm_chunk
from jaxtvfc.engine._twin import first_active

__all__ = ["cache_size", "chunk", "soa_chunk", "summary_shapes", "trajectories", "vmap_chunk"]


def summary_shapes(spec: Kernel, one: Params):
    """The Summary's shapes and dtypes for one scenario of abstract Params ``one`` (cheap)."""
    return jax.eval_shape(lambda p: finalize_metrics(spec, p, init_metrics(spec, p)), one)


def _loop(spec: Kernel, body, carry, dynamic: bool = False):
    """The steps from ``carry[2]`` to ``n_steps - 1`` of ``body``: a ``lax.scan`` over every step,
    or, from a ``dynamic`` first step (the twin's, after the first onset), a ``while_loop``."""
    if not dynamic:
        out, _ = lax.scan(lambda c, _: (body(c), None), carry, None, length=spec.n_steps, unroll=spec.unroll)
        return out
    return lax.while_loop(lambda c: c[2] < spec.n_steps, body, carry)


def _elements_of(tree, flags):
    return jtu.tree_map(lambda x, b: _soa.to_elements(x, b), tree, flags)


def _twin_lanes(spec: Kernel, params: Params, twin_params: Params, pe, G: int, P: int):
    """The scalarized step's Params: the attacked lanes ``pe`` and the twin's ``G`` lanes (the
    attack fields neutral constants, every leaf shared by both parts one element), padded by P."""
    batch = spec.batch
    te = _elements_of(twin_params, Params(*spec.twin_batched))
    shapes = jtu.tree_map(lambda x, v: np.zeros(x.shape[:-1] if v else x.shape, x.dtype),
                          twin_params, Params(*spec.twin_batched))
    free = attacks.attack_free(shapes)  # host constants: no small program compiled
    te = Params._make([
        _soa.constant(getattr(free, f)) if f in attacks.ATTACK_FIELDS
        else (pa if not (v or tv) else ta)
        for f, pa, ta, v, tv in zip(Params._fields, pe, te, spec.batched, spec.twin_batched)
    ])
    return Params._make([_soa.concat_lanes(a, t, batch, G, x.dtype, P) for a, t, x in zip(pe, te, params)])


@functools.partial(jax.jit, static_argnames=("spec",))
def soa_chunk(spec: Kernel, params: Params, twin_params: Params, gidx, key):
    """One chunk of the scalarized kernel: the ``Summary`` with a trailing batch axis.

    ``params``: batched leaves ``(..., batch)``, shared leaves unbatched. ``twin_params``: the
    twin's numbers, batched leaves ``(..., groups)`` (none when the chunk shares one twin); with
    ``spec.gather`` (common noise), ``gidx`` ``(batch,)`` maps each variant to its twin group
    (``groups >= 2``, the last group repeated if need be, :func:`~jaxtvfc.engine._twin.chunk_inputs`);
    otherwise the twin is per variant (``groups == batch``). ``spec.fixed``: the shared leaves as
    constants (:class:`~jaxtvfc.engine._twin.Fixed`), or None (traced).

    The twin runs as ``groups`` extra *lanes* of the attacked system's vectors: one scalarized
    program (:func:`jaxtvfc._simulate.system_step`) advances ``batch + groups`` closed loops, the
    last ``groups`` with every attack field neutral (:func:`jaxtvfc.attacks.attack_free`), so
    the twin costs ``groups / batch`` of a step and nothing to compile. An element equal in both
    parts stays shared (:func:`~jaxtvfc.engine._soa.concat_lanes`); the metrics then read the
    first ``batch`` lanes and the twin's index gathered from the others. Every lane is a vector
    element whatever the group count, so a sweep's numbers do not depend on how its chunks group
    (tested). With ``spec.twin_skip`` (a twin per variant) the attacked lanes run alone up to the
    chunk's first attack onset and the twin's lanes start there as copies of theirs.
    """
    cfg, batch = spec.cfg, spec.batch
    dtype = params.x0.dtype
    if spec.fixed is not None:
        params, twin_params = spec.fixed.apply(params, twin_params)  # pyright: ignore[reportAttributeAccessIssue]
    pe = _elements_of(params, Params(*spec.batched))
    G = spec.groups if spec.twin_on else 0
    P, W = twin_width(batch, G) if G else (0, batch)
    le = _twin_lanes(spec, params, twin_params, pe, G, P) if G else pe
    one = jax.eval_shape(lambda p: init_sim(cfg, p, spec.metric_groups), jtu.tree_map(
        lambda x, v: jax.ShapeDtypeStruct(x.shape[:-1] if v else x.shape, x.dtype), params, Params(*spec.batched)))
    met0, met_meta = _soa.pack(_soa.scalarize(lambda p: init_metrics(spec, p), batch)(pe), one.metrics, batch)
    met_step = _soa.scalarize(
        lambda p, m, kk, i, r, a, act, dv, pos, des: metrics_step(spec, p, m, kk, i, r, a, act, dv, pos - des),
        batch)

    def packed(lanes, width):  # the closed loops' initial carry over ``width`` lanes, and its layout
        return _soa.pack(_soa.scalarize(lambda p: init_system(cfg, p), width)(lanes), one.system, width)

    def body_for(lanes, width, with_twin, sys_meta):
        step = _soa.scalarize(lambda p, s, kk, zz: system_step(cfg, p, s, kk, zz, spec.freeze), width)

        def body(carry):
            sys_c, met_c, k, raw = carry
            z, zb = spec.noise.sample(cfg, raw, batch, dtype)
            if zb and with_twin:  # per-variant noise: the twin lanes are the variants' own twins (G == batch)
                z = jtu.tree_map(lambda x: jnp.concatenate([x, x] + ([x[..., -P:]] if P else []), axis=-1), z)
            ze = jtu.tree_map(lambda x: _soa.to_elements(x, zb), z)
            ke = _soa.to_elements(k, False)
            sys_new, out, alarm = step(lanes, _soa.unpack(sys_c, sys_meta), ke, ze)
            idx = out.index[()]
            if not with_twin:  # no twin (1), or before the first onset: the attacked index itself
                ref_e = _soa.single(idx) if G else _soa.to_elements(jnp.ones((), dtype), False)
            elif not _soa.is_batched(idx):  # (not reached: the twin lanes differ from the others)
                ref_e = _soa.single(idx)
            else:
                ref_e = _soa.single(jnp.take(idx[batch:batch + G], gidx) if spec.gather else idx[batch:batch + G])
            att = [_soa.take_lanes(x, 0, batch)
                   for x in (out.index, alarm, out.attack_active, out.diverged, out.position, out.desired)]
            met_new = met_step(pe, _soa.unpack(met_c, met_meta), ke, att[0], ref_e, *att[1:])
            return (_soa.repack(sys_new, sys_meta), _soa.repack(met_new, met_meta), k + 1,
                    spec.noise.draw(cfg, key, k + 1, spec.draw))

        return body

    k0 = jnp.zeros((), jnp.int32)
    raw0 = spec.noise.draw(cfg, key, k0, spec.draw)
    sys0, sys_meta = packed(le, W)
    if G and spec.twin_skip:
        sys1, meta1 = packed(pe, batch)
        carry = lax.while_loop(
            lambda c: (c[2] < spec.n_steps) & ~first_active(cfg, params, spec.batched, batch, c[2]),
            body_for(pe, batch, False, meta1), (sys1, met0, k0, raw0))
        # The twin's lanes start as copies of the attacked lanes (the same state, twin_skip_exact).
        wide = [jnp.concatenate([x, x] + ([jnp.repeat(x[-1:], P)] if P else [])) for x in carry[0]]
        _, met_c, _, _ = _loop(spec, body_for(le, W, True, sys_meta), (wide,) + carry[1:], dynamic=True)
    else:
        _, met_c, _, _ = _loop(spec, body_for(le, W, bool(G), sys_meta), (sys0, met0, k0, raw0))
    summ = _soa.scalarize(lambda p, m: finalize_metrics(spec, p, m), batch)(pe, _soa.unpack(met_c, met_meta))
    return jtu.tree_map(lambda e: _soa.from_elements(e, batch), summ, is_leaf=_soa.is_elements)


@functools.partial(jax.jit, static_argnames=("spec",))
def vmap_chunk(spec: Kernel, params: Params, twin_params: Params, gidx, key):
    """The same chunk as :func:`soa_chunk` with ``jax.vmap``: for large structures, where
    unrolling every element would explode the compile time. ``spec.layout``: the carried state's
    batch axis first (``"first"``, the engine) or last (``"last"``, ``in_axes=out_axes=-1``;
    compared in ``docs/bench.md``).

    Every ``vmap`` names its ``axis_size``: a chunk in which no number varies (a Monte Carlo run
    of one scenario under common noise) has no batched input at all, and its state is still one
    per variant."""
    cfg, batch = spec.cfg, spec.batch
    ax = 0 if spec.layout == "first" else -1
    dtype = params.x0.dtype
    pax = Params(*[-1 if v else None for v in spec.batched])  # pyright: ignore[reportArgumentType]
    tax = Params(*[-1 if v else None for v in spec.twin_batched])  # pyright: ignore[reportArgumentType]
    # The twin is vmapped over its groups (at least 2 under common noise,
    # :func:`~jaxtvfc.engine._twin.chunk_inputs`) or per variant, and its index gathered to the variants.
    n_twin = batch if spec.twin_per_variant else spec.groups
    state = jax.vmap(lambda p: init_sim(cfg, p, spec.metric_groups)._replace(twin=None, step=None), in_axes=(pax,),
                     out_axes=ax, axis_size=batch)(params)

    def attacked(st, k, z, zax, ref):  # the attacked system's step and its metrics
        rax = 0 if ref is not None and jnp.ndim(ref) == 1 else None

        def one(p, s, mm, zz, r):
            s, out, alarm = system_step(cfg, p, s, k, zz, spec.freeze)
            r = out.index if r is None else jnp.asarray(r, dtype)
            return s, metrics_step(spec, p, mm, k, out.index, r, alarm, out.attack_active, out.diverged,
                                    out.position - out.desired)

        sys_, m = jax.vmap(one, in_axes=(pax, ax, ax, zax, rax), out_axes=ax, axis_size=batch)(
            params, st.system, st.metrics, z, ref)
        return st._replace(system=sys_, metrics=m)

    def body(carry):
        st, tw, k, raw = carry
        z, zb = spec.noise.sample(cfg, raw, batch, dtype)
        zax = -1 if zb else None
        if tw is not None:
            tw, ref = jax.vmap(lambda p, s, zz: twin_step(cfg, p, s, k, zz, spec.freeze), in_axes=(tax, ax, zax),
                               out_axes=(ax, 0), axis_size=n_twin)(twin_params, tw, z)
            if spec.gather:
                ref = jnp.take(ref, gidx)
        else:
            ref = jnp.ones((), dtype) if not spec.twin_on else None  # None: the attacked index itself
        return attacked(st, k, z, zax, ref), tw, k + 1, spec.noise.draw(cfg, key, k + 1, spec.draw)

    k0 = jnp.zeros((), jnp.int32)
    raw0 = spec.noise.draw(cfg, key, k0, spec.draw)
    if spec.twin_on and spec.twin_skip:
        st, _, k1, raw1 = lax.while_loop(
            lambda c: (c[2] < spec.n_steps) & ~first_active(cfg, params, spec.batched, batch, c[2]),
            body, (state, None, k0, raw0))
        # The twin per variant starts as a copy of the attacked system (the same state, twin_skip_exact).
        final, _, _, _ = _loop(spec, body, (st, st.system, k1, raw1), dynamic=True)
    else:
        twin = None
        if spec.twin_on:
            twin = jax.vmap(lambda p: init_system(cfg, attacks.attack_free(p)), in_axes=(tax,), out_axes=ax,
                            axis_size=n_twin)(twin_params)
        final, _, _, _ = _loop(spec, body, (state, twin, k0, raw0))
    summ = jax.vmap(lambda p, m: finalize_metrics(spec, p, m), in_axes=(pax, ax), axis_size=batch)(params, final.metrics)
    return jtu.tree_map(lambda x: jnp.moveaxis(x, 0, -1), summ)


@functools.partial(jax.jit, static_argnames=("cfg", "record_every", "metric_groups"))
def trajectories(cfg: Config, params: Params, keys, record_every: int, metric_groups: Optional[tuple] = None):
    """``jit(vmap(simulate_one))`` over batch-first Params and ``(B,)`` keys (STYLE C12)."""
    return jax.vmap(lambda p, k: simulate_one(cfg, p, k, record_every, metric_groups), in_axes=(0, 0))(params, keys)


def chunk(spec: Kernel, params: Params, twin_params: Params, gidx, key):
    """Run one chunk on the kernel ``spec.kind`` names (asynchronously): the Summary, batch last."""
    if spec.kind == "swarm":
        return swarm_chunk(spec, params, twin_params, gidx, key)
    return (soa_chunk if spec.kind == "soa" else vmap_chunk)(spec, params, twin_params, gidx, key)


def cache_size() -> int:
    """Number of compiled chunk kernels (for no-recompile checks)."""
    return sum(f._cache_size() for f in (soa_chunk, vmap_chunk, swarm_chunk))  # pyright: ignore[reportAttributeAccessIssue]
