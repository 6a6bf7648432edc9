r"""The worst GPS spoofing profile the detector cannot see (``jaxtvfc attack-search``).

Decision variable: a bias profile :math:`b(t)` on the attacked agent's GPS, piecewise linear
through K knots :math:`b_1..b_K \in \mathbb R^n` at times equally spaced over the attack window
(:func:`jaxtvfc.sensitivity.profile_bias`), every other attack number neutral. The GPS reads
:math:`x_i + b(t)` from the onset :math:`t_s` on.

Problem: maximize the damage :math:`J(b) = \int_W (1 - I)\,dt` (``restoration_window``) subject to

* the budget :math:`\|b_k\|_2 \le B` for every knot (so :math:`\|b(t)\| \le B` at every t:
  linear interpolation stays in the ball);
* stealth: the attacked agent's detector statistic :math:`D_k \le s\chi` at **every** step
  (``stealth`` s < 1).

**Constraint method.** The budget is handled by *projection* (an exact, cheap Euclidean
projection of each knot onto the ball after every optax step). The stealth constraint is one
inequality per step (thousands, each a nonlinear function of the whole profile through the
closed loop), so it cannot be projected onto; a barrier needs a strictly feasible path and
breaks when a noisy step crosses; per-step augmented-Lagrangian multipliers work but add a
state of n_steps multipliers and an outer loop for little gain here. We use an **exterior
quadratic penalty** on the excess over a margin, :math:`\mu\sum_k \max(0, D_k/(m s\chi) - 1)^2`
(m = 0.9), with :math:`\mu` raised geometrically, and then **certify** the result: the final
profile is re-simulated exactly (hard detector, no relaxation, the same noise); if any step
exceeds :math:`s\chi` the profile is shrunk by bisection on a scale factor until none does.
While :math:`D < s\chi < \chi` the GPS is always accepted, so the hard objective has no
accept/reject switch on the feasible set and needs no relaxation.

Optimizer: ``optax.chain(optax.clip_by_global_norm(1), optax.adam(lr))`` on the knots scaled by
B (STYLE G41), gradients in reverse mode with nested checkpointing (K x n inputs, 1 output).
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

import jaxtvfc.sensitivity.derivatives as S
from jaxtvfc.config import Config, Params

__all__ = ["NumberSearchResult", "SearchResult", "neutral_attack", "project_ball", "search", "search_numbers",
           "simulate_profile"]


class SearchResult(NamedTuple):
    """Outcome of :func:`search` (host arrays).

    Attributes:
        times: knot times ``(K,)``; knots: the found profile ``(K, n)``.
        damage: exact restoration_window of the found profile; damage_start: of the start.
        kl_max: max over steps of the agent's statistic (exact re-simulation); chi: the threshold.
        detected: any step with :math:`D \\ge \\chi` (must be False).
        history: per optax step ``(damage, penalty, kl_max/(s chi))``.
        scale: the shrink factor the certification applied (1 = none).
    """

    times: np.ndarray
    knots: np.ndarray
    damage: float
    damage_start: float
    kl_max: float
    chi: float
    detected: bool
    history: np.ndarray
    scale: float
    kl_trace: np.ndarray


class NumberSearchResult(NamedTuple):
    r"""Outcome of :func:`search_numbers` (host arrays; one entry per searched input component).

    Attributes:
        labels: the inputs (dotted keys; a per-agent vector key gives one label per component).
        lo, hi: the box; start: the scenario's values (clipped into the box); found: the result.
        damage, damage_start: exact restoration_window at ``found`` and at ``start``.
        kl_max: max over steps and attacked agents of the statistic at ``found``; chi: the detector
            kind's threshold (``detector.chi`` for KL; searched numbers do not move it).
        detected: any attacked agent-step with :math:`D \ge \chi` at ``found`` (False unless the
            start itself is detected: then ``found`` is the start and this says so).
        history: per optax step ``(damage, penalty, kl_max/(s chi))``.
        scale: the certification's step from ``start`` towards the optimizer's point (1 = none).
    """

    labels: tuple
    lo: np.ndarray
    hi: np.ndarray
    start: np.ndarray
    found: np.ndarray
    damage: float
    damage_start: float
    kl_max: float
    chi: float
    detected: bool
    history: np.ndarray
    scale: float


def neutral_attack(cfg: Config, params: Params, agent: int, t_start: float) -> Params:
    """Params with only agent ``agent`` (0-based) attacked from ``t_start``, every number neutral."""
    from jaxtvfc import attacks

    p = attacks.attack_free(params)
    dt = p.x0.dtype
    return p._replace(
        attack_on=p.attack_on.at[agent].set(1.0),
        attack_t_start=p.attack_t_start.at[agent].set(jnp.asarray(t_start, dt)),
        attack_t_end=p.attack_t_end.at[agent].set(jnp.asarray(1e9, dt)),
    )


def project_ball(knots, budget):
    """Each knot (row) onto the ball of radius ``budget``."""
    norm = jnp.sqrt(jnp.sum(knots * knots, axis=-1, keepdims=True))
    return knots * jnp.minimum(1.0, budget / jnp.maximum(norm, 1e-300))


def _embed(cfg: Config, agent: int, knots):
    """(K, n) profile of one agent -> (K, N, n)."""
    full = jnp.zeros((knots.shape[0], cfg.n_agents, cfg.dim), knots.dtype)
    return full.at[:, agent].set(knots)


def simulate_profile(cfg: Config, params: Params, key, agent: int, times, knots, checkpoint=None):
    """Exact run with the profile: ``(objective values (6,), agent's statistic per step (n_steps,))``."""
    vals, kl = S.run_objectives(cfg, params, key, profile=(times, _embed(cfg, agent, knots)),
                                record_kl=True, checkpoint=checkpoint)
    assert kl is not None
    return vals, jnp.asarray(kl)[:, agent]


def _full(cfg: Config, zf):
    return jnp.concatenate([jnp.zeros((1, cfg.dim), zf.dtype), zf], axis=0)


@functools.partial(jax.jit, static_argnames=("cfg", "agent"))
def _loss_grad(cfg, agent, z, mu, p, times, key, budget, cap, margin):
    """Value and gradient of -damage + penalty (compiled once per Config and agent)."""

    def losses(z):
        vals, kl = simulate_profile(cfg, p, key, agent, times, _full(cfg, z) * budget, checkpoint="nested")
        excess = jnp.maximum(kl / (margin * cap) - 1.0, 0.0)
        pen = mu * jnp.sum(excess * excess)
        return -vals.restoration_window + pen, (vals.restoration_window, pen, jnp.max(kl) / cap)

    return jax.value_and_grad(losses, has_aux=True)(z)


@functools.partial(jax.jit, static_argnames=("cfg", "agent"))
def _exact(cfg, agent, p, times, key, knots):
    return simulate_profile(cfg, p, key, agent, times, knots)


def _ascend(grad_fn, z0, project, steps: int, lr: float, margin: float, mu0: float, mu_growth: float, dtype):
    """The penalized ascent both searches share: ``steps`` Adam steps (global-norm clip 1) on
    ``grad_fn(z, mu) -> ((loss, (damage, penalty, stat/cap)), grad)``, each followed by
    ``project``, the penalty weight ``mu`` raised by ``mu_growth`` per step. Returns the most
    damaging iterate whose statistic stays within ``margin`` of the cap (else the last one) and the
    history ``(steps + 1, 3)`` of ``(damage, penalty, stat/cap)``."""
    import optax

    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(lr))
    state = opt.init(z0)
    z, hist, best, mu = z0, [], None, mu0
    for i in range(steps + 1):
        (_, (dmg, pen, klr)), g = grad_fn(z, jnp.asarray(mu, dtype))
        hist.append((float(dmg), float(pen), float(klr)))
        if float(klr) <= margin and (best is None or float(dmg) > best[0]):
            best = (float(dmg), z)
        if i == steps:
            break
        with jax.numpy_dtype_promotion("standard"):  # optax's bias correction: float ** int32 count
            upd, state = opt.update(g, state, z)
            z = project(jnp.asarray(optax.apply_updates(z, upd)))
        mu *= mu_growth
    return (best[1] if best is not None else z), hist


