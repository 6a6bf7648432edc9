r"""``jaxtvfc bench``: the throughput of what users run, beside its comparators, in one run.

Writes ``REPORT.md``, ``throughput.csv`` (one row per measurement) and ``run_info.json`` (every
number, the machine, the timings) under ``--out`` (default ``results/bench``; ``--quick``:
``results/quick/bench``) and prints the report. Everything below comes from one process on one
machine, so the ratios are meaningful even where the absolute rates are not:

* **headline**: the shipped strength x gain sweep (``sweeps/studies/strength_x_gain.toml``: common
  noise, additive attack on agent 1, ``kappa_g`` swept, one structure group per resilience mode;
  N = 6, 60 s at dt = 0.01), planned by :func:`jaxtvfc.sweep.plan` and run chunk by chunk by
  :func:`jaxtvfc.sweep.run.run_chunks` (the code path of ``jaxtvfc sweep``), in agent-steps/s and
  variants/s (full 6000-step runs), float64 and float32, with the compile time of every structure
  group on its own. The shipped grid (8 x 8 points per mode) is too small for a stable rate, so
  the full preset runs the same axes with more points (:func:`workload_plan`); the report says how
  many;
* beside it (the sweep's kernel, :func:`jaxtvfc.engine.run`, on the headline group's
  Params, fewer steps: the kernel is a ``lax.scan``, so its cost per step is constant): the
  independent-noise rate (the sweep's ``noise = "independent"``), N in {6, 24, 96}, a batch-size
  scan up to ``--max-batch`` (1e6 on a GPU, memory checked up front with :mod:`jaxtvfc.resources`);
* the batched NumPy implementation (:mod:`jaxtvfc.analysis.numpy_batched`) and the plain NumPy
  reference (the suite's oracle ``tests/reference/closed_loop_np.py``, loaded from the checkout
  when there is one: it is not in the wheel, and an installed bench skips its row with a line
  saying so) on the same work (a few steps; rate per step), with a check that both agree with
  the kernel on the same noise;
* the yardstick ``../shared/perf/proto_jax.py`` (outside the repository; run as subprocesses, its
  best single-process layout in float32 and float64 and the 2-device run), when it is there;
* peak RSS of fresh subprocesses at two variant counts;
* the issue's targets, each with its measured value and *met* / *not met*, computed.

Sections. Each part of the report is a :class:`Section` in :data:`SECTIONS`: a ``measure``
function ``(Bench) -> list of row dicts`` and an optional ``render`` ``(Bench, rows) -> lines``
(default: a table of the rows). A new comparison (e.g. the batching engines) is one function
decorated with :func:`section`; the targets read the rows of the sections they need.

Float64 is enabled by the CLI before this module is imported; float32 rows run with x64 off
(what ``jaxtvfc sweep --float32`` does), so the plan, the Params and the kernel are float32.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import dataclasses
import functools
import hashlib
import json
import os
import platform
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from collections.abc import Callable, Sequence
from typing import Any, Optional

import numpy as np

SPEC = "studies/strength_x_gain.toml"
"""The headline workload: a shipped sweep spec (relative to the shipped ``sweeps/`` folder)."""
HEADLINE_MODE = "cl_gain"
"""The structure group whose rate is the headline (the full pipeline: EIF + KL + gain tuning)."""
YARDSTICK = Path("..") / "shared" / "perf" / "proto_jax.py"
"""The yardstick, relative to the repository root (it is not part of the project)."""
YARDSTICK_ARGS = ("--impl", "soa", "--filt", "scalar", "--layout", "tuple", "--rng", "crn")
"""The yardstick's best single-process layout (its README)."""

# Batch sizes of the batch-size scan (capped by --max-batch) and the default caps.
BATCH_SIZES = (1_000, 10_000, 100_000, 1_000_000)
MAX_BATCH = {"full": {"cpu": 10_000, "accelerator": 1_000_000},
             "quick": {"cpu": 1_000, "accelerator": 100_000},
             "tiny": {"cpu": 8, "accelerator": 8},
             "device": {"cpu": 1_000_000, "accelerator": 1_000_000}}  # refused on CPU (check_preset)

PRESETS = {
    # points: points per numeric axis of the headline grid (None = the shipped grid); modes: the
    # structure groups run (None = every mode of the spec); draws: draws of the headline group
    # (draw 0 compiles, later draws give the warm rate; the other groups run draw 0 only).
    "full": dict(points=128, modes=None, draws=2, dtypes=("float64", "float32"), target_s=1.0,
                 min_steps=8, max_steps=600, independent_dtypes=("float64", "float32"),
                 agents=(6, 24, 96), agents_B=4096, batch_dtypes=("float64", "float32"),
                 engine_dtypes=("float64", "float32"), engines_B=16384, np_plain_steps=200, np_batched_steps=10,
                 agree_steps=150, yardstick=dict(B=10_000, T=6000, budget=8, reps=3, timeout=600),
                 rss=(10_000, 100_000), rss_chunk=4096, rss_steps=10,
                 swarm=(1_000, 3_000, 10_000), swarm_B=64, swarm_steps=20, swarm_dtypes=("float64",),
                 swarm_memory=(1_000, 3_000, 10_000), vector_width=dict(B=16384, steps=300, reps=2), scale=True),
    "quick": dict(points=None, modes=(HEADLINE_MODE,), draws=2, dtypes=("float64", "float32"),
                  target_s=0.3, min_steps=8, max_steps=200, independent_dtypes=("float64",),
                  agents=(), agents_B=256, batch_dtypes=("float64",), engine_dtypes=(), engines_B=256, np_plain_steps=30, np_batched_steps=4, agree_steps=60,
                  yardstick=None, rss=None, rss_chunk=1024, rss_steps=10),
    # An accelerator (refused on CPU): the headline group through the sweep path on ~1e5 variants
    # (317 x 317 points), the kernel at B = 1e5 and 1e6 (batch section), the yardstick at B = 1e6,
    # peak host memory at 1e5 and 1e6 variants, N up to 3,000; about 5 minutes on an H100-class card.
    "device": dict(points=317, modes=(HEADLINE_MODE,), draws=2, dtypes=("float32", "float64"), target_s=1.0,
                   min_steps=8, max_steps=300, independent_dtypes=("float64",), agents=(6, 96),
                   agents_B=100_000, batch_dtypes=("float32", "float64"), batch_sizes=(100_000, 1_000_000),
                   engine_dtypes=(), engines_B=256, np_plain_steps=10, np_batched_steps=3, agree_steps=30,
                   yardstick=dict(B=1_000_000, T=600, budget=8, reps=1, timeout=150),
                   rss=(100_000, 1_000_000), rss_chunk=100_000, rss_steps=10,
                   swarm=(1_000, 3_000), swarm_B=1_000, swarm_steps=50, swarm_dtypes=("float32", "float64")),
    "tiny": dict(points=2, modes=(HEADLINE_MODE,), draws=2, dtypes=("float64", "float32"),
                 target_s=0.05, min_steps=4, max_steps=20, independent_dtypes=(),
                 agents=(), agents_B=8, batch_dtypes=(), engine_dtypes=(), engines_B=8, np_plain_steps=5, np_batched_steps=3, agree_steps=20,
                 yardstick=dict(B=8, T=200, budget=1, reps=1, timeout=120), rss=None, rss_chunk=4,
                 rss_steps=5),
}

TARGETS = dict(like_for_like=0.7, scaling=1.8, agents_96=0.5, compile_headline_s=5.0, compile_96_s=6.0,
               vs_yardstick=0.5, headline_f64=2e7, headline_f32=4e7, independent_f64=1e7,
               vs_numpy_batched=20.0, vs_numpy_plain=1e4, compile_s=10.0, rss_flat=0.10, swarm_memory=0.25)
"""The targets of issue 22 (``like_for_like``: headline / yardstick at the same device count (2)
and dtype; ``scaling``: the headline's 2-device rate / its 1-device rate; ``agents_96``: the
per-agent-step rate at N = 96 / at N = 6; compile of the headline group and at N = 96;
``swarm_memory``: the largest relative gap between the memory estimate and the measured peak of the
swarm runs) and those of
issue 11 kept as rows (``vs_yardstick``: the headline on every device / the 1-device yardstick;
``rss_flat``: peak-RSS growth beyond the result table's, as a fraction of the smaller run's peak,
that still counts as flat)."""


# --------------------------------------------------------------------------------------------
# Sections


@dataclasses.dataclass
class Bench:
    """What the sections share: the preset, the machine, and the rows measured so far."""

    preset: str
    P: dict
    log: Callable[..., Any]
    machine: dict
    batch_sizes: tuple
    yardstick: Optional[Path]
    rows: dict = dataclasses.field(default_factory=dict)  # section name -> rows
    notes: dict = dataclasses.field(default_factory=dict)  # section name -> report lines
    wall: dict = dataclasses.field(default_factory=dict)  # section name -> seconds

    def note(self, name: str, line: str) -> None:
        """Add a line under section ``name`` of the report."""
        self.notes.setdefault(name, []).append(line)

    def headline(self, dtype: str, devices: Optional[int] = None) -> Optional[dict]:
        """The headline row (the ``cl_gain`` group of the sweep) at ``dtype`` on ``devices``
        devices (default: the most devices it ran on, the sweep's default: every local device)."""
        rows = [r for r in self.rows.get("headline", []) if r["dtype"] == dtype and r["mode"] == HEADLINE_MODE
                and (devices is None or r.get("devices", 1) == devices)]
        return max(rows, key=lambda r: r.get("devices", 1)) if rows else None


@dataclasses.dataclass(frozen=True)
class Section:
    """One part of the benchmark: ``measure(bench) -> rows`` and how the report shows them."""

    name: str
    title: str
    measure: Callable[[Bench], list]
    render: Optional[Callable[[Bench, list], list]] = None
    columns: tuple = ()


SECTIONS: list[Section] = []
"""The sections, in report order (the order they are defined in)."""


def section(name: str, title: str, columns: Sequence[str] = (), render=None):
    """Register ``measure`` as a section of the benchmark (decorator)."""

    def register(measure):
        SECTIONS.append(Section(name, title, measure, render, tuple(columns)))
        return measure

    return register


