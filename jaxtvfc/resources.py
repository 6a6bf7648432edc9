r"""What a run may use of this machine: sizes, memory, the memory model (and, re-exported, the process set-up).

The one home of the resource rules the commands apply before any work (the model's own caps on
a scenario's sizes are :mod:`jaxtvfc.limits`, which the loader applies):

* **Sizes.** :func:`parse_size` reads every ``--memory`` flag (``4GiB``, ``512MiB``, ``2G`` =
  2e9, ``1.5GB``, ``2000000``); :func:`format_size` writes bytes back in binary units.
* **Machine memory.** :func:`machine_memory` is what this process could still use:
  ``MemAvailable`` capped by a cgroup (v2 or v1) memory limit. :func:`memory_budget` is a
  command's budget: ``--memory`` when given, else a fraction of :func:`machine_memory`.
* **One memory model.** :func:`estimate_memory` gives the peak memory of ``batch`` closed loops
  of one Config from the shapes alone (``jax.eval_shape``: nothing is compiled or run): the
  recorded trajectory (``records x record_bytes x batch x copies``), the scan carry and per-item
  inputs (``carry_copies``, ``factor`` for derivative tangents, ``in_flight`` chunks at once) and
  a fixed working set. ``jaxtvfc run`` and ``paper`` (:func:`check_run`), the sweep's chunk size
  (:func:`jaxtvfc.sweep.run.estimate_memory`) and the derivative sweep
  (:func:`jaxtvfc.sensitivity.sweep_form.estimate_memory`) are settings of it.
  :func:`check_memory` refuses an estimate above the budget, naming the setting that would fit.
* **Process set-up** (:mod:`jaxtvfc.host`, re-exported here): one host device per core, the SIMD
  width and the compile cache, which only entry points set up, before JAX's backend starts.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from pathlib import Path
from typing import Optional, Union

from jaxtvfc.host import (  # noqa: F401  (the process set-up, re-exported)
    ENV,
    FLAG,
    VECTOR_WIDTH_ENV,
    VECTOR_WIDTH_FLAG,
    VECTOR_WIDTHS,
    XLA_CACHE_ENV,
    XLA_CACHE_ROOT,
    available_cores,
    cache_dir,
    configure_host_devices,
    configure_process,
    cpu_fingerprint,
    enable_compile_cache,
    preferred_vector_width,
    requested_devices,
)
from jaxtvfc.errors import ResourceError

__all__ = [
    "BASELINE_BYTES",
    "CARRY_COPIES",
    "ENV",
    "FLAG",
    "PER_AGENT_BYTES",
    "TIMESERIES_COLUMN_BYTES",
    "TIMESERIES_FIXED_BYTES",
    "TRAJECTORY_COPIES",
    "UNKNOWN_MEMORY",
    "MemoryEstimate",
    "ResourceError",
    "available_cores",
    "carry_bytes",
    "check_memory",
    "check_run",
    "XLA_CACHE_ENV",
    "XLA_CACHE_ROOT",
    "cache_dir",
    "VECTOR_WIDTHS",
    "VECTOR_WIDTH_ENV",
    "VECTOR_WIDTH_FLAG",
    "configure_host_devices",
    "configure_process",
    "preferred_vector_width",
    "cpu_fingerprint",
    "enable_compile_cache",
    "estimate_memory",
    "format_size",
    "machine_memory",
    "memory_budget",
    "parse_size",
    "peak_rss",
    "record_bytes",
    "requested_devices",
]


# ----------------------------------------------------------------------------------------------
# Sizes
# ----------------------------------------------------------------------------------------------

# K/M/G/T alone are decimal (as ``--memory 2G`` reads to most people); KiB/MiB/GiB/TiB binary.
_UNITS = {"": 1, "b": 1, "k": 10**3, "kb": 10**3, "m": 10**6, "mb": 10**6, "g": 10**9, "gb": 10**9,
          "t": 10**12, "tb": 10**12, "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}


def parse_size(text: str, field: str = "--memory") -> int:
    """``"4GiB"``, ``"512MiB"``, ``"2G"`` (= 2e9), ``"1.5GB"``, ``"1e9"``, ``"2000000"`` -> bytes.

    Raises:
        ResourceError: on ``field`` for anything else, or a size below 1 MiB.
    """
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([a-zA-Z]*)\s*", str(text))
    unit = m.group(2).lower() if m else None
    if m is None or unit not in _UNITS:
        raise ResourceError(field, f"must be a size such as 4GiB, 512MiB, 2G or 1.5GB, got {text!r}")
    value = float(m.group(1)) * _UNITS[unit]
    if not math.isfinite(value) or value < 2**20:
        raise ResourceError(field, f"must be at least 1 MiB, got {text!r}")
    return int(value)


def format_size(n: Union[int, float]) -> str:
    """Bytes in binary units (``"1.5 GiB"``)."""
    for unit, f in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if abs(n) >= f:
            return f"{n / f:.3g} {unit}"
    return f"{n:.0f} B"


# ----------------------------------------------------------------------------------------------
# Machine memory
# ----------------------------------------------------------------------------------------------


def _read_int(path: Path) -> Optional[int]:
    try:
        text = path.read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def machine_memory(proc: Path = Path("/proc"), cgroup_root: Path = Path("/sys/fs/cgroup")) -> Optional[int]:
    """Bytes this process could still use: ``MemAvailable`` (``/proc/meminfo``; else ``sysconf``),
    capped by a cgroup memory limit (v2 ``memory.max - memory.current``, v1
    ``memory.limit_in_bytes - memory.usage_in_bytes``) when one is set. ``None`` when nothing can
    be read."""
    avail = None
    try:
        for line in (proc / "meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
                break
    except (OSError, ValueError, IndexError):
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            avail = None
    for limit_file, usage_file in (("memory.max", "memory.current"),
                                   ("memory/memory.limit_in_bytes", "memory/memory.usage_in_bytes")):
        limit = _read_int(cgroup_root / limit_file)
        if limit is not None and limit < 2**60:
            room = max(limit - (_read_int(cgroup_root / usage_file) or 0), 0)
            avail = room if avail is None else min(avail, room)
            break
    return avail


UNKNOWN_MEMORY = 4 * 2**30
"""What :func:`memory_budget` assumes the machine has when :func:`machine_memory` reads nothing."""


def memory_budget(memory: Optional[int] = None, fraction: float = 0.5) -> int:
    """A command's memory budget: ``memory`` (``--memory``) when given, else ``fraction`` of
    :func:`machine_memory` (of :data:`UNKNOWN_MEMORY` when that cannot be read)."""
    if memory is not None:
        return int(memory)
    avail = machine_memory()
    return int((UNKNOWN_MEMORY if avail is None else avail) * fraction)


# ----------------------------------------------------------------------------------------------
# The memory model
# ----------------------------------------------------------------------------------------------

BASELINE_BYTES = 500 * 2**20
"""Working set of a jaxtvfc process before its outputs: Python, JAX, XLA and one compiled closed
loop (measured peak RSS of a summary-only ``jaxtvfc run`` of 100 steps of the studies' base
scenario, JAX 0.10.1, 2-core EPYC: 515 MiB at N = 6)."""

PER_AGENT_BYTES = 8 * 2**10
"""Working set per agent beyond the scan carry: the loader's per-agent host tables and the compiled
program's per-agent buffers (fitted to the same runs on a ring with chords: 538, 590 and 586 MiB
at N = 1,000, 3,000 and 10,000; ``docs/bench.md``, "Thousands of agents")."""

TIMESERIES_FIXED_BYTES = 70 * 2**20
"""What writing ``timeseries.parquet`` adds whatever its size (pandas and pyarrow loaded, the
writer's buffers): a recording ``jaxtvfc run`` at N = 6 peaks 70 MiB above a summary-only one."""

TIMESERIES_COLUMN_BYTES = 7 * 2**10
"""Per column of the wide per-step table (:func:`jaxtvfc.tables.timeseries_frame`: 4 + N (4n + 5)
columns): pandas' and Arrow's per-column objects and buffers, fitted to recording runs of 100 and
200 steps at N = 1,000, 3,000 and 10,000 (13,004 to 130,004 columns; 5-8 KiB each)."""

TRAJECTORY_COPIES = 3
"""Live copies of a recorded trajectory at the peak of ``jaxtvfc run``: the scan's output buffer,
the pandas frame and the Arrow table written to Parquet (measured: recording 20,000 steps of
N = 48, 124 MB, raised the peak RSS by 308 MiB = 2.6 copies; ``tests/test_reliability.py``)."""

CARRY_COPIES = 3
"""Live copies of the scan carry (the latency buffers dominate it): carry in, carry out, and the
shifted FIFO."""


@dataclasses.dataclass(frozen=True)
class MemoryEstimate:
    """Peak memory of a run, by part (bytes).

    Attributes:
        records: recorded steps per scenario.
        record_bytes: bytes of one recorded step of one scenario.
        trajectory: recorded trajectories, all live copies.
        carry: the scan carry (state, twin, latency buffers) and per-item inputs, all live copies.
        baseline: Python, JAX and the compiled program.
        copies: live copies of the trajectory.
        batch: closed loops per kernel call.
        detail: replaces the "records x bytes x runs x copies" breakdown when given.
        host: host-side data beside the kernel (a sweep's plan and table).
    """

    records: int
    record_bytes: int
    trajectory: int
    carry: int
    baseline: int = BASELINE_BYTES
    copies: int = 1
    batch: int = 1
    detail: str = ""
    host: int = 0

    @property
    def total(self) -> int:
        """Sum of the parts."""
        return self.trajectory + self.carry + self.baseline + self.host

    def describe(self) -> str:
        """``about 1.2 GiB (trajectory ..., carry ..., working set ...)``."""
        times = "".join(f" x {k:,} {w}" for k, w in ((self.batch, "runs"), (self.copies, "copies")) if k > 1)
        detail = self.detail or f"{self.records:,} steps x {format_size(self.record_bytes)}{times}"
        host = f"; host data {format_size(self.host)}" if self.host else ""
        return (f"about {format_size(self.total)} (recorded trajectory {format_size(self.trajectory)}: "
                f"{detail}; scan carry {format_size(self.carry)}; working set {format_size(self.baseline)}{host})")


def peak_rss() -> Optional[int]:
    """This process's peak resident memory in bytes: ``VmHWM`` of ``/proc/self/status`` (its own
    address space), or None where there is none. (``getrusage``'s ``ru_maxrss`` is not used: a
    process started by ``vfork`` and ``exec``, as Python's ``subprocess`` starts one, inherits its
    parent's peak there.)"""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _tree_bytes(tree) -> int:
    import jax

    return int(sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(tree)))


