r"""Sweep specs: a TOML file describing a family of variants of one scenario.

A spec names a base scenario, fixed overrides (``[sweep.set]``) and axes: ``[[sweep.grid]]``
(Cartesian product), ``[[sweep.zip]]`` (keys varied together, crossed with the grid) and
``[sweep.random]`` (n random variants, crossed with the grid). Every key is a scenario key
exactly as written in a scenario file (``gains.kappa_g``, ``attack[0].bias``,
``scenario.mode``), so it is checked by the scenario declarations (:mod:`jaxtvfc.params`,
:class:`~jaxtvfc.config.Config`), never by a second table. See ``docs/sweep.md``.

:func:`load_spec` parses and checks the file (unknown keys, empty axes, unequal zip lengths,
wrong shapes or types, non-finite numbers, values that fail the scenario's validation: each
refused naming the key, ``sweep.grid[1].values[3]``). :func:`plan` turns a spec into
:class:`Group`\ s: one per distinct static structure (Config), each with the batched Params of
its variants (only the leaves that vary carry a batch axis), ready for one compiled kernel.

Building a variant is *defined* as loading the base scenario document with the variant's keys
set (:func:`variant_document` + :func:`jaxtvfc.scenario.build_scenario`); :func:`plan` gets the
same numbers without building every variant, by building each axis point once and combining the
Params leaves each point changes (derived defaults included, e.g. ``tuning.kappa_g_max`` follows
``gains.kappa_g``). Where two axes touch the same leaf it falls back to building every variant of
the group, and it spot-checks assembled variants against full builds.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
import math
import re
import tomllib
from pathlib import Path
from typing import Any, Optional

import numpy as np

from jaxtvfc import graph, stability, tables
from jaxtvfc.config import Config
from jaxtvfc.errors import ScenarioError, SweepError, did_you_mean
from jaxtvfc.metrics import Summary
from jaxtvfc.engine import NOISE_MODES  # the one vocabulary: common, independent, hash
from jaxtvfc.params import Params
from jaxtvfc.scenario import KEYFRAME_KEYS, SCHEMA, Scenario, build_scenario, load_plugins, read_toml, resolve_plugin_paths
import jaxtvfc.sweep.store as store

__all__ = [
    "Axis",
    "RandomAxis",
    "SweepSpec",
    "Group",
    "Plan",
    "DEFAULT_METRICS",
    "METRICS",
    "NOISE_MODES",
    "load_spec",
    "parse_spec",
    "parse_key",
    "set_key",
    "variant_document",
    "plan",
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

MAX_AXIS_POINTS = 2000
"""Distinct points of a spec's axes (grid and zip values, random draws), all axes together. Each
point is built and checked as a scenario before the run (about 30 ms each on a 2-core CPU, twice:
the spec check and the plan), so this cap keeps a spec's planning near a minute whatever its
product; the variant count itself is limited by memory (:func:`check_counts`)."""

_SWEEP_KEYS = ("name", "description", "base", "seeds", "seed", "noise", "metrics", "set", "grid", "zip", "random")
_DISTS = {"uniform": 2, "loguniform": 2, "normal": 2, "choice": None}
_SEGMENT = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?$")


# --- dotted keys ---------------------------------------------------------------------------------


def parse_key(key: str, field: str, extra_sections: tuple[str, ...] = ()) -> list[tuple[str, Optional[int]]]:
    """Split a scenario key (``attack[0].bias``, ``formation.keyframes[1].shape``) into segments.

    ``extra_sections`` are named beside the scenario sections when the section is unknown (the
    ``sweep`` of a spec override, which the caller handles before this).

    Raises:
        SweepError: on ``field`` if the key is malformed or names no scenario key (with the
            closest allowed name: "did you mean").
    """
    if not isinstance(key, str) or not key:
        raise SweepError(field, f"must be a scenario key such as 'gains.kappa_g', got {key!r}")
    segs = []
    for part in key.split("."):
        m = _SEGMENT.match(part)
        if not m:
            raise SweepError(field, f"malformed key {key!r} (segments look like name or name[index])")
        segs.append((m.group(1), None if m.group(2) is None else int(m.group(2))))
    section, idx = segs[0]
    if section not in SCHEMA:
        allowed = (*SCHEMA, *extra_sections)
        raise SweepError(field, f"unknown section {section!r} in {key!r}{did_you_mean(section, allowed)}; "
                         f"allowed: {', '.join(allowed)}")
    if section == "attack":
        if idx is None:
            raise SweepError(field, f"attack keys name their table: 'attack[0].{segs[1][0] if len(segs) > 1 else 'delta'}'")
    elif idx is not None:
        raise SweepError(field, f"section {section!r} is not a list: drop the [{idx}]")
    if len(segs) < 2:
        raise SweepError(field, f"{key!r} names a section, not a key")
    name, sub = segs[1]
    if name not in SCHEMA[section]:
        raise SweepError(field, f"unknown key {key!r}{did_you_mean(name, SCHEMA[section], key.rsplit('.', 1)[0] + '.')}; allowed in "
                         f"[{section}]: {', '.join(SCHEMA[section])}")
    if section == "formation" and name == "keyframes" and sub is not None and len(segs) == 3:
        if segs[2][0] not in KEYFRAME_KEYS or segs[2][1] is not None:
            raise SweepError(field, f"unknown keyframe key in {key!r}{did_you_mean(segs[2][0], KEYFRAME_KEYS)}; "
                             f"allowed: {', '.join(KEYFRAME_KEYS)}")
    elif sub is not None or len(segs) > 2:
        raise SweepError(field, f"malformed key {key!r}")
    return segs


def set_key(doc: dict, key: str, value: Any, field: str = "key") -> None:
    """Set a scenario key in a parsed scenario document (in place).

    ``attack[q]`` must name an existing ``[[attack]]`` table of the base scenario; other sections
    are created as needed.
    """
    segs = parse_key(key, field)
    (section, idx), (name, sub) = segs[0], segs[1]
    if section == "attack":
        tables = doc.get("attack", [])
        if isinstance(tables, dict):
            tables = doc["attack"] = [tables]
        assert idx is not None
        if idx >= len(tables):
            raise SweepError(field, f"{key!r}: the base scenario has {len(tables)} [[attack]] table(s) (attack[0]..)")
        tables[idx][name] = value
        return
    table = doc.setdefault(section, {})
    if not isinstance(table, dict):
        raise SweepError(field, f"[{section}] of the base scenario is not a table")
    if sub is None:
        table[name] = value
        return
    kfs = table.get("keyframes", [{"shape": "hexagon", "reach": 0.0}])
    if sub >= len(kfs):
        raise SweepError(field, f"{key!r}: the base scenario has {len(kfs)} formation keyframe(s)")
    table["keyframes"] = kfs
    kfs[sub][segs[2][0]] = value


def parse_override(text: str, field: Optional[str] = None, extra_sections: tuple[str, ...] = ()) -> tuple[str, Any]:
    """``"gains.kappa_g=0.5"`` -> ``("gains.kappa_g", 0.5)`` (the value is parsed as TOML).

    Hydra-style dotted overrides for the command line; strings may be written bare
    (``scenario.mode=cl``). The key is checked like a spec key; the value is checked when the
    scenario is built. A Hydra multirun list (``gains.kappa_f=1,2``) is refused with the way to
    sweep it: an override sets one value.

    Raises:
        SweepError: not ``KEY=VALUE``, an unknown key, or a comma list.
    """
    if "=" not in text:
        raise SweepError(field or text, f"{text!r} is not KEY=VALUE (e.g. gains.kappa_g=0.5)")
    key, raw = text.split("=", 1)
    key = key.strip()
    parse_key(key, field or key or "override", extra_sections)
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # bare string (scenario.mode=cl)
        if "," in value:
            items = [v.strip() for v in value.split(",")]
            raise SweepError(key, f"{raw.strip()!r} is a comma list; an override sets one value (a list value is "
                             f"written in brackets: {key}=[{', '.join(items)}]). To sweep {key} over "
                             f"{', '.join(items)}, write a sweep spec with [[sweep.grid]] key = \"{key}\", "
                             f"values = [{', '.join(items)}] and run jaxtvfc sweep (docs/sweep.md)")
    return key, value


# --- the spec ------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Axis:
    """One axis of the variant product.

    Attributes:
        kind: ``"grid"`` or ``"zip"`` (or ``"random"``, see :class:`RandomAxis`).
        keys: the scenario keys it sets.
        points: one tuple of values (one per key) per point.
        field: its place in the spec (``sweep.grid[0]``), for messages.
        scale: ``"linear"``, ``"log"`` (a ``logspace`` axis) or ``"category"``.
    """

    kind: str
    keys: tuple[str, ...]
    points: tuple[tuple[Any, ...], ...]
    field: str
    scale: str = "linear"


@dataclasses.dataclass(frozen=True)
class RandomAxis(Axis):
    """``[sweep.random]``: n points drawn from per-key distributions (seeded by the spec's seed)."""

    dists: tuple[tuple[str, str, tuple], ...] = ()


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A parsed, checked sweep spec.

    Attributes:
        name: the sweep's name (default: the file's stem).
        description: free text.
        base: the base scenario document (parsed TOML), before ``set``.
        base_path: where it came from (``None`` for an inline ``[base]``).
        seeds: Monte Carlo noise draws per variant.
        seed: master seed.
        noise: one of :data:`jaxtvfc.noise.NOISE_MODES` (``"common"``, ``"independent"``, ``"hash"``).
        metrics: metric names to keep.
        set: fixed overrides ``key -> value``.
        axes: grid axes, then zip axes, then the random axis (row-major variant order).
        text: the spec file's text as given (hashed for resume).
    """

    name: str
    description: str
    base: dict
    base_path: Optional[Path]
    seeds: int
    seed: int
    noise: str
    metrics: tuple[str, ...]
    set: dict
    axes: tuple[Axis, ...]
    text: str = ""

    @property
    def keys(self) -> tuple[str, ...]:
        """Every swept key, in axis order."""
        return tuple(k for a in self.axes for k in a.keys)

    @property
    def n_variants(self) -> int:
        """Number of variants (product of the axis lengths)."""
        return math.prod(len(a.points) for a in self.axes) if self.axes else 1

    def resolved(self) -> dict:
        """The spec with every default filled in (``resolved.toml``), JSON/TOML-ready."""
        out: dict[str, Any] = dict(
            name=self.name, description=self.description, seeds=self.seeds, seed=self.seed,
            noise=self.noise, metrics=list(self.metrics), set=dict(self.set),
            grid=[], zip=[],
        )
        if self.base_path is not None:
            out["base"] = str(self.base_path)
        for a in self.axes:
            if isinstance(a, RandomAxis):
                out["random"] = {"n": len(a.points), **{k: {d: list(args)} for k, d, args in a.dists}}
            elif a.kind == "grid":
                out["grid"].append({"key": a.keys[0], "values": [p[0] for p in a.points]})
            else:
                out["zip"].append({"keys": list(a.keys), "values": [list(p) for p in a.points]})
        return {"sweep": out, "base": self.base}

    def digest(self) -> str:
        """A hash of what determines the results (the resolved spec and the base scenario).

        The base file's *path* is left out (its content is in): the same spec run from another
        working directory, or through another relative path, has the same hash.
        """
        doc = self.resolved()
        doc["sweep"].pop("base", None)
        blob = json.dumps(_jsonable(doc), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return repr(x)
    isoformat = getattr(x, "isoformat", None)  # TOML dates and times
    return isoformat() if callable(isoformat) else x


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


def _check_points_count(field: str, n: int) -> None:
    """Refuse an axis of more than :data:`MAX_AXIS_POINTS` points before its values exist."""
    if n > MAX_AXIS_POINTS:
        raise SweepError(field, f"{n:,} points is more than the {MAX_AXIS_POINTS:,} a spec's axes may hold in all "
                         "(each point is built and checked as a scenario before the run); use fewer values, or "
                         "[sweep.random] with n <= the cap over the box")


def table_bytes(rows: int, n_agents: int) -> int:
    """Host bytes of a sweep's table of ``rows`` rows at ``n_agents`` agents (the chunk frames,
    the assembled table and one copy while it is written): the count-only part of the memory
    model, known before any variant is built."""
    return rows * 8 * (24 + 2 * n_agents) * 3


def _max_agents(spec: "SweepSpec", base_agents: int) -> int:
    n = base_agents
    for a in spec.axes:
        for j, k in enumerate(a.keys):
            if k == "scenario.n_agents":
                n = max([n] + [int(p[j]) for p in a.points if isinstance(p[j], int) and not isinstance(p[j], bool)])
    v = spec.set.get("scenario.n_agents")
    return max(n, v) if isinstance(v, int) and not isinstance(v, bool) else n


def check_counts(spec: "SweepSpec", memory: Optional[int] = None, memory_field: str = "--memory",
                 n_agents: Optional[int] = None) -> None:
    """Size refusals from the counts alone (variants x draws, axis points), before any variant is
    built: called when a spec is read (against half the machine's available memory) and by
    :func:`jaxtvfc.sweep.run.run_sweep` / ``dry_run`` with the run's ``--memory``.

    Raises:
        SweepError: naming the setting to change (the largest axis, ``sweep.seeds`` or
            ``--memory``) and how many runs would fit.
    """
    from jaxtvfc import resources

    points = sum(len(a.points) for a in spec.axes)
    if points > MAX_AXIS_POINTS:
        big = max(spec.axes, key=lambda a: len(a.points))
        _check_points_count(big.field, points)
    V, D = spec.n_variants, spec.seeds
    rows = V * D
    n = _max_agents(spec, 6 if n_agents is None else n_agents)
    per_row = table_bytes(1, n) + 8 * (len(spec.axes) + 2)  # the table + the plan's point index
    need = rows * per_row
    budget = resources.memory_budget(memory)
    if need <= budget:
        return
    fit = max(budget // per_row, 0)
    product = " x ".join(f"{len(a.points):,}" for a in spec.axes) or "1"
    big = max(spec.axes, key=lambda a: len(a.points), default=None)
    where = "--memory" if memory is not None else "the memory budget (half of this machine's available memory)"
    hint = (f"use fewer draws (sweep.seeds = {D:,}) or fewer values" if D > 1 else "use fewer values") + (
        f" ({big.field} has {len(big.points):,})" if big is not None else "")
    field = "sweep.seeds" if D > 1 and D >= max((len(a.points) for a in spec.axes), default=1) else (
        big.field if big is not None else memory_field)
    raise SweepError(field, f"{product} variants x {D:,} draw(s) = {rows:,} runs: their table alone needs about "
                     f"{resources.format_size(need)}, more than {where} ({resources.format_size(budget)}); at most "
                     f"{fit:,} runs fit: {hint}, or split the sweep")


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
    sw = doc.get("sweep")
    if not isinstance(sw, dict):
        raise SweepError("sweep", "required: a [sweep] table")
    for key in sw:
        if key not in _SWEEP_KEYS:
            raise SweepError(f"sweep.{key}", f"unknown key{did_you_mean(key, _SWEEP_KEYS)}; "
                             f"allowed: {', '.join(_SWEEP_KEYS)}")
    # The base scenario: a file (relative to the spec) or an inline [base] table, not both.
    base_path = None
    if "base" in sw and "base" in doc:
        raise SweepError("sweep.base", "give the base scenario either as a file (sweep.base) or inline ([base]), not both")
    if "base" in sw:
        if not isinstance(sw["base"], str):
            raise SweepError("sweep.base", f"must be a path to a scenario file, got {sw['base']!r}")
        base_path = Path(sw["base"])
        if not base_path.is_absolute():
            base_path = (root or Path.cwd()) / base_path
        try:
            base, _ = read_toml(base_path)
        except ScenarioError as err:
            raise SweepError("sweep.base", f"{err.field}: {err.message}") from None
    else:
        base = doc.get("base", {})
        if not isinstance(base, dict):
            raise SweepError("base", "must be a table (an inline scenario)")
    base = copy.deepcopy(base)
    try:
        base_sc = build_scenario(copy.deepcopy(base))
    except ScenarioError as err:
        raise SweepError(f"base.{err.field}" if base_path is None else "sweep.base",
                         f"{err.field}: {err.message}" if base_path is not None else err.message) from None

    name = sw.get("name", name)
    if not isinstance(name, str) or not re.match(r"^[A-Za-z0-9_.\-]+$", name):
        raise SweepError("sweep.name", f"must be a plain name (letters, digits, _ . -), got {name!r}")
    description = sw.get("description", "")
    if not isinstance(description, str):
        raise SweepError("sweep.description", "must be a string")
    seeds = _int("sweep.seeds", sw.get("seeds", 1), 1)
    seed = _int("sweep.seed", sw.get("seed", 0), 0)
    noise = sw.get("noise", "common")
    if noise not in NOISE_MODES:
        raise SweepError("sweep.noise", f"unknown mode {noise!r}; allowed: {', '.join(NOISE_MODES)}")
    metrics = sw.get("metrics", list(DEFAULT_METRICS))
    if not isinstance(metrics, list) or not metrics:
        raise SweepError("sweep.metrics", f"must be a non-empty list of metric names: {', '.join(METRICS)}")
    for i, m in enumerate(metrics):
        if m not in METRICS:
            raise SweepError(f"sweep.metrics[{i}]", f"unknown metric {m!r}{did_you_mean(m, METRICS)}; "
                             f"allowed: {', '.join(METRICS)}")

    fixed = sw.get("set", {})
    if not isinstance(fixed, dict):
        raise SweepError("sweep.set", 'must be a table of "key" = value')
    for key, value in fixed.items():
        parse_key(key, f'sweep.set."{key}"')
        _check_finite(f'sweep.set."{key}"', value)

    axes: list[Axis] = []
    seen: dict[str, str] = {}

    def claim(key: str, field: str) -> None:
        if key in seen:
            raise SweepError(field, f"{key!r} is already swept by {seen[key]}")
        if key in fixed:
            raise SweepError(field, f"{key!r} is also fixed in sweep.set")
        seen[key] = field

    grid = sw.get("grid", [])
    if not isinstance(grid, list):
        raise SweepError("sweep.grid", "must be a list of [[sweep.grid]] tables")
    for i, entry in enumerate(grid):
        f = f"sweep.grid[{i}]"
        if not isinstance(entry, dict):
            raise SweepError(f, "must be a table {key, values | linspace | logspace}")
        for k in entry:
            if k not in ("key", "values", "linspace", "logspace", "range"):
                raise SweepError(f"{f}.{k}", f"unknown key{did_you_mean(k, ('key', 'values', 'linspace', 'logspace', 'range'))}; "
                                 "allowed: key, values, linspace, logspace, range")
        if "key" not in entry:
            raise SweepError(f"{f}.key", "required")
        parse_key(entry["key"], f"{f}.key")
        claim(entry["key"], f)
        values, scale = _space(f, entry)
        axes.append(Axis("grid", (entry["key"],), tuple((v,) for v in values), f, scale))

    zips = sw.get("zip", [])
    if not isinstance(zips, list):
        raise SweepError("sweep.zip", "must be a list of [[sweep.zip]] tables")
    for i, entry in enumerate(zips):
        f = f"sweep.zip[{i}]"
        if not isinstance(entry, dict):
            raise SweepError(f, "must be a table {keys, values}")
        for k in entry:
            if k not in ("keys", "values"):
                raise SweepError(f"{f}.{k}", f"unknown key{did_you_mean(k, ('keys', 'values'))}; allowed: keys, values")
        keys = entry.get("keys")
        if not isinstance(keys, list) or not keys:
            raise SweepError(f"{f}.keys", "must be a non-empty list of scenario keys")
        for j, key in enumerate(keys):
            parse_key(key, f"{f}.keys[{j}]")
            claim(key, f)
        values = entry.get("values")
        if not isinstance(values, list) or not values:
            raise SweepError(f"{f}.values", "must be a non-empty list (one row of values per point)")
        for j, row in enumerate(values):
            if not isinstance(row, list) or len(row) != len(keys):
                raise SweepError(f"{f}.values[{j}]", f"must list one value per key ({len(keys)}), got {row!r}")
            _check_finite(f"{f}.values[{j}]", row)
        axes.append(Axis("zip", tuple(keys), tuple(tuple(r) for r in values), f, "category"))

    if "random" in sw:
        ra = _random_axis(sw["random"], seed, "sweep.random")
        for key in ra.keys:
            claim(key, "sweep.random")
        axes.append(ra)

    spec = SweepSpec(name, description, base, base_path, seeds, seed, noise, tuple(metrics), dict(fixed),
                     tuple(axes), text)
    check_counts(spec, n_agents=base_sc.config.n_agents)  # from the counts, before any variant is built
    _check_points(spec)
    return spec


def load_spec(path) -> SweepSpec:
    """Read and check a sweep spec file.

    Raises:
        SweepError: unreadable file, TOML syntax error, or any invalid key or value.
    """
    p = Path(path)
    doc, text = read_toml(p, "sweep spec", SweepError)
    return parse_spec(doc, p.parent, p.stem, text)


# --- variants ------------------------------------------------------------------------------------


def _base_document(spec: SweepSpec) -> dict:
    doc = copy.deepcopy(spec.base)
    for key, value in spec.set.items():
        set_key(doc, key, copy.deepcopy(value), f'sweep.set."{key}"')
    return doc


def variant_document(spec: SweepSpec, point_index: tuple[int, ...]) -> dict:
    """The scenario document of one variant (base, ``set``, then one point of every axis)."""
    doc = _base_document(spec)
    for axis, p in zip(spec.axes, point_index):
        for key, value in zip(axis.keys, axis.points[p]):
            set_key(doc, key, copy.deepcopy(value), axis.field)
    return doc


def _build(doc: dict, field: str) -> Scenario:
    try:
        return build_scenario(doc, host=True)
    except ScenarioError as err:
        raise SweepError(field, f"{err.field}: {err.message}") from None


def _point_field(axis: Axis, p: int) -> str:
    if isinstance(axis, RandomAxis):
        return f"{axis.field}[{p}]"
    return f"{axis.field}.values[{p}]"


def _check_points(spec: SweepSpec) -> None:
    """Every axis point, on the base with ``set``, must build (errors name the point)."""
    base = _base_document(spec)
    try:
        build_scenario(copy.deepcopy(base), host=True)
    except ScenarioError as err:
        key = next((k for k in spec.set if k.split("[")[0].split(".")[0] == err.field.split("[")[0].split(".")[0]), None)
        raise SweepError(f'sweep.set."{key}"' if key else "sweep.set", f"{err.field}: {err.message}") from None
    for axis in spec.axes:
        if isinstance(axis, RandomAxis):
            continue  # drawn values: checked when the plan is built (vectorized bounds)
        for p, values in enumerate(axis.points):
            doc = copy.deepcopy(base)
            for key, value in zip(axis.keys, values):
                set_key(doc, key, copy.deepcopy(value), axis.field)
            _build(doc, _point_field(axis, p))


# --- the plan: groups of one Config ----------------------------------------------------------------


@dataclasses.dataclass
class Group:
    """Variants sharing one static structure: one compiled kernel.

    Attributes:
        index: group number (order of first appearance).
        config: the shared :class:`~jaxtvfc.config.Config`.
        variants: global variant indices, ``(B,)``.
        params: Params whose varying leaves carry a leading batch axis ``B`` (in ``varying``);
            the other leaves are the group's shared values.
        varying: names of the batched leaves.
        attack_leaves_only: whether only attack leaves vary (the attack-free twin is shared).
    """

    index: int
    config: Config
    variants: np.ndarray
    params: Params
    varying: tuple[str, ...]

    @property
    def size(self) -> int:
        """Number of variants in the group."""
        return int(self.variants.shape[0])


@dataclasses.dataclass
class Plan:
    """What a sweep runs: the groups and the variant table (one row per variant)."""

    spec: SweepSpec
    groups: list[Group]
    variants: Any  # pandas.DataFrame: variant, group, one column per swept key
    warnings: list[str] = dataclasses.field(default_factory=list)  # jaxtvfc run's sanity warnings, once each

    @property
    def n_variants(self) -> int:
        """Number of variants."""
        return self.spec.n_variants


def _leaf_diff(a: Params, b: Params) -> dict:
    """Leaves of ``b`` that differ from ``a`` (as NumPy arrays)."""
    out = {}
    for name in Params._fields:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        if x.shape != y.shape or not np.array_equal(x, y):
            out[name] = y
    return out


def _point_indices(spec: SweepSpec) -> np.ndarray:
    """(V, n_axes) point index of every variant, row-major over the axes."""
    lens = [len(a.points) for a in spec.axes]
    if not lens:
        return np.zeros((1, 0), dtype=np.int64)
    grids = np.meshgrid(*[np.arange(n) for n in lens], indexing="ij")
    return np.stack([g.reshape(-1) for g in grids], axis=1)


def _column(values: list) -> list:
    return [tuple(v) if isinstance(v, list) else v for v in values]


def plan(spec: SweepSpec, *, spot_checks: int = 3, max_builds: int = 20000) -> Plan:
    """Group the variants by static structure and assemble each group's batched Params.

    Args:
        spec: a checked spec.
        spot_checks: per group, this many variants (first, last, and random ones) are also built
            in full and compared with the assembled Params (a mismatch switches the group to full
            builds).
        max_builds: refuse a plan that would need more full scenario builds than this (each is
            ~10 ms), naming the axes that force them.

    Returns:
        :class:`Plan`.

    Raises:
        SweepError: a variant fails validation (naming its axis point), or the plan is too large.
    """
    import pandas as pd

    base_doc = _base_document(spec)
    base = build_scenario(copy.deepcopy(base_doc), host=True)
    idx = _point_indices(spec)
    V = idx.shape[0]

    # Which axes change the structure? (Config differs for some point.)
    point_sc: dict[tuple[int, int], Scenario] = {}

    def point_scenario(a: int, p: int, on: dict) -> Scenario:
        doc = copy.deepcopy(on)
        axis = spec.axes[a]
        for key, value in zip(axis.keys, axis.points[p]):
            set_key(doc, key, copy.deepcopy(value), axis.field)
        return _build(doc, _point_field(axis, p))

    structural = []
    for a, axis in enumerate(spec.axes):
        if isinstance(axis, RandomAxis):
            probe = point_scenario(a, 0, base_doc)
            if probe.config != base.config:
                structural.append(a)
            continue
        for p in range(len(axis.points)):
            sc = point_scenario(a, p, base_doc)
            point_sc[(a, p)] = sc
            if sc.config != base.config:
                structural.append(a)
                break
    numeric = [a for a in range(len(spec.axes)) if a not in structural]
    n_struct_builds = math.prod(len(spec.axes[a].points) for a in structural) if structural else 1
    if any(isinstance(spec.axes[a], RandomAxis) for a in structural) and n_struct_builds > max_builds:
        raise SweepError("sweep.random", f"the random keys change the static structure: {n_struct_builds} "
                         f"compiled groups is more than {max_builds}")

    # One group per combination of structural points (merged when two give the same Config).
    groups: list[Group] = []
    by_config: dict[Config, int] = {}
    group_of = np.zeros(V, dtype=np.int64)
    struct_keys = idx[:, structural] if structural else np.zeros((V, 0), dtype=np.int64)
    combos = {tuple(r) for r in struct_keys.tolist()}
    members: dict[Config, list[np.ndarray]] = {}
    combo_doc: dict[Config, dict] = {}
    combo_base: dict[Config, Scenario] = {}
    built = []
    for combo in sorted(combos):
        doc = copy.deepcopy(base_doc)
        for a, p in zip(structural, combo):
            axis = spec.axes[a]
            for key, value in zip(axis.keys, axis.points[p]):
                set_key(doc, key, copy.deepcopy(value), axis.field)
        field = ", ".join(_point_field(spec.axes[a], p) for a, p in zip(structural, combo)) or "sweep"
        sc = _build(doc, field)
        rows = np.nonzero((struct_keys == np.asarray(combo)).all(axis=1))[0] if structural else np.arange(V)
        built.append((doc, sc, rows))
    # Topology as data: combos whose Configs differ only in the edge set share one group on the
    # complete graph of their N, each variant's own edges weighted, the others at 0 (absent).
    to_mask = _topology_merge([sc.config for _, sc, _ in built])
    masked: set[Config] = set()  # the merged groups' Configs
    known: dict[int, Params] = {}  # variant -> its masked Params, when a combo is the whole variant
    for doc, sc, rows in built:
        if sc.config in to_mask:
            sc = _as_masked(sc)
            masked.add(sc.config)
            if not numeric:
                known.update((int(r), sc.params) for r in rows)
        members.setdefault(sc.config, []).append(rows)
        combo_doc.setdefault(sc.config, doc)
        combo_base.setdefault(sc.config, sc)

    builds = 0
    rng = np.random.default_rng(spec.seed)
    sanity: dict[str, list] = {}  # field -> [first message, its variant, variants warned]
    for cfg, row_lists in members.items():
        rows = np.sort(np.concatenate(row_lists))
        g_index = len(groups)
        by_config[cfg] = g_index
        group_of[rows] = g_index
        # Assemble from per-point leaf differences relative to the group's base.
        g_doc = combo_doc[cfg]
        g_base = combo_base[cfg]
        diffs: dict[int, list[dict]] = {}
        touched: dict[int, set] = {}
        full = len(row_lists) > 1  # merged structural combos: build each variant
        by_value = False  # a random axis filled by value (_identity_diffs): more spot checks
        for a in numeric:
            axis = spec.axes[a]
            fast = _identity_diffs(axis, cfg, g_base, lambda p: point_scenario(a, p, g_doc))
            if fast is not None:
                lst, n_probes = fast
                by_value = True
                builds += n_probes
                diffs[a] = lst
                touched[a] = set().union(*[set(d) for d in lst])
                continue
            lst = []
            for p in range(len(axis.points)):
                if not structural and (a, p) in point_sc:
                    sc = point_sc[(a, p)]
                else:
                    sc = point_scenario(a, p, g_doc)
                    builds += 1
                if sc.config != cfg:
                    full = True
                lst.append(_leaf_diff(g_base.params, sc.params))
            diffs[a] = lst
            touched[a] = set().union(*[set(d) for d in lst])
        for a, b in itertools.combinations(numeric, 2):
            if touched[a] & touched[b]:
                full = True
        leaves = {name: np.asarray(getattr(g_base.params, name)) for name in Params._fields}
        varying = sorted(set().union(*touched.values())) if touched else []
        B = rows.shape[0]
        if full:
            if B > max_builds:
                raise SweepError(
                    "sweep", f"group {g_index} needs {B} full scenario builds (axes touching the same numbers: "
                    f"{', '.join(spec.axes[a].field for a in numeric)}); more than {max_builds}")
            if cfg in masked and not numeric:  # every variant is one structural combo, built above
                batched = _stack_varying([known[int(r)] for r in rows], g_base.params)
            else:
                batched = _build_each(spec, idx[rows], g_base.params, masked=cfg in masked)
                builds += B
        else:
            batched = {}
            for name in varying:  # one axis touches each leaf (else ``full``): gather its points' values
                a = next(a for a in numeric if name in touched[a])
                vals = np.stack([d.get(name, leaves[name]) for d in diffs[a]])
                batched[name] = vals[idx[rows, a]]
            # Insurance: a few variants built in full must equal the assembled ones.
            n_checks = max(spot_checks, 8) if by_value else spot_checks
            checks = sorted({0, B - 1} | set(rng.integers(0, B, max(0, n_checks - 2)).tolist()))
            for r in checks[:n_checks]:
                sc = build_scenario(variant_document(spec, tuple(int(i) for i in idx[rows[r]])), host=True)
                builds += 1
                got = {n: (batched[n][r] if n in batched else leaves[n]) for n in Params._fields}
                if sc.config != cfg or any(not np.array_equal(np.asarray(getattr(sc.params, n)), got[n])
                                           for n in Params._fields):
                    batched = _build_each(spec, idx[rows], g_base.params)
                    builds += B
                    break
        varying = tuple(sorted(batched))
        import jax.numpy as jnp

        dtype = g_base.params.x0.dtype
        params = Params(**{n: jnp.asarray(batched[n] if n in batched else leaves[n], dtype) for n in Params._fields})
        _validate_batch(cfg, params, varying, rows, spec, idx)
        for w in _sanity_group(cfg, params, rows, spec, idx, g_doc):
            total = sanity.setdefault(w.field, [w.message, int(rows[w.row]), 0])
            total[2] += w.count
        groups.append(Group(g_index, cfg, rows, params, varying))

    table = {"variant": np.arange(V), "group": group_of}
    for a, axis in enumerate(spec.axes):
        for j, key in enumerate(axis.keys):
            table[key] = _column([axis.points[p][j] for p in idx[:, a]])
    if masked or len({g.config.edges for g in groups}) > 1 or any("edge_weights" in g.varying for g in groups):
        table.update(_topology_columns(groups, V))
    warnings = [msg if V == 1 else f"{msg} (in {n:,} of {V:,} variants; the first: {_variant_label(spec, idx, v)})"
                for msg, v, n in sanity.values()]
    return Plan(spec, groups, pd.DataFrame(table), warnings)


# Leaves a random key may fill by value without a scenario build per point: elementwise bounds
# only (the batch's vectorized check covers them), no definiteness, ordering, connectivity or
# attack-structure rule.
_NOT_BY_VALUE = frozenset({"edge_weights", "formation_times", "formation_offsets", "traj_times", "traj_waypoints",
                           "attack_walk_intensity", "attack_stealth_target", "attack_on"})
_MIN_POINTS_BY_VALUE = 16  # fewer random points: build each (it costs less than the probes' bookkeeping)


def _identity_diffs(axis: Axis, cfg: Config, g_base: Scenario, build) -> Optional[tuple[list[dict], int]]:
    """Per-point leaf differences of a random axis whose keys are copied into leaves unchanged.

    A random axis of thousands of draws would otherwise build a scenario per draw. Probes (the
    first two points and, per key, the points of its smallest and largest value) are built in
    full; when, at every probe, every element a key touches holds exactly that key's value (in
    the leaves' dtype) and every other element is the same, the key is a plain copy: each
    point's differences are written from its values. Anything else (a derived number such as
    ``det_threshold`` from ``det_alpha``, a ``max`` that a low draw does not reach, a matrix or an
    ordering rule) returns ``None``, and the caller builds every point. The plan's vectorized
    bound check and its spot checks of whole variants still apply.

    Returns:
        ``(diffs, probes built)`` or ``None``.
    """
    from jaxtvfc.params import DECLS

    n = len(axis.points)
    if not isinstance(axis, RandomAxis) or n < _MIN_POINTS_BY_VALUE:
        return None
    try:
        cols = [np.asarray([pt[k] for pt in axis.points], dtype=float) for k in range(len(axis.keys))]
    except (TypeError, ValueError):
        return None  # a non-numeric choice (a list, a name): build each
    if any(c.ndim != 1 for c in cols):
        return None
    probes = sorted({0, 1} | {int(np.argmin(c)) for c in cols} | {int(np.argmax(c)) for c in cols})
    if any(len(np.unique(c[probes])) < 2 for c in cols):
        return None  # a key that does not change across the probes cannot be traced to its elements
    scs = [build(p) for p in probes]
    if any(sc.config != cfg for sc in scs):
        return None
    base = {name: np.asarray(getattr(g_base.params, name)) for name in Params._fields}
    got = [{name: np.asarray(getattr(sc.params, name)) for name in Params._fields} for sc in scs]
    where: dict[str, list[np.ndarray]] = {}  # leaf -> per key, the flat elements holding its value
    for name in Params._fields:
        stack = np.stack([g[name].reshape(-1) for g in got])  # (probes, size)
        if np.array_equal(stack, np.broadcast_to(base[name].reshape(-1), stack.shape)):
            continue  # untouched by the axis
        if name in _NOT_BY_VALUE or DECLS[name].form in ("matrix", "agent_matrix", "derived"):
            return None
        vals = [np.asarray(c[probes], stack.dtype)[:, None] for c in cols]
        hit = [np.all(stack == v, axis=0) for v in vals]  # (size,) per key
        owned = np.sum(hit, axis=0)
        if np.any(owned > 1):
            return None  # two keys with the same values: ambiguous
        rest = owned == 0
        if not np.all(stack[:, rest] == stack[:1, rest]):
            return None  # an element moves without equalling a key: derived, not copied
        if not np.array_equal(stack[0, rest], base[name].reshape(-1)[rest]):
            return None
        where[name] = hit
    if not where:
        return None
    diffs = []
    for p in range(n):
        d = {}
        for name, hit in where.items():
            flat = base[name].reshape(-1).copy()
            for k, mask in enumerate(hit):
                flat[mask] = cols[k][p]
            d[name] = flat.reshape(base[name].shape)
        diffs.append(d)
    return diffs, len(probes)


def _variant_label(spec: SweepSpec, idx: np.ndarray, v: int) -> str:
    """``variant 3 (attack[0].t_start = 100.0, gains.kappa_g = 0.5)``: a variant and its keys."""
    keys = [f"{k} = {a.points[idx[v, j]][i]!r}" for j, a in enumerate(spec.axes) for i, k in enumerate(a.keys)]
    return f"variant {v}" + (f" ({', '.join(keys)})" if keys else " (the base with sweep.set)")


def _sanity_group(cfg: Config, params: Params, rows: np.ndarray, spec: SweepSpec, idx: np.ndarray,
                  doc: dict) -> list:
    """``jaxtvfc run``'s sanity rules (:func:`jaxtvfc.limits.sanity_rows`, the same code) on every
    variant of a group: a refusal names the variant and its keys; warnings are returned (one per
    rule, with the number of variants) for the plan to report once.

    A sweep records no trajectory (summaries only), so the decimation rules do not apply.
    """
    from jaxtvfc import limits

    tables = doc.get("attack", [])
    tables = [tables] if isinstance(tables, dict) else tables
    names = {a["agent"] - 1: f"attack[{q}]" for q, a in enumerate(tables if isinstance(tables, list) else [])
             if isinstance(a, dict) and isinstance(a.get("agent"), int)}
    try:
        return limits.sanity_rows(cfg, params, record_every=0, attack_names=names,
                                  row_name=lambda r: _variant_label(spec, idx, int(rows[r])))
    except ScenarioError as err:
        where = ", ".join(a.field for a in spec.axes) or "sweep"
        raise SweepError(where, f"{err.field}: {err.message}") from None


def _topology_merge(configs: list) -> set:
    """The Configs that differ from another one only in ``edges`` (same N): these run masked."""
    by_rest: dict[tuple, set] = {}
    for c in configs:  # keyed by every other field (not a Config on the complete graph: O(N^2) edges)
        rest = tuple(getattr(c, f.name) for f in dataclasses.fields(c) if f.name != "edges")
        by_rest.setdefault(rest, set()).add(c)
    return {c for cs in by_rest.values() if len(cs) > 1 for c in cs}


def _as_masked(sc: Scenario) -> Scenario:
    """``sc`` on the complete graph of its N, its own edges' weights kept, the others 0."""
    cfg, params = graph.as_masked(sc.config, sc.params)
    return sc._replace(config=cfg, params=params)