# --------------------------------------------------------------------------------------------
# The machine


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def _device_memory(d) -> Optional[int]:
    """Memory of a device in bytes as its runtime reports it (``None`` on CPU)."""
    try:
        stats = d.memory_stats() or {}
    except Exception:  # noqa: BLE001 - not every backend implements memory_stats
        return None
    limit = stats.get("bytes_limit")
    return int(limit) if limit else None


def describe_machine(devices=None) -> dict:
    """The machine as detected now: JAX devices (platform, kind, memory), CPU, cores, load."""
    import jax

    devices = list(jax.devices() if devices is None else devices)
    try:
        host = len(jax.devices("cpu"))
    except RuntimeError:
        host = 0
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    return dict(
        cpu=_cpu_model(), cores=os.cpu_count(), platform=platform.platform(), python=platform.python_version(),
        jax=jax.__version__, host_devices=host, load=load, xla_flags=os.environ.get("XLA_FLAGS", ""),
        devices=[dict(platform=d.platform, kind=d.device_kind, id=d.id, memory=_device_memory(d)) for d in devices],
        accelerator=any(d.platform != "cpu" for d in devices), device_note=device_note(devices),
    )


def device_note(devices) -> str:
    """One sentence on what the JAX rows ran on, from the devices JAX detected at run time.

    Args:
        devices: ``jax.devices()`` (anything with ``platform`` and ``device_kind``), the default
            device first.

    Returns:
        The detected devices by platform and kind, and which one ran the JAX rows.
    """
    counts: dict = {}
    for d in devices:
        counts[(d.platform, d.device_kind)] = counts.get((d.platform, d.device_kind), 0) + 1
    listed = ", ".join(f"{n} x {plat} ({kind})" for (plat, kind), n in counts.items())
    first = devices[0]
    accel = sorted({f"{d.platform} ({d.device_kind})" for d in devices if d.platform != "cpu"})
    return (f"Devices detected by JAX: {listed}; accelerators: {', '.join(accel) if accel else 'none'}. "
            f"The JAX rows ran on the default device, {first.platform} ({first.device_kind}); the NumPy "
            "rows on the host CPU.")


def _machine_lines(m: dict) -> list:
    mem = [f"{d['platform']} {d['id']} ({d['kind']}, {d['memory'] / 2**30:.0f} GiB)" for d in m["devices"]
           if d["memory"]]
    busy = m["load"] > 0.7 * (m["cores"] or 1)
    return [f"Machine: {m['cpu']}, {m['cores']} cores, {m['host_devices']} JAX host device(s); "
            f"{m['platform']}; Python {m['python']}, JAX {m['jax']}.",
            m["device_note"] + (f" Device memory: {', '.join(mem)}." if mem else ""),
            f"XLA_FLAGS: `{m.get('xla_flags') or '(none)'}` (the entry point's host devices and SIMD width, "
            "`jaxtvfc.resources.configure_process`; the yardstick's subprocesses inherit them).",
            f"Load average at start {m['load']:.1f} on {m['cores']} cores"
            + (" (the machine was shared: the rates are noisy and pessimistic; compare ratios)." if busy else ".")]


# --------------------------------------------------------------------------------------------
# The workload: the shipped sweep spec, planned by the sweep layer


def _scaled_values(values: list, n: int) -> list:
    """``n`` points spanning the first to the last of ``values`` (geometric when they keep one
    sign and are nonzero, as the shipped attack strengths do; else linear), vectors component-wise."""
    a = np.asarray(values[0], float)
    b = np.asarray(values[-1], float)
    s = np.linspace(0.0, 1.0, n)[:, None]
    geo = bool(np.all(a * b > 0))
    if geo:
        pts = np.sign(a) * np.exp(np.log(np.abs(a)) + s * (np.log(np.abs(b)) - np.log(np.abs(a))))
    else:
        pts = a + s * (b - a)
    pts = pts.reshape((n,) + np.shape(values[0]))
    return [p.tolist() if np.ndim(p) else float(p) for p in pts]


def _scale_axis(entry: dict, n: int) -> dict:
    """A grid axis of the spec with ``n`` points over the same range (category axes unchanged)."""
    entry = dict(entry)
    for kind in ("linspace", "logspace"):
        if kind in entry:
            entry[kind] = [entry[kind][0], entry[kind][1], int(n)]
            return entry
    vals = entry.get("values") or []
    numeric = all(isinstance(v, (int, float)) or (isinstance(v, list) and all(
        isinstance(x, (int, float)) for x in v)) for v in vals)
    if numeric and len(vals) >= 2:
        entry["values"] = _scaled_values(vals, n)
    return entry


def workload_document(points: Optional[int] = None, modes: Optional[Sequence[str]] = None,
                      n_agents: Optional[int] = None, noise: Optional[str] = None) -> tuple[dict, Path]:
    """The shipped spec :data:`SPEC` as a document, optionally scaled or restricted.

    Args:
        points: points per numeric grid axis (same range; ``None``: as shipped).
        modes: keep only these values of the ``scenario.mode`` axis.
        n_agents: set ``scenario.n_agents``.
        noise: the spec's noise mode (``"common"`` as shipped, or ``"independent"``).

    Returns:
        ``(document, path of the shipped file)``.
    """
    from jaxtvfc import io as _resources

    path = _resources.scenario_file(SPEC)
    doc = tomllib.loads(path.read_text())
    sw = doc["sweep"]
    grid = [copy.deepcopy(e) for e in sw.get("grid", [])]
    if points is not None:
        grid = [_scale_axis(e, points) for e in grid]
    if modes is not None:
        for e in grid:
            if e["key"] == "scenario.mode":
                e["values"] = [m for m in e["values"] if m in modes]
    sw["grid"] = grid
    if n_agents is not None:
        sw["set"] = dict(sw.get("set", {}), **{"scenario.n_agents": int(n_agents)})
    if noise is not None:
        sw["noise"] = noise
    return doc, path


def workload_plan(**kw):
    """``(spec, plan)`` of :func:`workload_document` through the sweep layer (at the current
    precision: float32 when x64 is off)."""
    import jaxtvfc.sweep as sweep_spec

    doc, path = workload_document(**kw)
    spec = sweep_spec.parse_spec(doc, path.parent, path.stem)
    return spec, sweep_spec.plan(spec)


REFERENCE = Path("tests") / "reference" / "closed_loop_np.py"
"""The plain NumPy reference of the closed loop, relative to the repository root: the suite's
oracle, not shipped in the wheel."""


def _reference():
    """``(module or None, where it was looked for)``: the plain NumPy reference of the closed loop,
    loaded from the checkout this package is imported from (``analysis/`` sits at its root)."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / REFERENCE
    if not path.is_file():
        return None, str(path)
    spec = importlib.util.spec_from_file_location("_jaxtvfc_bench_closed_loop_np", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod, str(path)


def _desired_table(cfg, params, n_steps: int) -> list:
    """The library's desired motion (:func:`jaxtvfc.trajectories.desired`) at steps ``0..n_steps-1``
    as NumPy ``(h, h_dot, h_ddot)`` per step, computed before any NumPy comparator is timed (the
    batched NumPy implementation takes the shared desired motion as an input)."""
    import jax
    import jax.numpy as jnp

    from jaxtvfc import trajectories

    dtype = params.x0.dtype
    t = jnp.arange(n_steps, dtype=dtype) * jnp.asarray(cfg.dt, dtype)
    h, hd, hdd = (np.asarray(a, np.float64) for a in
                  jax.jit(jax.vmap(lambda s: trajectories.desired(cfg, params, s)))(t))
    return [(h[k], hd[k], hdd[k]) for k in range(n_steps)]


def _headline_group(pl):
    return next(g for g in pl.groups if g.config.mode.value == HEADLINE_MODE)


def _describe_axes(spec) -> str:
    return "; ".join(f"`{', '.join(a.keys)}` {len(a.points)} point{'s' if len(a.points) > 1 else ''}"
                     for a in spec.axes)


def _twin_note(spec, g) -> str:
    """How the kernel runs the attack-free twin for group ``g``: once per chunk, once per group of
    variants with the same non-attack numbers (counted on the group's Params), or per variant."""
    from jaxtvfc import attacks
    from jaxtvfc.engine import _twin

    if not g.config.reference_twin:
        return "off"
    if spec.noise != "common":
        return "one per variant (independent noise)"
    p = chunk_params(g, g.size)
    groups, _, _ = _twin.twin_groups(p, tuple(f in g.varying for f in p._fields), False)
    if groups == 1:
        return "one, shared by the chunk"
    varying = [v for v in g.varying if v not in attacks.ATTACK_FIELDS]
    return f"one per group: {groups} groups for {g.size:,} variants (`{', '.join(varying)}` vary)"


@contextlib.contextmanager
def _precision(dtype: str):
    """Run the block with x64 on (``float64``) or off (``float32``), as ``jaxtvfc sweep`` would."""
    import jax

    before = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", dtype == "float64")
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", before)


# --------------------------------------------------------------------------------------------
# Timing


_COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                   "/jax/core/compile/backend_compile_duration")


class _CompileClock:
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
        if event in _COMPILE_EVENTS:
            end = time.perf_counter()
            self.spans.append((end - float(duration_secs), end))

    @property
    def total(self) -> float:
        out, reach = 0.0, -np.inf
        for a, b in sorted(self.spans):
            if b > reach:
                out += b - max(a, reach)
                reach = b
        return out

    def register(self):
        if not self.registered:
            import jax

            jax.monitoring.register_event_duration_secs_listener(self)
            self.registered = True


_CLOCK = _CompileClock()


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


def _pin_child_to_one_core() -> None:  # a subprocess's preexec_fn: before it starts any thread
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def timed(fn: Callable[[], Any]) -> tuple[Any, float, float]:
    """``(fn(), wall seconds, of which compiling)``; ``fn`` must return host data (synchronous)."""
    _CLOCK.register()
    c0, t0 = _CLOCK.total, time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0, _CLOCK.total - c0


def _steps_for(b: Bench, work_per_step: float, guess_rate: float) -> int:
    P = b.P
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


def _keys(spec, draw: int, B: int, noise: str):
    """The sweep's noise keys of draw ``draw`` (:func:`jaxtvfc.noise.fold_key`): one key (common),
    or one per variant."""
    import jax.random as jr
    import numpy as np

    from jaxtvfc.noise import fold_key

    if noise == "common":
        return fold_key(jr.key(spec.seed), draw)
    return fold_key(jr.key(spec.seed), draw, np.arange(B))


