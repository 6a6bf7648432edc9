"""Sensing graph (``jaxtvfc.graph``): builders, weighted Laplacian vs networkx, connectivity, gathers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np
import pytest

from jaxtvfc import graph
from jaxtvfc.config import Config
from jaxtvfc.errors import GraphError, ScenarioError

N = 7
_POSITIONS = np.random.default_rng(3).normal(size=(N, 2))  # generic: no distance ties

BUILDERS = {
    "ring": lambda: graph.ring(N),
    "path": lambda: graph.path(N),
    "star": lambda: graph.star(N, 2),
    "complete": lambda: graph.complete(N),
    "ring_with_chords": lambda: graph.ring_with_chords(N),
    "k_nearest": lambda: graph.k_nearest(_POSITIONS, 2),
    "random_connected": lambda: graph.random_connected(N, 0.35, seed=11),
    "random_geometric": lambda: graph.random_geometric(N, 0.8, seed=4),
}

# networkx's own generators for the structured builders (0-based).
NX_REFERENCE = {
    "ring": lambda: nx.cycle_graph(N),
    "path": lambda: nx.path_graph(N),
    "star": lambda: nx.relabel_nodes(nx.star_graph(N - 1), {0: 2, 2: 0}),
    "complete": lambda: nx.complete_graph(N),
}


def _nx_graph(edges, weights) -> nx.Graph:
    g = nx.Graph()
    g.add_nodes_from(range(N))
    for (i, j), w in zip(edges, weights):
        g.add_edge(i, j, weight=float(w))
    return g


def _assert_canonical(edges):
    assert isinstance(edges, tuple) and all(isinstance(e, tuple) and len(e) == 2 for e in edges)
    assert all(0 <= i < j < N for i, j in edges), edges
    assert list(edges) == sorted(set(edges)), "edges must be sorted and unique"


@pytest.mark.parametrize("name", list(BUILDERS))
def test_laplacian_of_each_builder(name):
    edges = BUILDERS[name]()
    _assert_canonical(edges)
    w = np.random.default_rng(len(name)).uniform(0.2, 3.0, size=len(edges))
    L = np.asarray(graph.laplacian(N, edges, jnp.asarray(w)))
    assert L.dtype == np.float64
    np.testing.assert_allclose(L.sum(axis=1), 0.0, atol=1e-12)
    np.testing.assert_array_equal(L, L.T)
    eig = np.linalg.eigvalsh(L)
    assert eig[0] > -1e-10, "Laplacian must be PSD"
    g = _nx_graph(edges, w)
    np.testing.assert_allclose(
        L, nx.laplacian_matrix(g, nodelist=range(N), weight="weight").toarray(), atol=1e-13
    )
    lam2 = graph.check_connected(N, edges, w)
    assert lam2 > 0
    assert lam2 == pytest.approx(graph.algebraic_connectivity(N, edges, w), rel=1e-12)
    assert lam2 == pytest.approx(nx.algebraic_connectivity(g, weight="weight", tol=1e-12), rel=1e-6)
    if name in NX_REFERENCE:
        assert set(edges) == {tuple(sorted(e)) for e in NX_REFERENCE[name]().edges()}


def test_unit_weight_laplacian_is_degree_minus_adjacency():
    edges = graph.ring_with_chords(N)
    L = np.asarray(graph.laplacian(N, edges, jnp.ones(len(edges))))
    g = _nx_graph(edges, np.ones(len(edges)))
    A = nx.to_numpy_array(g, nodelist=range(N), weight=None)
    np.testing.assert_array_equal(L, np.diag(A.sum(axis=1)) - A)
    # Known closed form: the ring's lambda_2 = 2 - 2 cos(2 pi / N).
    assert graph.algebraic_connectivity(N, graph.ring(N)) == pytest.approx(
        2 - 2 * np.cos(2 * np.pi / N), rel=1e-12
    )


def test_k_nearest_is_the_symmetrized_knn_graph():
    k = 2
    edges = set(graph.k_nearest(_POSITIONS, k))
    d = np.linalg.norm(_POSITIONS[:, None] - _POSITIONS[None], axis=-1)
    nearest = {i: set(np.argsort(d[i])[1 : k + 1].tolist()) for i in range(N)}
    want = {tuple(sorted((i, j))) for i in range(N) for j in nearest[i]}
    assert edges == want
    deg = np.bincount(np.array(sorted(edges)).ravel(), minlength=N)
    assert np.all(deg >= k)


def test_random_connected_is_seeded_and_reproducible():
    a = graph.random_connected(10, 0.3, seed=5)
    b = graph.random_connected(10, 0.3, seed=5)
    assert a == b
    draws = {graph.random_connected(10, 0.3, seed=s) for s in range(6)}
    assert len(draws) > 1, "different seeds should give different graphs"
    for edges in draws:
        g = nx.Graph(edges)
        g.add_nodes_from(range(10))
        assert nx.is_connected(g)


def test_random_connected_gives_up_with_graph_error():
    with pytest.raises(GraphError, match="no connected") as info:
        graph.random_connected(6, 0.0, seed=0, max_tries=3)
    assert info.value.field == "graph.p"


def test_check_connected_rejects_disconnected_graph_naming_components():
    edges = ((0, 1), (1, 2), (3, 4))
    with pytest.raises(GraphError) as info:
        graph.check_connected(6, edges, np.ones(3))
    err = info.value
    assert isinstance(err, ScenarioError) and err.field == "graph.edges"
    msg = str(err)
    assert "disconnected" in msg
    # Components in 1-based numbering: {1,2,3}, {4,5} and the isolated agent 6.
    for comp in ("[1, 2, 3]", "[4, 5]", "[6]"):
        assert comp in msg, msg


@pytest.mark.parametrize("name", ["ring", "star", "ring_with_chords", "random_connected"])
def test_laplacian_apply_equals_dense_product(name):
    edges = BUILDERS[name]()
    cfg = Config(n_agents=N, dim=3, edges=edges)
    apply = jax.jit(lambda w, x: graph.laplacian_apply(cfg, w, x))
    key = jax.random.key(0)
    for _ in range(3):
        key, kw, kx = jax.random.split(key, 3)
        w = jax.random.uniform(kw, (len(edges),), minval=0.1, maxval=2.0, dtype=jnp.float64)
        x = jax.random.normal(kx, (N, 3), dtype=jnp.float64)
        dense = graph.laplacian(N, edges, w) @ x
        np.testing.assert_allclose(np.asarray(apply(w, x)), np.asarray(dense), rtol=1e-12, atol=1e-12)


def test_neighbour_table_degrees_and_displacement():
    edges = graph.star(N, 0)
    cfg = Config(n_agents=N, dim=2, edges=edges)
    np.testing.assert_array_equal(graph.degrees(cfg), [N - 1] + [1] * (N - 1))
    x = jnp.asarray(np.random.default_rng(0).normal(size=(N, 2)))
    disp = np.asarray(graph.displacement(cfg, x))
    mask = graph.neighbour_mask(cfg)
    nbrs = np.asarray(graph.gather_neighbours(cfg, x))
    np.testing.assert_array_equal(disp[~mask], 0.0)  # padded slots contribute nothing
    np.testing.assert_allclose(disp[mask], (nbrs - np.asarray(x)[:, None])[mask], atol=0)


def test_default_six_agent_graph_keeps_agents_1_and_4_apart():
    edges = graph.ring_with_chords(6)
    assert (0, 3) not in edges  # 1-based agents 1 and 4: the paper's attacked agents
    assert edges == ((0, 1), (0, 5), (1, 2), (1, 5), (2, 3), (2, 4), (3, 4), (4, 5))  # ring + 2-6, 3-5
    assert graph.check_connected(6, edges) == pytest.approx(nx.algebraic_connectivity(nx.Graph(list(edges)), tol=1e-12),
                                                            rel=1e-6)
    deg = np.bincount(np.array(edges).ravel(), minlength=6)
    assert set(deg.tolist()) <= {2, 3}


def _dense_knn(pos, k):
    """The k-nearest-neighbour graph from the full (N, N) distance table, ties to the lower agent."""
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    nearest = np.argsort(d, axis=1, kind="stable")[:, :k]
    return graph._canon((i, int(j)) for i in range(len(pos)) for j in nearest[i])


@pytest.mark.parametrize("n,k", [(30, 1), (30, 3), (200, 5)])
def test_k_nearest_tree_equals_the_dense_table_with_ties(n, k):
    """The k-d tree builder (O(N k log N)) gives the dense table's graph, also on a lattice and a
    regular polygon, where many distances tie past the tree's candidates."""
    rng = np.random.default_rng(n + k)
    side = int(np.ceil(np.sqrt(n)))
    lattice = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n].astype(float)
    th = 2 * np.pi * np.arange(n) / n
    for pos in (rng.normal(size=(n, 2)), lattice, np.stack([np.cos(th), np.sin(th)], 1)):
        assert graph.k_nearest(pos, k) == _dense_knn(pos, k)