def carry_bytes(cfg, params) -> int:
    """Bytes of one scenario's scan carry (:func:`jaxtvfc.init_sim`: state, twin, latency and
    replay buffers), from the shapes (``jax.eval_shape``)."""
    import jax

    from jaxtvfc._simulate import init_sim

    return _tree_bytes(jax.eval_shape(lambda p: init_sim(cfg, p), params))


_RECORD_BYTES: dict = {}


def record_bytes(cfg, params) -> int:
    """Bytes of one recorded step (one :class:`~jaxtvfc.StepOut`), traced once per (N, n, dtype).

    ``jax.eval_shape`` of :func:`jaxtvfc.simulate_one` recording every step of a two-step run:
    the shapes of every recorded field, which depend on N, n and the float dtype only.
    """
    import jax

    dtype = str(jax.tree_util.tree_leaves(params)[0].dtype)
    key_ = (cfg.n_agents, cfg.dim, dtype)
    if key_ not in _RECORD_BYTES:
        import jax.random as jr

        from jaxtvfc._simulate import simulate_one
        from jaxtvfc.errors import ScenarioError

        try:
            short = cfg.replace(duration=2 * cfg.dt)  # the record's shape does not depend on the length
        except ScenarioError:
            short = cfg
        key = jax.ShapeDtypeStruct((), jr.key(0).dtype)
        out = jax.eval_shape(lambda p, k: simulate_one(short, p, k, 1).trajectory, params, key)
        _RECORD_BYTES[key_] = _tree_bytes(out) // max(jax.tree_util.tree_leaves(out)[0].shape[0], 1)
    return _RECORD_BYTES[key_]


