"""The ``swarm`` chunk kernel: the closed loop with its agent axis kept as row blocks.

:func:`swarm_chunk` is :func:`jaxtvfc.engine._kernels.soa_chunk` with :mod:`jaxtvfc.engine._swarm`
in place of :mod:`jaxtvfc.engine._soa`: the same one-scenario step functions
(:func:`jaxtvfc._simulate.system_step`, :func:`jaxtvfc.metrics.metrics_step`,
:func:`jaxtvfc.metrics.finalize`), the same chunk layout (:func:`jaxtvfc.engine._twin.chunk_inputs`:
batch last, shared leaves unbatched), the twin as extra lanes, each step's noise drawn for the whole
chunk, only the running summaries carried; but every element is an ``(N, W)`` row block (agents by
lanes) rather than a ``(W,)`` vector per agent, so the compiled step has the size of one agent's.
"""

from __future__ import annotations

import functools
from typing import Optional

import jax
import jax.numpy as jnp
import jax.random as jr
import jax.tree_util as jtu
import numpy as np
from jax import lax

from jaxtvfc import attacks, metrics
from jaxtvfc._simulate import init_sim, init_system, system_step
from jaxtvfc.config import Config, Params
import jaxtvfc.engine._swarm as _sw
from jaxtvfc.engine._lanes import twin_width
from jaxtvfc.engine._spec import Kernel, finalize_metrics, init_metrics, metrics_step
from jaxtvfc.noise import draw_noise

__all__ = ["row_sizes", "swarm_chunk"]

def _shapes(tree, flags):
    return jtu.tree_map(lambda x, b: jax.ShapeDtypeStruct(x.shape[:-1] if b else x.shape, x.dtype), tree, flags)


def row_sizes(cfg: Config, like: Optional[Params] = None) -> frozenset:
    """The axis lengths kept whole as rows for ``cfg``: the agent and edge counts, or else the agent
    count alone if then no logical array of the step, its metrics, their initial states and the
    summaries has two axes of the row sizes (where both choices leave such arrays, the agent and
    edge counts: the first such axis of an array is its row axis, :mod:`jaxtvfc.engine._swarm`). ``like``: one scenario's Params (shapes suffice;
    default: :func:`jaxtvfc.defaults.default_params`)."""
    if like is None:
        from jaxtvfc.defaults import default_params

        like = default_params(cfg)
    p = jtu.tree_map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)), like)
    st = jax.eval_shape(lambda pp: init_sim(cfg, pp), p)
    z = jax.eval_shape(lambda: draw_noise(cfg, jr.key(0), jnp.zeros((), jnp.int32), p.x0.dtype))
    shapes: set = set()

    def walk(jx):
        for eqn in jx.eqns:
            shapes.update(tuple(getattr(v.aval, "shape", ())) for v in list(eqn.invars) + list(eqn.outvars))
            for value in eqn.params.values():
                for sub in value if isinstance(value, (tuple, list)) else (value,):
                    inner = getattr(sub, "jaxpr", sub)
                    if hasattr(inner, "eqns"):
                        walk(inner)

    def whole(pp, s, zz):
        new, out, alarm = system_step(cfg, pp, s.system, s.step, zz)
        m = metrics.metrics_step(cfg, pp, s.metrics, s.step, out.index, out.index, alarm, out.attack_active,
                                 out.diverged, out.position - out.desired)
        return new, init_sim(cfg, pp), metrics.finalize(cfg, pp, m, cfg.n_steps)

    walk(jax.make_jaxpr(whole)(p, st, z).jaxpr)
    for rows in ({cfg.n_agents, cfg.n_edges}, {cfg.n_agents}):
        if all(sum(d in rows for d in s) <= 1 for s in shapes):
            return frozenset(rows)
    return frozenset({cfg.n_agents, cfg.n_edges})


def _lane_params(cfg: Config, params: Params, twin_params: Params, batched: tuple, twin_batched: tuple,
                 batch: int, G: int, P: int, W: int, rows):
    """The attacked system's Params as rows (``batch`` lanes), and the lanes of the attacked system
    followed by the twin's (every attack field neutral, shared leaves one element)."""
    pe = Params._make([_sw.to_rows(x, b, batch, rows) for x, b in zip(params, batched)])
    if not G:
        return pe, pe
    te = Params._make([_sw.to_rows(x, b, G, rows) for x, b in zip(twin_params, twin_batched)])
    shapes = jtu.tree_map(lambda s: np.zeros(s.shape, s.dtype), _shapes(twin_params, Params(*twin_batched)))
    free = attacks.attack_free(shapes)  # host constants: no small program compiled
    te = Params._make([
        _sw.to_rows(np.asarray(getattr(free, f)), False, G, rows) if f in attacks.ATTACK_FIELDS
        else (pa if not (v or tv) else ta)
        for f, pa, ta, v, tv in zip(Params._fields, pe, te, batched, twin_batched)
    ])
    le = Params._make([_sw.concat_lanes(a, t, batch, G, P) for a, t in zip(pe, te)])
    return pe, le