def _topology_columns(groups: list, V: int) -> dict:
    """Per variant: ``lambda_2`` of the present graph, ``degree[i]`` of each attacked agent i
    (1-based; -1 in a variant where agent i is not attacked)."""
    lam = np.zeros(V)
    deg: dict[int, np.ndarray] = {}
    for g in groups:
        w = np.broadcast_to(np.asarray(g.params.edge_weights), (g.size, g.config.n_edges))
        on = np.broadcast_to(np.asarray(g.params.attack_on), (g.size, g.config.n_agents))
        lam[g.variants] = graph.lambda_2(g.config, w)
        d = graph.attacked_degrees(g.config, w, on)
        for i in np.nonzero((on > 0).any(axis=0))[0]:
            deg.setdefault(int(i), np.full(V, -1, dtype=np.int64))[g.variants] = d[:, i]
    return {"lambda_2": lam, **{f"degree[{i + 1}]": deg[i] for i in sorted(deg)}}


def _build_each(spec: SweepSpec, point_rows: np.ndarray, like: Params, masked: bool = False) -> dict:
    """Build every variant in full (``masked``: on the complete graph, :func:`_as_masked`); return
    the leaves that vary, batched."""
    scs = [build_scenario(variant_document(spec, tuple(int(i) for i in r)), host=True) for r in point_rows]
    return _stack_varying([(_as_masked(sc) if masked else sc).params for sc in scs], like)


