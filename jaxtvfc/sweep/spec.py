r"""Sweep specs: a TOML file describing a family of variants of one scenario.

A spec names a base scenario, fixed overrides (``[sweep.set]``) and axes: ``[[sweep.grid]]``
(Cartesian product), ``[[sweep.zip]]`` (keys varied together, crossed with the grid) and
``[sweep.random]`` (n random variants, crossed with the grid). Every key is a scenario key
exactly as written in a scenario file (``gains.kappa_g``, ``attack[0].bias``,
``scenario.mode``; :mod:`jaxtvfc.sweep.keys`), so it is checked by the scenario declarations
(:mod:`jaxtvfc.params`, :class:`~jaxtvfc.config.Config`), never by a second table. See
``docs/sweep.md``.

The spec's own keys are declared once, in :data:`SWEEP_FIELDS`, :data:`GRID_FIELDS` and
:data:`ZIP_FIELDS` (name, reader, default): :func:`parse_spec` reads a document through them, so
every refusal names its place (``sweep.grid[0].key``, ``sweep.zip[1].values``,
``sweep.grid[1].values[3]``): unknown keys, empty axes, unequal zip lengths, wrong shapes or
types, non-finite numbers, and axis points that fail the scenario's own validation
(:func:`jaxtvfc.sweep.variants.check_points`). The variants are :mod:`jaxtvfc.sweep.variants`,
the plan :mod:`jaxtvfc.sweep.planner`.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
from pathlib import Path
from collections.abc import Callable
from typing import Any, Optional

import numpy as np

from jaxtvfc import stability, tables
from jaxtvfc.errors import ScenarioError, SweepError, did_you_mean
from jaxtvfc.metrics import Summary
from jaxtvfc.engine import NOISE_MODES  # the one vocabulary: common, independent, hash
from jaxtvfc.scenario import build_scenario, load_plugins, read_toml, resolve_plugin_paths
from jaxtvfc.sweep.keys import parse_key, parse_override, set_key
from jaxtvfc.sweep.spec_data import Axis, RandomAxis, SweepSpec
from jaxtvfc.sweep.variants import MAX_AXIS_POINTS, _check_points_count, check_counts, check_points, table_bytes
import jaxtvfc.sweep.store as store

__all__ = [
    "Axis",
    "RandomAxis",
    "SweepSpec",
    "SpecField",
    "SWEEP_FIELDS",
    "GRID_FIELDS",
    "ZIP_FIELDS",
    "DEFAULT_METRICS",
    "METRICS",
    "NOISE_MODES",
    "load_spec",
    "parse_spec",
    "parse_key",
    "set_key",
    "parse_override",
    "check_counts",
    "table_bytes",
    "MAX_AXIS_POINTS",
]


METRICS = tuple(f for f in Summary._fields if f in tables.SUMMARY_SCALARS or f in store.AGENT_METRICS) + \
    stability.SWEEP_COLUMNS
"""Metric names a spec may ask for (``metrics = [...]``), derived from
:class:`~jaxtvfc.metrics.Summary`: every per-scenario scalar (:data:`jaxtvfc.tables.SUMMARY_SCALARS`)
and the per-agent metrics a sweep table holds (:data:`jaxtvfc.sweep.store.AGENT_METRICS`), plus the
exact stability reference's host-side columns (:data:`jaxtvfc.stability.SWEEP_COLUMNS`)."""

DEFAULT_METRICS = ("restoration", "restoration_window", "modified_restoration", "time_to_recover", "min_index",
                   "recovered", "diverged", "detection_delay", "detected", "false_alarm_rate")
"""The metrics of a spec that names none: a selection of :data:`METRICS`, in this order, which
enters the spec hash and the table's column order; kept as it was so that existing run directories
resume and tables stay as they were (a metric added to ``Summary`` is there when asked for)."""
assert set(DEFAULT_METRICS) <= set(METRICS)

_DISTS = {"uniform": 2, "loguniform": 2, "normal": 2, "choice": None}  # distribution -> its number of arguments