@functools.partial(jax.jit, static_argnames=("spec",))
def swarm_chunk(spec: Kernel, params: Params, twin_params: Params, gidx, key):
    """One chunk of the ``swarm`` kernel: the ``Summary`` with a trailing batch axis. Arguments as
    :func:`jaxtvfc.engine._kernels.soa_chunk` (the twin as ``groups`` extra lanes, gathered by
    ``gidx`` under common noise, per variant otherwise; no twin skip). The metrics are the kernel
    description's (``_spec.init_metrics``, ``metrics_step``, ``finalize_metrics``)."""

    cfg, batch, groups, gather = spec.cfg, spec.batch, spec.groups, spec.gather
    batched, twin_batched, noise, draw, n_steps = spec.batched, spec.twin_batched, spec.noise, spec.draw, spec.n_steps
    dtype = params.x0.dtype
    if spec.fixed is not None:
        params, twin_params = spec.fixed.apply(params, twin_params)  # pyright: ignore[reportAttributeAccessIssue]
    rows = row_sizes(cfg, _shapes(params, Params(*batched)))
    G = groups if spec.twin_on else 0
    P, W = twin_width(batch, G) if spec.twin_on else (0, batch)
    pe, le = _lane_params(cfg, params, twin_params, batched, twin_batched, batch, G, P, W, rows)
    sys0, sys_meta = _sw.pack(_sw.rowize(lambda p: init_system(cfg, p), W, rows)(le), W, rows)
    met0, met_meta = _sw.pack(_sw.rowize(lambda p: init_metrics(spec, p), batch, rows)(pe), batch, rows)
    k0 = jnp.zeros((), jnp.int32)
    carry0 = (sys0, met0, k0, noise.draw(cfg, key, k0, draw))
    step = _sw.rowize(lambda p, s, kk, zz: system_step(cfg, p, s, kk, zz, spec.freeze), W, rows)
    met_step = _sw.rowize(
        lambda p, m, kk, i, r, a, act, dv, pos, des: metrics_step(spec, p, m, kk, i, r, a, act, dv, pos - des),
        batch, rows)

    def body(carry, _):
        sys_c, met_c, k, raw = carry
        z, zb = noise.sample(cfg, raw, batch, dtype)
        if zb and G:  # per-variant noise: the twin lanes are the variants' own twins (G == batch)
            z = jtu.tree_map(lambda x: jnp.concatenate([x, x] + ([x[..., -P:]] if P else []), axis=-1), z)
        ze = jtu.tree_map(lambda x: _sw.to_rows(x, zb, W, rows), z)
        ke = _sw.to_rows(k, False, W, rows)
        sys_new, out, alarm = step(le, _sw.unpack(sys_c, sys_meta), ke, ze)
        if G:
            idx = out.index[()]  # a (1, W) element: every lane differs
            ref = jnp.take(idx[0, batch:batch + G], gidx) if gather else idx[0, batch:batch + G]
            ref_e = _sw.to_rows(ref, True, batch, rows)
        else:
            ref_e = _sw.to_rows(jnp.ones((), dtype), False, batch, rows)
        att = [_sw.take_lanes(x, 0, batch)
               for x in (out.index, alarm, out.attack_active, out.diverged, out.position, out.desired)]
        met_new = met_step(pe, _sw.unpack(met_c, met_meta), ke, att[0], ref_e, *att[1:])
        return (_sw.repack(sys_new, sys_meta), _sw.repack(met_new, met_meta), k + 1,
                noise.draw(cfg, key, k + 1, draw)), None

    (_, met_c, _, _), _ = lax.scan(body, carry0, None, length=n_steps, unroll=spec.unroll)
    summ = _sw.rowize(lambda p, m: finalize_metrics(spec, p, m), batch, rows)(pe, _sw.unpack(met_c, met_meta))
    return jtu.tree_map(lambda e: _sw.from_rows(e, batch, rows), summ, is_leaf=lambda x: isinstance(x, _sw.Rows))
