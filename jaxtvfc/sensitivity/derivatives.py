r"""Differentiable objectives of a run, derivatives w.r.t. scenario keys, and their checks.

Everything here is a pure function of ``(cfg, params, key)`` (jit/vmap/grad from outside). A run
is the closed loop of :func:`jaxtvfc.sim_step` scanned in summary mode; next to the running
metrics (:mod:`jaxtvfc.metrics`) the scan carries a small objective accumulator
(:class:`ObjectiveAcc`, a dozen scalars), so memory does not grow with the horizon in the
forward pass.

**Objectives** (:data:`OBJECTIVES`; :math:`W = [t_0, t_1)` is ``metrics.window``, sums are left
Riemann sums with step :math:`\Delta t`, :math:`e_k = \sqrt{\tfrac1N\sum_i\|x_i - h_i\|^2}` the RMS
tracking error of the true state at :math:`t_k`):

==================== =================================================================
restoration_window   :math:`\int_W (1 - I)\,dt`
rbar_exp             :math:`\bar R_s^{exp} = \int_W (I_{ref} - I)\,dt / \int_W I_{ref}\,dt`
soft_min_index       :math:`-T\ln\big(\tfrac1{|W|}\sum_{k\in W} e^{-I_k/T}\big)` (``temperature`` T;
                     :math:`\to \min_W I` as :math:`T \to 0`, :math:`\ge \min_W I - T\ln|W|`)
final_error          :math:`e_{K-1}` at the last step
mean_error           :math:`\tfrac1{|W|}\sum_{k\in W} e_k`
mean_kl              mean detector statistic :math:`D` over the attacked agent-steps inside
                     their attack windows (0 without an attack)
==================== =================================================================

**Smoothness** (where the derivative exists). The maths of a step is smooth (closed-form
filter, the index is a ratio of safe norms, the attack formula is polynomial in its numbers)
except for these switches; an objective is differentiable at a point where no step sits on one:

* the window edges :math:`t_0, t_1`, the attack window :math:`[t_s, t_e)` and ``t_tune`` are
  step-grid indicators: piecewise constant in those numbers (derivative 0 almost everywhere, a
  jump where a grid point is crossed; never differentiate w.r.t. them);
* ``none``: the detector does not act, so every objective is smooth in the attack, gain,
  noise and filter numbers (``mean_kl`` too: D is smooth);
* ``cl``, ``cl_gain``: the accept/reject :math:`D < \chi` of ``alg:1`` switches the estimate
  between two smooth branches; each objective is smooth away from steps with :math:`D = \chi`
  and jumps across them (its "derivative" there is a Dirac the AD cannot see; AD returns the
  one-sided branch derivative). :math:`\beta = 1 - \mathrm{sat}(D/\chi)` has the same kink;
* ``gain``, ``cl_gain``: the projection of :math:`\kappa_g` onto :math:`[0, \kappa_{g,\max}]`
  has a kink when the unprojected gain touches a bound;
* the divergence freeze (a tracking error above ``divergence_bound``) is a jump;
* ``final_error``/``mean_error``: :math:`e_k` is not differentiable at :math:`e_k = 0`
  (safe square root: derivative 0 there), never met in practice;
* ``soft_min_index`` is smooth for every T > 0 (unlike ``min_index``, a hard min).

The opt-in relaxation ``Config.relax`` (``scenario.relax = true``) replaces the two switches of
the estimator by smooth ones for users who need gradients across them: the accepted estimate is
blended with weight :math:`w = \mathrm{sigmoid}((\chi - D)/\tau_{acc})` (``estimator.relax_tau``)
and the projection is :math:`\kappa_{\max} - \mathrm{sp}_{\tau}(\kappa_{\max} - \mathrm{sp}_{\tau}(\kappa))`
with :math:`\mathrm{sp}_\tau(x) = \tau\ln(1 + e^{x/\tau})` (``tuning.relax_tau``). It is a separate
compile; the default kernel is unchanged. Its bias vanishes as the temperatures shrink (measured
in ``tests/test_sensitivity.py``, ``docs/sensitivity.md``).

**Derivatives w.r.t. scenario keys** (:func:`resolve_keys`): a key's inputs are the leaf entries
the key sets. ``attack[q].<name>`` sets row ``agent(q)`` of its leaf: a scalar (``delta``,
``c_a``) or one input per axis (``bias``, ``rate``: reported per component). Any other leaf is
differentiated w.r.t. **one scalar** :math:`p` that scales the whole leaf,
``leaf = leaf0 * p / p0`` with :math:`p_0` the leaf's largest magnitude: for a leaf the file sets
with one number (``gains.kappa_g = 0.8`` for every agent, ``gains.sigma = 0.05`` = 0.05 I) p is
exactly that number and :math:`dJ/dp` the derivative w.r.t. the broadcast value. The elasticity
is :math:`(dJ/dp)\,p/J`.

**Modes** (:func:`derivative`): forward mode (``jax.jacfwd``: one pass carrying all tangents)
when the number of scalar inputs is at most ``8 x`` the outputs (a tangent costs about one
primal pass, fused with the others; reverse mode costs a primal pass, a recomputation under
checkpointing and the backward pass per output, plus its compile), else reverse mode (``jax.jacrev``) with the scanned step checkpointed
(:func:`run_objectives` ``checkpoint``): ``"step"`` stores one carry per step (memory linear in
the horizon with a small constant, the carry), ``"nested"`` scans segments of about
:math:`\sqrt{K}` steps, checkpointing each segment (memory :math:`\propto \sqrt K` carries; one
extra forward recomputation).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxtvfc import _simulate, metrics
from jaxtvfc._linalg import small_sum
from jaxtvfc._types import Array, Float, Scalar, ScalarLike
from jaxtvfc.config import Config, Params
from jaxtvfc.errors import ScenarioError
from jaxtvfc.noise import draw_noise
from jaxtvfc.params import DECLS, leaf_of_key

__all__ = [
    "OBJECTIVES",
    "SMOOTHNESS",
    "ObjectiveAcc",
    "Objectives",
    "KeyInput",
    "apply_inputs",
    "attack_rows",
    "check_objective",
    "check_wrt_key",
    "choose_mode",
    "derivative",
    "differentiable_keys",
    "fd_step",
    "init_acc",
    "objective",
    "objective_values",
    "profile_bias",
    "resolve_keys",
    "run_objectives",
]


class Objectives(NamedTuple):
    r"""The differentiable objectives of one run (module docstring), one scalar each.

    A pytree: ``jax.jacfwd`` / ``jax.jacrev`` of a function returning it give an ``Objectives`` of
    Jacobians (``jac.rbar_exp``), ``vmap`` an ``Objectives`` of batches; ``jnp.stack(tuple(v))``
    is the vector in :data:`OBJECTIVES` order.

    Attributes:
        restoration_window: :math:`\int_W (1 - I)\,dt`.
        rbar_exp: :math:`\bar R_s^{exp}` (``eq:def:RS:exp``).
        soft_min_index: the soft minimum of the index over the window (temperature T).
        final_error: the RMS tracking error at the last step.
        mean_error: the RMS tracking error averaged over the window.
        mean_kl: the mean detector statistic over the attacked agent-steps in their windows.
    """

    restoration_window: Scalar
    rbar_exp: Scalar
    soft_min_index: Scalar
    final_error: Scalar
    mean_error: Scalar
    mean_kl: Scalar


OBJECTIVES = Objectives._fields
"""The differentiable objectives' names, in the field order of :class:`Objectives`."""


