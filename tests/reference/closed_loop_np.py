r"""Plain NumPy reference of the whole closed loop (STYLE F25): slow, obvious, no JAX.

Written straight from the paper's equations with Python loops over time, agents and neighbours,
following the step semantics documented in :mod:`jaxtvfc._simulate` (and the metric definitions
of :mod:`jaxtvfc.metrics`). The only thing shared with the library is the neighbour-slot
convention :func:`jaxtvfc.graph.neighbour_table` (so that both sides can consume the same noise
array); everything else — desired motion and its derivatives, sensing, the deception formula,
``alg:1`` with one relative update per neighbour, the KL divergence in covariance form, the gain
tuning, ``eq:control:input``, the actuator and plant, divergence freezing, the attack-free twin
and every metric — is re-derived here.

Step k (time :math:`t_k = k\,\Delta t`) of one system (the attacked one, or the twin with the
attacks gated off):

1. sense the true state (``latency_steps`` old): GPS through the deception formula
   :math:`\delta x + \Delta + r(t - t_s) - c_a\xi` inside the window, velocity, relative
   displacement/velocity per neighbour, each plus ``std * standard normal``; readings refresh
   every ``sense_every`` steps and are held in between;
2. every ``command_every`` steps (held in between): ``alg:1`` (predict, trial GPS update, KL,
   beta, accept if KL < chi, else one ``eq:update_r`` update per neighbour), the tuning law
   ``eq:CL:gain:regu`` with projection, and ``eq:control:input``;
3. saturate, first-order actuator lag, exact ZOH;
4. flag divergence (tracking error above the bound or anything non-finite) and freeze;
5. score the true state at :math:`t_k`.

Public:

* :func:`run_reference` ``(cfg, params, noise_fn) -> dict`` of per-step arrays plus ``summary``.
* :func:`standard_noise` / :func:`noise_fn_from` pre-sample the standard normals for both sides.
* :func:`kl_gaussian_cov`, the textbook covariance-form Gaussian KL (the tests' covariance-form
  Kalman filter, ``tests/reference/kalman_np.py``, uses the same one).

It is a test oracle and lives with the tests (``tests.reference.closed_loop_np``, not in the
wheel). ``jaxtvfc bench`` run from a checkout loads it from this file for its "plain NumPy
reference" row; from an installed wheel that row is skipped with a line saying why.
"""

from __future__ import annotations

import copy
import math

import numpy as np

from jaxtvfc.graph import neighbour_table  # the one shared convention (neighbour slot order)


def kl_gaussian_cov(mu_p, Sigma_p, mu_q, Sigma_q):
    r"""Textbook :math:`D(\mathcal N(\mu_p,\Sigma_p)\,\|\,\mathcal N(\mu_q,\Sigma_q))` (covariance form):
    :math:`\tfrac12[(\mu_q-\mu_p)^T\Sigma_q^{-1}(\mu_q-\mu_p) + \mathrm{tr}(\Sigma_q^{-1}\Sigma_p) - n
    + \ln(\det\Sigma_q/\det\Sigma_p)]`."""
    mu_p, mu_q = np.asarray(mu_p, np.float64), np.asarray(mu_q, np.float64)
    Sigma_p, Sigma_q = np.asarray(Sigma_p, np.float64), np.asarray(Sigma_q, np.float64)
    n = mu_p.shape[0]
    d = mu_q - mu_p
    Sq_inv = np.linalg.inv(Sigma_q)
    _, logdet_q = np.linalg.slogdet(Sigma_q)
    _, logdet_p = np.linalg.slogdet(Sigma_p)
    return 0.5 * (d @ Sq_inv @ d + np.trace(Sq_inv @ Sigma_p) - n + logdet_q - logdet_p)


SUMMARY_FIELDS = (
    "restoration",
    "time_to_recover",
    "recovered",
    "min_index",
    "modified_restoration",
    "restoration_window",
    "mean_index_window",
    "detection_delay",
    "detected",
    "false_alarm_rate",
    "diverged",
    "diverged_time",
    "attack_onset",
)

STEP_FIELDS = (
    "time",
    "position",
    "gps",
    "estimate",
    "desired",
    "index",
    "index_ref",
    "kl",
    "beta",
    "kappa_g",
    "accepted",
    "xi",
    "command",
    "attack_active",
    "diverged",
)


