r"""The ``--wrt`` inputs of the sensitivity sweep (:mod:`jaxtvfc.sensitivity.sweep_form`) at one row.

:func:`resolve_wrt` maps the keys to inputs once per plan; inside the kernel :func:`theta_of`
reads their values at a row and :func:`with_theta` writes perturbed values back:

* ``attack[q].<name>``: the row of the q-th ``[[attack]]`` table's agent (one input per axis for
  ``bias``, ``rate``, ``direction``), the agent per variant (an ``attack[q].agent`` axis moves it);
* a plug-in's own number: its entry of ``Params.plugin_numbers`` (:func:`jaxtvfc.kinds.plugin_layout`);
* any other key: one scalar :math:`p` scaling its whole leaf, ``leaf0 * p / p0``, with
  :math:`p_0` the row's largest magnitude (the value itself for a scalar leaf), computed from the
  row's Params inside the kernel (traced), so one kernel serves every grid point.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple, Optional

import numpy as np

from jaxtvfc.errors import ScenarioError
from jaxtvfc.sweep.planner import Plan

__all__ = ["WrtInput", "resolve_wrt", "theta_of", "with_theta"]


class WrtInput(NamedTuple):
    """How one ``--wrt`` key enters the kernel (hashable: a static argument of the kernel).

    Attributes:
        key: the dotted key.
        leaf: its Params field.
        how: ``"row"`` (attack key: the entries of its agent's row) or ``"scale"`` (one scalar p
            scaling the whole leaf).
        size: number of scalar inputs.
        slot: for ``"row"``: the column of the per-row agent-row array; else -1.
        labels: one label per scalar input (``attack[0].bias[1]``).
    """

    key: str
    leaf: str
    how: str
    size: int
    slot: int
    labels: tuple[str, ...]


# --- keys -> inputs --------------------------------------------------------------------------------


def _attack_tables(doc: dict) -> list:
    tables = doc.get("attack", [])
    return [tables] if isinstance(tables, dict) else list(tables)


def _plugin_column(pl: Plan, key: str, tables: list) -> Optional[np.ndarray]:
    """A plug-in number's index into ``Params.plugin_numbers`` for every variant (``None``: not a
    plug-in key). Its slot follows each group's layout (:func:`jaxtvfc.kinds.plugin_layout`)."""
    import re

    import jaxtvfc.kinds as kinds
    from jaxtvfc.scenario import _PLUGIN_KEYS

    norm = re.sub(r"^attack\[\d+\]", "attack[]", key)
    if norm not in _PLUGIN_KEYS:
        return None
    col = np.zeros(pl.n_variants, np.int64)
    for g in pl.groups:
        slots = [sl for sl in kinds.plugin_layout(g.config) if sl.decl.key == norm]
        if not slots:
            raise ScenarioError(key, f"group {g.index} does not compile the plug-in kind that declares it "
                                f"({_PLUGIN_KEYS[norm]!r}): differentiate it over a spec whose groups all use it")
        sl = slots[0]
        if norm.startswith("attack[]"):
            q = int(key[len("attack["):key.index("]")])
            if q >= len(tables):
                raise ScenarioError(key, f"the sweep's base scenario has {len(tables)} [[attack]] table(s)")
            agent_key = f"attack[{q}].agent"
            agents = (np.asarray(pl.variants[agent_key], dtype=np.int64) if agent_key in pl.variants.columns
                      else np.full(pl.n_variants, int(tables[q]["agent"]), dtype=np.int64))
            col[g.variants] = sl.offset + agents[g.variants] - 1
        elif sl.size == 1:
            col[g.variants] = sl.offset
        else:
            raise ScenarioError(key, "a per-agent plug-in number outside [[attack]] is not differentiable here")
    return col