def estimate_memory(cfg, params, *, record_every: int = 0, batch: int = 1, copies: int = TRAJECTORY_COPIES,
                    carry_copies: int = CARRY_COPIES, item_bytes: int = 0, item_overhead: int = 0,
                    factor: int = 1, in_flight: int = 1, host: int = 0,
                    baseline: int = BASELINE_BYTES, timeseries: bool = False) -> MemoryEstimate:
    r"""Peak memory of ``batch`` closed loops of one Config, from the shapes (nothing is compiled or run).

    .. math::

        \text{total} = \text{baseline} + N a + \text{host}
          + \underbrace{B\,c_{\text{traj}}\,\lfloor K / e \rfloor\,r}_{\text{trajectory}}
          + \underbrace{B\,n_{\text{flight}}\,f\,\bigl(c_{\text{carry}}(s + i) + o\bigr)}_{\text{carry}}

    with B = ``batch``, K steps, e = ``record_every`` (no trajectory when 0), r the bytes of one
    recorded step (:func:`record_bytes`), s the scan carry (:func:`carry_bytes`), i = ``item_bytes``
    (a sweep's per-variant Params and noise), o = ``item_overhead`` (its summary), f = ``factor``
    (derivative tangents), n_flight = ``in_flight`` (chunks alive at once) and a =
    :data:`PER_AGENT_BYTES`; a run that writes the per-step table (``timeseries``) adds
    :data:`TIMESERIES_FIXED_BYTES` and :data:`TIMESERIES_COLUMN_BYTES` per column of it.

    Args:
        cfg, params: one scenario (``params`` unbatched).
        record_every: decimation of the recorded trajectory (0: summary only).
        batch: closed loops per kernel call.
        copies: live copies of the recorded trajectory.
        carry_copies: live copies of the carry and the per-item inputs.
        item_bytes: per-item input bytes beside the carry.
        item_overhead: per-item bytes outside the carry copies (outputs).
        factor: multiplies a closed loop's working set (forward tangents, checkpoints).
        in_flight: kernel calls whose buffers are alive at once.
        host: host-side bytes (a sweep's plan and table).
        baseline: the process's working set; N x :data:`PER_AGENT_BYTES` is added to it.
        timeseries: the run writes the per-step table of the trajectory (``jaxtvfc run`` with
            ``record_every > 0``): its writer's working set is added to ``baseline``.
    """
    carry = carry_bytes(cfg, params)
    records, per_record = 0, 0
    if record_every > 0:
        records = cfg.n_steps // record_every
        per_record = record_bytes(cfg, params)
    item = factor * (carry_copies * (carry + item_bytes) + item_overhead)
    if timeseries and record_every > 0:
        columns = 4 + cfg.n_agents * (4 * cfg.dim + 5)  # tables.timeseries_frame
        baseline = baseline + TIMESERIES_FIXED_BYTES + columns * TIMESERIES_COLUMN_BYTES
    return MemoryEstimate(records=records, record_bytes=per_record,
                          trajectory=batch * copies * records * per_record,
                          carry=in_flight * batch * item, baseline=baseline + cfg.n_agents * PER_AGENT_BYTES,
                          copies=copies, batch=batch, host=host)