def _check_finite(field: str, value) -> None:
    """Refuse NaN/inf anywhere inside a value (inf only where a scenario key allows it is
    accepted later by the scenario loader: here only NaN)."""
    if isinstance(value, float) and math.isnan(value):
        raise SweepError(field, "must be finite (no NaN)")
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_finite(f"{field}[{i}]", v)


def _int(field: str, value, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise SweepError(field, f"must be an integer >= {lo}, got {value!r}")
    return value


def _number(field: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
        raise SweepError(field, f"must be a finite number, got {value!r}")
    return float(value)


def _space(field: str, entry: dict) -> tuple[list, str]:
    """The values of one grid axis: ``values``, ``linspace``, ``logspace`` or ``range``."""
    given = [k for k in ("values", "linspace", "logspace", "range") if k in entry]
    if len(given) != 1:
        raise SweepError(field, f"give exactly one of values, linspace, logspace, range (got {given or 'none'})")
    how = given[0]
    if how == "range":  # integers: [start, stop) or [start, stop, step], as Python's range
        r = entry["range"]
        if (not isinstance(r, list) or len(r) not in (2, 3)
                or any(isinstance(v, bool) or not isinstance(v, int) for v in r)):
            raise SweepError(f"{field}.range", f"must be [start, stop] or [start, stop, step] integers, got {r!r}")
        if len(r) == 3 and r[2] == 0:
            raise SweepError(f"{field}.range", "step must not be 0")
        _check_points_count(f"{field}.range", len(range(*r)))
        values = list(range(*r))
        if not values:
            raise SweepError(f"{field}.range", f"{r!r} is empty")
        return values, "linear"
    if how == "values":
        values = entry["values"]
        if not isinstance(values, list) or not values:
            raise SweepError(f"{field}.values", "must be a non-empty list")
        for i, v in enumerate(values):
            _check_finite(f"{field}.values[{i}]", v)
        return values, "category" if any(isinstance(v, (str, list, bool)) for v in values) else "linear"
    spec = entry[how]
    if not isinstance(spec, list) or len(spec) != 3:
        raise SweepError(f"{field}.{how}", f"must be [lo, hi, n], got {spec!r}")
    lo, hi = _number(f"{field}.{how}[0]", spec[0]), _number(f"{field}.{how}[1]", spec[1])
    n = _int(f"{field}.{how}[2]", spec[2], 1)
    _check_points_count(f"{field}.{how}[2]", n)
    if how == "linspace":
        return [float(v) for v in np.linspace(lo, hi, n)], "linear"
    if lo <= 0 or hi <= 0:
        raise SweepError(f"{field}.logspace", f"bounds are values (not exponents) and must be > 0, got {spec!r}")
    return [float(v) for v in np.geomspace(lo, hi, n)], "log"


def _random_axis(table: dict, seed: int, field: str) -> RandomAxis:
    if not isinstance(table, dict):
        raise SweepError(field, "must be a table: n = ..., then key = { uniform = [lo, hi] }")
    if "n" not in table:
        raise SweepError(f"{field}.n", "required (the number of random variants)")
    n = _int(f"{field}.n", table["n"], 1)
    _check_points_count(f"{field}.n", n)
    dists = []
    for key, d in table.items():
        if key == "n":
            continue
        kf = f'{field}."{key}"'
        parse_key(key, kf)
        if not isinstance(d, dict) or len(d) != 1:
            raise SweepError(kf, f"must be one distribution {{ {' | '.join(_DISTS)} = [...] }}, got {d!r}")
        (kind, args), = d.items()
        if kind not in _DISTS:
            raise SweepError(f"{kf}.{kind}", f"unknown distribution{did_you_mean(kind, _DISTS)}; "
                             f"allowed: {', '.join(_DISTS)}")
        if not isinstance(args, list) or not args or (_DISTS[kind] and len(args) != _DISTS[kind]):
            raise SweepError(f"{kf}.{kind}", f"needs {'a non-empty list' if kind == 'choice' else '[a, b]'}, got {args!r}")
        if kind != "choice":
            a, b = (_number(f"{kf}.{kind}[{i}]", v) for i, v in enumerate(args))
            if kind in ("uniform", "loguniform") and not a < b:
                raise SweepError(f"{kf}.{kind}", f"needs lo < hi, got {args!r}")
            if kind == "loguniform" and a <= 0:
                raise SweepError(f"{kf}.{kind}", f"needs lo > 0, got {args!r}")
            if kind == "normal" and b <= 0:
                raise SweepError(f"{kf}.{kind}", f"needs a standard deviation > 0, got {args!r}")
        else:
            for i, v in enumerate(args):
                _check_finite(f"{kf}.choice[{i}]", v)
        dists.append((key, kind, tuple(args)))
    if not dists:
        raise SweepError(field, "names no key to draw")
    rng = np.random.default_rng([seed, 0x5EED])  # independent of the noise streams
    cols = []
    for _key, kind, args in dists:
        if kind == "uniform":
            cols.append([float(v) for v in rng.uniform(args[0], args[1], n)])
        elif kind == "loguniform":
            cols.append([float(v) for v in np.exp(rng.uniform(math.log(args[0]), math.log(args[1]), n))])
        elif kind == "normal":
            cols.append([float(v) for v in rng.normal(args[0], args[1], n)])
        else:
            cols.append([args[i] for i in rng.integers(0, len(args), n)])
    points = tuple(zip(*cols))
    return RandomAxis("random", tuple(k for k, _, _ in dists), points, field, "linear", tuple(dists))



# --- the spec's keys, declared ---------------------------------------------------------------------

_REQUIRED = object()


@dataclasses.dataclass(frozen=True)
class SpecField:
    """One key of a spec table.

    Attributes:
        name: the key.
        read: ``(place, value, done) -> value``: checks the value found at ``place`` (its spec
            location, for messages) and returns it as the spec holds it; ``done`` holds the keys of
            the table read before it.
        default: the value of an absent key (``_REQUIRED``: refused as "required"; ``None``: absent).
        doc: one line of meaning.
    """

    name: str
    read: Callable[[str, Any, dict], Any]
    default: Any = None
    doc: str = ""


def read_table(place: str, table: Any, fields: tuple[SpecField, ...], shape: str) -> dict:
    """Read ``table`` through its declared ``fields``: unknown keys refused (with the closest
    name), required ones demanded, each value read at ``place.key``.

    Raises:
        SweepError: naming the place of the first offending key.
    """
    if not isinstance(table, dict):
        raise SweepError(place, f"must be a table {shape}")
    names = tuple(f.name for f in fields)
    for k in table:
        if k not in names:
            raise SweepError(f"{place}.{k}", f"unknown key{did_you_mean(k, names)}; allowed: {', '.join(names)}")
    out: dict[str, Any] = {}
    for f in fields:
        if f.name in table:
            out[f.name] = f.read(f"{place}.{f.name}", table[f.name], out)
        elif f.default is _REQUIRED:
            raise SweepError(f"{place}.{f.name}", "required")
        else:
            out[f.name] = f.default() if callable(f.default) else f.default
    return out


def _int_at_least(lo: int):
    return lambda place, value, done: _int(place, value, lo)


def _name(place, value, done):
    if not isinstance(value, str) or not re.match(r"^[A-Za-z0-9_.\-]+$", value):
        raise SweepError(place, f"must be a plain name (letters, digits, _ . -), got {value!r}")
    return value


def _text(place, value, done):
    if not isinstance(value, str):
        raise SweepError(place, "must be a string")
    return value


def _base_path(place, value, done):
    if not isinstance(value, str):
        raise SweepError(place, f"must be a path to a scenario file, got {value!r}")
    return value


def _noise(place, value, done):
    if value not in NOISE_MODES:
        raise SweepError(place, f"unknown mode {value!r}; allowed: {', '.join(NOISE_MODES)}")
    return value


def _metrics(place, value, done):
    if not isinstance(value, list) or not value:
        raise SweepError(place, f"must be a non-empty list of metric names: {', '.join(METRICS)}")
    for i, m in enumerate(value):
        if m not in METRICS:
            raise SweepError(f"{place}[{i}]", f"unknown metric {m!r}{did_you_mean(m, METRICS)}; "
                             f"allowed: {', '.join(METRICS)}")
    return tuple(value)


def _set(place, value, done):
    if not isinstance(value, dict):
        raise SweepError(place, 'must be a table of "key" = value')
    for key, v in value.items():
        parse_key(key, f'{place}."{key}"')
        _check_finite(f'{place}."{key}"', v)
    return dict(value)


def _key(place, value, done):
    parse_key(value, place)
    return value


def _space_of(how: str):
    return lambda place, value, done: _space(place.rsplit(".", 1)[0], {how: value})


def _list_of(fields: tuple, kind: str, shape: str, axis: Callable):
    def read(place, value, done):
        if not isinstance(value, list):
            raise SweepError(place, f"must be a list of [[sweep.{kind}]] tables")
        return [axis(f"{place}[{i}]", read_table(f"{place}[{i}]", e, fields, shape)) for i, e in enumerate(value)]

    return read


def _zip_keys(place, value, done):
    if not isinstance(value, list) or not value:
        raise SweepError(place, "must be a non-empty list of scenario keys")
    for j, key in enumerate(value):
        parse_key(key, f"{place}[{j}]")
    return value


def _zip_values(place, value, done):
    keys = done.get("keys")
    if not isinstance(value, list) or not value:
        raise SweepError(place, "must be a non-empty list (one row of values per point)")
    for j, row in enumerate(value):
        if not isinstance(row, list) or len(row) != len(keys or ()):
            raise SweepError(f"{place}[{j}]", f"must list one value per key ({len(keys or ())}), got {row!r}")
        _check_finite(f"{place}[{j}]", row)
    return value


_SPACES = ("values", "linspace", "logspace", "range")

GRID_FIELDS = (
    SpecField("key", _key, _REQUIRED, "the scenario key"),
    *(SpecField(how, _space_of(how), None, "its values (exactly one of values, linspace, logspace, range)")
      for how in _SPACES),
)
"""The keys of one ``[[sweep.grid]]`` table."""

ZIP_FIELDS = (
    SpecField("keys", _zip_keys, None, "the scenario keys varied together"),
    SpecField("values", _zip_values, None, "one row of values per point, one value per key"),
)
"""The keys of one ``[[sweep.zip]]`` table."""


def _grid_axis(place: str, entry: dict) -> "Axis":
    given = [how for how in _SPACES if entry[how] is not None]
    if len(given) != 1:
        raise SweepError(place, f"give exactly one of values, linspace, logspace, range (got {given or 'none'})")
    values, scale = entry[given[0]]
    return Axis("grid", (entry["key"],), tuple((v,) for v in values), place, scale)


def _zip_axis(place: str, entry: dict) -> "Axis":
    keys = entry["keys"] if entry["keys"] is not None else _zip_keys(f"{place}.keys", None, entry)
    values = entry["values"] if entry["values"] is not None else _zip_values(f"{place}.values", None, entry)
    return Axis("zip", tuple(keys), tuple(tuple(r) for r in values), place, "category")


SWEEP_FIELDS = (
    SpecField("name", _name, None, "the sweep's name (default: the file's stem)"),
    SpecField("description", _text, "", "free text"),
    SpecField("base", _base_path, None, "the base scenario file, relative to the spec (or an inline [base])"),
    SpecField("seeds", _int_at_least(1), 1, "Monte Carlo noise draws per variant"),
    SpecField("seed", _int_at_least(0), 0, "master seed"),
    SpecField("noise", _noise, "common", "noise mode (jaxtvfc.noise.NOISE_MODES)"),
    SpecField("metrics", _metrics, lambda: DEFAULT_METRICS, "metric names to keep"),
    SpecField("set", _set, dict, "fixed overrides: key -> value"),
    SpecField("grid", _list_of(GRID_FIELDS, "grid", "{key, values | linspace | logspace}", _grid_axis), list,
              "grid axes"),
    SpecField("zip", _list_of(ZIP_FIELDS, "zip", "{keys, values}", _zip_axis), list, "zip axes"),
    SpecField("random", lambda place, value, done: _random_axis(value, done["seed"], place), None,
              "n random variants: key = { uniform | loguniform | normal | choice = [...] }"),
)
"""The keys of the ``[sweep]`` table."""


def _base_scenario(sw: dict, doc: dict, root: Optional[Path]) -> tuple[dict, Optional[Path]]:
    """The base scenario document: a file (relative to the spec) or an inline [base] table, not both."""
    if sw["base"] is not None and "base" in doc:
        raise SweepError("sweep.base", "give the base scenario either as a file (sweep.base) or inline ([base]), not both")
    if sw["base"] is None:
        base = doc.get("base", {})
        if not isinstance(base, dict):
            raise SweepError("base", "must be a table (an inline scenario)")
        return copy.deepcopy(base), None
    base_path = Path(sw["base"])
    if not base_path.is_absolute():
        base_path = (root or Path.cwd()) / base_path
    try:
        base, _ = read_toml(base_path)
    except ScenarioError as err:
        raise SweepError("sweep.base", f"{err.field}: {err.message}") from None
    return copy.deepcopy(base), base_path


def _claim_keys(sw: dict) -> None:
    """Each scenario key is swept by one axis and not also fixed in ``sweep.set``."""
    seen: dict[str, str] = {}
    axes = [*sw["grid"], *sw["zip"], *([sw["random"]] if sw["random"] is not None else [])]
    for axis in axes:
        for key in axis.keys:
            if key in seen:
                raise SweepError(axis.field, f"{key!r} is already swept by {seen[key]}")
            if key in sw["set"]:
                raise SweepError(axis.field, f"{key!r} is also fixed in sweep.set")
            seen[key] = axis.field


def parse_spec(doc: dict, root: Optional[Path] = None, name: str = "sweep", text: str = "") -> SweepSpec:
    """Check a parsed spec document and return a :class:`SweepSpec` (see the module docstring).

    Args:
        doc: the parsed TOML (``{"sweep": {...}}``, optionally ``{"base": {...}}`` inline).
        root: directory that a relative ``sweep.base`` path is resolved against.
        name: default name (the file's stem).
        text: the file's text (kept for ``spec.toml`` and the hash).

    Raises:
        SweepError: naming the first offending key.
    """
    if not isinstance(doc, dict):
        raise SweepError("<root>", "a sweep spec must be a table")
    for key in doc:
        if key not in ("sweep", "base", "plugins"):
            raise SweepError(key, f"unknown section{did_you_mean(key, ('sweep', 'base'))}; allowed: sweep, base, plugins")
    if "plugins" in doc:  # plug-in modules (jaxtvfc.extend), loaded before the base scenario is read
        doc = resolve_plugin_paths(doc, root)
        try:
            load_plugins(doc["plugins"])
        except ScenarioError as err:
            raise SweepError(err.field, err.message) from None
    if not isinstance(doc.get("sweep"), dict):
        raise SweepError("sweep", "required: a [sweep] table")
    sw = read_table("sweep", doc["sweep"], SWEEP_FIELDS, "")
    base, base_path = _base_scenario(sw, doc, root)
    try:
        base_sc = build_scenario(copy.deepcopy(base))
    except ScenarioError as err:
        raise SweepError(f"base.{err.field}" if base_path is None else "sweep.base",
                         f"{err.field}: {err.message}" if base_path is not None else err.message) from None
    _claim_keys(sw)
    axes = (*sw["grid"], *sw["zip"], *([sw["random"]] if sw["random"] is not None else []))
    spec = SweepSpec(sw["name"] or name, sw["description"], base, base_path, sw["seeds"], sw["seed"], sw["noise"],
                     tuple(sw["metrics"]), sw["set"], axes, text)
    check_counts(spec, n_agents=base_sc.config.n_agents)  # from the counts, before any variant is built
    check_points(spec)
    return spec


def load_spec(path) -> SweepSpec:
    """Read and check a sweep spec file.

    Raises:
        SweepError: unreadable file, TOML syntax error, or any invalid key or value.
    """
    p = Path(path)
    doc, text = read_toml(p, "sweep spec", SweepError)
    return parse_spec(doc, p.parent, p.stem, text)
