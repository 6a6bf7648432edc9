r"""Sensing: what one robot network reads at step k (step 1 of the closed loop).

Per agent, from the true state (``latency_steps`` steps old when ``Config.latency_steps > 0``,
through a FIFO buffer of past states):

* GPS :math:`s^{GPS}_i` — deceived by :func:`jaxtvfc.attacks.deceive` inside the agent's attack
  window, with the attacker's :math:`\xi` of ``eq:cls:xi`` formed from the state it spoofs and the
  desired motion at the measurement time;
* velocity :math:`\dot x_i`;
* relative displacement :math:`s_{ij} = x_j - x_i` and relative velocity to each neighbour slot
  (padding slots and absent edges read 0);

GPS and velocity plus ``std * standard normal`` with the ``noise_*`` stds of Params and the draws
of a :class:`~jaxtvfc.noise.NoiseSample` (channel layout: :mod:`jaxtvfc.noise`). The relative
readings are used only through fixed-weight neighbour sums, so their noise is carried as the
noise of those sums (:func:`relative_noise`, exact in distribution): the per-slot ``rel``,
``relvel`` readings are noise-free and the three sums' noise rides beside them. The readings are
refreshed every ``sense_every`` steps and held in between (sample-and-hold).

Interface (STYLE C9): :func:`init_sensors` ``(cfg, params) -> SensorState`` and
:func:`sensors_step` ``(cfg, params, state, position, velocity, kappa_g, k, desired_sensed, noise)
-> (SensorState, attack_active)``; the held readings are ``state.readings``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple, Optional

import jax.numpy as jnp
import jax.tree_util as jtu

import jaxtvfc.attacks as attacks
import jaxtvfc.controller as controller
import jaxtvfc.detector as detector
import jaxtvfc.estimator as estimator
import jaxtvfc.graph as graph
import jaxtvfc.kinds as kinds
from jaxtvfc._linalg import small_sum
from jaxtvfc._types import AgentScalar, AgentVector, Array, EdgeVector, Float, Int
from jaxtvfc.config import Config, Params
from jaxtvfc.noise import NoiseSample

__all__ = ["Readings", "SensorState", "init_sensors", "relative_noise", "sensors_step"]


class Readings(NamedTuple):
    r"""Sensor readings of one step (held between sensor refreshes).

    Attributes:
        gps, vel: noisy GPS and velocity readings.
        rel, relvel: relative displacement and velocity per neighbour slot, noise-free.
        rel_sum_noise: noise of :math:`\sum_j m_{ij} s_{ij}` (present neighbours), the sum
            cooperative localization reads (``eq:CL``).
        rel_wsum_noise, relvel_wsum_noise: noise of :math:`\sum_j w_{ij} s_{ij}` and of
            :math:`\sum_j w_{ij} \dot s_{ij}`, the sums the control law reads
            (``eq:control:input``).
    """

    gps: AgentVector
    vel: AgentVector
    rel: EdgeVector
    relvel: EdgeVector
    rel_sum_noise: AgentVector
    rel_wsum_noise: AgentVector
    relvel_wsum_noise: AgentVector


class SensorState(NamedTuple):
    """What the sensors carry from step to step.

    Attributes:
        readings: the held readings.
        hist_position, hist_velocity: latency buffers ``(L, N, n)`` of the true state (oldest first).
        attack: the attacker's state (random-walk and stealthy biases, replay buffer).
    """

    readings: Readings
    hist_position: Float[Array, "lag n_agents dim"]
    hist_velocity: Float[Array, "lag n_agents dim"]
    attack: attacks.AttackState


def init_sensors(cfg: Config, params: Params) -> SensorState:
    """Sensors at :math:`t = 0`: noise-free readings of ``x0, v0``; the buffer filled with them."""
    N, n = cfg.n_agents, cfg.dim
    x0, v0 = params.x0, params.v0
    lag = cfg.latency_steps
    w = params.edge_weights  # absent edges read 0, like padding
    zeros = jnp.zeros_like(x0)
    return SensorState(
        readings=Readings(
            gps=x0, vel=v0, rel=graph.displacement(cfg, x0, w), relvel=graph.displacement(cfg, v0, w),
            rel_sum_noise=zeros, rel_wsum_noise=zeros, relvel_wsum_noise=zeros,
        ),
        hist_position=jnp.broadcast_to(x0, (lag, N, n)),
        hist_velocity=jnp.broadcast_to(v0, (lag, N, n)),
        attack=attacks.init_attack(cfg, params),
    )


def relative_noise(cfg: Config, params: Params, noise: NoiseSample) -> tuple[AgentVector, AgentVector, AgentVector]:
    r"""The noise of the three neighbour sums of relative readings the closed loop reads.

    With one independent :math:`\mathcal N(0, \sigma^2)` error per present slot (per axis,
    :math:`\sigma` = ``noise_rel`` or ``noise_relvel``), presence mask :math:`m_{ij}` and edge
    weights :math:`w_{ij}` (0 where absent), the sums :math:`S_i = \sum_j m_{ij}\epsilon_{ij}`
    (``eq:CL``) and :math:`W_i = \sum_j w_{ij}\epsilon_{ij}` (``eq:control:input``) are jointly
    Gaussian with covariance :math:`\sigma^2 egin{pmatrix} n_i & s_i \ s_i & q_i\end{pmatrix}`,
    :math:`n_i = \sum_j m_{ij}`, :math:`s_i = \sum_j w_{ij}`, :math:`q_i = \sum_j w_{ij}^2`; its
    Cholesky factor gives them from two standard normals ``rel`` (u) and ``relres`` (v):

    .. math::
        S_i = \sigma\sqrt{n_i}\,u_i,\qquad
        W_i = \sigma\Big(rac{s_i}{\sqrt{n_i}}\,u_i + r_i\,v_i\Big),\qquad
        r_i^2 = q_i - rac{s_i^2}{n_i} = \sum_j m_{ij} d_{ij}^2 - rac{(\sum_j m_{ij} d_{ij})^2}{n_i},

    with :math:`d_{ij} = w_{ij} - \max_j w_{ij}` (so that :math:`r_i` is exactly 0 when an
    agent's present weights are equal, and ``relres`` need not be drawn). The relative-velocity
    sum :math:`\sum_j w_{ij}\dot\epsilon_{ij}` is :math:`\sigma_v\sqrt{q_i}` times ``relvel``.
    Exact in distribution because the weights do not change in time and nothing else reads the
    per-slot errors (sample-and-hold and the command period hold the sums, as they would hold
    the readings); an isolated agent (:math:`n_i = 0`) gets 0.

    Returns:
        ``(S, W, V)`` ``(N, n)`` each: the noise of the presence sum and the weighted sum of the
        relative displacements, and of the weighted sum of the relative velocities.
    """
    w = graph.neighbour_weights(cfg, params.edge_weights)  # (N, D), 0 on padding and absent edges
    m = graph.present(cfg, params.edge_weights)
    mf = m.astype(w.dtype)
    n_i = small_sum(mf, 1)
    s_i = small_sum(w, 1)
    q_i = small_sum(w * w, 1)
    top = jnp.max(jnp.where(m, w, -jnp.inf), axis=1, keepdims=True)
    d = jnp.where(m, w - jnp.where(jnp.isfinite(top), top, 0.0), 0.0)
    some = n_i > 0
    n_safe = jnp.where(some, n_i, 1.0)
    r2 = small_sum(d * d, 1) - small_sum(d, 1) ** 2 / n_safe
    r = _safe_sqrt(jnp.maximum(r2, 0.0))
    root_n = jnp.sqrt(n_safe)
    sig, sig_v = params.noise_rel[None], params.noise_relvel[None]
    S = jnp.where(some, root_n, 0.0)[:, None] * sig * noise.rel
    W = sig * (jnp.where(some, s_i / root_n, 0.0)[:, None] * noise.rel + r[:, None] * noise.relres)
    V = _safe_sqrt(q_i)[:, None] * sig_v * noise.relvel
    return S, W, V


def _safe_sqrt(x):
    """``sqrt`` with a zero gradient at 0 (double ``where``, STYLE C15)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def sensors_step(
    cfg: Config,
    params: Params,
    state: SensorState,
    position: AgentVector,
    velocity: AgentVector,
    kappa_g: AgentScalar,
    k: Int[Array, ""],
    desired_sensed,
    noise: NoiseSample,
    filter_view: Optional[tuple] = None,
) -> tuple[SensorState, AgentScalar]:
    r"""Read the sensors at step k (time :math:`t_k = k\,\Delta t`).

    Args:
        state: sensors at step k-1.
        position, velocity: true state at :math:`t_k` ``(N, n)``.
        kappa_g: the system's current global gains ``(N,)`` (the attacker's :math:`\xi` uses
            ``attack_xi_nominal`` of the nominal and ``1 - attack_xi_nominal`` of these).
        k: step index.
        desired_sensed: ``(h, h_dot, ...)``, the desired motion at the measurement time
            (``latency_steps`` earlier).
        noise: this step's standard normals.
        filter_view: ``(eif_state, detector_state, filter_dt)`` at k-1: what the stealthy-drift
            attacker knows of the filter (needed with ``Config.attack_stealth``; its prediction is
            exact for ``sense_every = command_every = 1``).

    Returns:
        ``(new_state, attack_active)``: the (possibly held) readings in ``new_state.readings``;
        the attack indicator per agent at :math:`t_k` ``(N,)``.
    """
    dtype = position.dtype
    t = k.astype(dtype) * jnp.asarray(cfg.dt, dtype)
    w = params.edge_weights

    # True state, possibly delayed.
    if cfg.latency_steps > 0:
        x_s, v_s = state.hist_position[0], state.hist_velocity[0]
        hist_x = jnp.concatenate([state.hist_position[1:], position[None]], axis=0)
        hist_v = jnp.concatenate([state.hist_velocity[1:], velocity[None]], axis=0)
    else:
        x_s, v_s = position, velocity
        hist_x, hist_v = state.hist_position, state.hist_velocity

    # Deceived GPS.
    kappa_att = params.attack_xi_nominal * params.kappa_g + (1.0 - params.attack_xi_nominal) * kappa_g
    xi_att = controller.formation_xi(
        cfg, params, x_s - desired_sensed[0], v_s - desired_sensed[1], kappa_att
    )
    active = attacks.attack_active(params, t)
    gps_clean, atk = _attack_reading(cfg, params, state.attack, k, t, x_s, v_s, xi_att, active, noise, filter_view)

    # Noise, then sample-and-hold.
    rel_sum, rel_wsum, relvel_wsum = relative_noise(cfg, params, noise)
    fresh = Readings(
        gps=gps_clean + params.noise_gps[None] * noise.gps,
        vel=v_s + params.noise_vel[None] * noise.vel,
        rel=graph.displacement(cfg, x_s, w),  # absent edges read 0, like padding
        relvel=graph.displacement(cfg, v_s, w),
        rel_sum_noise=rel_sum,
        rel_wsum_noise=rel_wsum,
        relvel_wsum_noise=relvel_wsum,
    )
    if cfg.sense_every > 1:
        tick = (k % cfg.sense_every) == 0
        readings = jtu.tree_map(lambda a, b: jnp.where(tick, a, b), fresh, state.readings)
    else:
        readings = fresh
    return SensorState(readings, hist_x, hist_v, atk), active


def _attack_reading(cfg: Config, params: Params, atk, k, t, x_s, v_s, xi_att, active, noise: NoiseSample,
                    filter_view: Optional[tuple]):
    """The noise-free GPS reading of every agent: the attack kinds' ``"source"`` stages, the
    deception formula (:func:`jaxtvfc.attacks.deceive`), then their ``"reading"`` stages, each
    kind's record from :data:`jaxtvfc.kinds.ATTACKS` (only those the Config compiles in).

    Returns:
        ``(gps_clean, new_attack_state)``.
    """
    filter_prior: Optional[Callable] = None
    budget_fn: Optional[Callable] = None
    if filter_view is not None:
        eif, det_state, dt_f = filter_view

        def _prior():
            b = params.velocity_blend
            v_used = b * (v_s + params.noise_vel[None] * noise.vel) + (1.0 - b) * eif.velocity_prev
            return estimator.eif_predict(cfg, params, eif.position, eif.info_matrix, v_used, dt_f)

        def _budget(prior):
            return detector.stealth_budget(cfg, params, det_state, prior)

        filter_prior, budget_fn = _prior, _budget

    p = kinds.numbers(cfg, params)

    def run(kind, reading):
        nonlocal atk
        inp = kinds.AttackInput(k, t, x_s, v_s, xi_att, active, reading, noise, filter_prior, budget_fn)
        if kind.plugin is None:
            new, out = kind.step(cfg, p, getattr(atk, kind.slot), inp)
            atk = atk._replace(**{kind.slot: new})
        else:
            new, out = kind.step(cfg, p, atk.ext[kind.name], inp)
            atk = atk._replace(ext={**atk.ext, kind.name: new})
        return out

    source = None
    for kind in kinds.attack_stages(cfg, "source"):
        source = run(kind, source)
    gps_clean = attacks.deceive(params, t, x_s, xi_att, active, source)
    for kind in kinds.attack_stages(cfg, "reading"):
        gps_clean = run(kind, gps_clean)
    return gps_clean, atk