# --------------------------------------------------------------------------------------------
# Noise
# --------------------------------------------------------------------------------------------


def standard_noise(cfg, n_steps: int, seed: int) -> dict:
    """Standard normals for ``n_steps`` steps: ``gps, vel, rel, relvel, relres``, each ``(T, N, n)``."""
    rng = np.random.default_rng(seed)
    N, n = cfg.n_agents, cfg.dim
    return {c: rng.standard_normal((n_steps, N, n)) for c in ("gps", "vel", "rel", "relvel", "relres")}


def relative_noise_sums(p, neighbours, noise) -> tuple:
    r"""Noise of the neighbour sums of relative readings, agent by agent (the loop's only use of them).

    Each agent's present neighbours j with weights :math:`w_j` and one :math:`\mathcal N(0,\sigma^2)`
    error per neighbour: the plain sum :math:`S` has variance :math:`n\sigma^2`, the weighted sum
    :math:`W` regresses on it with coefficient :math:`ar w = \sum_j w_j / n` and keeps a residual
    of variance :math:`\sigma^2\sum_j (w_j - ar w)^2`; the weighted relative-velocity sum has
    variance :math:`\sigma_v^2\sum_j w_j^2`. Drawn from ``rel`` (u), ``relres`` (v), ``relvel``.

    Returns:
        ``(S, W, V)``, lists of per-agent ``(n,)`` arrays.
    """
    S, W, V = [], [], []
    for i, nbrs in enumerate(neighbours):
        ws = [w for (_j, w) in nbrs]
        n_i = len(ws)
        if n_i == 0:
            S.append(np.zeros_like(noise["rel"][i]))
            W.append(np.zeros_like(noise["rel"][i]))
            V.append(p["noise_relvel"] * math.sqrt(sum(w * w for w in ws)) * noise["relvel"][i])
            continue
        w_bar = sum(ws) / n_i
        resid = math.sqrt(sum((w - w_bar) ** 2 for w in ws))
        u, v = noise["rel"][i], noise["relres"][i]
        S.append(p["noise_rel"] * math.sqrt(n_i) * u)
        W.append(p["noise_rel"] * (w_bar * math.sqrt(n_i) * u + resid * v))
        V.append(p["noise_relvel"] * math.sqrt(sum(w * w for w in ws)) * noise["relvel"][i])
    return S, W, V


def noise_fn_from(noise: dict):
    """``k -> {name: array[k]}`` over pre-sampled noise."""
    return lambda k: {name: arr[k] for name, arr in noise.items()}


# --------------------------------------------------------------------------------------------
# Desired motion h_i(t) = h^d(t) + hbar_i(t), with analytic first and second derivatives
# --------------------------------------------------------------------------------------------


def _smoothstep3(s):
    """Quintic smoothstep and its first two derivatives w.r.t. s (0 outside [0, 1])."""
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    if s >= 1.0:
        return 1.0, 0.0, 0.0
    return (
        6 * s**5 - 15 * s**4 + 10 * s**3,
        30 * s**4 - 60 * s**3 + 30 * s**2,
        120 * s**3 - 180 * s**2 + 60 * s,
    )


def _ramp3(t, t0, t1):
    """Smooth blend 0 -> 1 between t0 and t1 (a unit step at t1 if t1 <= t0), with d/dt, d2/dt2."""
    dur = t1 - t0
    if dur <= 0:
        return (1.0 if t >= t1 else 0.0), 0.0, 0.0
    s, ds, dds = _smoothstep3((t - t0) / dur)
    return s, ds / dur, dds / dur**2


def _quotient3(num, dnum, ddnum, den, dden, ddden):
    """f = num/den with f', f'' by the quotient rule."""
    f = num / den
    df = dnum / den - num * dden / den**2
    ddf = ddnum / den - 2 * dnum * dden / den**2 - num * ddden / den**2 + 2 * num * dden**2 / den**3
    return f, df, ddf


