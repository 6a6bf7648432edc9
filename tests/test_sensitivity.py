"""Sensitivity tools on the tiny family: every objective against its definition and against
central differences (forward and reverse mode), the relaxation's bias, the stealthy attack
search, Sobol indices through our batching and the ``sensitivity`` command end to end.

The reverse-mode memory of the checkpointing (6,000 steps) is a bench target, not a test.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tomli_w

import jaxtvfc
from jaxtvfc import sensitivity as S
from jaxtvfc.engine import seed_keys
from jaxtvfc.scenario import build_scenario
from tests import tiny

MEMBER = "2d_none_gen"  # mode none: every objective is smooth (S.SMOOTHNESS)
RESILIENT = "2d_cl_gain_iso"
KEYS = ["attack[0].bias", "attack[0].delta", "attack[1].delta", "attack[0].c_a", "gains.kappa_g", "gains.kappa_f",
        "estimator.chi"]
KEY = seed_keys(0, 1)[0]  # the noise of seed 0, as the CLI draws it


def _f(doc, keys):
    sc = build_scenario(doc)
    inputs = S.resolve_keys(doc, sc.params, keys)
    theta = jnp.concatenate([jnp.asarray(k.value) for k in inputs])

    def f(th, checkpoint=None):
        return S.run_objectives(sc.config, S.apply_inputs(sc.params, inputs, th), KEY, checkpoint=checkpoint)

    return f, theta, inputs


def _central(f, theta):
    hs = np.array([S.fd_step(v) for v in np.asarray(theta)])
    pert = np.concatenate([np.asarray(theta)[None] + np.diag(hs), np.asarray(theta)[None] - np.diag(hs)])
    ys = np.stack(jax.jit(jax.vmap(f))(jnp.asarray(pert)), axis=1)  # (2 n_in, n_obj): S.Objectives stacked
    m = theta.size
    return ((ys[:m] - ys[m:]) / (2 * hs[:, None])).T  # (n_obj, n_in)


@pytest.fixture(scope="module")
def derivatives():
    """Forward mode (with the values), reverse mode (nested checkpointing) and central differences
    of every objective w.r.t. KEYS on the tiny member."""
    doc = tiny.sections(MEMBER)
    f, theta, inputs = _f(doc, KEYS)

    def with_value(t):
        y = f(t)
        return y, y

    fwd, val = jax.jit(jax.jacfwd(with_value, has_aux=True))(theta)
    rev = jax.jit(jax.jacrev(lambda t: f(t, "nested")))(theta)
    assert isinstance(fwd, S.Objectives) and fwd.rbar_exp.shape == theta.shape  # named Jacobians
    labels = [lab for k in inputs for lab in k.labels]
    return dict(theta=np.asarray(theta), value=np.asarray(val), fwd=np.asarray(fwd), rev=np.asarray(rev),
                fd=_central(f, theta), labels=labels)


def test_objectives_match_central_differences(derivatives):
    """Every objective x every input, noise on, fixed key: forward-mode AD == FD to 1e-4 relative."""
    jac, fd = derivatives["fwd"], derivatives["fd"]
    assert jac.shape == (len(S.OBJECTIVES), len(derivatives["labels"])) == (6, 8)
    scale = np.max(np.abs(fd), axis=1, keepdims=True)  # per objective
    err = np.abs(jac - fd)
    ok = err <= 1e-4 * np.abs(fd) + 1e-9 * scale
    assert ok.all(), f"worst rel err {np.max(err / np.maximum(np.abs(fd), 1e-300))}\n{jac}\n{fd}"
    chi = derivatives["labels"].index("estimator.chi")
    assert np.all(jac[:, chi] == 0.0) and np.all(fd[:, chi] == 0.0)  # mode none: the detector does not act
    attack = [i for i, lab in enumerate(derivatives["labels"]) if lab.startswith("attack")]
    assert np.all(np.abs(fd[:, attack]).max(axis=1) > 1e-6 * scale[:, 0])  # the attack moves every objective


def test_reverse_mode_equals_forward_mode(derivatives):
    fwd, rev = derivatives["fwd"], derivatives["rev"]
    np.testing.assert_allclose(rev, fwd, rtol=1e-9, atol=1e-12 * np.max(np.abs(fwd)))
    assert S.choose_mode(5, 1) == "forward" and S.choose_mode(8, 1) == "forward" and S.choose_mode(9, 1) == "reverse"


def test_objectives_equal_their_definitions_on_the_recorded_run(derivatives):
    """run_objectives' values at the member's own numbers == the same run through ``jaxtvfc.simulate``:
    its summary (restoration_window, rbar_exp = modified_restoration) and, in NumPy from its
    trajectory, the RMS-error, soft-min and KL objectives of the module docstring."""
    sc = tiny.scenario(MEMBER)
    res = jaxtvfc.simulate(sc, KEY)
    tr, s, p = res.trajectory, res.summary, sc.params
    t = np.asarray(tr.time)
    e = np.sqrt(np.mean(np.sum(np.asarray(tr.position - tr.desired) ** 2, axis=-1), axis=-1))
    w = (t >= float(p.window[0])) & (t < float(p.window[1]))
    q, T = np.asarray(tr.index)[w], 0.01
    act, kl = np.asarray(tr.attack_active), np.asarray(tr.kl)
    want = [float(s.restoration_window), float(s.modified_restoration),
            -T * np.log(np.mean(np.exp(-q / T))), e[-1], e[w].mean(), np.sum(act * kl) / np.sum(act)]
    np.testing.assert_allclose(derivatives["value"], want, rtol=1e-11)
    assert want[2] > q.min() - T * np.log(q.size) and want[2] >= q.min()  # the soft min's documented bounds


def test_relaxation_bias_shrinks_with_temperature(capsys):
    """cl_gain, d(restoration_window)/d(kappa_f) of the relaxed kernel -> the hard objective's central
    difference as tau -> 0 (its own Config: ``relax`` compiles the smooth switches; without the
    attack-free twin, which the objective does not read: half the kernel)."""
    hard = jaxtvfc.with_params(tiny.scenario(RESILIENT), kappa_g_max=3.0)  # the tuned gains stay inside
    kf = float(hard.params.kappa_f)
    h = S.fd_step(kf)
    y = [float(jaxtvfc.simulate(hard, KEY, params=hard.params._replace(kappa_f=jnp.asarray(kf + d))).summary
               .restoration_window) for d in (h, -h)]
    fd = (y[0] - y[1]) / (2 * h)
    doc = tiny.sections(RESILIENT)
    doc["scenario"].update(relax=True, reference_twin=False)  # restoration_window does not read the twin
    doc["tuning"]["kappa_g_max"] = 3.0
    sc = build_scenario(doc)
    inputs = S.resolve_keys(doc, sc.params, ["gains.kappa_f"])

    def relaxed(th, tau):
        p = S.apply_inputs(sc.params, inputs, th)._replace(relax_tau_accept=tau, relax_tau_proj=tau / 10)
        return S.run_objectives(sc.config, p, KEY)[0]

    taus = jnp.asarray([3.0, 1.0, 0.3, 0.1, 0.03])
    # forward mode: one input (a cheaper compile than reverse; the modes agree, test above)
    g = np.asarray(jax.jit(jax.vmap(jax.jacfwd(relaxed), in_axes=(None, 0)))(jnp.asarray([kf]), taus))[:, 0]
    bias = np.abs(g - fd) / abs(fd)
    with capsys.disabled():
        print(f"\nrelaxation bias, d restoration_window / d kappa_f, {RESILIENT}, hard FD = {fd:.6g}")
        for t, gi, b in zip(np.asarray(taus), g, bias):
            print(f"  tau_accept={t:<5g} tau_proj={t / 10:<6g} relaxed dJ/dp={gi:.6g} rel. bias={b:.2e}")
    assert np.all(np.diff(bias) < 0)  # monotone
    assert bias[-1] < 1e-4 and bias[0] > 0.1  # and it does shrink, from far above the FD's own error


def test_sobol_indices_of_an_additive_toy_match_the_analytic_values():
    """Y = a x1 + b x2 (+ 0 x3), x ~ U[0, 1]^3 through our batched evaluation and SALib:
    S1 = ST = a^2 / (a^2 + b^2), b^2 / (a^2 + b^2), 0."""
    from jaxtvfc.sensitivity import sobol as G

    a, b = 2.0, 1.0
    problem = dict(num_vars=3, names=["x1", "x2", "x3"], bounds=[[0.0, 1.0]] * 3)
    Si, X, Y = G.sobol_indices(problem, lambda x: a * x[0] + b * x[1] + 0.0 * x[2], 1024, seed=3, chunk=1000)
    assert X.shape == (1024 * 5, 3) and Y.shape == (1024 * 5,)
    np.testing.assert_allclose(Y, a * X[:, 0] + b * X[:, 1], rtol=1e-14)  # chunked and padded, row by row
    exact = np.array([a * a, b * b, 0.0]) / (a * a + b * b)
    for name in ("S1", "ST"):
        err = np.abs(np.asarray(Si[name]) - exact)
        assert np.all(err <= np.asarray(Si[name + "_conf"]) + 1e-12), (name, Si[name], Si[name + "_conf"])


def test_attack_search_beats_its_start_and_stays_undetected():
    """cl_gain, 30 steps: the found bias profile adds at least twice the start's damage over the
    unattacked run (``jaxtvfc.simulate`` of the search's neutral attack), stays within the budget
    with its first knot pinned to 0, and its exact re-simulation (the search's certification: hard
    detector, no relaxation) never reaches s chi."""
    from jaxtvfc.sensitivity import attack_search as A

    sc = tiny.scenario(RESILIENT)
    cfg, p = sc.config.replace(reference_twin=False), sc.params  # the damage does not read the twin: half the kernel
    budget, stealth = 0.01, 0.9  # m: the tiny filter (R ~ (5e-4 m)^2) sees a few mm
    r = A.search(cfg, p, KEY, agent=1, budget=budget, stealth=stealth, n_knots=4, steps=30, lr=0.05)
    base = A.neutral_attack(cfg, p, 1, float(p.window[0]))
    d0 = float(jaxtvfc.simulate(sc, KEY, params=base).summary.restoration_window)  # GPS = x: no attack (twin on)
    assert r.damage - d0 >= 2.0 * abs(r.damage_start - d0) and r.damage > r.damage_start, (r.damage, r.damage_start, d0)
    assert np.all(np.linalg.norm(r.knots, axis=-1) <= budget * (1 + 1e-12)) and np.all(r.knots[0] == 0.0)
    assert r.kl_trace.shape == (cfg.n_steps,) and r.kl_trace.max() == r.kl_max
    assert not r.detected and r.kl_max <= stealth * r.chi and r.chi == float(p.chi)
    hist = np.asarray(r.history)
    assert hist[-1, 0] > hist[0, 0] and hist[0, 0] == pytest.approx(r.damage_start, rel=1e-12)


def test_sensitivity_command_end_to_end(derivatives, tmp_path, capsys, monkeypatch):
    """`jaxtvfc sensitivity FILE KEY=VALUE --wrt ... --json` on the tiny member's file: the value,
    derivative and elasticity rows are the fixture's forward-mode numbers of the same objective;
    the closed loop is traced once (not once more for the value), and a second call on the same
    scenario reuses the compiled kernel (no trace) and returns the same report.
    The override drops the attack-free twin (half the kernel to compile; mean_error does not read
    it); ``--check-fd`` would compile one more kernel (AD == FD of every objective: the fixture's)."""
    from jaxtvfc import cli
    from jaxtvfc.cli._common import load_scenario_doc
    from jaxtvfc.sensitivity import local

    f = tmp_path / "s.toml"
    f.write_bytes(tomli_w.dumps(tiny.sections(MEMBER)).encode())
    out = tmp_path / "r.json"
    traces = []

    def counted(*a, **kw):
        traces.append(1)
        return run_objectives(*a, **kw)

    run_objectives = S.derivatives.run_objectives
    monkeypatch.setattr(S.derivatives, "run_objectives", counted)
    monkeypatch.setattr(local, "_KERNELS", type(local._KERNELS)())  # no kernel of an earlier test
    rc = cli.main(["sensitivity", str(f), "scenario.reference_twin=false", "--wrt", "attack[0].bias,gains.kappa_g",
                   "--objective", "mean_error", "--json", str(out)])
    assert rc == 0
    assert len(traces) == 1  # the value comes out of the Jacobian's pass (has_aux): the loop traced once
    doc, sc = load_scenario_doc(f, ["scenario.reference_twin=false"])
    again = local.local_sensitivity(doc, sc, ["attack[0].bias", "gains.kappa_g"], local.LocalOptions("mean_error"))
    assert len(traces) == 1  # the same scenario again: its kernel is reused, nothing traced or compiled
    assert again.to_json(wall=False) == json.loads(out.read_text())
    rep = json.loads(out.read_text())
    labels = ["attack[0].bias[0]", "attack[0].bias[1]", "gains.kappa_g"]
    assert rep["mode"] == "forward" and [r["input"] for r in rep["rows"]] == labels
    m = S.OBJECTIVES.index("mean_error")
    J = derivatives["value"][m]
    assert rep["value"] == pytest.approx(J, rel=1e-12)
    for r in rep["rows"]:
        j = derivatives["labels"].index(r["input"])
        assert r["p"] == derivatives["theta"][j]
        assert r["derivative"] == pytest.approx(derivatives["fwd"][m, j], rel=1e-9)
        assert r["elasticity"] == pytest.approx(derivatives["fwd"][m, j] * r["p"] / J, rel=1e-9)
    assert "d log J / d log p" in capsys.readouterr().out