def check_memory(estimate: MemoryEstimate, *, memory: Optional[int] = None, memory_field: str = "--memory",
                 record_field: Optional[str] = "scenario.record_every", record_every: int = 0,
                 batch_field: Optional[str] = None, batch: int = 1) -> list[str]:
    """Refuse an estimate above the budget (``memory``, else the machine's available memory).

    The error names the setting that would make the job fit: the decimation (with the smallest
    value that fits) when the trajectory dominates and ``record_field`` is given, else the batch
    (with the largest that fits), else ``--memory`` (with the size needed).

    Returns:
        Warnings (an explicit ``--memory`` above the machine's available memory).

    Raises:
        ResourceError: on the setting to change.
    """
    warnings: list[str] = []
    avail = machine_memory()
    if memory is None:
        limit, where = avail, "the memory available on this machine"
    else:
        limit, where = memory, f"{memory_field} {format_size(memory)}"
        if avail is not None and memory > avail:
            warnings.append(f"{memory_field} {format_size(memory)} is more than this machine has available "
                            f"({format_size(avail)}): the run may be killed for memory")
    if limit is None or estimate.total <= limit:
        return warnings
    need = f"the run needs {estimate.describe()}, more than {where} ({format_size(limit)})"
    room = limit - estimate.baseline - estimate.host - estimate.carry
    if record_field is not None and estimate.trajectory > 0 and room > 0 and estimate.trajectory >= estimate.carry:
        # The trajectory shrinks as 1 / record_every.
        fit = max(record_every + 1, math.ceil(estimate.trajectory * record_every / room))
        raise ResourceError(record_field, f"{need}; record fewer steps ({record_field} >= {fit}, or 0 for the "
                            f"summary only), or raise {memory_field}")
    per_item = (estimate.trajectory + estimate.carry) / max(batch, 1)
    fixed = estimate.baseline + estimate.host
    fit = int((limit - fixed) // per_item) if limit > fixed and per_item > 0 else 0
    if batch_field is not None and batch > 1 and fit >= 1:
        raise ResourceError(batch_field, f"{need}; use {batch_field} {fit} or fewer, or raise {memory_field}")
    raise ResourceError(memory_field, f"{need}; raise {memory_field} to at least {format_size(estimate.total)} "
                        "on a machine that has it, or shrink the scenario (realism.latency_steps, scenario.n_agents)")


def check_run(cfg, params, *, record_every: int, record_field: str = "scenario.record_every",
              batch: int = 1, batch_field: Optional[str] = None, memory: Optional[int] = None,
              memory_field: str = "--memory", attack_names: Optional[dict[int, str]] = None,
              copies: int = TRAJECTORY_COPIES, timeseries: bool = False) -> tuple[MemoryEstimate, list[str]]:
    """Everything a command checks before compiling: :func:`jaxtvfc.limits.sanity`, then the memory budget
    (``timeseries``: the command writes the per-step table, :func:`estimate_memory`).

    Returns:
        ``(estimate, warnings)``.

    Raises:
        ScenarioError: a refused case (:class:`ResourceError` for resources), naming the setting.
    """
    from jaxtvfc.limits import sanity

    warnings = sanity(cfg, params, record_every=record_every, record_field=record_field, attack_names=attack_names)
    est = estimate_memory(cfg, params, record_every=record_every, batch=batch, copies=copies,
                          timeseries=timeseries)
    warnings += check_memory(est, memory=memory, memory_field=memory_field, record_field=record_field,
                             record_every=record_every, batch_field=batch_field, batch=batch)
    return est, warnings
