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
random_walk :math:`q > 0`: plus a bias :math:`b_w = q\,W(t - t_s)` integrating white noise
replay      :math:`d > 0`: the formula applied to :math:`x_i(t - d)` instead of :math:`x_i(t)`
stealthy    :math:`s \in (0, 1)`: plus a bias :math:`b_s` grown as fast as the detector allows
custom      the general formula, any numbers
=========== ======================================================

The full formula (``stealthy`` is written ``stealthy_drift`` in files):

.. math:: \hat x_i = \delta_i x_i(t - d_i) + \Delta_i + r_i (t - t_s) - c_{ai}\xi_i + b_{w,i} + b_{s,i}.

* **random_walk**: :math:`b_w(t_k) = b_w(t_{k-1}) + q\sqrt{\Delta t}\,z_k` inside the window
  (0 before it), :math:`z_k` standard normals of the attack's own stream (the ``walk`` channel of
  :mod:`jaxtvfc.noise`, drawn only when ``Config.attack_walk``); :math:`E|b_w|^2 = n q^2 (t-t_s)`.
* **replay**: the GPS replays the agent's own true position :math:`d` seconds old
  (``round(d/dt)`` steps, from a ring buffer of ``Config.replay_buffer`` past positions in
  :class:`AttackState`; before t = 0 the buffer holds ``x0``).
* **stealthy_drift**: the attacker knows the filter (white box): at each step it predicts the
  filter's innovation :math:`\mu_0 = \hat x_i^{GPS,noise-free} - \hat x_i(k|k-1)` and takes the
  bias step that makes the innovation :math:`\sigma e` along the unit direction :math:`e`, with
  the detector's statistic of it equal to ``stealth`` x threshold
  (:func:`jaxtvfc.detector.stealth_budget` gives the quadratic form; :func:`stealth_step` solves
  it in closed form). Without noise the realized statistic equals the prediction exactly; the GPS
  noise it cannot know adds the rest.

**Kinds as a table.** Every kind is one record of :data:`jaxtvfc.kinds.ATTACKS`
(:class:`jaxtvfc.kinds.AttackKind`, registered at the end of this module): the numbers it needs
away from neutral and, for random walk, replay and stealthy drift, its machinery (``init``, a
``step`` of the GPS reading's ``"source"`` or ``"reading"`` stage, the Config flag that compiles
it in). The sensors run the enabled stages in registry order (:mod:`jaxtvfc.sensors`); a plug-in
attack (:mod:`jaxtvfc.extend`) is one more record. In a scenario file the kind is checked against
its numbers (:func:`check_kind`): a kind whose numbers are left neutral is refused rather than
silently being no attack.

With :math:`\xi_i = \dot{\tilde x}_i + \kappa_{gi}\tilde x_i + \kappa_f e_i` (``eq:cls:xi``), the
unstable kind makes :math:`\dot\xi_i = \sigma(\kappa_{gi} c_{ai} - 1)\xi_i`: divergence for
:math:`\kappa_g c_a > 1` (NOTES item 1). The formula is differentiable in
:math:`\delta, \Delta, r, c_a`; the window edges enter as a hard indicator.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple, Optional

import jax.numpy as jnp
import numpy as np

import jaxtvfc._linalg as _linalg
import jaxtvfc.kinds as kinds
from jaxtvfc._types import AgentScalar, AgentVector, Array, Float, Int, ScalarLike
from jaxtvfc.errors import ScenarioError
from jaxtvfc.params import DECLS, Params

__all__ = [
    "KINDS", "ATTACK_FIELDS", "ATTACK_NUMBERS", "AttackState", "attack_active", "deceive", "attack_free",
    "check_kind", "init_attack", "replay_step", "stealth_step", "walk_step",
]

# Each kind names the formula's numbers it needs away from neutral (its record's ``needs``);
# ``custom`` is the general formula. Keys are the scenario file's names. Other numbers may be added
# to any kind (the numbers always win: ``additive`` with a ``c_a`` is a U-additive attack).
_NEEDS = {
    "delta": ("!= 1", lambda v: bool(np.any(np.asarray(v) != 1.0))),
    "bias": ("!= 0", lambda v: bool(np.any(np.asarray(v) != 0.0))),
    "rate": ("!= 0", lambda v: bool(np.any(np.asarray(v) != 0.0))),
    "c_a": ("> 0", lambda v: bool(np.any(np.asarray(v) > 0.0))),
    "walk": ("> 0", lambda v: bool(np.any(np.asarray(v) > 0.0))),
    "delay": ("> 0", lambda v: bool(np.any(np.asarray(v) > 0.0))),
    "stealth": ("> 0", lambda v: bool(np.any(np.asarray(v) > 0.0))),
}

