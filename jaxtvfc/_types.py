"""Shared array type aliases (jaxtyping) used on every public signature.

Dimension names: ``n_agents`` (N), ``dim`` (n, 2 or 3), ``max_deg`` (padded neighbour slots),
``n_edges`` (E), ``n_keyframes`` (K), ``n_waypoints`` (M).
"""

from __future__ import annotations

from typing import Union

import numpy as np
from jaxtyping import Array, Bool, Float, Int

Scalar = Float[Array, ""]
ScalarLike = Union[float, Scalar]
AgentScalar = Float[Array, " n_agents"]
AgentVector = Float[Array, "n_agents dim"]
AgentMatrix = Float[Array, "n_agents dim dim"]
EdgeVector = Float[Array, "n_agents max_deg dim"]
Matrix = Float[Array, "dim dim"]
Vector = Float[Array, " dim"]
AgentBool = Bool[Array, " n_agents"]
AgentInt = Int[Array, " n_agents"]
InfoMatrix = Union[Float[Array, " n_agents"], Float[Array, "n_agents dim dim"]]
"""Per-agent information matrices: ``(N, n, n)``, or ``(N,)`` scalars on the isotropic path."""
ArrayLike = Union[Array, np.ndarray, float]

__all__ = [
    "Array",
    "Bool",
    "Float",
    "Int",
    "Scalar",
    "ScalarLike",
    "AgentScalar",
    "AgentVector",
    "AgentMatrix",
    "EdgeVector",
    "Matrix",
    "Vector",
    "AgentBool",
    "AgentInt",
    "InfoMatrix",
    "ArrayLike",
]
