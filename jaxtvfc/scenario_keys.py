"""The scenario-file schema: every key a scenario file may hold, declared once, and its readers.

The dynamic numbers are declared in :class:`~jaxtvfc.params.Params` (their annotations), the static
structure in :class:`~jaxtvfc.config.Config` (its field metadata), and the few keys that only steer
the loader (a graph builder's options, the attacked agent, a period instead of a rate, ...) in
:data:`INPUT_KEYS` here. :data:`SCHEMA` (section -> key -> declaration) is derived from them, a
loaded plug-in's numbers join it (:func:`add_plugin_keys`); the readers (``_read`` and its forms)
read one file value as its declaration says; :func:`schema_markdown` / :func:`render_docs` write
the tables of ``docs/scenario.md`` from the same declarations
(``python -m jaxtvfc._schema_doc docs/scenario.md``). :mod:`jaxtvfc.scenario` builds scenarios
with them.
"""

from __future__ import annotations

import contextlib
import math
from typing import Any, Optional

import numpy as np

import jaxtvfc.attacks as attacks
import jaxtvfc.trajectories as trajectories
from jaxtvfc.config import Config, Mode, Trajectory
from jaxtvfc.errors import ScenarioError, did_you_mean
from jaxtvfc.params import DECLS, DEFAULT_PERIOD, FORMS, Decl, check_plain

__all__ = ["INPUT_KEYS", "KEYFRAME_KEYS", "SCHEMA", "add_plugin_keys", "toml_key", "schema_markdown", "render_docs"]


_GRAPH_KINDS = ("ring", "path", "star", "complete", "ring_with_chords", "knn", "random", "geometric", "explicit")
_PAIRS = "list of `[i, j]` (1-based)"

INPUT_KEYS: dict[str, Decl] = {
    d.key: d
    for d in (
        Decl("scenario.name", (), None, "identifier used in outputs", form="derived", type_doc="string",
             default_doc="the file name's stem"),
        Decl("scenario.description", (), "", "free text", form="derived", type_doc="string", default_doc='`""`'),
        Decl("scenario.seed", (), 0, "default noise seed", form="int", lo=0),
        Decl("graph.kind", (), "ring_with_chords", "builder", form="derived",
             type_doc=" \\| ".join(f"`{k}`" for k in _GRAPH_KINDS), default_doc="`ring_with_chords`"),
        Decl("graph.chords", (), None,
             "`ring_with_chords`: extra edges on top of the ring 1-2-...-N-1; for N < 6 the default keeps only "
             "the chords within 1..N (chords you write must all be in range)", form="derived", type_doc=_PAIRS,
             default_doc="`[[2, 6], [3, 5]]`"),
        Decl("graph.center", (), 1, "`star`: the hub", form="derived", type_doc="agent number"),
        Decl("graph.k", (), 2, "`knn`: each agent is joined to its k nearest neighbours in the *first formation "
             "keyframe*, then symmetrised", form="int", lo=1, type_doc="int in 1..N-1"),
        Decl("graph.p", (), 0.5, "`random`: Erdős–Rényi edge probability; redrawn until connected",
             lo=0.0, hi=1.0, lo_open=True),
        Decl("graph.radius", (), None, "`geometric`: agents placed uniformly in the unit square (seeded by "
             "`graph.seed`) are joined when at most this far apart; redrawn until connected", form="derived",
             type_doc="number in (0, 1.5]", default_doc="`2 sqrt(ln N / (π N))` (twice the connectivity threshold)"),
        Decl("graph.seed", (), 0, "`random`, `geometric`: graph seed (reproducible)", form="int", lo=0),
        Decl("trajectory.period", (), DEFAULT_PERIOD, "period; ω = 2π/period", unit="s", lo=0.0, lo_open=True),
        Decl("formation.size", (), 1.0, "scale of the named shapes", unit="m", lo=0.0, lo_open=True),
        Decl("attack[].kind", (), "custom",
             "which numbers the attack uses; each kind needs its own numbers non-neutral (see below)",
             form="derived", type_doc=" \\| ".join(f"`{k}`" for k in attacks.KINDS), default_doc="`custom`"),
        Decl("initial.offset", (), 0.0, "added to `x0` (default or given)", unit="m", form="vector"),
    )
}
"""Keys that steer the loader without being one Params leaf or Config field."""

