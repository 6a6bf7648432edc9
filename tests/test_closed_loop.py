"""Closed-loop theory on the tiny family: Theorem 1 (xi decay), the linear closed loop as an exact
recurrence, the local-only / global-only limits, the index, the unstable attack's growth and
threshold, its containment by cooperative localization, and the gain-tuning law eq:CL:gain:regu.

With exact GPS the controller makes ``xi_i = v~_i + kappa_gi x~_i + kappa_f e_i`` obey
``dxi_i/dt = -sigma_fi xi_i`` (``eq:dxi:cls``, one ``sigma_fi`` per agent); the unstable attack
``x_hat_i = x_i - c_a xi_i`` turns it into ``dxi_i/dt = sigma_fi (kappa_gi c_a - 1) xi_i`` (NOTES
item 1). Both hold in continuous time; the plant's zero-order hold makes the recorded ``xi``
first-order accurate in dt, so each is checked at dt and dt/2 (error ratio ~2, and the Richardson
combination ``2 xi_{dt/2} - xi_dt`` to second order). With a stationary formation the closed loop
in ``(x~, v~)`` is linear and its ZOH discretization is an exact recurrence, checked to rounding.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import jaxtvfc
from tests import tiny

MEMBER = "2d_none_gen"  # mode none, no realism: the raw GPS feeds the global term
RESILIENT = "2d_cl_gain_iso"  # estimate in the global term, kappa_g tuned every step, no realism
N, n = 4, 2
# One sigma_fi per agent (eq:control:input): non-symmetric, different speeds.
SIGMA = np.array([
    [[1.0, 0.3], [0.0, 0.6]],
    [[0.5, 0.0], [0.2, 1.5]],
    [[2.0, -0.3], [0.3, 2.0]],
    [[1.2, 0.4], [-0.1, 0.7]],
])
CA = (0.25, 0.45, 1.0, 2.0)  # kappa_g1 c_a - 1 = -0.5, -0.1, 1, 3 (kappa_g1 = 2)


def _quiet(sc, seed=0, **overrides):
    """The member with no noise and no attack, per-agent sigma, perturbed initial state."""
    p = sc.params
    z = jnp.zeros_like(p.noise_gps)
    rng = np.random.default_rng(seed)
    x0 = np.asarray(p.x0) + 0.3 * rng.standard_normal((N, n))
    v0 = np.asarray(p.v0) + 0.2 * rng.standard_normal((N, n))
    base = dict(noise_gps=z, noise_vel=z, noise_rel=z, noise_relvel=z, attack_on=np.zeros(N), sigma=SIGMA,
                x0=x0, v0=v0, xhat0=x0)
    base.update(overrides)
    return jaxtvfc.with_params(sc, **base)


@pytest.fixture(scope="module")
def members():
    """The member at dt and at dt/2 (its own Config: halving dt is the point, the ZOH error's order)."""
    sec = tiny.sections(MEMBER)
    sec["scenario"]["dt"] = tiny.DT / 2
    return tiny.scenario(MEMBER), jaxtvfc.make_scenario(**sec)


def _unstable(sc, ca, seed=0):
    """Agent 1 under the unstable attack x - c_a xi from its tiny onset (0.05 s) on."""
    p = sc.params
    return _quiet(sc, seed, attack_on=[1.0, 0.0, 0.0, 0.0], attack_scale=1.0, attack_bias=0.0,
                  attack_ca=[ca, 0.0, 0.0, 0.0], attack_t_end=1e9, attack_t_start=p.attack_t_start)


def _xi_runs(members, build):
    """xi at the common times 0, dt, ..., of the run at dt and of the run at dt/2."""
    out = []
    for sc in members:
        tr = jaxtvfc.simulate(build(sc)).trajectory
        every = int(round(tiny.DT / sc.config.dt))
        out.append((np.asarray(tr.time)[::every], np.asarray(tr.xi)[::every]))
    (t1, xi1), (t2, xi2) = out
    np.testing.assert_allclose(t1, t2, atol=1e-12)
    return t1, xi1, xi2


def _errors(pred, xi1, xi2):
    scale = np.max(np.abs(xi1))
    return (np.max(np.abs(xi1 - pred)) / scale, np.max(np.abs(xi2 - pred)) / scale,
            np.max(np.abs(2 * xi2 - xi1 - pred)) / scale)


def test_theorem1_xi_follows_expm_per_agent_first_order_in_dt(members):
    """eq:dxi:cls with sigma_fi per agent: xi_i(t) = expm(-sigma_fi t) xi_i(0), first order in dt."""
    t, xi1, xi2 = _xi_runs(members, _quiet)
    pred = np.stack([[scipy.linalg.expm(-SIGMA[i] * s) @ xi1[0, i] for i in range(N)] for s in t])
    e1, e2, rich = _errors(pred, xi1, xi2)
    assert e1 < 1.5e-2 and 1.8 < e1 / e2 < 2.2, (e1, e2)
    assert rich < 0.05 * e1, (rich, e1)  # the O(dt) term is all the error: Richardson removes it


@pytest.mark.parametrize("ca", CA)
def test_unstable_attack_grows_xi_at_sigma_times_kappa_c_minus_one(members, ca):
    """The attacked agent: xi_1(t) = expm(sigma_f1 (kappa_g1 c_a - 1)(t - t_s)) xi_1(t_s) from the
    onset; the others keep Theorem 1's decay (the attack only changes the attacked agent's loop)."""
    t, xi1, xi2 = _xi_runs(members, lambda sc: _unstable(sc, ca))
    p = members[0].params
    ts, kg = float(p.attack_t_start[0]), float(p.kappa_g[0])
    k_s = int(round(ts / tiny.DT))
    rate = SIGMA[0] * (kg * ca - 1.0)
    xi_s = scipy.linalg.expm(-SIGMA[0] * ts) @ xi1[0, 0]  # Theorem 1 up to the onset
    pred = np.stack([scipy.linalg.expm(rate * (s - ts)) @ xi_s for s in t[k_s:]])
    e1, e2, rich = _errors(pred, xi1[k_s:, 0], xi2[k_s:, 0])
    assert e1 < 5e-2 and 1.7 < e1 / e2 < 2.3, (e1, e2)
    assert rich < 0.1 * e1, (rich, e1)
    others = np.stack([[scipy.linalg.expm(-SIGMA[i] * s) @ xi1[0, i] for i in range(1, N)] for s in t])
    e1, e2, _ = _errors(others, xi1[:, 1:], xi2[:, 1:])
    assert e1 < 1.5e-2 and 1.8 < e1 / e2 < 2.2, (e1, e2)


def _laplacian(cfg, w):
    L = np.zeros((N, N))
    for (i, j), wij in zip(cfg.edges, w):
        L[i, j] -= wij
        L[j, i] -= wij
        L[i, i] += wij
        L[j, j] += wij
    return L


@pytest.mark.parametrize("gains", ["tiny", "local_only", "global_only", "attacked"])
def test_linear_closed_loop_is_the_exact_zoh_recurrence(gains):
    """Stationary formation, exact sensing: with xi = v~ + K x~, K = diag(kappa_g) + kappa_f L,
    u_i = -sigma_fi xi_i - (K v~)_i - kappa_gi sigma_fi g_i (g_i: the GPS error of the attack
    formula, delta_i x_i + Delta_i - c_ai xi_i - x_i inside agent i's window), and the plant's ZOH
    x+ = x + dt v + dt^2 u / 2, v+ = v + dt u: the run is this recurrence to rounding. kappa_g = 0
    (local only) and kappa_f = 0 (global only) are its two limits; "attacked" keeps the tiny
    member's additive (agent 1, window ending at 0.22 s) and hybrid (agent 3) attacks and adds
    c_a to both."""
    sc = tiny.scenario(MEMBER)
    p = sc.params
    over = dict(traj_amplitude=jnp.zeros(n))
    if gains == "local_only":
        over["kappa_g"] = 0.0
    elif gains == "global_only":
        over["kappa_f"] = 0.0
    q = _quiet(sc, 1, **over)
    if gains == "attacked":
        q = jaxtvfc.with_params(q, attack_on=p.attack_on, attack_ca=[0.3, 0.0, 0.5, 0.0])
    p = q.params
    tr = jaxtvfc.simulate(q).trajectory
    h = np.asarray(tr.desired)
    assert np.max(np.abs(h - h[0])) == 0.0 and np.max(np.abs(np.asarray(tr.index) - 1.0)) > 1e-3
    dt = tiny.DT
    L = _laplacian(sc.config, np.asarray(p.edge_weights))
    kg = np.asarray(p.kappa_g)
    K = np.kron(np.diag(kg), np.eye(n)) + float(p.kappa_f) * np.kron(L, np.eye(n))
    S = scipy.linalg.block_diag(*np.asarray(p.sigma))
    on, ts, te = np.asarray(p.attack_on), np.asarray(p.attack_t_start), np.asarray(p.attack_t_end)
    delta, bias, ca = np.asarray(p.attack_scale), np.asarray(p.attack_bias), np.asarray(p.attack_ca)
    x, v = np.asarray(p.x0).reshape(-1) - h[0].reshape(-1), np.asarray(p.v0).reshape(-1)
    want = []
    for k in range(sc.config.n_steps):
        want.append(x.reshape(N, n))
        t = k * dt
        xi = v + K @ x
        pos = x.reshape(N, n) + h[0]
        act = on * ((t >= ts) & (t < te))
        g = act[:, None] * ((delta[:, None] - 1.0) * pos + bias - ca[:, None] * xi.reshape(N, n))
        u = -S @ xi - K @ v - (kg[:, None] * (np.asarray(p.sigma) @ g[:, :, None])[..., 0]).reshape(-1)
        x, v = x + dt * v + 0.5 * dt * dt * u, v + dt * u
    np.testing.assert_allclose(np.asarray(tr.position) - h, np.stack(want), rtol=0, atol=1e-13)
    if gains == "attacked":
        act = np.asarray(tr.attack_active)
        assert act[:, 0].max() == 1.0 and act[-1, 0] == 0.0 and act[-1, 2] == 1.0


def test_per_agent_sigma_equal_to_one_matrix_is_bit_identical():
    """sigma given once (shared) and as N equal per-agent matrices: the same run, bit for bit."""
    sec = tiny.sections(MEMBER)
    one = sec["gains"]["sigma"]
    sec["gains"]["sigma"] = [one] * N
    a = jaxtvfc.simulate(tiny.scenario(MEMBER))
    b = jaxtvfc.simulate(jaxtvfc.make_scenario(**sec))
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_per_agent_sigma_forms_load_and_mismatch_is_refused():
    """Scalar, n-vector (diagonal), n x n, or one per agent; a wrong count names the field."""
    eye = np.eye(2)
    for value, want in (
        (0.5, 0.5 * eye), ([1.0, 2.0], np.diag([1.0, 2.0])), ([[1.0, 0.1], [0.0, 1.0]], [[1.0, 0.1], [0.0, 1.0]]),
    ):
        sig = np.asarray(jaxtvfc.make_scenario(gains=dict(sigma=value)).params.sigma)
        assert sig.shape == (6, 2, 2)
        np.testing.assert_array_equal(sig, np.broadcast_to(want, (6, 2, 2)))
    per = [[[float(i + 1), 0.0], [0.0, 1.0]] for i in range(6)]
    sig = np.asarray(jaxtvfc.make_scenario(gains=dict(sigma=per)).params.sigma)
    np.testing.assert_array_equal(sig[:, 0, 0], np.arange(1, 7))
    scalars = np.asarray(jaxtvfc.make_scenario(gains=dict(sigma=[1, 2, 3, 4, 5, 6])).params.sigma)
    np.testing.assert_array_equal(scalars[:, 1, 1], np.arange(1, 7))  # N scalars: s_i I per agent
    with pytest.raises(jaxtvfc.ScenarioError) as info:
        jaxtvfc.make_scenario(gains=dict(sigma=per[:4]))
    assert info.value.field == "gains.sigma"
    bad = [row for row in per]
    bad[2] = [[-1.0, 0.0], [0.0, 1.0]]
    with pytest.raises(jaxtvfc.ScenarioError) as info:
        jaxtvfc.make_scenario(gains=dict(sigma=bad))
    assert info.value.field == "gains.sigma" and "agent 3" in info.value.message


def test_global_only_decouples_agents():
    """kappa_f = 0: perturbing agent 1 leaves every other agent exactly on its earlier path (moving
    formation, sensing noise on)."""
    sc = jaxtvfc.with_params(tiny.scenario(MEMBER), kappa_f=0.0, attack_on=np.zeros(N))
    base = np.asarray(jaxtvfc.simulate(sc).trajectory.position)
    x0 = np.asarray(sc.params.x0).copy()
    x0[0] += [0.5, -0.3]
    tr = jaxtvfc.simulate(jaxtvfc.with_params(sc, x0=x0, xhat0=x0)).trajectory
    pos = np.asarray(tr.position)
    assert np.max(np.abs(pos[:, 1:] - base[:, 1:])) < 1e-12
    assert np.max(np.abs(pos[:, 0] - base[:, 0])) > 0.1


def _index_np(p, cfg, xt):
    """eq:perf:index in NumPy: unit weights averaged over the present neighbours."""
    nbrs = [[] for _ in range(N)]
    for (i, j), w in zip(cfg.edges, np.asarray(p.edge_weights)):
        if w > 0:
            nbrs[i].append(j)
            nbrs[j].append(i)
    e_bar = [np.mean([xt[i] - xt[j] for j in nb], axis=0) for i, nb in enumerate(nbrs)]
    local = sum(np.linalg.norm(e) for e in e_bar)
    glob = sum(np.linalg.norm(x) for x in xt)
    return (float(p.vartheta) + local) / (float(p.vartheta) + local + float(p.alpha) * glob)


def test_index_is_one_on_the_desired_motion_and_matches_its_formula_off_it():
    sc = tiny.scenario(MEMBER)
    cfg, p = sc.config, sc.params
    h, hd, _ = jaxtvfc.trajectories.desired(cfg, p, 0.0)
    on = _quiet(sc, x0=h, v0=hd, xhat0=h)
    idx = np.asarray(jaxtvfc.simulate(on).trajectory.index)
    assert idx[0] == 1.0 and np.min(idx) > 0.999  # O(dt) ZOH bias only (NOTES item 11): 5.5e-4 here
    shift = jnp.ones((N, n), p.x0.dtype) * 0.1  # all agents shifted alike: e_bar = 0
    want = float(p.vartheta) / (float(p.vartheta) + float(p.alpha) * N * 0.1 * np.sqrt(2.0))
    assert float(jaxtvfc.metrics.performance_index(cfg, p, shift)) == pytest.approx(want, rel=1e-12)
    xt = np.random.default_rng(3).standard_normal((N, n)) * 0.2
    for w in (p.edge_weights, p.edge_weights.at[1].set(0.0)):  # an absent edge (weight 0) leaves the average
        q = p._replace(edge_weights=w)
        got = float(jaxtvfc.metrics.performance_index(cfg, q, jnp.asarray(xt)))
        assert got == pytest.approx(_index_np(q, cfg, xt), rel=1e-12)


BOUND = 0.035  # m: the divergence bound, between the stable run's error (0.03) and where c_a = 8 takes it


def test_unstable_attack_diverges_iff_kappa_c_above_one():
    """c_a = 8 (kappa_g c_a = 16) trips the divergence bound: flagged, state frozen, index 0 from
    then on, finite metrics; c_a = 0.4 (kappa_g c_a = 0.8) stays below it with a shrinking xi."""
    sc = tiny.scenario(MEMBER)  # noise on; the tracking error starts at 0.03 m

    def run(ca):
        return jaxtvfc.simulate(jaxtvfc.with_params(
            sc, attack_on=[1.0, 0.0, 0.0, 0.0], attack_scale=1.0, attack_bias=0.0, attack_ca=[ca, 0.0, 0.0, 0.0],
            attack_t_end=1e9, divergence_bound=BOUND))

    hi, lo = run(8.0), run(0.4)
    assert bool(hi.summary.diverged) and not bool(lo.summary.diverged)
    growth = set(jaxtvfc.metrics.GROWTH_NAN)  # NaN by design: the error never entered the fit band
    assert np.all(np.isnan([float(getattr(hi.summary, f)) for f in growth - {"growth_detect"}]))
    for name, leaf in [*hi.summary._asdict().items(), *hi.trajectory._asdict().items()]:
        if name not in growth:
            assert np.all(np.isfinite(np.asarray(leaf, dtype=float))), name
    tr = hi.trajectory
    div = np.asarray(tr.diverged)
    k = int(np.argmax(div))
    pos = np.asarray(tr.position)
    err = np.max(np.abs(pos - np.asarray(tr.desired)), axis=(1, 2))
    assert 10 < k < 29 and err[k - 1] > BOUND - 0.01 and err[k - 5] < BOUND  # (the bound is checked on x(t_k+1) - h(t_k))
    # the state that left the bound is never recorded: the last good one is frozen
    assert np.all(div[k:]) and np.all(np.asarray(tr.index)[k:] == 0.0) and np.all(np.asarray(tr.index)[:k] > 0.5)
    assert np.all(pos[k - 1:] == pos[k - 1])
    assert float(hi.summary.diverged_time) == pytest.approx(k * tiny.DT)
    assert float(hi.summary.min_index) == 0.0 and not bool(hi.summary.recovered)
    xi = np.linalg.norm(np.asarray(lo.trajectory.xi)[:, 0], axis=-1)
    assert xi[-1] < xi[5]


def test_cl_contains_the_unstable_attack():
    """The same attack (c_a = 5) with cooperative localization in the loop (the cl_gain member with
    gamma = 0: no tuning, i.e. mode cl): the detector rejects agent 1's GPS from the onset, the
    estimate feeds the global term, and agent 1's xi keeps decaying (Theorem 1) instead of growing
    ~5x as it does in mode none over the same 0.25 s."""
    runs = {}
    for member in (MEMBER, RESILIENT):
        sc = tiny.scenario(member)
        q = jaxtvfc.with_params(sc, attack_on=[1.0, 0.0, 0.0, 0.0], attack_scale=1.0, attack_bias=0.0,
                                attack_ca=[5.0, 0.0, 0.0, 0.0], attack_t_end=1e9, gamma=0.0)
        runs[member] = jaxtvfc.simulate(q)
    k_s = int(round(float(tiny.scenario(MEMBER).params.attack_t_start[0]) / tiny.DT))
    xi = {m: np.linalg.norm(np.asarray(r.trajectory.xi)[:, 0], axis=-1) for m, r in runs.items()}
    assert xi[MEMBER][-1] > 4.0 * xi[MEMBER][k_s]
    cl = runs[RESILIENT]
    assert np.all(np.asarray(cl.trajectory.kappa_g) == np.asarray(tiny.scenario(RESILIENT).params.kappa_g))
    assert not np.any(np.asarray(cl.trajectory.accepted)[k_s:, 0])
    assert xi[RESILIENT][-1] < xi[RESILIENT][k_s]
    assert not bool(cl.summary.diverged) and float(cl.summary.min_index) > 0.9


@pytest.mark.parametrize("beta", [0.1, 0.9])
def test_tuning_law_has_the_sign_and_projection_of_eq_cl_gain_regu(beta):
    """One step of eq:CL:gain:regu against its closed form: kappa + dt gamma tanh(sigma_beta (beta -
    chi_beta)), projected onto [0, kappa_max], from t_tune on (t_tune exactly on the step grid)."""
    p = tiny.scenario(RESILIENT).params
    kappa = jnp.asarray([0.0, 1.0, 2.0, 2.49])
    dt = 0.01
    rate = float(p.gamma) * np.tanh(float(p.sigma_beta) * (beta - float(p.chi_beta)))
    assert (rate > 0) == (beta > float(p.chi_beta))  # a clean GPS raises the gain, a bad one lowers it
    b = jnp.full((4,), beta)
    for t, on in ((float(p.t_tune) - dt, 0.0), (2 * dt, 1.0), (5 * dt, 1.0)):  # t_tune = 0.02 s
        got = np.asarray(jaxtvfc.controller.tune_gain(p, kappa, b, t, dt))
        want = np.clip(np.asarray(kappa) + on * dt * rate, 0.0, float(p.kappa_g_max))
        np.testing.assert_allclose(got, want, rtol=1e-14, atol=0, err_msg=f"t = {t}")
    got = np.asarray(jaxtvfc.controller.tune_gain(p, kappa, b, 1.0, 1.0))  # a long step hits a bound exactly
    assert np.all(got == (float(p.kappa_g_max) if beta > float(p.chi_beta) else 0.0))


def test_tuned_gain_follows_the_law_step_by_step_in_the_loop():
    """Mode cl_gain: the recorded kappa_g is the projected Euler recursion of eq:CL:gain:regu driven by
    the recorded GPS quality beta: it falls for the attacked agents, rises for a clean one and is
    held at kappa_max for the agent that starts there."""
    sc = tiny.scenario(RESILIENT)
    p = sc.params
    tr = jaxtvfc.simulate(sc).trajectory
    beta, kappa, t = np.asarray(tr.beta), np.asarray(tr.kappa_g), np.asarray(tr.time)
    prev = np.asarray(p.kappa_g)
    rate = float(p.gamma) * np.tanh(float(p.sigma_beta) * (beta - float(p.chi_beta)))
    for k in range(len(t)):
        on = float(t[k] >= float(p.t_tune) - 1e-12)
        prev = np.clip(prev + on * tiny.DT * rate[k], 0.0, float(p.kappa_g_max))
        np.testing.assert_allclose(kappa[k], prev, rtol=1e-13, atol=0, err_msg=f"step {k}")
    moved = kappa[-1] - np.asarray(p.kappa_g)
    assert moved[0] < -0.3 and moved[2] < -0.3  # the attacked agents 1 and 3: beta -> 0, the gain falls
    assert moved[1] > 0.3 and np.all(kappa[:, 3] == float(p.kappa_g_max))  # clean: rises; agent 4 held at the bound
