r"""Undirected weighted sensing graph: builders, Laplacian, connectivity, neighbour gathers.

The graph's *edge set* is static structure (a tuple in :class:`~jaxtvfc.config.Config`); its
*weights* :math:`w_{ij}` are dynamic numbers (``Params.edge_weights``). In traced code agents reach
their neighbours through a padded ``(N, D)`` table (:func:`neighbour_table`), so the
cost is O(N D), not O(N^2). The weighted Laplacian :math:`L = D - A` (``eq:cls:xi`` uses
:math:`(L \otimes I_n)\tilde x`) is provided densely for analysis and tests.

Topology as data. ``Config.edges`` is the *slot structure* (which pairs may be neighbours); an edge
is *present* when its weight is > 0 (0 = absent). Every consumer reads presence through
:func:`present` / :func:`present_degrees`: the controller's Laplacian (a zero weight contributes
nothing), the relative readings (absent slots read 0, like padding), the cooperative-localization
fallback (sum and count over present neighbours only) and the performance index (unit weights,
averaged over present neighbours). So a masked superset (e.g. the complete graph with 0 weights)
runs the same scenario as the sparse static graph, and many topologies of one N share one
compiled kernel (:func:`as_masked`). Connectivity of the present edges is a host-side check
(:func:`jaxtvfc.defaults.validate`).
"""

from __future__ import annotations

import functools
import itertools

import jax.numpy as jnp
import networkx as nx
import numpy as np

from jaxtvfc._linalg import slot_dot, small_sum
from jaxtvfc._types import AgentVector, Array, Bool, EdgeVector, Float, Int
from jaxtvfc.config import Config, Params, components
from jaxtvfc.errors import GraphError

__all__ = [
    "neighbour_table",
    "algebraic_connectivity",
    "as_masked",
    "attacked_degrees",
    "check_connected",
    "complete",
    "degrees",
    "host_degrees",
    "lambda_2",
    "displacement",
    "gather_neighbours",
    "k_nearest",
    "laplacian",
    "laplacian_apply",
    "neighbour_mask",
    "neighbour_weights",
    "path",
    "present",
    "present_degrees",
    "random_connected",
    "random_geometric",
    "geometric_radius",
    "ring",
    "ring_with_chords",
    "star",
]

Edges = tuple[tuple[int, int], ...]


def _canon(edges) -> Edges:
    out = sorted({(min(int(i), int(j)), max(int(i), int(j))) for i, j in edges if i != j})
    return tuple(out)


def ring(n_agents: int) -> Edges:
    """Cycle 0-1-...-(N-1)-0."""
    return _canon((i, (i + 1) % n_agents) for i in range(n_agents))


def path(n_agents: int) -> Edges:
    """Path 0-1-...-(N-1)."""
    return _canon((i, i + 1) for i in range(n_agents - 1))


def star(n_agents: int, center: int = 0) -> Edges:
    """Star with hub ``center``."""
    return _canon((center, j) for j in range(n_agents) if j != center)


def complete(n_agents: int) -> Edges:
    """Complete graph."""
    return _canon(itertools.combinations(range(n_agents), 2))


def ring_with_chords(n_agents: int, chords=((1, 5), (2, 4))) -> Edges:
    """Ring plus extra chords (0-based pairs).

    The default for N = 6 is the ring plus chords 2-6 and 3-5 (1-based): connected, every agent
    has degree 2 or 3, and agents 1 and 4 (the paper's attacked agents) are *not* neighbours —
    the paper's topology figure is empty (NOTES item 5).
    """
    chords = tuple(c for c in chords if max(c) < n_agents)
    return _canon(ring(n_agents) + tuple(chords))


def k_nearest(positions, k: int) -> Edges:
    """Symmetrized k-nearest-neighbour graph of ``positions`` ``(N, n)``: each agent joined to the
    ``k`` others nearest to it (equal distances: the lower agent number first), then symmetrized.

    O(N k log N) through a k-d tree (``scipy.spatial.KDTree``), not an ``(N, N)`` distance table:
    each agent's ``k + 8`` nearest candidates are sorted by (distance, agent); an agent whose
    candidates end in a tie with its k-th neighbour takes every agent within that distance.
    """
    from scipy.spatial import KDTree

    pos = np.asarray(positions, dtype=float)
    n = len(pos)
    k = int(min(k, n - 1))
    if k <= 0:
        return ()
    tree = KDTree(pos)
    m = min(n, k + 9)  # the agent itself, k neighbours, 8 more to see ties past the k-th
    dist, idx = tree.query(pos, k=m)
    dist, idx = dist.reshape(n, m), idx.reshape(n, m)
    edges = []
    for i in range(n):
        d, j = dist[i], idx[i]
        keep = j != i
        d, j = d[keep], j[keep]
        order = np.lexsort((j, d))
        d, j = d[order], j[order]
        if m < n and d[-1] <= d[k - 1]:  # a tie may reach past the candidates: take the whole ball
            ball = np.array([a for a in tree.query_ball_point(pos[i], d[k - 1]) if a != i], dtype=np.int64)
            db = np.linalg.norm(pos[ball] - pos[i], axis=-1)
            order = np.lexsort((ball, db))
            j = ball[order]
        edges.extend((i, int(a)) for a in j[:k])
    return _canon(edges)