def kernel_rate(spec, g, B: int, steps: int, noise: str) -> dict:
    """Rate of the sweep's kernel on ``B`` variants of group ``g`` for ``steps`` steps: a first
    call (compiles) on draw 0, a timed call on draw 1 (same compiled kernel)."""
    from jaxtvfc import engine

    params = chunk_params(g, B)

    def call(draw):
        return engine.run(g.config, params, _keys(spec, draw, B, noise), vary=g.varying, noise=noise,
                          engine=engine.Engine(engine.choose_engine(g.config),  # a full-length run's engine
                                               bake_shared=True),  # as the sweep runs it
                          chunks=B, record=engine.Record(n_steps=steps)).summary

    _, _, comp = timed(lambda: call(0))
    out, wall, again = timed(lambda: call(1))
    wall -= again  # a second call compiles nothing (the kernel is cached); if it did, it is not run time
    N = g.config.n_agents
    digest = hashlib.sha256(b"".join(np.ascontiguousarray(np.asarray(x)).tobytes() for x in out)).hexdigest()[:16]
    return dict(N=N, B=B, n_steps=steps, wall_s=wall, compile_s=comp, agent_steps_per_s=B * N * steps / wall,
                recompile_s=again, out_dtype=str(np.asarray(out.restoration).dtype), digest=digest)


# --------------------------------------------------------------------------------------------
# Headline: the shipped sweep through the sweep path


def _render_headline(b: Bench, rows: list) -> list:
    L = ["| dtype | group (mode) | devices | cores | variants per chunk | twin | compile [s] | agent-steps/s "
         "| variants/s (60 s runs) | rate from |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        mark = "**" if r["mode"] == HEADLINE_MODE else ""
        L.append(f"| {r['dtype']} | {r['group']} ({r['mode']}) | {r.get('devices', 1)} | {r.get('cores', '-')} | "
                 f"{r['B']} | {r['twin']} | "
                 f"{r['compile_s']:.1f} | {mark}{r['agent_steps_per_s']:.3g}{mark} | {r['variants_per_s']:.3g} | "
                 f"{r['rate_from']} |")
    if rows:
        L += ["", f"The headline is group `{HEADLINE_MODE}` (bold), on every local device (the sweep's default) "
              "and, where there are several, on one device too (the like-for-like comparison with the "
              "yardstick's 1-device run, and the headline's own scaling). The 1-device runs, here and the "
              "yardstick's, are pinned to one core (every thread, `one_core`): unpinned, XLA's CPU runtime spreads "
              "one device's fused loops over the thread pool and a 1-device run uses most of both cores. Compile = "
              "JAX's own tracing, lowering and XLA compile time during the group's first chunk (`jax.monitoring`); "
              "the compile target reads the runs on every device (a pinned run compiles on one core)."]
    return L


@section("headline", "Headline: the shipped strength x gain sweep, through the sweep path", render=_render_headline)
def measure_headline(b: Bench) -> list:
    """Every structure group of the (scaled) shipped sweep, chunk by chunk through
    :func:`jaxtvfc.sweep.run.run_chunks`, full 6000-step runs. Group ``cl_gain`` runs ``draws``
    draws (draw 0 compiles; the rate is from the later ones); the others draw 0 (rate = its wall
    time minus its compile time)."""
    import jax

    from jaxtvfc.resources import memory_budget
    from jaxtvfc.sweep import run as sweep_run

    rows = []
    for dname in b.P["dtypes"]:
        with _precision(dname):
            spec, pl = workload_plan(points=b.P["points"], modes=b.P["modes"])
            K = sweep_run.choose_chunk_size(pl, memory_budget())
            ctx = sweep_run.SweepContext.build(spec, K, pl)
            if dname == b.P["dtypes"][0]:
                b.note("headline", f"Workload: `{SPEC}` ({spec.noise} noise, {spec.seeds} draws in the spec), "
                       f"axes {_describe_axes(spec)} = {pl.n_variants:,} variants in {len(pl.groups)} "
                       f"structure group(s); chunk size {K} (what `jaxtvfc sweep` picks here). "
                       + ("Grid as shipped." if b.P["points"] is None else
                          f"The shipped grid has 8 x 8 points per mode, too few variants per chunk for a "
                          f"stable rate: the numeric axes run {b.P['points']} points over the same ranges."))
            n_local = jax.local_device_count()
            for g, ndev in [(g, n) for g in pl.groups for n in
                            ((n_local, 1) if g.config.mode.value == HEADLINE_MODE and n_local > 1 else (n_local,))]:
                # The headline group runs on every local device (the sweep's default) and, like for
                # like with the yardstick's 1-device run, on one device.
                devs = None if ndev == n_local else jax.local_devices()[:ndev]
                ndraw = min(b.P["draws"] if g.config.mode.value == HEADLINE_MODE else 1, spec.seeds)
                waves = []
                for d in range(ndraw):
                    for c in ctx.chunks:
                        if c["group"] == g.index and d * g.size <= c["start"] < (d + 1) * g.size:
                            frames: list = []
                            with one_core() if ndev == 1 and n_local > 1 else contextlib.nullcontext():
                                _, wall, comp = timed(lambda c=c, frames=frames, devs=devs: sweep_run.run_chunks(
                                    ctx, [c], lambda _c, f, frames=frames: frames.append(f), devices=devs))
                            float_dtypes = {str(t) for t in frames[0].dtypes if t.kind == "f"}
                            if float_dtypes != {dname}:
                                raise RuntimeError(f"{dname} sweep returned columns of {float_dtypes}")
                            waves.append(dict(draw=d, rows=c["stop"] - c["start"], wall=wall, compile=comp))
                cold = [w for w in waves if w["draw"] == 0]
                warm = [w for w in waves if w["draw"] > 0]
                timed_waves = warm or cold
                wall = sum(w["wall"] - (w["compile"] if not warm else 0.0) for w in timed_waves)
                n = sum(w["rows"] for w in timed_waves)
                N, T = g.config.n_agents, g.config.n_steps
                r = dict(dtype=dname, group=g.index, mode=g.config.mode.value, devices=ndev,
                         cores=1 if ndev == 1 else b.machine["cores"], N=N,
                         B=K if K < g.size else g.size, n_steps=T, twin=_twin_note(spec, g),
                         compile_s=sum(w["compile"] for w in cold), wall_s=wall,
                         agent_steps_per_s=n * N * T / wall, variants_per_s=n / wall,
                         rate_from=(f"draw(s) {', '.join(str(d) for d in sorted({w['draw'] for w in warm}))}"
                                    if warm else "draw 0 minus its compile time"))
                rows.append(r)
                b.log(f"  {dname} group {g.index} ({r['mode']}, {ndev} device(s)): {r['agent_steps_per_s']:.3g} agent-steps/s, "
                      f"{r['variants_per_s']:.3g} variants/s, compile {r['compile_s']:.1f} s")
    return rows


# --------------------------------------------------------------------------------------------
# Beside it: independent noise, agents, batch size (the sweep's kernel, fewer steps)


@section("independent", "Independent noise (the sweep's `noise = \"independent\"`: one key per variant)",
         columns=("dtype", "N", "B", "n_steps", "compile_s", "agent_steps_per_s"))
def measure_independent(b: Bench) -> list:
    """The headline group with the spec's noise set to ``independent`` (per-variant keys
    ``fold_in(fold_in(key(seed), draw), variant)``), at the chunk size ``jaxtvfc sweep`` picks
    for it (half the common-noise chunk: the twin is per variant, :func:`jaxtvfc.sweep.run.max_chunk`)."""
    from jaxtvfc.resources import memory_budget
    from jaxtvfc.sweep import run as sweep_run

    rows = []
    for dname in b.P["independent_dtypes"]:
        with _precision(dname):
            spec, pl = workload_plan(points=b.P["points"], modes=(HEADLINE_MODE,), noise="independent")
            g = _headline_group(pl)
            head = b.headline(dname)
            B = min(sweep_run.choose_chunk_size(pl, memory_budget()), g.size)
            guess = head["agent_steps_per_s"] / 3 if head else 1e6
            steps = _steps_for(b, B * g.config.n_agents, guess)
            r = dict(dtype=dname, **kernel_rate(spec, g, B, steps, "independent"))
            rows.append(r)
            b.log(f"  independent {dname} B={B}: {r['agent_steps_per_s']:.3g} agent-steps/s")
    return rows


@section("agents", "Agents: N in {6, 24, 96} (headline workload, common noise)",
         columns=("dtype", "N", "B", "n_steps", "compile_s", "agent_steps_per_s"))
def measure_agents(b: Bench) -> list:
    """The headline group (shipped grid) with ``scenario.n_agents`` set, common noise."""
    rows = []
    for dname in b.P["dtypes"]:
        with _precision(dname):
            for N in b.P["agents"]:
                spec, pl = workload_plan(modes=(HEADLINE_MODE,), n_agents=N)
                g = _headline_group(pl)
                head = b.headline(dname)
                guess = head["agent_steps_per_s"] if head else 1e6
                B = b.P["agents_B"]
                r = dict(dtype=dname, **kernel_rate(spec, g, B, _steps_for(b, B * N, guess), "common"))
                rows.append(r)
                b.log(f"  N={N} {dname} B={B}: {r['agent_steps_per_s']:.3g} agent-steps/s "
                      f"(compile {r['compile_s']:.1f} s)")
    return rows


_WIDTH_SCRIPT = r"""
import json, sys
import jax
if sys.argv[1] == "float64":
    jax.config.update("jax_enable_x64", True)
from jaxtvfc.analysis import bench
spec, pl = bench.workload_plan(points=128, modes=(bench.HEADLINE_MODE,))
g = bench._headline_group(pl)
r = bench.kernel_rate(spec, g, int(sys.argv[2]), int(sys.argv[3]), "common")
print(json.dumps(dict(compile_s=r["compile_s"], agent_steps_per_s=r["agent_steps_per_s"], digest=r["digest"])))
"""


@section("vector_width", "Vector width: the headline kernel with XLA's preferred SIMD width at 256 and 512 bits "
         "(fresh subprocesses side by side, the same chunk)",
         columns=("dtype", "width", "B", "n_steps", "compile_s", "agent_steps_per_s", "vs_256", "same_numbers"))
def measure_vector_width(b: Bench) -> list:
    """The evidence for :func:`jaxtvfc.resources.preferred_vector_width` on this machine: the
    headline group's kernel (one chunk, common noise) with ``--xla_cpu_prefer_vector_width`` at
    256 and 512 (everything else in ``XLA_FLAGS`` as the bench runs), alternated ``reps`` times;
    the rate is the best of the reps, and the summaries' digests must agree."""
    from jaxtvfc.resources import VECTOR_WIDTH_FLAG

    V = b.P.get("vector_width")
    if not V:
        b.note("vector_width", "Skipped in this preset.")
        return []
    base = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(VECTOR_WIDTH_FLAG)]
    rows = []
    for dname in b.P["dtypes"]:
        best: dict = {}
        for _ in range(V["reps"]):
            for width in (256, 512):
                env = dict(os.environ, XLA_FLAGS=" ".join(base + [f"{VECTOR_WIDTH_FLAG}={width}"]))
                r = subprocess.run([sys.executable, "-c", _WIDTH_SCRIPT, dname, str(V["B"]), str(V["steps"])],
                                   capture_output=True, text=True, timeout=600, env=env)
                if r.returncode != 0:
                    b.note("vector_width", f"{dname} at {width} bits failed: {r.stderr.strip()[-300:]}")
                    continue
                d = json.loads(r.stdout.strip().splitlines()[-1])
                if width not in best or d["agent_steps_per_s"] > best[width]["agent_steps_per_s"]:
                    best[width] = d
        for width, d in sorted(best.items()):
            rows.append(dict(dtype=dname, width=width, B=V["B"], n_steps=V["steps"], compile_s=d["compile_s"],
                             agent_steps_per_s=d["agent_steps_per_s"],
                             vs_256=d["agent_steps_per_s"] / best[256]["agent_steps_per_s"] if 256 in best else None,
                             same_numbers=str(d["digest"] == best[256]["digest"]) if 256 in best else "-"))
            b.log(f"  {dname} {width} bits: {d['agent_steps_per_s']:.3g} agent-steps/s")
    return rows