def center_motion(cfg, p, t):
    """Formation centre h^d(t) and its derivatives, each ``(n,)``."""
    n = cfg.dim
    kind = cfg.trajectory.value
    c, A, w = p["traj_center"], p["traj_amplitude"], float(p["traj_omega"])
    if kind == "stationary":
        return c.copy(), np.zeros(n), np.zeros(n)
    if kind == "lemniscate":
        wt = w * t
        den, dden, ddden = math.cos(wt) - 3.0, -w * math.sin(wt), -w * w * math.cos(wt)
        g1 = _quotient3(math.sin(wt), w * math.cos(wt), -w * w * math.sin(wt), den, dden, ddden)
        g2 = _quotient3(
            math.cos(wt / 2), -w / 2 * math.sin(wt / 2), -w * w / 4 * math.cos(wt / 2), den, dden, ddden
        )
        g3 = (math.cos(wt), -w * math.sin(wt), -w * w * math.cos(wt))
        g = np.array([g1, g2, g3])[:n]  # rows: axes; columns: value, d/dt, d2/dt2
        return c + A * g[:, 0], A * g[:, 1], A * g[:, 2]
    if kind == "circle":
        wt = w * t
        g = np.array(
            [
                [math.cos(wt), -w * math.sin(wt), -w * w * math.cos(wt)],
                [math.sin(wt), w * math.cos(wt), -w * w * math.sin(wt)],
                [0.0, 0.0, 0.0],
            ]
        )[:n]
        return c + A * g[:, 0], A * g[:, 1], A * g[:, 2]
    if kind == "keyframes":
        wp, tt = p["traj_waypoints"], p["traj_times"]
        pos, vel, acc = wp[0].copy(), np.zeros(n), np.zeros(n)
        for m in range(1, wp.shape[0]):
            r, dr, ddr = _ramp3(t, tt[m - 1], tt[m])
            step = wp[m] - wp[m - 1]
            pos, vel, acc = pos + r * step, vel + dr * step, acc + ddr * step
        return pos, vel, acc
    raise ValueError(kind)


def desired_motion(cfg, p, t):
    """``(h, h_dot, h_ddot)``, each ``(N, n)``."""
    N, n = cfg.n_agents, cfg.dim
    c, dc, ddc = center_motion(cfg, p, t)
    off, times = p["formation_offsets"], p["formation_times"]
    h, hd, hdd = off[0].copy(), np.zeros((N, n)), np.zeros((N, n))
    for q in range(1, off.shape[0]):
        r, dr, ddr = _ramp3(t, times[q - 1, 1], times[q, 0])
        step = off[q] - off[q - 1]
        h, hd, hdd = h + r * step, hd + dr * step, hdd + ddr * step
    if n == 3:
        amp, om = float(p["z_wave_amp"]), float(p["z_wave_omega"])
        for i in range(N):
            phase = om * t + (i + 1) * math.pi
            h[i, 2] += amp * math.sin(phase)
            hd[i, 2] += amp * om * math.cos(phase)
            hdd[i, 2] += -amp * om * om * math.sin(phase)
    return h + c, hd + dc, hdd + ddc


# --------------------------------------------------------------------------------------------
# Estimator (alg:1), one agent at a time, information form as written in the paper
# --------------------------------------------------------------------------------------------


def _info_update(Phi, x_lin, H, R, s, s_hat):
    """``eq:Phi_update``, ``eq:infovec_update``, ``eq:state_est_update`` around ``x_lin``."""
    R_inv = np.linalg.inv(R)
    phi = Phi @ x_lin  # information vector of the current estimate
    Phi_new = Phi + H.T @ R_inv @ H
    phi_new = phi + H.T @ R_inv @ (s - s_hat + H @ x_lin)
    return np.linalg.solve(Phi_new, phi_new), Phi_new


def resilient_estimator(p, xhat, Phi, v_used, gps, rel_list, h_nbr_list, dt, rel_noise_sum=None):
    r"""``alg:1`` for one agent. Returns ``(xhat, Phi, kl, beta, accepted)``.

    ``rel_noise_sum`` is the noise of :math:`\sum_j s_{ij}` (the readings in ``rel_list`` are then
    noise-free): the updates depend on the readings only through their sum, so it is carried by
    the first neighbour's reading.
    """
    if rel_noise_sum is not None and rel_list:
        rel_list = [rel_list[0] + rel_noise_sum] + list(rel_list[1:])
    n = xhat.shape[0]
    eye = np.eye(n)
    # Predict (eq:state_estimate, eq:P_predict; F = I, G = dt I).
    x_pred = xhat + v_used * dt
    P_pred = eye @ np.linalg.inv(Phi) @ eye.T + (dt * eye) @ p["Q"] @ (dt * eye).T
    Phi_pred = np.linalg.inv(P_pred)
    # Trial GPS update (eq:update_gps, H = I, s_hat = x_pred).
    x_gps, Phi_gps = _info_update(Phi_pred, x_pred, eye, p["R_gps"], gps, x_pred)
    # KL divergence between prediction p1 and trial posterior p2 (eq:KLD), and beta (eq:beta).
    kl = kl_gaussian_cov(x_pred, P_pred, x_gps, np.linalg.inv(Phi_gps))
    ratio = kl / float(p["chi"])
    beta = 1.0 - math.copysign(min(1.0, abs(ratio)), ratio)
    if kl < float(p["chi"]):
        return x_gps, Phi_gps, kl, beta, True
    # Reject: one eq:update_r update per neighbour (H = -I, s_hat = h_j - xhat).
    x_cur, Phi_cur = x_pred, Phi_pred
    for s_ij, h_j in zip(rel_list, h_nbr_list):
        x_cur, Phi_cur = _info_update(Phi_cur, x_cur, -eye, p["R_rel"], s_ij, h_j - x_cur)
    return x_cur, Phi_cur, kl, beta, False


