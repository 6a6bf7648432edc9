r"""Batched NumPy implementation of the closed loop (benchmark comparator, no JAX).

The same step as :func:`jaxtvfc.sim_step` — sensing with the deception formula and
noise, ``alg:1`` (isotropic EIF: predict, trial GPS update, KL, beta, accept or cooperative
localization), the ``eq:CL:gain:regu`` tuning, ``eq:control:input``, saturation, actuator lag,
exact ZOH, divergence freezing, the attack-free twin and every running metric of
:mod:`jaxtvfc.metrics` — written with the batch as a trailing NumPy array axis (every array is
``(..., B)``), time looped in Python. This is the "batched NumPy" column of ``jaxtvfc bench``: what
a careful NumPy programmer would write, vectorized over variants.

Scope (asserted): ``isotropic_filter``, ``sense_every = command_every = 1``, no latency; the
desired motion :math:`h, \dot h, \ddot h` is shared by the batch and supplied by ``desired_fn``
(the bench passes the library's, tabulated before the timing); every other Params leaf
may differ per variant.
"""

from __future__ import annotations

import numpy as np

from jaxtvfc.graph import neighbour_table


def _batched_params(params, batch: int) -> dict:
    """Params with a leading batch axis -> dict of float64 arrays with the batch axis last."""
    out = {}
    for name, leaf in params._asdict().items():
        a = np.asarray(leaf, dtype=np.float64)
        if a.shape[:1] != (batch,):
            a = np.broadcast_to(a, (batch,) + a.shape)
        out[name] = np.ascontiguousarray(np.moveaxis(a, 0, -1))
    return out


class _Graph:
    def __init__(self, cfg, p):
        idx, eid, mask = neighbour_table(cfg.n_agents, cfg.edges)
        # Present neighbours: a real slot whose edge has weight > 0 (0 = absent), per variant.
        present = mask[:, :, None] & (p["edge_weights"][eid] > 0)  # (N, D, B)
        self.idx, self.mask = idx, present[:, :, None, :]
        self.deg = present.sum(axis=1).astype(np.float64)  # (N, B)
        self.w = np.where(mask[:, :, None], p["edge_weights"][eid], 0.0)  # (N, D, B)
        # The relative-noise sums (jaxtvfc.sensors.relative_noise): the presence sum's std per
        # unit noise is sqrt(n_i); the weighted sum regresses on it with s_i / n_i and keeps a
        # residual std sqrt(sum_j (w_ij - w_bar_i)^2) (two-pass); the relative-velocity sum has
        # std sqrt(sum_j w_ij^2).
        wp = np.where(present, self.w, 0.0)
        n_safe = np.maximum(self.deg, 1.0)
        w_bar = wp.sum(axis=1) / n_safe
        resid = np.sqrt(np.sum(np.where(present, (wp - w_bar[:, None]) ** 2, 0.0), axis=1))
        some = self.deg > 0
        self.c_sum = np.where(some, np.sqrt(n_safe), 0.0)  # (N, B)
        self.c_w = np.where(some, wp.sum(axis=1) / np.sqrt(n_safe), 0.0)
        self.c_res = resid
        self.c_vel = np.sqrt(np.sum(wp * wp, axis=1))

    def disp(self, x):
        """x_j - x_i per neighbour slot, 0 on padding and absent edges: (N, n, B) -> (N, D, n, B)."""
        return np.where(self.mask, x[self.idx] - x[:, None], 0.0)


def _sigma(sig, x):
    """sigma_i @ x_i for per-agent, per-variant (N, n, n, B) sigma and (N, n, B) x."""
    return np.einsum("iabz,ibz->iaz", sig, x)


def _norm(x):
    return np.sqrt(np.sum(x * x, axis=-2))


