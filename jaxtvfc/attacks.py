r"""Deception attacks on GPS (``eq:deception_attack`` and Sec. III), as one general formula.

Inside agent i's window :math:`[t_s, t_e)` its GPS reads

.. math:: \hat x_i = \delta_i x_i + \Delta_i + r_i (t - t_s) - c_{ai}\,\xi_i ,

outside it reads :math:`x_i`. Every kind is a setting of the numbers, so the kind is *data*:

=========== ======================================================
additive    :math:`\delta = 1`, :math:`\Delta \ne 0`
hybrid      :math:`\delta \ne 1`, :math:`\Delta` (Fig. 3b: 2, [-2, -2])
unstable    :math:`\delta = 1, \Delta = 0, c_a > 0` (:math:`x - c_a\xi`)
u_hybrid    hybrid plus :math:`c_a` (Figs. 9-12 caption, NOTES item 7)
ramp        :math:`r \ne 0`: GPS drag-off from :math:`t_s` (plus an optional :math:`\Delta`)
custom      the general formula, any numbers
=========== ======================================================

In a scenario file the kind is checked against its numbers (:func:`check_kind`): a kind whose
numbers are left neutral is refused rather than silently being no attack.

With :math:`\xi_i = \dot{\tilde x}_i + \kappa_{gi}\tilde x_i + \kappa_f e_i` (``eq:cls:xi``), the
unstable kind makes :math:`\dot\xi_i = \sigma(\kappa_{gi} c_{ai} - 1)\xi_i`: divergence for
:math:`\kappa_g c_a > 1` (NOTES item 1). The formula is differentiable in
:math:`\delta, \Delta, r, c_a`; the window edges enter as a hard indicator.
"""

from __future__ import annotations

import jax.numpy as jnp

import numpy as np

from jaxtvfc._types import AgentScalar, AgentVector, ScalarLike
from jaxtvfc.errors import ScenarioError
from jaxtvfc.params import DECLS, Params

__all__ = ["KINDS", "ATTACK_FIELDS", "ATTACK_NUMBERS", "attack_active", "deceive", "attack_free", "check_kind"]

# Each kind names the formula's numbers it needs away from neutral; ``custom`` is the general
# formula. Keys are the scenario file's names. Other numbers may be added to any kind (the numbers
# always win: ``additive`` with a ``c_a`` is a U-additive attack).
_NEEDS = {
    "delta": ("!= 1", lambda v: bool(np.any(np.asarray(v) != 1.0))),
    "bias": ("!= 0", lambda v: bool(np.any(np.asarray(v) != 0.0))),
    "rate": ("!= 0", lambda v: bool(np.any(np.asarray(v) != 0.0))),
    "c_a": ("> 0", lambda v: bool(np.any(np.asarray(v) > 0.0))),
}
KINDS: dict[str, tuple[str, ...]] = {
    "additive": ("bias",),
    "hybrid": ("delta",),
    "unstable": ("c_a",),
    "u_hybrid": ("delta", "c_a"),
    "ramp": ("rate",),
    "custom": (),
}
"""Attack kind -> the numbers it needs away from their neutral values."""

ATTACK_NUMBERS = {"delta": "attack_scale", "bias": "attack_bias", "rate": "attack_rate", "c_a": "attack_ca"}
"""Scenario-file name of each number of the formula -> its Params field."""


def check_kind(kind: str, numbers: dict, field: str = "attack") -> None:
    """Check that an attack table's numbers make its ``kind`` (host side).

    A kind names the numbers it needs: ``additive`` a bias != 0, ``hybrid`` delta != 1,
    ``unstable`` c_a > 0, ``u_hybrid`` (hybrid plus unstable) delta != 1 and c_a > 0, ``ramp``
    rate != 0. Leaving them neutral would silently be no attack, so it is refused. ``custom`` is
    the general formula and needs at least one non-neutral number.

    Args:
        kind: the kind name.
        numbers: the numbers given in the table (scenario-file names: delta, bias, rate, c_a).
        field: the table's name in messages (``attack[0]``).

    Raises:
        ScenarioError: naming ``<field>.kind`` or the missing number.
    """
    if kind not in KINDS:
        raise ScenarioError(f"{field}.kind", f"unknown kind {kind!r}; allowed: {', '.join(KINDS)}")
    for name in KINDS[kind]:
        rule, ok = _NEEDS[name]
        if name not in numbers or not ok(numbers[name]):
            got = "not given" if name not in numbers else f"got {np.asarray(numbers[name]).tolist()}"
            raise ScenarioError(
                f"{field}.{name}",
                f"kind {kind!r} needs {name} {rule} ({got}; neutral values would mean no attack; "
                "kind = 'custom' is the general formula)",
            )
    if kind == "custom" and not any(_NEEDS[n][1](v) for n, v in numbers.items()):
        raise ScenarioError(
            f"{field}.kind",
            "every number is neutral, so this is no attack: give delta != 1, bias != 0, rate != 0 or c_a > 0 "
            f"(kinds: {', '.join(KINDS)})",
        )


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


_NEUTRAL = {name: d.attack_neutral for name, d in DECLS.items() if d.attack_neutral is not None}
ATTACK_FIELDS = tuple(_NEUTRAL)
"""The Params fields that describe the attack (and nothing else), from their declarations."""


def attack_free(params: Params) -> Params:
    """The same scenario with no attack: every attack field replaced by a neutral constant.

    The result does not depend on the attack numbers at all (not even through a product with 0),
    so the attack-free twin of a batch of variants that differ only in attack numbers is one
    shared computation in the batched kernel. Its GPS reading is the true position exactly
    (``x + 0 (x - x) = x``).
    """
    return params._replace(**{f: jnp.full_like(getattr(params, f), v) for f, v in _NEUTRAL.items()})