# --------------------------------------------------------------------------------------------
# One closed loop
# --------------------------------------------------------------------------------------------


class _System:
    """Mutable state of one closed loop (lists of per-agent arrays)."""

    def __init__(self, cfg, p, neighbours):
        N, n = cfg.n_agents, cfg.dim
        dt_c = cfg.dt * cfg.command_every
        x0, v0 = p["x0"], p["v0"]
        self.x = x0.copy()
        self.v = v0.copy()
        self.a = np.zeros((N, n))
        self.u = np.zeros((N, n))
        # EIF: the carried estimate sits one filter step before t = 0 (estimator.init_eif).
        self.xhat = p["xhat0"] - dt_c * v0
        self.Phi = np.stack([np.linalg.inv(p["P0"]) for _ in range(N)])
        self.vel_prev = v0.copy()
        self.kappa = p["kappa_g"].copy()
        self.readings = dict(
            gps=x0.copy(),
            vel=v0.copy(),
            rel=[[x0[j] - x0[i] for (j, _w) in neighbours[i]] for i in range(N)],
            relvel=[[v0[j] - v0[i] for (j, _w) in neighbours[i]] for i in range(N)],
            sums=tuple([np.zeros(n) for _ in range(N)] for _ in range(3)),
        )
        self.det = dict(kl=np.zeros(N), beta=np.ones(N), accepted=np.ones(N, bool))
        self.buffer = [(x0.copy(), v0.copy()) for _ in range(cfg.latency_steps)]  # oldest first
        self.diverged = False


def _xi(cfg, p, neighbours, x_tilde, v_tilde, kappa):
    r""":math:`\xi_i = \dot{\tilde x}_i + \kappa_{gi}\tilde x_i + \kappa_f\sum_j w_{ij}(\tilde x_i - \tilde x_j)`."""
    out = np.zeros_like(x_tilde)
    for i in range(cfg.n_agents):
        e_i = sum((w * (x_tilde[i] - x_tilde[j]) for (j, w) in neighbours[i]), np.zeros(cfg.dim))
        out[i] = v_tilde[i] + kappa[i] * x_tilde[i] + float(p["kappa_f"]) * e_i
    return out


def performance_index(cfg, p, neighbours, x_tilde):
    """``eq:perf:index`` with unit-weight local errors averaged over the n_i neighbours."""
    local = 0.0
    glob = 0.0
    for i in range(cfg.n_agents):
        e1 = sum((x_tilde[i] - x_tilde[j] for (j, _w) in neighbours[i]), np.zeros(cfg.dim))
        local += np.linalg.norm(e1 / len(neighbours[i]))
        glob += np.linalg.norm(x_tilde[i])
    num = float(p["vartheta"]) + local
    return num / (num + float(p["alpha"]) * glob)


