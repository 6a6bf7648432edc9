r"""Running a sweep: structure groups -> chunks -> the fast batch kernel -> chunk files.

:func:`run_sweep` plans the spec (:func:`jaxtvfc.sweep.plan`), cuts every structure group
into chunks (:func:`chunk_plan`), runs the chunks that have no file yet in ``OUT/chunks/`` with
:func:`jaxtvfc.engine.run` (summary mode) and assembles ``OUT/table.parquet``
(:mod:`jaxtvfc.sweep.store`). One compiled kernel per (group, chunk size): the last chunk of a
group is padded to the group's chunk size. The manifest, the resume rule, the interrupt rule and
the sessions are those of :mod:`jaxtvfc.sweep.session`; :func:`run_table` is the one session of
a chunked run, shared with the sensitivity sweep (:func:`jaxtvfc.sensitivity.sweep_form.run_gradients`,
which passes its derivative kernel).

Rows, chunks and noise keys are those of the one chunk pipeline (:mod:`jaxtvfc.sweep.pipeline`,
shared with the sensitivity sweep): group g's rows are draw-major, chunks are consecutive row
ranges of at most K rows (with common noise never spanning two draws), and the noise streams
depend only on (master seed, draw[, variant]), never on chunk size, group order, device count or
executor (so neither does the table, tested bit for bit):

* ``common`` (default): draw d of every variant sees the noise of
  :math:`k_d = \mathrm{fold\_in}(\mathrm{key}(seed), d)` (the chunk runs with ``noise="common"``
  and key :math:`k_d`), so every row reproduces ``jaxtvfc.simulate(scenario, k_d)`` and the
  attack-free twin is shared by the chunk when only attack numbers vary;
* ``independent``: row (v, d) has its own key :math:`\mathrm{fold\_in}(k_d, v)` (v the global
  variant index), run with ``noise="independent"`` and these per-variant keys; ``hash``: the same
  keys drawn by the engine's counter hash.

Chunk size: ``chunk_size`` (``--chunk-size``) or the largest that fits a memory budget
(``--memory``, default half the machine's available memory; :func:`estimate_memory`), capped at
:data:`MAX_CHUNK` variants (:data:`TWIN_CHUNK` under independent noise, whose twins are per
variant; :func:`max_chunk`), the sizes measured fastest on this 2-core CPU; a chunk takes seconds
(resume and Ctrl-C granularity).

Executors: ``local`` runs the chunks here, one at a time, each sharded over ``devices`` (local
JAX devices; by default every local device once a chunk is large enough,
:data:`jaxtvfc.engine.SHARD_MIN_BATCH`; the entry points create one host device per core,
:mod:`jaxtvfc.resources`); ``dask`` hands whole chunks to a Dask cluster (``client.map`` over chunk
indices; each task writes its chunk file and returns its path; the driver remains the only
writer of the manifest and the table; STYLE G40).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path
from collections.abc import Callable, Sequence
from typing import Any, Optional

import numpy as np

from jaxtvfc import io, resources
from jaxtvfc.errors import SweepError
import jaxtvfc.sweep.pipeline as pipeline
import jaxtvfc.sweep.session as session
import jaxtvfc.sweep.store as store
from jaxtvfc.sweep.pipeline import SweepContext, chunk_plan, chunk_records
from jaxtvfc.sweep.session import Interrupted
from jaxtvfc.sweep.spec import check_counts, table_bytes
from jaxtvfc.sweep.planner import Group, Plan, plan
from jaxtvfc.sweep.spec import SweepSpec

__all__ = [
    "MAX_CHUNK",
    "TWIN_CHUNK",
    "Interrupted",
    "SweepContext",
    "SweepResult",
    "chunk_plan",
    "choose_chunk_size",
    "dry_run",
    "estimate_memory",
    "plan_memory",
    "max_chunk",
    "resolve_devices",
    "run_chunks",
    "chunk_sizes",
    "describe_chunk_sizes",
    "new_manifest",
    "run_sweep",
    "run_table",
    "TableRun",
]

MAX_CHUNK = 4096
"""Largest default chunk (variants: :func:`max_chunk`). Measured side by side (the bench's
headline group ``cl_gain``, N = 6, the paper's three metrics, common noise, 2 host devices,
512-bit vectors; one process per scan, each size twice, the second pass in reverse order; best of
two, agent-steps/s; 2026-12-24), float64, three scans: 4,096 / 8,192 / 10,240 / 16,384: 9.27e7 /
8.69e7 / 7.33e7 / 7.2e7; 1,024 / 2,048 / 4,096 / 16,384: 6.97e7 / 8.31e7 / 9.07e7 / 6.82e7;
3,072 / 4,096 / 6,144: 8.94e7 / 9.15e7 / 8.29e7; float32, one scan: 2,048 / 4,096 / 8,192 /
16,384: 1.65e8 / 1.89e8 / 1.87e8 / 1.74e8. So 4,096 runs 1.29-1.33x 16,384 in float64 and 1.09x
in float32. Below it the per-step dispatch of the fused loops is not amortized; above it a step's
vectors no longer stay in the cache (the cap was 16,384 until then, measured on an earlier kernel
that kept every metric group). A chunk of N = 6, 60 s runs takes a few seconds (resume and
Ctrl-C granularity)."""

TWIN_CHUNK = 1024
"""Largest default chunk when every variant runs its own attack-free twin (per-variant noise):
measured as :data:`MAX_CHUNK` (``noise = "independent"``, float64), two scans: 1,024 / 2,048 /
4,096 / 8,192: 2.07e7 / 1.78e7 / 1.76e7 / 1.61e7; 512 / 1,024 / 1,536: 1.92e7 / 2.1e7 / 1.76e7
agent-steps/s (1,024 is 1.29x the former cap of 8,192)."""

_BASE_BYTES = 768 * 2**20  # JAX runtime, compiled kernels and the plan (measured ~500 MiB)
_STATE_FACTOR = 4  # scan carry (in and out), step temporaries: measured ~1x the state; 4x is safe


def resolve_devices(devices) -> Optional[list]:
    """``None`` -> ``None`` (the batch engine's default: every local device for large chunks);
    ``"all"`` -> every local device; ``n`` -> the first n.

    Raises:
        SweepError: on ``--devices`` if more devices are asked for than there are.
    """
    import jax

    local = jax.local_devices()
    if devices is None:
        return None
    if devices == "all":
        return local
    try:
        n = int(devices)
    except (TypeError, ValueError):
        raise SweepError("--devices", f"must be 'all' or a number of devices, got {devices!r}") from None
    if not 1 <= n <= len(local):
        raise SweepError("--devices", f"asked for {n} devices, this process has {len(local)} "
                         "(on CPU: XLA_FLAGS=--xla_force_host_platform_device_count=N)")
    return local[:n]


def _local_device_count() -> int:
    import jax

    return jax.local_device_count()


# --- the chunk plan -------------------------------------------------------------------------------


def plan_memory(pl: Plan, chunk_size: int, n_devices: int = 1, *,
                factor_fn: Optional[Callable[[Group], int]] = None, extra_host: int = 0):
    """Peak resident memory of a run (:func:`jaxtvfc.resources.estimate_memory`, the largest over
    the plan's groups): the runtime (:data:`_BASE_BYTES`), the plan and the table (host), and the
    chunks in flight (at most two per concurrent kernel call plus one being prepared), each
    variant's scan carry, varying Params and noise draws padded by :data:`_STATE_FACTOR` for the
    scan's double buffering and the step's temporaries, plus its summary.

    Args:
        pl: the plan.
        chunk_size: runs per chunk (capped at the largest segment).
        n_devices: concurrent kernel calls: 1 for the local executor, which runs one chunk at a
            time (a chunk sharded over several devices takes the host memory of one).
        factor_fn: group -> copies of a variant's working set (derivative tangents; default 1).
        extra_host: host bytes beside the table (the derivative columns).

    Returns:
        A :class:`jaxtvfc.resources.MemoryEstimate`.
    """
    from jaxtvfc import noise

    rows = pl.n_variants * pl.spec.seeds
    host = sum(int(np.asarray(getattr(g.params, n)).nbytes) for g in pl.groups for n in g.varying)
    table = table_bytes(rows, max(g.config.n_agents for g in pl.groups))  # chunks + table + copy
    K = min(chunk_size, max(pipeline.segment(pl.spec, g) for g in pl.groups))
    best = None
    for g in pl.groups:
        one = g.params._replace(**{n: getattr(g.params, n)[0] for n in g.varying})
        item = np.dtype(g.params.x0.dtype).itemsize
        p = sum(int(np.prod(np.shape(getattr(one, n)))) * item for n in g.varying)
        z = noise.noise_size(g.config) * item if pl.spec.noise != "common" else 0
        est = resources.estimate_memory(
            g.config, one, batch=K, carry_copies=_STATE_FACTOR, item_bytes=p + z,
            item_overhead=64 * (2 * g.config.n_agents + 16), factor=1 if factor_fn is None else factor_fn(g),
            in_flight=2 * n_devices + 1, host=host + table + extra_host, baseline=_BASE_BYTES)
        if best is None or est.total > best.total:
            best = est
    assert best is not None, "a plan has at least one group"
    return best


def estimate_memory(pl: Plan, chunk_size: int, n_devices: int = 1) -> int:
    """Estimated peak resident memory of a run in bytes (:func:`plan_memory`)."""
    return plan_memory(pl, chunk_size, n_devices).total


def choose_chunk_size(pl: Plan, budget: int, n_devices: int = 1) -> int:
    """The largest chunk size (at most :func:`max_chunk`) whose :func:`estimate_memory` fits
    ``budget`` bytes.

    Raises:
        SweepError: on ``--memory`` if not even one variant per chunk fits.
    """
    fixed = estimate_memory(pl, 0, n_devices)
    per = estimate_memory(pl, 1, n_devices) - fixed
    k = int((budget - fixed) // per)
    if k < 1:
        raise SweepError("--memory", f"{resources.format_size(budget)} is too little: the run needs about "
                         f"{resources.format_size(fixed + per)} with one variant per chunk")
    return min(k, max_chunk(pl))


def max_chunk(pl: Plan) -> int:
    """The default chunk cap: :data:`MAX_CHUNK` variants per chunk, or :data:`TWIN_CHUNK` under
    per-variant noise, where each variant runs its own attack-free twin (two closed loops per
    variant, and the per-variant draws)."""
    twins = pl.spec.noise != "common" and any(g.config.reference_twin for g in pl.groups)
    return TWIN_CHUNK if twins else MAX_CHUNK


def _fmt_time(s) -> str:
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


# --- Dask -----------------------------------------------------------------------------------------------


_WORKER_CONTEXTS: dict = {}


def _worker_context(spec: SweepSpec, chunk_size: int) -> SweepContext:
    """The context of a sweep in this (worker) process, built once per (spec hash, chunk size)."""
    key = (spec.digest(), chunk_size)
    if key not in _WORKER_CONTEXTS:
        _WORKER_CONTEXTS.clear()
        _WORKER_CONTEXTS[key] = SweepContext.build(spec, chunk_size)
    return _WORKER_CONTEXTS[key]


def dask_chunk(index: int, spec: SweepSpec, out: str, chunk_size: int, x64: bool) -> str:
    """A Dask task: run chunk ``index`` of the sweep and write its file; return the file's path.

    The worker enables the driver's precision, plans the spec once per process (cached) and
    writes exactly the file the local executor would (same rows, same values).
    """
    import jax

    jax.config.update("jax_enable_x64", bool(x64))
    ctx = _worker_context(spec, int(chunk_size))
    c = ctx.chunks[index]
    frame = pipeline.run_chunk(ctx, c)
    rd = store.RunDir(out)
    rd.write_item(c, frame, spec.digest())
    return str(rd.chunk_path(index))


def _run_dask(ctx: SweepContext, s: session.Session, scheduler, *, stop, on_done) -> None:
    """Hand the session's chunks to a Dask cluster; each task writes its chunk file (:func:`dask_chunk`)."""
    try:
        from dask.distributed import Client, as_completed
    except ImportError:  # pragma: no cover - exercised only without the extra
        raise SweepError("--executor", "dask is not installed: pip install 'jaxtvfc[cluster]'") from None
    import jax

    own = not hasattr(scheduler, "map")
    if own and not scheduler:
        raise SweepError("--scheduler", "--executor dask needs --scheduler ADDRESS (tcp://host:8786)")
    try:
        client = Client(scheduler, timeout=30) if own else scheduler
    except OSError as err:
        raise SweepError("--scheduler", f"cannot reach the Dask scheduler {scheduler!r}: {err}") from None
    try:
        spec_f = client.scatter(ctx.spec, broadcast=True)
        by_index = {c["index"]: c for c in s.todo}
        futures = client.map(dask_chunk, list(by_index), spec=spec_f, out=str(s.rd.path.resolve()),
                             chunk_size=ctx.chunk_size, x64=bool(jax.config.read("jax_enable_x64")), pure=False)
        for fut in as_completed(futures):
            path = fut.result()
            s.item_done()
            on_done(by_index[int(Path(path).stem.split("-")[1])])
            if stop is not None and stop.is_set():
                client.cancel([f for f in futures if not f.done()])
                break
    finally:
        if own:
            client.close()


# --- the driver ---------------------------------------------------------------------------------------


@dataclasses.dataclass
class SweepResult:
    """What :func:`run_sweep` did."""

    out: Any
    table: Any  # pandas.DataFrame
    n_chunks: int
    ran: int
    skipped: int
    wall_s: float
    chunk_size: int
    chunk_sizes: tuple[int, ...] = ()  # the distinct row counts of the plan's chunks (the real sizes)
    warnings: tuple[str, ...] = ()  # jaxtvfc run's sanity warnings for the spec's variants


def chunk_sizes(chunks: list[dict]) -> tuple[int, ...]:
    """The distinct row counts of a chunk plan, ascending (what "chunks of 64 and 126 runs" says)."""
    return tuple(sorted({int(c["stop"]) - int(c["start"]) for c in chunks}))


def describe_chunk_sizes(sizes: Sequence[int]) -> str:
    """``"64 and 126 runs"``, ``"4,096 runs"``: the real chunk sizes, for a final line."""
    words = [f"{k:,}" for k in sizes]
    if len(words) > 4:
        words = [words[0], "...", words[-1]]
    text = words[0] if len(words) == 1 else ", ".join(words[:-1]) + " and " + words[-1]
    return f"{text} run{'s' if sizes[-1] != 1 else ''}"


def new_manifest(spec: SweepSpec, pl: Plan, ctx: SweepContext, argv, overrides, **fields) -> dict:
    """A sweep's manifest before its first session (:mod:`jaxtvfc.sweep.session`): the spec's
    settings, axes, groups and chunk plan; ``fields`` add to (or replace) them."""
    return io.new_manifest(
        "sweep",
        name=spec.name,
        spec_hash=spec.digest(),
        noise=spec.noise,
        seed=spec.seed,
        seeds=spec.seeds,
        n_variants=pl.n_variants,
        metrics=list(spec.metrics),
        argv=list(argv or []),
        overrides=list(overrides or []),
        chunk_size=ctx.chunk_size,
        axes=[dict(field=a.field, kind=a.kind, keys=list(a.keys), scale=a.scale, n=len(a.points))
              for a in spec.axes],
        groups=[dict(index=g.index, size=g.size, n_agents=g.config.n_agents, mode=g.config.mode.value,
                     n_steps=g.config.n_steps, varying=list(g.varying),
                     chunk_size=min(ctx.chunk_size, pipeline.segment(spec, g))) for g in pl.groups],
        chunks=chunk_records(ctx),
        sessions=[],
        table=None,
    ) | fields


@dataclasses.dataclass
class TableRun:
    """What :func:`run_table` did."""

    table: Any  # pandas.DataFrame
    n_chunks: int
    ran: int
    skipped: int


def run_table(ctx: SweepContext, rd: store.RunDir, manifest: dict, run_hash: str,
              chunk_fn: Callable[[SweepContext, dict], Any], *, table_meta: dict, csv: bool = False,
              executor: str = "local", devices: Optional[int] = None, scheduler=None,
              stop: Optional[threading.Event] = None, max_chunks: Optional[int] = None, quiet: bool = True,
              finish: Optional[Callable[[Any], dict]] = None) -> TableRun:
    """One session of a chunked run (a sweep or a sensitivity sweep): run the chunks that are not
    finished (:class:`jaxtvfc.sweep.session.Session`), assemble and write the table, complete the run.

    Args:
        ctx: the sweep's context.
        rd: the run directory; ``manifest``: its manifest (:func:`jaxtvfc.sweep.session.begin`).
        run_hash: what every chunk file carries.
        chunk_fn: ``(ctx, chunk) -> table`` of one chunk.
        table_meta: the table file's metadata.
        csv: also write ``table.csv``.
        executor: ``"local"`` (the session's worker thread) or ``"dask"``; ``devices``: recorded.
        scheduler: Dask scheduler address (or a ``distributed.Client``).
        stop: when set, the run stops after the chunk in progress.
        max_chunks: run at most this many chunks, then stop as if interrupted (tests).
        quiet: no progress report (:class:`jaxtvfc.io.Progress`).
        finish: ``table -> fields`` run after the table is written (more outputs); the fields join
            the finished manifest.

    Raises:
        jaxtvfc.sweep.session.Interrupted: stopped before every chunk finished.
    """
    s = session.Session(rd, manifest, run_hash, ctx.chunks, executor=executor, devices=devices, max_items=max_chunks)
    spec = ctx.spec
    rows_done = sum(c["stop"] - c["start"] for c in ctx.chunks if c["index"] in s.done)
    bar = io.Progress(sum(c["stop"] - c["start"] for c in ctx.chunks), initial=rows_done, desc=spec.name,
                      unit="variants" if spec.seeds == 1 else "runs", quiet=quiet)
    try:
        with s.running():
            if executor == "local":
                s.run(lambda c: chunk_fn(ctx, c), stop=stop, on_done=lambda c, _: bar.update(c["stop"] - c["start"]))
            else:
                _run_dask(ctx, s, scheduler, stop=stop, on_done=lambda c: bar.update(c["stop"] - c["start"]))
            s.check_complete()
            table = store.assemble(rd.read_chunks(range(len(ctx.chunks))), ctx.plan.variants, spec.keys)
            rd.write_table(table, table_meta, csv)
            extra = finish(table) if finish is not None else {}
            s.complete(table=dict(file="table.parquet", rows=len(table), columns=list(table.columns),
                                  csv=bool(csv)), **extra)
    finally:
        bar.close()
    return TableRun(table, len(ctx.chunks), s.ran, len(s.done))


def run_chunks(ctx: SweepContext, todo: list[dict], write: Callable[[dict, Any], None], *,
               devices: Optional[Sequence] = None) -> int:
    """Run ``todo`` chunks here, one after another, with the kernel of every local sweep session
    (:func:`jaxtvfc.sweep.pipeline.run_chunk`, sharded over ``devices``), handing each table to
    ``write(chunk, table)``: no session, no files (what ``jaxtvfc bench`` times). Returns the
    number of chunks run."""
    for c in todo:
        write(c, pipeline.run_chunk(ctx, c, devices))
    return len(todo)


def _other_sweep(manifest: dict, spec: SweepSpec, out) -> str:
    return (f"{out} holds another sweep (spec hash {manifest.get('spec_hash')}, this spec {spec.digest()}): the "
            "spec, its base or an override changed. --force starts over (deleting its results), or pick another --out")


def _chunk_size(manifest: Optional[dict], chunk_size: Optional[int], pl: Plan, memory: Optional[int]) -> int:
    """The manifest's chunk size (a resume), else ``chunk_size``, else the memory budget's."""
    if manifest is not None:
        return int(manifest["chunk_size"])
    if chunk_size is not None:
        if int(chunk_size) < 1:
            raise SweepError("--chunk-size", f"must be >= 1, got {chunk_size}")
        return int(chunk_size)
    return choose_chunk_size(pl, resources.memory_budget(memory))


def run_sweep(
    spec: SweepSpec,
    out,
    *,
    chunk_size: Optional[int] = None,
    memory: Optional[int] = None,
    devices=None,
    executor: str = "local",
    scheduler=None,
    force: bool = False,
    csv: bool = False,
    quiet: bool = True,
    stop: Optional[threading.Event] = None,
    command: Optional[Sequence[str]] = None,
    overrides: Sequence[str] = (),
    spec_text: Optional[str] = None,
    max_chunks: Optional[int] = None,
    warn: Optional[Callable[[str], None]] = None,
) -> SweepResult:
    """Run (or resume) a sweep into ``out`` and assemble its table (:func:`run_table`).

    Args:
        spec: the checked spec.
        out: the run directory.
        chunk_size: rows per chunk (default: from ``memory``).
        memory: memory budget in bytes (default: half the available memory).
        devices: local devices for the local executor (:func:`resolve_devices`).
        executor: ``"local"`` or ``"dask"``.
        scheduler: Dask scheduler address (or a ``distributed.Client``).
        force: delete what a previous sweep wrote in ``out`` and start over.
        csv: also write ``table.csv``.
        quiet: no progress report (:class:`jaxtvfc.io.Progress`: a bar on a terminal, one line per
            chunk on stderr elsewhere).
        stop: an event; when set, the run stops after the chunks in progress and raises
            :class:`Interrupted`.
        command, overrides: recorded in the manifest.
        spec_text: the spec file's text, written to ``spec.toml`` (default ``spec.text``).
        max_chunks: run at most this many chunks, then stop as if interrupted (tests).
        warn: called with each sanity warning of the plan (``jaxtvfc run``'s rules, once per
            rule for the whole spec) before any chunk runs; they are also in the result.

    Returns:
        :class:`SweepResult`.

    Raises:
        SweepError: ``out`` holds another sweep or another precision, or a bad option.
        Interrupted: ``stop`` was set or a ``KeyboardInterrupt`` arrived (finished chunks are on
            disk; rerun to resume).
    """
    t0 = time.perf_counter()
    if executor not in ("local", "dask"):
        raise SweepError("--executor", f"unknown executor {executor!r}; allowed: local, dask")
    rd = store.RunDir(out)
    digest = spec.digest()
    manifest = session.open_run(rd, digest, force=force, chunk_size=chunk_size,
                                other_run=lambda m: _other_sweep(m, spec, out))
    devs = resolve_devices(devices) if executor == "local" else None
    check_counts(spec, memory)  # sizes from the counts, before any variant is built
    pl = plan(spec)
    if warn is not None:
        for line in pl.warnings:
            warn(line)
    ctx = SweepContext.build(spec, _chunk_size(manifest, chunk_size, pl, memory), pl)

    def start() -> dict:
        rd.write_spec(spec, spec.text if spec_text is None else spec_text)
        return new_manifest(spec, pl, ctx, command, overrides)

    manifest = session.begin(rd, manifest, chunk_records(ctx), start)
    meta = dict(spec_hash=digest, name=spec.name, seed=spec.seed, noise=spec.noise,
                precision=manifest["precision"], jaxtvfc=manifest["versions"]["jaxtvfc"])
    n_dev = (len(devs) if devs else _local_device_count()) if executor == "local" else None
    res = run_table(ctx, rd, manifest, digest, lambda ctx, c: pipeline.run_chunk(ctx, c, devs), table_meta=meta,
                    csv=csv, executor=executor, devices=n_dev, scheduler=scheduler, stop=stop,
                    max_chunks=max_chunks, quiet=quiet)
    return SweepResult(rd.path, res.table, res.n_chunks, res.ran, res.skipped, time.perf_counter() - t0,
                       ctx.chunk_size, chunk_sizes(ctx.chunks), tuple(pl.warnings))


# --- dry run ------------------------------------------------------------------------------------------------


def _probe(pl: Plan, g: Group, size: int, steps: int = 1000,
           devices: Optional[Sequence] = None) -> tuple[float, float]:
    """(agent-steps per second, compile seconds) of a short warm run of group ``g``: the first
    chunk of ``size`` rows through the sweep's pipeline (on ``devices`` as the run would use them).
    ``size`` is the run's own chunk size: throughput grows with the chunk, so a smaller probe
    underestimates it (the 100,000-variant study: 6.3 min estimated at 1,024 runs, 2 min 49 s run)."""
    ctx = SweepContext.build(pl.spec, size, pl)
    c = next(c for c in ctx.chunks if c["group"] == g.index)
    inp = pipeline.chunk_inputs(ctx, c)
    times = []
    for _ in range(2):
        t = time.perf_counter()
        pipeline.run_summary(ctx, inp, devices, n_steps=steps)
        times.append(time.perf_counter() - t)
    return inp.size * steps * g.config.n_agents / times[1], max(times[0] - times[1], 0.0)


def dry_run(spec: SweepSpec, *, chunk_size: Optional[int] = None, memory: Optional[int] = None,
            devices=None, measure: bool = True, warn: Optional[Callable[[str], None]] = None,
            emit: Optional[Callable[[str], None]] = None) -> str:
    """What :func:`run_sweep` would do: variants, groups, chunk plan, time and memory estimates.

    The size refusals come first, from the counts (:func:`jaxtvfc.sweep.spec.check_counts`), then
    the plan with ``jaxtvfc run``'s sanity rules (warnings go to ``warn``). The time estimate is
    the plan's own time, a compile per group and the computed work (every chunk at its group's
    chunk size: the last chunk is padded) at the rate of a warm run of the largest group at its
    chunk size (``measure=False``: no warm run, no time line).

    Args:
        emit: called with the plan's lines before the warm run and with the time line after it
            (a terminal sees the plan in seconds, not after the compile).

    Returns:
        The whole text.
    """
    t_plan = time.perf_counter()
    check_counts(spec, memory)
    pl = plan(spec)
    t_plan = time.perf_counter() - t_plan
    if warn is not None:
        for line in pl.warnings:
            warn(line)
    import jax

    devs = resolve_devices(devices)
    n_dev = len(devs) if devs else jax.local_device_count()
    budget = resources.memory_budget(memory)
    K = int(chunk_size) if chunk_size is not None else choose_chunk_size(pl, budget)
    chunks = chunk_plan(pl, K)
    rows = pl.n_variants * spec.seeds
    lines = [
        f"sweep {spec.name} (spec hash {spec.digest()}, {io.precision()})",
        f"variants: {pl.n_variants:,} x {spec.seeds} draw(s) = {rows:,} runs, noise {spec.noise}, seed {spec.seed}",
        "axes: " + ("; ".join(f"{a.field} {', '.join(a.keys)} ({len(a.points)}, {a.scale})" for a in spec.axes)
                     or "none"),
        f"structure groups: {len(pl.groups)} (one compiled kernel each)",
        "  group  variants  N  mode      steps  chunk  chunks  varying",
    ]
    agent_steps = computed = 0  # computed: every chunk runs its group's chunk size (the last one padded)
    for g in pl.groups:
        kg = min(K, pipeline.segment(spec, g))
        nc = sum(1 for c in chunks if c["group"] == g.index)
        agent_steps += g.size * spec.seeds * g.config.n_agents * g.config.n_steps
        computed += nc * kg * g.config.n_agents * g.config.n_steps
        lines.append(f"  {g.index:5d}  {g.size:8,d}  {g.config.n_agents:d}  {g.config.mode.value:8s}  "
                     f"{g.config.n_steps:5d}  {kg:5d}  {nc:6d}  {', '.join(g.varying) or '-'}")
    lines.append(f"chunks: {len(chunks)} of at most {K} runs"
                 + (" (--chunk-size)" if chunk_size is not None else f" (memory budget {resources.format_size(budget)})")
                 + f", on {n_dev} device(s)")
    lines.append(f"memory: ~{resources.format_size(estimate_memory(pl, K))} peak (estimate)")
    lines.append(f"work: {agent_steps:.3g} agent-steps"
                 + (f" ({computed:.3g} computed: each group's last chunk is padded to its chunk size)"
                    if computed > agent_steps else ""))
    if emit is not None:
        emit("\n".join(lines))
    if measure:
        g0 = max(pl.groups, key=lambda g: g.size)
        size = min(K, pipeline.segment(spec, g0))
        rate, compile_s = _probe(pl, g0, size, steps=min(1000, g0.config.n_steps), devices=devs)
        est = t_plan + computed / rate + compile_s * len(pl.groups)
        lines.append(f"time: ~{_fmt_time(est)} (plan {t_plan:.0f} s; measured {rate:.3g} agent-steps/s on group "
                     f"{g0.index} with a short warm run of {size:,} runs; compile ~{compile_s:.0f} s per group)")
        if emit is not None:
            emit(lines[-1])
    return "\n".join(lines)