def search(cfg: Config, params: Params, key, agent: int, budget: float, stealth: float = 0.9,
           n_knots: int = 8, steps: int = 60, lr: float = 0.005, start_fraction: float = 0.25,
           direction: Optional[np.ndarray] = None, t_start: Optional[float] = None,
           margin: float = 0.9, mu0: float = 10.0, mu_growth: float = 1.1) -> SearchResult:
    """Find the worst stealthy bias profile (see the module docstring).

    Args:
        cfg, params, key: the scenario (its own attacks are replaced) and its noise key.
        agent: attacked agent, 0-based.
        budget: B [m]; stealth: s.
        n_knots: K (knot 0 at the onset, pinned to 0); steps: optax steps; lr: Adam's step on knots / B.
        start_fraction: the start is a ramp from 0 at the onset to ``start_fraction x B`` at the
            end along ``direction`` (default the diagonal).
        t_start: onset (default the metrics window start).

    Returns:
        :class:`SearchResult`.
    """
    dtype = params.x0.dtype
    t0 = float(params.window[0]) if t_start is None else float(t_start)
    t1 = cfg.n_steps * cfg.dt
    p = neutral_attack(cfg, params, agent, t0)
    times = jnp.linspace(t0, t1, n_knots, dtype=dtype)
    d = np.ones(cfg.dim) if direction is None else np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    ramp = np.linspace(0.0, 1.0, n_knots)[:, None] * d[None, :] * start_fraction
    # Knot 0 sits at the onset and is pinned to 0: a non-zero value there is a step in the GPS
    # (an additive attack), which the detector sees at once.
    z0 = jnp.asarray(ramp[1:], dtype)  # free knots / B
    chi = p.chi
    cap = stealth * chi

    def grad_fn(z, mu):
        return _loss_grad(cfg, agent, z, mu, p, times, key, budget, cap, margin)

    z_best, hist = _ascend(grad_fn, z0, lambda z: project_ball(z, 1.0), steps, lr, margin, mu0, mu_growth, dtype)
    z_final = _full(cfg, z_best)

    def exact(kn):
        return _exact(cfg, agent, p, times, key, kn)

    # Certification: exact re-simulation; shrink by bisection if any step exceeds s chi.
    scale = 1.0
    vals, kl = exact(z_final * budget)
    if float(jnp.max(kl)) > float(cap):
        lo, hi = 0.0, 1.0
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            _, klm = exact(z_final * budget * mid)
            lo, hi = (mid, hi) if float(jnp.max(klm)) <= float(cap) else (lo, mid)
        scale = lo
        vals, kl = exact(z_final * budget * scale)
    vals0, _ = exact(_full(cfg, z0) * budget)
    kl = np.asarray(kl)
    return SearchResult(
        times=np.asarray(times), knots=np.asarray(z_final * budget * scale), damage=float(vals.restoration_window),
        damage_start=float(vals0[0]), kl_max=float(kl.max()), chi=float(chi),
        detected=bool(np.any(kl >= float(chi))), history=np.asarray(hist), scale=scale, kl_trace=kl,
    )


