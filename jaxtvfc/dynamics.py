r"""Double-integrator agents (``eq:dyn:rob``: :math:`\ddot x_i = u_i`) and the actuator model.

The plant is integrated with the exact zero-order hold of a constant acceleration over one step,
:math:`x^+ = x + v\,\Delta t + a\,\Delta t^2/2`, :math:`v^+ = v + a\,\Delta t`. The optional realism
layer (off by default) adds norm saturation :math:`|u_i| \le u_{\max}` and a first-order lag
:math:`\tau \dot a = u - a` (integrated exactly over the step) standing in for a quadrotor's inner
position loop.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxtvfc._linalg import safe_norm
from jaxtvfc._types import AgentVector, ScalarLike

__all__ = ["actuator_step", "saturate", "zoh_step"]


def zoh_step(x: AgentVector, v: AgentVector, a: AgentVector, dt: ScalarLike):
    r"""Exact ZOH step of :math:`\ddot x = a` with ``a`` constant over ``dt``.

    Returns:
        ``(x_next, v_next)``.
    """
    return x + v * dt + 0.5 * a * dt * dt, v + a * dt


def saturate(u: AgentVector, u_max: ScalarLike) -> AgentVector:
    r"""Scale each :math:`u_i` down to norm at most ``u_max`` (inf = identity)."""
    # norm / u_max is 0 (not NaN) for u_max = inf, so no inf reaches a gradient.
    ratio = safe_norm(u) / u_max
    return u / jnp.maximum(ratio, 1.0)[:, None]


def actuator_step(a: AgentVector, u: AgentVector, tau: ScalarLike, dt: ScalarLike) -> AgentVector:
    r"""First-order lag :math:`\tau \dot a = u - a` over one step (``tau = 0``: ``a = u``)."""
    decay = jnp.where(tau > 0, jnp.exp(-dt / jnp.where(tau > 0, tau, 1.0)), 0.0)
    return u + decay * (a - u)
