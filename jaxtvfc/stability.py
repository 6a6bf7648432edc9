r"""The exact stability reference of the attacked closed loop, host side (NumPy/SciPy).

The fitted exponent ``growth_rate`` (:mod:`jaxtvfc.metrics`) is a Monte Carlo measurement; this
module gives the number it measures: the growth exponent of the linearized closed loop of a
constant-gain mode (``none``: raw GPS in the global term, no gain tuning) while the attacks are on.

**Derivation.** Controller ``eq:control:input`` with the deceived GPS of ``eq:deception_attack`` in
the engine's general form (:func:`jaxtvfc.attacks.deceive`),
:math:`x^g_i = \delta_i x_i + \Delta_i + r_i(t - t_s) - c_{ai}\xi_i` on attacked agents,
:math:`\xi_i = \dot{\tilde x}_i + \kappa_{ai}\tilde x_i + \kappa_f e_i` (``eq:cls:xi``; the attacker's
gain :math:`\kappa_{ai}` is ``attack_xi_nominal`` of the nominal gain and the rest of the current one:
the same number without tuning), :math:`e = (L\otimes I_n)\tilde x`. With
:math:`\tilde x = x - h`, :math:`\tilde v = \dot x - \dot h`, the global term is
:math:`x^g_i - h_i = \delta_i\tilde x_i - c_{ai}\xi_i + [(\delta_i - 1)h_i + \Delta_i + r_i(t-t_s)]`; the
bracket is a *forcing* (it does not depend on the state), so it sets the forced transient but not
the exponent. The feedforward :math:`\ddot h_i` cancels, and the error dynamics are
:math:`\ddot{\tilde x} = U_x\tilde x + U_v\tilde v + \text{forcing}` with (block rows per agent,
:math:`S = \mathrm{blkdiag}(\sigma_i)`, :math:`K = \mathrm{diag}(\kappa_{gi})`,
:math:`K_a = \mathrm{diag}(\kappa_{ai})`, :math:`D = \mathrm{diag}(\delta_i)`, :math:`C = \mathrm{diag}(c_{ai})`
on attacked agents, :math:`\delta = 1, c = 0` elsewhere, each :math:`\otimes I_n`,
:math:`L_n = L\otimes I_n`)

.. math::
    U_x = -KSD + KCS(K_a + \kappa_f L_n) - \kappa_f S L_n ,\qquad
    U_v = -S - K + KCS - \kappa_f L_n .

Without attack (:math:`D = I, C = 0`) this is :math:`\dot\xi = -S\xi` (``eq:cls:xi``, Theorem 1).
With :math:`\delta = 1` the attacked agent's :math:`\xi_i` obeys
:math:`\dot\xi_i = \sigma_i(\kappa_{gi}c_{ai} - 1)\xi_i` exactly (the paper's Sec. III-B Lyapunov
derivative :math:`\dot V = (\kappa_g c_a - 1)\xi^T\xi`, NOTES item 1), so the exponent is
:math:`\max(\sigma(\kappa_g c_a - 1), \text{the stable modes})` for any graph, :math:`\kappa_f` and
matrix :math:`\sigma`. With :math:`\delta \ne 1` (U-hybrid) the term :math:`-\kappa_g\sigma(\delta - 1)\tilde x_i`
feeds the tracking error back into :math:`\xi_i` and the boundary moves: at :math:`\kappa_f = 0`,
per agent and axis, :math:`\det = \kappa_g\sigma(\delta - \kappa_g c_a)`, unstable iff
:math:`\kappa_g c_a > \delta` (or the trace :math:`\sigma(\kappa_g c_a - 1) - \kappa_g > 0`).

* **continuous** exponent: :math:`\max\operatorname{Re}\lambda(A)`,
  :math:`A = \begin{bmatrix}0 & I\\ U_x & U_v\end{bmatrix}` (1/s);
* **sampled** exponent, the engine's own loop (:mod:`jaxtvfc._simulate`: the command is computed
  from the state at :math:`t_k` and held over the step, the plant integrated by the exact ZOH of
  :func:`jaxtvfc.dynamics.zoh_step`): :math:`z_{k+1} = (\Phi + \Gamma[U_x\ U_v])z_k` with
  :math:`\Phi = \begin{bmatrix}I & \Delta t I\\ 0 & I\end{bmatrix}`,
  :math:`\Gamma = \begin{bmatrix}\Delta t^2/2\, I\\ \Delta t I\end{bmatrix}`, exponent
  :math:`\ln\rho(\Phi + \Gamma[U_x\ U_v])/\Delta t` (1/s). This, not the explicit-Euler
  :math:`\ln(1 + \Delta t\lambda)/\Delta t`, is what ``growth_rate`` converges to.

With isotropic gains (:math:`\sigma_i = s_i I_n`) the loop is the same for every axis and the
eigenproblem is solved on one axis (:math:`2N` states); a matrix :math:`\sigma` couples the axes and
the full :math:`2Nn` system is used.

Valid where the engine's loop is this linear system: mode ``none`` (no tuning, raw GPS), no
actuator lag, no latency, ``sense_every = command_every = 1``, no replay delay. The noise does not
change the exponent; saturation (``realism.u_max`` finite) is ignored: the reference is the
unsaturated loop, which a saturating run leaves once its command hits the bound. Elsewhere
:func:`unsupported` names why and the sweep column is NaN. The attacks are taken as all on at once (the regime after the last onset,
windows ending after the horizon).
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

__all__ = [
    "Exponents",
    "SWEEP_COLUMNS",
    "boundary",
    "closed_loop_gain",
    "continuous_exponent",
    "exponents",
    "sampled_exponent",
    "scenario_exponents",
    "sweep_columns",
    "unsupported",
]

SWEEP_COLUMNS = ("growth_exact", "growth_exact_ct")
"""Host-side sweep columns (``metrics = ["growth_exact", ...]``): the sampled-data and the
continuous exponent of each row's linearized loop (NaN where :func:`unsupported`)."""