def test_random_geometric_is_seeded_connected_and_within_its_radius():
    a = graph.random_geometric(300, graph.geometric_radius(300), seed=2)
    assert a == graph.random_geometric(300, graph.geometric_radius(300), seed=2)
    assert a != graph.random_geometric(300, graph.geometric_radius(300), seed=3)
    assert a == graph._canon(a) and nx.is_connected(nx.Graph(list(a)))
    with pytest.raises(GraphError, match="graph.radius"):
        graph.random_geometric(300, 0.01, seed=0, max_tries=3)


def test_lambda_2_dense_rows_unchanged_and_sparse_above_the_dense_limit():
    """Up to DENSE_LAMBDA_MAX agents: the batched dense eigvalsh's values, bit for bit (one solve
    per distinct row); above: the sparse Lanczos, against the ring's and path's closed forms."""
    rng = np.random.default_rng(0)
    cfg = Config(n_agents=12, edges=graph.ring_with_chords(12))
    w = rng.uniform(0.1, 2.0, size=(4, 3, cfg.n_edges))
    w[2] = w[0]
    want = np.linalg.eigvalsh(graph._host_laplacian(12, cfg.edges, w))[..., 1]
    assert np.array_equal(graph.lambda_2(cfg, w), want)
    n = graph.DENSE_LAMBDA_MAX + 500
    ring = Config(n_agents=n, edges=graph.ring(n))
    np.testing.assert_allclose(graph.lambda_2(ring, np.ones((2, n))), 2 - 2 * np.cos(2 * np.pi / n), rtol=1e-8)
    path = Config(n_agents=n, edges=graph.path(n))
    np.testing.assert_allclose(graph.lambda_2(path, 0.5 * np.ones(n - 1)), 0.5 * (2 - 2 * np.cos(np.pi / n)),
                               rtol=1e-8)
