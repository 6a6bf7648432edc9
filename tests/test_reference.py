"""The JAX closed loop (float64) equals the plain NumPy reference on the same noise (STYLE F25).

Four static structures (one compile each) cover 2-D and 3-D, every attack kind (additive, hybrid,
unstable, U-hybrid, ramp), every resilience mode (none, cl, gain, cl_gain), the isotropic and the
general filter path, the realism layer (latency, sample-and-hold, command hold, saturation,
actuator lag), the attack-free twin on and off, and a diverging unstable attack. One scenario runs
through the public ``jaxtvfc.simulate`` with its own ``fold_in`` noise, replayed into the reference.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jax.random as jr
import jax.tree_util as jtu
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc.defaults import default_params
from tests.helpers import assert_tree_allclose, run_kernel, tol
from tests.reference import closed_loop_np as ref

_GENERAL_2D = dict(
    Q=[[4.0e-4, 1.0e-4], [1.0e-4, 2.0e-4]],
    R_gps=[[3.0e-7, -1.0e-7], [-1.0e-7, 2.0e-7]],
    R_rel=[[2.0e-7, 0.5e-7], [0.5e-7, 4.0e-7]],
    P0=[[5.0e-7, 1.0e-7], [1.0e-7, 3.0e-7]],
)
# Used with the realism layer: readings held over sense_every = 2 steps reach the filter (period
# command_every = 3) with a varying age, an O(v dt) error the filter does not model; GPS noise of
# 5 mm (R ~ (5e-3)^2) keeps that below chi so the detector is not saturated for every agent.
_GENERAL_3D = dict(
    Q=[[4.0e-4, 1.0e-4, 0.0], [1.0e-4, 3.0e-4, -0.5e-4], [0.0, -0.5e-4, 2.0e-4]],
    R_gps=[[3.0e-5, -1.0e-5, 0.2e-5], [-1.0e-5, 2.0e-5, 0.0], [0.2e-5, 0.0, 2.5e-5]],
    R_rel=[[2.0e-5, 0.5e-5, 0.0], [0.5e-5, 4.0e-5, 0.3e-5], [0.0, 0.3e-5, 3.0e-5]],
    P0=[[5.0e-5, 0.0, 0.0], [0.0, 3.0e-5, 0.0], [0.0, 0.0, 4.0e-5]],
    chi=8.0,
)

# name -> make_scenario sections. Attack windows start early so a few hundred steps show them.
SPECS = {
    # mode none, isotropic, lemniscate, non-unit weights; additive (window ends), hybrid, ramp.
    "2d_none_iso": dict(
        scenario=dict(duration=1.5, dt=0.01, mode="none"),
        graph=dict(kind="ring_with_chords", weights=[1.0, 0.5, 1.5, 1.0, 2.0, 0.8, 1.2, 1.0]),
        attack=[
            dict(agent=1, kind="additive", t_start=0.3, t_end=1.1, bias=[0.8, -0.5]),
            dict(agent=3, kind="hybrid", t_start=0.505, delta=1.3, bias=[-0.4, 0.2]),
            dict(agent=5, kind="ramp", t_start=0.4, rate=[0.6, -0.3]),
        ],
        initial=dict(offset=[0.05, -0.03]),
        metrics=dict(window=[0.2, 1.4], recover_eps=1e-3),
    ),
    # mode cl, general filter, keyframe centre, hexagon -> rectangle, star graph (padded slots),
    # non-diagonal sigma, velocity_blend 0.5; U-hybrid and bounded unstable (kappa_g c_a < 1).
    "2d_cl_general": dict(
        scenario=dict(duration=1.5, dt=0.01, mode="cl", isotropic_filter=False),
        graph=dict(kind="star", center=2),
        gains=dict(kappa_f=1.5, kappa_g=[2.0, 1.0, 2.0, 1.5, 2.0, 2.5], sigma=[[1.0, 0.2], [0.1, 0.8]]),
        trajectory=dict(
            kind="keyframes", waypoints=[[0.0, 0.0], [1.0, 0.5], [1.5, -0.5]], times=[0.0, 0.7, 1.3]
        ),
        formation=dict(
            keyframes=[dict(shape="hexagon", reach=0.0, leave=0.4), dict(shape="rectangle", reach=1.2)]
        ),
        attack=[
            dict(agent=1, kind="u_hybrid", t_start=0.3, delta=1.2, bias=[-0.3, 0.4], c_a=0.3),
            dict(agent=4, kind="unstable", t_start=0.6, c_a=0.4),
        ],
        estimator=dict(_GENERAL_2D, velocity_blend=0.5),
        metrics=dict(window=[0.2, 1.4]),
    ),
    # mode gain, isotropic, 3-D lemniscate with vertical waves, ring of 5, dt 0.02, no twin;
    # hybrid and ramp. Runs through the public jaxtvfc.simulate.
    "3d_gain_iso": dict(
        scenario=dict(n_agents=5, dim=3, duration=2.4, dt=0.02, mode="gain", reference_twin=False),
        graph=dict(kind="ring"),
        gains=dict(kappa_f=2.0, kappa_g=[2.0, 1.5, 2.0, 2.5, 2.0]),
        trajectory=dict(center=[0.0, 0.0, 0.7], amplitude=[1.3, -1.2, 0.2], period=6.0),
        formation=dict(z_wave_amp=0.15, z_wave_omega=2.0),
        attack=[
            dict(agent=2, kind="hybrid", t_start=0.4, delta=0.8, bias=[0.3, 0.3, -0.2]),
            dict(agent=4, kind="ramp", t_start=0.6, t_end=2.0, rate=[0.5, 0.0, 0.2]),
        ],
        tuning=dict(gamma=2.0, t_tune=0.3, kappa_g_max=2.5),
        initial=dict(offset=[0.02, 0.0, -0.02]),
        metrics=dict(window=[0.5, 2.2]),
    ),
    # mode cl_gain, general filter, circle, knn graph, realism layer fully on, relative-velocity
    # noise, attacker's xi on the tuned gain; additive and bounded unstable.
    "3d_cl_gain_general_realism": dict(
        scenario=dict(dim=3, duration=1.5, dt=0.01, mode="cl_gain", isotropic_filter=False),
        graph=dict(kind="knn", k=2),
        trajectory=dict(kind="circle", center=[0.0, 0.0, 1.0], amplitude=[1.0, 1.0, 0.0], period=8.0),
        attack=[
            dict(agent=1, kind="additive", t_start=0.3, bias=[1.0, -0.5, 0.2]),
            dict(agent=3, kind="unstable", t_start=0.5, c_a=0.3),
        ],
        gains=dict(kappa_g=[2.0, 1.8, 2.0, 1.9, 2.0, 2.0]),
        noise=dict(gps=5e-3, rel=5e-3, relvel=0.01),
        estimator=_GENERAL_3D,
        tuning=dict(t_tune=0.2, gamma=1.5, kappa_g_max=2.0),
        metrics=dict(window=[0.2, 1.4], attack_xi_nominal=0.0),
        realism=dict(latency_steps=2, sense_every=2, command_every=3, u_max=0.65, actuator_tau=0.05),
    ),
}


@functools.lru_cache(maxsize=None)
def _scenario(name):
    sc = jaxtvfc.make_scenario(**SPECS[name])
    if name == "2d_cl_general":  # a prior estimate off the true start (EIF prior convention)
        x0 = np.asarray(sc.params.x0)
        sc = jaxtvfc.with_params(sc, xhat0=x0 + 1e-3 * np.cos(np.arange(x0.size)).reshape(x0.shape))
    return sc


def _diverging_scenario():
    """Same static structure as ``2d_none_iso`` (no recompile), agent 4 unstable with kappa_g c_a = 10."""
    spec = dict(SPECS["2d_none_iso"])
    spec["attack"] = [dict(agent=4, kind="unstable", t_start=0.2, c_a=5.0)]
    spec["metrics"] = dict(window=[0.2, 1.4], divergence_bound=5.0)
    return jaxtvfc.make_scenario(**spec)


def _compare(got, want, steps=slice(None), name=""):
    t = tol(np.float64)
    got_steps = {k: got[k][steps] for k in ref.STEP_FIELDS}
    want_steps = {k: want[k][steps] for k in ref.STEP_FIELDS}
    assert_tree_allclose(got_steps, want_steps, name=f"{name} step", **t)


def _compare_summary(got, want, name=""):
    g = {k: got["summary"][k] for k in ref.SUMMARY_FIELDS}
    w = {k: np.asarray(want["summary"][k]) for k in ref.SUMMARY_FIELDS}
    # atol: summaries that are sums of many near-zero terms (restoration, integrals) or exact zeros.
    assert_tree_allclose(g, w, rtol=tol(np.float64)["rtol"], atol=1e-12, name=f"{name} summary")


def _assert_exercised(sc, out):
    """The scenario really does what its name claims (attacks active, branches taken)."""
    cfg, p = sc.config, sc.params
    act = out["attack_active"]
    for i in np.nonzero(np.asarray(p.attack_on))[0]:
        assert act[:, i].max() == 1.0 and act[:, i].min() == 0.0, (
            f"agent {i + 1}'s attack window not inside the run"
        )
    assert np.any(out["kl"] >= float(p.chi)), "no alarm: the detector branch is not exercised"
    if cfg.mode.uses_estimate:
        assert not np.all(out["accepted"]), "no GPS rejection: cooperative localization not exercised"
    if cfg.mode.tunes_gain:
        assert np.max(np.abs(out["kappa_g"] - np.asarray(p.kappa_g))) > 1e-3, "kappa_g never tuned"
    if np.isfinite(float(p.u_max)):
        assert np.max(np.linalg.norm(out["command"], axis=-1)) > float(p.u_max), "saturation never binds"
    assert not out["summary"]["diverged"]
    for k, v in out["summary"].items():
        assert np.all(np.isfinite(v)), k


@pytest.mark.slow  # 23 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("name", ["2d_none_iso", "2d_cl_general", "3d_cl_gain_general_realism"])
def test_kernel_matches_reference(name):
    sc = _scenario(name)
    cfg, p = sc.config, sc.params
    noise = ref.standard_noise(cfg, cfg.n_steps, seed=11)
    got = run_kernel(cfg, p, noise)
    want = ref.run_reference(cfg, p, ref.noise_fn_from(noise))
    _assert_exercised(sc, want)
    _compare(got, want, name=name)
    _compare_summary(got, want, name=name)


@pytest.mark.slow  # 7 s in the measured default run: out of the few-minute suite
def test_public_simulate_matches_reference_on_its_own_noise():
    """``jaxtvfc.simulate`` (fold_in noise, no twin) replayed step by step into the reference."""
    sc = _scenario("3d_gain_iso")
    cfg, p = sc.config, sc.params
    key = jr.key(3)
    draw = jax.jit(jax.vmap(lambda k: jaxtvfc.noise.draw_noise(cfg, key, k, jnp.float64)))
    noise = {k: np.asarray(v) for k, v in draw(jnp.arange(cfg.n_steps))._asdict().items() if v is not None}
    res = jaxtvfc.simulate(sc, key, record_every=1)
    got = {k: np.asarray(v) for k, v in res.trajectory._asdict().items()}
    got["summary"] = {k: np.asarray(v) for k, v in res.summary._asdict().items()}
    want = ref.run_reference(cfg, p, ref.noise_fn_from(noise))
    _assert_exercised(sc, want)
    assert np.all(want["index_ref"] == 1.0)  # no twin: recovery is measured against I = 1
    _compare(got, want, name="simulate")
    _compare_summary(got, want, name="simulate")


def test_diverging_unstable_attack_matches_reference_until_divergence():
    """kappa_g c_a > 1 diverges: same flag and instant, same trajectory before it, finite metrics."""
    sc = _diverging_scenario()
    assert sc.config == _scenario("2d_none_iso").config  # shares the compiled kernel
    cfg, p = sc.config, sc.params
    noise = ref.standard_noise(cfg, cfg.n_steps, seed=5)
    got = run_kernel(cfg, p, noise)
    want = ref.run_reference(cfg, p, ref.noise_fn_from(noise))
    for out in (got, want):
        assert bool(out["summary"]["diverged"])
        assert out["diverged"][-1] and not out["diverged"][0]
        for k, v in out["summary"].items():
            assert np.all(np.isfinite(v)), k
        for k in ref.STEP_FIELDS:
            assert np.all(np.isfinite(np.asarray(out[k], np.float64))), k
    k_div = int(np.argmax(want["diverged"]))
    assert 0.3 < k_div * cfg.dt < 1.4  # diverged during the run, after the onset at 0.2 s
    assert int(np.argmax(got["diverged"])) == k_div
    _compare(got, want, steps=slice(0, k_div), name="diverging")
    # After the flag: index 0, state frozen, twin unaffected.
    for out in (got, want):
        assert np.all(out["index"][k_div:] == 0.0)
        assert np.all(out["position"][k_div:] == out["position"][k_div])
        assert np.min(out["index_ref"]) > 0.8  # the twin (no attack) never diverges
    _compare_summary(got, want, name="diverging")


@pytest.mark.slow  # 17 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_sim_step_preserves_dtype(dtype):
    """STYLE D19: the jitted kernel (``init_sim``, ``sim_step`` under ``run_scan``, ``finalize``) and
    ``draw_noise`` keep every float leaf of the state, the per-step outputs, the summary and the
    noise sample in the input dtype.

    A tiny structure (3 agents, general filter, realism layer on) keeps the two compiles cheap.
    """
    cfg = jaxtvfc.Config(
        n_agents=3,
        dim=2,
        duration=0.1,
        edges=((0, 1), (1, 2)),
        mode="cl_gain",
        isotropic_filter=False,
        reference_twin=False,
        latency_steps=1,
        sense_every=2,
        command_every=2,
    )
    p = default_params(
        cfg,
        dtype=dtype,
        attack_on=[1.0, 0.0, 0.0],
        attack_t_start=[0.03, 1.0, 1.0],
        attack_bias=[[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]],
        t_tune=0.0,
        u_max=5.0,
        actuator_tau=0.02,
    )
    noise = ref.standard_noise(cfg, cfg.n_steps, seed=0)
    outs, summary, final = run_kernel(cfg, p, noise, device=True)
    init = jaxtvfc.init_sim(cfg, p)
    drawn = jaxtvfc.noise.draw_noise(cfg, jr.key(0), jnp.asarray(3), dtype)
    n_float = 0
    for tree in (init, final, outs, summary, drawn):
        for path, leaf in jtu.tree_flatten_with_path(tree)[0]:
            if jnp.issubdtype(leaf.dtype, jnp.floating):
                n_float += 1
                assert leaf.dtype == dtype, f"{jtu.keystr(path)}: {leaf.dtype}"
    assert n_float > 30
    assert jtu.tree_structure(final) == jtu.tree_structure(init)
    assert np.all(np.isfinite(np.asarray(outs.position)))
    assert not np.all(np.asarray(outs.accepted))  # the attack is seen: both estimator branches ran