def objective(values: Objectives, name: str):
    """The objective ``name`` of ``values`` (an :class:`Objectives`, or one of its Jacobians).

    Raises:
        ScenarioError: on ``--objective``, naming the allowed objectives, when ``name`` is none.
    """
    check_objective(name)
    return getattr(values, name)


def check_objective(name: str, field: str = "--objective") -> None:
    """``name`` is one of :data:`OBJECTIVES` (else a :class:`ScenarioError` on ``field`` naming the closest)."""
    from jaxtvfc.errors import did_you_mean

    if name not in OBJECTIVES:
        raise ScenarioError(field, f"unknown objective {name!r}{did_you_mean(name, OBJECTIVES)}; "
                            f"allowed: {', '.join(OBJECTIVES)}")


SMOOTHNESS = {
    # objective: (none, cl, cl_gain) -- where the derivative w.r.t. attack/gain/filter numbers exists
    "restoration_window": ("smooth", "piecewise: D = chi steps", "piecewise: D = chi, projection"),
    "rbar_exp": ("smooth", "piecewise: D = chi steps", "piecewise: D = chi, projection"),
    "soft_min_index": ("smooth (T > 0)", "piecewise: D = chi steps", "piecewise: D = chi, projection"),
    "final_error": ("smooth (e > 0)", "piecewise: D = chi steps", "piecewise: D = chi, projection"),
    "mean_error": ("smooth (e > 0)", "piecewise: D = chi steps", "piecewise: D = chi, projection"),
    "mean_kl": ("smooth", "piecewise: D = chi steps", "piecewise: D = chi, projection"),
}
"""Per objective and mode, where its derivative exists (window/onset times: never; see the module
docstring). With ``Config.relax`` every entry is smooth."""


