"""Topology variants as data: a masked superset graph runs the same scenario as the sparse graph.

``Config.edges`` is the slot structure, ``Params.edge_weights`` > 0 marks the present edges
(:func:`jaxtvfc.graph.present`). Checked here on the tiny member of ``tests/test_batch.py`` (4
agents on a ring with one chord, attacks on agents 1 and 3; the complete graph adds the slot 2-4):

* the masked complete graph equals the sparse static graph, noise on, every output of
  :func:`jaxtvfc.simulate` (trajectory every step and summary) to 1e-12;
* the sweep planner merges Configs that differ only in ``edges`` (20 random graphs of one N)
  into one group on the complete graph, which compiles once and gives every graph the numbers of
  its own masked run and (for the seeds whose graph is the member's or the complete one) of its
  static run, with ``lambda_2`` and the attacked agents' degrees in the variant table; an isolated
  agent (a traced run does not validate) stays finite (double ``where``);
* a disconnected mask is refused host-side naming the field;
* the host-side helpers (``as_masked``, ``lambda_2``, degrees).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.random as jr
import jax.tree_util as jtu
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import engine, graph
from jaxtvfc.errors import GraphError
from jaxtvfc.sweep import load_spec, plan, variant_document
from jaxtvfc.sweep.store import toml_dumps
from tests import tiny
from tests.helpers import assert_tree_allclose

MEMBER = "2d_cl_gain_iso"
TOL = 1e-12
N = 4
SPARSE = ((0, 1), (0, 2), (0, 3), (1, 2), (2, 3))  # the member's ring 1-2-3-4 and chord 1-3 (0-based)
KEY = jr.key(3)


def _host(tree):
    return jtu.tree_map(np.asarray, jax.device_get(tree))


def _member():
    return tiny.scenario(MEMBER)


def test_masked_complete_graph_equals_sparse_static_graph():
    sc = _member()
    assert sc.config.edges == SPARSE
    cfg_m, p_m = graph.as_masked(sc.config, sc.params)
    assert cfg_m.edges == graph.complete(N) and cfg_m.n_edges == 6 > sc.config.n_edges
    want = _host(jaxtvfc.simulate(sc, KEY))
    got = _host(jaxtvfc.simulate((cfg_m, p_m), KEY))
    assert_tree_allclose(got, want, rtol=TOL, atol=TOL, name="masked")
    # The attack is rejected at some steps, so the cooperative-localization fallback is exercised.
    assert not want.trajectory.accepted.all()


def test_sweep_plan_merges_random_graphs_into_one_group(tmp_path):
    """``graph.seed`` over 20 random graphs (17 distinct): one group on the complete graph, one
    kernel; each row the numbers of its graph's masked run, and of its static run for the seeds
    whose graph is the member's (12, 17) or the complete graph (16) (their Configs are compiled
    already: the member's and the masked one)."""
    doc = tiny.sections(MEMBER)
    doc["graph"] = dict(kind="random", p=0.7)
    (tmp_path / "base.toml").write_text(toml_dumps(doc))
    path = tmp_path / "spec.toml"
    path.write_text('[sweep]\nbase = "base.toml"\n[[sweep.grid]]\nkey = "graph.seed"\nrange = [0, 20]\n')
    spec = load_spec(path)
    pl = plan(spec)
    assert len(pl.groups) == 1
    g = pl.groups[0]
    assert g.size == 20 and "edge_weights" in g.varying
    assert g.config == graph.as_masked(_member().config, _member().params)[0]
    statics = [jaxtvfc.make_scenario(**variant_document(spec, (v,))) for v in range(20)]
    assert len({s.config.edges for s in statics}) == 17  # the seeds do draw different graphs
    P = g.params._replace(**{n: jnp.broadcast_to(x, (g.size,) + x.shape)
                             for n, x in g.params._asdict().items() if n not in g.varying})
    before = engine.cache_size()
    # vmap: the engine such a small batch gets (named, so that its element count is not traced)
    got = engine.run(g.config, P, KEY, vary=g.varying, noise="common", engine="vmap").summary
    assert engine.cache_size() <= before + 1  # one kernel for the 20 graphs
    checked = []
    for v, s in enumerate(statics):
        b = int(np.nonzero(g.variants == v)[0][0])
        row = jtu.tree_map(lambda x: x[b], got)
        masked = jax.tree.map(lambda x: x[b], P)
        assert_tree_allclose(row, _host(jaxtvfc.simulate((g.config, masked), KEY).summary), rtol=1e-9, atol=1e-10,
                             name=f"seed {v} masked")
        if s.config.edges in (SPARSE, graph.complete(N)):
            checked.append(v)
            assert_tree_allclose(row, _host(jaxtvfc.simulate(s, KEY).summary), rtol=1e-9, atol=1e-10,
                                 name=f"seed {v} static")
        # Table columns: lambda_2 of the variant's own graph, the attacked agents' degrees.
        np.testing.assert_allclose(pl.variants.loc[v, "lambda_2"], graph.algebraic_connectivity(N, s.config.edges),
                                   rtol=1e-9, atol=1e-12)
        assert pl.variants.loc[v, "degree[1]"] == graph.degrees(s.config)[0]
        assert pl.variants.loc[v, "degree[3]"] == graph.degrees(s.config)[2]
    assert checked == [12, 16, 17]
    assert "degree[2]" not in pl.variants.columns
    # Same Config and shapes, new numbers: cached. Agent 3 (1-based) cut off in one variant (a
    # traced run does not validate): every number stays finite.
    w = np.asarray(P.edge_weights).copy()
    w[0, [k for k, e in enumerate(g.config.edges) if 2 in e]] = 0.0
    # (the significance gate off: its NaN irm / recovery_rate are by design, any other NaN is not)
    iso = P._replace(edge_weights=jnp.asarray(w), dip_min_depth=jnp.zeros_like(P.dip_min_depth))
    assert np.asarray(graph.present_degrees(g.config, iso.edge_weights[0]))[2] == 0
    out = engine.run(g.config, iso, KEY, vary=g.varying, noise="common", engine="vmap").summary
    assert engine.cache_size() <= before + 1
    for name, x in out._asdict().items():
        if name not in jaxtvfc.metrics.GROWTH_NAN:  # those are NaN where nothing was fitted (by design)
            assert np.all(np.isfinite(np.asarray(x, float))), name