class _Sys:
    def __init__(self, cfg, p):
        dt = cfg.dt
        self.x = p["x0"].copy()
        self.v = p["v0"].copy()
        self.a = np.zeros_like(self.x)
        self.xhat = p["xhat0"] - dt * p["v0"]
        self.info = np.broadcast_to(1.0 / p["P0"][0, 0], (cfg.n_agents,) + p["P0"].shape[2:]).copy()
        self.vprev = p["v0"].copy()
        self.kappa = p["kappa_g"].copy()
        self.div = np.zeros(p["kappa_f"].shape, bool)


def _integrate(cfg, p, s: _Sys, u, h, xhat, info, vel, kappa):
    """Saturate, actuate and integrate ``u``; commit the new state of the systems that did not
    diverge (updates ``s`` in place); returns the divergence flags before this step."""
    dt = cfg.dt
    nu = _norm(u)
    scale = np.where(nu > p["u_max"], p["u_max"] / np.where(nu > 0, nu, 1.0), 1.0)
    u = u * scale[:, None]
    tau = p["actuator_tau"]
    decay = np.where(tau > 0, np.exp(-dt / np.where(tau > 0, tau, 1.0)), 0.0)
    a = u + decay * (s.a - u)
    x_new = s.x + s.v * dt + 0.5 * a * dt * dt
    v_new = s.v + a * dt
    err = np.max(np.abs(x_new - h), axis=(0, 1))
    finite = (np.all(np.isfinite(x_new), axis=(0, 1)) & np.all(np.isfinite(v_new), axis=(0, 1))
              & np.all(np.isfinite(xhat), axis=(0, 1)) & np.all(np.isfinite(info), axis=0))
    div_old = s.div
    div = div_old | ~finite | ~(err <= p["divergence_bound"])
    keep = ~div
    s.x = np.where(keep, x_new, s.x)
    s.v = np.where(keep, v_new, s.v)
    s.a = np.where(keep, a, s.a)
    s.xhat = np.where(keep, xhat, s.xhat)
    s.info = np.where(keep, info, s.info)
    s.vprev = np.where(keep, vel, s.vprev)
    s.kappa = np.where(keep, kappa, s.kappa)
    s.div = div
    return div_old


def _score(p, g: _Graph, xt, div_old):
    """The performance index (eq:perf:index) of the old true state at ``t_k`` (0 once diverged)."""
    e_bar = -np.sum(g.disp(xt), axis=1) / g.deg[:, None, :]
    local = np.sum(_norm(e_bar), axis=0)
    glob = np.sum(_norm(xt), axis=0)
    num = p["vartheta"] + local
    index = np.where(div_old, 0.0, num / (num + p["alpha"] * glob))
    return index