class Exponents(NamedTuple):
    """Growth exponents of the linearized attacked loop (1/s)."""

    continuous: float
    sampled: float


def _agents(x, N: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(x, dtype=np.float64), (N,)).copy()


def _sigma_blocks(sigma, N: int) -> np.ndarray:
    s = np.asarray(sigma, dtype=np.float64)
    if s.ndim == 0:
        s = s.reshape(1, 1)
    if s.ndim == 1:  # one isotropic number per agent
        return np.broadcast_to(s.reshape(-1, 1, 1), (N, 1, 1)).copy()
    return np.broadcast_to(s, (N,) + s.shape[-2:]).copy()


def _isotropic(blocks: np.ndarray) -> Optional[np.ndarray]:
    """The per-agent numbers s_i where every sigma_i = s_i I, else None."""
    n = blocks.shape[-1]
    s = blocks[:, 0, 0]
    if np.allclose(blocks, s[:, None, None] * np.eye(n), rtol=0.0, atol=0.0):
        return s
    return None


def closed_loop_gain(laplacian, sigma, kappa_g, kappa_f, delta, c_a, attacked, kappa_attack=None):
    r"""The linear feedback :math:`\ddot{\tilde x} = U_x\tilde x + U_v\tilde v` of the attacked loop
    (module docstring), ``eq:control:input`` with ``eq:deception_attack``.

    Args:
        laplacian: weighted Laplacian :math:`L` ``(N, N)`` (:func:`jaxtvfc.graph.laplacian`).
        sigma: :math:`\sigma_i`: a number, ``(N,)`` numbers, one ``(n, n)`` matrix or ``(N, n, n)``.
        kappa_g: :math:`\kappa_{gi}`, a number or ``(N,)``.
        kappa_f: :math:`\kappa_f`.
        delta: :math:`\delta_i` (a number or ``(N,)``; only attacked agents' count).
        c_a: :math:`c_{ai}` (a number or ``(N,)``; only attacked agents' count).
        attacked: which agents are under attack ``(N,)`` (bool or 0/1).
        kappa_attack: the gain in the attacker's :math:`\xi` (default ``kappa_g``).

    Returns:
        ``(U_x, U_v)``, each ``(N n, N n)`` with agent-major rows (index ``i n + axis``); ``n = 1``
        when ``sigma`` is isotropic (one axis stands for all).
    """
    L = np.asarray(laplacian, dtype=np.float64)
    N = L.shape[0]
    blocks = _sigma_blocks(sigma, N)
    iso = _isotropic(blocks)
    if iso is not None:
        blocks = iso.reshape(N, 1, 1)
    n = blocks.shape[-1]
    on = np.broadcast_to(np.asarray(attacked), (N,)) > 0
    kg = _agents(kappa_g, N)
    ka = kg if kappa_attack is None else _agents(kappa_attack, N)
    d = np.where(on, _agents(delta, N), 1.0)
    c = np.where(on, _agents(c_a, N), 0.0)
    I_n = np.eye(n)
    S = np.zeros((N * n, N * n))
    for i in range(N):
        S[i * n:(i + 1) * n, i * n:(i + 1) * n] = blocks[i]
    diag = lambda v: np.kron(np.diag(v), I_n)  # noqa: E731
    Ln = np.kron(L, I_n)
    K, Ka, D, C = diag(kg), diag(ka), diag(d), diag(c)
    kf = float(kappa_f)
    U_x = -K @ S @ D + K @ C @ S @ (Ka + kf * Ln) - kf * S @ Ln
    U_v = -S - K + K @ C @ S - kf * Ln
    return U_x, U_v