class ObjectiveAcc(NamedTuple):
    """Running sums of the objectives (scan carry next to :class:`jaxtvfc.metrics.MetricState`).

    Attributes:
        lse_max, lse_sum: streaming log-sum-exp of :math:`-I_k/T` over the window.
        n_window: steps in the window.
        err_sum: :math:`\\sum_{k\\in W} e_k`.
        err_last: :math:`e_k` of the latest step.
        kl_sum, kl_count: :math:`\\sum D` and the count over attacked agent-steps inside their attack windows.
    """

    lse_max: Scalar
    lse_sum: Scalar
    n_window: Scalar
    err_sum: Scalar
    err_last: Scalar
    kl_sum: Scalar
    kl_count: Scalar


def init_acc(dtype) -> ObjectiveAcc:
    """Empty accumulator."""
    z = jnp.zeros((), dtype)
    return ObjectiveAcc(jnp.full((), -jnp.inf, dtype), z, z, z, z, z, z)


def _rms_error(position, desired):
    d = position - desired
    sq = jnp.mean(small_sum(d * d, -1))
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _acc_step(cfg: Config, params: Params, acc: ObjectiveAcc, out, temperature) -> ObjectiveAcc:
    dtype = out.index.dtype
    t = out.time
    in_w = (t >= params.window[0]) & (t < params.window[1])
    a = -out.index / temperature
    m_new = jnp.where(in_w, jnp.maximum(acc.lse_max, a), acc.lse_max)
    finite_old = jnp.isfinite(acc.lse_max)
    old_scaled = jnp.where(finite_old, acc.lse_sum * jnp.exp(jnp.where(finite_old, acc.lse_max - m_new, 0.0)), 0.0)
    lse_sum = jnp.where(in_w, old_scaled + jnp.exp(a - jnp.where(jnp.isfinite(m_new), m_new, 0.0)), acc.lse_sum)
    w = in_w.astype(dtype)
    err = _rms_error(out.position, out.desired)
    att = out.attack_active
    return ObjectiveAcc(
        lse_max=m_new,
        lse_sum=lse_sum,
        n_window=acc.n_window + w,
        err_sum=acc.err_sum + w * err,
        err_last=err,
        kl_sum=acc.kl_sum + jnp.sum(att * out.kl),
        kl_count=acc.kl_count + jnp.sum(att),
    )


def objective_values(summary: metrics.Summary, acc: ObjectiveAcc, temperature) -> Objectives:
    """The :data:`OBJECTIVES` of one run, by name, from its summary and accumulator."""
    n_w = jnp.maximum(acc.n_window, 1.0)
    has = acc.n_window > 0
    lse = jnp.where(has, acc.lse_max + jnp.log(jnp.where(has, acc.lse_sum, 1.0)) - jnp.log(n_w), 0.0)
    soft_min = jnp.where(has, -temperature * lse, 1.0)
    mean_kl = jnp.where(acc.kl_count > 0, acc.kl_sum / jnp.maximum(acc.kl_count, 1.0), 0.0)
    return Objectives(
        restoration_window=summary.restoration_window,
        rbar_exp=summary.modified_restoration,
        soft_min_index=soft_min,
        final_error=acc.err_last,
        mean_error=acc.err_sum / n_w,
        mean_kl=mean_kl,
    )


