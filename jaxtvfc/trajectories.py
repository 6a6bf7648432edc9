r"""Desired motion: formation centre :math:`h^d(t)` and offsets :math:`\bar h_i(t)`.

Each agent's desired position is :math:`h_i(t) = h^d(t) + \bar h_i(t)` (``eq:control:input``
uses :math:`h_i, \dot h_i, \ddot h_i`). Everything here is a pure function of ``t`` and the Params
numbers; :func:`desired` gets the exact first and second derivatives by forward-mode autodiff
(``jax.jvp`` of ``jax.jvp``), so no finite differences enter the feed-forward.

Families of :math:`h^d` (static, :class:`~jaxtvfc.config.Trajectory`):

* ``lemniscate``: :math:`h^d_a = c_a + A_a g_a(t)` with
  :math:`g = [\sin\omega t/(\cos\omega t - 3),\ \cos(\omega t/2)/(\cos\omega t - 3),\ \cos\omega t]`.
  With :math:`A = [-5/2, -12/5]`, :math:`\omega = 2\pi/15` this is the simulation section's 2-D
  curve; with :math:`A = [1.3, -1.2, 0.2]`, :math:`c = [0, 0, 0.7]` Scenario 2's 3-D curve.
* ``stationary``: :math:`h^d = c` (Scenario 1: ``[0, 0, 0.9]``).
* ``circle``: :math:`c + A \odot [\cos\omega t, \sin\omega t, 0]`.
* ``keyframes``: waypoints joined by quintic smoothstep (C2), held before the first and after the
  last.

Formation offsets are keyframes ``(K, N, n)`` reached at ``t_reach`` and left at ``t_leave``, with a
quintic smoothstep in between (C2 transitions), plus the experiments' vertical offsets
:math:`A_z \sin(\omega_z t + i\pi)` (agent i = 1..N) on the last axis when n = 3.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxtvfc._types import AgentVector, Float, ScalarLike, Vector
from jaxtvfc.config import Config, Params, Trajectory
from jaxtvfc.errors import ScenarioError

__all__ = [
    "SHAPES",
    "center_position",
    "desired",
    "desired_position",
    "formation_offset",
    "shape_offsets",
    "smoothstep",
]

SHAPES = ("hexagon", "polygon", "rectangle", "triangle", "line")


def smoothstep(s):
    r"""Quintic smoothstep :math:`6s^5 - 15s^4 + 10s^3` on :math:`s` clipped to [0, 1] (C2)."""
    s = jnp.clip(s, 0.0, 1.0)
    return s * s * s * (s * (6.0 * s - 15.0) + 10.0)


def _ramp(t, t0, t1):
    """Smoothstep from 0 at t0 to 1 at t1 (a unit step at t1 when t1 <= t0)."""
    dur = t1 - t0
    safe = jnp.where(dur > 0, dur, 1.0)
    return jnp.where(dur > 0, smoothstep((t - t0) / safe), (t >= t1).astype(safe.dtype))


def center_position(cfg: Config, params: Params, t: ScalarLike) -> Vector:
    """Formation centre :math:`h^d(t)`, shape ``(n,)``."""
    c, A, w = params.traj_center, params.traj_amplitude, params.traj_omega
    kind = cfg.trajectory
    if kind == Trajectory.STATIONARY:
        return c + 0.0 * t
    if kind == Trajectory.LEMNISCATE:
        den = jnp.cos(w * t) - 3.0
        g = jnp.stack([jnp.sin(w * t) / den, jnp.cos(0.5 * w * t) / den, jnp.cos(w * t)])
        return c + A * g[: cfg.dim]
    if kind == Trajectory.CIRCLE:
        g = jnp.stack([jnp.cos(w * t), jnp.sin(w * t), 0.0 * t])
        return c + A * g[: cfg.dim]
    if kind == Trajectory.KEYFRAMES:
        wp, tt = params.traj_waypoints, params.traj_times
        pos = wp[0]
        for m in range(1, wp.shape[0]):
            pos = pos + _ramp(t, tt[m - 1], tt[m]) * (wp[m] - wp[m - 1])
        return pos
    raise ScenarioError("trajectory", f"unknown kind {kind!r}")  # pragma: no cover


def formation_offset(cfg: Config, params: Params, t: ScalarLike) -> AgentVector:
    r"""Offsets :math:`\bar h_i(t)`, shape ``(N, n)``."""
    off, times = params.formation_offsets, params.formation_times
    h = off[0]
    for k in range(1, off.shape[0]):
        h = h + _ramp(t, times[k - 1, 1], times[k, 0]) * (off[k] - off[k - 1])
    if cfg.dim == 3:
        i = jnp.arange(1, cfg.n_agents + 1, dtype=h.dtype)
        z = params.z_wave_amp * jnp.sin(params.z_wave_omega * t + i * jnp.pi)
        h = h.at[:, 2].add(z)
    return h


def desired_position(cfg: Config, params: Params, t: ScalarLike) -> AgentVector:
    r""":math:`h_i(t) = h^d(t) + \bar h_i(t)`, shape ``(N, n)``."""
    return center_position(cfg, params, t)[None, :] + formation_offset(cfg, params, t)


def desired(cfg: Config, params: Params, t: ScalarLike):
    r"""Desired position, velocity and acceleration of every agent at time ``t``.

    Returns:
        ``(h, h_dot, h_ddot)``, each ``(N, n)``; the derivatives are exact (nested ``jax.jvp``).
    """
    t = jnp.asarray(t, params.kappa_f.dtype)

    def pos(s):
        return desired_position(cfg, params, s)

    def pos_and_vel(s):
        return jax.jvp(pos, (s,), (jnp.ones_like(s),))

    (h, hd), (_, hdd) = jax.jvp(pos_and_vel, (t,), (jnp.ones_like(t),))
    return h, hd, hdd


def _perimeter_points(vertices: np.ndarray, n_points: int) -> np.ndarray:
    """``n_points`` points evenly spaced along a closed polygon, starting at its first vertex."""
    v = np.asarray(vertices, dtype=float)
    seg = np.roll(v, -1, axis=0) - v
    lengths = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    s = np.arange(n_points) * cum[-1] / n_points
    k = np.minimum(np.searchsorted(cum, s, side="right") - 1, len(v) - 1)
    return v[k] + seg[k] * (s - cum[k])[:, None] / lengths[k][:, None]


def shape_offsets(name: str, n_agents: int, dim: int, size: float = 1.0) -> Float[np.ndarray, "n_agents dim"]:
    """Offsets of a named formation, centred on the origin (host-side, NumPy).

    Args:
        name: ``hexagon``/``polygon`` (regular N-gon of circumradius ``size``), ``rectangle``
            (2 size x size, agents evenly on its perimeter from a corner: for N = 6 the corners and
            the long sides' midpoints), ``triangle`` (equilateral of circumradius ``size``, agents
            evenly on its perimeter: for N = 6 vertices and midpoints), ``line`` (length 2 size).
        n_agents: N.
        dim: n; the offsets lie in the first two axes.
        size: scale [m].

    Raises:
        ScenarioError: unknown shape name.
    """
    if name in ("hexagon", "polygon"):
        ang = 2 * np.pi * np.arange(n_agents) / n_agents
        pts = size * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    elif name == "rectangle":
        verts = size * np.array([[-1.0, 0.5], [1.0, 0.5], [1.0, -0.5], [-1.0, -0.5]])
        pts = _perimeter_points(verts, n_agents)
    elif name == "triangle":
        ang = np.pi / 2 + 2 * np.pi * np.arange(3) / 3
        verts = size * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        pts = _perimeter_points(verts, n_agents)
    elif name == "line":
        pts = np.stack([np.linspace(-size, size, n_agents), np.zeros(n_agents)], axis=1)
    else:
        raise ScenarioError("formation.shape", f"unknown shape {name!r}; allowed: {', '.join(SHAPES)}")
    pts = pts - pts.mean(axis=0)
    out = np.zeros((n_agents, dim))
    out[:, :2] = pts
    return out
