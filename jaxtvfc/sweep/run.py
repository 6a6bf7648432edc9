r"""Running a sweep: structure groups -> chunks -> the fast batch kernel -> chunk files.

:func:`run_sweep` plans the spec (:func:`jaxtvfc.sweep.spec.plan`), cuts every structure group
into chunks (:func:`chunk_plan`), runs the chunks that have no file yet in ``OUT/chunks/`` with
:func:`jaxtvfc.engine.batch.run_batch_fast` (summary mode) and assembles ``OUT/table.parquet``
(:mod:`jaxtvfc.sweep.store`). One compiled kernel per (group, chunk size): the last chunk of a
group is padded to the group's chunk size.

Rows and chunks. Group g with :math:`B_g` variants and D draws has :math:`D B_g` rows, ordered
draw-major (row r is draw :math:`\lfloor r / B_g \rfloor` of the group's variant
:math:`r \bmod B_g`). Chunks are consecutive row ranges of at most K rows; with common noise a
chunk never spans two draws (one noise key per kernel call).

Noise streams depend only on (master seed, draw[, variant]), never on chunk size, group order,
device count or executor (so neither does the table, tested bit for bit):

* ``common`` (default): draw d of every variant sees the noise of
  :math:`k_d = \mathrm{fold\_in}(\mathrm{key}(seed), d)`: the chunk runs with ``noise="crn"``
  and key :math:`k_d`, so every row reproduces ``jaxtvfc.simulate(scenario, k_d)`` and the
  attack-free twin is shared by the chunk when only attack numbers vary;
* ``independent``: row (v, d) has its own key :math:`\mathrm{fold\_in}(k_d, v)` (v the global
  variant index), run with ``noise="independent"`` and these per-variant keys.

Chunk size: ``chunk_size`` (``--chunk-size``) or the largest that fits a memory budget
(``--memory``, default half the machine's available memory; :func:`estimate_memory`), capped at
:data:`MAX_CHUNK` closed loops (:func:`max_chunk`: half as many variants under independent noise,
whose twins are per variant) so that a chunk takes seconds to a minute (resume and Ctrl-C
granularity).

Executors: ``local`` runs the chunks here, one at a time, each sharded over ``devices`` (local
JAX devices; by default every local device once a chunk is large enough,
:data:`jaxtvfc.engine.batch.SHARD_MIN_BATCH`; the entry points create one host device per core,
:mod:`jaxtvfc.resources`); ``dask`` hands whole chunks to a Dask cluster (``client.map`` over chunk
indices; each task writes its chunk file and returns its path; the driver remains the only
writer of the manifest and the table; STYLE G40).
"""

from __future__ import annotations

import dataclasses
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path
from collections.abc import Callable, Sequence
from typing import Any, Optional

import numpy as np

from jaxtvfc.errors import SweepError
from jaxtvfc.sweep import store
from jaxtvfc.sweep.spec import Group, Plan, SweepSpec, plan

__all__ = [
    "MAX_CHUNK",
    "Interrupted",
    "SweepContext",
    "SweepResult",
    "available_memory",
    "chunk_plan",
    "choose_chunk_size",
    "dry_run",
    "estimate_memory",
    "max_chunk",
    "parse_memory",
    "resolve_devices",
    "run_chunks",
    "run_interruptible",
    "run_sweep",
]

MAX_CHUNK = 16384
"""Largest default chunk (closed loops: :func:`max_chunk`). The scalarized kernel's throughput
grows up to about here (N = 6, ``cl_gain``, float64, 2 host devices, ``jaxtvfc bench`` of
2026-12-15 17:03 UTC: 2.47e7 agent-steps/s at 1,000 variants per chunk, 3.42e7 at 10,000, 3.34e7
at 16,384: the per-step dispatch of its fused loops is amortized over the chunk), and a chunk of
N = 6, 60 s runs still takes well under a minute (resume and Ctrl-C granularity)."""

