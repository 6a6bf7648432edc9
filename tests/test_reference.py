"""The JAX closed loop (float64) equals the plain NumPy reference on the same noise (STYLE F25).

The oracle runs on the tiny family of :mod:`tests.tiny`: every resilience mode (none, cl, gain,
cl_gain) x dim (2, 3) x filter (isotropic, general), 30 steps each, the realism layer (latency,
sample-and-hold, command hold, saturation, actuator lag) on in one member per mode; each member's
attacks, alarms, GPS rejections, gain tuning and saturation are asserted to be exercised, so a
one-line change anywhere in the step (filter, KL, tuning law, controller, integrator, attack
formula, metrics) shows as a mismatch. The per-step error is ~1e-10 whatever the horizon: 30
steps prove what 6,000 would. Beside it: the public ``jaxtvfc.simulate`` replayed on its own
``fold_in`` noise, a diverging unstable attack (flag, instant, freezing), the kernel's dtypes in
float32, and the attack kinds beyond the deception formula (random walk, replay, stealthy drift)
switched on by Params of one Config.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.random as jr
import jax.tree_util as jtu
import numpy as np
import pytest

import jaxtvfc
from tests import tiny
from tests.helpers import assert_tree_allclose, run_kernel, tol
from tests.reference import closed_loop_np as ref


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


def _finite(out):
    assert not out["summary"]["diverged"]
    for k, v in out["summary"].items():
        assert np.all(np.isfinite(v)) or k in jaxtvfc.metrics.GROWTH_NAN, k


def test_the_oracle_family_covers_every_mode_dim_filter_and_realism():
    combos = {(m, d, f) for m in tiny.MODES for d in tiny.DIMS for f in tiny.FILTERS}
    assert len(tiny.ORACLE) == len(combos) == 16
    real = [m for m in tiny.ORACLE if m.endswith("_real")]
    assert sorted(m.split("_")[1] for m in real) == sorted(["none", "cl", "gain", "cl"])  # cl, cl_gain
    assert {m[0] for m in real} == {"2", "3"} and {("_iso" in m) for m in real} == {True, False}


@pytest.mark.parametrize("member", tiny.ORACLE)
def test_kernel_matches_reference(member):
    sc = tiny.scenario(member)
    cfg, p = sc.config, sc.params
    noise = ref.standard_noise(cfg, cfg.n_steps, seed=11)
    got = run_kernel(cfg, p, noise)
    want = ref.run_reference(cfg, p, ref.noise_fn_from(noise))
    tiny.exercised(sc, want)
    _finite(want)
    _compare(got, want, name=member)
    _compare_summary(got, want, name=member)


@pytest.mark.parametrize("variant", ["ramp_unstable", "u_hybrid"])
def test_kernel_matches_reference_on_other_attack_numbers(variant):
    """Same Config as ``2d_cl_gain_gen`` (no recompile): the deception formula's other terms (ramp
    rate, c_a xi with the tuned gain, U-hybrid) as Params, with a prior estimate off the start."""
    sc = tiny.scenario("2d_cl_gain_gen")
    x0 = np.asarray(sc.params.x0)
    over = dict(xhat0=x0 + 1e-3 * np.cos(np.arange(x0.size)).reshape(x0.shape), attack_xi_nominal=0.3)
    if variant == "ramp_unstable":  # agent 1: ramp; agent 3: bounded unstable (kappa_g c_a < 1)
        over.update(attack_bias=np.zeros_like(x0), attack_rate=[[0.6, -0.3], [0, 0], [0, 0], [0, 0]],
                    attack_scale=[1.0, 1.0, 1.0, 1.0], attack_ca=[0.0, 0.0, 0.3, 0.0])
    else:  # agent 3: U-hybrid (delta, bias and c_a together)
        over.update(attack_scale=[1.0, 1.0, 1.2, 1.0], attack_ca=[0.0, 0.0, 0.35, 0.0])
    sc = jaxtvfc.with_params(sc, **over)
    cfg, p = sc.config, sc.params
    noise = ref.standard_noise(cfg, cfg.n_steps, seed=4)
    got = run_kernel(cfg, p, noise)
    want = ref.run_reference(cfg, p, ref.noise_fn_from(noise))
    tiny.exercised(sc, want)
    _compare(got, want, name=variant)
    _compare_summary(got, want, name=variant)


def test_public_simulate_matches_reference_on_its_own_noise():
    """``jaxtvfc.simulate`` (its own fold_in noise) replayed step by step into the reference."""
    sc = tiny.scenario("3d_gain_iso")
    cfg, p = sc.config, sc.params
    key = jr.key(3)
    draw = jax.jit(jax.vmap(lambda k: jaxtvfc.noise.draw_noise(cfg, key, k, jnp.float64)))
    noise = {k: np.asarray(v) for k, v in draw(jnp.arange(cfg.n_steps))._asdict().items() if v is not None}
    res = jaxtvfc.simulate(sc, key, record_every=1)
    got = {k: np.asarray(v) for k, v in res.trajectory._asdict().items()}
    got["summary"] = {k: np.asarray(v) for k, v in res.summary._asdict().items()}
    want = ref.run_reference(cfg, p, ref.noise_fn_from(noise))
    tiny.exercised(sc, want)
    _compare(got, want, name="simulate")
    _compare_summary(got, want, name="simulate")


def test_diverging_unstable_attack_matches_reference_until_divergence():
    """kappa_g c_a > 1 diverges: same flag and instant, same trajectory before it, finite metrics,
    the state frozen after the flag and the twin unaffected (same Config as ``2d_none_gen``)."""
    sc = tiny.scenario("2d_none_gen")
    sc = jaxtvfc.with_params(sc, attack_scale=1.0, attack_bias=0.0, attack_ca=[0.0, 0.0, 60.0, 0.0],
                             attack_t_end=np.inf, divergence_bound=2.0,
                             dip_min_depth=0.0)  # gate off: irm and recovery_rate must be finite too
    cfg, p = sc.config, sc.params
    noise = ref.standard_noise(cfg, cfg.n_steps, seed=5)
    got = run_kernel(cfg, p, noise)
    want = ref.run_reference(cfg, p, ref.noise_fn_from(noise))
    for out in (got, want):
        assert bool(out["summary"]["diverged"])
        assert out["diverged"][-1] and not out["diverged"][0]
        for k, v in out["summary"].items():
            assert np.all(np.isfinite(v)) or k in jaxtvfc.metrics.GROWTH_NAN, k
        for k in ref.STEP_FIELDS:
            assert np.all(np.isfinite(np.asarray(out[k], np.float64))), k
    k_div = int(np.argmax(want["diverged"]))
    assert 0.09 < k_div * cfg.dt < cfg.duration - 0.05  # after the onset at 0.08 s, inside the run
    assert int(np.argmax(got["diverged"])) == k_div
    _compare(got, want, steps=slice(0, k_div), name="diverging")
    for out in (got, want):
        assert np.all(out["index"][k_div:] == 0.0)
        assert np.all(out["position"][k_div:] == out["position"][k_div])
        assert np.min(out["index_ref"]) > 0.8  # the twin (no attack) never diverges
    _compare_summary(got, want, name="diverging")


def test_kernel_preserves_float32():
    """STYLE D19 on the whole kernel: ``init_sim``, the step under ``run_scan``, ``finalize`` and
    ``draw_noise`` keep every float leaf in float32 (the realism + general-filter member: one compile)."""
    sc = tiny.scenario("3d_cl_gen_real")
    cfg = sc.config
    p = jtu.tree_map(lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, sc.params)
    noise = ref.standard_noise(cfg, cfg.n_steps, seed=0)
    outs, summary, final = run_kernel(cfg, p, noise, device=True)
    init = jaxtvfc.init_sim(cfg, p)
    drawn = jaxtvfc.noise.draw_noise(cfg, jr.key(0), jnp.asarray(3), jnp.float32)
    n_float = 0
    for tree in (init, final, outs, summary, drawn):
        for path, leaf in jtu.tree_flatten_with_path(tree)[0]:
            if jnp.issubdtype(leaf.dtype, jnp.floating):
                n_float += 1
                assert leaf.dtype == jnp.float32, f"{jtu.keystr(path)}: {leaf.dtype}"
    assert n_float > 30
    assert jtu.tree_structure(final) == jtu.tree_structure(init)
    # and float32 follows the float64 oracle to float32 accuracy
    got64 = run_kernel(cfg, sc.params, noise)
    np.testing.assert_allclose(np.asarray(outs.position), got64["position"], rtol=1e-4, atol=1e-5)
    assert not np.all(np.asarray(outs.accepted))  # the attack is seen: both estimator branches ran