def profile_bias(times: Float[Array, " K"], knots: Float[Array, "K N n"], t) -> Float[Array, "N n"]:
    r"""Piecewise-linear bias profile :math:`b(t)` through ``knots`` at ``times`` (held outside).

    The time-varying GPS bias of :func:`run_objectives` ``profile``: added to
    :math:`\Delta_i` of the attack formula at each step, so it acts inside the attack window only.
    """
    K = times.shape[0]
    if K == 1:
        return knots[0]
    j = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, K - 2)
    t0, t1 = times[j], times[j + 1]
    frac = jnp.clip((t - t0) / (t1 - t0), 0.0, 1.0)
    return knots[j] * (1.0 - frac) + knots[j + 1] * frac


def run_objectives(
    cfg: Config,
    params: Params,
    key,
    *,
    temperature: ScalarLike = 0.01,
    checkpoint: Optional[str] = None,
    profile: Optional[tuple] = None,
    record_kl: bool = False,
    with_summary: bool = False,
) -> Any:  # Objectives, or a tuple with the extras: the flags decide
    r"""Run one scenario in summary mode and return its :class:`Objectives`.

    Args:
        cfg, params, key: as :func:`jaxtvfc.simulate_one` (the same noise).
        temperature: T of ``soft_min_index``.
        checkpoint: ``None`` (plain scan), ``"step"`` (``jax.checkpoint`` of the scanned step) or
            ``"nested"`` (segments of ~sqrt(n_steps) steps, each checkpointed): bounded memory in
            reverse mode.
        profile: ``(times (K,), knots (K, N, n))``: a time-varying GPS bias added to
            ``attack_bias`` at each step (the attack-search's decision variable). Computed here
            and fed to the step through its Params, so the library kernel is untouched.
        record_kl: also return the attacked agents' KL statistic per step ``(n_steps, N)``
            (``attack-search``'s stealth constraint; memory linear in the horizon).
        with_summary: also return the run's :class:`jaxtvfc.metrics.Summary` (the hard metrics
            of a sweep table: the sweep form of ``jaxtvfc sensitivity`` writes them beside the
            derivatives).

    Returns:
        the :class:`Objectives`, then ``kl (n_steps, N)`` with ``record_kl`` and the summary with
        ``with_summary``, as a tuple when either is set.
    """
    dtype = params.x0.dtype
    dt = jnp.asarray(cfg.dt, dtype)
    temp = jnp.asarray(temperature, dtype)

    def body(carry, _):
        st, acc = carry
        p = params
        if profile is not None:
            t = st.step.astype(dtype) * dt
            p = params._replace(attack_bias=params.attack_bias + profile_bias(profile[0], profile[1], t))
        new, out = _simulate.sim_step(cfg, p, st, draw_noise(cfg, key, st.step, dtype))
        acc = _acc_step(cfg, params, acc, out, temp)
        return (new, acc), (out.kl if record_kl else None)

    carry = (_simulate.init_sim(cfg, params), init_acc(dtype))
    K = cfg.n_steps
    if checkpoint is None:
        carry, kl = lax.scan(body, carry, None, length=K)
    elif checkpoint == "step":
        carry, kl = lax.scan(jax.checkpoint(body), carry, None, length=K)
    elif checkpoint == "nested":
        seg = max(1, int(math.isqrt(K)))
        n_seg, rest = divmod(K, seg)

        @jax.checkpoint
        def segment(c, _):
            return lax.scan(jax.checkpoint(body), c, None, length=seg)

        carry, kl = lax.scan(segment, carry, None, length=n_seg)
        if kl is not None:
            kl = kl.reshape((n_seg * seg,) + kl.shape[2:])
        if rest:
            carry, kl_rest = lax.scan(jax.checkpoint(body), carry, None, length=rest)
            if kl is not None:
                kl = jnp.concatenate([kl, kl_rest], axis=0)
    else:
        raise ValueError(f"checkpoint must be None, 'step' or 'nested', got {checkpoint!r}")
    final, acc = carry
    summary = metrics.finalize(cfg, params, final.metrics, K)
    values = objective_values(summary, acc, temp)
    extra = ((kl,) if record_kl else ()) + ((summary,) if with_summary else ())
    return (values, *extra) if extra else values