_BASE_BYTES = 768 * 2**20  # JAX runtime, compiled kernels and the plan (measured ~500 MiB)
_STATE_FACTOR = 4  # scan carry (in and out), step temporaries: measured ~1x the state; 4x is safe
_UNITS = {"": 1, "b": 1, "k": 10**3, "kb": 10**3, "m": 10**6, "mb": 10**6, "g": 10**9, "gb": 10**9,
          "t": 10**12, "tb": 10**12, "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}


class Interrupted(Exception):
    """The run stopped on Ctrl-C after writing the chunks it had finished."""

    def __init__(self, done: int, total: int):
        self.done, self.total = done, total
        super().__init__(f"interrupted: {done} of {total} chunks finished")


def parse_memory(text: str) -> int:
    """``"4GiB"``, ``"512MiB"``, ``"2G"`` (G = 10^9), ``"1e9"`` -> bytes.

    Raises:
        SweepError: on ``--memory`` if the text is not a positive size.
    """
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][0-9]+)?)\s*([A-Za-z]*)\s*", str(text))
    if not m or m.group(2).lower() not in _UNITS or float(m.group(1)) <= 0:
        raise SweepError("--memory", f"not a size: {text!r} (e.g. 4GiB, 512MiB, 2G)")
    return int(float(m.group(1)) * _UNITS[m.group(2).lower()])


def available_memory() -> int:
    """Bytes of memory available to a new process (``MemAvailable``; 4 GiB if unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 4 * 2**30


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


def _segment(spec: SweepSpec, group: Group) -> int:
    """Rows a chunk may span: one draw of the group (common noise) or all of it (independent)."""
    return group.size if spec.noise == "common" else group.size * spec.seeds


def chunk_plan(pl: Plan, chunk_size: int) -> list[dict]:
    """The chunks of a plan: ``{index, group, start, stop, size}`` (row range in the group's
    draw-major rows; ``size`` is the group's compiled chunk size, ``min(K, segment)``)."""
    out: list[dict] = []
    K = int(chunk_size)
    for g in pl.groups:
        seg = _segment(pl.spec, g)
        kg = min(K, seg)
        total = g.size * pl.spec.seeds
        for s0 in range(0, total, seg):
            for a in range(s0, s0 + seg, kg):
                out.append(dict(index=len(out), group=g.index, start=a, stop=min(a + kg, s0 + seg), size=kg))
    return out


def _bytes_per_variant(g: Group, spec: SweepSpec) -> int:
    """Device bytes one variant of a chunk needs (state, its Params, its noise draws), padded by
    :data:`_STATE_FACTOR` for the scan's double buffering and the step's temporaries."""
    import jax

    from jaxtvfc import noise
    from jaxtvfc._simulate import init_sim

    one = g.params._replace(**{n: getattr(g.params, n)[0] for n in g.varying})
    state = jax.eval_shape(lambda p: init_sim(g.config, p), one)
    item = np.dtype(g.params.x0.dtype).itemsize
    s = sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(state))
    p = sum(int(np.prod(np.shape(getattr(one, n)))) * item for n in g.varying)
    z = noise.noise_size(g.config) * item if spec.noise == "independent" else 0
    return _STATE_FACTOR * (s + p + z) + 64 * (2 * g.config.n_agents + 16)  # + the summaries


def estimate_memory(pl: Plan, chunk_size: int, n_devices: int = 1) -> int:
    """Estimated peak resident memory of a run (bytes): the runtime, the plan, the table, and
    the chunks in flight (at most two per concurrent kernel call plus one being prepared).

    ``n_devices`` counts concurrent kernel calls: 1 for the local executor, which runs one chunk
    at a time (a chunk sharded over several devices takes the host memory of one).
    """
    per = max(_bytes_per_variant(g, pl.spec) for g in pl.groups)
    rows = pl.n_variants * pl.spec.seeds
    host = sum(int(np.asarray(getattr(g.params, n)).nbytes) for g in pl.groups for n in g.varying)
    table = rows * 8 * (24 + 2 * max(g.config.n_agents for g in pl.groups)) * 3  # chunks + table + copy
    K = min(chunk_size, max(_segment(pl.spec, g) for g in pl.groups))
    return _BASE_BYTES + host + table + (2 * n_devices + 1) * K * per


