"""The two kernels of :func:`jaxtvfc.engine.run` agree: ``soa`` == ``vmap`` over a covering design.

Factors: detector (kl / nis / nis_window / cusum) x attack kind (additive, hybrid, unstable, ramp,
random_walk, replay, stealthy_drift) x dim (2 / 3) x realism (off / on) x topology (static /
masked onto the complete graph) x noise (common / independent). Each case is one Config whose
batch holds one variant per attack kind of the case (every attack kind of the paper is data), so
four cases cover every detector and attack kind at least once and every value of the two-valued
factors twice (asserted below; four cases, not eight: each case compiles both kernels, ~5 s). Every Summary
field is compared: floats to rounding (the scalarized program reassociates reductions), integers
and flags exactly. Cases are small (3 agents, 8 steps) so that each compile is short.
"""

from __future__ import annotations

import collections

import jax.random as jr
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import engine, graph

DETECTORS = ("kl", "nis", "nis_window", "cusum")
ATTACKS = ("additive", "hybrid", "unstable", "ramp", "random_walk", "replay", "stealthy_drift")

# (detector, dim, realism, masked, noise, attack kinds): every detector once, every attack kind at
# least once, each two-valued factor both ways twice, and dim x realism in all four combinations.
CASES = (
    ("kl", 2, False, False, "common", ("additive", "hybrid", "replay")),
    ("nis", 3, True, True, "independent", ("unstable", "ramp", "stealthy_drift")),
    ("nis_window", 2, True, False, "independent", ("random_walk", "additive", "replay")),
    ("cusum", 3, False, True, "common", ("hybrid", "stealthy_drift", "random_walk")),
)

DT, STEPS = 0.01, 8


def _attack(kind: str, dim: int) -> dict:
    numbers = {
        "additive": dict(bias=[-2.0] * dim),
        "hybrid": dict(delta=2.0, bias=[-1.0] * dim),
        "unstable": dict(c_a=5.0),
        "ramp": dict(rate=[1.0] * dim),
        "random_walk": dict(walk=1.0),
        "replay": dict(delay=0.02),
        "stealthy_drift": dict(stealth=0.5),
    }[kind]
    return dict(agent=1, kind=kind, t_start=0.02, **numbers)


def _case(detector, dim, realism, masked, noise, kinds):
    """The case's Config and batched Params (one variant per attack kind)."""
    scenario = dict(n_agents=3, dim=dim, dt=DT, duration=DT * STEPS, mode="cl_gain", record_every=0,
                    attack_walk="random_walk" in kinds, attack_stealth="stealthy_drift" in kinds,
                    replay_buffer=4 if "replay" in kinds else 0)
    sections = dict(scenario=scenario, graph=dict(kind="path"), tuning=dict(t_tune=0.0),
                    metrics=dict(window=[0.0, DT * STEPS]), detector=dict(kind=detector))
    if realism:
        sections["realism"] = dict(sense_every=2, command_every=2, latency_steps=1, u_max=5.0,
                                   actuator_tau=0.05)
    scs = [jaxtvfc.make_scenario(attack=[_attack(k, dim)], **sections) for k in kinds]
    cfg = scs[0].config
    assert all(s.config == cfg for s in scs), "the attack kinds must share one Config"
    ps = [s.params for s in scs]
    if masked:
        pairs = [graph.as_masked(cfg, p) for p in ps]
        cfg, ps = pairs[0][0], [p for _, p in pairs]
        assert len(cfg.edges) == 3  # the path's 2 edges on the complete graph's 3 slots
    return cfg, engine.stack_params(ps)


def test_the_design_covers_every_value():
    counts = collections.Counter()
    pairs = set()
    for det, dim, realism, masked, noise, kinds in CASES:
        counts.update([("detector", det), ("dim", dim), ("realism", realism), ("masked", masked),
                       ("noise", noise)] + [("attack", k) for k in kinds])
        pairs.add((dim, realism))
    once = [("detector", d) for d in DETECTORS] + [("attack", a) for a in ATTACKS]
    twice = [("dim", 2), ("dim", 3), ("realism", False), ("realism", True), ("masked", False),
             ("masked", True), ("noise", "common"), ("noise", "independent")]
    assert {v: counts[v] for v in once if counts[v] < 1} == {}
    assert {v: counts[v] for v in twice if counts[v] < 2} == {}
    assert len(pairs) == 4  # dim x realism: every combination