ATTACK_NUMBERS = {"delta": "attack_scale", "bias": "attack_bias", "rate": "attack_rate", "c_a": "attack_ca",
                  "walk": "attack_walk_intensity", "delay": "attack_delay", "stealth": "attack_stealth_target"}
"""Scenario-file name of each number of the formula -> its Params field."""


class _KindTable(Mapping):
    """Attack kind -> the numbers it needs away from their neutral values (a live view of
    :data:`jaxtvfc.kinds.ATTACKS`, so a plug-in kind appears here once registered)."""

    def __getitem__(self, name: str) -> tuple[str, ...]:
        return kinds.ATTACKS[name].needs

    def __iter__(self):
        return iter(kinds.ATTACKS)

    def __len__(self) -> int:
        return len(kinds.ATTACKS)


KINDS: Mapping[str, tuple[str, ...]] = _KindTable()
"""Attack kind -> the numbers it needs away from their neutral values."""


def check_kind(kind: str, numbers: dict, field: str = "attack") -> None:
    """Check that an attack table's numbers make its ``kind`` (host side).

    A kind names the numbers it needs (its record's ``needs``): ``additive`` a bias != 0,
    ``hybrid`` delta != 1, ``unstable`` c_a > 0, ``u_hybrid`` (hybrid plus unstable) delta != 1
    and c_a > 0, ``ramp`` rate != 0. Leaving them neutral would silently be no attack, so it is
    refused. ``custom`` is the general formula and needs at least one non-neutral number
    (``needs_any``).

    Args:
        kind: the kind name.
        numbers: the numbers given in the table (scenario-file names: delta, bias, rate, c_a).
        field: the table's name in messages (``attack[0]``).

    Raises:
        ScenarioError: naming ``<field>.kind`` or the missing number.
    """
    if kind not in kinds.ATTACKS:
        raise ScenarioError(f"{field}.kind", f"unknown kind {kind!r}; allowed: {', '.join(kinds.ATTACKS)}")
    record = kinds.ATTACKS[kind]
    for name in record.needs:
        rule, ok = _NEEDS[name] if name in _NEEDS else ("non-zero", _NEEDS["bias"][1])
        if name not in numbers or not ok(numbers[name]):
            got = "not given" if name not in numbers else f"got {np.asarray(numbers[name]).tolist()}"
            raise ScenarioError(
                f"{field}.{name}",
                f"kind {kind!r} needs {name} {rule} ({got}; neutral values would mean no attack; "
                "kind = 'custom' is the general formula)",
            )
    if record.needs_any and not any(_NEEDS[n][1](v) for n, v in numbers.items() if n in _NEEDS):
        raise ScenarioError(
            f"{field}.kind",
            "every number is neutral, so this is no attack: give delta != 1, bias != 0, rate != 0, c_a > 0, "
            "walk > 0, delay > 0 or stealth > 0 "
            f"(kinds: {', '.join(kinds.ATTACKS)})",
        )


def attack_active(params: Params, t: ScalarLike) -> AgentScalar:
    """1.0 where agent i's GPS is under attack at time ``t`` (window ``[t_start, t_end)``)."""
    inside = _linalg.reached(t, params.attack_t_start) & ~_linalg.reached(t, params.attack_t_end)  # on the step grid
    return params.attack_on * inside.astype(params.attack_on.dtype)