@section("swarm", "Thousands of agents: N in {1,000, 3,000, 10,000} (headline workload, common noise, sparse graph)",
         columns=("dtype", "N", "E", "B", "n_steps", "compile_s", "agent_steps_per_s", "variants_per_s"))
def measure_swarm(b: Bench) -> list:
    """The headline group with ``scenario.n_agents`` = 1,000 and 3,000 (the shipped ring with
    chords: 2-3 neighbours per agent), a small batch, few steps; variants/s counts complete
    6000-step runs at this rate (the kernel is a ``lax.scan``: the cost per step is constant)."""
    rows = []
    for dname in b.P.get("swarm_dtypes", ()):
        with _precision(dname):
            for N in b.P["swarm"]:
                spec, pl = workload_plan(modes=(HEADLINE_MODE,), n_agents=N)
                g = _headline_group(pl)
                B = b.P["swarm_B"]
                r = dict(dtype=dname, E=g.config.n_edges,
                         **kernel_rate(spec, g, B, b.P["swarm_steps"], "common"))
                r["variants_per_s"] = r["agent_steps_per_s"] / (N * g.config.n_steps)
                rows.append(r)
                b.log(f"  N={N} {dname} B={B}: {r['agent_steps_per_s']:.3g} agent-steps/s, "
                      f"{r['variants_per_s']:.3g} variants/s (compile {r['compile_s']:.1f} s)")
    return rows


SWARM_SCENARIO = "studies/base_sim.toml"
"""The swarm memory rows' scenario (relative to the shipped ``sweeps/``): the studies' base, a ring
with chords, its agent count overridden."""


@section("swarm_memory", "Thousands of agents: the memory estimate against the measured peak "
         "(fresh `jaxtvfc run` processes, 100 steps, ring with chords)",
         columns=("N", "record_every", "columns", "estimate_mib", "peak_mib", "estimate_over_peak", "wall_s"))
def measure_swarm_memory(b: Bench) -> list:
    """Peak RSS of ``jaxtvfc run`` (summary only, and recording every step into
    ``timeseries.parquet``) at each N of the preset's ``swarm_memory``, beside the estimate the
    command checked before it ran; both from its ``run_info.json`` (``memory_estimate_bytes``:
    :func:`jaxtvfc.resources.check_run`; ``peak_rss_bytes``: the child's own ``VmHWM``, which a
    parent's ``wait4`` cannot give: a child started by ``vfork`` + ``exec`` reports its parent's
    peak there)."""
    import tempfile

    from jaxtvfc import io as _io

    rows = []
    base = _io.sweeps_dir() / SWARM_SCENARIO
    for N in b.P.get("swarm_memory", ()):
        for every in (0, 1):
            with tempfile.TemporaryDirectory(prefix="jaxtvfc-bench-") as tmp:
                out = Path(tmp) / "run"
                cmd = [sys.executable, "-m", "jaxtvfc", "run", str(base), f"scenario.n_agents={N}",
                       "scenario.duration=1.0", "metrics.window=[0.2, 0.8]", "attack[0].t_start=0.3",
                       "--record-every", str(every), "--no-plot", "--quiet", "--out", str(out)]
                t0 = time.perf_counter()
                r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
                wall = time.perf_counter() - t0
                if r.returncode != 0:
                    b.note("swarm_memory", f"N = {N:,}, record_every = {every}: the run failed "
                           f"({r.stderr.strip()[-300:]})")
                    continue
                info = json.loads((out / "run_info.json").read_text())
                est = info["memory_estimate_bytes"] / 2**20
                peak = (info.get("peak_rss_bytes") or float("nan")) / 2**20
            r = dict(N=N, record_every=every, columns=4 + N * 13 if every else 0, estimate_mib=est,
                     peak_mib=peak, estimate_over_peak=est / peak, wall_s=wall)
            rows.append(r)
            b.log(f"  N={N:,} record_every={every}: peak {peak:.0f} MiB, estimate {est:.0f} MiB "
                  f"({r['estimate_over_peak']:.2f}x)")
    return rows


@functools.lru_cache(maxsize=2)
def _memory_basis(x64: Optional[bool] = None):
    """(Config, one variant's Params, its bytes) of the headline group, per precision (cached)."""
    del x64  # the cache key: the plan's dtype follows the precision
    _, pl = workload_plan(modes=(HEADLINE_MODE,))
    g = _headline_group(pl)
    one = g.params._replace(**{n: getattr(g.params, n)[0] for n in g.varying})
    return g.config, one, sum(int(np.asarray(x).nbytes) for x in one)


def plan_batch_sizes(preset: str, machine: dict, max_batch: Optional[int] = None) -> tuple[tuple, list]:
    """The batch sizes of the batch-size scan, checked against the memory of the device.

    Sizes are :data:`BATCH_SIZES` below the cap plus the cap; the cap is ``max_batch`` or the
    preset's default for the machine (:data:`MAX_BATCH`: 1e6 with an accelerator). The memory of
    each size (:func:`jaxtvfc.resources.estimate_memory` of the headline group at that batch, plus
    its batched Params) is compared with the default device's memory (an accelerator's
    ``bytes_limit``, else :func:`jaxtvfc.resources.machine_memory`).

    Returns:
        ``(sizes that fit, notes)``.

    Raises:
        ResourceError: on ``--max-batch`` when it is below 1 or when the size asked for does
            not fit.
    """
    from jaxtvfc import resources

    if max_batch is not None and int(max_batch) < 1:
        raise resources.ResourceError("--max-batch", f"must be >= 1, got {max_batch}")
    kind = "accelerator" if machine["accelerator"] else "cpu"
    cap = int(max_batch) if max_batch is not None else MAX_BATCH[preset][kind]
    sizes = [s for s in PRESETS[preset].get("batch_sizes", BATCH_SIZES) if s < cap] + [cap]
    import jax

    cfg, one, per_params = _memory_basis(bool(jax.config.read("jax_enable_x64")))
    dev = machine["devices"][0]
    budget = dev["memory"] if dev["platform"] != "cpu" and dev["memory"] else resources.machine_memory()
    where = (f"of {dev['platform']} ({dev['kind']})" if dev["platform"] != "cpu" and dev["memory"]
             else "available on this machine")
    fit, notes = [], []
    for B in sizes:
        est = resources.estimate_memory(cfg, one, record_every=0, batch=B)
        need = est.total + 2 * B * per_params  # the batched Params on the host and on the device
        if budget is None or need <= budget:
            fit.append(B)
            continue
        msg = (f"B = {B:,} needs about {resources.format_size(need)} (scan carry {resources.format_size(est.carry)}, "
               f"batched Params {resources.format_size(2 * B * per_params)}, working set "
               f"{resources.format_size(est.baseline)}), more than the {resources.format_size(budget)} {where}")
        if max_batch is not None and B == cap:
            raise resources.ResourceError("--max-batch", f"{msg}; use a smaller --max-batch")
        notes.append(f"Skipped: {msg}.")
    return tuple(fit), notes


@section("batch", "Batch size (headline workload, common noise, one chunk of B variants)",
         columns=("dtype", "N", "B", "n_steps", "compile_s", "agent_steps_per_s"))
def measure_batch(b: Bench) -> list:
    """The headline group at the batch sizes of :func:`plan_batch_sizes` (one chunk each)."""
    rows = []
    for dname in b.P["batch_dtypes"]:
        with _precision(dname):
            spec, pl = workload_plan(modes=(HEADLINE_MODE,))
            g = _headline_group(pl)
            head = b.headline(dname)
            guess = head["agent_steps_per_s"] if head else 1e6
            for B in b.batch_sizes:
                r = dict(dtype=dname, **kernel_rate(spec, g, B, _steps_for(b, B * g.config.n_agents, guess), "common"))
                rows.append(r)
                b.log(f"  B={B} {dname}: {r['agent_steps_per_s']:.3g} agent-steps/s")
    from jaxtvfc.sweep.run import MAX_CHUNK

    for dname in b.P["batch_dtypes"]:
        mine = [r for r in rows if r["dtype"] == dname]
        head = b.headline(dname)
        if mine and head:
            best = max(mine, key=lambda r: r["agent_steps_per_s"])
            b.note("batch", f"{dname}: the best rate, {best['agent_steps_per_s']:.3g} at B = {best['B']:,}, is "
                   f"{best['agent_steps_per_s'] / head['agent_steps_per_s']:.2f}x the headline's "
                   f"({head['agent_steps_per_s']:.3g} with chunks of {head['B']:,}; `jaxtvfc sweep` caps "
                   f"chunks at {MAX_CHUNK:,}, or fewer to fit its memory budget).")
    return rows