KEYFRAME_KEYS: dict[str, Decl] = {
    d.name: d
    for d in (
        Decl("keyframe.shape", (), "hexagon", "named formation (ignored when `offsets` is given)", form="derived",
             type_doc=" \\| ".join(f"`{s}`" for s in trajectories.SHAPES), default_doc="`hexagon`"),
        Decl("keyframe.offsets", (), None, "explicit offsets, agent 1 first", unit="m", form="agent_array",
             default_doc=""),
        Decl("keyframe.size", (), None, "this keyframe's scale", unit="m", lo=0.0, lo_open=True,
             default_doc="`formation.size`"),
        Decl("keyframe.reach", (), None, "time the formation is reached", unit="s",
             default_doc="`0` for the first, else the previous keyframe's `leave`"),
        Decl("keyframe.leave", (), 1e9, "time it starts changing to the next", unit="s", allow_inf=True,
             default_doc="never", type_doc="number (`inf` allowed)"),
    )
}
"""Keys of one ``formation.keyframes`` table."""


def _all_decls() -> list[tuple[Optional[str], Decl]]:
    """(Params/Config field or None, declaration) for every file key, declaration order."""
    out: list[tuple[Optional[str], Decl]] = [(n, d) for n, d in Config.decls().items()]
    out += [(n, d) for n, d in DECLS.items()]
    out += [(None, d) for d in INPUT_KEYS.values()]
    return out


def _schema() -> dict[str, dict[str, Decl]]:
    order = ("scenario", "graph", "gains", "trajectory", "formation", "attack", "noise", "estimator",
             "tuning", "index", "metrics", "initial", "realism", "detector")
    schema: dict[str, dict[str, Decl]] = {s: {} for s in order}
    for _, d in _all_decls():
        if d.section == "plugins":
            continue  # Params.plugin_numbers: each plug-in number is its own key (add_plugin_keys)
        schema[d.section].setdefault(d.name, d)
    return schema


SCHEMA: dict[str, dict[str, Decl]] = _schema()
"""Section -> key -> declaration: every key a scenario file may hold (derived; a loaded plug-in's
numbers join their section, :func:`add_plugin_keys`)."""

_PLUGIN_KEYS: dict[str, str] = {}  # key -> the plug-in kind that declared it


def add_plugin_keys(kind: str, decls) -> None:
    """Add a plug-in kind's own numbers to :data:`SCHEMA` (called when it registers).

    Raises:
        ScenarioError: a key that another declaration already holds.
    """
    for d in decls:
        if d.section not in SCHEMA:
            raise ScenarioError(d.key, f"plug-in numbers live in [detector], [gains] or [[attack]], not [{d.section}]")
        owner = _PLUGIN_KEYS.get(d.key)
        if (d.name in SCHEMA[d.section] and owner is None) or (owner is not None and owner != kind):
            raise ScenarioError(d.key, f"is already declared{f' by the plug-in kind {owner!r}' if owner else ''}: "
                                "a plug-in number needs a key of its own")
    for d in decls:
        SCHEMA[d.section][d.name] = d
        _PLUGIN_KEYS[d.key] = kind


_TOML_FIELD: dict[str, str] = {n: d.key for n, d in _all_decls() if n is not None and "[]" not in d.key}


def toml_key(field: str) -> str:
    """The scenario-file key of a Params or Config field (the field itself if it has none)."""
    return _TOML_FIELD.get(field, field)


@contextlib.contextmanager
def _toml_fields(attack_tables: Optional[dict] = None):
    """Re-raise a Config/Params-level ScenarioError under its TOML key (from the declaration).

    ``attack_tables`` maps ``"attack[agent i]"`` (how :func:`~jaxtvfc.defaults.validate` names an
    agent's attack) to its table, ``"attack[q]"``.
    """
    try:
        yield
    except ScenarioError as err:
        head, dot, rest = err.field.partition(".")
        if attack_tables and dot and head in attack_tables:
            raise type(err)(f"{attack_tables[head]}.{rest}", err.message) from None
        if err.field not in _TOML_FIELD:
            raise
        raise type(err)(_TOML_FIELD[err.field], err.message) from None


