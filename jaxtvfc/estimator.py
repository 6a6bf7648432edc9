r"""Extended information filter (EIF) of the cooperative localization (Sec. IV-A).

Per agent, position-only state with motion model ``eq:motion_model``
:math:`x(k) = x(k-1) + [\dot x + \nu]\Delta t`, hence (``eq:state_estimate``, ``eq:P_predict``,
:math:`F = I`, :math:`G = \Delta t I`)

.. math:: \hat x(k|k-1) = \hat x(k-1|k-1) + \dot x\,\Delta t,\qquad
          P(k|k-1) = P(k-1|k-1) + \Delta t^2 Q.

Updates (``eq:Phi_update``, ``eq:infovec_update``, ``eq:state_est_update``): GPS has
:math:`H = I` (``eq:update_gps``); a relative measurement :math:`s_{ij} = x_j - x_i + \omega`
(``eq:update_r``) has :math:`H = -I` and prediction :math:`\hat s = h^d_j - \hat x(k|k-1)`, so it
acts as a direct measurement :math:`h^d_j - s_{ij}` of :math:`x_i`. Both are linear, so updating
with each neighbour in turn (``alg:1``'s loop) equals the batch update
:math:`\Phi \mathrel{+}= n_i R_{rel}^{-1}`, :math:`\varphi \mathrel{+}= R_{rel}^{-1}\sum_j(h^d_j - s_{ij})`.

Numerics: the state carries :math:`\hat x` and the information matrix :math:`\Phi` (not
:math:`\varphi = \Phi\hat x`, whose digits vanish when :math:`\Phi \sim 10^7` and :math:`x` is large,
NOTES item 16); ``eq:state_est_update`` is evaluated in the algebraically identical innovation form
:math:`\hat x^+ = \hat x^- + \Phi^{+,-1} H^T R^{-1}(s - \hat s)`. Inverses are closed-form 2x2/3x3
(:mod:`jaxtvfc._linalg`). With ``Config.isotropic_filter`` every covariance is a multiple of the
identity and :math:`\Phi` is carried as one scalar per agent (exact, not an approximation).

The statistic that tests the GPS update (``eq:KLD``) and the accept/reject step of ``alg:1`` live
in :mod:`jaxtvfc.detector`; this module is the filter algebra only.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

import jaxtvfc._linalg as _linalg
from jaxtvfc._types import AgentScalar, AgentVector, Array, Float, InfoMatrix, Matrix, Scalar, ScalarLike
from jaxtvfc.config import Config, Params

__all__ = ["EIFState", "covariance", "eif_predict", "eif_update_gps", "eif_update_relative", "init_eif"]


class EIFState(NamedTuple):
    """Per-agent filter state.

    Attributes:
        position: estimates :math:`\\hat x_i(k|k)` ``(N, n)``.
        info_matrix: :math:`\\Phi_i(k|k)`: ``(N, n, n)``, or ``(N,)`` (the scalar multiple of the
            identity) on the isotropic path.
        velocity_prev: the velocity reading of the previous step ``(N, n)`` (``alg:1`` input).
    """

    position: AgentVector
    info_matrix: InfoMatrix
    velocity_prev: AgentVector


def _iso(m: Matrix) -> Scalar:
    return m[0, 0]


def init_eif(cfg: Config, params: Params, velocity0: AgentVector | None = None) -> EIFState:
    """Initial filter state from ``xhat0`` and ``P0`` (velocity reading defaults to ``v0``).

    ``xhat0`` is the prior *at t = 0*; since every step starts with a prediction, the carried
    estimate is placed one filter step earlier (``xhat0 - dt v0``) so the first prediction lands on
    ``xhat0``.
    """
    N = cfg.n_agents
    v = params.v0 if velocity0 is None else velocity0
    dt = cfg.dt * cfg.command_every
    if cfg.isotropic_filter:
        info = jnp.full((N,), 1.0 / _iso(params.P0), params.P0.dtype)
    else:
        info = jnp.broadcast_to(_linalg.spd_inv(params.P0), (N, cfg.dim, cfg.dim))
    return EIFState(params.xhat0 - dt * v, info, v)


def covariance(cfg: Config, info_matrix: InfoMatrix) -> Float[Array, "n_agents dim dim"]:
    """Full covariance matrices ``(N, n, n)`` from either information representation."""
    if cfg.isotropic_filter:
        return jnp.eye(cfg.dim, dtype=info_matrix.dtype)[None] / info_matrix[:, None, None]
    return _linalg.spd_inv(info_matrix)


def eif_predict(
    cfg: Config, params: Params, position: AgentVector, info_matrix: InfoMatrix, velocity: AgentVector, dt: ScalarLike
) -> tuple[AgentVector, InfoMatrix]:
    r"""``eq:state_estimate`` and ``eq:P_predict``.

    Returns:
        ``(position_pred, info_pred)``.
    """
    pos = position + velocity * dt
    if cfg.isotropic_filter:
        p = 1.0 / info_matrix + dt * dt * _iso(params.Q)
        return pos, 1.0 / p
    P = _linalg.spd_inv(info_matrix) + dt * dt * params.Q[None]
    return pos, _linalg.spd_inv(P)


def eif_update_gps(
    cfg: Config, params: Params, position_pred: AgentVector, info_pred: InfoMatrix, gps: AgentVector
) -> tuple[AgentVector, InfoMatrix]:
    r"""GPS update, :math:`H = I` (``eq:Phi_update``, ``eq:infovec_update``, ``eq:state_est_update``).

    Returns:
        ``(position_post, info_post)``.
    """
    innov = gps - position_pred
    if cfg.isotropic_filter:
        r_inv = 1.0 / _iso(params.R_gps)
        info = info_pred + r_inv
        return position_pred + (r_inv / info)[:, None] * innov, info
    R_inv = _linalg.spd_inv(params.R_gps)
    info = info_pred + R_inv[None]
    gain = jnp.einsum("iab,bc->iac", _linalg.spd_inv(info), R_inv)
    return position_pred + _linalg.matvec(gain, innov), info


def eif_update_relative(
    cfg: Config,
    params: Params,
    position_pred: AgentVector,
    info_pred: InfoMatrix,
    pseudo_sum: AgentVector,
    n_neighbours: AgentScalar,
) -> tuple[AgentVector, InfoMatrix]:
    r"""Sequential ``eq:update_r`` updates over all neighbours, in their exact batch form.

    Args:
        pseudo_sum: :math:`\sum_{j\in\mathcal N_i}(h^d_j - s_{ij})` ``(N, n)``.
        n_neighbours: :math:`n_i` ``(N,)``.

    Returns:
        ``(position_post, info_post)``.
    """
    innov = pseudo_sum - n_neighbours[:, None] * position_pred
    if cfg.isotropic_filter:
        r_inv = 1.0 / _iso(params.R_rel)
        info = info_pred + n_neighbours * r_inv
        return position_pred + (r_inv / info)[:, None] * innov, info
    R_inv = _linalg.spd_inv(params.R_rel)
    info = info_pred + n_neighbours[:, None, None] * R_inv[None]
    gain = jnp.einsum("iab,bc->iac", _linalg.spd_inv(info), R_inv)
    return position_pred + _linalg.matvec(gain, innov), info