# --------------------------------------------------------------------------------------------
# Engines: the same chunk evaluated four ways

ENGINE_CASES = (
    ("soa", "scalarized structure of arrays (`jaxtvfc.engine._soa`, the engine), the shared numbers compiled in as "
            "constants as the sweep layer runs it (`bake_shared=True`)"),
    ("soa_traced", "the same with the shared numbers traced (`bake_shared=False`, the default of "
                   "`jaxtvfc.engine.Engine`: one compiled kernel for any shared values)"),
    ("vmap", "`jax.vmap`, batch first inside (the large-N fallback)"),
    ("vmap_last", "`jax.vmap` with `in_axes = out_axes = -1` (batch-last carry)"),
)


def engine_rate(cfg, params, key, engine: str, steps: int) -> dict:
    """One chunk of ``params`` (batch first) through ``engine`` for ``steps`` steps: a first call
    (compiles), then a timed call on the same compiled kernel; same noise, sharing and twin."""
    import jax

    from jaxtvfc.engine import _batched, _kernels
    from jaxtvfc.noise import drawn_channels

    B = _batched.batch_size(params)
    vflags = _batched.batched_mask(_batched.varying_fields(params))
    draw = drawn_channels(cfg, params, vflags, "common")
    eng, layout = {"vmap_last": ("vmap", "last"), "soa_traced": ("soa", "first")}.get(engine, (engine, "first"))

    def call():
        return jax.device_get(_kernels.call_chunk(cfg, params, key, vflags, "common", draw, steps, engine=eng,
                                                  layout=layout, bake_shared=engine == "soa"))

    out, first, comp = timed(call)
    _, wall, again = timed(call)
    wall -= again
    return dict(N=cfg.n_agents, B=B, n_steps=steps, compile_s=comp or first - wall, wall_s=wall,
                agent_steps_per_s=B * cfg.n_agents * steps / wall, summary=out)


@section("engines", "Engines: one chunk of the headline group evaluated four ways (common noise, "
         "attack numbers only swept so that every engine shares one twin)",
         columns=("dtype", "engine", "N", "B", "n_steps", "compile_s", "agent_steps_per_s", "vs_soa",
                  "max_rel_diff"))
def measure_engines(b: Bench) -> list:
    """The batching engines side by side in one run on the same chunk: the headline group's
    variants with the gains fixed to their first value (one twin for all),
    ``b.P["engines_B"]`` variants, the same common-noise draw. ``max_rel_diff``: the
    largest relative difference of any summary field from the ``soa`` engine's."""
    import jax.random as jr

    rows = []
    for dname in b.P["engine_dtypes"]:
        with _precision(dname):
            spec, pl = workload_plan(modes=(HEADLINE_MODE,))
            g = _headline_group(pl)
            B = b.P["engines_B"]
            params = chunk_params(g, B)
            params = params._replace(**{f: getattr(params, f)[:1].repeat(B, axis=0)
                                        for f in ("kappa_g", "kappa_g_max")})
            head = b.headline(dname)
            steps = _steps_for(b, B * g.config.n_agents, head["agent_steps_per_s"] if head else 1e6)
            ref = None
            for engine, _ in ENGINE_CASES:
                r = engine_rate(g.config, params, jr.key(spec.seed), engine, steps)
                out = r.pop("summary")
                if ref is None:
                    ref, diff = out, 0.0
                else:
                    diff = max(float(np.nanmax(np.abs(np.asarray(a, float) - np.asarray(c, float))
                                               / (1e-12 + np.abs(np.asarray(c, float)))))
                               for a, c in zip(out, ref) if np.asarray(c).size)
                rows.append(dict(dtype=dname, engine=engine, max_rel_diff=diff, **r))
                b.log(f"  engine {engine} {dname} B={B}: {r['agent_steps_per_s']:.3g} agent-steps/s "
                      f"(compile {r['compile_s']:.1f} s)")
            soa = rows[-len(ENGINE_CASES)]["agent_steps_per_s"]
            for r in rows[-len(ENGINE_CASES):]:
                r["vs_soa"] = r["agent_steps_per_s"] / soa
    for key, text in ENGINE_CASES:
        b.note("engines", f"`{key}`: {text}.")
    return rows


# --------------------------------------------------------------------------------------------
# NumPy comparators


@section("numpy", "NumPy comparators on the same work (float64, rate per step)",
         columns=("case", "N", "B", "n_steps", "wall_s", "agent_steps_per_s", "headline_over_this"))
def measure_numpy(b: Bench) -> list:
    """The headline group (its chunk of variants, common noise: the kernel's draws of draw 0) in
    batched NumPy and, for its first variant, in the plain NumPy reference; then the agreement of
    both with the kernel on the same noise (max |difference| over every summary field).

    The plain reference is the suite's oracle (:data:`REFERENCE`, in the checkout, not the wheel):
    where it is absent its row is skipped and the section says so. The batched implementation is
    fed the library's desired motion (:func:`_desired_table`, computed before the timing)."""
    import jax.numpy as jnp
    import jax.tree_util as jtu

    from jaxtvfc import engine, noise
    from jaxtvfc.analysis import numpy_batched

    ref, looked = _reference()
    P = b.P
    with _precision("float64"):
        spec, pl = workload_plan(points=P["points"], modes=(HEADLINE_MODE,))
        g = _headline_group(pl)
        cfg = g.config
        head = b.headline("float64")
        B = head["B"] if head else g.size
        pb = chunk_params(g, B)
        p0 = jtu.tree_map(lambda x: x[0], pb)
        key = _keys(spec, 0, B, "common")
        T = max(P["np_plain_steps"], P["np_batched_steps"], P["agree_steps"])
        draws = [{a: np.asarray(z) for a, z in noise.draw_noise(cfg, key, jnp.asarray(k, jnp.int32), jnp.float64)
                  ._asdict().items()} for k in range(T)]
        table = _desired_table(cfg, p0, T)
        desired = lambda t: table[int(round(t / cfg.dt))]  # noqa: E731
        rows = []
        steps = P["np_batched_steps"]
        _, wall, _ = timed(lambda: numpy_batched.run_batched(cfg, pb, B, lambda k: draws[k], desired, n_steps=steps))
        rows.append(dict(case="numpy_batched", N=cfg.n_agents, B=B, n_steps=steps, wall_s=wall,
                         agent_steps_per_s=B * cfg.n_agents * steps / wall))
        steps = P["np_plain_steps"]
        if ref is not None:
            _, wall, _ = timed(lambda: ref.run_reference(cfg, p0, lambda k: draws[k], n_steps=steps))
            rows.append(dict(case="numpy_plain", N=cfg.n_agents, B=1, n_steps=steps, wall_s=wall,
                             agent_steps_per_s=cfg.n_agents * steps / wall))
        else:
            b.note("numpy", f"The plain NumPy reference row is skipped: the reference is the test suite's oracle "
                   f"and is not installed with the package (looked for {looked}); run `jaxtvfc bench` from a "
                   "checkout of the repository for it.")
        for r in rows:
            r["dtype"] = "float64"
            r["headline_over_this"] = head["agent_steps_per_s"] / r["agent_steps_per_s"] if head else float("nan")
            b.log(f"  {r['case']} B={r['B']} {r['n_steps']} steps: {r['agent_steps_per_s']:.3g} agent-steps/s")
        # Agreement on the same noise: three variants, a short run.
        n3, T2 = min(3, B), P["agree_steps"]
        p3 = engine.take(pb, 0, n3)
        fast = engine.run(cfg, p3, key, vary=g.varying, noise="common", record=engine.Record(n_steps=T2)).summary
        nb = numpy_batched.run_batched(cfg, p3, n3, lambda k: draws[k], desired, n_steps=T2)
        # The summary fields both compute (the NumPy implementations predate the growth/resilience
        # metrics, which the NumPy references do not carry).
        dev_b = max(float(np.max(np.abs(np.asarray(getattr(fast, f), float) - np.asarray(nb[f], float))))
                    for f in fast._fields if f in nb)
        devs, said = [dev_b], f"batched NumPy {dev_b:.1e}"
        if ref is not None:
            pr = ref.run_reference(cfg, p0, lambda k: draws[k], n_steps=T2)["summary"]
            dev_p = max(float(np.max(np.abs(np.asarray(getattr(fast, f), float)[0] - np.asarray(pr[f], float))))
                        for f in fast._fields if f in pr)
            devs.append(dev_p)
            said += f", plain NumPy reference {dev_p:.1e}"
        for r, dev in zip(rows, devs):
            r["max_abs_diff_vs_kernel"] = dev
        b.note("numpy", f"Agreement with the kernel on the same noise ({n3} variants, {T2} steps, max |diff| "
               f"over the summary fields both compute): {said}.")
    return rows


# --------------------------------------------------------------------------------------------
# The yardstick


def find_yardstick(path=None) -> tuple[Optional[Path], str]:
    """The yardstick script: ``path``, else :data:`YARDSTICK` relative to the repository root
    (the checkout jaxtvfc is imported from) or to the current directory.

    Returns:
        ``(path or None, where it was looked for)``.
    """
    if path is not None:
        p = Path(path)
        return (p if p.is_file() else None), str(p)
    roots = [Path(__file__).resolve().parents[1], Path.cwd()]
    tried = []
    for root in roots:
        p = (root / YARDSTICK).resolve()
        tried.append(str(p))
        if p.is_file():
            return p, str(p)
    return None, " or ".join(dict.fromkeys(tried))


def _yardstick_runs(b: Bench) -> list:
    Y = b.P["yardstick"]
    base = [*YARDSTICK_ARGS, "--B", str(Y["B"]), "--T", str(Y["T"]), "--budget", str(Y["budget"]),
            "--reps", str(Y["reps"])]
    runs = [("soa tuple, crn (best single-process layout)", "float32", 1, base),
            ("soa tuple, crn (best single-process layout)", "float64", 1, [*base, "--x64"])]
    if b.machine["devices"][0]["platform"] == "cpu" and (b.machine["cores"] or 1) >= 2:
        runs += [("same, 2 host devices (shard_map)", "float32", 2, [*base, "--devices", "2"]),
                 ("same, 2 host devices (shard_map)", "float64", 2, [*base, "--x64", "--devices", "2"])]
    else:
        b.note("yardstick", "2-device run skipped: it needs a CPU default device and at least 2 cores.")
    return runs


