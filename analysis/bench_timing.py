"""How the bench times: JAX's own compile clock, pinning to one core, and the kernel's rate.

Every JAX row is timed through public entry points: the sweep path
(:func:`jaxtvfc.sweep.run.run_chunks`) for the headline, :func:`jaxtvfc.engine.run` with the
options the sweep passes (:func:`kernel_rate`) or with another engine (:func:`engine_rate`)
for the rows beside it.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import time
from collections.abc import Callable, Sequence
from typing import Any, Optional

import numpy as np

COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  "/jax/core/compile/backend_compile_duration")
"""The ``jax.monitoring`` duration events that count as compile time."""


class CompileClock:
    """Seconds JAX reports spending on tracing, lowering and compiling (``jax.monitoring``).

    The events nest (the scalarized engine traces the one-scenario step inside the kernel's own
    trace, ``shard_map`` traces inside ``jit``): each is kept as the interval that ended when it
    was reported, and the total is the length of their union, so nested time counts once.
    """

    def __init__(self):
        self.spans: list = []
        self.registered = False

    def __call__(self, event, duration_secs, **kwargs):
        del kwargs
        if event in COMPILE_EVENTS:
            end = time.perf_counter()
            self.spans.append((end - float(duration_secs), end))

    @property
    def total(self) -> float:
        """Seconds covered by the union of the reported intervals."""
        out, reach = 0.0, -np.inf
        for a, b in sorted(self.spans):
            if b > reach:
                out += b - max(a, reach)
                reach = b
        return out

    def register(self):
        """Listen to ``jax.monitoring`` (once)."""
        if not self.registered:
            import jax

            jax.monitoring.register_event_duration_secs_listener(self)
            self.registered = True


_CLOCK = CompileClock()


@contextlib.contextmanager
def one_core():
    """Every thread of this process on one core (the first this process may use), the affinity
    restored afterwards; yields the core, or None where affinity cannot be set (not Linux).

    XLA's CPU runtime runs one device's independent fused loops on the process's thread pool, so
    a 1-device run otherwise uses part of every core (the yardstick reports 1.9 cores used):
    pinned, "1 device" means one core, and the 2-device / 1-device ratio is scaling per core.
    """
    try:
        allowed = os.sched_getaffinity(0)
        tasks = os.listdir("/proc/self/task")
    except (AttributeError, OSError):
        yield None
        return
    core = min(allowed)
    for t in tasks:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(int(t), {core})
    try:
        yield core
    finally:
        for t in os.listdir("/proc/self/task"):  # threads started meanwhile inherited the pin
            with contextlib.suppress(OSError):
                os.sched_setaffinity(int(t), allowed)


def pin_child_to_one_core() -> None:
    """A subprocess's ``preexec_fn``: the child on one core, before it starts any thread."""
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def timed(fn: Callable[[], Any]) -> tuple[Any, float, float]:
    """``(fn(), wall seconds, of which compiling)``; ``fn`` must return host data (synchronous)."""
    _CLOCK.register()
    c0, t0 = _CLOCK.total, time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0, _CLOCK.total - c0


def steps_for(P: dict, work_per_step: int | float, guess_rate: int | float) -> int:
    """Steps for about ``P["target_s"]`` seconds at ``guess_rate``, clipped to the preset's range."""
    return int(np.clip(P["target_s"] * guess_rate / max(work_per_step, 1.0), P["min_steps"], P["max_steps"]))


def chunk_params(g, B: int):
    """Batched Params of ``B`` variants of group ``g`` (its variants repeated in order), laid out
    as the sweep lays out a chunk: varying leaves indexed, shared leaves broadcast."""
    import jax.numpy as jnp

    from jaxtvfc.params import Params

    local = np.arange(B) % g.size
    leaves = {}
    for name in Params._fields:
        a = np.asarray(getattr(g.params, name))
        leaves[name] = jnp.asarray(a[local] if name in g.varying else np.broadcast_to(a, (B,) + a.shape))
    return Params(**leaves)


def noise_keys(spec, draw: int, B: int, noise: str):
    """The sweep's noise keys of draw ``draw`` (:func:`jaxtvfc.noise.draw_key`, the one key rule):
    one key (common), or one per variant."""
    import jax.random as jr

    from jaxtvfc.noise import draw_key

    if noise == "common":
        return draw_key(jr.key(spec.seed), draw)
    return draw_key(jr.key(spec.seed), draw, np.arange(B))


def digest(summary) -> str:
    """A short hash of every field of a summary (bit-identity checks across runs)."""
    return hashlib.sha256(b"".join(np.ascontiguousarray(np.asarray(x)).tobytes() for x in summary)).hexdigest()[:16]


