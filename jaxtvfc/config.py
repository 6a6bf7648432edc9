r"""Static structure of a scenario (:class:`Config`), and the home of its dynamic numbers' names.

Contract (STYLE B5-B6):

* :class:`Config` is a frozen, hashable dataclass of Python ints/floats/strings/enums/tuples. It holds
  everything that fixes array *shapes* or program *structure*: number of agents N, dimension n,
  step count, sensing-graph edge set, resilience mode, trajectory family, what to record, and the
  realism layer's sample periods. Changing it recompiles; it is passed as a static argument.
  Each field is declared once (TOML key, default, bounds, meaning) in its field metadata.
* :class:`~jaxtvfc.params.Params` (declared in :mod:`jaxtvfc.params`, re-exported here) is a
  ``NamedTuple`` of arrays: every number a sweep may vary, ``vmap`` over or differentiate.

Both are validated host-side, raising :class:`~jaxtvfc.errors.ScenarioError` naming the field.
Nothing here touches ``jax.config``.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import TYPE_CHECKING, Union

import jaxtvfc.kinds as kinds
from jaxtvfc.errors import GraphError, ScenarioError
from jaxtvfc.params import (
    Decl,
    Params,
    check_plain,
    default_float_dtype,
    params_shapes,
)

__all__ = [
    "Config",
    "Mode",
    "Trajectory",
    "Detector",
    "Params",
    "default_float_dtype",
    "params_shapes",
    "components",
    "check_components",
]


class Mode(str, enum.Enum):
    r"""Resilience mode (Sec. IV of the paper).

    * ``none``: the controller's global term uses the raw (possibly attacked) GPS reading.
    * ``cl``: it uses the resilient estimate of ``alg:1`` (GPS if accepted, else cooperative
      localization).
    * ``gain``: raw GPS, with :math:`\kappa_g` tuned by the GPS quality :math:`\beta`
      (``eq:CL:gain:regu``).
    * ``cl_gain``: estimate and tuning together.
    """

    NONE = "none"
    CL = "cl"
    GAIN = "gain"
    CL_GAIN = "cl_gain"

    @property
    def uses_estimate(self) -> bool:
        """Whether the global term is fed the EIF estimate instead of raw GPS."""
        return self in (Mode.CL, Mode.CL_GAIN)

    @property
    def tunes_gain(self) -> bool:
        r"""Whether :math:`\kappa_g` follows ``eq:CL:gain:regu``."""
        return self in (Mode.GAIN, Mode.CL_GAIN)


class Trajectory(str, enum.Enum):
    """Family of the desired formation centre :math:`h^d(t)` (numbers live in Params)."""

    LEMNISCATE = "lemniscate"
    STATIONARY = "stationary"
    CIRCLE = "circle"
    KEYFRAMES = "keyframes"


class Detector(str, enum.Enum):
    r"""GPS attack detector of ``alg:1`` (:mod:`jaxtvfc.detector`; numbers in Params ``det_*``).

    * ``kl``: the paper's KL divergence ``eq:KLD`` against ``estimator.chi`` (the default);
    * ``nis``: normalized innovation squared, :math:`\chi^2_n` under H0;
    * ``nis_window``: the NIS summed over the last ``detector.window`` steps, :math:`\chi^2_{nW}`;
    * ``cusum``: Page's CUSUM on the NIS.
    """

    KL = "kl"
    NIS = "nis"
    NIS_WINDOW = "nis_window"
    CUSUM = "cusum"


if TYPE_CHECKING:  # after __post_init__ the fields always hold the enum members
    ModeLike = Mode
    DetectorLike = Detector
    TrajectoryLike = Trajectory
else:  # the constructor also takes their names
    ModeLike = Union[Mode, str]
    DetectorLike = Union[Detector, str]
    TrajectoryLike = Union[Trajectory, str]


def _choice(enum_cls, value, field):
    if isinstance(value, enum_cls):
        return value
    try:
        return enum_cls(value)
    except ValueError:
        allowed = ", ".join(repr(m.value) for m in enum_cls)
        raise ScenarioError(field, f"unknown value {value!r}; allowed: {allowed}") from None


def _detector_choice(value):
    """A built-in detector as its enum member, a registered plug-in's as a :class:`~jaxtvfc.kinds.KindName`."""
    if isinstance(value, Detector):
        return value
    try:
        return Detector(value)
    except ValueError:
        pass
    if isinstance(value, str) and value in kinds.DETECTORS:
        return kinds.KindName(value)
    allowed = ", ".join(repr(k) for k in dict.fromkeys([m.value for m in Detector] + list(kinds.DETECTORS)))
    raise ScenarioError("detector.kind", f"unknown value {value!r}; allowed: {allowed} "
                        "(a plug-in's kind once its module is loaded: plugins = [...])")