def _attacked_kl(cfg: Config, q: Params, key, checkpoint=None):
    """``(objective values (6,), max over attacked agents of the statistic per step (n_steps,))``."""
    vals, kl = S.run_objectives(cfg, q, key, record_kl=True, checkpoint=checkpoint)
    assert kl is not None
    on = (q.attack_on > 0)[None, :]
    return vals, jnp.max(jnp.where(on, jnp.asarray(kl), -jnp.inf), axis=1)


def search_numbers(cfg: Config, params: Params, key, inputs, lo, hi, stealth: float = 0.9, steps: int = 40,
                   lr: float = 0.05, margin: float = 0.9, mu0: float = 10.0, mu_growth: float = 1.1,
                   ) -> NumberSearchResult:
    """The most damaging values of the scenario's own attack numbers (built-in or a plug-in's,
    e.g. ``attack[0].osc_amplitude``: :func:`jaxtvfc.sensitivity.derivatives.resolve_keys`) in the box
    ``[lo, hi]`` that keep every attacked agent's statistic below ``stealth x chi``.

    The same method as :func:`search` on another decision variable: the box is the projection
    (clip of the inputs scaled to [0, 1]), stealth the exterior quadratic penalty, Adam on the
    scaled inputs with reverse-mode gradients through the whole run (nested checkpointing); then
    the result is certified by an exact re-simulation, and if any attacked step reaches
    ``stealth x chi`` it is pulled back towards the (stealthy) start by bisection on the step.

    Args:
        cfg, params, key: the scenario with its attacks (kept) and its noise key.
        inputs: ``KeyInput`` list (the searched numbers); lo, hi: bounds, one per input component.
        stealth: s; steps: optax steps; lr: Adam's step on the inputs scaled to the box.

    Returns:
        :class:`NumberSearchResult`.
    """
    dtype = params.x0.dtype
    lo_a, hi_a = jnp.asarray(lo, dtype), jnp.asarray(hi, dtype)
    span = hi_a - lo_a
    theta0 = jnp.clip(jnp.concatenate([jnp.asarray(k.value, dtype) for k in inputs]), lo_a, hi_a)
    import jaxtvfc.kinds as kinds

    def threshold(q):  # the detector kind's own rule (chi for KL; a plug-in's from its numbers)
        return jnp.asarray(kinds.detector_kind(cfg).threshold(cfg, kinds.numbers(cfg, q)), dtype)

    tau = threshold(params)
    cap = jnp.asarray(stealth, dtype) * tau

    def theta(z):
        return lo_a + z * span

    @jax.jit
    def loss_grad(z, mu):
        def losses(z):
            vals, kl = _attacked_kl(cfg, S.apply_inputs(params, inputs, theta(z)), key, checkpoint="nested")
            excess = jnp.maximum(kl / (margin * cap) - 1.0, 0.0)
            pen = mu * jnp.sum(excess * excess)
            return -vals.restoration_window + pen, (vals.restoration_window, pen, jnp.max(kl) / cap)

        return jax.value_and_grad(losses, has_aux=True)(z)

    @jax.jit
    def exact(th):
        vals, kl = _attacked_kl(cfg, S.apply_inputs(params, inputs, th), key)
        return vals.restoration_window, jnp.max(kl)

    z_best, hist = _ascend(loss_grad, (theta0 - lo_a) / span, lambda z: jnp.clip(z, 0.0, 1.0),  # the box
                           steps, lr, margin, mu0, mu_growth, dtype)
    th_opt = theta(z_best)
    dmg0, kl0 = exact(theta0)
    dmg, kl = exact(th_opt)
    scale = 1.0
    if float(kl) >= float(cap) and float(kl0) < float(cap):  # certify: bisection from the start
        a, b = 0.0, 1.0
        for _ in range(30):
            mid = 0.5 * (a + b)
            _, klm = exact(theta0 + mid * (th_opt - theta0))
            a, b = (mid, b) if float(klm) < float(cap) else (a, mid)
        scale = a
    elif float(kl) >= float(cap):  # the start itself is not stealthy: report it as is
        scale = 0.0
    found = theta0 + scale * (th_opt - theta0)
    dmg, kl = exact(found)
    labels = tuple(lab for k in inputs for lab in k.labels)
    return NumberSearchResult(labels=labels, lo=np.asarray(lo_a), hi=np.asarray(hi_a), start=np.asarray(theta0),
                              found=np.asarray(found), damage=float(dmg), damage_start=float(dmg0),
                              kl_max=float(kl), chi=float(tau), detected=bool(float(kl) >= float(tau)),
                              history=np.asarray(hist), scale=scale)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _run_kl(cfg, q, key):
    return S.run_objectives(cfg, q, key, record_kl=True)


def reference_attacks(cfg: Config, params: Params, key, agent: int, peak, t_start: float):
    """The paper's additive (constant :math:`\\Delta` = peak) and ramp (rate reaching ``peak`` at the end)
    attacks from ``t_start``, simulated exactly: ``{name: (damage, kl_max, detected, kl_trace)}``."""
    p = neutral_attack(cfg, params, agent, t_start)
    peak = jnp.asarray(peak, p.x0.dtype)
    span = cfg.n_steps * cfg.dt - t_start
    out = {}
    for name, q in (("additive", p._replace(attack_bias=p.attack_bias.at[agent].set(peak))),
                    ("ramp", p._replace(attack_rate=p.attack_rate.at[agent].set(peak / span)))):
        vals, kl = _run_kl(cfg, q, key)
        kl = np.asarray(kl[:, agent])
        out[name] = (float(vals.restoration_window), float(kl.max()), bool(np.any(kl >= float(p.chi))), kl)
    return out