# --- scenario keys -> scalar inputs ---------------------------------------------------------------


class KeyInput(NamedTuple):
    """How one scenario key enters the derivative.

    Attributes:
        key: the dotted key (``attack[0].bias``).
        leaf: its Params field.
        row: the agent row (attack keys) or ``None``.
        how: ``"row"`` (attack key: the entries of that row) or ``"scale"`` (one scalar p
            scaling the whole leaf, ``leaf0 * p / p0``).
        value: the inputs' values at the base point ``(m,)``.
        labels: one label per input (``attack[0].bias[1]``).
    """

    key: str
    leaf: str
    row: Optional[int]
    how: str
    value: np.ndarray
    labels: tuple[str, ...]


def attack_rows(doc: dict, n_agents: int) -> list[int]:
    """Agent row (0-based) of each ``[[attack]]`` table, in file order."""
    tables = doc.get("attack", [])
    if isinstance(tables, dict):
        tables = [tables]
    return [int(a["agent"]) - 1 for a in tables]


def differentiable_keys() -> list[str]:
    """The scenario keys a derivative may be taken w.r.t. (``attack[q].<name>`` written with q):
    every key that sets one Params leaf of numbers, less the 0/1 flags (``attack[q].agent``,
    ``detector.reset``)."""
    out = []
    for leaf, d in DECLS.items():
        if leaf == "plugin_numbers":
            continue  # no key of its own: each plug-in number is its own key (resolve_keys)
        if d.allowed is None and _leaf_of(d.key) == leaf:
            out.append(d.key.replace("attack[]", "attack[q]"))
    return out


def _leaf_of(norm: str) -> Optional[str]:
    try:
        return leaf_of_key(norm.replace("attack[]", "attack[0]"))[0]
    except ScenarioError:
        return None


def check_wrt_key(key: str) -> tuple[str, Optional[int]]:
    """The Params leaf (and attack table index) of a ``--wrt`` key.

    Raises:
        ScenarioError: on the key, naming the allowed keys, if it is a structure key (a
            :class:`~jaxtvfc.config.Config` field: one compiled kernel per value), a 0/1 flag or no
            scenario number at all.
    """
    allowed = ", ".join(differentiable_keys())
    from jaxtvfc.scenario import _PLUGIN_KEYS

    if re.sub(r"^attack\[\d+\]", "attack[]", key) in _PLUGIN_KEYS:
        raise ScenarioError(key, "a plug-in's number: the scenario form of jaxtvfc sensitivity (a scenario file) "
                            "differentiates it; this path takes the built-in keys only: " + allowed)
    try:
        leaf, q = leaf_of_key(key)
    except ScenarioError:
        structure = {d.key for d in Config.decls().values()}
        what = ("a structure key (the static Config: one compiled kernel per value), not a differentiable number"
                if key in structure or key.startswith("scenario.") else "not a differentiable scenario number")
        raise ScenarioError(key, f"{what}; allowed: {allowed}") from None
    flag_values = DECLS[leaf].allowed
    if flag_values is not None:
        flags = ", ".join(f"{v:g}" for v in flag_values)
        raise ScenarioError(key, f"a flag ({flags}), not a differentiable number; allowed: {allowed}")
    return leaf, q


def _plugin_input(doc: dict, params: Params, key: str, cfg) -> Optional[KeyInput]:
    """A plug-in number's input (an entry of ``Params.plugin_numbers``), or ``None`` for other keys."""
    import jaxtvfc.kinds as kinds

    norm = re.sub(r"^attack\[\d+\]", "attack[]", key)
    if cfg is None:
        from jaxtvfc.scenario import build_scenario

        cfg = build_scenario(dict(doc)).config
    slots = [s for s in kinds.plugin_layout(cfg) if s.decl.key == norm]
    if not slots:
        return None
    slot = slots[0]
    arr = np.asarray(params.plugin_numbers, dtype=float)
    if norm.startswith("attack[]"):
        q = int(key[len("attack["):key.index("]")])
        rows = attack_rows(doc, params.x0.shape[0])
        if q >= len(rows):
            raise ScenarioError(key, f"the scenario has {len(rows)} [[attack]] table(s)")
        row = slot.offset + rows[q]
    elif slot.size == 1:
        row = slot.offset
    else:
        raise ScenarioError(key, "a per-agent plug-in number outside [[attack]] is not differentiable here; "
                            "declare it per table (an attack) or as one number")
    return KeyInput(key, "plugin_numbers", row, "row", np.atleast_1d(arr[row]), (key,))