def continuous_exponent(U_x, U_v) -> float:
    r""":math:`\max\operatorname{Re}\lambda\begin{bmatrix}0 & I\\ U_x & U_v\end{bmatrix}` (1/s)."""
    m = U_x.shape[0]
    A = np.block([[np.zeros((m, m)), np.eye(m)], [U_x, U_v]])
    return float(np.max(np.linalg.eigvals(A).real))


def sampled_exponent(U_x, U_v, dt: float) -> float:
    r""":math:`\ln\rho(\Phi + \Gamma[U_x\ U_v])/\Delta t` of the engine's ZOH step (1/s)."""
    m = U_x.shape[0]
    eye = np.eye(m)
    Phi = np.block([[eye, dt * eye], [np.zeros((m, m)), eye]])
    Gam = np.vstack([0.5 * dt * dt * eye, dt * eye])
    M = Phi + Gam @ np.hstack([U_x, U_v])
    rho = float(np.max(np.abs(np.linalg.eigvals(M))))
    return float(np.log(rho) / dt) if rho > 0 else -np.inf


def exponents(laplacian, sigma, kappa_g, kappa_f, delta, c_a, attacked, dt: float,
              kappa_attack=None) -> Exponents:
    """Both exponents of :func:`closed_loop_gain`'s loop (continuous, and sampled at ``dt``)."""
    U_x, U_v = closed_loop_gain(laplacian, sigma, kappa_g, kappa_f, delta, c_a, attacked, kappa_attack)
    return Exponents(continuous_exponent(U_x, U_v), sampled_exponent(U_x, U_v, dt))


def unsupported(cfg) -> Optional[str]:
    """Why the engine's loop of ``cfg`` is not the linear system of this module (None when it is).

    Config-level reasons only; :func:`scenario_exponents` also checks the Params (actuator lag,
    replay delay).
    """
    from jaxtvfc.config import Mode

    if cfg.mode != Mode.NONE:
        return f"mode {cfg.mode.value!r} (the reference is for mode 'none': raw GPS, constant gains)"
    for name in ("latency_steps",):
        if getattr(cfg, name) != 0:
            return f"realism.{name} = {getattr(cfg, name)} (the reference needs 0)"
    for name in ("sense_every", "command_every"):
        if getattr(cfg, name) != 1:
            return f"realism.{name} = {getattr(cfg, name)} (the reference needs 1)"
    return None


def _laplacian(cfg, edge_weights) -> np.ndarray:
    import jaxtvfc.graph as graph

    return graph._host_laplacian(cfg.n_agents, cfg.edges, np.asarray(edge_weights, dtype=np.float64))


def _row_exponents(cfg, p: dict) -> Exponents:
    """Exponents of one scenario given its Params leaves as NumPy arrays (NaN where unsupported)."""
    nan = Exponents(np.nan, np.nan)
    if float(np.asarray(p["actuator_tau"])) != 0.0 or np.any(np.asarray(p["attack_delay"]) > 0):
        return nan
    kg = np.asarray(p["kappa_g"], dtype=np.float64)
    nom = float(np.asarray(p["attack_xi_nominal"]))
    return exponents(_laplacian(cfg, p["edge_weights"]), p["sigma"], kg, p["kappa_f"], p["attack_scale"],
                     p["attack_ca"], np.asarray(p["attack_on"]) > 0, cfg.dt,
                     kappa_attack=nom * kg + (1.0 - nom) * kg)