@section("yardstick", "Yardstick (`../shared/perf/proto_jax.py`, subprocesses)",
         columns=("case", "dtype", "devices", "cores_used", "B", "n_steps", "compile_s", "agent_steps_per_s",
                  "headline_over_this", "status"))
def measure_yardstick(b: Bench) -> list:
    """The prototype of the issue as subprocesses (its own JSON line per run); ratio = headline /
    yardstick at the same precision and the same device count (like for like; ``-`` where the
    headline did not run on that many devices)."""
    if not b.P["yardstick"]:
        b.note("yardstick", "Skipped in this preset.")
        return []
    if b.yardstick is None:
        b.note("yardstick", f"The yardstick is absent (looked for {b.machine.get('yardstick_looked', YARDSTICK)}): "
               "no yardstick rows in this run.")
        return []
    rows = []
    for case, dname, ndev, args in _yardstick_runs(b):
        cmd = [sys.executable, str(b.yardstick), *args]
        row: dict[str, Any] = dict(case=case, dtype=dname, devices=ndev, B=b.P["yardstick"]["B"],
                                   command=" ".join(cmd[1:]))
        try:
            pin = ndev == 1 and (b.machine["cores"] or 1) > 1  # like the headline's 1-device row
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=b.P["yardstick"]["timeout"],
                               cwd=str(b.yardstick.parent), preexec_fn=_pin_child_to_one_core if pin else None)
            lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
            if r.returncode != 0 or not lines:
                raise RuntimeError(f"exit {r.returncode}: {(r.stderr or r.stdout).strip()[-300:]}")
            d = json.loads(lines[-1])
            head = b.headline(dname, ndev)
            row.update(n_steps=d["T"], compile_s=d["compile_s"], agent_steps_per_s=d["agent_steps_per_s"],
                       cores_used=d.get("cores_used"),
                       headline_over_this=(head["agent_steps_per_s"] / d["agent_steps_per_s"]) if head else float("nan"),
                       status="ok" if d.get("clean", True) else "ok (machine busy during the best rep)")
        except (RuntimeError, subprocess.TimeoutExpired, ValueError, KeyError) as err:
            row.update(status=f"failed: {str(err).splitlines()[-1][:200] if str(err) else type(err).__name__}")
        rows.append(row)
        b.log(f"  yardstick {case} {dname}: {row.get('agent_steps_per_s', float('nan')):.3g} ({row['status']})")
    return rows


# --------------------------------------------------------------------------------------------
# Memory


_RSS_SCRIPT = r"""
import json, resource, sys
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from jaxtvfc.analysis import bench
from jaxtvfc import engine
V, chunk, steps = {V}, {chunk}, {steps}
spec, pl = bench.workload_plan(modes=(bench.HEADLINE_MODE,))
g = bench._headline_group(pl)
base = bench.chunk_params(g, chunk)
def peak_mb():
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
before = peak_mb()
res = engine.run(g.config, lambda a, b: engine.take(base, 0, b - a), bench._keys(spec, 0, 1, "common"), batch=V,
                 vary=g.varying, noise="common", chunks=chunk, record=engine.Record(n_steps=steps)).summary
table = sum(np.asarray(x).nbytes for x in res)
print(json.dumps(dict(V=V, rss_mb=peak_mb(), rss_before_mb=before, table_mb=table / 2**20)))
"""


@section("memory", "Peak memory (fresh subprocesses, summary mode, inputs built per chunk)",
         columns=("V", "chunk", "n_steps", "rss_before_mb", "rss_mb", "table_mb"))
def measure_rss(b: Bench) -> list:
    """Peak RSS (``VmHWM``) of the headline kernel at two variant counts, one chunk of inputs at
    a time (``jaxtvfc.engine.run(params=callable)``)."""
    if not b.P["rss"]:
        b.note("memory", "Skipped in this preset.")
        return []
    rows = []
    for V in b.P["rss"]:
        code = _RSS_SCRIPT.format(V=V, chunk=b.P["rss_chunk"], steps=b.P["rss_steps"])
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900)
        if r.returncode != 0:
            b.note("memory", f"The run of {V:,} variants failed: {r.stderr.strip()[-300:]}")
            continue
        d = json.loads(r.stdout.strip().splitlines()[-1])
        rows.append(dict(d, chunk=b.P["rss_chunk"], n_steps=b.P["rss_steps"]))
        b.log(f"  peak RSS {V:,} variants: {d['rss_mb']:.0f} MB (table {d['table_mb']:.1f} MB)")
    return rows


_CLI_PEAK = r"""
import sys
from jaxtvfc.cli import main
code = main(sys.argv[1:])
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")][0].split()[1]
print("PEAK", int(hwm) * 1024, code)
"""