def _control(cfg, p, neighbours, kappa, h, hd, hdd, vel, x_global, rel, relvel, wsum_noise, vsum_noise):
    r"""``eq:control:input``, agent by agent, neighbour by neighbour; ``wsum_noise``/``vsum_noise``
    are the noise of the measured :math:`\sum_j w_{ij} s_{ij}` and :math:`\sum_j w_{ij}\dot s_{ij}`."""
    sigma = p["sigma"]
    kf = float(p["kappa_f"])
    u = np.zeros((cfg.n_agents, cfg.dim))
    for i in range(cfg.n_agents):
        sum_vel = np.zeros(cfg.dim)
        sum_pos = np.zeros(cfg.dim)
        for s, (j, w) in enumerate(neighbours[i]):
            r_ji = -rel[i][s]  # measured x_i - x_j
            rdot_ji = -relvel[i][s]
            h_ji = h[i] - h[j]
            hdot_ji = hd[i] - hd[j]
            sum_vel += w * (rdot_ji - hdot_ji)
            sum_pos += w * (r_ji - h_ji)
        sum_vel = sum_vel - vsum_noise[i]  # r_ji = -s_ij: the sums' noise enters with a minus
        sum_pos = sum_pos - wsum_noise[i]
        f_local = sum_vel + sigma[i] @ sum_pos  # sigma_fi: one matrix per agent
        f_global = (vel[i] - hd[i]) + sigma[i] @ (x_global[i] - h[i])
        u[i] = hdd[i] - sigma[i] @ (vel[i] - hd[i]) - kappa[i] * f_global - kf * f_local
    return u


def _system_step(cfg, p, neighbours, sys, k, t, h, hd, hdd, noise, gate):
    """Advance ``sys`` in place by one step; return this step's record."""
    N, n = cfg.n_agents, cfg.dim
    dt = cfg.dt
    dt_c = cfg.dt * cfg.command_every
    old = copy.deepcopy(sys)

    # 1. Sense the (possibly delayed) true state.
    if cfg.latency_steps > 0:
        x_s, v_s = sys.buffer[0]
        new_buffer = sys.buffer[1:] + [(sys.x.copy(), sys.v.copy())]
    else:
        x_s, v_s = sys.x, sys.v
        new_buffer = sys.buffer
    xn = float(p["attack_xi_nominal"])
    kappa_att = xn * p["kappa_g"] + (1.0 - xn) * sys.kappa
    if cfg.latency_steps > 0:  # the attacker sees the state when it was measured
        h_s, hd_s, _ = desired_motion(cfg, p, t - cfg.latency_steps * dt)
    else:
        h_s, hd_s = h, hd
    xi_att = _xi(cfg, p, neighbours, x_s - h_s, v_s - hd_s, kappa_att)
    active = np.zeros(N)
    gps = np.zeros((N, n))
    for i in range(N):
        inside = p["attack_t_start"][i] <= t < p["attack_t_end"][i]
        active[i] = gate * p["attack_on"][i] * (1.0 if inside else 0.0)
        spoofed = (
            p["attack_scale"][i] * x_s[i]
            + p["attack_bias"][i]
            + p["attack_rate"][i] * (t - p["attack_t_start"][i])
            - p["attack_ca"][i] * xi_att[i]
        )
        clean = x_s[i] + active[i] * (spoofed - x_s[i])
        gps[i] = clean + p["noise_gps"] * noise["gps"][i]
    fresh = dict(
        gps=gps,
        vel=v_s + p["noise_vel"] * noise["vel"],
        rel=[[x_s[j] - x_s[i] for (j, _w) in neighbours[i]] for i in range(N)],
        relvel=[[v_s[j] - v_s[i] for (j, _w) in neighbours[i]] for i in range(N)],
        sums=relative_noise_sums(p, neighbours, noise),
    )
    readings = fresh if k % cfg.sense_every == 0 else sys.readings

    # 2-4. Estimator, detector, tuning, control (every command_every steps; held otherwise).
    if k % cfg.command_every == 0:
        b = float(p["velocity_blend"])
        xhat = np.zeros((N, n))
        Phi = np.zeros((N, n, n))
        kl, beta, accepted = np.zeros(N), np.zeros(N), np.zeros(N, bool)
        for i in range(N):
            v_used = b * readings["vel"][i] + (1.0 - b) * sys.vel_prev[i]
            h_nbr = [h[j] for (j, _w) in neighbours[i]]
            xhat[i], Phi[i], kl[i], beta[i], accepted[i] = resilient_estimator(
                p, sys.xhat[i], sys.Phi[i], v_used, readings["gps"][i], readings["rel"][i], h_nbr, dt_c,
                readings["sums"][0][i],
            )
        vel_prev = np.array(readings["vel"], dtype=np.float64)  # a copy
        kappa = sys.kappa.copy()
        if cfg.mode.value in ("gain", "cl_gain"):
            for i in range(N):
                rate = float(p["gamma"]) * math.tanh(
                    float(p["sigma_beta"]) * (beta[i] - float(p["chi_beta"]))
                )
                on = 1.0 if t >= float(p["t_tune"]) else 0.0
                kappa[i] = min(max(kappa[i] + on * dt_c * rate, 0.0), float(p["kappa_g_max"]))
        x_global = xhat if cfg.mode.value in ("cl", "cl_gain") else readings["gps"]
        u = _control(
            cfg,
            p,
            neighbours,
            kappa,
            h,
            hd,
            hdd,
            readings["vel"],
            x_global,
            readings["rel"],
            readings["relvel"],
            readings["sums"][1],
            readings["sums"][2],
        )
        det = dict(kl=kl, beta=beta, accepted=accepted)
    else:
        xhat, Phi, vel_prev = sys.xhat, sys.Phi, sys.vel_prev
        kappa, u, det = sys.kappa, sys.u, sys.det

    # 5. Actuate (saturation, first-order lag) and integrate (exact ZOH).
    u_max, tau = float(p["u_max"]), float(p["actuator_tau"])
    a = np.zeros((N, n))
    for i in range(N):
        norm = np.linalg.norm(u[i])
        u_sat = u[i] * (u_max / norm if norm > u_max else 1.0)
        decay = math.exp(-dt / tau) if tau > 0 else 0.0
        a[i] = u_sat + decay * (sys.a[i] - u_sat)
    x_new = sys.x + sys.v * dt + 0.5 * a * dt * dt
    v_new = sys.v + a * dt

    # Divergence: tracking error above the bound or anything non-finite -> freeze.
    finite = all(np.all(np.isfinite(z)) for z in (x_new, v_new, xhat, Phi))
    err = np.max(np.abs(x_new - h))
    bad = (not finite) or not (err <= float(p["divergence_bound"]))

    # 6. Score the true state at t_k (before this step's update).
    x_tilde = old.x - h
    index = 0.0 if old.diverged else performance_index(cfg, p, neighbours, x_tilde)
    record = dict(
        time=t,
        position=old.x.copy(),
        gps=np.array(readings["gps"]),
        estimate=np.array(xhat),
        desired=h.copy(),
        index=index,
        kl=np.array(det["kl"]),
        beta=np.array(det["beta"]),
        kappa_g=np.array(kappa),
        accepted=np.array(det["accepted"]),
        xi=_xi(cfg, p, neighbours, x_tilde, old.v - hd, old.kappa),
        command=np.array(u),
        attack_active=active,
        diverged=old.diverged,
    )

    if old.diverged or bad:
        sys.__dict__.update(copy.deepcopy(old.__dict__))
        sys.diverged = True
    else:
        sys.x, sys.v, sys.a, sys.u = x_new, v_new, a, u
        sys.xhat, sys.Phi, sys.vel_prev, sys.kappa = xhat, Phi, vel_prev, kappa
        sys.readings, sys.det, sys.buffer = readings, det, new_buffer
    return record