def scenario_exponents(scenario) -> Exponents:
    """:func:`exponents` of a scenario's attacked loop (its Laplacian, gains and attack numbers).

    Args:
        scenario: a :class:`~jaxtvfc.scenario.Scenario` or ``(Config, Params)``.

    Raises:
        ValueError: the scenario's loop is not the reference's (:func:`unsupported`, actuator lag,
            replay delay), naming the field.
    """
    cfg, params = scenario[0], scenario[1]
    why = unsupported(cfg)
    if why is None and float(np.asarray(params.actuator_tau)) != 0.0:
        why = "realism.actuator_tau != 0 (the reference needs no actuator lag)"
    if why is None and np.any(np.asarray(params.attack_delay) > 0):
        why = "attack[].delay > 0 (a replay attack is not a linear feedback of the current state)"
    if why is not None:
        raise ValueError(f"no exact stability reference: {why}")
    return _row_exponents(cfg, {k: np.asarray(v) for k, v in params._asdict().items()})


def boundary(scenario, delta: Optional[float] = None, *, sampled: bool = True, ca_max: float = 1e3,
             grid: int = 400) -> float:
    r"""The :math:`\kappa_g c_a` at which the exponent crosses 0, for the scenario's gains and graph.

    The attacked agents' :math:`c_a` is set to one value :math:`c` (and :math:`\delta` to ``delta``
    when given); the first sign change of the exponent over a log grid of :math:`c` in
    ``(0, ca_max]`` is bracketed and refined with :func:`scipy.optimize.brentq` (the exponent is
    continuous in :math:`c`). Returned as :math:`\kappa_g c` of the first attacked agent (the
    product of ``eq:control:input``'s gain and the attack's; NaN when no crossing is found).

    Args:
        scenario: a :class:`~jaxtvfc.scenario.Scenario` or ``(Config, Params)`` (mode ``none``).
        delta: the attacked agents' :math:`\delta` (default: the scenario's).
        sampled: the engine's sampled-data exponent (default) or the continuous one.
        ca_max: the largest :math:`c` searched.
        grid: points of the bracketing grid.
    """
    from scipy.optimize import brentq

    cfg, params = scenario[0], scenario[1]
    scenario_exponents(scenario)  # refuses an unsupported loop with its reason
    p = {k: np.asarray(v) for k, v in params._asdict().items()}
    on = p["attack_on"] > 0
    if not on.any():
        raise ValueError("no exact stability boundary: no agent is attacked (attack[].agent)")
    if delta is not None:
        p["attack_scale"] = np.where(on, float(delta), p["attack_scale"])
    pick = 1 if sampled else 0

    def f(c: float) -> float:
        q = dict(p, attack_ca=np.where(on, c, p["attack_ca"]))
        return _row_exponents(cfg, q)[pick]

    cs = np.concatenate([[0.0], np.geomspace(1e-4, ca_max, grid)])
    vals = np.array([f(c) for c in cs])
    sign = np.nonzero(np.diff(np.sign(vals)) != 0)[0]
    if sign.size == 0:
        return float("nan")
    j = int(sign[0])
    c_star = float(brentq(f, cs[j], cs[j + 1], xtol=1e-13, rtol=np.float64(1e-12), full_output=False))  # type: ignore[arg-type]
    return float(np.asarray(p["kappa_g"]).reshape(-1)[int(np.argmax(on))] * c_star)


def sweep_columns(cfg, leaves: dict, n: int, varying, names) -> dict:
    """The host-side stability columns of a sweep chunk (:data:`SWEEP_COLUMNS` asked in ``names``).

    Args:
        cfg: the group's Config.
        leaves: the chunk's Params leaves by name (batched on axis 0 where in ``varying``).
        n: rows in the chunk.
        varying: names of the batched leaves.
        names: the spec's metric names.

    Returns:
        ``{column: (n,) array}`` for the asked columns (NaN rows where the loop is unsupported).
    """
    asked = [c for c in SWEEP_COLUMNS if c in names]
    if not asked:
        return {}
    out = {c: np.full(n, np.nan) for c in asked}
    if unsupported(cfg) is not None:
        return out
    keys = ("actuator_tau", "attack_delay", "kappa_g", "attack_xi_nominal", "edge_weights", "sigma", "kappa_f",
            "attack_scale", "attack_ca", "attack_on")
    cache: dict = {}
    for r in range(n):
        row = {k: np.asarray(leaves[k])[r] if k in varying else np.asarray(leaves[k]) for k in keys}
        sig = tuple(np.ascontiguousarray(row[k], dtype=np.float64).tobytes() for k in keys)
        if sig not in cache:
            cache[sig] = _row_exponents(cfg, row)
        ex = cache[sig]
        if "growth_exact" in out:
            out["growth_exact"][r] = ex.sampled
        if "growth_exact_ct" in out:
            out["growth_exact_ct"][r] = ex.continuous
    return out
