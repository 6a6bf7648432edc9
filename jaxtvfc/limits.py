r"""Resource limits and sanity checks of a run: every rule beyond one field's declared bounds.

The declarations (:mod:`jaxtvfc.params`, :class:`~jaxtvfc.config.Config`) say what each number
may be on its own. This module holds the rest, in one place, so that a command refuses a job
*before any work* (exit 2, ``ERROR: <field>: <what is allowed>``) instead of hanging, running out
of memory inside XLA, or computing nonsense. Two entry points, called at two moments:

* :func:`check_sizes` — called by the scenario loader (:func:`jaxtvfc.scenario.build_scenario`)
  as soon as N is read, *before it builds any array*: hard caps on the numbers that size
  everything after them (agents, formation keyframes, trajectory waypoints, steps, latency
  buffer). These hold for every use of a scenario (the loader itself, the Python API, every
  command): past them the loader's own arrays, the compiled program or its step counter blow up.
* :func:`check_run` — called by the commands once the run's options are known (decimation, batch,
  precision, ``--memory``), before anything is compiled: the sanity rules (valid on their own but
  almost certainly a mistake: refused or warned, see :data:`RULES`) and the memory estimate
  (:func:`estimate_memory`, from the shapes of the outputs and the scan carry, compared with the
  machine's available memory and the ``--memory`` budget). They live at the command level because
  the estimate depends on the options and because a Python user building a short test scenario
  with the default metrics window is not making a mistake worth refusing.

The caps are module constants (``jaxtvfc.limits.MAX_STEPS = ...`` raises one deliberately).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from pathlib import Path
from typing import Any, Optional, TypeGuard, Union

from jaxtvfc.errors import ScenarioError

__all__ = [
    "MAX_AGENTS",
    "MAX_KEYFRAMES",
    "MAX_LATENCY_STEPS",
    "MAX_SEED",
    "MAX_STEPS",
    "MAX_WAYPOINTS",
    "RULES",
    "MemoryEstimate",
    "ResourceError",
    "check_memory",
    "check_run",
    "check_seed",
    "check_sizes",
    "check_steps",
    "estimate_memory",
    "format_size",
    "machine_memory",
    "parse_size",
    "sanity",
]

MAX_AGENTS = 1000
"""N: the graph builders and neighbour tables are host-side Python, O(N^2) for a complete graph
(N = 3000 complete: 22 s in the loader alone)."""

MAX_KEYFRAMES = 32
"""Formation keyframes: each one is unrolled into the compiled step (16 keyframes compile 5x
slower than one)."""

MAX_WAYPOINTS = 32
"""Trajectory waypoints (``kind = "keyframes"``): unrolled like the formation keyframes."""

MAX_STEPS = 10_000_000
"""Steps of one run (``round(duration / dt)``): 2 min for one N = 6 scenario on a 2-core CPU
(13 us a step) and far inside the int32 step counter; 1e5 s of simulated time at dt = 0.01 s."""

MAX_LATENCY_STEPS = 10_000
"""Latency buffer: the FIFO of past states is shifted every step (cost and memory O(latency))."""

MAX_SEED = 2**63 - 1
"""Largest noise seed ``jax.random.key`` accepts (a signed 64-bit integer)."""

BASELINE_BYTES = 448 * 2**20
"""Working set of a jaxtvfc process before its outputs: Python, JAX, XLA and one compiled closed
loop (measured peak RSS of a summary-only ``jaxtvfc run``: 375 MiB at N = 48, 370-420 MiB at N = 6)."""

TRAJECTORY_COPIES = 3
"""Live copies of a recorded trajectory at the peak of ``jaxtvfc run``: the scan's output buffer,
the pandas frame and the Arrow table written to Parquet (measured: recording 20,000 steps of
N = 48, 124 MB, raised the peak RSS by 308 MiB = 2.6 copies; ``tests/test_reliability.py``)."""

CARRY_COPIES = 3
"""Live copies of the scan carry (the latency buffers dominate it): carry in, carry out, and the
shifted FIFO."""

RULES = {
    "attack window outside the run": "refused (the attack would never act)",
    "metrics window outside the run": "refused (the window metrics would cover nothing)",
    "metrics window partly outside the run": "warned (they cover only the part inside)",
    "decimation beyond the step count": "refused (no step would be recorded)",
    "fewer than 10 recorded steps": "warned",
    "latency >= the step count": "refused (no delayed reading would arrive)",
    "sense/command period >= the step count": "refused (one sample for the whole run)",
    "gain tuning starts after the run (modes gain, cl_gain)": "warned (kappa_g is never tuned)",
    "memory estimate above the budget": "refused (names the setting that would fit)",
}
"""Each sanity rule and what a command does about it (also in ``docs/scenario.md``)."""


class ResourceError(ScenarioError):
    """A run would exceed a resource limit (steps, sizes, memory); ``field`` is the setting to change."""


# ----------------------------------------------------------------------------------------------
# Sizes (the loader, before any array is built)
# ----------------------------------------------------------------------------------------------


def _is_int(v) -> TypeGuard[int]:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_pos_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 and math.isfinite(v)


def _count(n: float) -> str:
    return f"{n:,.0f}" if n < 1e15 else f"{n:.3g}"


def check_steps(duration: float, dt: float, field: str = "scenario.duration") -> int:
    """``round(duration / dt)`` if it is at most :data:`MAX_STEPS`.

    Raises:
        ResourceError: on ``field``, naming both settings and the cap.
    """
    ratio = duration / dt if dt > 0 else math.inf
    if not math.isfinite(ratio) or ratio > MAX_STEPS + 0.5:
        raise ResourceError(
            field,
            f"the run would have {_count(ratio) if math.isfinite(ratio) else 'infinitely many'} steps "
            f"(scenario.duration / scenario.dt = {duration:g} s / {dt:g} s); at most {MAX_STEPS:,} are "
            f"allowed: shorten scenario.duration or enlarge scenario.dt "
            f"(duration <= {MAX_STEPS * dt:.6g} s at this dt)",
        )
    return int(round(ratio))


def check_sizes(spec: dict[str, Any], n_agents: int) -> None:
    """Hard caps on the numbers that size a scenario, read from the raw file document.

    Called by the loader once ``n_agents`` is validated, before it builds arrays. A value of the
    wrong type is left alone here: the loader's declared checks report it next.

    Raises:
        ResourceError: naming the file key and its cap.
    """
    if n_agents > MAX_AGENTS:
        raise ResourceError("scenario.n_agents", f"must be at most {MAX_AGENTS} (got {n_agents:,}): the graph "
                            "and neighbour tables are built host-side, O(N^2)")
    form = spec.get("formation", {})
    kfs = form.get("keyframes") if isinstance(form, dict) else None
    if isinstance(kfs, list) and len(kfs) > MAX_KEYFRAMES:
        raise ResourceError("formation.keyframes", f"at most {MAX_KEYFRAMES} keyframes (got {len(kfs):,}): "
                            "each one is unrolled into the compiled step")
    traj = spec.get("trajectory", {})
    if isinstance(traj, dict):
        for key in ("waypoints", "times"):
            v = traj.get(key)
            if isinstance(v, list) and len(v) > MAX_WAYPOINTS:
                raise ResourceError(f"trajectory.{key}", f"at most {MAX_WAYPOINTS} waypoints (got {len(v):,}): "
                                    "each one is unrolled into the compiled step")
    from jaxtvfc.config import Config  # the declared defaults of duration and dt

    decls = Config.decls()
    sc = spec.get("scenario", {})
    sc = sc if isinstance(sc, dict) else {}
    duration = sc.get("duration", decls["duration"].default)
    dt = sc.get("dt", decls["dt"].default)
    if _is_pos_num(duration) and _is_pos_num(dt):
        # Name the setting that is further from its default (the message names both).
        far_dt = math.log(decls["dt"].default / dt) > math.log(duration / decls["duration"].default)
        field = "scenario.dt" if ("dt" in sc and (far_dt or "duration" not in sc)) else "scenario.duration"
        check_steps(float(duration), float(dt), field)
    real = spec.get("realism", {})
    lat = real.get("latency_steps") if isinstance(real, dict) else None
    if _is_int(lat) and lat > MAX_LATENCY_STEPS:
        raise ResourceError("realism.latency_steps", f"must be at most {MAX_LATENCY_STEPS:,} steps (got {lat:,}): "
                            "the latency buffer is shifted every step")
    # The replay attack's buffer of past positions: given directly, or as an attack's delay / dt.
    buf = sc.get("replay_buffer")
    if _is_int(buf) and buf > MAX_LATENCY_STEPS:
        raise ResourceError("scenario.replay_buffer", f"must be at most {MAX_LATENCY_STEPS:,} steps (got {buf:,}): "
                            "the replay buffer is shifted every step")
    tables = spec.get("attack", [])
    tables = [tables] if isinstance(tables, dict) else tables
    if isinstance(tables, list) and _is_pos_num(dt):
        for q, a in enumerate(tables):
            delay = a.get("delay") if isinstance(a, dict) else None
            if _is_pos_num(delay) and delay / dt > MAX_LATENCY_STEPS:
                raise ResourceError(f"attack[{q}].delay", f"must be at most {MAX_LATENCY_STEPS:,} steps of dt "
                                    f"({MAX_LATENCY_STEPS * dt:g} s at dt = {dt:g} s), got {delay:g} s: the replay "
                                    "buffer is shifted every step")


def check_seed(field: str, seed: Any) -> int:
    """A noise seed: an integer in ``0..MAX_SEED``.

    Raises:
        ScenarioError: on ``field``.
    """
    if not _is_int(seed) or not 0 <= seed <= MAX_SEED:
        raise ScenarioError(field, f"must be an integer in 0..{MAX_SEED} (2^63 - 1), got {seed!r}")
    return seed


# ----------------------------------------------------------------------------------------------
# Memory
# ----------------------------------------------------------------------------------------------

# The units of ``jaxtvfc sweep --memory`` (jaxtvfc.sweep.run): K/M/G/T alone are decimal.
_UNITS = {"": 1, "b": 1, "k": 10**3, "kb": 10**3, "m": 10**6, "mb": 10**6, "g": 10**9, "gb": 10**9,
          "t": 10**12, "tb": 10**12, "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}


def parse_size(text: str, field: str = "--memory") -> int:
    """``"4GiB"``, ``"512MiB"``, ``"2G"`` (= 2e9), ``"1.5GB"``, ``"2000000"`` -> bytes.

    Raises:
        ScenarioError: on ``field`` for anything else, or a size that is not positive.
    """
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([a-zA-Z]*)\s*", str(text))
    unit = m.group(2).lower() if m else None
    if m is None or unit not in _UNITS:
        raise ScenarioError(field, f"must be a size such as 4GiB, 512MiB, 2G or 1.5GB, got {text!r}")
    value = float(m.group(1)) * _UNITS[unit]
    if not math.isfinite(value) or value < 2**20:
        raise ScenarioError(field, f"must be at least 1 MiB, got {text!r}")
    return int(value)


def format_size(n: Union[int, float]) -> str:
    """Bytes in binary units (``"1.5 GiB"``)."""
    for unit, f in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if abs(n) >= f:
            return f"{n / f:.3g} {unit}"
    return f"{n:.0f} B"


def _read_int(path: str) -> Optional[int]:
    try:
        text = Path(path).read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def machine_memory() -> Optional[int]:
    """Bytes this process could still use: ``MemAvailable`` (``/proc/meminfo``; else ``sysconf``),
    capped by a cgroup memory limit when one is set. ``None`` when nothing can be read."""
    avail = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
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
    for limit_file, usage_file in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        limit = _read_int(limit_file)
        if limit is not None and limit < 2**60:
            room = max(limit - (_read_int(usage_file) or 0), 0)
            avail = room if avail is None else min(avail, room)
            break
    return avail


@dataclasses.dataclass(frozen=True)
class MemoryEstimate:
    """Peak memory of a run, by part (bytes).

    Attributes:
        records: recorded steps per scenario.
        record_bytes: bytes of one recorded step of one scenario.
        trajectory: recorded trajectories, all live copies.
        carry: the scan carry (state, twin, latency buffers), all live copies.
        baseline: Python, JAX and the compiled program.
    """

    records: int
    record_bytes: int
    trajectory: int
    carry: int
    baseline: int = BASELINE_BYTES
    copies: int = 1
    batch: int = 1
    detail: str = ""  # replaces the "records x bytes x runs x copies" breakdown when given

    @property
    def total(self) -> int:
        """Sum of the parts."""
        return self.trajectory + self.carry + self.baseline

    def describe(self) -> str:
        """``about 1.2 GiB (trajectory ..., carry ..., working set ...)``."""
        times = "".join(f" x {k:,} {w}" for k, w in ((self.batch, "runs"), (self.copies, "copies")) if k > 1)
        detail = self.detail or f"{self.records:,} steps x {format_size(self.record_bytes)}{times}"
        return (f"about {format_size(self.total)} (recorded trajectory {format_size(self.trajectory)}: "
                f"{detail}; scan carry {format_size(self.carry)}; working set {format_size(self.baseline)})")


def _tree_bytes(tree) -> int:
    import jax

    return int(sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(tree)))


_RECORD_BYTES: dict = {}


def _record_bytes(n_agents: int, dim: int, dtype: str, cfg, params) -> int:
    """Bytes of one recorded step (one :class:`~jaxtvfc.StepOut`), traced once per (N, n, dtype).

    ``jax.eval_shape`` of :func:`jaxtvfc.simulate_one` recording every step of a two-step run:
    the shapes of every recorded field, which depend on N, n and the float dtype only.
    """
    key_ = (n_agents, dim, dtype)
    if key_ not in _RECORD_BYTES:
        import jax
        import jax.random as jr

        from jaxtvfc._simulate import simulate_one

        try:
            short = cfg.replace(duration=2 * cfg.dt)  # the record's shape does not depend on the length
        except ScenarioError:
            short = cfg
        key = jax.ShapeDtypeStruct((), jr.key(0).dtype)
        out = jax.eval_shape(lambda p, k: simulate_one(short, p, k, 1).trajectory, params, key)
        _RECORD_BYTES[key_] = _tree_bytes(out) // max(jax.tree_util.tree_leaves(out)[0].shape[0], 1)
    return _RECORD_BYTES[key_]


def estimate_memory(cfg, params, *, record_every: int, batch: int = 1, copies: int = TRAJECTORY_COPIES,
                    baseline: int = BASELINE_BYTES) -> MemoryEstimate:
    """Peak memory of ``batch`` runs of one Config, from the shapes (nothing is compiled or run).

    ``jax.eval_shape`` of :func:`jaxtvfc.simulate_one` gives the bytes of one recorded step (every
    :class:`~jaxtvfc.StepOut` field; ``n_steps // record_every`` of them are kept) and of
    :func:`jaxtvfc.init_sim` the scan carry's (latency and replay buffers included); each is
    multiplied by ``batch`` and its live copies.
    """
    import jax

    from jaxtvfc._simulate import init_sim

    carry = _tree_bytes(jax.eval_shape(lambda p: init_sim(cfg, p), params))
    records, per_record = 0, 0
    if record_every > 0:
        records = cfg.n_steps // record_every
        dtype = jax.tree_util.tree_leaves(params)[0].dtype
        per_record = _record_bytes(cfg.n_agents, cfg.dim, str(dtype), cfg, params)
    return MemoryEstimate(records=records, record_bytes=per_record,
                          trajectory=batch * copies * records * per_record,
                          carry=batch * CARRY_COPIES * carry, baseline=baseline, copies=copies, batch=batch)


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
    room = limit - estimate.baseline - estimate.carry
    if record_field is not None and estimate.trajectory > 0 and room > 0 and estimate.trajectory >= estimate.carry:
        # The trajectory shrinks as 1 / record_every.
        fit = max(record_every + 1, math.ceil(estimate.trajectory * record_every / room))
        raise ResourceError(record_field, f"{need}; record fewer steps ({record_field} >= {fit}, or 0 for the "
                            f"summary only), or raise {memory_field}")
    per_item = (estimate.trajectory + estimate.carry) / max(batch, 1)
    fit = int((limit - estimate.baseline) // per_item) if limit > estimate.baseline and per_item > 0 else 0
    if batch_field is not None and batch > 1 and fit >= 1:
        raise ResourceError(batch_field, f"{need}; use {batch_field} {fit} or fewer, or raise {memory_field}")
    raise ResourceError(memory_field, f"{need}; raise {memory_field} to at least {format_size(estimate.total)} "
                        "on a machine that has it, or shrink the scenario (realism.latency_steps, scenario.n_agents)")


# ----------------------------------------------------------------------------------------------
# Sanity (valid, but almost certainly a mistake)
# ----------------------------------------------------------------------------------------------


def _steps_in(t0: float, t1: float, dt: float, n_steps: int) -> int:
    """How many step times ``k dt`` (``0 <= k < n_steps``) fall in ``[t0, t1)``."""
    lo = max(0, math.ceil(t0 / dt - 1e-9)) if math.isfinite(t0) else 0
    hi = min(n_steps, math.ceil(t1 / dt - 1e-9)) if math.isfinite(t1) else n_steps
    return max(0, hi - lo)


def sanity(cfg, params, *, record_every: Optional[int] = None, record_field: str = "scenario.record_every",
           attack_names: Optional[dict[int, str]] = None) -> list[str]:
    """The sanity rules of :data:`RULES` for one scenario.

    Args:
        cfg, params: the scenario.
        record_every: the decimation the run will use (``None``: ``cfg.record_every``).
        record_field: how to name the decimation in messages (the file key or the flag).
        attack_names: agent index -> its ``[[attack]]`` table (``"attack[0]"``); default
            ``"attack[agent i]"``.

    Returns:
        Warnings (one line each).

    Raises:
        ScenarioError: a refused case, naming its field.
    """
    import numpy as np

    warnings: list[str] = []
    n, dt = cfg.n_steps, cfg.dt
    t_end = n * dt
    every = cfg.record_every if record_every is None else record_every
    if every > n:
        raise ScenarioError(record_field, f"must be at most the step count ({n:,}) or 0 for the summary only, got "
                            f"{every:,}: no step would be recorded")
    if 0 < every and n // every < 10:
        warnings.append(f"{record_field} = {every:,} keeps only {n // every} of {n:,} steps: the timeseries and "
                        "overview are coarse")
    if cfg.latency_steps >= n:
        raise ScenarioError("realism.latency_steps", f"must be below the step count ({n:,}), got "
                            f"{cfg.latency_steps:,}: no delayed reading would arrive within the run")
    for name in ("sense_every", "command_every"):
        v = getattr(cfg, name)
        if v >= n:
            raise ScenarioError(f"realism.{name}", f"must be below the step count ({n:,}), got {v:,}: the whole "
                                "run would use one sample")
    on = np.asarray(params.attack_on) > 0
    t0s, t1s = np.asarray(params.attack_t_start, float), np.asarray(params.attack_t_end, float)
    for i in np.nonzero(on)[0]:
        table = (attack_names or {}).get(int(i), f"attack[agent {i + 1}]")
        t0, t1 = float(t0s[i]), float(t1s[i])
        if _steps_in(t0, t1, dt, n) == 0:
            which = "t_end" if t1 <= 0 else "t_start"
            raise ScenarioError(f"{table}.{which}", f"the attack window [{t0:g}, {min(t1, 1e9):g}) s holds no step "
                                f"of the run [0, {t_end:g}) s: the attack would never act; move it inside the run "
                                "or remove the [[attack]] table")
    w0, w1 = (float(x) for x in np.asarray(params.window, float))
    inside = _steps_in(w0, w1, dt, n)
    if inside == 0:
        raise ScenarioError("metrics.window", f"[{w0:g}, {w1:g}] s holds no step of the run [0, {t_end:g}) s: "
                            f"modified_restoration and the window metrics would cover nothing; set a window "
                            f"inside [0, {t_end:g}]")
    if w0 < 0 or w1 > t_end + 1e-9 * max(1.0, t_end):
        warnings.append(f"metrics.window [{w0:g}, {w1:g}] s reaches outside the run [0, {t_end:g}] s: the window "
                        f"metrics cover [{max(w0, 0):g}, {min(w1, t_end):g}] s only (mean_index_window is still "
                        f"divided by the full {w1 - w0:g} s)")
    if cfg.mode.tunes_gain and float(params.t_tune) >= t_end:
        warnings.append(f"tuning.t_tune = {float(params.t_tune):g} s is after the end of the run ({t_end:g} s): "
                        f"kappa_g is never tuned in mode {cfg.mode.value}")
    return warnings


def check_run(cfg, params, *, record_every: int, record_field: str = "scenario.record_every",
              batch: int = 1, batch_field: Optional[str] = None, memory: Optional[int] = None,
              memory_field: str = "--memory", attack_names: Optional[dict[int, str]] = None,
              copies: int = TRAJECTORY_COPIES) -> tuple[MemoryEstimate, list[str]]:
    """Everything a command checks before compiling: :func:`sanity`, then the memory budget.

    Returns:
        ``(estimate, warnings)``.

    Raises:
        ScenarioError: a refused case (:class:`ResourceError` for resources), naming the setting.
    """
    warnings = sanity(cfg, params, record_every=record_every, record_field=record_field, attack_names=attack_names)
    est = estimate_memory(cfg, params, record_every=record_every, batch=batch, copies=copies)
    warnings += check_memory(est, memory=memory, memory_field=memory_field, record_field=record_field,
                             record_every=record_every, batch_field=batch_field, batch=batch)
    return est, warnings
