r"""The closed loop: the one module that composes the concepts into a step function.

Private: its public names are re-exported by :mod:`jaxtvfc` (``jaxtvfc.simulate``,
``jaxtvfc.simulate_one``, ``jaxtvfc.sim_step``, ...).

Step k (time :math:`t_k = k\,\Delta t`), for one scenario:

1. **Sense** (:func:`jaxtvfc.sensors.sensors_step`): GPS (deceived inside each attack window),
   velocity and relative readings of the true state, optionally ``latency_steps`` old, plus
   noise; sample-and-hold at ``sense_every`` steps.
2. **Estimate and detect** (``alg:1``, :func:`jaxtvfc.detector.resilient_update`).
3. **Tune** :math:`\kappa_g` (``eq:CL:gain:regu``) in modes ``gain``/``cl_gain``.
4. **Control** (``eq:control:input``) with the global term fed raw GPS (``none``, ``gain``) or the
   estimate (``cl``, ``cl_gain``). Steps 2-4 run every ``command_every`` steps (command and
   detector output held).
5. **Actuate and integrate**: saturation, first-order lag, exact ZOH (:mod:`jaxtvfc.dynamics`).
6. **Score**: index of the true state at :math:`t_k` and the detector's alarm
   (:mod:`jaxtvfc.metrics`), folded into the running summaries; the attack-free *twin* (same
   noise, every attack field neutral: :func:`jaxtvfc.attacks.attack_free`) runs alongside when
   ``Config.reference_twin``.

Divergence (NOTES items 3 and 16): when a tracking error exceeds ``divergence_bound`` or any state
turns non-finite, the run is flagged, its state frozen at the last good step, and its index is 0
from then on; nothing non-finite reaches an output. (A summary kernel whose metric groups read only
the index after a divergence lets the state run on instead, the same summaries bit for bit:
:func:`jaxtvfc.metrics.needs_freeze`.)

Noise at step k is a pure function of ``(key, k)`` (``jr.fold_in``, STYLE C11): the step function
itself takes the noise sample as an input so that the batch engine (:mod:`jaxtvfc.engine`) can
draw a whole batch's noise at once (:mod:`jaxtvfc.noise`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import jax.random as jr
import jax.tree_util as jtu
import numpy as np
from jax import lax

import jaxtvfc.attacks as attacks
import jaxtvfc.controller as controller
import jaxtvfc.detector as detector
import jaxtvfc.dynamics as dynamics
import jaxtvfc.estimator as estimator
import jaxtvfc.graph as graph
import jaxtvfc.metrics as metrics
import jaxtvfc.sensors as sensors
import jaxtvfc.trajectories as trajectories
from jaxtvfc._linalg import small_sum
from jaxtvfc._types import AgentBool, AgentScalar, AgentVector, Array, Bool, Int, Scalar
from jaxtvfc.config import Config, Params
from jaxtvfc.defaults import validate
from jaxtvfc.noise import NoiseSample, draw_noise

__all__ = [
    "SimResult",
    "SimState",
    "StepOut",
    "SystemState",
    "init_sim",
    "init_system",
    "run_scan",
    "sim_step",
    "simulate",
    "simulate_one",
    "trajectory_to_numpy",
]


class SystemState(NamedTuple):
    """State of one closed loop (the attacked system or its twin).

    Attributes:
        position, velocity: true :math:`x_i, \\dot x_i` ``(N, n)``.
        accel: applied acceleration (actuator-lag state) ``(N, n)``.
        command: held command :math:`u_i` ``(N, n)``.
        eif: filter state.
        kappa_g: current global gains ``(N,)``.
        sensors: held readings and latency buffers.
        detector: detector state.
        detection: held detector outputs.
        diverged: flag ``()``.
    """

    position: AgentVector
    velocity: AgentVector
    accel: AgentVector
    command: AgentVector
    eif: estimator.EIFState
    kappa_g: AgentScalar
    sensors: sensors.SensorState
    detector: Any  # the detector kind's state (jaxtvfc.kinds.DetectorKind.init)
    detection: detector.DetectorOut
    diverged: Bool[Array, ""]


class SimState(NamedTuple):
    """Scan carry: the system, its attack-free twin (``None`` without one), running metrics and
    the step counter."""

    system: SystemState
    twin: Optional[SystemState]
    metrics: metrics.MetricState
    step: Int[Array, ""]


class StepOut(NamedTuple):
    """What trajectory mode records per (decimated) step; times are :math:`t_k`.

    ``kl``, ``beta`` and ``accepted`` are the detector's ``statistic``, ``quality`` and
    ``accepted`` (:class:`~jaxtvfc.detector.DetectorOut`; the names of the paper's KL test).
    """

    time: Scalar
    position: AgentVector
    gps: AgentVector
    estimate: AgentVector
    desired: AgentVector
    index: Scalar
    index_ref: Scalar
    kl: AgentScalar
    beta: AgentScalar
    kappa_g: AgentScalar
    accepted: AgentBool
    xi: AgentVector
    command: AgentVector
    attack_active: AgentScalar
    diverged: Bool[Array, ""]


class SimResult(NamedTuple):
    """Output of :func:`simulate`: summary metrics, the recorded trajectory (or ``None``)."""

    summary: metrics.Summary
    trajectory: Optional[StepOut]


def init_system(cfg: Config, params: Params) -> SystemState:
    """Initial state of one closed loop at :math:`t = 0`."""
    dtype = params.x0.dtype
    zeros = jnp.zeros((cfg.n_agents, cfg.dim), dtype)
    return SystemState(
        position=params.x0,
        velocity=params.v0,
        accel=zeros,
        command=zeros,
        eif=estimator.init_eif(cfg, params),
        kappa_g=params.kappa_g,
        sensors=sensors.init_sensors(cfg, params),
        detector=detector.init_detector(cfg, params),
        detection=detector.idle_output(cfg, dtype),
        diverged=jnp.zeros((), bool),
    )


def init_sim(cfg: Config, params: Params, metric_groups: Optional[tuple] = None) -> SimState:
    """Initial scan carry (the twin, if any, starts from the same state); the running summaries of
    the metric groups ``metric_groups`` (:func:`jaxtvfc.metrics.selection`; None = every group)."""
    twin = init_system(cfg, attacks.attack_free(params)) if cfg.reference_twin else None
    return SimState(init_system(cfg, params), twin, metrics.init_metrics(cfg, params, metric_groups),
                    jnp.zeros((), jnp.int32))


def _command(cfg: Config, params: Params, s: SystemState, readings, k, t, des):
    """Steps 2-4 of one closed loop: estimate and detect (``alg:1``), tune :math:`\\kappa_g`
    (``eq:CL:gain:regu``) and control (``eq:control:input``), every ``command_every`` steps (held
    in between).

    Returns:
        ``(eif, detector state, DetectorOut, kappa_g, command)``.
    """
    dtype = s.position.dtype
    h, h_dot, h_ddot = des
    mask = graph.present(cfg, params.edge_weights)  # cooperative localization: present neighbours only
    dt_c = jnp.asarray(cfg.dt, dtype) * cfg.command_every
    n_i = graph.present_degrees(cfg, params.edge_weights).astype(dtype)
    h_nbr = graph.gather_neighbours(cfg, h)
    pseudo_sum = small_sum(jnp.where(mask[..., None], h_nbr - readings.rel, 0.0), 1) - readings.rel_sum_noise
    eif_new, dstate, det = detector.resilient_update(
        cfg, params, s.eif, s.detector, readings.vel, readings.gps, pseudo_sum, n_i, dt_c, t
    )
    if cfg.mode.tunes_gain:
        kappa_new = controller.tune_gain(params, s.kappa_g, det.quality, t, dt_c, relax=cfg.relax)
    else:
        kappa_new = s.kappa_g
    pos_global = eif_new.position if cfg.mode.uses_estimate else readings.gps
    u_new = controller.control_input(
        cfg, params, kappa_new, h, h_dot, h_ddot, readings.vel, pos_global, readings.rel, readings.relvel,
        rel_noise=(readings.rel_wsum_noise, readings.relvel_wsum_noise),
    )
    if cfg.command_every > 1:
        ctick = (k % cfg.command_every) == 0
        pick = lambda a, b: jnp.where(ctick, a, b)  # noqa: E731
        eif_new = jtu.tree_map(pick, eif_new, s.eif)
        dstate = jtu.tree_map(pick, dstate, s.detector)
        det = jtu.tree_map(pick, det, s.detection)
        kappa_new = pick(kappa_new, s.kappa_g)
        u_new = pick(u_new, s.command)
    return eif_new, dstate, det, kappa_new, u_new


def _system_step(cfg: Config, params: Params, s: SystemState, k, des, des_sensed, noise: NoiseSample,
                 freeze: bool = True):
    """Advance one closed loop by one step.

    ``des_sensed`` is the desired motion at the measurement time (``latency_steps`` earlier): the
    attacker's :math:`\\xi` is formed from the state it spoofs, at the time it was measured.
    ``freeze`` (static): hold the state at its last finite value once diverged (trajectories,
    gradients, the detector's alarm); a summary kernel whose metric groups read only the index
    after a divergence passes False (:func:`jaxtvfc.metrics.needs_freeze`): the index is 0 from the
    step the run diverged on either way, and the flag stays set.

    Returns:
        ``(new_state, StepOut-without-index_ref, alarm)``: ``alarm`` is the (held) detector's.
    """
    dtype = s.position.dtype
    dt = jnp.asarray(cfg.dt, dtype)
    t = k.astype(dtype) * dt
    h, h_dot, h_ddot = des

    # 1. Sense.
    sens, active = sensors.sensors_step(
        cfg, params, s.sensors, s.position, s.velocity, s.kappa_g, k, des_sensed, noise,
        filter_view=(s.eif, s.detector, dt * cfg.command_every),
    )
    readings = sens.readings

    # 2-4. Estimate, detect, tune, control (every command_every steps).
    eif_new, dstate, det, kappa_new, u_new = _command(cfg, params, s, readings, k, t, des)

    # 5. Actuate and integrate.
    a_new = dynamics.actuator_step(s.accel, dynamics.saturate(u_new, params.u_max), params.actuator_tau, dt)
    x_new, v_new = dynamics.zoh_step(s.position, s.velocity, a_new, dt)

    # Divergence: freeze at the last good state.
    err = jnp.max(jnp.abs(x_new - h))
    finite = (
        jnp.all(jnp.isfinite(x_new))
        & jnp.all(jnp.isfinite(v_new))
        & jnp.all(jnp.isfinite(eif_new.position))
        & jnp.all(jnp.isfinite(eif_new.info_matrix))
    )
    bad = ~finite | ~(err <= params.divergence_bound)
    diverged = s.diverged | bad
    new = SystemState(
        position=x_new,
        velocity=v_new,
        accel=a_new,
        command=u_new,
        eif=eif_new,
        kappa_g=kappa_new,
        sensors=sens,
        detector=dstate,
        detection=det,
        diverged=diverged,
    )
    if freeze:
        new = jtu.tree_map(lambda old, nw: jnp.where(diverged, old, nw), s, new)
    new = new._replace(diverged=diverged)

    # 6. Score the true state at t_k.
    x_tilde = s.position - h
    index = jnp.where(s.diverged, 0.0, metrics.performance_index(cfg, params, x_tilde))
    xi_true = controller.formation_xi(cfg, params, x_tilde, s.velocity - h_dot, s.kappa_g)
    out = StepOut(
        time=t,
        position=s.position,
        gps=readings.gps,
        estimate=eif_new.position,
        desired=h,
        index=index,
        index_ref=index,
        kl=det.statistic,
        beta=det.quality,
        kappa_g=kappa_new,
        accepted=det.accepted,
        xi=xi_true,
        command=u_new,
        attack_active=active,
        diverged=s.diverged,
    )
    return new, out, det.alarm


def _desired_pair(cfg: Config, params: Params, k):
    """The desired motion at :math:`t_k` and as the (possibly late) sensors see it."""
    dtype = params.x0.dtype
    t = k.astype(dtype) * jnp.asarray(cfg.dt, dtype)
    des = trajectories.desired(cfg, params, t)
    if cfg.latency_steps > 0:
        des_sensed = trajectories.desired(cfg, params, t - cfg.latency_steps * jnp.asarray(cfg.dt, dtype))
    else:
        des_sensed = des
    return des, des_sensed


def twin_step(cfg: Config, params: Params, twin: SystemState, k, noise: NoiseSample, freeze: bool = True):
    """One step of the attack-free twin (same noise, every attack field neutral).

    It depends on the noise draw and the non-attack numbers only, so the batch engine computes it
    once per group of variants sharing both (:mod:`jaxtvfc.engine`).

    Returns:
        ``(new_twin, index)``: the twin's state and its performance index at :math:`t_k`.
    """
    twin, tout, _ = system_step(cfg, attacks.attack_free(params), twin, k, noise, freeze)
    return twin, tout.index


def system_step(cfg: Config, params: Params, s: SystemState, k, noise: NoiseSample, freeze: bool = True):
    """One step of one closed loop at step k (the desired motion, then sensors, estimator,
    detector, controller and plant): what :func:`twin_step` (with every attack field neutral)
    and :func:`attacked_step` (before its metrics) both advance. ``freeze`` (static): see
    :func:`_system_step` (False only in summary kernels, :func:`jaxtvfc.metrics.needs_freeze`).

    Returns:
        ``(new_state, StepOut-without-index_ref, alarm)``.
    """
    des, des_sensed = _desired_pair(cfg, params, k)
    return _system_step(cfg, params, s, k, des, des_sensed, noise, freeze)


def attacked_step(cfg: Config, params: Params, system: SystemState, m: metrics.MetricState, k,
                  noise: NoiseSample, index_ref, metric_groups: Optional[tuple] = None):
    """One step of the attacked system and its running metrics, given the reference index.

    Args:
        index_ref: the attack-free twin's index at :math:`t_k` (:func:`twin_step`; 1 without a
            twin).
        metric_groups: the metric groups ``m`` carries (:func:`jaxtvfc.metrics.selection`; None =
            every group).

    Returns:
        ``(new_system, new_metrics, StepOut)``.
    """
    system, out, alarm = system_step(cfg, params, system, k, noise)
    out = out._replace(index_ref=jnp.asarray(index_ref, params.x0.dtype))
    m = metrics.metrics_step(
        cfg, params, m, k, out.index, out.index_ref, alarm, out.attack_active, out.diverged,
        out.position - out.desired, metric_groups,
    )
    return system, m, out


def sim_step(cfg: Config, params: Params, state: SimState, noise: NoiseSample,
             metric_groups: Optional[tuple] = None):
    """One step of the whole scenario (system, twin, metrics) given this step's noise.

    Composes :func:`twin_step` (when ``cfg.reference_twin``) and :func:`attacked_step` (the metric
    groups ``metric_groups``; None = every group).

    Returns:
        ``(new_state, StepOut)`` of the attacked system (``index_ref`` = the twin's index).
    """
    k = state.step
    if cfg.reference_twin:
        assert state.twin is not None  # init_sim builds it whenever cfg.reference_twin
        twin, index_ref = twin_step(cfg, params, state.twin, k, noise)
    else:
        twin, index_ref = None, jnp.ones((), params.x0.dtype)
    system, m, out = attacked_step(cfg, params, state.system, state.metrics, k, noise, index_ref, metric_groups)
    return SimState(system, twin, m, k + 1), out


def run_scan(cfg: Config, params: Params, state: SimState, noise_fn, n_steps: int, record_every: int,
             metric_groups: Optional[tuple] = None):
    """Scan ``sim_step`` for ``n_steps`` steps, recording every ``record_every`` (0 = never).

    Args:
        noise_fn: ``k -> NoiseSample``.
        metric_groups: the metric groups ``state`` carries (None = every group).

    Returns:
        ``(final_state, StepOut stacked over records or None)``.
    """

    def body(st, _):
        new, out = sim_step(cfg, params, st, noise_fn(st.step), metric_groups)
        return new, out

    def body_quiet(st, _):
        new, _ = sim_step(cfg, params, st, noise_fn(st.step), metric_groups)
        return new, None

    if record_every <= 0:
        final, _ = lax.scan(body_quiet, state, None, length=n_steps)
        return final, None
    n_rec, rest = divmod(n_steps, record_every)

    def block(st, _):
        st, out = body(st, None)
        if record_every > 1:
            st, _ = lax.scan(body_quiet, st, None, length=record_every - 1)
        return st, out

    state, outs = lax.scan(block, state, None, length=n_rec)
    if rest:
        state, _ = lax.scan(body_quiet, state, None, length=rest)
    return state, outs


def simulate_one(cfg: Config, params: Params, key, record_every: Optional[int] = None,
                 metric_groups: Optional[tuple] = None) -> SimResult:
    """Run one scenario under one noise key (pure; jit/vmap/grad it from outside).

    Args:
        cfg: static structure.
        params: dynamic numbers.
        key: PRNG key; noise at step k is ``standard_normal(jr.fold_in(key, k), ...)``.
        record_every: override ``cfg.record_every``.
        metric_groups: the metric groups to compute (:func:`jaxtvfc.metrics.selection`; None =
            every group); the Summary fields of the others hold :data:`jaxtvfc.metrics.BLANK`.

    Returns:
        :class:`SimResult`.
    """
    every = cfg.record_every if record_every is None else record_every
    dtype = params.x0.dtype
    state = init_sim(cfg, params, metric_groups)
    final, outs = run_scan(
        cfg, params, state, lambda k: draw_noise(cfg, key, k, dtype), cfg.n_steps, every, metric_groups
    )
    return SimResult(metrics.finalize(cfg, params, final.metrics, cfg.n_steps, metric_groups), outs)


_simulate_jit = jax.jit(simulate_one, static_argnames=("cfg", "record_every", "metric_groups"))


def simulate(scenario, key=None, *, seed: int = 0, params: Optional[Params] = None,
             record_every: Optional[int] = None, metric_groups: Optional[Sequence[str]] = None) -> SimResult:
    """Public entry point: run a :class:`~jaxtvfc.scenario.Scenario` (jit-compiled, cached per Config).

    Args:
        scenario: a ``Scenario`` (or ``(Config, Params)`` pair).
        key: PRNG key (default ``jr.key(seed)``).
        seed: used when ``key`` is None.
        params: override the scenario's Params (same Config, no recompilation).
        record_every: override the Config's trajectory decimation (0 = summary only).
        metric_groups: the metric groups to compute (names of :data:`jaxtvfc.metrics.GROUPS`;
            None = every group); the Summary fields of the others hold :data:`jaxtvfc.metrics.BLANK`.

    Returns:
        :class:`SimResult` with device arrays.

    Raises:
        jaxtvfc.metrics.MetricGroupError: an unknown metric group.
    """
    cfg, p = scenario[0], scenario[1]
    p = p if params is None else params
    validate(cfg, p)
    if key is None:
        key = jr.key(seed)
    return _simulate_jit(cfg, p, key, record_every=record_every, metric_groups=metrics.selection(metric_groups))


def trajectory_to_numpy(traj: StepOut) -> dict:
    """Host copy of a recorded trajectory as a dict of NumPy arrays."""
    return {k: np.asarray(v) for k, v in traj._asdict().items()}