def deceive(params: Params, t: ScalarLike, x: AgentVector, xi: AgentVector, active: AgentScalar,
            source: Optional[AgentVector] = None) -> AgentVector:
    r"""The (noise-free) GPS position each agent receives: the attack formula where active.

    Args:
        params: scenario numbers (``attack_*``).
        t: time [s].
        x: true positions ``(N, n)``.
        xi: the attacker's :math:`\xi_i` ``(N, n)``.
        active: attack indicator ``(N,)`` from :func:`attack_active`.
        source: the positions the formula is applied to (replay: :math:`x(t - d)`; default ``x``).

    Returns:
        GPS positions ``(N, n)``.
    """
    elapsed = t - params.attack_t_start
    spoof = (
        params.attack_scale[:, None] * (x if source is None else source)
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
    return params._replace(**{f: _full_like(getattr(params, f), v) for f, v in _NEUTRAL.items()})


def _full_like(x, v):
    """``jnp.full_like``; host (NumPy) leaves stay host arrays, with no small program compiled
    (a sweep chunk's Params are host arrays, ``jaxtvfc.sweep.pipeline.batched_params``)."""
    return np.full_like(x, v) if isinstance(x, np.ndarray) else jnp.full_like(x, v)


class AttackState(NamedTuple):
    """What the attacker carries between steps (in the sensors' state; zero-size when unused).

    Attributes:
        walk: random-walk bias :math:`b_w` ``(N, n)`` (``(0, n)`` without ``Config.attack_walk``).
        drift: stealthy-drift bias :math:`b_s` ``(N, n)`` (``(0, n)`` without ``Config.attack_stealth``).
        replay: ring buffer of past true positions ``(L, N, n)``, ``L = Config.replay_buffer``;
            step k's position is stored at row ``k % L``.
        ext: plug-in attack kinds' states, by kind name (empty without plug-ins).
    """

    walk: Float[Array, "walk dim"]
    drift: Float[Array, "drift dim"]
    replay: Float[Array, "buffer n_agents dim"]
    ext: dict = {}


def init_attack(cfg, params: Params) -> AttackState:
    """The attacker at :math:`t = 0`: each kind's machinery its ``init`` (no bias yet; the replay
    buffer filled with ``x0``; zero-size where the Config does not compile it in)."""
    slots = {a.slot: a.init(cfg, params) for a in kinds.ATTACKS.values()
             if a.slot is not None and a.init is not None and a.plugin is None}
    p = kinds.numbers(cfg, params)
    ext = {a.name: a.init(cfg, p) for a in kinds.plugin_kinds(cfg)
           if isinstance(a, kinds.AttackKind) and a.init is not None}
    return AttackState(ext=ext, **slots)


def walk_step(params: Params, walk: AgentVector, active: AgentScalar, z: AgentVector, dt: ScalarLike) -> AgentVector:
    r""":math:`b_w \leftarrow b_w + q\sqrt{\Delta t}\,z` where the attack is active (held elsewhere)."""
    step = (params.attack_walk_intensity * jnp.sqrt(jnp.asarray(dt, walk.dtype)))[:, None] * z
    return jnp.where(active[:, None] > 0, walk + step, walk)


def replay_step(cfg, params: Params, buffer, k: Int[Array, ""], x: AgentVector):
    """Store step k's true positions and read each agent's own position ``delay`` earlier.

    Returns:
        ``(new_buffer, x_past)``: ``x_past[i] = x_i(t_k - round(delay_i/dt) dt)`` (``delay`` is
        clipped to the buffer, ``Config.replay_buffer - 1`` steps; before t = 0 it reads ``x0``).
    """
    L = cfg.replay_buffer
    new = buffer.at[k % L].set(x)
    lag = jnp.clip(jnp.round(params.attack_delay / cfg.dt), 0, L - 1).astype(jnp.int32)
    rows = (k - lag) % L
    return new, new[rows, jnp.arange(cfg.n_agents)]


def stealth_step(cfg, params: Params, drift: AgentVector, mu0: AgentVector, metric, budget: AgentScalar,
                 active: AgentScalar) -> AgentVector:
    r"""The stealthy drift's bias step: the innovation is set to :math:`\sigma e`, the largest along
    the unit direction :math:`e` whose statistic is the target, :math:`\sigma^2 e^TMe = m`
    (closed form :math:`\sigma = \sqrt{m / e^TMe}`).

    The bias moves by :math:`\sigma e - \mu_0`: along :math:`e` as far as the detector allows, and
    across :math:`e` it cancels the innovation's other component (the filter's own prediction error,
    which the attacker knows), so the target is always met exactly and the along-track growth
    :math:`\sigma - e^T\mu_0` is the largest of any step whose statistic is :math:`m`.

    Args:
        drift: the bias so far :math:`b_s` ``(N, n)``.
        mu0: the predicted noise-free innovation with the bias so far ``(N, n)``.
        metric: :math:`M`, ``(N,)`` (isotropic filter: :math:`M = m_i I`) or ``(N, n, n)``.
        budget: :math:`m \ge 0` ``(N,)`` (:func:`jaxtvfc.detector.stealth_budget`).
        active: attack indicator ``(N,)``; the bias only moves where it is active and the target > 0.

    Returns:
        The new bias ``(N, n)``.
    """
    d = params.attack_stealth_dir
    e = d / _linalg.safe_norm(d)[:, None]
    a = metric if cfg.isotropic_filter else _linalg.quad(metric, e)
    sigma = jnp.sqrt(jnp.maximum(budget, 0.0) / a)
    step = sigma[:, None] * e - mu0
    step = jnp.where(jnp.isfinite(step), step, 0.0)
    on = (active > 0) & (params.attack_stealth_target > 0)
    return jnp.where(on[:, None], drift + step, drift)


# --- the built-in kinds: one record each ----------------------------------------------------------


def _walk_init(cfg, params: Params):
    N, n = cfg.n_agents, cfg.dim
    return jnp.zeros((N if cfg.attack_walk else 0, n), params.x0.dtype)


def _drift_init(cfg, params: Params):
    N, n = cfg.n_agents, cfg.dim
    return jnp.zeros((N if cfg.attack_stealth else 0, n), params.x0.dtype)


def _replay_init(cfg, params: Params):
    return jnp.broadcast_to(params.x0, (cfg.replay_buffer, cfg.n_agents, cfg.dim))


def _replay(cfg, params: Params, buffer, inp: kinds.AttackInput):
    return replay_step(cfg, params, buffer, inp.k, inp.position)


def _walk(cfg, params: Params, walk, inp: kinds.AttackInput):
    assert inp.noise.walk is not None  # drawn whenever cfg.attack_walk (jaxtvfc.noise)
    walk = walk_step(params, walk, inp.active, inp.noise.walk, cfg.dt)
    return walk, inp.reading + inp.active[:, None] * walk


def _stealthy(cfg, params: Params, drift, inp: kinds.AttackInput):
    if inp.filter_prior is None or inp.stealth_budget is None:
        raise ValueError("Config.attack_stealth needs sensors_step(..., filter_view=(eif, detector, dt))")
    prior = inp.filter_prior()
    metric, budget = inp.stealth_budget(prior)
    mu0 = inp.reading + inp.active[:, None] * drift - prior[0]
    drift = stealth_step(cfg, params, drift, mu0, metric, budget, inp.active)
    return drift, inp.reading + inp.active[:, None] * drift


_FORMULA = ("attack_scale", "attack_bias", "attack_rate", "attack_ca", "attack_t_start", "attack_t_end")
for _kind in (
    kinds.AttackKind("additive", ("bias",), numbers=_FORMULA, doc="delta = 1, Delta != 0"),
    kinds.AttackKind("hybrid", ("delta",), numbers=_FORMULA, doc="delta != 1 (plus a Delta)"),
    kinds.AttackKind("unstable", ("c_a",), numbers=_FORMULA, doc="x - c_a xi"),
    kinds.AttackKind("u_hybrid", ("delta", "c_a"), numbers=_FORMULA, doc="hybrid plus c_a"),
    kinds.AttackKind("ramp", ("rate",), numbers=_FORMULA, doc="GPS drag-off r (t - t_s)"),
    kinds.AttackKind("random_walk", ("walk",), stage="reading", enabled=lambda cfg: bool(cfg.attack_walk),
                     init=_walk_init, step=_walk, slot="walk", numbers=("attack_walk_intensity",),
                     doc="plus a bias q W(t - t_s) of its own noise stream"),
    kinds.AttackKind("replay", ("delay",), stage="source", enabled=lambda cfg: cfg.replay_buffer > 0,
                     init=_replay_init, step=_replay, slot="replay", numbers=("attack_delay",),
                     doc="the formula applied to x(t - d)"),
    kinds.AttackKind("stealthy_drift", ("stealth",), stage="reading", enabled=lambda cfg: bool(cfg.attack_stealth),
                     init=_drift_init, step=_stealthy, slot="drift",
                     numbers=("attack_stealth_target", "attack_stealth_dir"),
                     doc="plus a bias grown as fast as the detector allows"),
    kinds.AttackKind("custom", needs_any=True, numbers=_FORMULA, doc="the general formula, any numbers"),
):
    kinds.ATTACKS[_kind.name] = _kind
