r"""Deception attacks on GPS (``eq:deception_attack`` and Sec. III), as one general formula.

Inside agent i's window :math:`[t_s, t_e)` its GPS reads

.. math:: \hat x_i = \delta_i x_i + \Delta_i + r_i (t - t_s) - c_{ai}\,\xi_i ,

outside it reads :math:`x_i`. Every kind is a setting of the numbers, so the kind is *data*:

=========== ======================================================
additive    :math:`\delta = 1`, :math:`\Delta \ne 0`
hybrid      :math:`\delta \ne 1`, :math:`\Delta` (Fig. 3b: 2, [-2, -2])
unstable    :math:`\delta = 1, \Delta = 0, c_a > 0` (:math:`x - c_a\xi`)
U-hybrid    hybrid plus :math:`c_a` (Figs. 9-12 caption, NOTES item 7)
ramp        :math:`r \ne 0`: GPS drag-off from :math:`t_s`
=========== ======================================================

With :math:`\xi_i = \dot{\tilde x}_i + \kappa_{gi}\tilde x_i + \kappa_f e_i` (``eq:cls:xi``), the
unstable kind makes :math:`\dot\xi_i = \sigma(\kappa_{gi} c_{ai} - 1)\xi_i`: divergence for
:math:`\kappa_g c_a > 1` (NOTES item 1). The formula is differentiable in
:math:`\delta, \Delta, r, c_a`; the window edges enter as a hard indicator.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxtvfc._types import AgentScalar, AgentVector, ScalarLike
from jaxtvfc.config import Params

KINDS = ("additive", "hybrid", "unstable", "u_hybrid", "ramp")


def attack_active(params: Params, t: ScalarLike) -> AgentScalar:
    """1.0 where agent i's GPS is under attack at time ``t`` (window ``[t_start, t_end)``)."""
    inside = (t >= params.attack_t_start) & (t < params.attack_t_end)
    return params.attack_on * inside.astype(params.attack_on.dtype)


def deceive(params: Params, t: ScalarLike, x: AgentVector, xi: AgentVector, active: AgentScalar) -> AgentVector:
    r"""The (noise-free) GPS position each agent receives: the attack formula where active.

    Args:
        params: scenario numbers (``attack_*``).
        t: time [s].
        x: true positions ``(N, n)``.
        xi: the attacker's :math:`\xi_i` ``(N, n)``.
        active: attack indicator ``(N,)`` from :func:`attack_active`.

    Returns:
        GPS positions ``(N, n)``.
    """
    elapsed = t - params.attack_t_start
    spoof = (
        params.attack_scale[:, None] * x
        + params.attack_bias
        + params.attack_rate * elapsed[:, None]
        - params.attack_ca[:, None] * xi
    )
    return x + active[:, None] * (spoof - x)


_NEUTRAL = dict(
    attack_on=0.0, attack_t_start=0.0, attack_t_end=0.0, attack_scale=1.0, attack_bias=0.0,
    attack_rate=0.0, attack_ca=0.0, attack_xi_nominal=1.0,
)
ATTACK_FIELDS = tuple(_NEUTRAL)
"""The Params fields that describe the attack (and nothing else)."""


def attack_free(params: Params) -> Params:
    """The same scenario with no attack: every attack field replaced by a neutral constant.

    The result does not depend on the attack numbers at all (not even through a product with 0),
    so the attack-free twin of a batch of variants that differ only in attack numbers is one
    shared computation in the batched kernel. Its GPS reading is the true position exactly
    (``x + 0 (x - x) = x``).
    """
    return params._replace(**{f: jnp.full_like(getattr(params, f), v) for f, v in _NEUTRAL.items()})


def attack_settings(kind: str, n_dim: int, *, delta=None, bias=None, rate=None, c_a=None) -> dict:
    """Map an attack *kind* name to the general formula's numbers (host-side helper).

    Unspecified numbers take the kind's neutral values; a kind name only picks defaults, the
    numbers always win, so e.g. ``additive`` with ``c_a`` given is a U-additive attack.

    Raises:
        ScenarioError: unknown kind.
    """
    from jaxtvfc.errors import ScenarioError

    if kind not in KINDS:
        raise ScenarioError("attack.kind", f"unknown kind {kind!r}; allowed: {', '.join(KINDS)}")
    out = dict(
        attack_scale=1.0 if delta is None else float(delta),
        attack_bias=[0.0] * n_dim if bias is None else list(bias),
        attack_rate=[0.0] * n_dim if rate is None else list(rate),
        attack_ca=0.0 if c_a is None else float(c_a),
    )
    return out