def _step(cfg, p, g: _Graph, s: _Sys, t, h, hd, hdd, z, gate):
    """One step of one system; updates ``s`` in place, returns (index, kl, active, diverged_old)."""
    dt, n = cfg.dt, cfg.dim
    mask = g.mask
    x_s, v_s = s.x, s.v
    xt, vt = x_s - h, v_s - hd
    lap = -np.sum(g.w[:, :, None] * g.disp(xt), axis=1)
    kap_att = p["attack_xi_nominal"] * p["kappa_g"] + (1.0 - p["attack_xi_nominal"]) * s.kappa
    xi = vt + kap_att[:, None] * xt + p["kappa_f"] * lap
    active = gate * p["attack_on"] * ((t >= p["attack_t_start"]) & (t < p["attack_t_end"]))
    spoof = (p["attack_scale"][:, None] * x_s + p["attack_bias"]
             + p["attack_rate"] * (t - p["attack_t_start"])[:, None] - p["attack_ca"][:, None] * xi)
    gps = x_s + active[:, None] * (spoof - x_s) + p["noise_gps"] * z["gps"]
    vel = v_s + p["noise_vel"] * z["vel"]
    rel = g.disp(x_s)
    relvel = g.disp(v_s)
    # Noise of the neighbour sums the loop reads (eq:CL presence sum, eq:control:input weighted sums).
    noise_sum = p["noise_rel"] * g.c_sum[:, None] * z["rel"]
    noise_wsum = p["noise_rel"] * (g.c_w[:, None] * z["rel"] + g.c_res[:, None] * z["relres"])
    noise_vsum = p["noise_relvel"] * g.c_vel[:, None] * z["relvel"]
    # alg:1, isotropic EIF
    h_nbr = h[g.idx]
    pseudo = np.sum(np.where(mask, h_nbr - rel, 0.0), axis=1) - noise_sum
    b = p["velocity_blend"]
    v_used = b * vel + (1.0 - b) * s.vprev
    pos_pred = s.xhat + v_used * dt
    info_pred = 1.0 / (1.0 / s.info + dt * dt * p["Q"][0, 0])
    r = 1.0 / p["R_gps"][0, 0]
    info_gps = info_pred + r
    pos_gps = pos_pred + (r / info_gps)[:, None] * (gps - pos_pred)
    d = pos_gps - pos_pred
    ratio = info_gps / info_pred
    kl = 0.5 * (info_gps * np.sum(d * d, axis=1) + n * ratio - n * np.log(ratio) - n)
    beta = 1.0 - np.clip(kl / p["chi"], -1.0, 1.0)
    acc = kl < p["chi"]
    rr = 1.0 / p["R_rel"][0, 0]
    ni = g.deg
    info_cl = info_pred + ni * rr
    pos_cl = pos_pred + (rr / info_cl)[:, None] * (pseudo - ni[:, None] * pos_pred)
    xhat = np.where(acc[:, None], pos_gps, pos_cl)
    info = np.where(acc, info_gps, info_cl)
    if cfg.mode.tunes_gain:
        rate = p["gamma"] * np.tanh(p["sigma_beta"] * (beta - p["chi_beta"]))
        kappa = np.clip(s.kappa + (t >= p["t_tune"]) * dt * rate, 0.0, p["kappa_g_max"])
    else:
        kappa = s.kappa
    x_glob = xhat if cfg.mode.uses_estimate else gps
    sig = p["sigma"]
    dpos = rel - g.disp(np.broadcast_to(h, x_s.shape))
    dvel = relvel - g.disp(np.broadcast_to(hd, x_s.shape))
    f_local = (-(np.sum(g.w[:, :, None] * dvel, axis=1) + noise_vsum)
               - _sigma(sig, np.sum(g.w[:, :, None] * dpos, axis=1) + noise_wsum))
    v_err = vel - hd
    f_global = v_err + _sigma(sig, x_glob - h)
    u = hdd - _sigma(sig, v_err) - kappa[:, None] * f_global - p["kappa_f"] * f_local
    div_old = _integrate(cfg, p, s, u, h, xhat, info, vel, kappa)
    index = _score(p, g, xt, div_old)
    return index, kl, active, div_old


def _accumulate(m: dict, p, k: int, dt: float, t_a, index, index_ref, kl, active, div) -> None:
    """Add step ``k`` to the running sums of the summary metrics ``m`` (in place)."""
    t = k * dt
    alarm = kl >= p["chi"]
    after = t >= t_a
    loss = 1.0 - index
    m["cum"] = m["cum"] + np.where(after, loss * dt, 0.0)
    unrec = after & (index < index_ref - p["recover_eps"])
    m["rest"] = np.where(unrec, m["cum"], m["rest"])
    m["last"] = np.where(unrec, k, m["last"])
    m["mn"] = np.where(after, np.minimum(m["mn"], index), m["mn"])
    in_w = ((t >= p["window"][0]) & (t < p["window"][1])) * dt
    m["wi"] = m["wi"] + in_w * index
    m["wr"] = m["wr"] + in_w * index_ref
    m["wl"] = m["wl"] + in_w * loss
    m["first"] = np.where((m["first"] < 0) & alarm & (active > 0), k, m["first"])
    clean = ((p["attack_on"] <= 0) | (t < p["attack_t_start"])).astype(np.float64)
    m["fa"] = m["fa"] + np.sum(clean * alarm, axis=0)
    m["cs"] = m["cs"] + np.sum(clean, axis=0)
    m["ds"] = np.where(div & (m["ds"] < 0), k, m["ds"])