# --------------------------------------------------------------------------------------------
# Metrics (jaxtvfc.metrics module docstring), computed after the run from the per-step arrays
# --------------------------------------------------------------------------------------------


def summarize(cfg, p, index, index_ref, kl, active, diverged) -> dict:
    """Summary metrics from per-step ``index (T,)``, ``index_ref (T,)``, ``kl (T, N)``,
    ``active (T, N)``, ``diverged (T,)`` (the run's flag at the start of each step)."""
    T = index.shape[0]
    dt = cfg.dt
    t = np.arange(T) * dt
    attacked = p["attack_on"] > 0
    t_a = float(np.min(p["attack_t_start"][attacked])) if np.any(attacked) else float(p["window"][0])
    after = t >= t_a
    unrecovered = after & (index < index_ref - float(p["recover_eps"]))
    if np.any(unrecovered):
        k_last = int(np.nonzero(unrecovered)[0][-1])
        t_r = (k_last + 1) * dt
        restoration = float(sum((1.0 - index[k]) * dt for k in range(T) if after[k] and k <= k_last))
    else:
        k_last = -1
        t_r = t_a
        restoration = 0.0
    min_index = min([1.0] + [float(index[k]) for k in range(T) if after[k]])
    w0, w1 = float(p["window"][0]), float(p["window"][1])
    in_w = (t >= w0) & (t < w1)
    int_index = float(np.sum(index[in_w]) * dt)
    int_ref = float(np.sum(index_ref[in_w]) * dt)
    int_loss = float(np.sum(1.0 - index[in_w]) * dt)
    alarm = kl >= float(p["chi"])
    delay = np.full(cfg.n_agents, -1.0)
    detected = np.zeros(cfg.n_agents, bool)
    false_alarms = 0
    clean_steps = 0
    for i in range(cfg.n_agents):
        hits = np.nonzero(alarm[:, i] & (active[:, i] > 0))[0]
        if hits.size:
            # Counted in steps from the first step inside the window (exactly 0 for an alarm at onset).
            k_start = next(k for k in range(T) if t[k] >= p["attack_t_start"][i])
            detected[i] = True
            delay[i] = (hits[0] - k_start) * dt
        for k in range(T):
            clean = ((not attacked[i]) or t[k] < p["attack_t_start"][i]) and not diverged[k]
            if clean:
                clean_steps += 1
                false_alarms += int(alarm[k, i])
    div_steps = np.nonzero(diverged)[0]
    return dict(
        restoration=restoration,
        time_to_recover=max(t_r - t_a, 0.0),
        recovered=k_last < T - 1,
        min_index=min_index,
        modified_restoration=(int_ref - int_index) / int_ref if int_ref > 0 else 0.0,
        restoration_window=int_loss,
        mean_index_window=int_index / (w1 - w0),
        detection_delay=delay,
        detected=detected,
        false_alarm_rate=false_alarms / max(clean_steps, 1),
        diverged=bool(div_steps.size),
        diverged_time=float(div_steps[0] * dt) if div_steps.size else -1.0,
        attack_onset=t_a,
    )