class _TimedCall:
    """A compiled call ready to time (:class:`KernelCall`, :class:`NoiseCall`): a subclass sets
    ``_call`` (host data out), ``N``, ``B``, ``n_steps`` and calls :meth:`_compile`; :meth:`time`
    makes one timed call, :meth:`row` gives the fastest's rate (``timeit``'s rule, as the yardstick
    takes its best clean repetition), their count and spread (slowest / fastest)."""

    _call: Callable[[], Any]
    N: int
    B: int
    n_steps: int

    def _compile(self, first: Callable[[], Any]) -> None:
        _, _, self.compile_s = timed(first)
        self.walls: list = []
        self.recompile_s = 0.0
        self.out = None

    def time(self) -> float:
        """One timed call; its wall seconds, also kept in :attr:`walls`."""
        out, wall, again = timed(self._call)
        self.out, self.recompile_s = out, self.recompile_s + again
        self.walls.append(wall - again)  # a later call compiles nothing (cached); if it did, it is not run time
        return self.walls[-1]

    def rate(self, wall: float) -> float:
        """Agent-steps/s of a call that took ``wall`` seconds (for :class:`NoiseCall`: of the
        kernel whose draws took that long)."""
        return self.B * self.N * self.n_steps / wall

    def row(self) -> dict:
        """The row of the timed calls so far (raises before the first)."""
        if not self.walls or self.out is None:
            raise RuntimeError(f"{type(self).__name__}.row: no timed call yet (call .time() first)")
        wall = min(self.walls)
        return dict(N=self.N, B=self.B, n_steps=self.n_steps, wall_s=wall, compile_s=self.compile_s,
                    agent_steps_per_s=self.rate(wall), reps=len(self.walls), spread=max(self.walls) / wall,
                    recompile_s=self.recompile_s)


class KernelCall(_TimedCall):
    """The sweep's kernel on ``B`` variants of group ``g`` for ``steps`` steps, compiled and ready
    to time: constructing it makes the first call (draw 0: it compiles, :attr:`compile_s`);
    :meth:`time` makes one timed call on draw 1 (the same compiled kernel) and :meth:`row` turns
    the timed calls into a row, its rate from the fastest of them. The kernel is the one
    ``jaxtvfc sweep`` runs for ``spec``: its engine, the shared numbers baked in, and only the
    metric groups the spec's ``metrics`` need (:func:`jaxtvfc.sweep.pipeline.metric_groups`).

    Several prepared kernels can be timed in turn (:func:`alternate`), so that a ratio of two
    rates is measured side by side, round by round, rather than minutes apart."""

    def __init__(self, spec, g, B: int, steps: int, noise: str):
        from jaxtvfc import engine
        from jaxtvfc.sweep.pipeline import metric_groups

        params = chunk_params(g, B)
        groups = metric_groups(spec)
        eng = engine.Engine(engine.choose_engine(g.config), bake_shared=True)  # a full-length run's engine, baked

        def call(draw):
            return engine.run(g.config, params, noise_keys(spec, draw, B, noise), vary=g.varying, noise=noise,
                              engine=eng, chunks=B, record=engine.Record(n_steps=steps), metric_groups=groups).summary

        self._call = lambda: call(1)  # timed calls: draw 1, the same compiled kernel
        self.N, self.B, self.n_steps = g.config.n_agents, B, steps
        self._compile(lambda: call(0))

    def row(self) -> dict:
        """The row of the timed calls so far, with the summary's dtype and digest."""
        r, out = super().row(), self.out
        assert out is not None  # super().row() raises before the first timed call
        return dict(r, out_dtype=str(np.asarray(out.restoration).dtype), digest=digest(out))


