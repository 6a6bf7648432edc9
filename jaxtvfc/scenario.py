"""Scenario files: TOML (or a plain dict) -> validated :class:`Scenario` = (Config, Params).

Every key a file may hold is declared once (:mod:`jaxtvfc.scenario_keys`: the Params
annotations, the Config field metadata, and :data:`INPUT_KEYS`, the few keys that only steer the
loader: a graph builder's options, the attacked agent, a period instead of a rate, ...). Loading
is two steps: :func:`read_scenario` reads each key as its declaration says (form, bounds) and
builds the structure (a :class:`Reading`: the Config and the numbers the file gives);
:func:`build_scenario` fills every other number by its declared default
(:func:`jaxtvfc.defaults.resolve`) and checks the rules that relate several numbers
(:func:`jaxtvfc.defaults.validate`). A sweep's planner runs the same two steps on a whole group
of variants at once (:mod:`jaxtvfc.sweep.planner`).

Agents are numbered from 1 in files (the paper's convention) and from 0 in arrays. Every unknown
section or key, wrong length, out-of-range or non-finite number, unknown choice, neutral attack
kind or disconnected graph raises :class:`~jaxtvfc.errors.ScenarioError` naming the field as
written in the file, before anything is traced. Plug-in modules (``plugins = [...]``) are loaded
by :func:`load_plugins`.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, NamedTuple, Optional, cast

import numpy as np

import jaxtvfc.attacks as attacks
import jaxtvfc.graph as graph
import jaxtvfc.kinds as kinds
import jaxtvfc.limits as limits
import jaxtvfc.trajectories as trajectories
from jaxtvfc.config import Config, Mode, Trajectory
from jaxtvfc.errors import ScenarioError, did_you_mean
from jaxtvfc.params import DECLS, Params, check_plain
from jaxtvfc.defaults import given_leaves, resolve, validate
from jaxtvfc.scenario_keys import (  # the schema and its readers (re-exported: SCHEMA is one shared table)
    _GRAPH_KINDS, _PLUGIN_KEYS as _PLUGIN_KEYS, INPUT_KEYS, KEYFRAME_KEYS, SCHEMA, _agent_array, _agent_index, _check_keys,
    _input, _num, _pairs, _read, _toml_fields, _vector, add_plugin_keys, render_docs, schema_markdown, toml_key)

__all__ = [
    "Scenario",
    "Reading",
    "SCHEMA",
    "INPUT_KEYS",
    "KEYFRAME_KEYS",
    "add_plugin_keys",
    "build_scenario",
    "read_scenario",
    "load_scenario",
    "make_scenario",
    "with_params",
    "schema_markdown",
    "render_docs",
    "toml_key",
    "read_toml",
]


class Scenario(NamedTuple):
    """A scenario: static structure, dynamic numbers, and bookkeeping.

    Attributes:
        config: :class:`~jaxtvfc.config.Config`.
        params: :class:`~jaxtvfc.params.Params`.
        name: short identifier.
        seed: default noise seed.
        description: free text (e.g. the figure it reproduces).
    """

    config: Config
    params: Params
    name: str = "scenario"
    seed: int = 0
    description: str = ""


def load_plugins(names, field: str = "plugins") -> None:
    """Import the plug-in modules ``names`` (each registers its kinds through :mod:`jaxtvfc.extend`).

    An entry is an importable module name (``"mypkg.detectors"``) or the path of a Python file
    (``"plugins/sprt.py"``; a file's ``plugins`` paths are relative to that file, see
    :func:`read_toml`, else to the working directory). A file is imported once per process under
    its stem as module name, so its kinds are named ``stem:kind`` in messages.

    Raises:
        ScenarioError: on ``plugins[i]``: not a list of module names or ``.py`` paths, a missing
            file, or a module that cannot be imported (with the import's own message).
    """
    import importlib

    if isinstance(names, str) or not isinstance(names, (list, tuple)):
        raise ScenarioError(field, f"must be a list of importable module names or .py paths, got {names!r}")
    for i, name in enumerate(names):
        if not isinstance(name, str) or not name:
            raise ScenarioError(f"{field}[{i}]", f"must be a module name or a .py path, got {name!r}")
        try:
            if name.endswith(".py"):
                _import_file(name, f"{field}[{i}]")
            else:
                importlib.import_module(name)
        except ScenarioError:
            raise
        except Exception as err:  # noqa: BLE001 - any import failure of user code is reported, named
            raise ScenarioError(f"{field}[{i}]", f"cannot import plug-in module {name!r}: "
                                f"{type(err).__name__}: {err}") from None


def _import_file(name: str, field: str) -> None:
    """Import the plug-in file ``name`` once (by its resolved path) under its stem."""
    import importlib.util
    import sys

    path = Path(name).resolve()
    if not path.is_file():
        raise ScenarioError(field, f"no plug-in file {name!r} (resolved to {path})")
    for mod in list(sys.modules.values()):  # already imported (by path, or by a module name)
        f = getattr(mod, "__file__", None)
        if f and f.endswith(path.name) and Path(f).resolve() == path:
            return
    stem = path.stem
    if stem in sys.modules:  # another module owns the stem: keep both apart
        stem = f"{stem}_{abs(hash(str(path))):x}"
    spec = importlib.util.spec_from_file_location(stem, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[stem] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        sys.modules.pop(stem, None)
        raise


def resolve_plugin_paths(doc: dict, root) -> dict:
    """``doc`` with the ``.py`` entries of its top-level ``plugins`` list made absolute against
    ``root`` (the directory of the file it was read from); module names and absolute paths kept."""
    names = doc.get("plugins") if isinstance(doc, dict) else None
    if root is None or not isinstance(names, list):
        return doc
    out = [str((Path(root) / n).resolve()) if isinstance(n, str) and n.endswith(".py") and not Path(n).is_absolute()
           else n for n in names]
    return {**doc, "plugins": out}


def _plugin_numbers(spec: dict, cfg: Config, attack_rows: dict) -> Optional[np.ndarray]:
    """``Params.plugin_numbers`` from the file: each plug-in number under its own key (a
    ``[[attack]]`` number per table, on its agent's row), else its declared default."""
    layout = kinds.plugin_layout(cfg)
    if not layout:
        return None
    out = np.zeros(sum(s.size for s in layout))
    N, n = cfg.n_agents, cfg.dim
    for slot in layout:
        d = slot.decl
        val = np.broadcast_to(np.asarray(d.default, dtype=float), (slot.size,)).copy()
        if d.section == "attack":
            for q, (i, table) in attack_rows.items():
                if d.name in table:
                    val[i] = _num(f"attack[{q}].{d.name}", table[d.name], d)
        elif d.name in spec.get(d.section, {}):
            val[:] = np.asarray(_read(d.key, d, spec[d.section][d.name], N, n), dtype=float).reshape(-1)
        out[slot.offset:slot.offset + slot.size] = val
    return out

# --- sections that build more than one leaf ------------------------------------------------------


def _build_graph(spec: dict, table: dict, N: int, first_offsets: np.ndarray):
    kind = table.get("kind", INPUT_KEYS["graph.kind"].default)
    if kind == "ring":
        edges = graph.ring(N)
    elif kind == "path":
        edges = graph.path(N)
    elif kind == "star":
        edges = graph.star(N, _agent_index("graph.center", table.get("center", 1), N))
    elif kind == "complete":
        edges = graph.complete(N)
    elif kind == "ring_with_chords":
        # The default chords (2-6, 3-5) are for N = 6: drop those naming an agent > N, so that the
        # default graph also works for N < 6. Chords the user writes are checked strictly.
        default = [c for c in ([2, 6], [3, 5]) if max(c) <= N]
        chords = _pairs("graph.chords", table.get("chords", default), N)
        edges = graph.ring_with_chords(N, tuple(chords))
    elif kind == "knn":
        k = _input(spec, "graph.k")
        if k >= N:
            raise ScenarioError("graph.k", f"must be an integer in 1..{N - 1}, got {k!r}")
        edges = graph.k_nearest(first_offsets, k)
    elif kind == "random":
        edges = graph.random_connected(N, _input(spec, "graph.p"), _input(spec, "graph.seed"))
    elif kind == "geometric":
        r = table.get("radius")
        if r is None:
            r = graph.geometric_radius(N)
        elif isinstance(r, bool) or not isinstance(r, (int, float)) or not 0.0 < r <= 1.5:
            raise ScenarioError("graph.radius", f"must be a number in (0, 1.5], got {r!r}")
        edges = graph.random_geometric(N, float(r), _input(spec, "graph.seed"))
    elif kind == "explicit":
        if "edges" not in table:
            raise ScenarioError("graph.edges", "required when graph.kind = 'explicit'")
        edges = graph._canon(_pairs("graph.edges", table["edges"], N))
    else:
        raise ScenarioError("graph.kind", f"unknown kind {kind!r}; allowed: {', '.join(_GRAPH_KINDS)}")
    w = table.get("weights", DECLS["edge_weights"].default)
    if isinstance(w, (list, tuple)):
        if len(w) != len(edges):
            raise ScenarioError("graph.weights", f"needs one weight per edge ({len(edges)}), got {len(w)}")
        weights = np.array([_num(f"graph.weights[{i}]", x, DECLS["edge_weights"]) for i, x in enumerate(w)])
    else:
        weights = np.full(len(edges), _num("graph.weights", w, DECLS["edge_weights"]))
    return edges, weights


def _build_formation(table: dict, N: int, n: int, ov: dict) -> None:
    size = _num("formation.size", table.get("size", INPUT_KEYS["formation.size"].default), INPUT_KEYS["formation.size"])
    kfs = table.get("keyframes", [{"shape": "hexagon", "reach": 0.0}])
    if not isinstance(kfs, list) or not kfs:
        raise ScenarioError("formation.keyframes", "must be a non-empty list of tables")
    offsets, times = [], []
    for q, kf in enumerate(kfs):
        f = f"formation.keyframes[{q}]"
        if not isinstance(kf, dict):
            raise ScenarioError(f, "must be a table {shape|offsets, reach, leave}")
        _check_keys(f, kf, KEYFRAME_KEYS)
        if "offsets" in kf:
            offsets.append(_agent_array(f"{f}.offsets", kf["offsets"], N, n))
        else:
            s = _num(f"{f}.size", kf.get("size", size), KEYFRAME_KEYS["size"])
            try:
                offsets.append(trajectories.shape_offsets(kf.get("shape", "hexagon"), N, n, s))
            except ScenarioError as err:
                raise ScenarioError(f"{f}.shape", err.message) from None
        reach = _num(f"{f}.reach", kf.get("reach", 0.0 if q == 0 else times[-1][1]), KEYFRAME_KEYS["reach"])
        leave = _num(f"{f}.leave", kf.get("leave", 1e9), KEYFRAME_KEYS["leave"])
        times.append([reach, min(leave, 1e9)])
    ov["formation_offsets"] = np.stack(offsets)
    ov["formation_times"] = np.array(times)


_ATTACK_LEAVES = {DECLS[f].name: f for f in DECLS if DECLS[f].form == "attack"}  # file name -> leaf


def _build_attacks(spec: dict, N: int, n: int, ov: dict):
    """Attack leaves from the ``[[attack]]`` tables.

    Returns:
        ``(tables, kinds)``: the table name of each attacked agent (``"attack[agent 2]"`` ->
        ``"attack[0]"``, to rename errors of the Params-level window check) and each table's
        ``(name, kind, numbers)`` for :func:`jaxtvfc.attacks.check_kind` (checked once the window
        is known to be valid).
    """
    tables: dict[str, str] = {}
    kinds: list = []
    leaves = {f: np.array(np.broadcast_to(DECLS[f].default, (N, n) if DECLS[f].shape == ("N", "n") else (N,)),
                          dtype=float)
              for f in _ATTACK_LEAVES.values()}
    attacked = np.zeros(N)
    attack_list = spec.get("attack", [])
    if isinstance(attack_list, dict):
        attack_list = [attack_list]
    if not isinstance(attack_list, list):
        raise ScenarioError("attack", "must be a list of [[attack]] tables")
    for q, a in enumerate(attack_list):
        f = f"attack[{q}]"
        if not isinstance(a, dict):
            raise ScenarioError(f, "must be a table")
        _check_keys(f, a, SCHEMA["attack"])
        if "agent" not in a:
            raise ScenarioError(f"{f}.agent", "required")
        i = _agent_index(f"{f}.agent", a["agent"], N)
        if attacked[i]:
            raise ScenarioError(f"{f}.agent", f"agent {i + 1} is attacked twice")
        given = {}
        for key, leaf in _ATTACK_LEAVES.items():
            if key in a:
                given[key] = _read(f"{f}.{key}", DECLS[leaf], a[key], N, n)
                leaves[leaf][i] = min(given[key], 1e9) if key == "t_end" else given[key]
        kinds.append((f, a.get("kind", INPUT_KEYS["attack[].kind"].default),
                      {k: v for k, v in given.items() if k in attacks.ATTACK_NUMBERS}))
        tables[f"attack[agent {i + 1}]"] = f
        attacked[i] = 1.0
    ov.update(leaves)
    ov["attack_on"] = attacked
    return tables, kinds


def _attack_rows(spec: dict, N: int) -> dict:
    """Table index q -> (agent row, table) of the ``[[attack]]`` tables (already checked)."""
    tables = spec.get("attack", [])
    tables = [tables] if isinstance(tables, dict) else tables
    return {q: (_agent_index(f"attack[{q}].agent", a["agent"], N), a) for q, a in enumerate(tables)}


def _attack_structure(plain: dict, ov: dict) -> dict:
    """The attack machinery the ``[[attack]]`` tables need compiled in (Config flags), at least.

    A random walk needs its noise stream, a replay a buffer of ``round(delay/dt) + 1`` past
    positions, a stealthy drift the attacker's model of the filter; a file may ask for more
    (e.g. a larger buffer, so that a sweep over ``delay`` shares one kernel).
    """
    delay_steps = int(np.max(np.rint(np.asarray(ov["attack_delay"]) / plain["dt"]))) if len(ov["attack_delay"]) else 0
    return dict(
        attack_walk=bool(plain["attack_walk"] or np.any(np.asarray(ov["attack_walk_intensity"]) > 0)),
        replay_buffer=max(int(plain["replay_buffer"]), delay_steps + 1 if delay_steps > 0 else 0),
        attack_stealth=bool(plain["attack_stealth"] or np.any(np.asarray(ov["attack_stealth_target"]) > 0)),
    )


# --- the loader ----------------------------------------------------------------------------------


class Reading(NamedTuple):
    """A scenario file read: its structure and the numbers it gives, before the defaults.

    Attributes:
        config: the :class:`~jaxtvfc.config.Config`.
        given: Params field -> the value the file gives (as read; :func:`jaxtvfc.defaults.resolve`
            fills the rest).
        offset: ``initial.offset`` ``(n,)``, added to ``x0``.
        attack_tables: ``"attack[agent i]"`` -> ``"attack[q]"`` (to name a Params-level error).
        attack_kinds: each table's ``(name, kind, numbers)`` for :func:`jaxtvfc.attacks.check_kind`.
        attack_rows: table index q -> its agent's row.
        name, seed, description: the ``[scenario]`` bookkeeping.
    """

    config: Config
    given: dict
    offset: np.ndarray
    attack_tables: dict
    attack_kinds: list
    attack_rows: dict
    name: str
    seed: int
    description: str

    def check_kinds(self) -> None:
        """Each ``[[attack]]`` table's kind has its numbers (:func:`jaxtvfc.attacks.check_kind`)."""
        for table, kind, numbers in self.attack_kinds:
            attacks.check_kind(kind, numbers, table)


def _check_sections(spec: dict) -> dict:
    """``spec`` with its plug-ins loaded (and the ``plugins`` list dropped), every section and key known."""
    if not isinstance(spec, dict):
        raise ScenarioError("<root>", "a scenario must be a table")
    if "plugins" in spec:
        load_plugins(spec["plugins"])
        spec = {k: v for k, v in spec.items() if k != "plugins"}
    for section, table in spec.items():
        if section not in SCHEMA:
            raise ScenarioError(section, f"unknown section{did_you_mean(section, SCHEMA)}; "
                                         f"allowed: {', '.join(SCHEMA)}")
        if section != "attack":
            _check_keys(section, table, SCHEMA[section])
    return spec


def _config_value(spec: dict, d) -> Any:
    section, name = d.key.split(".", 1)
    value = spec.get(section, {}).get(name, d.default)
    if d.form in ("int", "bool"):
        check_plain(d.key, d, value)
    elif d.form == "number":
        _num(d.key, value, d)
    return value


def _read_trajectory(spec: dict, n: int, ov: dict) -> str:
    """The trajectory leaves a file gives (``omega`` from ``period``, keyframe waypoints); its kind."""
    tr = spec.get("trajectory", {})
    if "omega" not in tr:
        ov["traj_omega"] = 2 * math.pi / _input(spec, "trajectory.period")
    traj_kind = tr.get("kind", Trajectory.LEMNISCATE.value)
    if traj_kind == "keyframes":
        wps, tts = tr.get("waypoints"), tr.get("times")
        if not isinstance(wps, list) or not isinstance(tts, list) or len(wps) != len(tts) or len(wps) < 2:
            raise ScenarioError("trajectory.waypoints", "keyframes need >= 2 waypoints and as many times")
        ov["traj_waypoints"] = np.stack([_vector(f"trajectory.waypoints[{i}]", w, n) for i, w in enumerate(wps)])
        ov["traj_times"] = np.array([_num(f"trajectory.times[{i}]", x) for i, x in enumerate(tts)])
    return traj_kind


def read_scenario(spec: dict[str, Any]) -> Reading:
    """Read a parsed TOML document (see :data:`SCHEMA`): every key checked as declared, the
    structure built; the defaults and the rules that relate several numbers are
    :func:`build_scenario`'s.

    Raises:
        ScenarioError: naming the first offending field as written in the file.
    """
    spec = _check_sections(spec)
    cdecl = Config.decls()
    # The sizes first: every other key's shape depends on them.
    N, n = _config_value(spec, cdecl["n_agents"]), _config_value(spec, cdecl["dim"])
    limits.check_sizes(spec, N)  # caps on what sizes every array below, before any is built
    ov: dict[str, Any] = {}
    _build_formation(spec.get("formation", {}), N, n, ov)
    edges, ov["edge_weights"] = _build_graph(spec, spec.get("graph", {}), N, ov["formation_offsets"][0])
    for field, d in DECLS.items():  # every leaf whose key is a plain section key: read as declared
        if d.form in ("derived", "attack"):
            continue
        section, name = d.key.split(".", 1)
        if name in spec.get(section, {}):
            ov[field] = _read(d.key, d, spec[section][name], N, n)
    traj_kind = _read_trajectory(spec, n, ov)
    attack_tables, attack_kinds = _build_attacks(spec, N, n, ov)
    plain = {f: _config_value(spec, d) for f, d in cdecl.items() if d.form in ("int", "bool", "number")}
    plain.update(_attack_structure(plain, ov))
    asked = spec.get("scenario", {}).get("attack_plugins", [])  # compiled in beyond the tables' (a sweep's zoo)
    if not isinstance(asked, (list, tuple)) or not all(isinstance(a, str) for a in asked):
        raise ScenarioError("scenario.attack_plugins", f"must be a list of plug-in attack kinds, got {asked!r}")
    plain["attack_plugins"] = tuple(dict.fromkeys([*asked, *(
        k for _, k, _ in attack_kinds if k in kinds.ATTACKS and kinds.ATTACKS[k].plugin is not None)]))
    with _toml_fields():
        cfg = Config(
            edges=edges,
            mode=cast(Any, spec.get("scenario", {}).get("mode", Mode.NONE.value)),  # names: Config checks them
            trajectory=cast(Any, traj_kind),
            detector=cast(Any, spec.get("detector", {}).get("kind", cdecl["detector"].default.value)),
            control_law=spec.get("scenario", {}).get("control_law", "paper"),
            **plain,
        )
    rows = _attack_rows(spec, N)
    plug = _plugin_numbers(spec, cfg, rows)
    if plug is not None:
        ov["plugin_numbers"] = plug
    offset = _vector("initial.offset", spec.get("initial", {}).get("offset", 0.0), n)
    sc = spec.get("scenario", {})
    return Reading(cfg, ov, offset, attack_tables, attack_kinds, {q: i for q, (i, _) in rows.items()},
                   str(sc.get("name", "scenario")), _input(spec, "scenario.seed"), str(sc.get("description", "")))


def build_scenario(spec: dict[str, Any], *, host: bool = False) -> Scenario:
    """Build a validated :class:`Scenario` from a parsed TOML document (see :data:`SCHEMA`):
    :func:`read_scenario`, then the defaults (:func:`jaxtvfc.defaults.resolve`; ``x0``, ``v0`` and
    ``xhat0`` default to the desired motion at t = 0, the offset moves ``x0``, given or not), then
    every rule (:func:`jaxtvfc.defaults.validate`) and the attack kinds' numbers.

    Args:
        spec: the document.
        host: Params leaves as NumPy arrays (a sweep's planner builds thousands of variants and
            stacks them host-side; the default gives device arrays).

    Raises:
        ScenarioError: naming the first offending field as written in the file.
    """
    rd = read_scenario(spec)
    with _toml_fields(rd.attack_tables):
        leaves = resolve(rd.config, given_leaves(rd.config, rd.given), offset=rd.offset)
    params = Params(**{f: leaves[f] for f in Params._fields})
    if not host:
        import jax

        params = Params(*jax.device_put(list(params)))
    with _toml_fields(rd.attack_tables):
        validate(rd.config, params)
    rd.check_kinds()
    return Scenario(rd.config, params, rd.name, rd.seed, rd.description)


def read_toml(path, what: str = "scenario file", error=ScenarioError) -> tuple[dict, str]:
    """Read and parse a TOML file: ``(document, text)``.

    Raises:
        error: (a :class:`ScenarioError` subclass) on the path: unreadable file or TOML syntax error.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise error(str(p), f"cannot read {what} ({getattr(err, 'strerror', None) or err})") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise error(str(p), f"TOML syntax error: {err}") from None
    return resolve_plugin_paths(doc, p.parent), text


def load_scenario(path) -> Scenario:
    """Read and validate a TOML scenario file.

    Raises:
        ScenarioError: unreadable file, TOML syntax error, or any invalid field.
    """
    p = Path(path)
    spec, _ = read_toml(p)
    scenario = build_scenario(spec)
    if scenario.name == "scenario":
        scenario = scenario._replace(name=p.stem)
    return scenario


def make_scenario(**sections) -> Scenario:
    """Python builder: ``make_scenario(scenario={...}, gains={...}, attack=[...])``, same schema."""
    return build_scenario(sections)


def with_params(scenario: Scenario, **overrides) -> Scenario:
    """Copy of ``scenario`` with some Params leaves replaced (same Config: no recompilation)."""
    import jax.numpy as jnp

    p = scenario.params
    new = {}
    for k, v in overrides.items():
        if k not in Params._fields:
            raise ScenarioError(k, f"unknown parameter; allowed: {', '.join(Params._fields)}")
        old = getattr(p, k)
        arr = jnp.asarray(v, old.dtype)
        if arr.shape != old.shape:
            try:
                arr = jnp.broadcast_to(arr, old.shape)
            except ValueError:
                raise ScenarioError(k, f"has shape {arr.shape}, expected {old.shape}") from None
        new[k] = arr
    return scenario._replace(params=p._replace(**new))
