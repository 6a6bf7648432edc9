r"""The public extension API: detectors, attacks and control laws as plug-ins (``docs/extending.md``).

A plug-in is an importable module that registers one or more kinds with :func:`register`. Each
kind is an object (a class or an instance) with a ``name``, its ``numbers`` (:class:`Number`:
declared like scenario numbers) and the functions of its protocol:

* :class:`Detector`: ``init(cfg, p) -> state``, ``step(cfg, p, state, inp) -> (state, statistic)``
  (``inp`` a :class:`~jaxtvfc.kinds.DetectorInput`: the filter's prior and posterior, the GPS
  reading, the innovation, time), ``threshold(cfg, p) -> tau`` (GPS accepted iff statistic < tau,
  alarm iff >= tau, quality ``eq:beta``), optionally ``stealth(cfg, p, state, forms) -> (M, m)``;
* :class:`Attack`: ``init(cfg, p) -> state``, ``step(cfg, p, state, inp) -> (state, reading)``
  (``inp`` a :class:`~jaxtvfc.kinds.AttackInput`: true state, time, the reading so far, this
  step's noise); the library applies the attack window: outside ``[t_start, t_end)`` of an
  attacked agent the reading is the one the plug-in was given;
* :class:`ControlLaw`: ``control(cfg, p, inp) -> u`` (``inp`` a
  :class:`~jaxtvfc.kinds.ControlInput`: the global and local terms of ``eq:control:input``, the
  estimates' global position, the gains).

``p`` is the scenario's Params seen with the kind's own numbers by name (``p.chi``, ``p.my_number``:
:class:`jaxtvfc.kinds.Numbers`). Own numbers become entries of ``Params.plugin_numbers`` keyed by
their own scenario keys: ``detector.<name>`` (a detector), ``attack[q].<name>`` (an attack: one
value per ``[[attack]]`` table, per agent), ``gains.<name>`` (a control law), so they are set in a
scenario file, swept by a spec, vmapped and differentiated like any scenario number.

The built-in kinds are records of the same tables (:mod:`jaxtvfc.kinds`) with the same
signatures: :data:`jaxtvfc.kinds.DETECTORS` holds ``kl``, ``nis``, ``nis_window``, ``cusum``,
:data:`~jaxtvfc.kinds.ATTACKS` the attack family, random walk, replay and stealthy drift,
:data:`~jaxtvfc.kinds.CONTROL_LAWS` the paper's ``eq:control:input``.

**Loading**: ``plugins = ["mypkg.detectors"]`` at the top of a scenario file or sweep spec,
``--plugin mypkg.detectors`` on the command line, or an installed package's entry point in the
group ``jaxtvfc.plugins`` (:func:`load_entry_points`).

**Checks at registration** (:class:`PluginError`, naming the plug-in and the rule): the protocol's
functions exist with the protocol's signature; every number has a finite default within its
bounds and a key of its own; and on a probe scenario (3 agents, 2-D) the functions trace: the
state keeps its structure, shapes and dtypes through a step, outputs have the declared shapes, and
no Python ``if`` reads a traced value.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import warnings
from typing import Any, Optional, Protocol, Sequence, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np

import jaxtvfc.kinds as kinds
from jaxtvfc.config import Config
from jaxtvfc.defaults import default_params
from jaxtvfc.errors import JaxtvfcError, ScenarioError
from jaxtvfc.params import DECLS, Decl
from jaxtvfc.scenario import add_plugin_keys, load_plugins

__all__ = [
    "ENTRY_POINT_GROUP", "Attack", "ControlLaw", "Detector", "Number", "PluginError", "PluginFallbackWarning",
    "load_entry_points", "load_plugins", "register",
]

ENTRY_POINT_GROUP = "jaxtvfc.plugins"
"""The entry-point group an installed package registers its plug-in modules under."""


class PluginError(JaxtvfcError):
    """A plug-in breaks a rule of the extension API (one ``ERROR:`` line at the CLI).

    Args:
        plugin: ``module:kind`` of the offending plug-in.
        rule: what is wrong and what is allowed.
    """

    def __init__(self, plugin: str, rule: str):
        self.plugin, self.rule = plugin, rule
        super().__init__(f"plug-in {plugin}: {rule}")


class PluginFallbackWarning(UserWarning):
    """A plug-in uses a primitive the scalarized ``soa`` engine does not cover: ``vmap`` runs it."""


@dataclasses.dataclass(frozen=True)
class Number:
    """One number of a plug-in kind, declared like a scenario number (:class:`~jaxtvfc.params.Decl`).

    Attributes:
        name: its key inside the kind's section (``detector.<name>``, ``attack[q].<name>``,
            ``gains.<name>``) and its attribute on ``p``.
        default: its value when the file leaves it out (required: a finite number).
        doc: one line of meaning; ``unit``: SI unit.
        lo, hi, lo_open, hi_open: bounds.
        per_agent: one value per agent ``(N,)`` (always for an attack's numbers) instead of one.
    """

    name: str
    default: Any = None
    doc: str = ""
    unit: str = ""
    lo: Optional[float] = None
    hi: Optional[float] = None
    lo_open: bool = False
    hi_open: bool = False
    per_agent: bool = False


@runtime_checkable
class Detector(Protocol):
    """A detector kind: its state, its per-step statistic and its threshold rule."""

    name: str
    numbers: Sequence[Number]

    def init(self, cfg: Config, p: Any) -> Any:
        """The state at t = 0 (a pytree of fixed-shape arrays)."""
        ...

    def step(self, cfg: Config, p: Any, state: Any, inp: kinds.DetectorInput) -> tuple[Any, Any]:
        """``(new_state, statistic (N,))``."""
        ...

    def threshold(self, cfg: Config, p: Any) -> Any:
        """The threshold tau: GPS accepted iff statistic < tau."""
        ...


@runtime_checkable
class Attack(Protocol):
    """An attack kind: its state and the GPS reading it produces."""

    name: str
    numbers: Sequence[Number]

    def init(self, cfg: Config, p: Any) -> Any:
        """The state at t = 0."""
        ...

    def step(self, cfg: Config, p: Any, state: Any, inp: kinds.AttackInput) -> tuple[Any, Any]:
        """``(new_state, reading (N, n))`` (the library keeps the reading outside the window)."""
        ...


@runtime_checkable
class ControlLaw(Protocol):
    """A control law: the input from the global and local terms and the gains."""

    name: str
    numbers: Sequence[Number]

    def control(self, cfg: Config, p: Any, inp: kinds.ControlInput) -> Any:
        """The commanded accelerations ``(N, n)``."""
        ...


_SIGNATURES = {
    "detector": {"init": 2, "step": 4, "threshold": 2, "stealth": 4},
    "attack": {"init": 2, "step": 4},
    "control_law": {"control": 3},
}
_REQUIRED = {"detector": ("init", "step", "threshold"), "attack": ("init", "step"), "control_law": ("control",)}
_PARAMS_WORDS = {"init": "(cfg, p)", "step": "(cfg, p, state, inp)", "threshold": "(cfg, p)",
                 "stealth": "(cfg, p, state, forms)", "control": "(cfg, p, inp)"}
_SECTION = {"detector": "detector", "attack": "attack[]", "control_law": "gains"}
_TABLE = {"detector": kinds.DETECTORS, "attack": kinds.ATTACKS, "control_law": kinds.CONTROL_LAWS}


def _mechanism(obj) -> str:
    if hasattr(obj, "control"):
        return "control_law"
    if hasattr(obj, "threshold"):
        return "detector"
    return "attack"


def _positional(fn) -> Optional[int]:
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return None
    ps = list(sig.parameters.values())
    if any(q.kind == q.VAR_POSITIONAL for q in ps):
        return None
    return sum(1 for q in ps if q.kind in (q.POSITIONAL_ONLY, q.POSITIONAL_OR_KEYWORD) and q.default is q.empty)


def _decl(who: str, mech: str, num: Any) -> Decl:
    if not isinstance(num, Number):
        raise PluginError(who, f"numbers must be jaxtvfc.extend.Number declarations, got {num!r}")
    if not isinstance(num.name, str) or not num.name.isidentifier():
        raise PluginError(who, f"number name {num.name!r} must be an identifier")
    if num.default is None:
        raise PluginError(who, f"number {num.name!r} has no default (every plug-in number needs one, "
                          "so a scenario that leaves it out still runs)")
    if isinstance(num.default, bool) or not isinstance(num.default, (int, float)) or not math.isfinite(num.default):
        raise PluginError(who, f"number {num.name!r}: the default must be a finite number, got {num.default!r}")
    if num.name in DECLS or num.name in ("params",):
        raise PluginError(who, f"number {num.name!r} is the name of a built-in Params field; give it a name of its own")
    per_agent = num.per_agent or mech == "attack"
    d = Decl(f"{_SECTION[mech]}.{num.name}", ("N",) if per_agent else (), float(num.default), num.doc or num.name,
             unit=num.unit, form="attack" if mech == "attack" else ("agents" if per_agent else "number"),
             lo=num.lo, hi=num.hi, lo_open=num.lo_open, hi_open=num.hi_open)
    try:
        d.check_value(d.key, float(num.default))
    except ScenarioError as err:
        raise PluginError(who, f"number {num.name!r}: its default breaks its own bounds ({err.message})") from None
    return d


def _record(obj, mech: str, name: str, module: str, own: tuple):
    numbers = tuple(d.name for d in own)
    if mech == "detector":
        return kinds.DetectorKind(
            name, obj.init, obj.step, obj.threshold, numbers, getattr(obj, "default_threshold", None),
            getattr(obj, "stealth", None), (getattr(obj, "__doc__", "") or "").strip().split("\n")[0], module, own)
    if mech == "attack":
        step = obj.step

        def windowed(cfg, p, state, inp, _step=step):
            new, reading = _step(cfg, p, state, inp)
            old = inp.reading if inp.reading is not None else inp.position
            return new, old + inp.active[:, None] * (reading - old)

        stage = getattr(obj, "stage", "reading")
        return kinds.AttackKind(
            name, (), stage=stage, enabled=lambda cfg, _n=name: _n in getattr(cfg, "attack_plugins", ()),
            init=obj.init, step=windowed, slot=None, numbers=numbers,
            doc=(getattr(obj, "__doc__", "") or "").strip().split("\n")[0], plugin=module, own=own)
    return kinds.ControlLaw(name, obj.control, numbers, (getattr(obj, "__doc__", "") or "").strip().split("\n")[0],
                            module, own)


def register(obj, *, module: Optional[str] = None):
    """Register a plug-in kind (a :class:`Detector`, :class:`Attack` or :class:`ControlLaw`).

    Args:
        obj: the kind (class or instance) with ``name``, ``numbers`` and its protocol's functions.
        module: the plug-in's module name in messages (default: the module defining ``obj``).

    Returns:
        ``obj`` (so it may decorate a class).

    Raises:
        PluginError: naming ``module:name`` and the rule broken (see the module docstring).
    """
    if module is None:  # the module that defines the kind (a class, or an instance's class)
        module = str(getattr(obj, "__module__", None) or getattr(type(obj), "__module__", "?"))
    mech = _mechanism(obj)
    name = getattr(obj, "name", None)
    who = f"{module}:{name}"
    if not isinstance(name, str) or not name.isidentifier():
        raise PluginError(who, f"a {mech} needs a name that is an identifier, got {name!r}")
    table = _TABLE[mech]
    if name in table and table[name].plugin != module:
        owner = table[name].plugin or "jaxtvfc (built-in)"
        raise PluginError(who, f"{mech} kind {name!r} is already registered by {owner}")
    for fn_name, n_args in _SIGNATURES[mech].items():
        fn = getattr(obj, fn_name, None)
        if fn is None:
            if fn_name in _REQUIRED[mech]:
                raise PluginError(who, f"a {mech} needs {fn_name}{_PARAMS_WORDS[fn_name]}")
            continue
        got = _positional(fn)
        if got is not None and got != n_args:
            try:
                shown = str(inspect.signature(fn))
            except (TypeError, ValueError):
                shown = "?"
            raise PluginError(who, f"wrong signature: {fn_name}{shown}; the {mech} protocol is "
                              f"{fn_name}{_PARAMS_WORDS[fn_name]}")
    if mech == "attack" and getattr(obj, "stage", "reading") not in ("reading", "source"):
        raise PluginError(who, f"stage must be 'reading' or 'source', got {getattr(obj, 'stage')!r}")
    own = tuple(_decl(who, mech, num) for num in getattr(obj, "numbers", ()))
    names = [d.name for d in own]
    if len(set(names)) != len(names):
        raise PluginError(who, f"numbers declared twice: {sorted({x for x in names if names.count(x) > 1})}")
    for other in (*kinds.DETECTORS.values(), *kinds.ATTACKS.values(), *kinds.CONTROL_LAWS.values()):
        if other.plugin is not None and other.name != name:
            clash = set(names) & {d.name for d in other.own}
            if clash:
                raise PluginError(who, f"number {sorted(clash)[0]!r} is already a number of the plug-in kind "
                                  f"{other.name!r} ({other.plugin}); plug-in numbers need names of their own")
    try:
        add_plugin_keys(name, own)
    except ScenarioError as err:
        raise PluginError(who, f"{err.field}: {err.message}") from None
    previous = table.get(name)
    record = _record(obj, mech, name, module, own)
    table[name] = record
    try:
        _probe(who, mech, record)
    except BaseException:
        if previous is None:
            del table[name]
        else:
            table[name] = previous
        raise
    return obj


def _probe_config(mech: str, name: str) -> Config:
    kw: dict = dict(n_agents=3, dim=2, dt=0.01, duration=0.05, edges=((0, 1), (1, 2)), record_every=0)
    if mech == "detector":
        kw["detector"] = name
    elif mech == "attack":
        kw["attack_plugins"] = (name,)
    else:
        kw["control_law"] = name
    return Config(**kw)


def _shapes(tree):
    leaves, struct = jax.tree_util.tree_flatten(tree)
    return struct, [(tuple(np.shape(x)), np.dtype(x.dtype)) for x in leaves]


def _probe(who: str, mech: str, record) -> None:
    """Trace the kind on a probe scenario: the traced-branch, state-shape and output-shape rules."""
    cfg = _probe_config(mech, record.name)
    params = default_params(cfg)
    p = kinds.numbers(cfg, params)
    N, n = cfg.n_agents, cfg.dim
    dtype = params.x0.dtype
    vec = jax.ShapeDtypeStruct((N, n), dtype)
    scal = jax.ShapeDtypeStruct((N,), dtype)
    t = jax.ShapeDtypeStruct((), dtype)

    def traced(what: str, fn, *args):
        try:
            return jax.eval_shape(fn, *args)
        except (jax.errors.TracerBoolConversionError, jax.errors.ConcretizationTypeError,
                jax.errors.TracerIntegerConversionError) as err:
            raise PluginError(who, f"{what} branches in Python on a traced value (an `if`, `bool()`, `int()` or "
                              "`float()` of an array inside the traced step); write the choice with jnp.where "
                              f"or lax.cond ({type(err).__name__})") from None
        except PluginError:
            raise
        except Exception as err:  # noqa: BLE001 - user code: report it named, not as an engine traceback
            raise PluginError(who, f"{what} fails on a probe scenario (3 agents, 2-D): "
                              f"{type(err).__name__}: {err}") from None

    if mech == "control_law":
        inp = kinds.ControlInput(vec, vec, vec, vec, vec, scal, vec, vec, vec)
        u = traced("control", lambda i: record.control(cfg, p, i), inp)
        if getattr(u, "shape", None) != (N, n):
            raise PluginError(who, f"control must return the accelerations (N, n) = {(N, n)}, got {getattr(u, 'shape', u)}")
        return
    state = traced("init", lambda: record.init(cfg, p))
    if mech == "detector":
        prior = (vec, scal)
        inp = kinds.DetectorInput(prior, prior, vec, t)
        new, stat = traced("step", lambda s, i: record.step(cfg, p, s, i), state, inp)
        out_shape, what = (N,), "statistic"
        thr = traced("threshold", lambda: record.threshold(cfg, p))
        if np.shape(thr) not in ((), (N,)):
            raise PluginError(who, f"threshold must be a scalar or one per agent (N,), got shape {np.shape(thr)}")
    else:
        from jaxtvfc.noise import draw_noise

        noise = jax.eval_shape(lambda: draw_noise(cfg, jax.random.key(0), jnp.zeros((), jnp.int32), dtype))
        inp = kinds.AttackInput(jax.ShapeDtypeStruct((), jnp.int32), t, vec, vec, vec, scal, vec, noise)
        new, stat = traced("step", lambda s, i: record.step(cfg, p, s, i), state, inp)
        out_shape, what = (N, n), "reading"
    if getattr(stat, "shape", None) != out_shape:
        raise PluginError(who, f"step must return (state, {what} {out_shape}), got a {what} of shape "
                          f"{getattr(stat, 'shape', stat)}")
    before, after = _shapes(state), _shapes(new)
    if before != after:
        raise PluginError(who, f"the state changes shape in a step (a scan carry keeps its structure, shapes and "
                          f"dtypes): init gives {before[1]} ({before[0]}), step returns {after[1]} ({after[0]})")


_WARNED: set = set()


def warn_fallback(cfg, missing) -> None:
    """Say once per plug-in set that ``vmap`` runs it (the ``soa`` engine lacks ``missing``)."""
    names = tuple(f"{k.plugin}:{k.name}" for k in kinds.plugin_kinds(cfg))
    if names in _WARNED:
        return
    _WARNED.add(names)
    warnings.warn(f"plug-in {', '.join(names)}: the scalarized 'soa' engine does not cover "
                  f"{', '.join(sorted(str(m) for m in missing))}; running it with 'vmap' (same numbers, slower)",
                  PluginFallbackWarning, stacklevel=3)


def load_entry_points() -> list[str]:
    """Import every module registered under the entry-point group :data:`ENTRY_POINT_GROUP`.

    Returns:
        The modules loaded.

    Raises:
        ScenarioError: a module that cannot be imported (named).
    """
    from importlib.metadata import entry_points

    names = [ep.value.split(":")[0] for ep in entry_points(group=ENTRY_POINT_GROUP)]
    load_plugins(names, field=f"entry point {ENTRY_POINT_GROUP}")
    return names


load_plugins = load_plugins  # re-export: jaxtvfc.extend.load_plugins(["mypkg.mod"])