def choose_chunk_size(pl: Plan, budget: int, n_devices: int = 1) -> int:
    """The largest chunk size (at most :func:`max_chunk`) whose :func:`estimate_memory` fits
    ``budget`` bytes.

    Raises:
        SweepError: on ``--memory`` if not even one variant per chunk fits.
    """
    fixed = estimate_memory(pl, 0, n_devices)
    per = max(_bytes_per_variant(g, pl.spec) for g in pl.groups) * (2 * n_devices + 1)
    k = int((budget - fixed) // per)
    if k < 1:
        raise SweepError("--memory", f"{_fmt_bytes(budget)} is too little: the run needs about "
                         f"{_fmt_bytes(fixed + per)} with one variant per chunk")
    return min(k, max_chunk(pl))


def max_chunk(pl: Plan) -> int:
    """The default chunk cap: :data:`MAX_CHUNK` closed loops per chunk. Under independent noise
    each variant runs its own attack-free twin (two closed loops), so half as many variants:
    measured on this 2-core EPYC (``cl_gain``, float64, 2 devices), 1.04e7 agent-steps/s at
    8,192 variants per chunk, 8.95e6 at 16,384 (the kernel's vectors no longer fit the cache)."""
    twins = pl.spec.noise == "independent" and any(g.config.reference_twin for g in pl.groups)
    return MAX_CHUNK // 2 if twins else MAX_CHUNK


def _fmt_bytes(n) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)  # pragma: no cover


def _fmt_time(s) -> str:
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


# --- running chunks ---------------------------------------------------------------------------------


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