def _stack_varying(ps: list, like: Params) -> dict:
    """The leaves that differ across ``ps`` (or from ``like``), stacked on a leading batch axis."""
    out = {}
    for name in Params._fields:
        arrs = [np.asarray(getattr(p, name)) for p in ps]
        if any(a.shape != arrs[0].shape or not np.array_equal(a, arrs[0]) for a in arrs[1:]) or not np.array_equal(
            arrs[0], np.asarray(getattr(like, name))
        ):
            out[name] = np.stack(arrs)
    return out


def _validate_batch(cfg: Config, params: Params, varying: tuple, rows, spec: SweepSpec, idx) -> None:
    """The declared bounds and cross-field rules on every assembled variant (vectorized).

    Axis points were each built (so validated) on their own; this catches what only a
    combination breaks (a drawn value out of bounds, t_start from one axis after t_end from
    another).
    """
    from jaxtvfc.params import DECLS
    from jaxtvfc.defaults import validate

    if not varying:
        return
    bad = np.zeros(len(rows), dtype=bool)
    for name in varying:
        d = DECLS[name]
        arr = np.asarray(getattr(params, name), dtype=float).reshape(len(rows), -1)
        ok = ~np.isnan(arr) & (np.isfinite(arr) | d.allow_inf)
        if d.form not in ("matrix", "agent_matrix"):
            if d.lo is not None:
                ok &= (arr > d.lo) if d.lo_open else (arr >= d.lo)
            if d.hi is not None:
                ok &= (arr < d.hi) if d.hi_open else (arr <= d.hi)
            if d.allowed is not None:
                ok &= np.isin(arr, d.allowed)
        bad |= ~ok.all(axis=1)
    on = np.asarray(params.attack_on) > 0
    t0, t1 = np.asarray(params.attack_t_start), np.asarray(params.attack_t_end)
    bad |= np.broadcast_to((on & (t1 <= t0)).any(axis=-1), bad.shape)
    w = np.asarray(params.window).reshape(-1, 2)
    bad |= np.broadcast_to(w[:, 1] <= w[:, 0], bad.shape)
    if bad.any():
        r = int(np.nonzero(bad)[0][0])
        one = Params(*[np.asarray(x)[r] if n in varying else np.asarray(x)  # pyright: ignore[reportArgumentType]
                       for n, x in zip(Params._fields, params)])
        where = ", ".join(
            f"{a.field}" + (f"[{idx[rows[r], k]}]" if isinstance(a, RandomAxis) else f".values[{idx[rows[r], k]}]")
            for k, a in enumerate(spec.axes)
        )
        try:
            validate(cfg, one)
        except ScenarioError as err:
            raise SweepError(where or "sweep", f"variant {int(rows[r])}: {err.field}: {err.message}") from None
        raise SweepError(where or "sweep", f"variant {int(rows[r])} breaks a declared bound")
