r"""Time-varying formation-tracking controller (``eq:control:input``) and CL-based gain tuning.

.. math::
    u_i = \ddot h_i - \sigma(\dot x_i - \dot h_i) - \kappa_{gi} f^g_i - \kappa_f f^l_i,\qquad
    f^l_i = \sum_{j\in\mathcal N_i} w_{ij}(\dot r_{ji} - \dot h_{ji})
          + \sigma\sum_{j\in\mathcal N_i} w_{ij}(r_{ji} - h_{ji}),\qquad
    f^g_i = (\dot x_i - \dot h_i) + \sigma(x^g_i - h_i),

with one :math:`\sigma_{fi}` per agent (``Params.sigma``, ``(N, n, n)``; a file may give one
matrix for all), :math:`r_{ji} = x_i - x_j` (measured relative displacement), :math:`h_{ji} = h_i - h_j`, and
:math:`x^g_i` whichever position the resilience mode feeds the global term (raw GPS or the
``alg:1`` estimate). With exact positions the closed loop obeys :math:`\dot\xi = -\sigma\xi` for
:math:`\xi_i = \dot{\tilde x}_i + \kappa_{gi}\tilde x_i + \kappa_f e_i`, :math:`e = (L\otimes I)\tilde x`
(``eq:cls:xi``, Theorem 1).

Gain tuning (``eq:CL:gain:regu``): :math:`\dot\kappa_{gi} = \gamma\tanh(\sigma_\beta(\beta_i -
\chi_\beta))` from ``t_tune`` on, explicit Euler with projection onto :math:`[0, \kappa_{g,\max}]`.
"""

from __future__ import annotations

from typing import Optional

import jax.numpy as jnp

import jaxtvfc._linalg as _linalg
import jaxtvfc.graph as graph
import jaxtvfc.kinds as kinds
from jaxtvfc._types import AgentMatrix, AgentScalar, AgentVector, Array, Bool, EdgeVector, ScalarLike
from jaxtvfc.config import Config, Params

__all__ = ["formation_xi", "control_input", "paper_law", "tune_gain", "reached"]


def _sigma_apply(sigma: AgentMatrix, x: AgentVector) -> AgentVector:
    r""":math:`\sigma_{fi} x_i` for every agent (one matrix per agent, ``eq:control:input``)."""
    return _linalg.agent_matvec(sigma, x)


def reached(t: ScalarLike, t_on: ScalarLike) -> Bool[Array, ""]:
    r"""``t >= t_on`` for a step time ``t = k dt``, exact on the step grid.

    ``k dt`` is rounded: for ``t_on`` a multiple of ``dt`` in exact arithmetic, ``fl(k dt)`` may fall
    one ulp short of ``fl(t_on)`` and the switch would come one step late. A tolerance of 64 ulps
    of ``t_on`` (far below any step) makes the switch land on step ``k = t_on / dt`` exactly
    (:func:`jaxtvfc._linalg.reached`, the rule the attack and metric windows share).
    """
    return _linalg.reached(t, t_on)


def formation_xi(
    cfg: Config, params: Params, x_tilde: AgentVector, v_tilde: AgentVector, kappa_g: AgentScalar
) -> AgentVector:
    r""":math:`\xi_i = \dot{\tilde x}_i + \kappa_{gi}\tilde x_i + \kappa_f e_i` (``eq:cls:xi``)."""
    e = graph.laplacian_apply(cfg, params.edge_weights, x_tilde)
    return v_tilde + kappa_g[:, None] * x_tilde + params.kappa_f * e