# --------------------------------------------------------------------------------------------
# The whole run
# --------------------------------------------------------------------------------------------


def run_reference(cfg, params, noise_fn, n_steps: int | None = None) -> dict:
    """Simulate one scenario in plain NumPy.

    Args:
        cfg: :class:`jaxtvfc.config.Config`.
        params: :class:`jaxtvfc.config.Params` (leaves converted with ``np.asarray``).
        noise_fn: ``k -> dict(gps, vel, rel, relvel, relres)``, each ``(N, n)``, of
            standard normals (ignored when ``cfg.noise`` is false).
        n_steps: steps to run (default ``cfg.n_steps``).

    Returns:
        Per-step arrays named as :data:`STEP_FIELDS` (stacked over steps) and ``summary``, a dict
        with the :class:`jaxtvfc.metrics.Summary` field names.
    """
    p = {name: np.asarray(val, dtype=np.float64) for name, val in params._asdict().items()}
    N, n = cfg.n_agents, cfg.dim
    T = cfg.n_steps if n_steps is None else n_steps
    idx, eid, mask = neighbour_table(cfg.n_agents, cfg.edges)
    weights = p["edge_weights"]
    # Neighbours are the present edges only (weight > 0; 0 = absent), in neighbour-table order.
    slots = [[s for s in range(idx.shape[1]) if mask[i, s] and weights[eid[i, s]] > 0] for i in range(N)]
    neighbours = [[(int(idx[i, s]), float(weights[eid[i, s]])) for s in slots[i]] for i in range(N)]
    zero_noise = {c: np.zeros((N, n)) for c in ("gps", "vel", "rel", "relvel", "relres")}
    systems = [_System(cfg, p, neighbours)]
    gates = [1.0]
    if cfg.reference_twin:
        systems.append(_System(cfg, p, neighbours))
        gates.append(0.0)

    records = []
    for k in range(T):
        t = k * cfg.dt
        h, hd, hdd = desired_motion(cfg, p, t)
        noise = (
            {key: np.asarray(v, np.float64) for key, v in noise_fn(k).items()} if cfg.noise else zero_noise
        )
        recs = [
            _system_step(cfg, p, neighbours, sys, k, t, h, hd, hdd, noise, gate)
            for sys, gate in zip(systems, gates)
        ]
        rec = recs[0]
        rec["index_ref"] = recs[1]["index"] if cfg.reference_twin else 1.0
        records.append(rec)

    out = {name: np.stack([np.asarray(r[name]) for r in records]) for name in STEP_FIELDS}
    out["summary"] = summarize(
        cfg, p, out["index"], out["index_ref"], out["kl"], out["attack_active"], out["diverged"]
    )
    return out
