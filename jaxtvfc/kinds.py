r"""Kinds as tables: one record per detector, attack and control-law kind.

A *kind* is one record (a frozen dataclass of functions and names), kept in one registry per
mechanism; nothing else in the library branches on a kind's name. The built-in kinds register
themselves where their numerics live (:mod:`jaxtvfc.detector`, :mod:`jaxtvfc.attacks`,
:mod:`jaxtvfc.controller`); a plug-in registers its own through :mod:`jaxtvfc.extend`, the
public extension API (``docs/extending.md``), and runs through the very same records.

* :class:`DetectorKind`: ``init(cfg, params) -> state`` (a pytree of fixed-shape arrays carried
  from step to step), ``step(cfg, params, state, inp) -> (state, statistic)`` (``inp`` a
  :class:`DetectorInput`), its threshold rule ``threshold(cfg, params) -> tau`` (GPS accepted iff
  statistic < tau, alarm iff >= tau, quality :math:`\beta = 1 - \mathrm{sat}(\text{statistic}/\tau)`,
  ``eq:beta``), the derived default of ``detector.threshold`` and the stealthy attacker's inverse
  (:func:`jaxtvfc.detector.stealth_budget`).
* :class:`AttackKind`: the numbers of the deception formula (``eq:deception_attack``) it needs
  away from neutral (checked by :func:`jaxtvfc.attacks.check_kind`), and, for a kind with
  machinery of its own, its ``init``/``step`` (a *stage* of the GPS reading: ``"source"``
  transforms the true position the formula reads, ``"reading"`` transforms the reading after it).
* :class:`ControlLaw`: the input ``eq:control:input`` from the global and local terms.

This module sits just above :mod:`jaxtvfc.params` (it holds names, callables and the plug-in
numbers' layout) so that
:class:`~jaxtvfc.config.Config` can check a kind's name against the registry.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple, Optional

from jaxtvfc.errors import ScenarioError
from jaxtvfc.params import Params

__all__ = [
    "ATTACKS", "AttackInput", "AttackKind", "CONTROL_LAWS", "ControlInput", "ControlLaw", "DETECTORS",
    "DetectorInput", "DetectorKind", "KindName", "Numbers", "Slot", "attack_stages", "control_law",
    "detector_kind", "detector_name", "numbers", "plugin_kinds", "plugin_layout", "uses_plugins",
]


class DetectorInput(NamedTuple):
    """What the loop exposes to a detector at step k (one scenario; ``(N, ...)`` per agent).

    Attributes:
        prior: ``(position, info_matrix)`` of the filter's prediction :math:`p_1`.
        posterior: ``(position, info_matrix)`` of the trial GPS-updated posterior :math:`p_2`.
        gps: the GPS readings ``(N, n)`` (``None`` where a caller has none: the KL test reads
            ``posterior`` only).
        t: time :math:`t_k` [s] (``None`` where a caller has none).
    """

    prior: tuple
    posterior: tuple
    gps: Any = None
    t: Any = None

    @property
    def innovation(self):
        r"""The GPS innovation :math:`\nu = s^{GPS} - \hat x(k|k-1)` ``(N, n)`` (computed on use)."""
        if self.gps is None:
            raise ValueError("this detector needs the GPS readings (gps=...)")
        return self.gps - self.prior[0]


@dataclasses.dataclass(frozen=True)
class DetectorKind:
    """One detector kind (a row of :data:`DETECTORS`).

    Attributes:
        name: the ``detector.kind`` value.
        init: ``(cfg, params) -> state``: the state at :math:`t = 0` (a pytree of arrays whose
            shapes the step keeps).
        step: ``(cfg, params, state, inp: DetectorInput) -> (state, statistic (N,))``.
        threshold: ``(cfg, params) -> tau``: the threshold rule (accept iff statistic < tau).
        numbers: the Params fields it reads (each declared, :data:`jaxtvfc.params.DECLS`).
        default_threshold: ``(cfg, base) -> float``: the derived default of
            ``detector.threshold`` (``base`` the scenario's numbers so far), or ``None``.
        stealth: ``(cfg, params, state, forms) -> (M, m)``: the stealthy attacker's quadratic
            condition :math:`\\mu^T M \\mu \\le m` (``forms`` a
            :class:`jaxtvfc.detector.StealthForms`), or ``None`` (no stealthy drift against it).
        doc: one line of meaning.
        plugin: the module that registered it (``None`` for a built-in).
        own: its own numbers (:class:`~jaxtvfc.params.Decl`, plug-ins; stored in
            ``Params.plugin_numbers``, :func:`plugin_layout`).
    """

    name: str
    init: Callable
    step: Callable
    threshold: Callable
    numbers: tuple[str, ...] = ()
    default_threshold: Optional[Callable] = None
    stealth: Optional[Callable] = None
    doc: str = ""
    plugin: Optional[str] = None
    own: tuple = ()


class AttackInput(NamedTuple):
    """What the sensors expose to an attack stage at step k (one scenario).

    Attributes:
        k: step index; ``t``: time :math:`t_k` [s].
        position, velocity: the true state as sensed (``latency_steps`` old) ``(N, n)``.
        xi: the attacker's :math:`\\xi_i` ``(N, n)``; ``active``: the window indicator ``(N,)``.
        reading: the noise-free GPS reading so far ``(N, n)`` (a ``"source"`` stage: the
            position the formula will read, ``None`` = the true one).
        noise: this step's :class:`~jaxtvfc.noise.NoiseSample`.
        filter_prior: ``() -> (position, info_matrix)``: the filter's prediction as the
            (white-box) attacker computes it, or ``None`` without a filter view.
        stealth_budget: ``prior -> (M, m)``: the detector's stealth condition
            (:func:`jaxtvfc.detector.stealth_budget`), or ``None``.
    """

    k: Any
    t: Any
    position: Any
    velocity: Any
    xi: Any
    active: Any
    reading: Any
    noise: Any
    filter_prior: Optional[Callable] = None
    stealth_budget: Optional[Callable] = None


@dataclasses.dataclass(frozen=True)
class AttackKind:
    """One attack kind (a row of :data:`ATTACKS`).

    Attributes:
        name: the ``attack[].kind`` value.
        needs: the formula's numbers (scenario-file names) it needs away from neutral.
        needs_any: at least one number of the formula must be non-neutral (``custom``).
        stage: ``None`` (the deception formula alone), ``"source"`` or ``"reading"``.
        enabled: ``cfg -> bool``: its machinery is compiled into this Config.
        init: ``(cfg, params) -> state`` (zero-size when not enabled).
        step: ``(cfg, params, state, inp: AttackInput) -> (state, value)``: a ``"source"``
            stage returns the position the formula reads, a ``"reading"`` stage the new reading.
        slot: the :class:`jaxtvfc.attacks.AttackState` field holding its state (plug-ins: ``ext``).
        numbers: the Params fields it reads.
        doc: one line of meaning.
        plugin: the module that registered it (``None`` for a built-in).
        own: its own numbers (:class:`~jaxtvfc.params.Decl`, plug-ins; stored in
            ``Params.plugin_numbers``, :func:`plugin_layout`).
    """

    name: str
    needs: tuple[str, ...] = ()
    needs_any: bool = False
    stage: Optional[str] = None
    enabled: Optional[Callable] = None
    init: Optional[Callable] = None
    step: Optional[Callable] = None
    slot: Optional[str] = None
    numbers: tuple[str, ...] = ()
    doc: str = ""
    plugin: Optional[str] = None
    own: tuple = ()


class ControlInput(NamedTuple):
    """What the loop exposes to a control law at one command step (one scenario).

    Attributes:
        h, h_dot, h_ddot: the desired motion ``(N, n)``.
        velocity: measured own velocities ``(N, n)``; ``global_position``: :math:`x^g_i`.
        kappa_g: current global gains ``(N,)``.
        f_global: the global term :math:`f^g_i` ``(N, n)``; ``f_local``: the local term :math:`f^l_i`.
        v_err: :math:`\\dot x_i - \\dot h_i` ``(N, n)``.
    """

    h: Any
    h_dot: Any
    h_ddot: Any
    velocity: Any
    global_position: Any
    kappa_g: Any
    f_global: Any
    f_local: Any
    v_err: Any


@dataclasses.dataclass(frozen=True)
class ControlLaw:
    """One control law (a row of :data:`CONTROL_LAWS`).

    Attributes:
        name: the ``scenario.control_law`` value.
        control: ``(cfg, params, inp: ControlInput) -> u (N, n)``.
        numbers: the Params fields it reads.
        doc: one line of meaning.
        plugin: the module that registered it (``None`` for a built-in).
        own: its own numbers (plug-ins).
    """

    name: str
    control: Callable
    numbers: tuple[str, ...] = ()
    doc: str = ""
    plugin: Optional[str] = None
    own: tuple = ()


DETECTORS: dict[str, DetectorKind] = {}
"""Detector kind name -> record (the built-ins first, in declaration order, then plug-ins)."""
ATTACKS: dict[str, AttackKind] = {}
"""Attack kind name -> record."""
CONTROL_LAWS: dict[str, ControlLaw] = {}
"""Control-law name -> record."""


def detector_name(cfg) -> str:
    """The name of ``cfg.detector`` (an enum member for the built-ins, a string for plug-ins)."""
    d = getattr(cfg, "detector", "kl")
    return str(getattr(d, "value", d))


def detector_kind(cfg) -> DetectorKind:
    """The record of ``cfg.detector``.

    Raises:
        ScenarioError: on ``detector.kind`` naming the registered kinds.
    """
    name = detector_name(cfg)
    try:
        return DETECTORS[name]
    except KeyError:
        raise ScenarioError("detector.kind", f"unknown value {name!r}; allowed: "
                            f"{', '.join(repr(k) for k in DETECTORS)}") from None


def control_law(cfg) -> ControlLaw:
    """The record of ``cfg.control_law`` (``paper`` = ``eq:control:input``)."""
    name = str(getattr(cfg, "control_law", "paper"))
    try:
        return CONTROL_LAWS[name]
    except KeyError:
        raise ScenarioError("scenario.control_law", f"unknown value {name!r}; allowed: "
                            f"{', '.join(repr(k) for k in CONTROL_LAWS)}") from None


def attack_stages(cfg, stage: str) -> tuple[AttackKind, ...]:
    """The attack kinds with machinery of ``stage`` compiled into ``cfg``, in registry order."""
    return tuple(a for a in ATTACKS.values() if a.stage == stage and a.enabled is not None and a.enabled(cfg))


class KindName(str):
    """A plug-in kind's name as a Config holds it (a string that also answers ``.value``, like the
    enum members of the built-in kinds)."""

    @property
    def value(self) -> str:
        """The name itself."""
        return str(self)


def plugin_kinds(cfg) -> tuple:
    """The plug-in records a Config compiles in: its detector, its attack kinds
    (``Config.attack_plugins``) and its control law, in that order (built-ins left out)."""
    out = []
    det = DETECTORS.get(detector_name(cfg))
    if det is not None and det.plugin is not None:
        out.append(det)
    out += [ATTACKS[a] for a in getattr(cfg, "attack_plugins", ()) if a in ATTACKS]
    law = CONTROL_LAWS.get(str(getattr(cfg, "control_law", "paper")))
    if law is not None and law.plugin is not None:
        out.append(law)
    return tuple(out)


def uses_plugins(cfg) -> bool:
    """Whether ``cfg`` compiles in any plug-in kind."""
    return bool(plugin_kinds(cfg))


class Slot(NamedTuple):
    """Where one plug-in number lives in ``Params.plugin_numbers``.

    Attributes:
        kind: the record's name; ``decl``: its declaration (key, shape, default, bounds, unit, doc).
        offset, size: the slice ``plugin_numbers[offset:offset + size]``.
    """

    kind: str
    decl: Any
    offset: int
    size: int


def plugin_layout(cfg) -> tuple[Slot, ...]:
    """The plug-in numbers of ``cfg`` in ``Params.plugin_numbers``: each record's own numbers in
    :func:`plugin_kinds` order, a scalar taking one entry and a per-agent number ``N``."""
    out, o = [], 0
    for kind in plugin_kinds(cfg):
        for d in kind.own:
            size = cfg.n_agents if tuple(d.shape) == ("N",) else 1
            out.append(Slot(kind.name, d, o, size))
            o += size
    return tuple(out)


@functools.lru_cache(maxsize=256)
def _view_class(own: tuple):
    """A :class:`~jaxtvfc.params.Params` subclass answering the plug-in numbers ``own``
    (``(name, offset, size, per_agent)`` each) by name (one class per layout)."""

    table = {name: (o, size, per_agent) for name, o, size, per_agent in own}

    def __getattr__(self, name: str):
        if name not in table:
            raise AttributeError(f"Params has no field or plug-in number {name!r}")
        o, size, per_agent = table[name]
        leaf = self.plugin_numbers
        return leaf[o:o + size] if per_agent else leaf[o]

    return type("Numbers", (Params,), {"__slots__": (), "__getattr__": __getattr__, "own": own,
                                       "__doc__": Numbers.__doc__})


class Numbers:
    """A Params seen with the plug-in numbers of its Config by name: every kind's functions get
    one (``p.chi`` is ``params.chi``; ``p.<name>`` a plug-in's own number, sliced out of
    ``params.plugin_numbers`` with its declared shape). It *is* a Params (a subclass per layout,
    :func:`numbers`), so everything typed for Params takes it."""


def numbers(cfg, params) -> Any:
    """The :class:`Numbers` view of ``params`` for ``cfg`` (``params`` itself without plug-ins, so
    the built-in kinds' programs stay what they were)."""
    layout = plugin_layout(cfg)
    if not layout or hasattr(type(params), "own"):
        return params
    cls = _view_class(tuple((s.decl.name, s.offset, s.size, tuple(s.decl.shape) == ("N",)) for s in layout))
    return cls(*params)