def random_geometric(n_agents: int, radius: float, seed: int, max_tries: int = 1000) -> Edges:
    """Seeded random geometric graph: N points uniform in the unit square, joined when at most
    ``radius`` apart (pairs from a k-d tree, ``scipy.spatial.KDTree.query_pairs``: O(N log N + E);
    connectivity from ``scipy.sparse.csgraph``), redrawn until connected.

    Raises:
        GraphError: no connected draw within ``max_tries`` (radius too small).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import KDTree

    rng = np.random.default_rng(seed)
    for _ in range(max_tries):
        pts = rng.uniform(size=(n_agents, 2))
        pairs = KDTree(pts).query_pairs(radius, output_type="ndarray").reshape(-1, 2)
        adj = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n_agents, n_agents))
        if connected_components(adj, directed=False)[0] == 1:
            pairs = np.sort(pairs, axis=1)
            pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
            return tuple((int(i), int(j)) for i, j in pairs)
    raise GraphError("graph.radius", f"no connected random geometric graph on {n_agents} agents with radius "
                     f"{radius} in {max_tries} draws (the connectivity threshold is about sqrt(ln N / (pi N)) "
                     f"= {np.sqrt(np.log(max(n_agents, 2)) / (np.pi * n_agents)):.3g})")


def geometric_radius(n_agents: int) -> float:
    r"""Default radius of :func:`random_geometric`: twice the connectivity threshold
    :math:`\sqrt{\ln N / (\pi N)}` (connected with high probability, mean degree about
    :math:`4 \ln N`), capped at :math:`\sqrt 2` (the unit square's diagonal)."""
    return float(min(2.0 * np.sqrt(np.log(max(n_agents, 2)) / (np.pi * n_agents)), np.sqrt(2.0)))


def random_connected(n_agents: int, p: float, seed: int, max_tries: int = 1000) -> Edges:
    """Seeded Erdos-Renyi G(N, p) graph, redrawn until connected.

    Raises:
        GraphError: no connected draw within ``max_tries`` (p too small).
    """
    rng = np.random.default_rng(seed)
    for _ in range(max_tries):
        g = nx.gnp_random_graph(n_agents, p, seed=int(rng.integers(2**31)))
        if nx.is_connected(g):
            return _canon(g.edges())
    raise GraphError("graph.p", f"no connected G({n_agents}, {p}) graph in {max_tries} draws")


def laplacian(n_agents: int, edges: Edges, weights) -> Float[Array, "n_agents n_agents"]:
    r"""Weighted Laplacian :math:`L = D - A` (dense, differentiable in the weights)."""
    w = jnp.asarray(weights)
    idx = np.asarray(edges, dtype=np.int32).reshape(-1, 2)
    A = jnp.zeros((n_agents, n_agents), w.dtype)
    A = A.at[idx[:, 0], idx[:, 1]].add(w).at[idx[:, 1], idx[:, 0]].add(w)
    return jnp.diag(A.sum(axis=1)) - A


def algebraic_connectivity(n_agents: int, edges: Edges, weights=None) -> float:
    r"""Second-smallest Laplacian eigenvalue :math:`\lambda_2` (host-side)."""
    w = np.ones(len(edges)) if weights is None else np.asarray(weights, dtype=float)
    L = np.asarray(laplacian(n_agents, edges, w), dtype=np.float64)
    return float(np.sort(np.linalg.eigvalsh(L))[1])


def check_connected(n_agents: int, edges: Edges, weights=None, tol: float = 1e-9) -> float:
    r"""Return :math:`\lambda_2`, raising if the graph is disconnected.

    Raises:
        GraphError: :math:`\lambda_2 \le` tol, naming the components found.
    """
    lam2 = algebraic_connectivity(n_agents, edges, weights)
    if lam2 <= tol:
        w = np.ones(len(edges)) if weights is None else np.asarray(weights, dtype=float)
        comps = components(n_agents, [e for e, x in zip(edges, w) if x > 0])
        raise GraphError(
            "graph.edges",
            f"sensing graph is disconnected (lambda_2 = {lam2:.3g}); components (1-based): {comps}",
        )
    return lam2


def neighbour_weights(cfg: Config, edge_weights) -> Float[Array, "n_agents max_deg"]:
    """Per-slot weights ``(N, D)``, zero on padded slots (and on absent edges: their weight is 0)."""
    _, eid, mask = neighbour_table(cfg.n_agents, cfg.edges)
    return jnp.where(mask, jnp.asarray(edge_weights)[eid], 0.0)


def neighbour_mask(cfg: Config) -> np.ndarray:
    """Boolean ``(N, D)`` mask of the neighbour *slots* of the static structure (host constant)."""
    return neighbour_table(cfg.n_agents, cfg.edges)[2]


def degrees(cfg: Config) -> np.ndarray:
    """Number of neighbour slots of each agent ``(N,)`` (the degrees when every weight is > 0)."""
    return neighbour_mask(cfg).sum(axis=1)


def present(cfg: Config, edge_weights) -> Bool[Array, "n_agents max_deg"]:
    """``(N, D)``: slot s of agent i is a real slot *and* its edge's weight is > 0 (traceable).

    The one presence rule of the library: every consumer of the neighbours reads it (no copy).
    Its gradient is zero (a comparison); the weights themselves stay differentiable where used.
    """
    _, eid, mask = neighbour_table(cfg.n_agents, cfg.edges)
    return jnp.asarray(mask) & (jnp.asarray(edge_weights)[eid] > 0)


def present_degrees(cfg: Config, edge_weights) -> Int[Array, " n_agents"]:
    r"""Number of present neighbours :math:`n_i` of each agent ``(N,)``, int32 (traceable).

    May be 0 for an isolated agent of a masked graph (refused host-side, but traced code guards
    every division by it).
    """
    return small_sum(present(cfg, edge_weights).astype(jnp.int32), 1)


def gather_neighbours(cfg: Config, x: AgentVector) -> EdgeVector:
    """``out[i, s] = x[j]`` for the s-th neighbour j of agent i (padded slots give ``x[i]``)."""
    idx, _, _ = neighbour_table(cfg.n_agents, cfg.edges)
    return x[idx]


def displacement(cfg: Config, x: AgentVector, edge_weights=None) -> EdgeVector:
    r"""Relative displacement :math:`x_j - x_i` per neighbour slot (``eq:update_r``), 0 if padded
    and, given ``edge_weights``, 0 on absent edges (:func:`present`; one select either way)."""
    mask = neighbour_mask(cfg) if edge_weights is None else present(cfg, edge_weights)
    return jnp.where(mask[..., None], gather_neighbours(cfg, x) - x[:, None, :], 0.0)


def laplacian_apply(cfg: Config, edge_weights, x: AgentVector) -> AgentVector:
    r""":math:`((L \otimes I_n) x)_i = \sum_j w_{ij} (x_i - x_j)` via the neighbour table."""
    w = neighbour_weights(cfg, edge_weights)
    return -slot_dot(w, displacement(cfg, x))


# --- topology variants as data (host side) -------------------------------------------------------


def as_masked(cfg: Config, params: Params, superset_edges=None) -> tuple[Config, Params]:
    """The same scenario on a superset slot structure, the missing edges absent (weight 0).

    Runs equal the sparse static run up to rounding (summation order over the slots), every
    output, with noise on as well: the relative readings' noise is drawn per agent as their
    neighbour sums (:mod:`jaxtvfc.noise`, shape ``(N, n)``), not per slot, so the masked and the
    sparse run see the same draws (measured on Scenario 1, noise on, 3 s: every summary field
    and the recorded trajectory identical).

    Args:
        cfg: the scenario's structure (its ``edges`` must all lie in the superset).
        params: its numbers; ``edge_weights`` may carry leading batch axes ``(..., E)``.
        superset_edges: the slot structure to run on (default: the complete graph on N).

    Returns:
        ``(cfg_super, params_super)``: ``cfg`` with ``edges = superset_edges`` (canonical order),
        ``params`` with ``edge_weights`` scattered onto it (0 where absent), same dtype.

    Raises:
        GraphError: an edge of ``cfg`` is not in the superset.
    """
    sup = complete(cfg.n_agents) if superset_edges is None else _canon(superset_edges)
    pos = {e: k for k, e in enumerate(sup)}
    missing = [(i + 1, j + 1) for i, j in cfg.edges if (i, j) not in pos]
    if missing:
        raise GraphError("graph.edges", f"edges {missing} (1-based) are not in the superset")
    w = jnp.asarray(params.edge_weights)
    out = jnp.zeros(w.shape[:-1] + (len(sup),), w.dtype)
    out = out.at[..., np.array([pos[e] for e in cfg.edges], dtype=np.int32)].set(w)
    return cfg.replace(edges=sup), params._replace(edge_weights=out)


def _host_laplacian(n_agents: int, edges: Edges, weights) -> np.ndarray:
    w = np.asarray(weights, dtype=np.float64)
    idx = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    A = np.zeros(w.shape[:-1] + (n_agents, n_agents))
    A[..., idx[:, 0], idx[:, 1]] = w
    A[..., idx[:, 1], idx[:, 0]] = w
    return np.eye(n_agents) * A.sum(axis=-1)[..., None, :] - A


def lambda_2(cfg: Config, edge_weights) -> np.ndarray:
    r""":math:`\lambda_2` of the weighted Laplacian of the present edges (host side, NumPy).

    ``edge_weights`` ``(..., E)`` (batched variants) gives ``(...)``; absent edges (weight 0) add
    nothing to :math:`L`, so this is the connectivity of the graph the controller sees.

    Cost: one eigenproblem per *distinct* weight row (variants that share the graph share it).
    Up to :data:`DENSE_LAMBDA_MAX` agents each is the dense ``eigvalsh`` of the ``(N, N)``
    Laplacian; above, a sparse shift-invert Lanczos (``scipy.sparse.linalg.eigsh``, shift just
    below 0) on the O(N + E) sparse Laplacian, so a sweep of thousands of agents never builds an
    ``(N, N)`` table.
    """
    w = np.asarray(edge_weights, dtype=np.float64)
    batch = w.shape[:-1]
    rows = w.reshape(-1, w.shape[-1])
    uniq, inv = np.unique(rows, axis=0, return_inverse=True)
    lam = np.array([_lambda_2_one(cfg.n_agents, cfg.edges, u) for u in uniq])
    return lam[np.asarray(inv).reshape(-1)].reshape(batch)


DENSE_LAMBDA_MAX = 1000
"""Largest N whose :func:`lambda_2` is a dense ``eigvalsh`` (above: sparse Lanczos)."""


def _lambda_2_one(n_agents: int, edges: Edges, w: np.ndarray) -> float:
    if n_agents <= DENSE_LAMBDA_MAX:
        return float(np.linalg.eigvalsh(_host_laplacian(n_agents, edges, w))[1])
    from scipy.sparse import coo_matrix, diags
    from scipy.sparse.linalg import eigsh

    idx = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    A = coo_matrix((np.concatenate([w, w]), (np.concatenate([idx[:, 0], idx[:, 1]]),
                                             np.concatenate([idx[:, 1], idx[:, 0]]))),
                   shape=(n_agents, n_agents)).tocsc()
    L = (diags(np.asarray(A.sum(axis=1)).ravel()) - A).tocsc()
    # Shift below 0 by far less than any connected graph's lambda_2 at this N (a path's,
    # ~ (pi / N)^2 times its smallest weight, is the smallest): the two eigenvalues nearest the
    # shift are 0 and lambda_2, well separated after the inversion.
    scale = float(w[w > 0].min()) if np.any(w > 0) else 1.0
    sigma = -1e-3 * scale * (np.pi / n_agents) ** 2
    vals = eigsh(L, k=2, sigma=sigma, which="LM", return_eigenvectors=False)
    return float(np.sort(vals)[1])


def host_degrees(cfg: Config, edge_weights) -> np.ndarray:
    """Present degrees ``(..., N)`` (int) of ``edge_weights`` ``(..., E)``, host side."""
    w = np.asarray(edge_weights, dtype=np.float64)
    _, eid, mask = neighbour_table(cfg.n_agents, cfg.edges)
    return (mask & (w[..., eid] > 0)).sum(axis=-1)


def attacked_degrees(cfg: Config, edge_weights, attack_on) -> np.ndarray:
    """Present degree of each agent where attacked, -1 elsewhere: ``(..., N)`` (table columns)."""
    deg = host_degrees(cfg, edge_weights)
    on = np.broadcast_to(np.asarray(attack_on) > 0, deg.shape)
    return np.where(on, deg, -1)


@functools.lru_cache(maxsize=256)
def neighbour_table(n_agents: int, edges: tuple[tuple[int, int], ...]):
    """Padded neighbour lists of an undirected graph (host-side constants).

    Returns:
        ``(index, edge_id, mask)``, each ``(N, D)`` NumPy arrays: the neighbour agent, the edge it is
        reached by, and whether the slot is real (padded slots point at the agent itself, edge 0,
        and are masked out).
    """
    nbrs = [[] for _ in range(n_agents)]
    for eid, (i, j) in enumerate(edges):
        nbrs[i].append((j, eid))
        nbrs[j].append((i, eid))
    deg = max(1, max(len(x) for x in nbrs))
    index = np.tile(np.arange(n_agents)[:, None], (1, deg))
    edge_id = np.zeros((n_agents, deg), dtype=np.int32)
    mask = np.zeros((n_agents, deg), dtype=bool)
    for i, lst in enumerate(nbrs):
        for s, (j, eid) in enumerate(lst):
            index[i, s] = j
            edge_id[i, s] = eid
            mask[i, s] = True
    return index.astype(np.int32), edge_id, mask