# --- reading values as declared ------------------------------------------------------------------


def _check_keys(section: str, table: Any, allowed) -> None:
    if not isinstance(table, dict):
        raise ScenarioError(section, "must be a table")
    for key in table:
        if key not in allowed:
            raise ScenarioError(f"{section}.{key}", f"unknown key{did_you_mean(key, allowed)}; "
                               f"allowed: {', '.join(sorted(allowed))}")


def _num(field: str, value, decl: Optional[Decl] = None) -> float:
    """One number, checked against ``decl``'s bounds (or only for finiteness)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(field, f"must be a number, got {value!r}")
    v = float(value)
    if decl is None:
        if not math.isfinite(v):
            raise ScenarioError(field, f"must be finite, got {value!r}")
    else:
        decl.check_value(field, v)
    return v


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _vector(field: str, value, n: int, decl: Optional[Decl] = None) -> np.ndarray:
    if _is_num(value):
        return np.full(n, _num(field, value, decl))
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise ScenarioError(field, f"must be a number or a list of {n} numbers, got {value!r}")
    return np.array([_num(f"{field}[{i}]", v, decl) for i, v in enumerate(value)])


def _matrix(field: str, value, n: int, decl: Optional[Decl] = None) -> np.ndarray:
    """Scalar -> s I; list of n -> diag; n x n nested list -> matrix."""
    if _is_num(value):
        return _num(field, value, decl) * np.eye(n)
    if isinstance(value, (list, tuple)) and len(value) == n and all(_is_num(r) for r in value):
        return np.diag(_vector(field, value, n, decl))
    if (
        isinstance(value, (list, tuple))
        and len(value) == n
        and all(isinstance(r, (list, tuple)) and len(r) == n for r in value)
    ):
        return np.array([[_num(f"{field}[{i}][{j}]", v) for j, v in enumerate(r)] for i, r in enumerate(value)])
    raise ScenarioError(field, f"must be a scalar, a list of {n}, or an {n}x{n} matrix")


def _agent_matrix(field: str, value, N: int, n: int, decl: Decl) -> np.ndarray:
    """One matrix for every agent (scalar, n-vector, n x n) or a list of N such matrices."""
    if (
        isinstance(value, (list, tuple))
        and len(value) == N
        and all(isinstance(m, (list, tuple)) and m and isinstance(m[0], (list, tuple)) for m in value)
    ):
        return np.stack([_matrix(f"{field}[{i}]", m, n, decl) for i, m in enumerate(value)])
    if isinstance(value, (list, tuple)) and len(value) == N and N != n and all(_is_num(m) for m in value):
        return np.stack([_matrix(f"{field}[{i}]", m, n, decl) for i, m in enumerate(value)])
    try:
        m = _matrix(field, value, n, decl)
    except ScenarioError:
        raise ScenarioError(
            field,
            f"must be a scalar, a list of {n} (diagonal), an {n}x{n} matrix, or a list of {N} such "
            "matrices (one per agent)",
        ) from None
    return np.broadcast_to(m, (N, n, n)).copy()


def _agent_array(field: str, value, N: int, n: int) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != N or not all(
        isinstance(r, (list, tuple)) and len(r) == n for r in value
    ):
        shape = np.shape(value) if isinstance(value, (list, tuple)) else ()
        raise ScenarioError(field, f"must be an {N} x {n} array, got shape {shape}")
    return np.array([[_num(f"{field}[{i}][{j}]", v) for j, v in enumerate(r)] for i, r in enumerate(value)])


def _read(field: str, decl: Decl, value, N: int, n: int):
    """A file value read as its declaration's form says."""
    form = decl.form
    if form in ("number", "attack") and decl.shape in ((), ("N",)):
        return _num(field, value, decl)
    if form == "vector" or (form == "attack" and decl.shape == ("N", "n")):
        return _vector(field, value, n, decl)
    if form == "agents":
        if _is_num(value):
            return np.full(N, _num(field, value, decl))
        if not isinstance(value, (list, tuple)) or len(value) != N:
            raise ScenarioError(field, f"must be a number or a list of {N} numbers (one per agent), got {value!r}")
        return np.array([_num(f"{field}[{i}]", v, decl) for i, v in enumerate(value)])
    if form == "matrix":
        return _matrix(field, value, n, decl)
    if form == "agent_matrix":
        return _agent_matrix(field, value, N, n, decl)
    if form == "agent_array":
        return _agent_array(field, value, N, n)
    if form == "pair":
        return _vector(field, value, 2, decl)
    if form in ("int", "bool"):
        check_plain(field, decl, value)
        return value
    raise AssertionError(f"no reader for form {form!r} ({field})")