def _cli_peak(argv: list, cwd=None, timeout: int = 1800) -> tuple[int, int, float, str]:
    """``jaxtvfc ARGV`` in a fresh process: ``(exit code, peak RSS bytes, wall s, stderr tail)``."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", _CLI_PEAK, *map(str, argv)], capture_output=True, text=True,
                       timeout=timeout, cwd=cwd)
    wall = time.perf_counter() - t0
    line = [x for x in r.stdout.splitlines() if x.startswith("PEAK")]
    if r.returncode != 0 or not line:
        return r.returncode or 1, 0, wall, r.stderr.strip()[-300:]
    _, peak, code = line[-1].split()
    return int(code), int(peak), wall, r.stderr.strip()[-300:]


def _same_files(a: Path, b: Path) -> tuple[int, list]:
    """``(files compared, names that differ or are missing)`` of every file of ``b`` against ``a``."""
    names = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    differ = [str(n) for n in names if not (a / n).is_file() or (a / n).read_bytes() != (b / n).read_bytes()]
    return len(names), differ


@section("scale", "Scale and memory checks (formerly tests; fresh processes)",
         columns=("check", "measured", "unit", "detail", "wall_s"))
def measure_scale(b: Bench) -> list:
    """The checks too large for a test suite on a 2-core machine, each with its criterion among the
    targets: a long recorded run's memory estimate against its peak (N = 48, 20,000 steps, summary
    only and every step recorded), reverse mode's XLA temporary memory over 6,000 steps with and
    without checkpointing, the 100,000-variant study's dry run, and the full ``jaxtvfc paper``
    (wall, peak, and every file byte-identical to the committed ``results/paper``)."""
    import tempfile

    if not b.P.get("scale"):
        b.note("scale", "Skipped in this preset (the full preset runs it).")
        return []
    from jaxtvfc import io as _io

    rows = []
    with tempfile.TemporaryDirectory(prefix="jaxtvfc-bench-") as tmp:
        tmp = Path(tmp)
        # 1. N = 48 x 20,000 steps: the estimate jaxtvfc run checked against its own peak.
        big = tmp / "big.toml"
        big.write_text("[scenario]\nn_agents = 48\nduration = 200.0\nrecord_every = 1\nnoise = false\n"
                       "[metrics]\nwindow = [15.0, 40.0]\n")
        for every in (0, 1):
            out = tmp / f"big{every}"
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "jaxtvfc", "run", str(big), "--record-every", str(every),
                                "--no-plot", "--quiet", "--out", str(out)], capture_output=True, text=True, timeout=1800)
            wall = time.perf_counter() - t0
            if r.returncode != 0:
                b.note("scale", f"N = 48 x 20,000 steps, record_every = {every}: failed ({r.stderr.strip()[-300:]})")
                continue
            info = json.loads((out / "run_info.json").read_text())
            est, peak = info["memory_estimate_bytes"] / 2**20, info["peak_rss_bytes"] / 2**20
            rows.append(dict(check=f"n48_steps20000_record{every}", measured=est / peak, unit="estimate / peak",
                             detail=f"estimate {est:.0f} MiB, peak {peak:.0f} MiB", wall_s=wall))
            b.log(f"  N = 48 x 20,000 steps, record_every = {every}: estimate {est:.0f} MiB, peak {peak:.0f} MiB")
        # 2. Reverse mode over 6,000 steps: XLA's temporary allocation per checkpointing rule.
        import jax
        import jax.numpy as jnp
        import jax.random as jr

        from jaxtvfc.scenario import build_scenario
        from jaxtvfc.sensitivity import derivatives as S

        doc = dict(scenario=dict(duration=60.0, dt=0.01, mode="cl", record_every=0),
                   attack=[dict(agent=2, kind="additive", bias=[0.3, -0.2], t_start=15.0)])
        sc = build_scenario(doc)
        inputs = S.resolve_keys(doc, sc.params, ["gains.kappa_g"])
        th = jnp.asarray([2.0])
        t0 = time.perf_counter()
        temp = {}
        for ck in (None, "step", "nested"):
            def loss(t, ck=ck):
                return S.run_objectives(sc.config, S.apply_inputs(sc.params, inputs, t), jr.key(0), checkpoint=ck)[0]

            temp[str(ck)] = jax.jit(jax.grad(loss)).lower(th).compile().memory_analysis().temp_size_in_bytes
        wall = time.perf_counter() - t0
        for ck, v in temp.items():
            rows.append(dict(check=f"reverse6000_{ck}", measured=v / 2**20, unit="MiB (XLA temp)",
                             detail=f"checkpoint = {ck}", wall_s=wall / 3))
        b.log(f"  reverse mode, 6,000 steps, temp MiB: { {k: round(v / 2**20, 1) for k, v in temp.items()} }")
        # 3. The 100,000-variant study planned (dry run, no warm run).
        code, peak, wall, err = _cli_peak(["sweep", _io.sweeps_dir() / "studies" / "grid_100k.toml", "--dry-run",
                                           "--no-time", "--out", tmp / "grid_100k"])
        if code == 0:
            rows.append(dict(check="dry_run_100k", measured=wall, unit="s", detail=f"peak {peak / 2**20:.0f} MiB",
                             wall_s=wall))
            b.log(f"  100,000-variant dry run: {wall:.1f} s, peak {peak / 2**20:.0f} MiB")
        else:
            b.note("scale", f"The 100,000-variant dry run failed (exit {code}): {err}")
        # 4. The full paper, against the committed results (from a checkout only).
        committed = Path(__file__).resolve().parents[1] / "results" / "paper"
        code, peak, wall, err = _cli_peak(["paper", "--out", tmp / "paper"], timeout=3600)
        if code != 0:
            b.note("scale", f"The full `jaxtvfc paper` failed (exit {code}): {err}")
        elif committed.is_dir():
            n, differ = _same_files(tmp / "paper", committed)
            rows.append(dict(check="paper_full", measured=len(differ), unit="files differing",
                             detail=f"{n} committed files compared; peak {peak / 2**20:.0f} MiB"
                             + (f"; differ: {', '.join(differ[:5])}" if differ else ""), wall_s=wall))
            b.log(f"  full paper: {wall:.0f} s, peak {peak / 2**20:.0f} MiB, {len(differ)} of {n} files differ")
        else:
            b.note("scale", f"The full paper ran in {wall:.0f} s (peak {peak / 2**20:.0f} MiB); no committed "
                   "results/paper beside this installation to compare with.")
    return rows


# --------------------------------------------------------------------------------------------
# Targets


def _ratio(num: Optional[dict], den: Optional[dict]) -> Optional[float]:
    if not num or not den or not den.get("agent_steps_per_s"):
        return None
    return num["agent_steps_per_s"] / den["agent_steps_per_s"]


def _at_n(row: Optional[dict]) -> str:
    return f", N = {row['N']:,}, record_every = {row['record_every']}" if row else ""


def targets(b: Bench) -> list:
    """Every target of the issue: ``{key, target, measured, required, status}`` from the rows
    (status ``met``, ``not met``, ``not measured``, or ``reported`` for a figure shown without a
    target of its own)."""
    out = []

    def add(key, name, value, required, ok, fmt, status=None):
        if value is None:
            out.append(dict(key=key, target=name, measured=None, required=required, status="not measured"))
        else:
            out.append(dict(key=key, target=name, measured=value, text=fmt(value), required=required,
                            status=status or ("met" if ok(value) else "not met")))

    yard = {(r["dtype"], r["devices"]): r for r in b.rows.get("yardstick", []) if r.get("agent_steps_per_s")}
    like = TARGETS["like_for_like"]
    for dname in ("float32", "float64"):
        add(f"like_for_like_{dname}", f"headline / yardstick, both on 2 devices, {dname}",
            _ratio(b.headline(dname, 2), yard.get((dname, 2))), f">= {like}x",
            lambda v: v >= like, lambda v: f"{v:.2f}x")
    for dname in ("float32", "float64"):
        add(f"like_for_like_1dev_{dname}", f"headline / yardstick, both on 1 device pinned to 1 core, {dname} (reported)",
            _ratio(b.headline(dname, 1), yard.get((dname, 1))), f"({like}x at 2 devices)",
            lambda v: True, lambda v: f"{v:.2f}x", status="reported")
    for dname in ("float32", "float64"):
        add(f"scaling_{dname}", f"headline scaling: its 2-device rate / its 1-device rate on 1 core, {dname}",
            _ratio(b.headline(dname, 2), b.headline(dname, 1)), f">= {TARGETS['scaling']}x",
            lambda v: v >= TARGETS["scaling"], lambda v: f"{v:.2f}x")
    for dname in ("float32", "float64"):
        add(f"vs_yardstick_{dname}", f"headline (every local device) / yardstick on 1 device, {dname} (issue 11's row)",
            _ratio(b.headline(dname), yard.get((dname, 1))), f">= {TARGETS['vs_yardstick']}x",
            lambda v: v >= TARGETS["vs_yardstick"], lambda v: f"{v:.2f}x")
    for dname, key in (("float64", "headline_f64"), ("float32", "headline_f32")):
        h = b.headline(dname)
        add(f"headline_{dname}", f"headline agent-steps/s, {dname}", h["agent_steps_per_s"] if h else None, f">= {TARGETS[key]:.0e}",
            lambda v, key=key: v >= TARGETS[key], lambda v: f"{v:.3g}")
    ind = next((r for r in b.rows.get("independent", []) if r["dtype"] == "float64"), None)
    add("independent_float64", "independent noise agent-steps/s, float64", ind["agent_steps_per_s"] if ind else None,
        f">= {TARGETS['independent_f64']:.0e}", lambda v: v >= TARGETS["independent_f64"], lambda v: f"{v:.3g}")
    npr = {r["case"]: r for r in b.rows.get("numpy", [])}
    head = b.headline("float64")
    add("vs_numpy_batched", "headline / batched NumPy (float64)", _ratio(head, npr.get("numpy_batched")),
        f">= {TARGETS['vs_numpy_batched']:.0f}x", lambda v: v >= TARGETS["vs_numpy_batched"], lambda v: f"{v:.1f}x")
    add("vs_numpy_plain", "headline / plain NumPy reference (float64)", _ratio(head, npr.get("numpy_plain")),
        f">= {TARGETS['vs_numpy_plain']:,.0f}x", lambda v: v >= TARGETS["vs_numpy_plain"], lambda v: f"{v:,.0f}x")
    most = max((r.get("devices", 1) for r in b.rows.get("headline", [])), default=1)
    comp = [r["compile_s"] for r in b.rows.get("headline", []) if r["mode"] == HEADLINE_MODE
            and r.get("devices", 1) == most]
    add("compile_headline", f"compile of the headline group (`{HEADLINE_MODE}` on every device, slowest over dtypes)",
        max(comp) if comp else None, f"<= {TARGETS['compile_headline_s']:.0f} s",
        lambda v: v <= TARGETS["compile_headline_s"], lambda v: f"{v:.1f} s")
    comp = [r["compile_s"] for r in b.rows.get("headline", []) if r.get("devices", 1) == most]
    add("compile_s", "compile per structure group (slowest of the headline groups, both dtypes; issue 11's row)",
        max(comp) if comp else None,
        f"< {TARGETS['compile_s']:.0f} s", lambda v: v < TARGETS["compile_s"], lambda v: f"{v:.1f} s")
    agents = {(r["dtype"], r["N"]): r for r in b.rows.get("agents", [])}
    add("agents_96", "per-agent-step rate at N = 96 / at N = 6, float64", _ratio(agents.get(("float64", 96)),
        agents.get(("float64", 6))), f">= {TARGETS['agents_96']}x", lambda v: v >= TARGETS["agents_96"],
        lambda v: f"{v:.2f}x")
    a96 = agents.get(("float64", 96))
    add("compile_96", "compile at N = 96, float64", a96["compile_s"] if a96 else None,
        f"<= {TARGETS['compile_96_s']:.0f} s", lambda v: v <= TARGETS["compile_96_s"], lambda v: f"{v:.1f} s")
    sm = b.rows.get("swarm_memory", [])
    worst = max(sm, key=lambda r: abs(r["estimate_over_peak"] - 1.0)) if sm else None
    add("swarm_memory", "memory estimate / measured peak, thousands of agents (the farthest of "
        f"{len(sm)} runs{_at_n(worst)})",
        worst["estimate_over_peak"] if worst else None, f"within {100 * TARGETS['swarm_memory']:.0f} %",
        lambda v: abs(v - 1.0) <= TARGETS["swarm_memory"], lambda v: f"{v:.2f}x")
    sc = {r["check"]: r for r in b.rows.get("scale", [])}
    for every in (0, 1):
        r = sc.get(f"n48_steps20000_record{every}")
        add(f"scale_n48_{every}", f"memory estimate / peak, N = 48 x 20,000 steps, record_every = {every}",
            r["measured"] if r else None, "within 2x", lambda v: 0.5 < v < 2.0, lambda v: f"{v:.2f}x")
    rev = [sc.get(f"reverse6000_{k}") for k in ("None", "step", "nested")]
    add("scale_reverse", "reverse mode, 6,000 steps: XLA temp memory, nested checkpointing (< step < none)",
        rev[2]["measured"] if all(rev) else None, "< 1.9 MiB and below the other two",
        lambda v: v < 2e6 / 2**20 and v < rev[1]["measured"] < rev[0]["measured"], lambda v: f"{v:.2f} MiB")
    r = sc.get("dry_run_100k")
    add("scale_dry_run", "the 100,000-variant study's dry run (plan only)", r["measured"] if r else None,
        "<= 60 s", lambda v: v <= 60.0, lambda v: f"{v:.1f} s")
    r = sc.get("paper_full")
    add("scale_paper", "full `jaxtvfc paper`: files differing from the committed results/paper",
        r["measured"] if r else None, "0", lambda v: v == 0, lambda v: f"{v:.0f} ({r['detail']}, {r['wall_s']:.0f} s)")
    rss = sorted(b.rows.get("memory", []), key=lambda r: r["V"])
    growth = None
    if len(rss) >= 2:
        lo, hi = rss[0], rss[-1]
        growth = max(hi["rss_mb"] - lo["rss_mb"] - (hi["table_mb"] - lo["table_mb"]), 0.0) / lo["rss_mb"]
    add("rss_flat", f"peak RSS flat in the variant count (growth beyond the result table, {rss[0]['V']:,} -> "
        f"{rss[-1]['V']:,} variants)" if len(rss) >= 2 else "peak RSS flat in the variant count",
        growth, f"<= {100 * TARGETS['rss_flat']:.0f} % of the smaller run's peak",
        lambda v: v <= TARGETS["rss_flat"], lambda v: f"{100 * v:.1f} %")
    return out


# --------------------------------------------------------------------------------------------
# Report


def _cell(v) -> str:
    if isinstance(v, float):
        if not np.isfinite(v):
            return "-"
        return f"{v:.3g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.1e}"
    return "-" if v is None else str(v)


def table_lines(rows: list, columns: Sequence[str] = ()) -> list:
    """A Markdown table of ``rows`` (dicts) over ``columns`` (default: every key, in order)."""
    if not rows:
        return []
    cols = list(columns) or list(dict.fromkeys(k for r in rows for k in r))
    return (["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
            + ["| " + " | ".join(_cell(r.get(c)) for c in cols) + " |" for r in rows])


def report(b: Bench, wall: float) -> str:
    """The Markdown report of a finished run."""
    L = [f"# jaxtvfc benchmark ({b.preset} preset)", ""]
    L += _machine_lines(b.machine)
    L += ["", f"Whole benchmark: {wall:.0f} s (sections: "
          + ", ".join(f"{k} {v:.0f} s" for k, v in b.wall.items()) + "). Rates are agent-steps/s = "
          "variants x agents x steps / wall time, compile excluded (reported on its own); variants/s "
          "counts complete 60 s runs. Rows beside the headline run fewer steps (column `n_steps`): the "
          "kernel is a `lax.scan`, so the rate is per step.", ""]
    for s in SECTIONS:
        rows = b.rows.get(s.name, [])
        L += [f"## {s.title}", ""]
        body = s.render(b, rows) if s.render else table_lines(rows, s.columns)
        if not rows and not b.notes.get(s.name):
            body = ["Skipped in this preset." if s.name in b.rows else "Not run (not among the sections asked for)."]
        if b.notes.get(s.name):
            L += [*b.notes[s.name], ""]
        L += body
        L.append("")
    L += ["## Targets (issues 22 and 11)", "", "| target | measured | required | |", "|---|---|---|---|"]
    for t in targets(b):
        status = t["status"] if t["status"] in ("met", "reported") else f"**{t['status']}**"
        L.append(f"| {t['target']} | {t.get('text', '-')} | {t['required']} | {status} |")
    return "\n".join(L) + "\n"


# --------------------------------------------------------------------------------------------
# Entry


def run(out, preset: str = "full", log=print, max_batch: Optional[int] = None, yardstick=None,
        sections: Optional[Sequence[str]] = None) -> dict:
    """Run the benchmark with a preset (``full``, ``quick`` or ``tiny``); returns the numbers.

    Args:
        out: output directory.
        preset: sizes (:data:`PRESETS`).
        log: progress lines.
        max_batch: the largest batch of the batch-size scan (default: by preset and device,
            :data:`MAX_BATCH`).
        yardstick: path of ``proto_jax.py`` (default: :func:`find_yardstick`).
        sections: run only these sections (default: all of :data:`SECTIONS`).

    Raises:
        ResourceError: on ``--max-batch`` (see :func:`plan_batch_sizes`).
    """
    from jaxtvfc import io as _io

    started = _io.now()
    t_start = time.perf_counter()
    P = PRESETS[preset]
    out = Path(out)
    machine = describe_machine()
    check_preset(preset, machine)
    sizes, size_notes = plan_batch_sizes(preset, machine, max_batch)  # up front: refuse before measuring
    ypath, looked = find_yardstick(yardstick)
    machine["yardstick_looked"] = looked
    b = Bench(preset, P, log, machine, sizes, ypath)
    for line in size_notes:
        b.note("batch", line)
    log(f"jaxtvfc bench ({preset}): {machine['cpu']}, {machine['cores']} cores, JAX {machine['jax']}, "
        f"{machine['device_note']}")
    for s in SECTIONS:
        if sections is not None and s.name not in sections:
            continue
        log(f"{s.name}:")
        t0 = time.perf_counter()
        b.rows[s.name] = s.measure(b)
        b.wall[s.name] = time.perf_counter() - t0
    wall = time.perf_counter() - t_start
    text, data = _write_outputs(out, b, wall, started)
    log("")
    log(text)
    return data


def _write_outputs(out: Path, b: Bench, wall: float, started: str, extra: Optional[dict] = None) -> tuple[str, dict]:
    """REPORT.md, throughput.csv and the manifest (``run_info.json``, last) of ``b`` under ``out``;
    returns the report's text and the numbers."""
    from jaxtvfc import io as _io

    text = report(b, wall)
    rows = [dict(section=name, **r) for name, rr in b.rows.items() for r in rr]
    keys = list(dict.fromkeys(k for r in rows for k in r))
    out.mkdir(parents=True, exist_ok=True)
    with _io.atomic_path(out / "throughput.csv") as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, restval="")
        w.writeheader()
        w.writerows(rows)
    _io.atomic_write_text(out / "REPORT.md", text)
    data = dict(preset=b.preset, machine=b.machine, rows=b.rows, notes=b.notes, targets=targets(b),
                section_wall_s=b.wall, wall_s=wall, yardstick=str(b.yardstick) if b.yardstick else None,
                batch_sizes=list(b.batch_sizes), **(extra or {}))
    # The manifest core of jaxtvfc.io (format, command, times, provenance incl. the git revision),
    # written last: its presence marks a complete run.
    _io.write_manifest(out / _io.MANIFEST, _io.finish_manifest(_io.new_manifest("bench", started=started, **data)))
    return text, data


