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
* :func:`sanity` — called by the commands (through :func:`jaxtvfc.resources.check_run`, which adds
  the memory estimate of :mod:`jaxtvfc.resources`) once the run's options are known, before
  anything is compiled: the rules for values that are valid on their own but almost certainly a
  mistake (refused or warned, see :data:`RULES`). They live at the command level because a
  Python user building a short test scenario with the default metrics window is not making a
  mistake worth refusing.

The caps are module constants (``jaxtvfc.limits.MAX_STEPS = ...`` raises one deliberately).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Optional, TypeGuard

from jaxtvfc.errors import ResourceError, ScenarioError

__all__ = [
    "DENSE_GRAPH_KINDS",
    "MAX_AGENTS",
    "MAX_DENSE_AGENTS",
    "MAX_KEYFRAMES",
    "MAX_LATENCY_STEPS",
    "MAX_SEED",
    "MAX_STEPS",
    "MAX_WAYPOINTS",
    "RULES",
    "SanityWarning",
    "check_seed",
    "check_sizes",
    "check_steps",
    "sanity",
    "sanity_rows",
]

MAX_AGENTS = 10_000
"""N on a sparse graph (``ring``, ``path``, ``star``, ``ring_with_chords``, ``knn``, ``geometric``,
``explicit``): the loader's tables are O(N k) (neighbour table, k-d tree builders), but its per-agent
checks are host-side Python (N = 10,000 ring: about 7 s in the loader on a loaded 2-core CPU), and
one variant's state is O(N) per step."""

MAX_DENSE_AGENTS = 1000
"""N on a dense graph (``complete``, ``random`` = Erdős–Rényi): their builders visit all N^2 / 2
pairs and the graph has O(N^2) edges, so every step costs O(N^2) (N = 3000 complete: 22 s in the
loader alone)."""

DENSE_GRAPH_KINDS = ("complete", "random")
"""The graph kinds capped at :data:`MAX_DENSE_AGENTS`."""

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
        raise ResourceError("scenario.n_agents", f"must be at most {MAX_AGENTS:,} (got {n_agents:,}): the "
                            "loader's per-agent tables and checks are host-side Python, O(N k) for k "
                            "neighbours (N = 10,000 ring: seconds)")
    gtable = spec.get("graph", {})
    kind = gtable.get("kind") if isinstance(gtable, dict) else None
    if kind in DENSE_GRAPH_KINDS and n_agents > MAX_DENSE_AGENTS:
        raise ResourceError("scenario.n_agents", f"must be at most {MAX_DENSE_AGENTS:,} with graph.kind = "
                            f"{kind!r} (got {n_agents:,}): its builder visits all N^2 / 2 pairs and every step "
                            "costs O(N^2); sparse kinds (ring, knn, geometric, ...) go to "
                            f"{MAX_AGENTS:,}")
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
# Sanity (valid, but almost certainly a mistake)
# ----------------------------------------------------------------------------------------------


def _steps_in(t0, t1, dt: float, n_steps: int):
    """How many step times ``k dt`` (``0 <= k < n_steps``) fall in ``[t0, t1)`` (elementwise)."""
    import numpy as np

    t0, t1 = np.asarray(t0, float), np.asarray(t1, float)
    with np.errstate(invalid="ignore"):
        lo = np.where(np.isfinite(t0), np.maximum(0.0, np.ceil(t0 / dt - 1e-9)), 0.0)
        hi = np.where(np.isfinite(t1), np.minimum(float(n_steps), np.ceil(t1 / dt - 1e-9)), float(n_steps))
    return np.maximum(0.0, hi - lo)


# The sanity rules' Params leaves and their per-scenario rank (a batch adds one leading axis).
_SANITY_LEAVES = {"attack_on": 1, "attack_t_start": 1, "attack_t_end": 1, "window": 1, "t_tune": 0}


def _config_rules(cfg, every: int, record_field: str, refuse, warn) -> None:
    """The rules on the Config's numbers: the decimation, the latency and the sample periods."""
    n = cfg.n_steps
    if every > n:
        refuse(0, record_field, f"must be at most the step count ({n:,}) or 0 for the summary only, got "
                                f"{every:,}: no step would be recorded")
    if 0 < every and n // every < 10:
        warn(record_field, True, lambda r: f"{record_field} = {every:,} keeps only {n // every} of {n:,} steps: the "
                                           "timeseries and overview are coarse")
    if cfg.latency_steps >= n:
        refuse(0, "realism.latency_steps", f"must be below the step count ({n:,}), got {cfg.latency_steps:,}: no "
                                           "delayed reading would arrive within the run")
    for name in ("sense_every", "command_every"):
        v = getattr(cfg, name)
        if v >= n:
            refuse(0, f"realism.{name}", f"must be below the step count ({n:,}), got {v:,}: the whole run would use "
                                         "one sample")