def _chunk_rows(g: Group, c: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(local variant index, global variant index, draw) of each row of chunk ``c``."""
    r = np.arange(c["start"], c["stop"])
    local = r % g.size
    return local, g.variants[local], r // g.size


def _keys(spec: SweepSpec, draws: np.ndarray, variants: np.ndarray):
    """Per-row keys of the ``independent`` mode: ``fold_in(fold_in(key(seed), d), v)``."""
    import jax
    import jax.numpy as jnp
    import jax.random as jr

    master = jr.key(spec.seed)
    return jax.vmap(lambda d, v: jr.fold_in(jr.fold_in(master, d), v))(
        jnp.asarray(draws, jnp.uint32), jnp.asarray(variants, jnp.uint32))


def _pad(a: np.ndarray, n: int) -> np.ndarray:
    """Pad the leading axis to ``n`` by repeating the last entry."""
    return a if a.shape[0] == n else np.concatenate([a, np.repeat(a[-1:], n - a.shape[0], axis=0)])


def _run_wave(ctx: SweepContext, wave: list[dict], devices: Optional[Sequence]) -> list:
    """Run chunks of one group (and, with common noise, one draw) in one kernel call, one chunk
    per device; return one table per chunk."""
    import jax.numpy as jnp
    import jax.random as jr
    import pandas as pd

    from jaxtvfc.engine import batch
    from jaxtvfc.params import Params

    spec = ctx.spec
    g = ctx.plan.groups[wave[0]["group"]]
    K = wave[0]["size"]
    host = ctx.host_params(g)
    rows = [_chunk_rows(g, c) for c in wave]
    local = np.concatenate([_pad(r[0], K) for r in rows])
    leaves = {}
    for name in Params._fields:
        a = host[name]
        leaves[name] = a[local] if name in g.varying else np.broadcast_to(a, (local.shape[0],) + a.shape)
    params = Params(**{n: jnp.asarray(v) for n, v in leaves.items()})
    if spec.noise == "common":
        draws = {int(d) for r in rows for d in np.unique(r[2])}
        assert len(draws) == 1, "a common-noise wave spans one draw"
        key, mode = jr.fold_in(jr.key(spec.seed), draws.pop()), "crn"
    else:
        key = _keys(spec, np.concatenate([_pad(r[2], K) for r in rows]),
                    np.concatenate([_pad(r[1], K) for r in rows]))
        mode = "independent"
    # The engine by the group's whole work (every row of every draw), not the chunk's: one engine
    # for the group whatever the chunk size, so the table does not depend on it.
    engine = batch.choose_engine(g.config, work=float(g.size) * spec.seeds * g.config.n_agents * g.config.n_steps)
    # A group's shared numbers are the same in every chunk: compiled in as constants (one compile
    # per group, the branches on them resolved while tracing).
    summary = batch.run_batch_fast(g.config, params, key, noise=mode, chunk_size=K, vary=g.varying,
                                   devices=devices, engine=engine, bake_shared=True)
    fields = {k: np.asarray(v) for k, v in summary._asdict().items()}
    attack_on = leaves["attack_on"]
    out = []
    for i, (c, (loc, var, dr)) in enumerate(zip(wave, rows)):
        n = loc.shape[0]
        sl = slice(i * K, i * K + n)
        cols = store.metric_columns({k: v[sl] for k, v in fields.items()}, attack_on[sl], spec.metrics,
                                    ctx.n_agents_max)
        frame = {"variant": var.astype(np.int64), "draw": dr.astype(np.int64),
                 "group": np.full(n, g.index, np.int64), **cols}
        out.append(pd.DataFrame(frame))
    return out


def run_chunks(ctx: SweepContext, todo: list[dict], write: Callable[[dict, Any], None], *,
               devices: Optional[Sequence] = None, stop: Optional[threading.Event] = None,
               on_done: Optional[Callable[[dict], None]] = None) -> int:
    """Run ``todo`` chunks here, one kernel call each (sharded over ``devices``), calling
    ``write(chunk, table)`` for each; stop between chunks when ``stop`` is set. Returns the
    number of chunks run."""
    n = 0
    for c in todo:
        if stop is not None and stop.is_set():
            break
        (frame,) = _run_wave(ctx, [c], devices)
        write(c, frame)
        n += 1
        if on_done is not None:
            on_done(c)
    return n


def _chunk_metadata(spec_hash: str, c: dict) -> dict:
    return {"spec_hash": spec_hash, "chunk": c["index"], "group": c["group"], "rows": [c["start"], c["stop"]]}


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
    (frame,) = _run_wave(ctx, [c], None)
    rd = store.RunDir(out)
    path = rd.chunk_path(index)
    store.write_parquet(path, frame, _chunk_metadata(spec.digest(), c))
    return str(path)


def _run_dask(ctx: SweepContext, todo: list[dict], rd: store.RunDir, scheduler, *, stop, on_done) -> int:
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
        by_index = {c["index"]: c for c in todo}
        futures = client.map(dask_chunk, [c["index"] for c in todo], spec=spec_f, out=str(rd.path.resolve()),
                             chunk_size=ctx.chunk_size, x64=bool(jax.config.read("jax_enable_x64")), pure=False)
        n = 0
        for fut in as_completed(futures):
            path = fut.result()
            c = by_index[int(Path(path).stem.split("-")[1])]
            n += 1
            on_done(c)
            if stop is not None and stop.is_set():
                client.cancel([f for f in futures if not f.done()])
                break
        return n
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


def _new_manifest(spec: SweepSpec, pl: Plan, ctx: SweepContext, command, overrides) -> dict:
    return {
        "format": store.MANIFEST_FORMAT,
        "name": spec.name,
        "spec_hash": spec.digest(),
        "precision": store.precision(),
        "noise": spec.noise,
        "seed": spec.seed,
        "seeds": spec.seeds,
        "n_variants": pl.n_variants,
        "metrics": list(spec.metrics),
        "command": list(command or []),
        "overrides": list(overrides or []),
        "versions": store.environment(),
        "started": store.now(),
        "finished": None,
        "chunk_size": ctx.chunk_size,
        "axes": [dict(field=a.field, kind=a.kind, keys=list(a.keys), scale=a.scale, n=len(a.points))
                 for a in spec.axes],
        "groups": [dict(index=g.index, size=g.size, n_agents=g.config.n_agents, mode=g.config.mode.value,
                        n_steps=g.config.n_steps, varying=list(g.varying),
                        chunk_size=min(ctx.chunk_size, _segment(spec, g))) for g in pl.groups],
        "chunks": [dict(index=c["index"], group=c["group"], start=c["start"], stop=c["stop"]) for c in ctx.chunks],
        "sessions": [],
        "table": None,
    }


def _check_resume(manifest: dict, spec: SweepSpec, chunk_size: Optional[int], out) -> None:
    if manifest.get("spec_hash") != spec.digest():
        raise SweepError("--out", f"{out} holds another sweep (spec hash {manifest.get('spec_hash')}, this spec "
                         f"{spec.digest()}): the spec, its base or an override changed. --force starts over "
                         "(deleting its results), or pick another --out")
    check_resume_settings(manifest, chunk_size, out)


def check_resume_settings(manifest: dict, chunk_size: Optional[int], out) -> None:
    """A run directory resumes only under the precision and chunk size it was started with."""
    if manifest.get("precision") != store.precision():
        raise SweepError("--out", f"{out} was run in {manifest.get('precision')}, this run is {store.precision()}; "
                         "use the same precision to resume, or --force to start over")
    if chunk_size is not None and int(chunk_size) != manifest["chunk_size"]:
        raise SweepError("--chunk-size", f"{out} was started with chunk size {manifest['chunk_size']} and its "
                         "chunk files depend on it; drop --chunk-size to resume, or --force to start over")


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
) -> SweepResult:
    """Run (or resume) a sweep into ``out`` and assemble its table.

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
        quiet: no progress bar (it is also off when stderr is not a terminal).
        stop: an event; when set, the run stops after the chunks in progress and raises
            :class:`Interrupted`.
        command, overrides: recorded in the manifest.
        spec_text: the spec file's text, written to ``spec.toml`` (default ``spec.text``).
        max_chunks: run at most this many chunks, then stop as if interrupted (tests).

    Returns:
        :class:`SweepResult`.

    Raises:
        SweepError: ``out`` holds another sweep or another precision, or a bad option.
        Interrupted: ``stop`` was set (finished chunks are on disk; rerun to resume).
    """
    t0 = time.perf_counter()
    if executor not in ("local", "dask"):
        raise SweepError("--executor", f"unknown executor {executor!r}; allowed: local, dask")
    rd = store.RunDir(out)
    if force:
        rd.clear()
    rd.check_usable()
    manifest = rd.read_manifest()
    if manifest is not None:
        _check_resume(manifest, spec, chunk_size, out)
    devs = resolve_devices(devices) if executor == "local" else None
    pl = plan(spec)
    if manifest is not None:
        K = int(manifest["chunk_size"])
    elif chunk_size is not None:
        if int(chunk_size) < 1:
            raise SweepError("--chunk-size", f"must be >= 1, got {chunk_size}")
        K = int(chunk_size)
    else:
        budget = memory if memory is not None else available_memory() // 2
        K = choose_chunk_size(pl, budget)
    ctx = SweepContext.build(spec, K, pl)
    if manifest is None:
        rd.path.mkdir(parents=True, exist_ok=True)
        manifest = _new_manifest(spec, pl, ctx, command, overrides)
        rd.write_spec(spec, spec.text if spec_text is None else spec_text)
    elif [dict(index=c["index"], group=c["group"], start=c["start"], stop=c["stop"]) for c in ctx.chunks] != \
            manifest["chunks"]:
        raise SweepError("--out", f"{out}: the chunk plan differs from the manifest's (another jaxtvfc version?); "
                         "--force starts over")
    rd.clean_temporaries()
    digest = spec.digest()
    done = rd.finished(manifest["chunks"], digest)
    todo = [c for c in ctx.chunks if c["index"] not in done]
    if max_chunks is not None:
        todo = todo[:max_chunks]
    session = dict(started=store.now(), ended=None, executor=executor,
                   devices=(len(devs) if devs else _local_device_count()) if executor == "local" else None,
                   skipped=len(done), ran=0, status="running")
    manifest["sessions"].append(session)
    rd.write_manifest(manifest)

    rows_total = sum(c["stop"] - c["start"] for c in ctx.chunks)
    rows_done = sum(c["stop"] - c["start"] for c in ctx.chunks if c["index"] in done)
    bar = _progress(rows_total, rows_done, spec, quiet)
    count = [0]

    def on_done(c):
        count[0] += 1
        bar.update(c["stop"] - c["start"])

    def write(c, frame):
        store.write_parquet(rd.chunk_path(c["index"]), frame, _chunk_metadata(digest, c))

    try:
        if executor == "local":
            run_chunks(ctx, todo, write, devices=devs, stop=stop, on_done=on_done)
        else:
            _run_dask(ctx, todo, rd, scheduler, stop=stop, on_done=on_done)
    except BaseException:
        session.update(ended=store.now(), ran=count[0], status="failed")
        rd.write_manifest(manifest)
        raise
    finally:
        bar.close()
    session.update(ran=count[0])
    finished = rd.finished(manifest["chunks"], digest)
    if len(finished) < len(ctx.chunks):
        session.update(ended=store.now(), status="interrupted")
        rd.write_manifest(manifest)
        raise Interrupted(len(finished), len(ctx.chunks))
    table = store.assemble(rd.read_chunks(range(len(ctx.chunks))), pl.variants, spec.keys)
    meta = dict(spec_hash=digest, name=spec.name, seed=spec.seed, noise=spec.noise,
                precision=manifest["precision"], jaxtvfc=manifest["versions"]["jaxtvfc"])
    store.write_parquet(rd.table_path, table, meta)
    if csv:
        with store.atomic_write(rd.path / "table.csv", "w") as f:
            table.to_csv(f, index=False)
    session.update(ended=store.now(), status="complete")
    manifest.update(finished=store.now(), table=dict(file="table.parquet", rows=len(table),
                                                      columns=list(table.columns), csv=bool(csv)))
    rd.write_manifest(manifest)
    return SweepResult(rd.path, table, len(ctx.chunks), count[0], len(done), time.perf_counter() - t0, K)


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _progress(total: int, initial: int, spec: SweepSpec, quiet: bool):
    if quiet or not sys.stderr.isatty():
        return _NoBar()
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return _NoBar()
    return tqdm(total=total, initial=initial, unit="variant" if spec.seeds == 1 else "run", unit_scale=True,
                desc=spec.name, file=sys.stderr, smoothing=0.1, dynamic_ncols=True)


# --- Ctrl-C -----------------------------------------------------------------------------------------------


def run_interruptible(fn: Callable[[threading.Event], Any], message: Callable[[], str]) -> Any:
    """Run ``fn(stop)`` in a worker thread; the first Ctrl-C sets ``stop`` (``fn`` finishes the
    chunks in progress and raises :class:`Interrupted`), a second one exits at once with code
    130 after printing ``message()`` (the chunk in progress is dropped; finished chunk files are
    complete, so a rerun resumes).

    Outside the main thread (no signal handlers there) ``fn`` runs directly.
    """
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        return fn(stop)
    box: dict = {}

    def target():
        try:
            box["value"] = fn(stop)
        except BaseException as err:  # noqa: BLE001 - handed to the main thread
            box["error"] = err

    def handler(signum, frame):
        del signum, frame
        if stop.is_set():
            print(f"\nstopped; the chunk in progress is dropped. {message()}", file=sys.stderr, flush=True)
            os._exit(130)
        stop.set()
        print("\nCtrl-C: finishing the chunks in progress (Ctrl-C again to stop now)", file=sys.stderr, flush=True)

    previous = signal.signal(signal.SIGINT, handler)
    worker = threading.Thread(target=target, name="jaxtvfc-sweep", daemon=True)
    try:
        worker.start()
        while worker.is_alive():
            worker.join(0.2)
    finally:
        signal.signal(signal.SIGINT, previous)
    if "error" in box:
        raise box["error"]
    return box.get("value")


# --- dry run ------------------------------------------------------------------------------------------------


def _probe(g: Group, spec: SweepSpec, size: int, steps: int = 50,
           devices: Optional[Sequence] = None) -> tuple[float, float]:
    """(agent-steps per second, compile seconds) of a short warm run of group ``g`` (on
    ``devices`` as the run would use them)."""
    import jax.numpy as jnp
    import jax.random as jr

    from jaxtvfc.engine import batch
    from jaxtvfc.params import Params

    local = _pad(np.arange(min(size, g.size)), size)
    leaves = {n: np.asarray(getattr(g.params, n)) for n in g.params._fields}
    P = Params(**{n: jnp.asarray(a[local] if n in g.varying else np.broadcast_to(a, (size,) + a.shape))
                  for n, a in leaves.items()})
    if spec.noise == "common":
        key, mode = jr.key(spec.seed), "crn"
    else:
        key, mode = jr.split(jr.key(spec.seed), size), "independent"
    times = []
    for _ in range(2):
        t = time.perf_counter()
        batch.run_batch_fast(g.config, P, key, noise=mode, chunk_size=size, vary=g.varying, n_steps=steps,
                             devices=devices, bake_shared=True, engine=batch.choose_engine(
                                 g.config, work=float(g.size) * spec.seeds * g.config.n_agents * g.config.n_steps))
        times.append(time.perf_counter() - t)
    return size * steps * g.config.n_agents / times[1], max(times[0] - times[1], 0.0)


def dry_run(spec: SweepSpec, *, chunk_size: Optional[int] = None, memory: Optional[int] = None,
            devices=None, measure: bool = True) -> str:
    """What :func:`run_sweep` would do: variants, groups, chunk plan, time and memory estimates."""
    pl = plan(spec)
    import jax

    devs = resolve_devices(devices)
    n_dev = len(devs) if devs else jax.local_device_count()
    budget = memory if memory is not None else available_memory() // 2
    K = int(chunk_size) if chunk_size is not None else choose_chunk_size(pl, budget)
    chunks = chunk_plan(pl, K)
    rows = pl.n_variants * spec.seeds
    lines = [
        f"sweep {spec.name} (spec hash {spec.digest()}, {store.precision()})",
        f"variants: {pl.n_variants:,} x {spec.seeds} draw(s) = {rows:,} runs, noise {spec.noise}, seed {spec.seed}",
        "axes: " + ("; ".join(f"{a.field} {', '.join(a.keys)} ({len(a.points)}, {a.scale})" for a in spec.axes)
                     or "none"),
        f"structure groups: {len(pl.groups)} (one compiled kernel each)",
        "  group  variants  N  mode      steps  chunk  chunks  varying",
    ]
    agent_steps = 0
    for g in pl.groups:
        kg = min(K, _segment(spec, g))
        nc = sum(1 for c in chunks if c["group"] == g.index)
        agent_steps += g.size * spec.seeds * g.config.n_agents * g.config.n_steps
        lines.append(f"  {g.index:5d}  {g.size:8,d}  {g.config.n_agents:d}  {g.config.mode.value:8s}  "
                     f"{g.config.n_steps:5d}  {kg:5d}  {nc:6d}  {', '.join(g.varying) or '-'}")
    lines.append(f"chunks: {len(chunks)} of at most {K} runs"
                 + (" (--chunk-size)" if chunk_size is not None else f" (memory budget {_fmt_bytes(budget)})")
                 + f", on {n_dev} device(s)")
    lines.append(f"memory: ~{_fmt_bytes(estimate_memory(pl, K))} peak (estimate)")
    lines.append(f"work: {agent_steps:.3g} agent-steps")
    if measure:
        g0 = max(pl.groups, key=lambda g: g.size)
        rate, compile_s = _probe(g0, spec, min(K, _segment(spec, g0), 1024), devices=devs)
        est = agent_steps / rate + compile_s * len(pl.groups)
        lines.append(f"time: ~{_fmt_time(est)} (measured {rate:.3g} agent-steps/s on group {g0.index} "
                     f"with a short warm run; compile ~{compile_s:.0f} s per group)")
    return "\n".join(lines)
