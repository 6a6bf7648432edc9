r"""The one chunk pipeline of a sweep: rows -> padded inputs -> noise keys -> kernel -> table.

Both forms of a sweep run through it: :func:`jaxtvfc.sweep.run.run_sweep` (the summary kernel of
the batch engine, :func:`run_chunk`) and :func:`jaxtvfc.sensitivity.sweep_form.run_gradients`
(its own derivative kernel over the same :class:`ChunkInputs`, tabled by :func:`chunk_frame`).
So a derivative table's row describes exactly the run of the sweep table's row.

Rows and chunks. Group g with :math:`B_g` variants and D draws has :math:`D B_g` rows, ordered
draw-major (row r is draw :math:`\lfloor r / B_g \rfloor` of the group's variant
:math:`r \bmod B_g`). Chunks (:func:`chunk_plan`) are consecutive row ranges of at most K rows;
with ``common`` noise a chunk never spans two draws (:func:`segment`: one noise key per kernel
call). A group's last chunk is padded to the group's chunk size by repeating its last row (one
compiled kernel per group and chunk size; the padding rows are dropped from the table).

Noise keys (:func:`jaxtvfc.noise.draw_key`, :data:`jaxtvfc.noise.NOISE_MODES`) depend only on
(master seed, draw[, variant]), never on chunk size, group order, device count or executor:

* ``common``: draw d of every variant runs with :math:`k_d = \mathrm{fold\_in}(\mathrm{key}(seed), d)`
  (one key per chunk), so every row reproduces ``jaxtvfc.simulate(scenario, k_d)``;
* ``independent`` and ``hash``: row (v, d) has its own key
  :math:`k_{d,v} = \mathrm{fold\_in}(k_d, v)` (v the global variant index), drawn by threefry
  (``independent``: the draws of ``jaxtvfc.simulate(scenario, k_{d,v})``) or by the counter hash.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, NamedTuple, Optional

import numpy as np

import jaxtvfc.stability as stability
import jaxtvfc.sweep.store as store
from jaxtvfc.sweep.planner import Group, Plan, plan
from jaxtvfc.sweep.spec import SweepSpec

__all__ = [
    "ChunkInputs",
    "SweepContext",
    "batched_params",
    "chunk_frame",
    "chunk_inputs",
    "chunk_plan",
    "chunk_records",
    "metric_groups",
    "row_inputs",
    "row_keys",
    "run_chunk",
    "run_summary",
    "segment",
    "shared_params",
]


def segment(spec: SweepSpec, group: Group) -> int:
    """Rows a chunk may span: one draw of the group (``common`` noise) or all of it."""
    return group.size if spec.noise == "common" else group.size * spec.seeds


def chunk_plan(pl: Plan, chunk_size: int) -> list[dict]:
    """The chunks of a plan: ``{index, group, start, stop, size}`` (row range in the group's
    draw-major rows; ``size`` is the group's compiled chunk size, ``min(K, segment)``)."""
    out: list[dict] = []
    K = int(chunk_size)
    for g in pl.groups:
        seg = segment(pl.spec, g)
        kg = min(K, seg)
        total = g.size * pl.spec.seeds
        for s0 in range(0, total, seg):
            for a in range(s0, s0 + seg, kg):
                out.append(dict(index=len(out), group=g.index, start=a, stop=min(a + kg, s0 + seg), size=kg))
    return out


@dataclasses.dataclass
class SweepContext:
    """What a process needs to run chunks of one sweep: the plan, the chunk list and host copies
    of each group's Params (built once per process; a Dask worker keeps one per spec)."""

    spec: SweepSpec
    plan: Plan
    chunk_size: int
    chunks: list[dict]
    n_agents_max: int
    host: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def build(cls, spec: SweepSpec, chunk_size: int, pl: Optional[Plan] = None) -> "SweepContext":
        """Plan the spec (unless ``pl`` is given) and cut it into chunks."""
        pl = plan(spec) if pl is None else pl
        return cls(spec, pl, int(chunk_size), chunk_plan(pl, chunk_size),
                   max(g.config.n_agents for g in pl.groups))

    def host_params(self, g: Group) -> dict:
        """The group's Params leaves as NumPy arrays (cached)."""
        if g.index not in self.host:
            self.host[g.index] = {n: np.asarray(getattr(g.params, n)) for n in g.params._fields}
        return self.host[g.index]


class ChunkInputs(NamedTuple):
    """One chunk's kernel inputs, padded to the group's chunk size.

    Attributes:
        group: the structure group.
        size: the compiled chunk size K (rows after padding).
        local: ``(K,)`` the group-local variant index of each padded row.
        variants: ``(n,)`` global variant index of each real row.
        draws: ``(n,)`` draw of each real row.
        leaves: Params leaves as NumPy arrays: varying leaves ``(K, ...)``, shared ones as they are.
        key: one key (``common``: :math:`k_d`) or ``(K,)`` per-row keys.
        noise: the spec's noise mode.
    """

    group: Group
    size: int
    local: np.ndarray
    variants: np.ndarray
    draws: np.ndarray
    leaves: dict
    key: Any
    noise: str

    @property
    def n(self) -> int:
        """Rows of the chunk before padding."""
        return int(self.variants.shape[0])


def _pad(a: np.ndarray, n: int) -> np.ndarray:
    """Pad the leading axis to ``n`` by repeating the last entry."""
    return a if a.shape[0] == n else np.concatenate([a, np.repeat(a[-1:], n - a.shape[0], axis=0)])


def row_keys(spec: SweepSpec, draws, variants):
    """The noise key of each row (one key per row, also under ``common`` noise: :math:`k_d`)."""

    from jaxtvfc.noise import draw_key, master_key

    if spec.noise == "common":
        return draw_key(master_key(spec.seed), np.asarray(draws))
    return draw_key(master_key(spec.seed), np.asarray(draws), np.asarray(variants))


def row_inputs(ctx: SweepContext, g: Group, local, draws, size: Optional[int] = None, *,
               one_key: bool = False) -> ChunkInputs:
    """Kernel inputs of some rows of group ``g``: ``local`` (group-local variant indices) and
    ``draws``, padded to ``size`` rows (default: no padding).

    Args:
        ctx: the sweep's context.
        g: the group.
        local: ``(n,)`` group-local variant index of each row.
        draws: ``(n,)`` draw of each row.
        size: pad to this many rows by repeating the last.
        one_key: ``common`` noise and a single draw: one key :math:`k_d` for every row (else one
            key per row, :func:`row_keys`).
    """

    from jaxtvfc.noise import draw_key, master_key

    spec = ctx.spec
    local, draws = np.asarray(local, np.int64), np.asarray(draws, np.int64)
    variants = g.variants[local]
    K = local.shape[0] if size is None else int(size)
    padded = _pad(local, K)
    host = ctx.host_params(g)
    leaves = {n: (a[padded] if n in g.varying else a) for n, a in host.items()}
    if one_key:
        (d,) = np.unique(draws)
        key = draw_key(master_key(spec.seed), int(d))
    else:
        key = row_keys(spec, _pad(draws, K), _pad(variants, K))
    return ChunkInputs(g, K, padded, variants, draws, leaves, key, spec.noise)


def chunk_inputs(ctx: SweepContext, c: dict) -> ChunkInputs:
    """Chunk ``c``'s rows, Params leaves and noise key(s), padded to its compiled size (one key
    under ``common`` noise: a common-noise chunk spans one draw, :func:`segment`)."""
    g = ctx.plan.groups[c["group"]]
    r = np.arange(c["start"], c["stop"])
    return row_inputs(ctx, g, r % g.size, r // g.size, c["size"], one_key=ctx.spec.noise == "common")


def batched_params(inp: ChunkInputs):
    """The chunk's Params with every leaf batched (shared leaves broadcast to K rows), as host
    arrays in the precision's dtypes (what ``jnp.asarray`` would give, without a small compiled
    program per leaf before the kernel's own compile)."""
    import jax

    from jaxtvfc.params import Params

    K = inp.size
    leaves = {n: np.ascontiguousarray(a if n in inp.group.varying else np.broadcast_to(a, (K,) + a.shape),
                                      dtype=jax.dtypes.canonicalize_dtype(np.asarray(a).dtype))
              for n, a in inp.leaves.items()}
    return Params(**leaves)  # pyright: ignore[reportArgumentType]  (host arrays: engine.run takes them)


def shared_params(inp: ChunkInputs):
    """The chunk's Params with only the varying leaves batched (``vmap`` ``in_axes`` 0 / None)."""
    import jax.numpy as jnp

    from jaxtvfc.params import Params

    return Params(**{n: jnp.asarray(a) for n, a in inp.leaves.items()})


def _engine(spec: SweepSpec, g: Group) -> str:
    """The batch engine of a group, by the group's whole work (every row of every draw), not the
    chunk's: one engine for the group whatever the chunk size, so the table does not depend on it."""
    from jaxtvfc import engine

    return engine.choose_engine(g.config, work=float(g.size) * spec.seeds * g.config.n_agents * g.config.n_steps)


def metric_groups(spec: SweepSpec) -> tuple:
    """The metric groups a sweep of ``spec`` computes: those its ``metrics`` list and the table's
    flags (:data:`~jaxtvfc.sweep.store.ALWAYS`) need (:func:`jaxtvfc.metrics.groups_for`; the exact
    stability columns are computed on the host, after the kernel). One static selection, so one
    compiled kernel per selection."""
    from jaxtvfc import metrics

    return metrics.groups_for(spec.metrics + store.ALWAYS, stability.SWEEP_COLUMNS)


def run_summary(ctx: SweepContext, inp: ChunkInputs, devices: Optional[Sequence] = None,
                n_steps: Optional[int] = None) -> dict:
    """The batch engine's summaries of a chunk's K padded rows (Summary fields as NumPy arrays).

    A group's shared numbers are the same in every chunk: compiled in as constants (one compile
    per group, the branches on them resolved while tracing).
    Only the metric groups the spec's metrics (and the table's flags, :data:`~jaxtvfc.sweep.store.ALWAYS`)
    need are computed (:func:`jaxtvfc.metrics.groups_for`); the others' fields are NaN / False.
    """
    from jaxtvfc import engine

    g = inp.group
    summary = engine.run(g.config, batched_params(inp), inp.key, vary=g.varying, noise=inp.noise,
                         engine=engine.Engine(_engine(ctx.spec, g), bake_shared=True),
                         chunks=engine.Chunks(inp.size, devices), record=engine.Record(n_steps=n_steps),
                         metric_groups=metric_groups(ctx.spec)).summary
    return {k: np.asarray(v) for k, v in summary._asdict().items()}


def chunk_frame(ctx: SweepContext, inp: ChunkInputs, summary: dict, extra: Optional[dict] = None):
    """A chunk's table: ``variant, draw, group``, the spec's metric columns of the real rows of
    ``summary`` (:func:`jaxtvfc.sweep.store.summary_metric_columns`), then the ``extra`` columns.

    Args:
        ctx: the sweep's context.
        inp: the chunk's inputs.
        summary: Summary fields as arrays with at least ``inp.n`` rows (padding rows are dropped).
        extra: more columns, ``(inp.n,)`` arrays in order.
    """
    import pandas as pd

    g, n = inp.group, inp.n
    on = inp.leaves["attack_on"]
    on = on[:n] if "attack_on" in g.varying else np.broadcast_to(on, (n,) + on.shape)
    cols = store.summary_metric_columns({k: np.asarray(v)[:n] for k, v in summary.items()}, on, ctx.spec.metrics,
                                ctx.n_agents_max)
    # the exact stability reference of each row, where asked (host side: jaxtvfc.stability)
    cols.update(stability.sweep_columns(g.config, inp.leaves, n, g.varying, ctx.spec.metrics))
    frame = {"variant": inp.variants.astype(np.int64), "draw": inp.draws.astype(np.int64),
             "group": np.full(n, g.index, np.int64), **cols, **(extra or {})}
    return pd.DataFrame(frame)


def run_chunk(ctx: SweepContext, c: dict, devices: Optional[Sequence] = None):
    """Run chunk ``c`` of a sweep (one kernel call, sharded over ``devices``) and table it."""
    inp = chunk_inputs(ctx, c)
    return chunk_frame(ctx, inp, run_summary(ctx, inp, devices))


def chunk_records(ctx: SweepContext) -> list[dict]:
    """The chunk plan as the manifest records it: ``{index, group, start, stop}`` per chunk."""
    return [dict(index=c["index"], group=c["group"], start=c["start"], stop=c["stop"]) for c in ctx.chunks]