# Two cases in the default suite (2-D common noise, 3-D masked common noise); the two under
# independent noise with realism (the costliest compiles) in the slow one.
@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.slow) if c[4] == "independent" else c
                                  for c in CASES], ids=lambda c: "-".join(str(x) for x in c[:5]))
def test_soa_equals_vmap(case):
    cfg, p = _case(*case)
    noise = case[4]
    key = jr.key(3)
    got = {kind: engine.run(cfg, p, key, noise=noise, engine=kind).summary for kind in engine.ENGINES}
    soa, vm = got["soa"], got["vmap"]
    for kind in ("soa", "swarm"):  # every kernel against vmap (swarm: the agent axis as row blocks)
        for f in soa._fields:
            a, b = np.asarray(getattr(got[kind], f)), np.asarray(getattr(vm, f))
            assert a.shape == b.shape and a.dtype == b.dtype, (kind, f)
            if np.issubdtype(a.dtype, np.floating):
                np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, err_msg=f"{kind}: {f}")
            else:
                np.testing.assert_array_equal(a, b, err_msg=f"{kind}: {f}")
    # The attack kinds do act differently (not a vacuous comparison).
    assert any(np.ptp(np.asarray(getattr(soa, f), float)) > 0 for f in soa._fields)


from tests.test_extend import _sections, registry  # noqa: E402,F401  (the plug-in kinds' fixture)


def _plugin_case(iso: bool):
    """Both example plug-ins (SPRT detector, oscillating spoof) on 3 agents, 8 steps; a batch of
    4 variants differing in the plug-ins' own numbers and in a built-in attack number."""
    sc = jaxtvfc.make_scenario(**_sections(
        scenario=dict(n_agents=3, dim=2, dt=DT, duration=DT * STEPS, mode="cl_gain", record_every=0,
                      isotropic_filter=iso),
        attack=[dict(agent=1, kind="oscillating", t_start=0.02, osc_amplitude=0.05, osc_period=0.04),
                dict(agent=2, kind="additive", t_start=0.03, bias=[-1.0, 0.5])]))
    p = engine.broadcast_params(sc.params, 4)
    scale = np.array([[1.0], [1.5], [0.5], [2.0]])
    return sc.config, p._replace(plugin_numbers=p.plugin_numbers * scale,
                                 attack_bias=p.attack_bias * scale[:, :, None])


def _assert_same(a, b):
    for f in a._fields:
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12, err_msg=f)
        else:
            np.testing.assert_array_equal(x, y, err_msg=f)


@pytest.mark.usefixtures("registry")
def test_soa_equals_vmap_with_plugins():
    cfg, p = _plugin_case(iso=True)
    assert not engine._choice.plugin_unhandled(cfg)  # covered: soa runs it
    got = {kind: engine.run(cfg, p, jr.key(5), engine=kind).summary for kind in engine.ENGINES}
    _assert_same(got["soa"], got["vmap"])
    _assert_same(got["swarm"], got["vmap"])
    assert np.ptp(np.asarray(got["soa"].restoration_window)) > 0  # the plug-in numbers do act


@pytest.mark.usefixtures("registry")
def test_uncovered_plugin_falls_back_to_vmap_saying_so_once():
    import warnings

    from jaxtvfc import extend

    cfg, p = _plugin_case(iso=False)  # the SPRT's general-filter path calls jnp.linalg.inv
    assert engine._choice.plugin_unhandled(cfg)
    with pytest.warns(extend.PluginFallbackWarning, match=r"examples\.plugins\.sprt:sprt.*running it with 'vmap'"):
        soa = engine.run(cfg, p, jr.key(5), engine="soa").summary
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = engine.run(cfg, p, jr.key(5), engine="soa").summary  # said once
    vm = engine.run(cfg, p, jr.key(5), engine="vmap").summary
    _assert_same(soa, vm)
    _assert_same(again, vm)


