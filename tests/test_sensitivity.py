"""Sensitivity tools: objectives vs central differences, forward == reverse, the relaxation's bias,
checkpointed reverse-mode memory, the stealthy attack search and Sobol indices through our batching."""

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxtvfc import sensitivity as S
from jaxtvfc.scenario import build_scenario

KEYS = ["attack[0].bias", "attack[0].delta", "gains.kappa_g", "gains.kappa_f", "estimator.chi"]


def _doc(mode, duration=1.5, relax=False, **extra):
    doc = dict(
        scenario=dict(duration=duration, dt=0.01, mode=mode, noise=True, record_every=0, relax=relax),
        attack=[dict(agent=2, kind="additive", bias=[0.3, -0.2], t_start=0.5)],
        metrics=dict(window=[0.5, duration]),
        tuning=dict(t_tune=0.5, kappa_g_max=3.0),  # the tuned gain stays inside its bounds
    )
    for sec, vals in extra.items():
        doc.setdefault(sec, {}).update(vals)
    return doc


def _fn(doc, keys, **kw):
    sc = build_scenario(doc)
    inputs = S.resolve_keys(doc, sc.params, keys)
    theta = jnp.concatenate([jnp.asarray(k.value) for k in inputs])
    key = jr.key(1)

    def f(th):
        return S.run_objectives(sc.config, S.apply_inputs(sc.params, inputs, th), key, **kw)

    return f, theta


def _central(f, theta):
    hs = np.array([S.fd_step(v) for v in np.asarray(theta)])
    pert = np.concatenate([np.asarray(theta)[None] + np.diag(hs), np.asarray(theta)[None] - np.diag(hs)])
    ys = np.asarray(jax.jit(jax.vmap(f))(jnp.asarray(pert)))
    m = theta.size
    return ((ys[:m] - ys[m:]) / (2 * hs[:, None])).T  # (n_obj, n_in)


@pytest.mark.slow  # 63 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("mode", ["none", "cl", "cl_gain"])
def test_objectives_match_central_differences(mode):
    """Every objective x mode, away from switches (noise on, fixed key): AD == FD to 1e-4 relative."""
    f, theta = _fn(_doc(mode), KEYS)
    jac = np.asarray(jax.jit(jax.jacfwd(f))(theta))
    fd = _central(f, theta)
    assert jac.shape == (len(S.OBJECTIVES), theta.size)
    scale = np.max(np.abs(fd), axis=1, keepdims=True)  # per objective
    err = np.abs(jac - fd)
    ok = err <= 1e-4 * np.abs(fd) + 1e-9 * scale
    assert ok.all(), f"{mode}: worst rel err {np.max(err / np.maximum(np.abs(fd), 1e-300))}\n{jac}\n{fd}"
    assert np.all(np.abs(fd[:, 0]) > 0) or mode != "none"  # the attack moves every objective in mode none


@pytest.mark.slow
def test_forward_and_reverse_modes_agree():
    f, theta = _fn(_doc("cl_gain"), KEYS)
    g = _fn(_doc("cl_gain"), KEYS, checkpoint="nested")[0]
    fwd = np.asarray(jax.jit(jax.jacfwd(f))(theta))
    rev = np.asarray(jax.jit(jax.jacrev(g))(theta))
    np.testing.assert_allclose(rev, fwd, rtol=1e-9, atol=1e-12 * np.max(np.abs(fwd)))
    assert S.choose_mode(5, 1) == "forward" and S.choose_mode(300, 1) == "reverse"


@pytest.mark.slow  # 12 s in the measured default run: out of the few-minute suite
def test_run_objectives_uses_the_default_kernel_unchanged():
    """The summary objectives equal simulate_one's (same kernel, same noise), bit for bit."""
    import jaxtvfc

    sc = build_scenario(_doc("cl_gain"))
    key = jr.key(1)
    v = jax.jit(lambda p: S.run_objectives(sc.config, p, key))(sc.params)
    s = jax.jit(lambda p: jaxtvfc.simulate_one(sc.config, p, key, 0).summary)(sc.params)
    assert float(v[0]) == float(s.restoration_window)
    assert float(v[1]) == float(s.modified_restoration)


