r"""The plan of a sweep: its variants grouped by static structure, each group's Params batched.

:func:`plan` turns a :class:`~jaxtvfc.sweep.spec.SweepSpec` into :class:`Group`\ s, one per
distinct Config (topologies of one N merged on the complete graph, the absent edges at weight 0),
each with the batched Params of its variants, ready for one compiled kernel. Row ``i`` of a group
is, leaf by leaf and bit for bit, :func:`jaxtvfc.scenario.build_scenario` of its variant's
document (:func:`jaxtvfc.sweep.variants.variant_document`), computed in one vectorized path:

1. **Read.** The scenario loader reads the keys of a *unit* together (an ``[[attack]]`` table;
   ``formation``, ``trajectory``, ``graph``, ``initial``; any other key alone,
   :func:`jaxtvfc.sweep.keys.key_unit`), and the numbers a unit gives lie in the elements it owns
   (its leaves; an attack table's row). Axes sharing a unit form a cluster; each distinct point
   combination of a cluster is read once (:func:`jaxtvfc.scenario.read_scenario`) on the group's
   document, and a variant's given numbers are, element by element, those of its clusters'
   combinations (the group's elsewhere). A combination that would change the structure makes its
   axes structural (one group per point), so a group never mixes structures.
2. **Defaults.** Every other leaf comes from the batched given ones through the one-scenario
   rules of :func:`jaxtvfc.defaults.resolve`: the derived defaults row by row
   (:data:`jaxtvfc.defaults.DERIVED`), the start on the desired motion (Assumption 5,
   :math:`x_0 = h(0)`) as ``vmap`` of the same function over the rows.
3. **Check.** Every rule of :func:`jaxtvfc.defaults.validate` on every row
   (:func:`jaxtvfc.defaults.check_rows`), then ``jaxtvfc run``'s sanity rules
   (:func:`jaxtvfc.limits.sanity_rows`); a refusal names the variant and its axis points.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from jaxtvfc import graph, kinds
from jaxtvfc.config import Config
from jaxtvfc.defaults import check_rows, given_leaves, resolve
from jaxtvfc.errors import ScenarioError, SweepError
from jaxtvfc.params import DECLS, Params
from jaxtvfc.scenario import Reading, Scenario, read_scenario, toml_key
from jaxtvfc.sweep.keys import SECTION_UNITS, key_unit
from jaxtvfc.sweep.spec import SweepSpec
from jaxtvfc.sweep.variants import base_document, build, point_document, point_field, point_indices

__all__ = ["Group", "Plan", "plan"]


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



class _Promote(Exception):
    """Axes found to change the structure (or a shape) in some combination: plan them as structural."""

    def __init__(self, axes):
        super().__init__(axes)
        self.axes = set(axes)


def _read(doc: dict, field: str) -> Reading:
    try:
        rd = read_scenario(doc)
        rd.check_kinds()
        return rd
    except ScenarioError as err:
        raise SweepError(field, f"{err.field}: {err.message}") from None


def _structural_guess(spec: SweepSpec, base_doc: dict, base_cfg: Config) -> set:
    """The axes of which a point changes the Config on the base (a random axis: its first draw;
    a later one that does is found by the planner and promoted)."""
    out = set()
    for a, axis in enumerate(spec.axes):
        for p in range(1 if axis.kind == "random" else len(axis.points)):
            if _read(point_document(base_doc, [(axis, p)]), point_field(axis, p)).config != base_cfg:
                out.add(a)
                break
    return out


def plan(spec: SweepSpec, *, max_groups: int = 20000) -> Plan:
    """Group the variants by static structure and compute each group's batched Params.

    Args:
        spec: a checked spec.
        max_groups: refuse a random axis that changes the structure into more groups than this.

    Returns:
        :class:`Plan`.

    Raises:
        SweepError: a variant fails validation (naming its axis points), or the plan is too large.
    """
    base_doc = base_document(spec)
    base = build(base_doc, "sweep")
    structural = _structural_guess(spec, base_doc, base.config)
    while True:
        n_groups = math.prod(len(spec.axes[a].points) for a in structural) if structural else 1
        if any(spec.axes[a].kind == "random" for a in structural) and n_groups > max_groups:
            raise SweepError("sweep.random", f"the random keys change the static structure: {n_groups} "
                             f"compiled groups is more than {max_groups}")
        try:
            return _plan(spec, base_doc, sorted(structural))
        except _Promote as more:
            structural |= more.axes


def _plan(spec: SweepSpec, base_doc: dict, structural: list) -> Plan:
    """:func:`plan` with the structural axes known."""
    import pandas as pd

    idx = point_indices(spec)
    V = idx.shape[0]
    numeric = [a for a in range(len(spec.axes)) if a not in structural]
    struct_keys = idx[:, structural]
    built = []  # per structural combination: its document, scenario and variants
    for combo in sorted({tuple(r) for r in struct_keys.tolist()}):
        points = [(spec.axes[a], p) for a, p in zip(structural, combo)]
        doc = point_document(base_doc, points)
        sc = build(doc, ", ".join(point_field(ax, p) for ax, p in points) or "sweep")
        rows = np.nonzero((struct_keys == np.asarray(combo, dtype=np.int64)).all(axis=1))[0]
        built.append((doc, sc, rows))
    # Topology as data: combos whose Configs differ only in the edge set share one group on the
    # complete graph of their N, each variant's own edges weighted, the others at 0 (absent).
    to_mask = _topology_merge([sc.config for _, sc, _ in built])
    members: dict[Config, list] = {}
    for doc, sc, rows in built:
        leaves, batched = _combo_rows(spec, numeric, doc, sc, rows, idx)
        cfg = sc.config
        if cfg in to_mask:
            cfg, masked = graph.as_masked(cfg, Params(**leaves))
            leaves["edge_weights"] = np.asarray(masked.edge_weights)
            sc = _as_masked(sc)
        members.setdefault(cfg, []).append((doc, sc, rows, leaves, batched))
    groups: list[Group] = []
    group_of = np.zeros(V, dtype=np.int64)
    sanity: dict[str, list] = {}  # field -> [first message, its variant, variants warned]
    for cfg, parts in members.items():
        g = _group(len(groups), cfg, parts)
        group_of[g.variants] = g.index
        for w in _sanity_group(cfg, g.params, g.variants, spec, idx, parts[0][0]):
            total = sanity.setdefault(w.field, [w.message, int(g.variants[w.row]), 0])
            total[2] += w.count
        groups.append(g)
    table = {"variant": np.arange(V), "group": group_of}
    for a, axis in enumerate(spec.axes):
        for j, key in enumerate(axis.keys):
            table[key] = _column([axis.points[p][j] for p in idx[:, a]])
    if to_mask or len({g.config.edges for g in groups}) > 1 or any("edge_weights" in g.varying for g in groups):
        table.update(_topology_columns(groups, V))
    warnings = [msg if V == 1 else f"{msg} (in {n:,} of {V:,} variants; the first: {_variant_label(spec, idx, v)})"
                for msg, v, n in sanity.values()]
    return Plan(spec, groups, pd.DataFrame(table), warnings)


def _column(values: list) -> list:
    return [tuple(v) if isinstance(v, list) else v for v in values]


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




def _clusters(spec: SweepSpec, numeric: list) -> list[tuple[list, set]]:
    """The numeric axes joined when they share a unit of the scenario: ``[(axes, units)]``."""
    keys = [k for a in numeric for k in spec.axes[a].keys]
    moving = any(k.startswith("attack[") and k.endswith(".agent") for k in keys)  # attack rows move
    out: list[tuple[list, set]] = []
    for a in numeric:
        units = {key_unit(k, moving) for k in spec.axes[a].keys}
        joined = [c for c in out if c[1] & units]
        out = [c for c in out if not c[1] & units]
        out.append((sorted([a, *(x for c in joined for x in c[0])]), units.union(*(c[1] for c in joined))))
    return out


def _owned(units: set, rd: Reading, given: dict) -> dict:
    """Leaf -> the elements (a boolean mask of its shape) the keys of ``units`` give, in the
    structure read by ``rd`` (``given``: its leaves at their shapes); ``"_offset"`` is
    ``initial.offset``."""
    cfg, N = rd.config, rd.config.n_agents
    out: dict[str, np.ndarray] = {}

    def own(leaf: str, shape: tuple, where: Any = slice(None)):
        mask = out.setdefault(leaf, np.zeros(shape, dtype=bool))
        mask[where] = True

    layout = kinds.plugin_layout(cfg)
    n_plugin = sum(s.size for s in layout)
    for u in units:
        if u[0] == "attack":
            agents = list(range(N)) if len(u) == 1 else [rd.attack_rows[u[1]]] if u[1] in rd.attack_rows else []
            for f, d in DECLS.items():
                if d.form == "attack" or f == "attack_on":
                    own(f, (N, cfg.dim) if d.shape == ("N", "n") else (N,), agents)
            for s in layout:
                if s.decl.section == "attack":
                    own("plugin_numbers", (n_plugin,), [s.offset + i for i in agents])
            continue
        section = u[0] if u[0] in SECTION_UNITS else None
        for f, d in DECLS.items():
            if f != "plugin_numbers" and (d.key.split(".")[0] == section if section else d.key == u[0]):
                out[f] = np.ones(np.shape(given[f]) if f in given else (), dtype=bool)
        for s in layout:
            if s.decl.section != "attack" and s.decl.key == u[0]:
                own("plugin_numbers", (n_plugin,), slice(s.offset, s.offset + s.size))
        if section == "initial":
            out["_offset"] = np.ones(np.shape(given["_offset"]), dtype=bool)
    return out


def _given(rd: Reading, field: str) -> dict:
    try:
        out = given_leaves(rd.config, rd.given)
    except ScenarioError as err:
        raise SweepError(field, f"{toml_key(err.field)}: {err.message}") from None
    out["_offset"] = np.asarray(rd.offset, dtype=float)
    return out


def _combo_rows(spec: SweepSpec, numeric: list, doc: dict, sc: Scenario, rows: np.ndarray,
                idx: np.ndarray) -> tuple[dict, frozenset]:
    """The Params leaves of the variants ``rows`` of one structural combination (document
    ``doc``, scenario ``sc``): ``(leaf -> array, the leaves with a leading row axis)``."""
    if not numeric:
        return {f: np.asarray(getattr(sc.params, f)) for f in Params._fields}, frozenset()
    rd = _read(doc, "sweep")
    B = len(rows)
    values = _given(rd, "sweep")
    batched: set = set()
    taken: dict[str, np.ndarray] = {}  # leaf -> elements already given by a cluster
    for axes, units in _clusters(spec, numeric):
        combos, first, inverse = np.unique(idx[rows][:, axes], axis=0, return_index=True, return_inverse=True)
        inverse = np.asarray(inverse).reshape(-1)
        reads = []
        for combo, r0 in zip(combos, first):
            points = [(spec.axes[a], int(p)) for a, p in zip(axes, combo)]
            field = ", ".join(point_field(ax, p) for ax, p in points)
            try:
                r = _read(point_document(doc, points), field)
            except SweepError as err:  # named by the first variant that holds the combination
                raise SweepError(err.field, f"variant {int(rows[r0])}: {err.message}") from None
            if r.config != rd.config:
                raise _Promote(axes)
            reads.append((r, _given(r, field)))
        owned_each = [_owned(units, r, g) for r, g in reads]
        owned = owned_each[0]
        if any(o.keys() != owned.keys() or any(not np.array_equal(o[k], owned[k]) for k in o) for o in owned_each[1:]):
            raise _Promote(axes)  # the units' elements move with the points: no independent reading
        for leaf, mask in owned.items():
            got = [g.get(leaf) for _, g in reads]
            if any(x is None for x in got):
                if all(x is None for x in got):
                    continue  # a derived default: computed from the rows below
                raise _Promote(axes)
            stack = np.stack([np.asarray(x, dtype=float) for x in got]) if len({np.shape(x) for x in got}) == 1 else None
            if stack is None or (leaf in values and np.shape(values[leaf])[leaf in batched:] != stack.shape[1:]):
                raise SweepError(spec.axes[axes[0]].field, f"{toml_key(leaf)} changes shape across the points "
                                 "(a count of keyframes or waypoints): sweep it as separate specs")
            if leaf not in values and not mask.all():
                raise _Promote(axes)
            if np.any(taken.get(leaf, np.zeros_like(mask)) & mask):
                raise _Promote(axes)  # two clusters' elements overlap: no independent reading
            taken[leaf] = taken.get(leaf, np.zeros_like(mask)) | mask
            col = np.array(np.broadcast_to(values[leaf], (B,) + mask.shape), dtype=float) if leaf in values else \
                np.zeros((B,) + mask.shape)  # (a batched leaf broadcasts as itself)
            col[:, mask] = stack[inverse][:, mask]
            values[leaf] = col
            batched.add(leaf)
    offset = values.pop("_offset")
    if "_offset" in batched:
        batched.discard("_offset")
        offset = offset[:, None, :]
    leaves = resolve(rd.config, values, dtype=sc.params.x0.dtype, rows=B, batched=frozenset(batched), offset=offset)
    batched = set(leaves.pop("__batched__"))
    failed = check_rows(rd.config, leaves, frozenset(batched), B)
    if failed is not None:
        r, err = failed
        where = ", ".join(point_field(spec.axes[a], int(idx[rows[r], a])) for a in range(len(spec.axes)))
        name = err.field.partition(".")
        field = f"{rd.attack_tables[name[0]]}.{name[2]}" if name[1] and name[0] in rd.attack_tables else \
            toml_key(err.field)
        raise SweepError(where or "sweep", f"variant {int(rows[r])}: {field}: {err.message}")
    return leaves, frozenset(batched)


def _group(index: int, cfg: Config, parts: list) -> Group:
    """One group from its structural combinations' rows: the leaves that differ from the first
    combination's scenario at some variant carry the batch axis."""
    import jax.numpy as jnp

    order = np.concatenate([rows for _, _, rows, _, _ in parts])
    rows = np.sort(order)
    perm = np.argsort(order, kind="stable")
    base = parts[0][1].params
    dtype = base.x0.dtype
    out, varying = {}, []
    for f in Params._fields:
        ref = np.asarray(getattr(base, f))
        if not any(f in b for *_, b in parts) and all(
                np.array_equal(np.asarray(leaves[f]), ref) for *_, leaves, _ in parts):
            out[f] = ref
            continue
        full = np.concatenate([np.asarray(leaves[f]) if f in b else
                               np.broadcast_to(np.asarray(leaves[f]), (len(r),) + np.shape(leaves[f]))
                               for _, _, r, leaves, b in parts])[perm]
        if np.all(full == ref):
            out[f] = ref
        else:
            out[f] = full
            varying.append(f)
    params = Params(**{f: jnp.asarray(out[f], dtype) for f in Params._fields})
    return Group(index, cfg, rows, params, tuple(sorted(varying)))