# The attack-free twin's skip before the first onset (independent noise, one twin per variant):
# the summaries with and without it are the same bit for bit on both kernels, for every attack
# kind, with the chunk's earliest onset at the start, inside the run and after the horizon (onsets
# are Params numbers: the three are runs of one compiled kernel each way).
ONSETS = {
    "start": lambda v: 0.0 if v == 0 else 0.03,  # k0 = 0: the twin from step 0 (the skip empty)
    "inside": lambda v: 0.02 + 0.01 * (v % 4),   # k0 = 2, the variants' onsets spread over 2..5
    "after": lambda v: 1.0,                      # past the horizon (0.08 s): the twin never runs
}


def _onsets(p, when: str):
    """``p`` with the onset of variant v (every agent's; the attacked one's counts) set by ``ONSETS[when]``."""
    ts = np.asarray(p.attack_t_start).copy()
    ts[:] = np.asarray([ONSETS[when](v) for v in range(ts.shape[0])])[:, None]
    assert np.all(np.asarray(p.attack_on).sum(axis=1) == 1)  # one attacked agent per variant
    return p._replace(attack_t_start=ts)


def _first_onset(cfg, p) -> int:
    """The chunk's first attacked step as the kernels find it (``_twin.first_active``)."""
    from jaxtvfc.engine import _batched

    flags = _batched.batched_mask(_batched.varying_fields(p))
    kl = _batched.kernel_layout(p, flags)
    B = _batched.batch_size(p)
    return next((k for k in range(STEPS)
                 if engine._twin.first_active(cfg, kl, flags, B, np.asarray(k, np.int32))), STEPS)


def _assert_skip_exact(cfg, p, kinds=("soa", "vmap")):
    assert engine._twin.twin_skip_exact(cfg, engine.IndependentNoise())
    assert not engine._twin.twin_skip_exact(cfg, engine.CommonNoise())  # one twin per group: no skip
    assert not engine._twin.twin_skip_exact(cfg, engine.IndependentNoise(), baked=True)  # measured 1-ulp apart
    for when, k0 in (("start", 0), ("inside", 2), ("after", STEPS)):
        assert _first_onset(cfg, _onsets(p, when)) == k0, when
    for kind in kinds:  # the kernels with a twin skip (swarm runs the twin from step 0)
        for when in ONSETS:
            pw = _onsets(p, when)
            on = engine.run(cfg, pw, jr.key(3), noise="independent", engine=engine.Engine(kind)).summary
            off = engine.run(cfg, pw, jr.key(3), noise="independent",
                             engine=engine.Engine(kind, twin_skip=False)).summary
            for f in on._fields:
                np.testing.assert_array_equal(np.asarray(getattr(on, f)), np.asarray(getattr(off, f)),
                                              err_msg=f"{kind}, onsets {when}: {f}")
            # Not vacuous: the twin's index is the reference of a number the attack moves.
            assert np.ptp(np.asarray(on.modified_restoration)) > 0 or when == "after", (kind, when)


def test_twin_skip_is_exact_for_every_attack_kind():
    """One Config holding every attack kind (realism on: latency, held readings and commands),
    the three onset placements: skip on == skip off, every Summary field, bit for bit. The
    scalarized kernel here; ``vmap`` in the slow matrix test below (both kernels, every case)."""
    _assert_skip_exact(*_case("kl", 2, True, False, "independent", ATTACKS), kinds=("soa",))


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(str(x) for x in c[:4]))
def test_twin_skip_is_exact_on_the_matrix(case):
    """The same on every case of the matrix (every detector, dim, realism and topology), under
    independent noise. One kernel per case, alternating: ``vmap`` on the first two cases (both dims,
    realism off and on, static and masked topology), ``soa`` on the last two (the same four values;
    its every-kind case is the default test above). The skip is each kernel's own code, the
    per-kind exactness the model's (shared by both), so each kernel meets every factor value while
    each case compiles 2 kernels instead of 4."""
    kind = "vmap" if CASES.index(case) < 2 else "soa"
    _assert_skip_exact(*_case(*case[:4], "independent", case[5]), kinds=(kind,))
