"""The batch engine :func:`jaxtvfc.engine.run` (batch-last SoA, batch-level RNG, chunks).

* CRN batch == per-scenario :func:`jaxtvfc.simulate` with the same key (~1e-10);
* noise-free batch == one-by-one runs; ``independent`` per-variant keys == ``simulate`` per key;
* independent streams do not depend on chunk size or a variant's position (item 3 of issue 11);
* independent vs CRN noise across identical variants (the generators: ``test_noise.py``);
* transforms: ``jit`` invariance;
* a second chunk / call with new numbers does not recompile (STYLE F29).
"""

import jax
import jax.numpy as jnp
import jax.random as jr
import jax.tree_util as jtu
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import engine
from jaxtvfc.engine import _batched, _twin

TOL = 1e-10


def _scenario(**kw):
    sc = dict(n_agents=6, mode="cl_gain", duration=1.0, record_every=0)
    sc.update(kw.pop("scenario", {}))
    bias = [1.0, -0.5, 0.2][: int(sc.get("dim", 2))]
    return jaxtvfc.make_scenario(
        scenario=sc,
        attack=[dict(agent=1, kind="additive", t_start=0.5, bias=bias)],
        tuning=dict(t_tune=0.3),
        metrics=dict(window=[0.2, 0.8]),
        **kw,
    )


def _variants(sc, B):
    """B scenarios of one Config differing in attack, gains and trajectory numbers."""
    p = sc.params
    return [
        jaxtvfc.with_params(
            sc,
            attack_bias=np.asarray(p.attack_bias) * (1.0 + 0.7 * i),
            kappa_f=2.0 + 0.25 * i,
            traj_omega=float(p.traj_omega) * (1.0 + 0.05 * i),
        )
        for i in range(B)
    ]


def _assert_summary_close(a, b, atol=TOL):
    for name in a._fields:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        if x.dtype == bool:
            np.testing.assert_array_equal(x, y, err_msg=name)
        else:
            np.testing.assert_allclose(x, y, rtol=0, atol=atol, err_msg=name)


@pytest.mark.slow  # 14 s in the measured default run: out of the few-minute suite
def test_crn_batch_equals_simulate_same_key():
    sc = _scenario()
    scs = _variants(sc, 4)
    key = jr.key(7)
    res = engine.run(sc.config, engine.stack_params([s.params for s in scs]), key, noise="common", chunks=2).summary
    for i, s in enumerate(scs):
        ref = jax.device_get(jaxtvfc.simulate(s, key, record_every=0).summary)
        _assert_summary_close(jtu.tree_map(lambda x: x[i], res), ref)


@pytest.mark.slow  # 9 s in the measured default run: out of the few-minute suite
def test_noise_free_batch_equals_one_by_one():
    sc = _scenario(scenario=dict(noise=False))
    scs = _variants(sc, 4)
    res = engine.run(sc.config, engine.stack_params([s.params for s in scs]), jr.key(0)).summary
    for i, s in enumerate(scs):
        ref = jax.device_get(jaxtvfc.simulate(s, jr.key(123), record_every=0).summary)
        _assert_summary_close(jtu.tree_map(lambda x: x[i], res), ref)


@pytest.mark.slow  # 33 s in the measured default run: out of the few-minute suite
def test_per_variant_keys_and_run_batch_equal_simulate():
    """``independent`` with ``(B,)`` keys reproduces ``simulate(key_b)``; so does ``run_batch``
    (summary mode), and a master key gives variant v the key ``fold_in(master, v)``."""
    sc = _scenario(scenario=dict(n_agents=4, dim=3, isotropic_filter=False, mode="cl", duration=0.5),
                   formation=dict(z_wave_amp=0.05, z_wave_omega=1.0),
                   realism=dict(sense_every=2, command_every=2, latency_steps=1, u_max=5.0,
                                actuator_tau=0.05))
    scs = _variants(sc, 3)
    keys = engine.seed_keys(3, 3)
    pb = engine.stack_params([s.params for s in scs])
    res = engine.run(sc.config, pb, keys, noise="independent").summary
    res2 = engine.run_batch(sc.config, pb, keys)
    master = jr.key(11)
    res3 = engine.run(sc.config, pb, master, noise="independent", chunks=2).summary
    for i, s in enumerate(scs):
        ref = jax.device_get(jaxtvfc.simulate(s, keys[i], record_every=0).summary)
        _assert_summary_close(jtu.tree_map(lambda x: x[i], res), ref)
        _assert_summary_close(jtu.tree_map(lambda x: x[i], res2.summary), ref)
        ref3 = jax.device_get(jaxtvfc.simulate(s, jr.fold_in(master, i), record_every=0).summary)
        _assert_summary_close(jtu.tree_map(lambda x: x[i], res3), ref3)


VARY = ["kappa_f", "traj_omega", "attack_bias"]  # what _variants changes


@pytest.mark.slow  # 6 s in the measured default run: out of the few-minute suite
def test_independent_vs_crn_across_identical_variants():
    """Identical variants: CRN gives identical results, independent noise does not."""
    sc = _scenario()
    pb = engine.broadcast_params(sc.params, 4)
    crn = engine.run(sc.config, pb, jr.key(1), vary=VARY, noise="common", chunks=2).summary
    ind = engine.run(sc.config, pb, jr.key(1), vary=VARY, noise="independent", chunks=2).summary
    assert np.all(crn.restoration_window == crn.restoration_window[0])
    assert len(set(np.round(ind.restoration_window, 14))) == 4  # also across chunks


