"""One declaration per scenario number (``jaxtvfc.params``, ``Config`` field metadata, ``INPUT_KEYS``).

* the docs tables of ``docs/scenario.md`` are exactly what the declarations generate;
* every Params leaf is declared once, with a TOML key the loader accepts and a shape rule that
  matches what it builds; an empty file loads every declared default;
* the declared bounds are what the loader enforces: for every bounded key a file one step past the
  bound is refused naming the key (the table of cases is *generated* from the declarations);
* dotted keys map to leaves through the declaration (``leaf_of_key``);
* attack kinds mean something: a kind whose numbers are neutral is refused naming the number;
* ``t_tune`` on the step grid starts on its step exactly (float64 and float32).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc.config import Config
from jaxtvfc.errors import ScenarioError
from jaxtvfc.params import DECLS, Params, leaf_of_key, params_shapes, section_fields
from jaxtvfc.scenario import INPUT_KEYS, SCHEMA, render_docs, schema_markdown, toml_key

REPO = Path(__file__).resolve().parents[1]


def test_docs_tables_are_generated_from_the_declarations():
    text = (REPO / "docs" / "scenario.md").read_text()
    assert render_docs(text) == text, (
        "docs/scenario.md disagrees with the declarations: run python -m jaxtvfc._schema_doc docs/scenario.md"
    )
    from jaxtvfc.scenario import _PLUGIN_KEYS  # a loaded plug-in's numbers: documented by the plug-in

    for section in SCHEMA:
        for key, d in SCHEMA[section].items():
            if d.key not in _PLUGIN_KEYS:
                assert f"| `{key}` |" in schema_markdown(section)


def test_every_params_leaf_is_declared_once_with_a_loadable_key():
    assert tuple(DECLS) == Params._fields
    keys = {d.key for d in DECLS.values()}
    for name, d in DECLS.items():
        if name == "plugin_numbers":  # no key of its own: each plug-in number is its own key (test_extend.py)
            assert d.section not in SCHEMA and d.doc
            continue
        assert d.section in SCHEMA and d.name in SCHEMA[d.section], name
        assert d.doc, name
        assert name in section_fields(d.section)
    # Keys are unique except where one file key builds two leaves (keyframes -> offsets, times).
    shared = {k for k in keys if sum(d.key == k for d in DECLS.values()) > 1}
    assert shared == {"formation.keyframes"}
    # Config fields and loader-only keys are declared too, each key once.
    all_keys = [d.key for d in Config.decls().values()] + list(keys) + list(INPUT_KEYS)
    assert len(set(all_keys)) == len(all_keys)


def test_declared_shapes_and_defaults_are_what_an_empty_file_loads():
    sc = jaxtvfc.make_scenario()
    shapes = params_shapes(sc.config)
    for name, d in DECLS.items():
        leaf = np.asarray(getattr(sc.params, name))
        assert leaf.shape == shapes[name], name
        if d.default is None or d.form == "derived":
            continue
        want = np.asarray(d.default, dtype=float)
        if d.form in ("matrix", "agent_matrix"):
            want = want * np.eye(sc.config.dim)
        if name == "traj_omega":
            continue  # from trajectory.period by default (declared there)
        np.testing.assert_array_equal(leaf, np.broadcast_to(want, leaf.shape), err_msg=name)
    for name, d in Config.decls().items():
        if name != "edges":
            assert getattr(sc.config, name) == d.default, name


def _past_bound(d):
    """A value just outside the declared bounds (or None if unbounded)."""
    if d.allowed is not None:
        return None
    if d.lo is not None:
        return d.lo if d.lo_open else d.lo - 1.0
    if d.hi is not None:
        return d.hi if d.hi_open else d.hi + 1.0
    return None


def _file_value(d, v):
    if d.form in ("matrix", "agent_matrix", "vector", "agents", "number", "attack", "int"):
        return int(v) if d.form == "int" else float(v)
    return None


BOUNDED = []
for _name, _d in list(DECLS.items()) + list(Config.decls().items()) + [(None, d) for d in INPUT_KEYS.values()]:
    _v = _past_bound(_d)
    if _v is None or _d.form == "derived" or _d.key.startswith("graph."):
        continue
    BOUNDED.append((_d.key, _file_value(_d, _v)))


@pytest.mark.parametrize("key,value", BOUNDED, ids=[b[0] for b in BOUNDED])
def test_every_declared_bound_is_enforced_by_the_loader(key, value):
    section, name = key.split(".", 1)
    if section == "attack[]":
        spec = {"attack": [{"agent": 1, "bias": [1.0, 0.0], name: value}]}
        field = f"attack[0].{name}"
    else:
        spec = {section: {name: value}}
        field = key
    with pytest.raises(ScenarioError) as info:
        jaxtvfc.make_scenario(**spec)
    assert info.value.field == field, str(info.value)


def test_graph_bounds_are_enforced():
    with pytest.raises(ScenarioError) as info:
        jaxtvfc.make_scenario(graph={"kind": "random", "p": 0.0})
    assert info.value.field == "graph.p"
    with pytest.raises(ScenarioError) as info:
        jaxtvfc.make_scenario(graph={"weights": 0.0})
    assert info.value.field == "graph.weights"


def test_dotted_keys_map_to_leaves_through_the_declaration():
    assert leaf_of_key("gains.kappa_g") == ("kappa_g", None)
    assert leaf_of_key("attack[0].delta") == ("attack_scale", 0)
    assert leaf_of_key("attack[3].c_a") == ("attack_ca", 3)
    assert leaf_of_key("estimator.chi") == ("chi", None)
    for name, d in DECLS.items():
        if d.key != "formation.keyframes":
            key = d.key.replace("attack[]", "attack[0]")
            assert leaf_of_key(key)[0] == name
            assert toml_key(name) == d.key or "[]" in d.key
    with pytest.raises(ScenarioError) as info:
        leaf_of_key("gains.kapa_g")
    assert info.value.field == "gains.kapa_g" and "gains.kappa_g" in info.value.message


# --- attack kinds -------------------------------------------------------------------------------------------

NEUTRAL_KINDS = [
    ("additive", {}, "bias"),
    ("additive", {"bias": [0.0, 0.0]}, "bias"),
    ("hybrid", {"bias": [1.0, 1.0]}, "delta"),
    ("hybrid", {"delta": 1.0}, "delta"),
    ("unstable", {}, "c_a"),
    ("unstable", {"c_a": 0.0}, "c_a"),
    ("u_hybrid", {"delta": 2.0}, "c_a"),
    ("u_hybrid", {"c_a": 5.0}, "delta"),
    ("ramp", {"bias": [1.0, 0.0]}, "rate"),
    ("ramp", {"rate": [0.0, 0.0]}, "rate"),
    ("custom", {}, "kind"),
    ("custom", {"delta": 1.0, "bias": 0.0, "c_a": 0.0}, "kind"),
]


@pytest.mark.parametrize("kind,numbers,field", NEUTRAL_KINDS, ids=[f"{k}-{f}-{i}" for i, (k, _, f) in enumerate(NEUTRAL_KINDS)])
def test_a_kind_with_neutral_numbers_is_refused_naming_the_field(kind, numbers, field):
    with pytest.raises(ScenarioError) as info:
        jaxtvfc.make_scenario(attack=[dict(agent=2, kind=kind, t_start=1.0, **numbers)])
    assert info.value.field == f"attack[0].{field}", str(info.value)


GOOD_KINDS = [
    ("additive", {"bias": [1.0, 0.0]}),
    ("hybrid", {"delta": 2.0}),
    ("hybrid", {"delta": 2.0, "bias": [-2.0, -2.0]}),
    ("unstable", {"c_a": 5.0}),
    ("u_hybrid", {"delta": 2.0, "bias": [-2.0, -2.0], "c_a": 5.0}),
    ("ramp", {"rate": [0.5, 0.0]}),
    ("custom", {"rate": [0.5, 0.0], "c_a": 0.1}),
    ("additive", {"bias": [1.0, 0.0], "c_a": 0.2}),  # extra numbers still enter the formula
]


@pytest.mark.parametrize("kind,numbers", GOOD_KINDS, ids=[k for k, _ in GOOD_KINDS])
def test_a_kind_with_its_numbers_loads_them(kind, numbers):
    p = jaxtvfc.make_scenario(attack=[dict(agent=2, kind=kind, t_start=1.0, **numbers)]).params
    assert float(p.attack_on[1]) == 1.0
    assert float(p.attack_scale[1]) == numbers.get("delta", 1.0)
    assert float(p.attack_ca[1]) == numbers.get("c_a", 0.0)
    np.testing.assert_array_equal(np.asarray(p.attack_bias[1]), np.broadcast_to(numbers.get("bias", 0.0), (2,)))
    np.testing.assert_array_equal(np.asarray(p.attack_rate[1]), np.broadcast_to(numbers.get("rate", 0.0), (2,)))


# --- t_tune on the step grid -------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype,dt,t_tune", [(jnp.float64, 0.03, 0.33), (jnp.float32, 0.01, 0.05)])
def test_t_tune_on_the_step_grid_starts_on_its_step(dtype, dt, t_tune):
    """fl(k dt) < fl(t_tune) for k = t_tune / dt exactly (0.03 * 11 = 0.32999999999999996 in float64,
    5 * 0.01f < 0.05f in float32): tuning must still start at step k, not k + 1."""
    from tests import tiny

    k = round(t_tune / dt)
    t_k = np.asarray(k, np.dtype(dtype)) * np.asarray(dt, np.dtype(dtype))
    assert t_k < np.asarray(t_tune, np.dtype(dtype))  # the premise: naive t >= t_tune is one step late
    if dtype == jnp.float64:  # its own Config: no step count of dt = 0.01 puts fl(k dt) below fl(k / 100)
        sc = jaxtvfc.make_scenario(
            scenario=dict(n_agents=3, duration=(k + 5) * dt, dt=dt, mode="gain", noise=False, record_every=1),
            tuning=dict(t_tune=t_tune, kappa_g_max=3.0))
    else:  # the tiny gain member (dt = 0.01) in float32
        assert tiny.DT == dt
        sc = jaxtvfc.with_params(tiny.scenario("2d_gain_iso"), t_tune=t_tune, kappa_g_max=3.0)
    p = jax.tree_util.tree_map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, sc.params)
    kappa = np.asarray(jaxtvfc.simulate(sc, params=p).trajectory.kappa_g)[:, 1]  # agent 2: never attacked
    k0 = float(sc.params.kappa_g[1])
    assert kappa[k - 1] == k0  # untouched up to step k - 1
    assert kappa[k] > k0 + 0.5 * dt  # one Euler step of gamma tanh(sigma_beta (beta - chi_beta)) at step k