def _agent_index(field: str, value, N: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= N:
        raise ScenarioError(field, f"must be an agent number in 1..{N}, got {value!r}")
    return value - 1


def _pairs(field: str, value, N: int):
    if not isinstance(value, (list, tuple)):
        raise ScenarioError(field, "must be a list of [i, j] pairs")
    out = []
    for e in value:
        if not isinstance(e, (list, tuple)) or len(e) != 2:
            raise ScenarioError(field, f"entry {e!r} is not an [i, j] pair")
        out.append((_agent_index(field, e[0], N), _agent_index(field, e[1], N)))
    return out


def _input(spec: dict, key: str):
    """A loader-only key's value (or its declared default), checked as declared."""
    decl = INPUT_KEYS[key]
    section, name = key.split(".", 1)
    value = spec.get(section, {}).get(name, decl.default)
    if decl.form != "derived":
        check_plain(key, decl, value)
    return value


# --- the schema as documentation -----------------------------------------------------------------


def _type_text(d: Decl) -> str:
    if d.type_doc is not None:
        return d.type_doc
    if d.form == "choice":
        enum_cls = Mode if d.key == "scenario.mode" else Trajectory
        return " \\| ".join(f"`{m.value}`" for m in enum_cls)
    bounds = d.bounds_text()
    base = {"number": "number", "int": "int", "bool": "bool", "attack": "number"}.get(d.form, FORMS[d.form])
    if d.allowed is not None:
        return bounds
    if not bounds:
        return base
    sep = ", " if d.form in ("agents", "matrix", "agent_matrix") else " "
    return f"{base}{sep}{bounds}" + (" (`inf` allowed)" if d.allow_inf and d.form == "number" else "")


def _default_text(d: Decl) -> str:
    if d.default_doc is not None:
        return d.default_doc
    v = d.default
    if isinstance(v, bool):
        return f"`{str(v).lower()}`"
    if isinstance(v, (tuple, list)):
        return "`[" + ", ".join(f"{x:g}" for x in v) + "]`"
    if isinstance(v, float):
        if math.isinf(v):
            return "`inf`"
        return "never" if v >= 1e9 else f"`{v:g}`".replace("e+0", "e").replace("e-0", "e-")
    if v is None:
        return ""
    return f"`{v}`"


def schema_markdown(section: str) -> str:
    """The Markdown table of one section's keys, generated from their declarations."""
    keys = KEYFRAME_KEYS if section == "keyframe" else SCHEMA[section]
    rows = ["| key | type | unit | default | meaning |", "|---|---|---|---|---|"]
    for name, d in keys.items():
        if d.key in _PLUGIN_KEYS:
            continue  # a loaded plug-in's numbers are documented by the plug-in (docs/extending.md)
        rows.append(f"| `{name}` | {_type_text(d)} | {d.unit} | {_default_text(d)} | {d.doc} |")
    return "\n".join(rows) + "\n"


def _doc_sections() -> list[str]:
    return list(SCHEMA) + ["keyframe"]


def render_docs(text: str) -> str:
    """``text`` (docs/scenario.md) with every ``<!-- schema:SECTION -->`` block regenerated."""
    out = text
    for section in _doc_sections():
        begin, end = f"<!-- schema:{section} -->\n", f"<!-- /schema:{section} -->"
        if begin not in out:
            raise ValueError(f"docs: no block {begin.strip()}")
        head, rest = out.split(begin, 1)
        _, tail = rest.split(end, 1)
        out = head + begin + schema_markdown(section) + end + tail
    return out
