"""The resilience-metric family in-jit (issue 23) against resmetric's own functions.

resmetric (PyPI, 1.0.0rc31; arXiv 2501.18245) is a test-only dependency (the ``dev`` extra).
On the recorded index curve of a run with two attack windows (additive on agent 1 at 15 s,
unstable on agent 4 at 20 s), the dip of each window is located in NumPy from its definition
(``jaxtvfc.metrics``: from the step before the onset to the first step from which the segment
stays recovered), and resmetric's functions evaluate it:

* ``time_below``  == ``time_below_threshold(segment, 100 theta)[-1] * dt``;
* ``robustness``  == ``Q_t_r = min(dip)`` (the robustness term of resmetric's IRM);
* ``auc``         == ``get_dip_auc(q, [dip])``;
* ``irm``         == ``get_max_dip_integrated_resilience_metric(q, [dip])``;
* ``recovery_rate`` == ``dip_to_recovery_rate((t_d, t_ns))`` in seconds.

Both batch engines must give the same numbers.
"""

from __future__ import annotations

import jax.random as jr
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import engine
from jaxtvfc.scenario import build_scenario, read_toml

resmetric = pytest.importorskip("resmetric.metrics")

FIELDS = ("time_below", "robustness", "recovery_rate", "auc", "irm", "dip_end")


def _scenario(mode: str = "gain", duration: float = 32.0):
    spec, _ = read_toml(jaxtvfc.io.scenario_file("paper/exp_s1_add_unstable_clgain.toml"))
    spec["scenario"].update(duration=duration, mode=mode, record_every=1)
    spec["metrics"]["window"] = [15.0, duration]
    return build_scenario(spec)


@pytest.fixture(scope="module")
def run():
    sc = _scenario()
    return sc, jaxtvfc.simulate(sc, seed=1)


def _dips(sc, traj):
    """(segment, dip) index ranges per attacked agent, from the definitions in NumPy."""
    p = sc.params
    q, ref = np.asarray(traj.index), np.asarray(traj.index_ref)
    t = np.asarray(traj.time)
    eps = float(p.recover_eps)
    on = np.asarray(p.attack_on) > 0
    ts = np.asarray(p.attack_t_start)
    out = {}
    for w in np.nonzero(on)[0]:
        later = [ts[j] for j in np.nonzero(on)[0] if ts[j] > ts[w]]
        seg = np.nonzero((t >= ts[w]) & (t < (min(later) if later else np.inf)))[0]
        b = seg[0] - 1
        unrec = seg[q[seg] < ref[seg] - eps]
        e = seg[0] if unrec.size == 0 else min(unrec[-1] + 1, seg[-1])
        out[int(w)] = (seg, (int(b), int(e)))
    return out


@pytest.mark.slow  # 8 s in the measured default run: out of the few-minute suite
def test_family_equals_resmetric(run):
    sc, res = run
    s, traj = res.summary, res.trajectory
    q = np.asarray(traj.index)
    dt = sc.config.dt
    theta = float(sc.params.index_threshold)
    dips = _dips(sc, traj)
    assert sorted(dips) == [0, 3]
    declined = 0
    for w, (seg, (b, e)) in dips.items():
        assert e > b + 1  # the attack leaves a dip
        np.testing.assert_allclose(float(s.time_below[w]),
                                   resmetric.time_below_threshold(list(q[seg]), 100 * theta)[-1] * dt,
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(float(s.robustness[w]), q[b:e + 1].min(), rtol=1e-12)
        np.testing.assert_allclose(float(s.auc[w]), resmetric.get_dip_auc(list(q), [(b, e)])[(b, e)], rtol=1e-10)
        np.testing.assert_allclose(float(s.recovery_rate[w]), resmetric.dip_to_recovery_rate((b * dt, e * dt)),
                                   rtol=1e-10)
        np.testing.assert_allclose(float(s.dip_end[w]), e * dt, rtol=1e-12)
        if q[b:e + 1].min() < q[b]:
            declined += 1
            irm = resmetric.get_max_dip_integrated_resilience_metric(list(q), [(b, e)])[(b, e)]
            np.testing.assert_allclose(float(s.irm[w]), irm, rtol=1e-9)
    assert declined >= 1
    for w in set(range(sc.config.n_agents)) - set(dips):
        assert float(s.dip_end[w]) == -1.0 and float(s.auc[w]) == 0.0


@pytest.mark.slow  # 10 s in the measured default run: out of the few-minute suite
def test_family_with_no_dip_and_hand_computed_values():
    # An attack too weak to unrecover the run: the dip is [t_d, onset], two samples.
    sc = _scenario(duration=17.0)
    sc = jaxtvfc.with_params(sc, attack_bias=sc.params.attack_bias * 0.0,
                             attack_on=sc.params.attack_on.at[3].set(0.0))
    res = jaxtvfc.simulate(sc, seed=0)
    s, q = res.summary, np.asarray(res.trajectory.index)
    dt = sc.config.dt
    b = int(round(15.0 / dt)) - 1
    np.testing.assert_allclose(float(s.dip_end[0]), (b + 1) * dt, rtol=1e-12)
    np.testing.assert_allclose(float(s.recovery_rate[0]), 1.0 / dt, rtol=1e-9)
    np.testing.assert_allclose(float(s.auc[0]), 0.5 * (q[b] + q[b + 1]), rtol=1e-12)
    np.testing.assert_allclose(float(s.robustness[0]), min(q[b], q[b + 1]), rtol=1e-12)


@pytest.mark.slow  # two compiles of the closed loop (soa, vmap); tests/test_soa.py covers every field cheaply
def test_engines_compute_the_family_identically():
    sc = _scenario(duration=24.0)
    p = engine.stack_params([sc.params, jaxtvfc.with_params(sc, attack_ca=sc.params.attack_ca * 0.5).params,
                            jaxtvfc.with_params(sc, attack_t_start=sc.params.attack_t_start + 1.0).params])
    a = engine.run(sc.config, p, jr.key(2), noise="independent", engine="soa").summary
    b = engine.run(sc.config, p, jr.key(2), noise="independent", engine="vmap").summary
    for f in FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), rtol=1e-9, atol=1e-12,
                                   err_msg=f)
    assert np.all(np.asarray(a.dip_end)[:, [0, 3]] > 0)