def update_sections(out, names: Sequence[str], log=print) -> str:
    """Measure the sections ``names`` again into the finished benchmark in ``out`` (its
    ``run_info.json``), leaving every other row as it was, and rewrite its report; each updated
    section says when it was measured (no names: the report is only redrawn). For a section whose first reading was wrong: rerunning
    the whole benchmark would move every other number with the machine's speed.

    Raises:
        ValueError: ``out`` holds no finished benchmark, or a name is not a section.
    """
    from jaxtvfc import io as _io

    out = Path(out)
    prev = json.loads((out / _io.MANIFEST).read_text())
    unknown = [n for n in names if n not in {s.name for s in SECTIONS}]
    if prev.get("command") != "bench" or unknown:
        raise ValueError(f"update_sections: {out} holds no finished benchmark" if not unknown
                         else f"update_sections: no section {unknown}; sections are {[s.name for s in SECTIONS]}")
    P = PRESETS[prev["preset"]]
    b = Bench(prev["preset"], P, log, prev["machine"], tuple(prev["batch_sizes"]),
              Path(prev["yardstick"]) if prev.get("yardstick") else None,
              rows=dict(prev["rows"]), notes=dict(prev["notes"]), wall=dict(prev["section_wall_s"]))
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    for s in SECTIONS:
        if s.name in names:
            log(f"{s.name}:")
            b.notes[s.name] = []
            t0 = time.perf_counter()
            b.rows[s.name] = s.measure(b)
            b.wall[s.name] = time.perf_counter() - t0
            b.note(s.name, f"Measured again on {when} (`bench.update_sections`); the other sections are from the "
                   f"run that started {prev['started']}.")
    updated = list(prev.get("updated", [])) + ([dict(sections=list(names), at=when)] if names else [])
    return _write_outputs(out, b, prev["wall_s"], prev["started"], extra=dict(updated=updated))[0]


def hlo_inventory(hlo_text: str, per: int | float) -> dict:
    """Arithmetic of an optimized HLO module per ``per`` (agent-steps): element-ops by element type
    (``f64``, ``f32``, integer, predicate; data movement such as slices and broadcasts excluded) and
    the number of fused loops (kernels) in the module (STYLE H43: count them when the step changes)."""
    import re

    pat = re.compile(r"\s*(?:ROOT )?%[\w.\-]+ = (\w+)\[([\d,]*)\][^ ]* ([a-z][\w\-]*)\(")
    inv: dict = {}
    kernels = 0
    for line in hlo_text.splitlines():
        m = pat.match(line)
        if not m:
            continue
        dt, shp, op = m.groups()
        if op == "fusion":
            kernels += 1
        if op in _SHAPE_OPS:
            continue
        n = int(np.prod([int(v) for v in shp.split(",") if v])) if shp else 1
        kind = dt if dt in ("f64", "f32") else ("pred" if dt == "pred" else "int")
        inv[kind] = inv.get(kind, 0.0) + n / per
    return dict(ops=inv, kernels=kernels)


_SHAPE_OPS = frozenset(
    """parameter constant bitcast get-tuple-element tuple broadcast slice fusion copy transpose
    concatenate iota reshape gather while conditional call dynamic-slice dynamic-update-slice
    custom-call pad""".split()
)

DEFAULT_OUT = "results/bench"
QUICK_OUT = "results/quick/bench"  # gitignored: a smoke run never overwrites the committed report
DEVICE_OUT = "results/device/bench"


def check_preset(preset: str, machine: dict) -> None:
    """Refuse the ``device`` preset without an accelerator (its sizes, B = 1e6, are for a GPU/TPU:
    on a CPU they would run for hours).

    Raises:
        ResourceError: on ``--preset``, naming the devices found and what to run instead.
    """
    from jaxtvfc.resources import ResourceError

    if preset == "device" and not machine["accelerator"]:
        found = ", ".join(f"{sum(1 for e in devs if e == d)} x {d}" for d in dict.fromkeys(devs)) if (
            devs := [f"{d['platform']} ({d['kind']})" for d in machine.get("devices", [])]) else "no devices"
        raise ResourceError("--preset", f"device needs an accelerator (GPU or TPU); JAX found {found} here, "
                            "and its sizes (B = 1e6) would run for hours on CPU: run `jaxtvfc bench` (full) "
                            "or `jaxtvfc bench --quick` here")


def _previous_preset(out: Path) -> Optional[str]:
    for name in ("run_info.json", "bench.json"):  # bench.json: the report format before issue 11
        try:
            return json.loads((out / name).read_text()).get("preset")
        except (OSError, ValueError, AttributeError):
            continue
    return None


def main(args) -> int:
    """CLI entry (``jaxtvfc bench [--out DIR] [--quick] [--force] [--max-batch B] [--yardstick PATH]``).

    ``--quick`` writes to ``results/quick/bench`` by default and refuses a directory holding a full
    benchmark unless ``--force``; ``--out`` is probed writable and ``--max-batch`` checked against
    the device's memory before anything is measured.
    """
    from jaxtvfc import io as _io

    preset = getattr(args, "preset", None) or ("quick" if getattr(args, "quick", False) else "full")
    if getattr(args, "quick", False) and preset != "quick":
        from jaxtvfc.resources import ResourceError

        raise ResourceError("--preset", f"--quick is --preset quick; got --preset {preset} beside it")
    quick = preset == "quick"
    out = Path(getattr(args, "out", None) or {"quick": QUICK_OUT, "device": DEVICE_OUT}.get(preset, DEFAULT_OUT))
    check_preset(preset, describe_machine())  # before anything is written or measured
    _io.check_out_dir(out, create=False)
    if quick and not getattr(args, "force", False) and _previous_preset(out) == "full":
        raise _io.OutputError("--out", f"{out} holds a full benchmark (preset = full); --quick would overwrite "
                              f"it: choose another --out (the default for --quick is {QUICK_OUT}) or pass --force")
    _io.check_out_dir(out)
    run(out, preset, max_batch=getattr(args, "max_batch", None),
        yardstick=getattr(args, "yardstick", None))
    return 0