@pytest.mark.slow  # 29 s in the measured default run: out of the few-minute suite
def test_relaxation_bias_shrinks_with_temperature(capsys):
    """cl_gain, d(restoration)/d(kappa_f) of the relaxed kernel -> the hard objective's FD as tau -> 0."""
    f, theta = _fn(_doc("cl_gain"), ["gains.kappa_f"])
    fd = _central(f, theta)[0, 0]
    sc = build_scenario(_doc("cl_gain", relax=True))
    inputs = S.resolve_keys(_doc("cl_gain"), sc.params, ["gains.kappa_f"])
    key = jr.key(1)

    def relaxed(th, tau):
        p = S.apply_inputs(sc.params, inputs, th)._replace(relax_tau_accept=tau, relax_tau_proj=tau / 10)
        return S.run_objectives(sc.config, p, key)[0]

    grad = jax.jit(jax.vmap(jax.grad(relaxed), in_axes=(None, 0)))
    taus = jnp.asarray([3.0, 1.0, 0.3, 0.1, 0.03])
    g = np.asarray(grad(theta, taus))[:, 0]
    bias = np.abs(g - fd) / abs(fd)
    with capsys.disabled():
        print("\nrelaxation bias, d restoration_window / d kappa_f, cl_gain, hard FD = %.6g" % fd)
        for t, gi, b in zip(np.asarray(taus), g, bias):
            print(f"  tau_accept={t:<5g} tau_proj={t / 10:<6g} relaxed dJ/dp={gi:.6g} rel. bias={b:.2e}")
    # Monotone down to the central difference's own error (round-off ~eps/h = 2e-11 times |f/f'|,
    # measured ~1e-8 relative here): below 1e-7 the comparison is between two FD-sized errors.
    floor = 1e-7
    assert np.all((np.diff(bias) <= 1e-12 + 1e-9 * bias[:-1]) | (bias[1:] < floor))  # monotone
    assert bias[-1] < 1e-4 and bias[0] > 100 * floor  # and it does shrink, from far above the floor


@pytest.mark.slow
def test_checkpointed_reverse_mode_memory_is_bounded(capsys):
    """6,000 steps, reverse mode: XLA's temp allocation with and without checkpointing."""
    doc = dict(scenario=dict(duration=60.0, dt=0.01, mode="cl", record_every=0),
               attack=[dict(agent=2, kind="additive", bias=[0.3, -0.2], t_start=15.0)])
    sc = build_scenario(doc)
    assert sc.config.n_steps == 6000
    inputs = S.resolve_keys(doc, sc.params, ["gains.kappa_g"])
    th = jnp.asarray([2.0])
    temp = {}
    for ck in (None, "step", "nested"):
        def loss(t, ck=ck):
            return S.run_objectives(sc.config, S.apply_inputs(sc.params, inputs, t), jr.key(0), checkpoint=ck)[0]

        temp[ck] = jax.jit(jax.grad(loss)).lower(th).compile().memory_analysis().temp_size_in_bytes
    with capsys.disabled():
        print("\nreverse-mode temp bytes, 6000 steps:", {str(k): v for k, v in temp.items()})
    assert temp["nested"] < temp["step"] < temp[None]
    assert temp["nested"] < 2e6  # ~sqrt(6000) carries


def test_sobol_indices_of_an_additive_toy_match_the_analytic_values():
    """Y = a x1 + b x2 (+ 0 x3), x ~ U[0, 1]^3 through our batched evaluation and SALib:
    S1 = ST = a^2 / (a^2 + b^2), b^2 / (a^2 + b^2), 0."""
    from jaxtvfc.sensitivity import sobol as G

    a, b = 2.0, 1.0
    problem = dict(num_vars=3, names=["x1", "x2", "x3"], bounds=[[0.0, 1.0]] * 3)
    Si, X, Y = G.sobol_indices(problem, lambda x: a * x[0] + b * x[1] + 0.0 * x[2], 1024, seed=3, chunk=1000)
    assert X.shape == (1024 * 5, 3) and Y.shape == (1024 * 5,)
    exact = np.array([a * a, b * b, 0.0]) / (a * a + b * b)
    for name in ("S1", "ST"):
        err = np.abs(np.asarray(Si[name]) - exact)
        assert np.all(err <= np.asarray(Si[name + "_conf"]) + 1e-12), (name, Si[name], Si[name + "_conf"])


