r"""Undirected weighted sensing graph: builders, Laplacian, connectivity, neighbour gathers.

The graph's *edge set* is static structure (a tuple in :class:`~jaxtvfc.config.Config`); its
*weights* :math:`w_{ij}` are dynamic numbers (``Params.edge_weights``). In traced code agents reach
their neighbours through a padded ``(N, D)`` table (:func:`jaxtvfc.config.neighbour_table`), so the
cost is O(N D), not O(N^2). The weighted Laplacian :math:`L = D - A` (``eq:cls:xi`` uses
:math:`(L \otimes I_n)\tilde x`) is provided densely for analysis and tests.
"""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import networkx as nx
import numpy as np

from jaxtvfc._linalg import slot_dot
from jaxtvfc._types import AgentVector, Array, EdgeVector, Float
from jaxtvfc.config import Config, neighbour_table
from jaxtvfc.errors import GraphError

__all__ = [
    "algebraic_connectivity",
    "check_connected",
    "complete",
    "degrees",
    "displacement",
    "gather_neighbours",
    "k_nearest",
    "laplacian",
    "laplacian_apply",
    "neighbour_mask",
    "neighbour_weights",
    "path",
    "random_connected",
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
    """Symmetrized k-nearest-neighbour graph of ``positions`` ``(N, n)``."""
    pos = np.asarray(positions, dtype=float)
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    nearest = np.argsort(d, axis=1)[:, :k]
    return _canon((i, int(j)) for i in range(len(pos)) for j in nearest[i])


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
        g = nx.Graph()
        g.add_nodes_from(range(n_agents))
        g.add_edges_from(edges)
        comps = [sorted(int(v) + 1 for v in c) for c in nx.connected_components(g)]
        raise GraphError(
            "graph.edges",
            f"sensing graph is disconnected (lambda_2 = {lam2:.3g}); components (1-based): {comps}",
        )
    return lam2


def neighbour_weights(cfg: Config, edge_weights) -> Float[Array, "n_agents max_deg"]:
    """Per-slot weights ``(N, D)``, zero on padded slots."""
    _, eid, mask = neighbour_table(cfg.n_agents, cfg.edges)
    return jnp.where(mask, jnp.asarray(edge_weights)[eid], 0.0)


def neighbour_mask(cfg: Config) -> np.ndarray:
    """Boolean ``(N, D)`` mask of real neighbour slots."""
    return neighbour_table(cfg.n_agents, cfg.edges)[2]


def degrees(cfg: Config) -> np.ndarray:
    """Number of neighbours :math:`n_i` of each agent ``(N,)``."""
    return neighbour_mask(cfg).sum(axis=1)


def gather_neighbours(cfg: Config, x: AgentVector) -> EdgeVector:
    """``out[i, s] = x[j]`` for the s-th neighbour j of agent i (padded slots give ``x[i]``)."""
    idx, _, _ = neighbour_table(cfg.n_agents, cfg.edges)
    return x[idx]


def displacement(cfg: Config, x: AgentVector) -> EdgeVector:
    r"""Relative displacement :math:`x_j - x_i` per neighbour slot (``eq:update_r``), 0 if padded."""
    mask = neighbour_mask(cfg)[..., None]
    return jnp.where(mask, gather_neighbours(cfg, x) - x[:, None, :], 0.0)


def laplacian_apply(cfg: Config, edge_weights, x: AgentVector) -> AgentVector:
    r""":math:`((L \otimes I_n) x)_i = \sum_j w_{ij} (x_i - x_j)` via the neighbour table."""
    w = neighbour_weights(cfg, edge_weights)
    return -slot_dot(w, displacement(cfg, x))