def _window_rules(cfg, leaves: dict, attack_names: Optional[dict[int, str]], refuse, warn) -> None:
    """The rules on the (batched) windows: attacks that never act, an empty or partial metrics
    window, a gain tuning that starts after the run."""
    import numpy as np

    n, dt = cfg.n_steps, cfg.dt
    t_end = n * dt
    on = leaves["attack_on"] > 0
    t0s, t1s = leaves["attack_t_start"], leaves["attack_t_end"]
    dead = on & (_steps_in(t0s, t1s, dt, n) == 0)
    if dead.any():
        r, i = (int(x) for x in np.argwhere(dead)[0])
        table = (attack_names or {}).get(i, f"attack[agent {i + 1}]")
        t0, t1 = float(t0s[r, i]), float(t1s[r, i])
        which = "t_end" if t1 <= 0 else "t_start"
        refuse(r, f"{table}.{which}", f"the attack window [{t0:g}, {min(t1, 1e9):g}) s holds no step of the run "
                                      f"[0, {t_end:g}) s: the attack would never act; move it inside the run or "
                                      "remove the [[attack]] table")
    w = leaves["window"]
    w0s, w1s = w[:, 0], w[:, 1]
    empty = _steps_in(w0s, w1s, dt, n) == 0
    if empty.any():
        r = int(np.argmax(empty))
        w0, w1 = float(w0s[r]), float(w1s[r])
        refuse(r, "metrics.window", f"[{w0:g}, {w1:g}] s holds no step of the run [0, {t_end:g}) s: "
                                    f"modified_restoration and the window metrics would cover nothing; set a window "
                                    f"inside [0, {t_end:g}]")

    def partial(r: int) -> str:
        w0, w1 = float(w0s[r]), float(w1s[r])
        return (f"metrics.window [{w0:g}, {w1:g}] s reaches outside the run [0, {t_end:g}] s: the window metrics "
                f"cover [{max(w0, 0):g}, {min(w1, t_end):g}] s only (mean_index_window is still divided by the full "
                f"{w1 - w0:g} s)")

    warn("metrics.window", (w0s < 0) | (w1s > t_end + 1e-9 * max(1.0, t_end)), partial)
    if cfg.mode.tunes_gain:
        tt = leaves["t_tune"]
        warn("tuning.t_tune", tt >= t_end, lambda r: f"tuning.t_tune = {float(tt[r]):g} s is after the end of the "
                                                      f"run ({t_end:g} s): kappa_g is never tuned in mode "
                                                      f"{cfg.mode.value}")


@dataclasses.dataclass(frozen=True)
class SanityWarning:
    """A warned sanity rule over a batch: its field, the message of its first row, how many rows."""

    field: str
    message: str
    row: int
    count: int


def sanity_rows(cfg, params, *, record_every: Optional[int] = None, record_field: str = "scenario.record_every",
                attack_names: Optional[dict[int, str]] = None,
                row_name: Optional[Any] = None) -> list[SanityWarning]:
    """The sanity rules of :data:`RULES` for one Config and a batch of its scenarios (vectorized).

    The one implementation behind :func:`sanity` (``jaxtvfc run``: one scenario) and the sweep's
    plan (:func:`jaxtvfc.sweep.plan`: every variant of a structure group): the rule leaves
    (attack windows, metrics window, ``t_tune``) may carry a leading batch axis, the others are
    shared.

    Args:
        cfg, params: the Config and the (possibly batched) Params.
        record_every: the decimation the run will use (``None``: ``cfg.record_every``).
        record_field: how to name the decimation in messages.
        attack_names: agent index -> its ``[[attack]]`` table; default ``"attack[agent i]"``.
        row_name: ``row -> text`` naming a batch row in a refusal (``"variant 3 (gains.kappa_g =
            0.5)"``); the error then reads ``ScenarioError(<field>, "<row>: <message>")``.

    Returns:
        One :class:`SanityWarning` per warned rule (its first row and the number of rows).

    Raises:
        ScenarioError: the first refused case (first row, first rule), naming its field.
    """
    import numpy as np

    def refuse(row: int, field: str, message: str):
        if row_name is not None:
            message = f"{row_name(row)}: {message}"
        raise ScenarioError(field, message)

    leaves = {}
    for name, rank in _SANITY_LEAVES.items():
        a = np.asarray(getattr(params, name), float)
        leaves[name] = a.reshape((-1,) + a.shape[a.ndim - rank:])
    B = max(a.shape[0] for a in leaves.values())
    leaves = {k: np.broadcast_to(a, (B,) + a.shape[1:]) for k, a in leaves.items()}
    out: list[SanityWarning] = []

    def warn(field: str, mask, message_fn) -> None:
        mask = np.broadcast_to(np.asarray(mask, bool), (B,))
        if mask.any():
            r = int(np.argmax(mask))
            out.append(SanityWarning(field, message_fn(r), r, int(mask.sum())))

    _config_rules(cfg, cfg.record_every if record_every is None else record_every, record_field, refuse, warn)
    _window_rules(cfg, leaves, attack_names, refuse, warn)
    return out


def sanity(cfg, params, *, record_every: Optional[int] = None, record_field: str = "scenario.record_every",
           attack_names: Optional[dict[int, str]] = None) -> list[str]:
    """The sanity rules of :data:`RULES` for one scenario (:func:`sanity_rows` with one row).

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
    return [w.message for w in sanity_rows(cfg, params, record_every=record_every, record_field=record_field,
                                           attack_names=attack_names)]