def test_disconnected_mask_is_refused_naming_the_field():
    sc = _member()
    cfg_m, p_m = graph.as_masked(sc.config, sc.params)
    w = np.asarray(p_m.edge_weights).copy()
    for k, e in enumerate(cfg_m.edges):
        if 3 in e:
            w[k] = 0.0  # agent 4 (1-based) alone
    with pytest.raises(GraphError) as info:
        jaxtvfc.simulate((cfg_m, p_m._replace(edge_weights=jnp.asarray(w))))
    assert info.value.field == "edge_weights"
    assert "[[1, 2, 3], [4]]" in info.value.message, info.value.message
    # Through the scenario loader the field is the TOML key.
    doc = tiny.sections(MEMBER)
    doc["graph"] = dict(kind="explicit", edges=[[1, 2], [2, 3], [3, 4]], weights=[1.0, 0.0, 1.0])
    with pytest.raises(GraphError) as info:
        jaxtvfc.make_scenario(**doc)
    assert info.value.field == "graph.weights" and "disconnected" in info.value.message
    doc["graph"]["weights"] = [1.0, 1.0, -0.5]
    with pytest.raises(jaxtvfc.ScenarioError) as info:
        jaxtvfc.make_scenario(**doc)
    assert info.value.field == "graph.weights[2]"
    # The superset must hold every edge.
    with pytest.raises(GraphError) as info:
        graph.as_masked(sc.config, sc.params, graph.ring(N))
    assert info.value.field == "graph.edges" and "[(1, 3)]" in info.value.message


def test_host_helpers_lambda_2_and_degrees():
    sc = jaxtvfc.with_params(_member(), edge_weights=np.ones(len(SPARSE)))
    cfg_m, p_m = graph.as_masked(sc.config, sc.params)
    lam_sparse = graph.algebraic_connectivity(N, SPARSE)
    np.testing.assert_allclose(lam_sparse, 2.0, rtol=1e-12)  # K4 less one edge: eigenvalues 0, 2, 4, 4
    np.testing.assert_allclose(graph.lambda_2(cfg_m, p_m.edge_weights), lam_sparse, rtol=1e-12)
    np.testing.assert_allclose(graph.lambda_2(sc.config, sc.params.edge_weights), lam_sparse, rtol=1e-12)
    np.testing.assert_array_equal(graph.host_degrees(cfg_m, p_m.edge_weights), graph.degrees(sc.config))
    np.testing.assert_array_equal(graph.degrees(sc.config), [3, 2, 3, 2])
    np.testing.assert_array_equal(np.asarray(graph.present_degrees(cfg_m, p_m.edge_weights)),
                                  graph.degrees(sc.config))
    # Batched: (B, E) -> (B,), (B, N); attacked agents 1 and 3 (1-based).
    wb = np.stack([np.asarray(p_m.edge_weights), np.ones(cfg_m.n_edges)])
    lam = graph.lambda_2(cfg_m, wb)
    np.testing.assert_allclose(lam, [lam_sparse, N], rtol=1e-12)  # complete graph: lambda_2 = N
    deg = graph.attacked_degrees(cfg_m, wb, sc.params.attack_on)
    np.testing.assert_array_equal(deg, [[3, -1, 3, -1], [3, -1, 3, -1]])
    # Scattered weights sit on the superset's slots of the sparse edges, zero elsewhere.
    weights = np.asarray(_member().params.edge_weights)
    w = np.asarray(graph.as_masked(_member().config, _member().params)[1].edge_weights)
    sup = graph.complete(N)
    for e, x in zip(SPARSE, weights):
        assert w[sup.index(e)] == x
    assert np.count_nonzero(w) == len(SPARSE) and w[sup.index((1, 3))] == 0.0
