"""The bench's shared parts: presets, the section registry, the machine and the workload.

The workload is the shipped sweep spec :data:`SPEC`, planned by :func:`jaxtvfc.sweep.plan`
(the planner of ``jaxtvfc sweep``), optionally scaled (more grid points over the same ranges),
restricted to some modes, at another agent count or noise mode, or with another ``metrics`` list
(:data:`METRIC_LISTS`). Everything here is host-side; the timing lives in
:mod:`jaxtvfc.analysis.bench_timing`.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import os
import platform
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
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

PAPER_METRICS = ("restoration", "time_to_recover", "min_index")
"""The paper's three resilience metrics: the restoration R_s (``eq:def:RS``), the time to recover
t_r - t_a and the minimum of the performance index (``eq:perf:index``), the three the paper's
resilience section evaluates."""

METRIC_LISTS = ("paper", "study", "every")
"""The ``metrics`` lists the headline runs side by side: ``paper`` (:data:`PAPER_METRICS`),
``study`` (the spec as shipped: it names none, so the sweep's default list) and ``every`` (every
metric the kernel computes: :func:`metric_list`)."""

BATCH_SIZES = (1_000, 10_000, 100_000, 1_000_000)
"""Batch sizes of the batch-size scan (capped by ``--max-batch``)."""
MAX_BATCH = {"full": {"cpu": 10_000, "accelerator": 1_000_000},
             "quick": {"cpu": 1_000, "accelerator": 100_000},
             "tiny": {"cpu": 8, "accelerator": 8},
             "device": {"cpu": 1_000_000, "accelerator": 1_000_000}}  # refused on CPU (check_preset)
"""The default cap of the batch-size scan by preset and machine kind."""

PRESETS = {
    # points: points per numeric axis of the headline grid (None = the shipped grid); modes: the
    # structure groups run (None = every mode of the spec); draws: draws of the headline group
    # (draw 0 compiles, later draws give the warm rate; the other groups run draw 0 only).
    # reps: timed calls of each row beside the headline (the fastest gives the rate; the agents'
    # rows alternate them, round by round); pairs: rounds of the headline / yardstick pairs.
    "full": dict(points=128, modes=None, draws=2, dtypes=("float64", "float32"), target_s=1.0, reps=3, pairs=3,
                 min_steps=8, max_steps=600, independent_dtypes=("float64", "float32"),
                 agents=(6, 24, 96), agents_B=4096, batch_dtypes=("float64", "float32"),
                 engine_dtypes=("float64", "float32"), engines_B=16384, np_batched_steps=10,
                 agree_steps=150, yardstick=dict(B=10_000, T=6000, budget=8, reps=3, timeout=600),
                 rss=(10_000, 100_000), rss_chunk=4096, rss_steps=10,
                 swarm=(1_000, 3_000, 10_000), swarm_B=64, swarm_steps=20, swarm_dtypes=("float64",),
                 swarm_memory=(1_000, 3_000, 10_000), vector_width=dict(B=16384, steps=300, reps=2), scale=True,
                 attribution_dtypes=("float64", "float32"), attribution_agents=(6, 96),
                 attribution_agents_dtypes=("float64",)),
    "quick": dict(points=None, modes=(HEADLINE_MODE,), draws=2, dtypes=("float64", "float32"), reps=1, pairs=0,
                  target_s=0.3, min_steps=8, max_steps=200, independent_dtypes=("float64",),
                  agents=(), agents_B=256, batch_dtypes=("float64",), engine_dtypes=(), engines_B=256,
                  np_batched_steps=4, agree_steps=60, yardstick=None, rss=None, rss_chunk=1024, rss_steps=10,
                  attribution_dtypes=("float32",)),
    # An accelerator (refused on CPU): the headline group through the sweep path on ~1e5 variants
    # (317 x 317 points), the kernel at B = 1e5 and 1e6 (batch section), the yardstick at B = 1e6,
    # peak host memory at 1e5 and 1e6 variants, N up to 3,000; about 5 minutes on an H100-class card.
    "device": dict(points=317, modes=(HEADLINE_MODE,), draws=2, dtypes=("float32", "float64"), target_s=1.0,
                   reps=2, pairs=2,
                   min_steps=8, max_steps=300, independent_dtypes=("float64",), agents=(6, 96),
                   agents_B=100_000, batch_dtypes=("float32", "float64"), batch_sizes=(100_000, 1_000_000),
                   engine_dtypes=(), engines_B=256, np_batched_steps=3, agree_steps=30,
                   yardstick=dict(B=1_000_000, T=600, budget=8, reps=1, timeout=150),
                   rss=(100_000, 1_000_000), rss_chunk=100_000, rss_steps=10,
                   swarm=(1_000, 3_000), swarm_B=1_000, swarm_steps=50, swarm_dtypes=("float32", "float64"),
                   attribution_dtypes=()),
    "tiny": dict(points=2, modes=(HEADLINE_MODE,), draws=2, dtypes=("float64", "float32"), reps=2, pairs=2,
                 target_s=0.05, min_steps=4, max_steps=20, independent_dtypes=(),
                 agents=(), agents_B=8, batch_dtypes=(), engine_dtypes=(), engines_B=8, np_batched_steps=3,
                 agree_steps=20, yardstick=dict(B=8, T=200, budget=1, reps=1, timeout=120), rss=None, rss_chunk=4,
                 rss_steps=5, attribution_dtypes=()),
}
"""The sizes of each preset (``jaxtvfc bench --preset``)."""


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

    def headline(self, dtype: str, devices: Optional[int] = None, metrics: str = "study") -> Optional[dict]:
        """The headline row (the ``cl_gain`` group of the sweep) at ``dtype`` on ``devices``
        devices (default: the most devices it ran on, the sweep's default: every local device)
        with the ``metrics`` list ``metrics`` (one of :data:`METRIC_LISTS`)."""
        rows = [r for r in self.rows.get("headline", []) if r["dtype"] == dtype and r["mode"] == HEADLINE_MODE
                and r.get("metrics", "study") == metrics and (devices is None or r.get("devices", 1) == devices)]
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
"""The sections, in report order (the order they are registered in)."""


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


def machine_lines(m: dict) -> list:
    """The report's lines on the machine ``m`` (:func:`describe_machine`)."""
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
    if bool(np.all(a * b > 0)):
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


def metric_list(which: str) -> Optional[list]:
    """The ``metrics`` list of the spec for ``which`` (:data:`METRIC_LISTS`): the paper's three,
    ``None`` (the spec as shipped), or every metric the kernel computes (every name
    :data:`jaxtvfc.sweep.spec.METRICS` accepts but the host-side exact-stability columns
    :data:`jaxtvfc.stability.SWEEP_COLUMNS`, which are computed after the kernel, per variant).

    Raises:
        ValueError: ``which`` is not one of :data:`METRIC_LISTS`.
    """
    from jaxtvfc import stability
    from jaxtvfc.sweep import spec as sweep_spec

    if which == "paper":
        return list(PAPER_METRICS)
    if which == "study":
        return None
    if which == "every":
        return [m for m in sweep_spec.METRICS if m not in stability.SWEEP_COLUMNS]
    raise ValueError(f"metrics: one of {', '.join(METRIC_LISTS)}, got {which!r}")


def workload_document(points: Optional[int] = None, modes: Optional[Sequence[str]] = None,
                      n_agents: Optional[int] = None, noise: Optional[str] = None,
                      metrics: str = "study") -> tuple[dict, Path]:
    """The shipped spec :data:`SPEC` as a document, optionally scaled or restricted.

    Args:
        points: points per numeric grid axis (same range; ``None``: as shipped).
        modes: keep only these values of the ``scenario.mode`` axis.
        n_agents: set ``scenario.n_agents``.
        noise: the spec's noise mode (``"common"`` as shipped, or ``"independent"``).
        metrics: the spec's ``metrics`` list, one of :data:`METRIC_LISTS` (:func:`metric_list`).

    Returns:
        ``(document, path of the shipped file)``.
    """
    from jaxtvfc import io

    path = io.scenario_file(SPEC)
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
    names = metric_list(metrics)
    if names is not None:
        sw["metrics"] = names
    return doc, path


def workload_plan(**kw):
    """``(spec, plan)`` of :func:`workload_document` through the sweep layer (at the current
    precision: float32 when x64 is off)."""
    import jaxtvfc.sweep as sweep

    doc, path = workload_document(**kw)
    spec = sweep.parse_spec(doc, path.parent, path.stem)
    return spec, sweep.plan(spec)


def headline_group(pl):
    """The structure group of plan ``pl`` whose mode is :data:`HEADLINE_MODE`."""
    return next(g for g in pl.groups if g.config.mode.value == HEADLINE_MODE)


def describe_axes(spec) -> str:
    """The spec's axes in one line (keys and point counts)."""
    return "; ".join(f"`{', '.join(a.keys)}` {len(a.points)} point{'s' if len(a.points) > 1 else ''}"
                     for a in spec.axes)


def twin_groups(g, rows: int) -> int:
    """Twin groups of a chunk of the first ``rows`` variants of group ``g`` under common noise:
    the variants with the same non-attack numbers share one attack-free twin, so the count is the
    number of distinct rows of the varying non-attack leaves (the engine's rule, stated in
    ``docs/bench.md``, "The twin as lanes"; counted here on the group's Params with NumPy)."""
    from jaxtvfc import attacks

    local = np.arange(rows) % g.size
    cols = [np.asarray(getattr(g.params, f))[local].reshape(rows, -1) for f in g.varying
            if f not in attacks.ATTACK_FIELDS]
    if not cols:
        return 1
    return int(len(np.unique(np.concatenate(cols, axis=1), axis=0)))


def twin_note(spec, g) -> str:
    """How the kernel runs the attack-free twin for group ``g``: once per chunk, once per group of
    variants with the same non-attack numbers, or per variant."""
    from jaxtvfc import attacks

    if not g.config.reference_twin:
        return "off"
    if spec.noise != "common":
        return "one per variant (independent noise)"
    groups = twin_groups(g, g.size)
    if groups == 1:
        return "one, shared by the chunk"
    varying = [v for v in g.varying if v not in attacks.ATTACK_FIELDS]
    return f"one per group: {groups} groups for {g.size:,} variants (`{', '.join(varying)}` vary)"


@contextlib.contextmanager
def precision(dtype: str):
    """Run the block with x64 on (``float64``) or off (``float32``), as ``jaxtvfc sweep`` would."""
    import jax

    before = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", dtype == "float64")
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", before)