class NoiseCall(_TimedCall):
    """The draws of :class:`KernelCall` ``(spec, g, B, steps, noise)`` alone: the same keys (draw 1),
    the same drawn channels (the noise mode's :meth:`~jaxtvfc.engine.NoiseMode.drawn` on the
    group's Params and varying fields, as the engine asks it), drawn one step ahead and carried as
    the kernels carry them, each step's standard normals summed per variant (so none is dead), on
    the devices the kernel's chunk is sharded over. Timed beside the kernel (:func:`alternate`), the
    ratio of the two rates is the share of the kernel's time the draws alone take (measured, not
    counted). The device rule is the engine's (every local device from ``SHARD_MIN_BATCH``
    variants on), where ``B`` divides evenly (the kernel pads; this does not)."""

    def __init__(self, spec, g, B: int, steps: int, noise: str):
        import jax
        import jax.numpy as jnp
        import jax.random as jr
        from jax import lax
        from jax.sharding import Mesh, PartitionSpec

        from jaxtvfc import engine
        from jaxtvfc.params import Params

        cfg, mode = g.config, engine.as_noise(noise)
        if not mode.per_variant:
            raise ValueError(f"NoiseCall: noise must be a per-variant mode (one key per variant), got {noise!r}")
        drawn = mode.drawn(cfg, g.params, tuple(f in g.varying for f in Params._fields))
        dtype = jnp.result_type(float)
        devs = jax.local_devices() if B >= engine.SHARD_MIN_BATCH and B % jax.local_device_count() == 0 \
            else jax.local_devices()[:1]

        def draws(keys):
            b = keys.shape[0]

            def body(c, k):
                acc, raw = c
                z, _ = mode.sample(cfg, raw, b, dtype)
                acc = acc + sum(jnp.sum(x, axis=tuple(range(x.ndim - 1))) for x in jax.tree_util.tree_leaves(z))
                return (acc, mode.draw(cfg, keys, k + 1, drawn)), None

            acc0 = (jr.key_data(keys)[:, 0] * 0).astype(dtype)  # per shard, as the keys
            raw0 = mode.draw(cfg, keys, jnp.int32(0), drawn)
            return lax.scan(body, (acc0, raw0), jnp.arange(steps, dtype=jnp.int32))[0][0]

        mesh = Mesh(np.array(devs), ("batch",))
        fun = jax.jit(jax.shard_map(draws, mesh=mesh, in_specs=PartitionSpec("batch"),
                                    out_specs=PartitionSpec("batch")))
        keys = noise_keys(spec, 1, B, noise)
        self._call = lambda: np.asarray(fun(keys))
        self.N, self.B, self.n_steps, self.devices = cfg.n_agents, B, steps, len(devs)
        self._compile(self._call)


def alternate(calls: Sequence, rounds: int) -> None:
    """Time each of ``calls`` (:class:`KernelCall`, :class:`NoiseCall`) once per round, ``rounds``
    rounds, the order reversed every other round (A B, B A, A B, ...: a drift of the machine's speed
    within a round falls on both ends alike)."""
    for r in range(max(int(rounds), 1)):
        for c in (calls if r % 2 == 0 else calls[::-1]):
            c.time()


def paired_ratios(num, den) -> list:
    """Per round of :func:`alternate`, the rate of ``num`` / the rate of ``den`` (:class:`KernelCall`,
    or anything with its ``walls`` and ``rate``; measured seconds
    apart)."""
    return [num.rate(a) / den.rate(b) for a, b in zip(num.walls, den.walls)]


def kernel_rate(spec, g, B: int, steps: int, noise: str, reps: int = 1) -> dict:
    """Rate of the sweep's kernel (:class:`KernelCall`) on ``B`` variants of group ``g`` for
    ``steps`` steps: a first call compiles, then ``reps`` timed calls; the rate is the fastest's."""
    c = KernelCall(spec, g, B, steps, noise)
    for _ in range(max(int(reps), 1)):
        c.time()
    return c.row()


ENGINE_CASES = (
    ("soa", "the scalarized engine (`jaxtvfc.engine.Engine(\"soa\", bake_shared=True)`), the shared numbers "
            "compiled in as constants as the sweep layer runs it"),
    ("soa_traced", "the same with the shared numbers traced (`bake_shared=False`, the default of "
                   "`jaxtvfc.engine.Engine`: one compiled kernel for any shared values)"),
    ("vmap", "`jaxtvfc.engine.Engine(\"vmap\")`: `jax.vmap` of the one-scenario step (the large-N fallback)"),
)
"""The engines of the engines section: ``(name, what it is)``; each runs through
:func:`jaxtvfc.engine.run` with the :class:`~jaxtvfc.engine.Engine` it names."""

_ENGINE_OPTIONS = {"soa": ("soa", True), "soa_traced": ("soa", False), "vmap": ("vmap", False)}


def engine_rate(cfg, params, key, engine: str, steps: int, devices: Optional[list] = None) -> dict:
    """One chunk of ``params`` (batch first) through :func:`jaxtvfc.engine.run` on ``engine`` (a
    name of :data:`ENGINE_CASES`) for ``steps`` steps, common noise: a first call (compiles),
    then a timed call on the same compiled kernel."""
    import jax

    from jaxtvfc import engine as E

    B = E.batch_size(params)
    kind, bake = _ENGINE_OPTIONS[engine]

    def call():
        return jax.device_get(E.run(cfg, params, key, noise="common", engine=E.Engine(kind, bake_shared=bake),
                                    chunks=E.Chunks(B, devices), record=E.Record(n_steps=steps)).summary)

    out, first, comp = timed(call)
    _, wall, again = timed(call)
    wall -= again
    return dict(N=cfg.n_agents, B=B, n_steps=steps, compile_s=comp or first - wall, wall_s=wall,
                agent_steps_per_s=B * cfg.n_agents * steps / wall, summary=out)
