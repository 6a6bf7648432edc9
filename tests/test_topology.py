"""Topology variants as data: a masked superset graph runs the same scenario as the sparse graph.

``Config.edges`` is the slot structure, ``Params.edge_weights`` > 0 marks the present edges
(:func:`jaxtvfc.graph.present`). Checked here:

* the masked complete graph equals the sparse static graph (noise off), every output of
  :func:`jaxtvfc.simulate` (trajectory every step and summary) to 1e-12, modes none/cl/cl_gain,
  2-D and 3-D;
* a batch of different masks over one Config through :func:`jaxtvfc.engine.run`
  compiles once and equals each static-graph run;
* a disconnected mask is refused host-side naming the field; traced code stays finite for an
  isolated agent (double ``where``);
* ``vmap``/``jit``/``grad`` over ``edge_weights``;
* the NumPy references (plain loops and batched) agree on a masked graph, with noise;
* the host-side helpers (``as_masked``, ``lambda_2``, degrees);
* the sweep planner merges Configs that differ only in ``edges`` (20 random graphs of one N) into
  one group on the complete graph, equal to the static runs, with ``lambda_2`` and the attacked
  agents' degrees in the variant table (all 20 static runs: the ``slow`` test).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.random as jr
import jax.tree_util as jtu
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import graph
from jaxtvfc import engine
from jaxtvfc._simulate import simulate_one
from tests.reference import closed_loop_np as ref
from jaxtvfc.analysis import numpy_batched
from jaxtvfc.errors import GraphError
from tests.helpers import assert_tree_allclose, run_kernel, tol

TOL = 1e-12
N = 6
# Ring 1-...-6 plus chords 2-6 and 3-5: degrees 2 and 3 (padded slots), non-unit weights.
SPARSE = graph.ring_with_chords(N)
WEIGHTS = [1.0, 0.5, 1.5, 1.0, 2.0, 0.8, 1.2, 0.9]


def _scenario(mode="cl_gain", dim=2, edges=SPARSE, weights=WEIGHTS, noisy=False, record_every=1, **kw):
    bias = [[1.0, -0.5, 0.2][:dim], [-0.6, 0.4, -0.3][:dim]]
    return jaxtvfc.make_scenario(
        scenario=dict(n_agents=N, dim=dim, mode=mode, duration=1.0, noise=noisy, record_every=record_every,
                      **kw.pop("scenario", {})),
        graph=dict(kind="explicit", edges=[[i + 1, j + 1] for i, j in edges], weights=list(weights)),
        attack=[dict(agent=1, kind="additive", t_start=0.3, bias=bias[0]),
                dict(agent=4, kind="hybrid", t_start=0.5, delta=1.2, bias=bias[1])],
        tuning=dict(t_tune=0.2),
        metrics=dict(window=[0.2, 0.8]),
        **kw,
    )


def _host(tree):
    return jtu.tree_map(np.asarray, jax.device_get(tree))


@pytest.mark.slow  # 68 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("mode", ["none", "cl", "cl_gain"])
def test_masked_complete_graph_equals_sparse_static_graph(mode, dim):
    sc = _scenario(mode, dim)
    cfg_m, p_m = graph.as_masked(sc.config, sc.params)
    assert cfg_m.edges == graph.complete(N) and cfg_m.max_degree == N - 1 > sc.config.max_degree
    want = _host(jaxtvfc.simulate(sc, record_every=1))
    got = _host(jaxtvfc.simulate((cfg_m, p_m), record_every=1))
    assert_tree_allclose(got, want, rtol=TOL, atol=TOL, name=f"{mode}/{dim}d")
    # The attack is rejected at some steps, so the cooperative-localization fallback is exercised.
    assert not want.trajectory.accepted.all()


@pytest.mark.slow  # 30 s in the measured default run: out of the few-minute suite
def test_batch_of_masks_compiles_once_and_equals_static_runs():
    graphs = [graph.path(N), graph.star(N), SPARSE, graph.random_connected(N, 0.4, 1)]
    rng = np.random.default_rng(0)
    statics = [_scenario("cl_gain", 2, g, rng.uniform(0.5, 1.5, len(g)), record_every=0) for g in graphs]
    masked = [graph.as_masked(s.config, s.params) for s in statics]
    cfg_m = masked[0][0]
    assert all(c == cfg_m for c, _ in masked)  # one Config: one compiled kernel
    pb = engine.stack_params([p for _, p in masked])
    before = engine.cache_size()
    got = engine.run(cfg_m, pb, jr.key(0)).summary
    assert engine.cache_size() == before + 1
    engine.run(cfg_m, pb, jr.key(0)).summary  # same Config, same shapes: cached
    assert engine.cache_size() == before + 1
    for i, s in enumerate(statics):
        want = _host(jaxtvfc.simulate(s, record_every=0).summary)
        assert_tree_allclose(jtu.tree_map(lambda x: x[i], got), want, rtol=TOL, atol=TOL, name=f"graph {i}")


def test_disconnected_mask_is_refused_naming_the_field():
    sc = _scenario(edges=graph.path(N), weights=np.ones(N - 1))
    cfg_m, p_m = graph.as_masked(sc.config, sc.params)
    w = np.asarray(p_m.edge_weights).copy()
    w[graph.complete(N).index((1, 2))] = 0.0  # cut the path between agents 2 and 3 (1-based)
    with pytest.raises(GraphError) as info:
        jaxtvfc.simulate((cfg_m, p_m._replace(edge_weights=jnp.asarray(w))))
    assert info.value.field == "edge_weights"
    assert "[[1, 2], [3, 4, 5, 6]]" in info.value.message, info.value.message
    # Through the scenario loader the field is the TOML key.
    with pytest.raises(GraphError) as info:
        _scenario(edges=graph.path(N), weights=[1.0, 0.0, 1.0, 1.0, 1.0])
    assert info.value.field == "graph.weights" and "disconnected" in info.value.message
    with pytest.raises(jaxtvfc.ScenarioError) as info:
        _scenario(weights=[1.0] * 7 + [-0.5])
    assert info.value.field == "graph.weights[7]"
    # The superset must hold every edge.
    full = _scenario()
    with pytest.raises(GraphError) as info:
        graph.as_masked(full.config, full.params, graph.ring(N))
    assert info.value.field == "graph.edges" and "[(2, 6), (3, 5)]" in info.value.message


@pytest.mark.slow  # 16 s in the measured default run: out of the few-minute suite
def test_isolated_agent_in_traced_code_stays_finite():
    """Validation refuses it, but a traced run (no validation) must not produce NaN."""
    sc = _scenario("cl_gain", record_every=0)
    cfg_m, p_m = graph.as_masked(sc.config, sc.params)
    w = np.asarray(p_m.edge_weights).copy()
    for k, (i, j) in enumerate(cfg_m.edges):
        if 2 in (i, j):
            w[k] = 0.0  # agent 3 (1-based) has no present neighbour
    p_iso = p_m._replace(edge_weights=jnp.asarray(w))
    assert np.asarray(graph.present_degrees(cfg_m, p_iso.edge_weights))[2] == 0

    def loss(weights):
        return simulate_one(cfg_m, p_iso._replace(edge_weights=weights), jr.key(0), 0).summary.restoration_window

    out = _host(jax.jit(simulate_one, static_argnames=("cfg", "record_every"))(cfg_m, p_iso, jr.key(0), 0))
    for name, x in out.summary._asdict().items():
        assert np.all(np.isfinite(np.asarray(x, float))), name
    g = jax.jit(jax.grad(loss))(p_iso.edge_weights)
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.slow  # 26 s in the measured default run: out of the few-minute suite
def test_vmap_jit_grad_over_edge_weights():
    sc = _scenario("cl", record_every=0)
    cfg_m, p_m = graph.as_masked(sc.config, sc.params)
    w0 = np.asarray(p_m.edge_weights)
    masks = np.stack([w0, w0, np.where(w0 > 0, 1.0, 0.0)])  # 0: as given; 2: unit weights
    masks[1, graph.complete(N).index((0, 3))] = 0.7  # 1: the absent edge 1-4 (1-based) added
    key = jr.key(3)
    run = jax.jit(jax.vmap(lambda w: simulate_one(cfg_m, p_m._replace(edge_weights=w), key, 0).summary))
    got = _host(run(jnp.asarray(masks)))
    for b in range(len(masks)):
        want = _host(jaxtvfc.simulate((cfg_m, p_m._replace(edge_weights=jnp.asarray(masks[b]))), key,
                                      record_every=0).summary)
        assert_tree_allclose(jtu.tree_map(lambda x: x[b], got), want, rtol=1e-12, atol=1e-12, name=f"variant {b}")

    def loss(w):
        return simulate_one(cfg_m, p_m._replace(edge_weights=w), key, 0).summary.restoration_window

    g = np.asarray(jax.jit(jax.grad(loss))(p_m.edge_weights))
    assert np.all(np.isfinite(g))
    assert np.any(g[w0 > 0] != 0.0)  # the present weights move the loss
    # Central difference on one present weight.
    k = int(np.nonzero(w0 > 0)[0][0])
    eps = 1e-6
    e = np.zeros_like(w0)
    e[k] = eps
    fd = (float(jax.jit(loss)(jnp.asarray(w0 + e))) - float(jax.jit(loss)(jnp.asarray(w0 - e)))) / (2 * eps)
    np.testing.assert_allclose(g[k], fd, rtol=1e-4, atol=1e-9)


@pytest.mark.slow  # 7 s in the measured default run: out of the few-minute suite
def test_numpy_references_agree_on_a_masked_graph():
    """Noise on: the slot layout is the superset's; both references follow the presence rule."""
    sc = _scenario("cl_gain", 2, noisy=True, record_every=0, noise=dict(gps=1e-3, vel=1e-3, rel=1e-3, relvel=1e-3))
    cfg_m, p_m = graph.as_masked(sc.config, sc.params)
    cfg_m = cfg_m.replace(duration=0.6)
    noise = ref.standard_noise(cfg_m, cfg_m.n_steps, seed=4)
    got = run_kernel(cfg_m, p_m, noise)
    want = ref.run_reference(cfg_m, p_m, ref.noise_fn_from(noise))
    t = tol(np.float64)
    assert_tree_allclose({k: got[k] for k in ref.STEP_FIELDS}, {k: want[k] for k in ref.STEP_FIELDS}, **t)
    assert_tree_allclose({k: got["summary"][k] for k in ref.SUMMARY_FIELDS},
                         {k: np.asarray(want["summary"][k]) for k in ref.SUMMARY_FIELDS}, **t)
    # Batched NumPy: two masks in one batch vs the kernel, shared noise.
    w1 = np.asarray(p_m.edge_weights).copy()
    w1[graph.complete(N).index((0, 2))] = 1.3  # add edge 1-3
    pb = engine.stack_params([p_m, p_m._replace(edge_weights=jnp.asarray(w1))])
    pd = {name: np.asarray(v, np.float64) for name, v in p_m._asdict().items()}
    nb = numpy_batched.run_batched(
        cfg_m, pb, 2, lambda k: {a: noise[a][k] for a in noise}, lambda t: ref.desired_motion(cfg_m, pd, t)
    )
    for b, p in enumerate([p_m, p_m._replace(edge_weights=jnp.asarray(w1))]):
        want_b = run_kernel(cfg_m, p, noise)["summary"]
        assert set(ref.SUMMARY_FIELDS) <= set(nb)  # the reference's summary (no growth/resilience family)
        for f in (f for f in want_b if f in nb):
            np.testing.assert_allclose(np.asarray(nb[f][b], float), np.asarray(want_b[f], float),
                                       **t, err_msg=f"{b}: {f}")


