"""The variants of a sweep spec: the scenario document of each, and the check of every axis point.

Variant ``v`` is the base scenario document with ``sweep.set``, then one point of every axis set
(:func:`variant_document`); its scenario is *defined* as :func:`jaxtvfc.scenario.build_scenario`
of that document (the planner, :mod:`jaxtvfc.sweep.planner`, computes the same numbers for a
whole group at once). Variants are numbered row-major over the axes (:func:`point_indices`).
"""

from __future__ import annotations

import copy
from typing import Optional

import numpy as np

from jaxtvfc.errors import ScenarioError, SweepError
from jaxtvfc.scenario import Scenario, build_scenario
from jaxtvfc.sweep.keys import set_key

from jaxtvfc.sweep.spec_data import Axis, SweepSpec

__all__ = ["base_document", "variant_document", "point_document", "point_indices", "point_field", "check_points",
           "check_counts", "table_bytes", "MAX_AXIS_POINTS"]

MAX_AXIS_POINTS = 2000
"""Distinct points of a spec's axes (grid and zip values, random draws), all axes together. Each
point is built and checked as a scenario before the run (about 30 ms each on a 2-core CPU, twice:
the spec check and the plan), so this cap keeps a spec's planning near a minute whatever its
product; the variant count itself is limited by memory (:func:`check_counts`)."""


def base_document(spec: "SweepSpec") -> dict:
    """The base scenario document with ``sweep.set`` applied (a fresh copy)."""
    doc = copy.deepcopy(spec.base)
    for key, value in spec.set.items():
        set_key(doc, key, copy.deepcopy(value), f'sweep.set."{key}"')
    return doc


def point_document(on: dict, points: list[tuple["Axis", int]]) -> dict:
    """A copy of the document ``on`` with the given points ``(axis, point index)`` set."""
    doc = copy.deepcopy(on)
    for axis, p in points:
        for key, value in zip(axis.keys, axis.points[p]):
            set_key(doc, key, copy.deepcopy(value), axis.field)
    return doc


def variant_document(spec: "SweepSpec", point_index: tuple[int, ...]) -> dict:
    """The scenario document of one variant (base, ``set``, then one point of every axis)."""
    return point_document(base_document(spec), list(zip(spec.axes, point_index)))


def point_indices(spec: "SweepSpec") -> np.ndarray:
    """(V, n_axes) point index of every variant, row-major over the axes."""
    lens = [len(a.points) for a in spec.axes]
    if not lens:
        return np.zeros((1, 0), dtype=np.int64)
    grids = np.meshgrid(*[np.arange(n) for n in lens], indexing="ij")
    return np.stack([g.reshape(-1) for g in grids], axis=1)


def point_field(axis: "Axis", p: int) -> str:
    """The spec place of one point: ``sweep.grid[0].values[3]``, ``sweep.random[17]``."""
    if axis.kind == "random":
        return f"{axis.field}[{p}]"
    return f"{axis.field}.values[{p}]"


def build(doc: dict, field: str) -> Scenario:
    """:func:`~jaxtvfc.scenario.build_scenario` (host leaves), a refusal named at ``field``."""
    try:
        return build_scenario(doc, host=True)
    except ScenarioError as err:
        raise SweepError(field, f"{err.field}: {err.message}") from None


def check_points(spec: "SweepSpec") -> None:
    """Every axis point, on the base with ``set``, must build (errors name the point); a random
    axis's draws are checked with the plan (every variant's numbers, vectorized)."""
    base = base_document(spec)
    try:
        build_scenario(copy.deepcopy(base), host=True)
    except ScenarioError as err:
        key = next((k for k in spec.set if k.split("[")[0].split(".")[0] == err.field.split("[")[0].split(".")[0]), None)
        raise SweepError(f'sweep.set."{key}"' if key else "sweep.set", f"{err.field}: {err.message}") from None
    for axis in spec.axes:
        if axis.kind == "random":
            continue
        for p in range(len(axis.points)):
            build(point_document(base, [(axis, p)]), point_field(axis, p))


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