def control_input(
    cfg: Config,
    params: Params,
    kappa_g: AgentScalar,
    h: AgentVector,
    h_dot: AgentVector,
    h_ddot: AgentVector,
    velocity: AgentVector,
    global_position: AgentVector,
    rel_position: EdgeVector,
    rel_velocity: EdgeVector,
    rel_noise: Optional[tuple[AgentVector, AgentVector]] = None,
) -> AgentVector:
    r"""``eq:control:input`` for every agent.

    Args:
        cfg: static structure (graph).
        params: ``kappa_f``, ``sigma``, ``edge_weights``.
        kappa_g: current global gains ``(N,)``.
        h, h_dot, h_ddot: desired positions and derivatives ``(N, n)``.
        velocity: measured own velocities :math:`\dot x_i` ``(N, n)``.
        global_position: :math:`x^g_i` fed to the global term ``(N, n)``.
        rel_position: measured :math:`x_j - x_i` per neighbour slot ``(N, D, n)`` (0 on padding).
        rel_velocity: measured :math:`\dot x_j - \dot x_i` per slot ``(N, D, n)``.
        rel_noise: the measurement noise of :math:`\sum_j w_{ij} s_{ij}` and of
            :math:`\sum_j w_{ij} \dot s_{ij}` ``(N, n)`` each, added to the weighted sums (the
            per-slot readings are then noise-free: :func:`jaxtvfc.sensors.relative_noise`).

    Returns:
        Commanded accelerations ``(N, n)``.
    """
    w = graph.neighbour_weights(cfg, params.edge_weights)
    sigma = params.sigma
    # r_ji - h_ji = -(s_ij - (h_j - h_i)); likewise for the rates.
    dpos = rel_position - graph.displacement(cfg, h)
    dvel = rel_velocity - graph.displacement(cfg, h_dot)
    pos_sum, vel_sum = _linalg.slot_dot(w, dpos), _linalg.slot_dot(w, dvel)
    if rel_noise is not None:
        pos_sum, vel_sum = pos_sum + rel_noise[0], vel_sum + rel_noise[1]
    f_local = -vel_sum - _sigma_apply(sigma, pos_sum)
    v_err = velocity - h_dot
    f_global = v_err + _sigma_apply(sigma, global_position - h)
    inp = kinds.ControlInput(h, h_dot, h_ddot, velocity, global_position, kappa_g, f_global, f_local, v_err)
    return kinds.control_law(cfg).control(cfg, kinds.numbers(cfg, params), inp)


def paper_law(cfg: Config, params: Params, inp: kinds.ControlInput) -> AgentVector:
    r"""``eq:control:input``: :math:`u_i = \ddot h_i - \sigma(\dot x_i - \dot h_i) - \kappa_{gi} f^g_i
    - \kappa_f f^l_i` (the ``paper`` record of :data:`jaxtvfc.kinds.CONTROL_LAWS`)."""
    del cfg
    return inp.h_ddot - _sigma_apply(params.sigma, inp.v_err) - inp.kappa_g[:, None] * inp.f_global \
        - params.kappa_f * inp.f_local


kinds.CONTROL_LAWS["paper"] = kinds.ControlLaw(
    "paper", paper_law, ("sigma", "kappa_f"), "eq:control:input: global/local mixing with the gains kappa_g, kappa_f")


def tune_gain(params: Params, kappa_g: AgentScalar, beta: AgentScalar, t: ScalarLike, dt: ScalarLike,
              relax: bool = False) -> AgentScalar:
    r"""One projected Euler step of ``eq:CL:gain:regu`` (active from the step at ``t_tune``, exactly:
    :func:`reached`).

    With ``relax`` (``Config.relax``, gradient studies only) the projection is the smooth
    :math:`\kappa_{\max} - \mathrm{sp}_\tau(\kappa_{\max} - \mathrm{sp}_\tau(\kappa))`,
    :math:`\mathrm{sp}_\tau(x) = \tau\ln(1 + e^{x/\tau})`, :math:`\tau` = ``relax_tau_proj``.
    """
    rate = params.gamma * jnp.tanh(params.sigma_beta * (beta - params.chi_beta))
    on = reached(t, params.t_tune).astype(kappa_g.dtype)
    raw = kappa_g + on * dt * rate
    if relax:
        tau = params.relax_tau_proj
        sp = lambda x: tau * jnp.logaddexp(0.0, x / tau)  # noqa: E731
        return params.kappa_g_max - sp(params.kappa_g_max - sp(raw))
    return jnp.clip(raw, 0.0, params.kappa_g_max)