def test_host_helpers_lambda_2_and_degrees():
    sc = _scenario(weights=np.ones(len(SPARSE)))
    cfg_m, p_m = graph.as_masked(sc.config, sc.params)
    lam_sparse = graph.algebraic_connectivity(N, SPARSE)
    np.testing.assert_allclose(graph.lambda_2(cfg_m, p_m.edge_weights), lam_sparse, rtol=1e-12)
    np.testing.assert_allclose(graph.lambda_2(sc.config, sc.params.edge_weights), lam_sparse, rtol=1e-12)
    np.testing.assert_array_equal(graph.host_degrees(cfg_m, p_m.edge_weights), graph.degrees(sc.config))
    np.testing.assert_array_equal(np.asarray(graph.present_degrees(cfg_m, p_m.edge_weights)),
                                  graph.degrees(sc.config))
    # Batched: (B, E) -> (B,), (B, N); attacked agents 1 and 4 (1-based).
    wb = np.stack([np.asarray(p_m.edge_weights), np.ones(cfg_m.n_edges)])
    lam = graph.lambda_2(cfg_m, wb)
    np.testing.assert_allclose(lam, [lam_sparse, N], rtol=1e-12)  # complete graph: lambda_2 = N
    deg = graph.attacked_degrees(cfg_m, wb, sc.params.attack_on)
    np.testing.assert_array_equal(deg, [[2, -1, -1, 2, -1, -1], [5, -1, -1, 5, -1, -1]])
    # Scattered weights sit on the superset's slots of the sparse edges, zero elsewhere.
    w = np.asarray(graph.as_masked(sc.config, sc.params._replace(edge_weights=jnp.asarray(WEIGHTS)))[1].edge_weights)
    sup = graph.complete(N)
    for e, x in zip(SPARSE, WEIGHTS):
        assert w[sup.index(e)] == x
    assert np.count_nonzero(w) == len(SPARSE)


