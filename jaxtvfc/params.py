r"""The declared numbers: every dynamic number of a scenario, declared once.

Each field of :class:`Params` carries its declaration (:class:`Decl`) in its annotation
(``Annotated[<array type>, Decl(...)]``): the TOML key it is written under, its unit, its shape
rule, its default, its bounds and one line of meaning. Everything else is derived from these
declarations, nothing is listed twice:

* the container itself (:class:`Params`, a ``NamedTuple`` of arrays: ``vmap``/``grad`` work over
  every leaf) and its shapes (:func:`params_shapes`);
* the defaults and the host-side validation of bounds and finiteness (in
  :mod:`jaxtvfc.defaults`, which reads the declarations against a Config's structure);
* the TOML loader of :mod:`jaxtvfc.scenario` (which reads each key as declared), the mapping from
  a dotted scenario key (``gains.kappa_g``, ``attack[0].delta``) to its leaf (:func:`leaf_of_key`),
  and the schema tables of ``docs/scenario.md`` (generated; a test fails when they drift).

Why one flat ``NamedTuple`` and not one nested container per concept (dynamax's
``ParamsLGSSM(initial, dynamics, emissions)``): every declaration names its concept
(``Decl.section``, the TOML section), so the grouping is still there (:func:`section_fields`),
but the leaves stay one level deep. The batched kernel decides per *leaf* what varies across a
chunk and what is shared (the attack-free twin, common noise), a ``_replace`` stays one call, and
the names users already write (``params.kappa_g``, ``params.attack_bias``) stay stable. A nested
tree would buy nothing the section tag does not give, at the cost of a second path per leaf.

This module sits at the bottom of the import graph: it imports no other jaxtvfc module except
the errors and type aliases (a Config is only read for its sizes).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Annotated, Any, NamedTuple, Optional, Union

import jax
import jax.core
import jax.numpy as jnp
import numpy as np

from jaxtvfc._types import AgentMatrix, AgentScalar, AgentVector, Array, Float, Matrix, Scalar, Vector
from jaxtvfc.errors import ScenarioError

__all__ = [
    "Decl",
    "Params",
    "DECLS",
    "default_float_dtype",
    "params_shapes",
    "leaf_of_key",
    "section_fields",
    "check_plain",
]

# Symbols of the shape rules: N agents, n dimensions, E edges, K formation keyframes, M waypoints,
# X plug-in numbers (jaxtvfc.kinds.plugin_layout).
_SYMBOLS = ("N", "n", "E", "K", "M", "X")

# How a value is written in a scenario file (documented in docs/scenario.md, "Shapes of numbers").
FORMS = {
    "number": "number",
    "vector": "n-vector",  # scalar (every axis) or n numbers
    "agents": "per agent",  # scalar (every agent) or N numbers
    "matrix": "matrix",  # scalar s (s I), n numbers (diagonal) or n x n
    "agent_matrix": "matrix or one per agent",  # matrix, or a list of N matrices
    "agent_array": "N x n array",
    "pair": "[t0, t1]",
    "attack": "per attack table",  # one value per [[attack]] table (number or n-vector)
    "derived": "",  # built by the loader from other keys (shape rule still declared)
    # Config (static) fields:
    "int": "int",
    "bool": "bool",
    "choice": "choice",
}


@dataclasses.dataclass(frozen=True)
class Decl:
    """Declaration of one scenario number.

    Attributes:
        key: dotted TOML key (``"gains.kappa_f"``); attack numbers are written per ``[[attack]]``
            table as ``"attack[].delta"`` (``attack[q].delta`` in messages and sweep keys).
        shape: the leaf's shape rule in the symbols N, n, E, K, M (``("N", "n")``).
        default: the value when the key is absent (broadcast to the shape), or ``None`` when it
            is derived (``default_doc`` says from what).
        doc: one line of meaning (the docs table's last column).
        unit: SI unit (empty for dimensionless).
        form: how the value is written in a file, one of :data:`FORMS`.
        lo, hi: bounds (``None`` = unbounded); ``lo_open``/``hi_open`` make them strict.
        allow_inf: ``inf`` is a valid value (stored as given, or as 1e9 s for "never" times).
        allowed: a finite set of allowed values (e.g. 0/1 flags).
        default_doc: the default as the docs print it (default: ``repr`` of ``default``).
        type_doc: the docs' type column, when the form and bounds do not say it all.
        attack_neutral: for attack numbers, the value that means "no attack" (the attack-free
            twin sets every attack field to it).
    """

    key: str
    shape: tuple[str, ...]
    default: Any
    doc: str
    unit: str = ""
    form: str = "number"
    lo: Optional[Union[int, float]] = None
    hi: Optional[Union[int, float]] = None
    lo_open: bool = False
    hi_open: bool = False
    allow_inf: bool = False
    allowed: Optional[tuple[Union[int, float], ...]] = None
    default_doc: Optional[str] = None
    type_doc: Optional[str] = None
    attack_neutral: Optional[Union[int, float]] = None

    @property
    def section(self) -> str:
        """The TOML section (``"gains"``, ``"attack"``, ...)."""
        return self.key.split(".", 1)[0].replace("[]", "")

    @property
    def name(self) -> str:
        """The key inside its section (``"kappa_f"``)."""
        return self.key.split(".", 1)[1]

    def bounds_text(self) -> str:
        """The bounds in words (``">= 0"``, ``"in (0, 1]"``)."""
        if self.allowed is not None:
            return " or ".join(_fmt(v) for v in self.allowed)
        if self.lo is not None and self.hi is not None:
            return f"in {'(' if self.lo_open else '['}{_fmt(self.lo)}, {_fmt(self.hi)}{')' if self.hi_open else ']'}"
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {_fmt(self.lo)}"
        if self.hi is not None:
            return f"{'<' if self.hi_open else '<='} {_fmt(self.hi)}"
        return ""

    def check_value(self, field: str, value: Union[int, float]) -> None:
        """Raise :class:`ScenarioError` on ``field`` if one number breaks the declared bounds."""
        if math.isnan(value) or (math.isinf(value) and not self.allow_inf):
            raise ScenarioError(field, f"must be finite, got {value!r}")
        if self.allowed is not None:
            if value not in self.allowed:
                raise ScenarioError(field, f"must be {self.bounds_text()}, got {value!r}")
            return
        bad = (
            (self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo))
            or (self.hi is not None and (value >= self.hi if self.hi_open else value > self.hi))
        )
        if bad:
            word = "lie" if self.lo is not None and self.hi is not None else "be"
            raise ScenarioError(field, f"must {word} {self.bounds_text()}, got {_fmt(value)}")


def _fmt(v: Union[int, float]) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _neutral(v: float) -> dict:
    return dict(attack_neutral=v)


_NEVER = 1e9  # "never" times are stored as 1e9 s
DEFAULT_PERIOD = 15.0  # s: the simulation section's lemniscate period (files may give period or omega)


class Params(NamedTuple):
    r"""Dynamic numbers of one scenario (every leaf an array; ``vmap``/``grad`` work over all).

    Each field's declaration (TOML key, unit, shape, default, bounds, meaning) is its annotation's
    :class:`Decl`; ``docs/scenario.md`` prints them as tables. Shapes: N agents, n dimensions,
    E edges, K formation keyframes, M trajectory waypoints.
    """

    # gains: eq:control:input
    kappa_f: Annotated[Scalar, Decl(("gains.kappa_f"), (), 2.0, "local (formation) gain κ_f", lo=0.0)]
    kappa_g: Annotated[AgentScalar, Decl(
        "gains.kappa_g", ("N",), 2.0, "nominal global gains κ_gi (also the initial value of the tuned gain)",
        form="agents", lo=0.0)]
    sigma: Annotated[AgentMatrix, Decl(
        "gains.sigma", ("N", "n", "n"), 1.0,
        "σ_fi of `eq:control:input`: one matrix for every agent, or a list of N (one per agent); "
        "eigenvalues with positive real part", unit="1/s", form="agent_matrix", default_doc="`1` (= I_n)")]
    edge_weights: Annotated[Float[Array, " n_edges"], Decl(
        "graph.weights", ("E",), 1.0,
        "w_ij; 0 = edge absent (the present edges must connect the agents); a list follows the edges "
        "sorted as 0-based `(i, j)` pairs with i < j (`Scenario.config.edges`)",
        form="derived", lo=0.0, type_doc="number >= 0, or one per edge")]
    # trajectory: the desired centre h^d(t)
    traj_center: Annotated[Vector, Decl("trajectory.center", ("n",), 0.0, "c", unit="m", form="vector")]
    traj_amplitude: Annotated[Vector, Decl(
        "trajectory.amplitude", ("n",), None, "A", unit="m", form="vector",
        default_doc="`[-2.5, -2.4]` (2-D), `[-2.5, -2.4, 0]` (3-D)")]
    traj_omega: Annotated[Scalar, Decl(
        "trajectory.omega", (), 2 * math.pi / DEFAULT_PERIOD, "ω (overrides `period`)", unit="rad/s",
        default_doc="from `period`")]
    traj_waypoints: Annotated[Float[Array, "n_waypoints dim"], Decl(
        "trajectory.waypoints", ("M", "n"), 0.0, "`keyframes`: at least two positions", unit="m",
        form="derived", default_doc="", type_doc="list of n-vectors")]
    traj_times: Annotated[Float[Array, " n_waypoints"], Decl(
        "trajectory.times", ("M",), None, "`keyframes`: one time per waypoint", unit="s", form="derived",
        default_doc="", type_doc="increasing list")]
    # formation: offsets h̄_i(t)
    formation_offsets: Annotated[Float[Array, "n_keyframes n_agents dim"], Decl(
        "formation.keyframes", ("K", "N", "n"), None,
        "the formation schedule, see below (leaves: offsets h̄_i and `[t_reach, t_leave]` per keyframe)",
        form="derived", type_doc="list of tables", default_doc='`[{shape = "hexagon", reach = 0}]`')]
    formation_times: Annotated[Float[Array, "n_keyframes 2"], Decl(
        "formation.keyframes", ("K", "2"), None, "per keyframe `[t_reach, t_leave]`", unit="s",
        form="derived", allow_inf=True, default_doc="`[[0, never]]`")]
    z_wave_amp: Annotated[Scalar, Decl(
        "formation.z_wave_amp", (), 0.0,
        "experiments' vertical offsets A_z sin(ω_z t + iπ), i = 1..N, added to the last axis (3-D only; ignored in 2-D)",
        unit="m", lo=0.0)]
    z_wave_omega: Annotated[Scalar, Decl(
        "formation.z_wave_omega", (), 0.0, "ω_z (the experiments: `0.15`, `0.05π ≈ 0.1571`)", unit="rad/s")]
    # attack: eq:deception_attack, one [[attack]] table per attacked agent
    attack_on: Annotated[AgentScalar, Decl(
        "attack[].agent", ("N",), 0.0,
        "the attacked agent (each at most once); the leaf is 1 for attacked agents, 0 otherwise",
        form="derived", allowed=(0.0, 1.0), type_doc="agent number", default_doc="required", **_neutral(0.0))]
    attack_t_start: Annotated[AgentScalar, Decl(
        "attack[].t_start", ("N",), 15.0, "onset t_a", unit="s", form="attack", **_neutral(0.0))]
    attack_t_end: Annotated[AgentScalar, Decl(
        "attack[].t_end", ("N",), _NEVER, "end of the window (exclusive)", unit="s", form="attack",
        allow_inf=True, default_doc="never", type_doc="number > t_start (`inf` allowed)", **_neutral(0.0))]
    attack_scale: Annotated[AgentScalar, Decl(
        "attack[].delta", ("N",), 1.0, "δ (scale)", form="attack", **_neutral(1.0))]
    attack_bias: Annotated[AgentVector, Decl(
        "attack[].bias", ("N", "n"), 0.0, "Δ", unit="m", form="attack", type_doc="n-vector", **_neutral(0.0))]
    attack_rate: Annotated[AgentVector, Decl(
        "attack[].rate", ("N", "n"), 0.0, "ramp rate r (GPS drag-off)", unit="m/s", form="attack",
        type_doc="n-vector", **_neutral(0.0))]
    attack_ca: Annotated[AgentScalar, Decl(
        "attack[].c_a", ("N",), 0.0, "unstable-attack gain c_a", form="attack", lo=0.0, **_neutral(0.0))]
    attack_walk_intensity: Annotated[AgentScalar, Decl(
        "attack[].walk", ("N",), 0.0,
        "random-walk bias: intensity q of b(t) = q W(t) (W a standard Wiener process from the onset; "
        "its own noise stream)", unit="m/√s", form="attack", lo=0.0, **_neutral(0.0))]
    attack_delay: Annotated[AgentScalar, Decl(
        "attack[].delay", ("N",), 0.0,
        "replay: the GPS reads the agent's own true position from `delay` earlier (rounded to steps)",
        unit="s", form="attack", lo=0.0, **_neutral(0.0))]
    attack_stealth_target: Annotated[AgentScalar, Decl(
        "attack[].stealth", ("N",), 0.0,
        "stealthy drift: the bias grows as fast as the detector allows while its noise-free statistic "
        "stays <= stealth × threshold", form="attack", lo=0.0, hi=1.0, hi_open=True, **_neutral(0.0))]
    attack_stealth_dir: Annotated[AgentVector, Decl(
        "attack[].direction", ("N", "n"), 1.0, "stealthy drift: direction of the bias (normalized)",
        form="attack", type_doc="n-vector, not 0", default_doc="`1` (the diagonal)", **_neutral(1.0))]
    attack_xi_nominal: Annotated[Scalar, Decl(
        "metrics.attack_xi_nominal", (), 1.0,
        "which κ_g the attacker's ξ uses: 1 = nominal, 0 = the current tuned one, in between a blend",
        lo=0.0, hi=1.0, **_neutral(1.0))]
    # noise: measurement noise standard deviations per axis
    noise_gps: Annotated[Vector, Decl("noise.gps", ("n",), 5e-4, "GPS position", unit="m", form="vector", lo=0.0)]
    noise_rel: Annotated[Vector, Decl(
        "noise.rel", ("n",), 5e-4, "relative displacement to each neighbour", unit="m", form="vector", lo=0.0)]
    noise_vel: Annotated[Vector, Decl(
        "noise.vel", ("n",), 0.02, "own velocity (IMU/odometry)", unit="m/s", form="vector", lo=0.0)]
    noise_relvel: Annotated[Vector, Decl(
        "noise.relvel", ("n",), 0.0, "relative velocity to each neighbour", unit="m/s", form="vector", lo=0.0)]
    # estimator: alg:1
    Q: Annotated[Matrix, Decl(
        "estimator.Q", ("n", "n"), 0.02**2, "process noise covariance (`eq:P_predict`)", unit="m²",
        form="matrix", lo=0.0, default_doc="`0.02^2` (I)", type_doc="matrix, PSD")]
    R_gps: Annotated[Matrix, Decl(
        "estimator.R_gps", ("n", "n"), (5e-4) ** 2, "GPS covariance (`eq:Phi_update`)", unit="m²",
        form="matrix", lo=0.0, default_doc="`(5e-4)^2` (I)", type_doc="matrix, symmetric PD")]
    R_rel: Annotated[Matrix, Decl(
        "estimator.R_rel", ("n", "n"), (5e-4) ** 2, "relative-measurement covariance", unit="m²",
        form="matrix", lo=0.0, default_doc="`(5e-4)^2` (I)", type_doc="matrix, symmetric PD")]
    P0: Annotated[Matrix, Decl(
        "estimator.P0", ("n", "n"), None, "initial estimate covariance", unit="m²", form="matrix", lo=0.0,
        default_doc="`R_gps`", type_doc="matrix, symmetric PD")]
    velocity_blend: Annotated[Scalar, Decl(
        "estimator.velocity_blend", (), 0.0,
        "velocity in the prediction: 0 = v(k−1) (Algorithm 1's input), 1 = v(k) (`eq:state_estimate`), "
        "0.5 = exact under zero-order hold", lo=0.0, hi=1.0)]
    chi: Annotated[Scalar, Decl(
        "estimator.chi", (), 5.0, "KL threshold χ: accept GPS when D < χ; β = 1 − sat(D/χ)", lo=0.0, lo_open=True)]
    relax_tau_accept: Annotated[Scalar, Decl(
        "estimator.relax_tau", (), 0.1,
        "`scenario.relax`: temperature τ of the accept weight sigmoid((threshold − statistic)/τ)",
        lo=0.0, lo_open=True)]
    # detector: the NIS/CUSUM family of jaxtvfc.detector (the KL test uses estimator.chi)
    det_alpha: Annotated[Scalar, Decl(
        "detector.alpha", (), 1e-3,
        "design false-alarm probability per test of `nis`/`nis_window`: the default `threshold` is the "
        "chi-square quantile at 1 − alpha (n, resp. nW, degrees of freedom)", lo=0.0, hi=1.0,
        lo_open=True, hi_open=True)]
    det_threshold: Annotated[Scalar, Decl(
        "detector.threshold", (), None,
        "threshold τ of `nis`, `nis_window` (alarm when the statistic >= τ) and `cusum` (h); "
        "quality β = 1 − sat(statistic/τ)", lo=0.0, lo_open=True,
        default_doc="`nis`: χ²_n quantile at 1 − alpha; `nis_window`: χ²_{nW}; `cusum`: 20")]
    cusum_drift: Annotated[Scalar, Decl(
        "detector.drift", (), 2.0,
        "`cusum`: drift d of S_k = max(0, S_{k−1} + NIS_k − n − d): the NIS excess tolerated per step",
        lo=0.0)]
    cusum_reset: Annotated[Scalar, Decl(
        "detector.reset", (), 0.0, "`cusum`: 1 = S restarts at 0 after an alarm; 0 = S is kept (capped)",
        allowed=(0.0, 1.0))]
    cusum_cap: Annotated[Scalar, Decl(
        "detector.cap", (), 2.0,
        "`cusum` without reset: S is capped at cap × threshold (so it recovers within a few steps of "
        "an attack's end)", lo=1.0)]
    # tuning: eq:CL:gain:regu
    gamma: Annotated[Scalar, Decl("tuning.gamma", (), 1.0, "γ", unit="1/s", lo=0.0)]
    sigma_beta: Annotated[Scalar, Decl("tuning.sigma_beta", (), 3.0, "σ_β", lo=0.0)]
    chi_beta: Annotated[Scalar, Decl("tuning.chi_beta", (), 0.5, "χ_β", lo=0.0, hi=1.0, lo_open=True)]
    kappa_g_max: Annotated[Scalar, Decl(
        "tuning.kappa_g_max", (), None, "projection bound (the experiments' figure caption: 0.4)", lo=0.0,
        default_doc="max of `gains.kappa_g`")]
    t_tune: Annotated[Scalar, Decl(
        "tuning.t_tune", (), 10.0, "tuning start (taken at the first step k with k dt >= t_tune, exactly)",
        unit="s")]
    relax_tau_proj: Annotated[Scalar, Decl(
        "tuning.relax_tau", (), 0.01,
        "`scenario.relax`: temperature of the softplus projection of κ_g onto [0, κ_g,max]", lo=0.0, lo_open=True)]
    # index: eq:perf:index
    vartheta: Annotated[Scalar, Decl("index.vartheta", (), 10.0, "ϑ", lo=0.0, lo_open=True)]
    alpha: Annotated[Scalar, Decl("index.alpha", (), 5.0, "α_f^g", lo=0.0)]
    # metrics: eq:def:RS, eq:def:RS:exp
    recover_eps: Annotated[Scalar, Decl(
        "metrics.recover_eps", (), 1e-3, "a step is *recovered* when I(t) >= I_ref(t) − eps", lo=0.0)]
    window: Annotated[Float[Array, " 2"], Decl(
        "metrics.window", ("2",), (15.0, 40.0),
        "fixed window of `modified_restoration` (`eq:def:RS:exp`, Table I) and `restoration_window`",
        unit="s", form="pair", type_doc="`[t0, t1]`, t0 < t1")]
    divergence_bound: Annotated[Scalar, Decl(
        "metrics.divergence_bound", (), 1e6, "a tracking error above this flags the run `diverged`", unit="m",
        lo=0.0, lo_open=True, allow_inf=True)]
    growth_floor: Annotated[Scalar, Decl(
        "metrics.growth_floor", (), 0.05,
        "lower end of the `growth_rate` band: log ‖x̃‖_max is binned in 16 log-equal levels between floor and "
        "ceiling; the fit uses the top 3 decades reached (docs/metrics.md)", unit="m", lo=0.0, lo_open=True)]
    growth_ceiling: Annotated[Scalar, Decl(
        "metrics.growth_ceiling", (), 1e6,
        "upper end of the `growth_rate` band (capped at `divergence_bound` and at 1e12: float64 keeps "
        "all digits far below 1e15)", unit="m", lo=0.0, lo_open=True, allow_inf=True)]
    growth_tol: Annotated[Scalar, Decl(
        "metrics.growth_tol", (), 0.0,
        "`unstable` = the lower 95 % bound `growth_rate_lo` (batch means over the fit's levels) above this",
        unit="1/s", lo=0.0)]
    index_threshold: Annotated[Scalar, Decl(
        "metrics.index_threshold", (), 0.9,
        "threshold θ of `time_below` (time with I < θ in each attack window; resmetric's "
        "`time_below_threshold`)", lo=0.0, hi=1.0)]
    dip_min_depth: Annotated[Scalar, Decl(
        "metrics.dip_min_depth", (), 0.01,
        "significance gate of the resilience family: a dip with Q(t_d) − min Q below this gets NaN "
        "`irm` and `recovery_rate` (0.01: above the attack-free index's largest fall within 3 s, "
        "7.0e-3 over 16 seeds of the paper's scenarios; docs/metrics.md)", lo=0.0)]
    # realism: beyond the ideal model
    u_max: Annotated[Scalar, Decl(
        "realism.u_max", (), math.inf, "actuator saturation on \\|u_i\\|", unit="m/s²", lo=0.0, lo_open=True,
        allow_inf=True, type_doc="number > 0 (`inf` allowed)")]
    actuator_tau: Annotated[Scalar, Decl(
        "realism.actuator_tau", (), 0.0, "first-order actuator lag", unit="s", lo=0.0)]
    # initial: Assumption 5
    x0: Annotated[AgentVector, Decl(
        "initial.x0", ("N", "n"), None, "initial positions", unit="m", form="agent_array",
        default_doc="desired positions h_i(0)")]
    v0: Annotated[AgentVector, Decl(
        "initial.v0", ("N", "n"), None, "initial velocities", unit="m/s", form="agent_array",
        default_doc="desired velocities ḣ_i(0)")]
    xhat0: Annotated[AgentVector, Decl(
        "initial.xhat0", ("N", "n"), None, "initial estimates", unit="m", form="agent_array",
        default_doc="`x0` (after `offset`)")]
    # plug-ins: jaxtvfc.extend
    plugin_numbers: Annotated[Float[Array, " n_plugin"], Decl(
        "plugins.numbers", ("X",), None,
        "the plug-in kinds' own numbers, each under its own key (`jaxtvfc.kinds.plugin_layout`); "
        "empty without plug-ins", form="derived")]


DECLS: dict[str, Decl] = {
    name: hint.__metadata__[0]
    for name, hint in typing.get_type_hints(Params, include_extras=True).items()
}
"""Params field -> its :class:`Decl` (read off the annotations: the one declaration)."""

_KEY_TO_FIELDS: dict[str, tuple[str, ...]] = {}
for _name, _d in DECLS.items():
    _KEY_TO_FIELDS[_d.key] = _KEY_TO_FIELDS.get(_d.key, ()) + (_name,)


def section_fields(section: str) -> tuple[str, ...]:
    """The Params fields declared under one TOML section (``"attack"``, ``"gains"``, ...)."""
    return tuple(n for n, d in DECLS.items() if d.section == section)


def leaf_of_key(key: str) -> tuple[str, Optional[int]]:
    """Map a dotted scenario key to its Params leaf (and attack table index).

    ``"gains.kappa_g"`` -> ``("kappa_g", None)``; ``"attack[0].delta"`` -> ``("attack_scale", 0)``
    (the sweep layer then maps attack table 0 to its agent's row).

    Raises:
        ScenarioError: the key names no single Params leaf.
    """
    q = None
    head, _, rest = key.partition(".")
    if head.startswith("attack[") and head.endswith("]"):
        idx = head[len("attack["):-1]
        if not idx.isdigit():
            raise ScenarioError(key, "attack tables are indexed by integers: attack[0].delta")
        q = int(idx)
        norm = f"attack[].{rest}"
    else:
        norm = key
    fields = _KEY_TO_FIELDS.get(norm, ())
    if len(fields) != 1:
        known = sorted(k.replace("attack[]", "attack[q]") for k, f in _KEY_TO_FIELDS.items() if len(f) == 1)
        raise ScenarioError(key, f"not a numeric scenario key; allowed: {', '.join(known)}")
    return fields[0], q


_Tracer = jax.core.Tracer


def default_float_dtype():
    """float64 when ``jax_enable_x64`` is on (jaxtvfc's entry points turn it on), else float32."""
    return jnp.float64 if jax.config.read("jax_enable_x64") else jnp.float32


def _dims(cfg, n_keyframes: int = 1, n_waypoints: int = 2) -> dict:
    return dict(N=cfg.n_agents, n=cfg.dim, E=cfg.n_edges, K=n_keyframes, M=n_waypoints,
                X=int(getattr(cfg, "n_plugin_numbers", 0)))


def _shape(decl: Decl, dims: dict) -> tuple[int, ...]:
    return tuple(dims[s] if s in _SYMBOLS else int(s) for s in decl.shape)


def params_shapes(cfg, n_keyframes: int = 1, n_waypoints: int = 2) -> dict:
    """Expected shape of every Params field for ``cfg`` (from the declared shape rules)."""
    dims = _dims(cfg, n_keyframes, n_waypoints)
    return {name: _shape(d, dims) for name, d in DECLS.items()}


def check_plain(field: str, decl: Decl, value: Any) -> None:
    """Check one plain Python value (a Config field, a file's scalar key) against ``decl``.

    ``int`` forms want a Python/TOML integer (not a bool, not ``6.0``), ``bool`` forms a boolean,
    ``number`` forms a finite real number (unless ``allow_inf``); then the declared bounds.

    Raises:
        ScenarioError: on ``field``, saying what is allowed.
    """
    if decl.form == "bool":
        if not isinstance(value, (bool, np.bool_)):
            raise ScenarioError(field, f"must be true or false, got {value!r}")
        return
    if decl.form == "int":
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            what = decl.bounds_text()
            if decl.allowed is not None:
                raise ScenarioError(field, f"must be {what}, got {value!r}")
            raise ScenarioError(field, f"must be an integer {what}, got {value!r}".replace("  ", " "))
        if decl.allowed is not None and value not in decl.allowed:
            raise ScenarioError(field, f"must be {decl.bounds_text()}, got {value!r}")
        if decl.lo is not None and value < decl.lo:
            raise ScenarioError(field, f"must be an integer {decl.bounds_text()}, got {value!r}")
        return
    if decl.form in ("number", "attack"):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise ScenarioError(field, f"must be a number, got {value!r}")
        decl.check_value(field, float(value))
        return
    if decl.form in ("choice", "derived"):
        return  # checked by their own parsers (enums, graph builders)
    raise ValueError(f"check_plain: form {decl.form!r} is not a plain value")