def _registered(table: dict, value, field: str, what: str, builtin: str):
    if not isinstance(value, str) or (value != builtin and value not in table):
        raise ScenarioError(field, f"unknown {what} {value!r}; allowed: {', '.join(repr(k) for k in table)} "
                            "(a plug-in's kind once its module is loaded: plugins = [...])")
    return value


def _decl(decl: Decl):
    """A Config field whose declaration (key, default, bounds, meaning) is ``decl``."""
    return dataclasses.field(default=decl.default, metadata={"decl": decl})


@dataclasses.dataclass(frozen=True)
class Config:
    """Static structure of one scenario (hashable; a jit static argument).

    Every field is declared once, with its TOML key, default, bounds and meaning, in its
    ``dataclasses.field`` metadata (``Config.decls()``); validation below is read off those
    declarations. ``n_steps = round(duration / dt)``.
    """

    n_agents: int = _decl(Decl("scenario.n_agents", (), 6, "number of agents N", form="int", lo=3))
    dim: int = _decl(Decl("scenario.dim", (), 2, "spatial dimension n", form="int", allowed=(2, 3)))
    duration: float = _decl(Decl(
        "scenario.duration", (), 60.0, "simulated time; the run has `round(duration/dt)` steps (>= 2)",
        unit="s", lo=0.0, lo_open=True))
    dt: float = _decl(Decl(
        "scenario.dt", (), 0.01, "step; the double integrator is discretised exactly (zero-order hold)",
        unit="s", lo=0.0, lo_open=True))
    edges: tuple[tuple[int, int], ...] = _decl(Decl(
        "graph.edges", (), (),
        "`explicit`: undirected edges; order and duplicates do not matter, self-loops are dropped "
        "(Config holds them as 0-based pairs i < j)", form="derived", type_doc="list of `[i, j]` (1-based)",
        default_doc="required for `explicit`"))
    mode: ModeLike = _decl(Decl(
        "scenario.mode", (), Mode.NONE, "resilience mode, see below", form="choice", default_doc="`none`"))
    trajectory: TrajectoryLike = _decl(Decl(
        "trajectory.kind", (), Trajectory.LEMNISCATE, "family", form="choice", default_doc="`lemniscate`"))
    isotropic_filter: bool = _decl(Decl(
        "scenario.isotropic_filter", (), True,
        "exact scalar estimator path; needs `Q`, `R_gps`, `R_rel`, `P0` to be multiples of the identity",
        form="bool"))
    noise: bool = _decl(Decl(
        "scenario.noise", (), True, "draw measurement noise (`false`: noise-free run, seeds ignored)", form="bool"))
    reference_twin: bool = _decl(Decl(
        "scenario.reference_twin", (), True,
        "also run the attack-free twin (same noise) that recovery and `modified_restoration` are measured against",
        form="bool"))
    record_every: int = _decl(Decl(
        "scenario.record_every", (), 10, "trajectory decimation (0 = summary only)", unit="steps",
        form="int", lo=0))
    sense_every: int = _decl(Decl(
        "realism.sense_every", (), 1, "sensors sample-and-hold period", unit="steps", form="int", lo=1))
    command_every: int = _decl(Decl(
        "realism.command_every", (), 1, "estimator, tuning and controller period (command held in between)",
        unit="steps", form="int", lo=1))
    latency_steps: int = _decl(Decl(
        "realism.latency_steps", (), 0, "measurement latency", unit="steps", form="int", lo=0))
    detector: DetectorLike = _decl(Decl(
        "detector.kind", (), Detector.KL, "GPS attack detector, see below", form="choice",
        type_doc=" \\| ".join(f"`{m.value}`" for m in Detector), default_doc="`kl`"))
    detector_window: int = _decl(Decl(
        "detector.window", (), 10, "`nis_window`: W, the number of steps summed", unit="steps", form="int", lo=1))
    attack_walk: bool = _decl(Decl(
        "scenario.attack_walk", (), False,
        "draw the random-walk attack's own noise stream (set by the loader when an attack has `walk > 0`)",
        form="bool"))
    replay_buffer: int = _decl(Decl(
        "scenario.replay_buffer", (), 0,
        "past true positions kept for replay attacks (the loader sets at least the largest `delay`/dt + 1)",
        unit="steps", form="int", lo=0))
    attack_stealth: bool = _decl(Decl(
        "scenario.attack_stealth", (), False,
        "compile the stealthy-drift attacker (set by the loader when an attack has `stealth > 0`)", form="bool"))
    control_law: str = _decl(Decl(
        "scenario.control_law", (), "paper",
        "the control law (`paper` = `eq:control:input`; a plug-in's name once its module is loaded)",
        form="choice", default_doc="`paper`"))
    attack_plugins: tuple[str, ...] = _decl(Decl(
        "scenario.attack_plugins", (), (),
        "plug-in attack kinds compiled in (the loader adds the `[[attack]]` tables' kinds; give more so "
        "that a sweep over attack kinds shares one kernel)",
        form="derived", type_doc="list of kind names", default_doc="`[]`"))
    relax: bool = _decl(Decl(
        "scenario.relax", (), False,
        "smooth relaxation of the estimator's switches for gradient studies (`docs/sensitivity.md`): "
        "sigmoid accept weight, softplus gain projection; a separate compile, never for tables",
        form="bool"))

    @staticmethod
    def decls() -> dict[str, Decl]:
        """Config field -> its :class:`~jaxtvfc.params.Decl`."""
        return {f.name: f.metadata["decl"] for f in dataclasses.fields(Config)}

    def __post_init__(self):
        object.__setattr__(self, "mode", _choice(Mode, self.mode, "mode"))
        object.__setattr__(self, "trajectory", _choice(Trajectory, self.trajectory, "trajectory"))
        object.__setattr__(self, "detector", _detector_choice(self.detector))
        object.__setattr__(self, "control_law", _registered(kinds.CONTROL_LAWS, self.control_law,
                                                            "scenario.control_law", "control law", "paper"))
        plugs = tuple(str(a) for a in self.attack_plugins)
        for a in plugs:
            if a not in kinds.ATTACKS or kinds.ATTACKS[a].plugin is None:
                raise ScenarioError("scenario.attack_plugins", f"{a!r} is not a registered plug-in attack kind")
        object.__setattr__(self, "attack_plugins", plugs)
        edges = tuple(tuple(int(a) for a in e) for e in self.edges)
        object.__setattr__(self, "edges", edges)
        for name, decl in Config.decls().items():
            check_plain(name, decl, getattr(self, name))
        if self.n_steps < 2:
            raise ScenarioError("duration", "must span at least two steps of dt")
        if not edges:
            raise ScenarioError("graph.edges", "the sensing graph has no edges")
        seen = set()
        for e in edges:
            if len(e) != 2:
                raise ScenarioError("graph.edges", f"edge {e!r} is not a pair")
            i, j = e
            if not (0 <= i < self.n_agents and 0 <= j < self.n_agents):
                raise ScenarioError(
                    "graph.edges", f"edge {e!r} names an agent outside 0..{self.n_agents - 1}"
                )
            if i >= j:
                raise ScenarioError("graph.edges", f"edge {e!r} must be ordered (i < j), no loops")
            if e in seen:
                raise ScenarioError("graph.edges", f"duplicate edge {e!r}")
            seen.add(e)
        check_components("graph.edges", self.n_agents, edges)  # the slot structure is connected

    @property
    def n_steps(self) -> int:
        """Number of simulated steps."""
        return int(round(self.duration / self.dt))

    @property
    def n_plugin_numbers(self) -> int:
        """Entries of ``Params.plugin_numbers`` (:func:`jaxtvfc.kinds.plugin_layout`; 0 without plug-ins)."""
        return sum(s.size for s in kinds.plugin_layout(self))

    @property
    def n_edges(self) -> int:
        """Number of undirected edges E."""
        return len(self.edges)

    @property
    def max_degree(self) -> int:
        """Largest vertex degree (the padded neighbour-slot count D)."""
        degree = [0] * self.n_agents
        for i, j in self.edges:
            degree[i] += 1
            degree[j] += 1
        return max(1, max(degree))

    def replace(self, **changes) -> "Config":
        """Return a copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


def components(n_agents: int, edges) -> list[list[int]]:
    r"""Connected components of the undirected graph ``(range(n_agents), edges)`` (union-find).

    Returns:
        The components as sorted lists of 1-based agent numbers, sorted; one list iff connected
        (:math:`\lambda_2 > 0`).
    """
    root = list(range(n_agents))

    def find(a):
        while root[a] != a:
            root[a] = root[root[a]]
            a = root[a]
        return a

    for i, j in edges:
        root[find(int(i))] = find(int(j))
    comps: dict[int, list[int]] = {}
    for a in range(n_agents):
        comps.setdefault(find(a), []).append(a + 1)
    return sorted(comps.values())


def check_components(field: str, n_agents: int, edges, what: str = "sensing graph") -> None:
    """Raise unless ``edges`` connect all ``n_agents`` agents (host side).

    The one connectivity rule: :class:`Config` applies it to its slot structure (``graph.edges``),
    :func:`~jaxtvfc.defaults.validate` to the edges present in ``Params.edge_weights`` (weight > 0).

    Raises:
        GraphError: on ``field``, naming the components (1-based).
    """
    comps = components(n_agents, edges)
    if len(comps) > 1:
        raise GraphError(field, f"{what} is disconnected; components (1-based): {comps}")