def _random_graph_sweep(tmp_path, checked):
    """``graph.seed`` over 20 random graphs: one group on the complete graph, equal to the static
    runs of the ``checked`` seeds (each static graph is its own compile); table columns for all."""
    from jaxtvfc.sweep.spec import load_spec, plan, variant_document

    (tmp_path / "base.toml").write_text(
        '[scenario]\nn_agents = 6\nduration = 0.6\nmode = "cl_gain"\nnoise = false\nrecord_every = 0\n'
        '[graph]\nkind = "random"\np = 0.4\n'
        '[tuning]\nt_tune = 0.1\n[metrics]\nwindow = [0.1, 0.5]\n'
        '[[attack]]\nagent = 1\nkind = "additive"\nt_start = 0.2\nbias = [1.0, -0.5]\n'
    )
    path = tmp_path / "spec.toml"
    path.write_text('[sweep]\nbase = "base.toml"\n[[sweep.grid]]\nkey = "graph.seed"\nrange = [0, 20]\n')
    spec = load_spec(path)
    pl = plan(spec)
    assert len(pl.groups) == 1
    g = pl.groups[0]
    assert g.config.edges == graph.complete(N) and g.size == 20 and "edge_weights" in g.varying
    statics = [jaxtvfc.make_scenario(**variant_document(spec, (v,))) for v in range(20)]
    assert len({s.config.edges for s in statics}) > 10  # the seeds do draw different graphs
    P = g.params._replace(**{n: jnp.broadcast_to(x, (g.size,) + x.shape)
                             for n, x in g.params._asdict().items() if n not in g.varying})
    before = engine.cache_size()
    got = engine.run(g.config, P, jr.key(0), vary=g.varying).summary
    assert engine.cache_size() <= before + 1  # one kernel for the 20 graphs (none if a test before compiled it)
    for v, s in enumerate(statics):
        b = int(np.nonzero(g.variants == v)[0][0])
        if v in checked:
            want = _host(jaxtvfc.simulate(s, record_every=0).summary)
            assert_tree_allclose(jtu.tree_map(lambda x: x[b], got), want, rtol=TOL, atol=TOL, name=f"seed {v}")
        # Table columns: lambda_2 of the variant's own graph, the attacked agent's degree.
        np.testing.assert_allclose(pl.variants.loc[v, "lambda_2"], graph.algebraic_connectivity(N, s.config.edges),
                                   rtol=1e-9, atol=1e-12)
        assert pl.variants.loc[v, "degree[1]"] == graph.degrees(s.config)[0]
    assert "degree[2]" not in pl.variants.columns


@pytest.mark.slow  # 33 s in the measured default run: out of the few-minute suite
def test_sweep_plan_merges_random_graphs_into_one_group(tmp_path):
    _random_graph_sweep(tmp_path, checked=(0, 7, 13, 19))


@pytest.mark.slow
def test_sweep_plan_random_graphs_every_seed_equals_its_static_run(tmp_path):
    _random_graph_sweep(tmp_path, checked=range(20))