@pytest.mark.slow  # 4 s in the measured default run: out of the few-minute suite
def test_sobol_of_the_closed_loop_through_the_kernel():
    """SALib samples -> one vmapped kernel -> SALib analysis on a short run (indices in [0, 1])."""
    from jaxtvfc.sensitivity import sobol as G

    doc = _doc("none", duration=1.0)
    sc = build_scenario(doc)
    f, _ = G.scenario_model(doc, sc, ["attack[0].delta", "gains.kappa_g"], "restoration_window", jr.key(0))
    problem = dict(num_vars=2, names=["delta", "kappa_g"], bounds=[[1.0, 2.0], [1.0, 3.0]])
    Si, X, Y = G.sobol_indices(problem, f, 16, seed=0)
    assert np.all(np.isfinite(Y)) and Y.shape == (16 * 4,)
    assert np.all(np.asarray(Si["ST"]) > -0.2) and "S1_conf" in Si


@pytest.mark.slow
def test_attack_search_doubles_damage_and_stays_undetected():
    """cl_gain, 8 s: the found profile does >= 2x the start's damage and is never detected when
    re-simulated exactly (hard detector, no relaxation)."""
    from jaxtvfc.sensitivity import attack_search as A

    doc = dict(scenario=dict(duration=8.0, dt=0.01, mode="cl_gain", record_every=0),
               metrics=dict(window=[2.0, 8.0]), tuning=dict(t_tune=2.0))
    sc = build_scenario(doc)
    r = A.search(sc.config, sc.params, jr.key(0), agent=1, budget=1.0, stealth=0.9, n_knots=6, steps=30)
    assert r.damage >= 2.0 * r.damage_start, (r.damage, r.damage_start)
    assert not r.detected and r.kl_max <= 0.9 * r.chi
    # Independent exact re-simulation through the public kernel's profile hook.
    vals, kl = A.simulate_profile(sc.config, A.neutral_attack(sc.config, sc.params, 1, 2.0), jr.key(0), 1,
                                  jnp.asarray(r.times), jnp.asarray(r.knots))
    assert float(jnp.max(kl)) < float(sc.params.chi)
    np.testing.assert_allclose(float(vals[0]), r.damage, rtol=1e-12)


@pytest.mark.slow
def test_sensitivity_command_end_to_end(tmp_path, capsys):
    """`jaxtvfc sensitivity FILE --wrt ... --check-fd --json` on a short scenario."""
    import json

    from jaxtvfc import cli

    f = tmp_path / "s.toml"
    f.write_text(
        '[scenario]\nduration = 1.0\nmode = "none"\nrecord_every = 0\n'
        '[metrics]\nwindow = [0.5, 1.0]\n'
        '[[attack]]\nagent = 3\nkind = "additive"\nbias = [0.3, -0.2]\nt_start = 0.5\n'
    )
    out = tmp_path / "r.json"
    rc = cli.main(["sensitivity", str(f), "--wrt", "attack[0].bias,gains.kappa_g", "--objective", "mean_error",
                   "--check-fd", "--json", str(out)])
    assert rc == 0
    rep = json.loads(out.read_text())
    assert rep["mode"] == "forward" and [r["input"] for r in rep["rows"]] == [
        "attack[0].bias[0]", "attack[0].bias[1]", "gains.kappa_g"]
    for r in rep["rows"]:
        assert r["fd_rel_err"] < 1e-4
    assert "d log J / d log p" in capsys.readouterr().out