def resolve_keys(doc: dict, params: Params, keys: Sequence[str], cfg=None) -> list[KeyInput]:
    """Map dotted scenario keys to their inputs (see the module docstring). A plug-in's own
    number (``detector.<name>``, ``attack[q].<name>``, ``gains.<name>``; ``cfg`` gives its
    layout, else it is read from ``doc``) is its entry of ``Params.plugin_numbers``.

    Raises:
        ScenarioError: an unknown key or a flag (:func:`check_wrt_key`), or an attack table the
            file does not have.
    """
    rows = attack_rows(doc, params.x0.shape[0])
    out = []
    for key in keys:
        plug = _plugin_input(doc, params, key, cfg) if params.plugin_numbers.size else None
        if plug is not None:
            out.append(plug)
            continue
        leaf, q = check_wrt_key(key)
        arr = np.asarray(getattr(params, leaf), dtype=float)
        if q is not None:
            if q >= len(rows):
                raise ScenarioError(key, f"the scenario has {len(rows)} [[attack]] table(s)")
            val = np.atleast_1d(arr[rows[q]])
            labels = (key,) if arr.ndim == 1 else tuple(f"{key}[{c}]" for c in range(val.size))
            out.append(KeyInput(key, leaf, rows[q], "row", val, labels))
        else:
            p0 = float(np.max(np.abs(arr))) if arr.size else 0.0
            if p0 == 0.0:
                raise ScenarioError(key, "is zero everywhere: no scale to differentiate (set it non-zero)")
            if arr.ndim == 0:
                p0 = float(arr)
            out.append(KeyInput(key, leaf, None, "scale", np.array([p0]), (key,)))
        if DECLS[leaf].key.split(".")[-1] in ("t_start", "t_end", "window", "t_tune"):
            pass  # allowed but piecewise constant: documented, the FD check will show it
    return out


def apply_inputs(params: Params, inputs: Sequence[KeyInput], theta) -> Params:
    """Params with the keys' inputs set to ``theta`` (one flat vector, inputs concatenated)."""
    i = 0
    changes = {}
    for k in inputs:
        m = k.value.size
        th = theta[i:i + m]
        leaf = changes.get(k.leaf, getattr(params, k.leaf))
        if k.how == "row":
            new_row = th.reshape(leaf.shape[1:]) if leaf.ndim > 1 else th[0]
            leaf = leaf.at[k.row].set(new_row)
        else:
            leaf = leaf * (th[0] / jnp.asarray(k.value[0], leaf.dtype))
        changes[k.leaf] = leaf
        i += m
    return params._replace(**changes)


def choose_mode(n_in: int, n_out: int) -> str:
    """``"forward"`` when ``n_in <= 8 n_out`` (one pass carrying n_in tangents), else ``"reverse"``."""
    return "forward" if n_in <= 8 * n_out else "reverse"


def fd_step(value: float) -> float:
    r"""Central-difference step :math:`h = 10^{-5}\max(1, |p|)` (float64: truncation
    :math:`O(h^2)`, round-off :math:`O(\epsilon/h)`, both far below 1e-4 relative)."""
    return 1e-5 * max(1.0, abs(float(value)))


def derivative(fn: Callable, theta, mode: str = "auto", n_out: int = 1):
    """Jacobian of ``fn(theta) -> (n_out,)`` with the mode picked by :func:`choose_mode`.

    Returns:
        ``(jacobian (n_out, n_in), mode_used)``.
    """
    if mode == "auto":
        mode = choose_mode(int(np.size(theta)), n_out)
    jac = jax.jacfwd(fn)(theta) if mode == "forward" else jax.jacrev(fn)(theta)
    return jac, mode