def resolve_wrt(pl: Plan, keys: Sequence[str]) -> tuple[tuple[WrtInput, ...], dict[int, np.ndarray]]:
    """Map ``--wrt`` keys to inputs, and per group the agent row of each attack key per variant.

    Returns:
        ``(inputs, rows)``: ``rows[g]`` is ``(B_g, n_attack_keys)`` int (0-based agent rows).

    Raises:
        ScenarioError: on the key: unknown, structural or a flag
            (:func:`jaxtvfc.sensitivity.check_wrt_key`), repeated, an attack table the base
            scenario does not have, or a leaf that is zero everywhere at some grid point (no
            scale to differentiate).
    """
    import jaxtvfc.sensitivity.derivatives as S
    from jaxtvfc.sweep.variants import base_document as _base_document

    if not keys:
        raise ScenarioError("--wrt", "give at least one key, e.g. --wrt attack[0].delta,gains.kappa_g")
    base = _base_document(pl.spec)
    tables = _attack_tables(base)
    inputs: list[WrtInput] = []
    agent_cols: list[np.ndarray] = []  # per attack key: the 0-based agent row of every variant
    seen: set[str] = set()
    g0 = pl.groups[0]
    for key in keys:
        if key in seen:
            raise ScenarioError(key, "given twice in --wrt")
        seen.add(key)
        plug = _plugin_column(pl, key, tables)
        if plug is not None:  # a plug-in's own number: its entry of Params.plugin_numbers, per variant
            agent_cols.append(plug)
            inputs.append(WrtInput(key, "plugin_numbers", "row", 1, len(agent_cols) - 1, (key,)))
            continue
        leaf, q = S.check_wrt_key(key)
        shape = np.shape(getattr(g0.params, leaf))[1 if leaf in g0.varying else 0:]
        if q is not None:
            if q >= len(tables):
                raise ScenarioError(key, f"the sweep's base scenario has {len(tables)} [[attack]] table(s)")
            agent_key = f"attack[{q}].agent"
            if agent_key in pl.variants.columns:
                agents = np.asarray(pl.variants[agent_key], dtype=np.int64)
            else:
                agents = np.full(pl.n_variants, int(tables[q]["agent"]), dtype=np.int64)
            agent_cols.append(agents - 1)
            comps = int(np.prod(shape[1:])) if len(shape) > 1 else 1
            labels = (key,) if comps == 1 and len(shape) <= 1 else tuple(f"{key}[{c}]" for c in range(comps))
            inputs.append(WrtInput(key, leaf, "row", comps, len(agent_cols) - 1, labels))
        else:
            inputs.append(WrtInput(key, leaf, "scale", 1, -1, (key,)))
    for g in pl.groups[1:]:  # a structure axis (scenario.dim, n_agents) may change a key's shape
        for k in inputs:
            shape = np.shape(getattr(g.params, k.leaf))[1 if k.leaf in g.varying else 0:]
            comps = (int(np.prod(shape[1:])) if len(shape) > 1 else 1) if k.how == "row" else 1
            if comps != k.size:
                raise ScenarioError(k.key, f"has {k.size} input(s) in group 0 and {comps} in group {g.index} (a "
                                    "structure axis changes its shape): differentiate it over a spec whose groups "
                                    "share its shape")
    rows = {}
    for g in pl.groups:
        rows[g.index] = (np.stack([c[g.variants] for c in agent_cols], axis=1) if agent_cols
                         else np.zeros((g.size, 0), np.int64))
        for k in inputs:
            if k.how != "scale":
                continue
            a = np.asarray(getattr(g.params, k.leaf), dtype=float)
            batched = k.leaf in g.varying
            flat = a.reshape((g.size, -1)) if batched else a.reshape((1, -1))
            zero = ~np.any(flat != 0, axis=1) if flat.shape[1] else np.ones(flat.shape[0], bool)
            if zero.any():
                v = int(g.variants[int(np.nonzero(zero)[0][0])] if batched else g.variants[0])
                raise ScenarioError(k.key, f"is zero everywhere in variant {v} (group {g.index}): no scale to "
                                    "differentiate; keep it non-zero over the grid")
    return tuple(inputs), rows


def theta_of(params, inputs: tuple[WrtInput, ...], rows):
    """The inputs' values at one row (traced): attack rows as they are, scale keys' p0."""
    import jax.numpy as jnp

    parts = []
    for k in inputs:
        leaf = getattr(params, k.leaf)
        if k.how == "row":
            parts.append(jnp.reshape(leaf[rows[k.slot]], (-1,)))
        else:
            p0 = leaf if leaf.ndim == 0 else jnp.max(jnp.abs(leaf))
            parts.append(jnp.reshape(p0, (1,)))
    return jnp.concatenate(parts)


def with_theta(params, inputs: tuple[WrtInput, ...], rows, theta, theta0):
    """Params with the inputs set to ``theta`` (``theta0``: the row's own values, the scales' p0)."""
    i = 0
    changes: dict[str, Any] = {}
    for k in inputs:
        th = theta[i:i + k.size]
        leaf = changes.get(k.leaf, getattr(params, k.leaf))
        if k.how == "row":
            leaf = leaf.at[rows[k.slot]].set(th.reshape(leaf.shape[1:]) if leaf.ndim > 1 else th[0])
        else:
            leaf = leaf * (th[0] / theta0[i])
        changes[k.leaf] = leaf
        i += k.size
    return params._replace(**changes)