def run_batched(cfg, params, batch: int, noise_fn, desired_fn, n_steps=None) -> dict:
    """Simulate ``batch`` variants (Params with a leading batch axis) in batched NumPy.

    Args:
        cfg: shared :class:`~jaxtvfc.config.Config`.
        params: batched Params (or unbatched, broadcast).
        batch: B.
        noise_fn: ``k -> dict(gps, vel, rel, relvel, relres)`` of standard normals, each
            ``(N, n)`` with or without a trailing batch axis (without = shared by all).
        desired_fn: ``t -> (h, h_dot, h_ddot)`` shared desired motion, each ``(N, n)``.
        n_steps: steps (default ``cfg.n_steps``).

    Returns:
        Summary dict (field names of :class:`jaxtvfc.metrics.Summary`), batch axis first.
    """
    assert cfg.isotropic_filter and cfg.sense_every == 1 and cfg.command_every == 1
    assert cfg.latency_steps == 0
    T = cfg.n_steps if n_steps is None else int(n_steps)
    p = _batched_params(params, batch)
    g = _Graph(cfg, p)
    systems = [_Sys(cfg, p)]
    gates = [1.0]
    if cfg.reference_twin:
        systems.append(_Sys(cfg, p))
        gates.append(0.0)
    N, dt = cfg.n_agents, cfg.dt
    on = p["attack_on"] > 0
    t_a = np.where(np.any(on, axis=0), np.min(np.where(on, p["attack_t_start"], np.inf), axis=0), p["window"][0])
    m = dict(cum=np.zeros(batch), rest=np.zeros(batch), last=np.full(batch, -1), mn=np.ones(batch),
             wi=np.zeros(batch), wr=np.zeros(batch), wl=np.zeros(batch), first=np.full((N, batch), -1),
             fa=np.zeros(batch), cs=np.zeros(batch), ds=np.full(batch, -1))
    zero = dict(gps=0.0, vel=0.0, rel=0.0, relvel=0.0, relres=0.0)
    for k in range(T):
        t = k * dt
        h, hd, hdd = (np.asarray(a, np.float64)[..., None] for a in desired_fn(t))
        if cfg.noise:
            z = {}
            for name, arr in noise_fn(k).items():
                arr = np.asarray(arr, np.float64)
                unbatched = arr.ndim == 2
                z[name] = arr[..., None] if unbatched else arr
        else:
            z = zero
        outs = [_step(cfg, p, g, s, t, h, hd, hdd, z, gate) for s, gate in zip(systems, gates)]
        index, kl, active, div = outs[0]
        _accumulate(m, p, k, dt, t_a, index, outs[1][0] if cfg.reference_twin else 1.0, kl, active, div)
    recovered = m["last"] < T - 1
    t_r = np.where(m["last"] >= 0, (m["last"] + 1.0) * dt, t_a)
    w_len = p["window"][1] - p["window"][0]
    detected = m["first"] >= 0
    delay = np.where(detected, np.maximum(m["first"] * dt - p["attack_t_start"], 0.0), -1.0)
    diverged = m["ds"] >= 0
    out = dict(
        restoration=m["rest"],
        time_to_recover=np.maximum(t_r - t_a, 0.0),
        recovered=recovered,
        min_index=m["mn"],
        modified_restoration=np.where(m["wr"] > 0, (m["wr"] - m["wi"]) / np.where(m["wr"] > 0, m["wr"], 1.0), 0.0),
        restoration_window=m["wl"],
        mean_index_window=m["wi"] / np.where(w_len > 0, w_len, 1.0),
        detection_delay=delay.T,
        detected=detected.T,
        false_alarm_rate=m["fa"] / np.maximum(m["cs"], 1.0),
        diverged=diverged,
        diverged_time=np.where(diverged, m["ds"] * dt, -1.0),
        attack_onset=t_a,
    )
    return out