@pytest.mark.slow  # 42 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("mode", ["independent", "hash"])
def test_independent_streams_do_not_depend_on_chunk_size_or_position(mode):
    """Variant v's noise is a function of (master key, v, step): the same summaries for chunk
    sizes 1, 3, 7 and B (padding included), and a variant moved to another position with its
    key keeps its numbers."""
    sc = _scenario(scenario=dict(duration=0.3))
    B = 8
    pb = engine.stack_params([s.params for s in _variants(sc, B)])
    key = jr.key(4)
    sizes = (1, 3, 7) if mode == "independent" else (3,)  # hash: the same key path, one check
    runs = {c: engine.run(sc.config, pb, key, vary=VARY, noise=mode, chunks=c).summary
            for c in sizes + (B,)}
    for c in sizes:
        for name in runs[B]._fields:
            np.testing.assert_array_equal(getattr(runs[c], name), getattr(runs[B], name), err_msg=f"{c} {name}")
    assert len(set(np.round(runs[B].restoration_window, 14))) == B
    if mode != "independent":
        return
    # The same variant at another position: reversed order, per-variant keys travel with it.
    keys = jax.vmap(jr.fold_in, in_axes=(None, 0))(key, jnp.arange(B, dtype=jnp.uint32))
    rev_p = jtu.tree_map(lambda x: x[::-1], pb)
    rev = engine.run(sc.config, rev_p, keys[::-1], vary=VARY, noise=mode, chunks=3).summary
    for name in rev._fields:
        np.testing.assert_array_equal(getattr(rev, name)[::-1], getattr(runs[B], name), err_msg=name)


@pytest.mark.slow  # 6 s in the measured default run: out of the few-minute suite
def test_shared_leaves_equal_batched_leaves():
    """Passing a leaf shared (unbatched) or batched gives the same numbers."""
    sc = _scenario()
    pb = engine.stack_params([s.params for s in _variants(sc, 4)])
    a = engine.run(sc.config, pb, jr.key(2), noise="common", chunks=2).summary
    b = engine.run(sc.config, pb, jr.key(2), vary=list(jaxtvfc.Params._fields), noise="common", chunks=2).summary
    _assert_summary_close(a, b, atol=1e-12)


@pytest.mark.slow  # 19 s in the measured default run: out of the few-minute suite
def test_attack_only_sweep_shares_one_twin():
    """CRN + only attack numbers swept: the twin is one computation for the chunk, same numbers."""
    sc = _scenario(scenario=dict(mode="none"))  # the attack reaches the controller
    p = sc.params
    scs = [
        jaxtvfc.with_params(sc, attack_bias=np.asarray(p.attack_bias) * (1.0 + 0.7 * i),
                            attack_scale=1.0 + 0.1 * i)
        for i in range(4)
    ]
    pb = engine.stack_params([s.params for s in scs])
    vflags = _batched.batched_mask(_batched.varying_fields(pb))
    assert _twin.twin_groups(pb, vflags, per_variant_noise=False)[0] == 1
    assert _twin.twin_groups(pb, vflags, per_variant_noise=True)[0] == 4
    key = jr.key(3)
    shared = engine.run(sc.config, pb, key, noise="common", chunks=2).summary
    per_variant = engine.run(sc.config, pb, key, vary=list(jaxtvfc.Params._fields), noise="common", chunks=2).summary
    _assert_summary_close(shared, per_variant, atol=1e-12)
    for i, s in enumerate(scs):
        ref = jax.device_get(jaxtvfc.simulate(s, key, record_every=0).summary)
        _assert_summary_close(jtu.tree_map(lambda x: x[i], shared), ref)
    assert np.ptp(np.asarray(shared.restoration_window)) > 0  # the attacked systems do differ


def take2(pb):
    return engine.take(pb, 0, 2)


def test_second_chunk_and_call_do_not_recompile():
    sc = _scenario()
    pb = engine.stack_params([s.params for s in _variants(sc, 5)])
    def go(p, key):
        return engine.run(sc.config, p, key, noise="independent", chunks=2, vary=VARY).summary

    go(take2(pb), jr.key(9))  # compile (or reuse) once
    before = engine.cache_size()
    r1 = go(pb, jr.key(0))  # 3 chunks (last one padded)
    assert engine.cache_size() == before
    pb2 = pb._replace(attack_bias=pb.attack_bias * 3.0, kappa_f=pb.kappa_f + 1.0)
    r2 = go(pb2, jr.key(5))
    assert engine.cache_size() == before
    assert r1.restoration.shape == r2.restoration.shape == (5,)
    assert not np.allclose(r1.restoration_window, r2.restoration_window)


def test_callable_params_chunks_built_on_demand():
    sc = _scenario()
    scs = _variants(sc, 4)
    pb = engine.stack_params([s.params for s in scs])
    full = engine.run(sc.config, pb, jr.key(4), noise="common", chunks=2).summary
    lazy = engine.run(sc.config, lambda a, b: engine.take(pb, a, b), jr.key(4), batch=4, noise="common", chunks=2).summary
    _assert_summary_close(full, lazy, atol=1e-12)
    with pytest.raises(ValueError):
        engine.run(sc.config, lambda a, b: engine.take(pb, a, b), jr.key(0), noise="common").summary
