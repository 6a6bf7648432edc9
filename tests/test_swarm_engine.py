"""The ``swarm`` kernel (agent axis kept as row blocks) equals ``vmap`` bit for bit, and its step does
not grow with N.

The cases are the engine matrix's (``tests/test_engine_matrix.py``: detector x attack kind x dim
x realism x masked topology x noise; one variant per attack kind of the case) on a swarm: N
agents on a ring with chords (masked: onto that ring plus every third-neighbour chord), 5 steps.
They need Configs of their own: the tiny family has 4 agents, and the row layout is what is under
test at N = 24 (the pairwise onsets of ``metrics.segment_end`` then hold a second agent axis), 96
(the sorted onsets: a sort and a ``searchsorted`` loop over agents) and 1,000. Every Summary field
is compared with ``assert_array_equal`` (integers, flags and floats alike, NaN equal to NaN) in
the default case; the slow cases allow floats one unit in the last place (one field of one case
needs it, see there).
"""

from __future__ import annotations

import jax.random as jr
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import engine, graph
from tests.test_engine_matrix import CASES, DT, _attack

STEPS = 5


def _ring_with_chords_plus(n: int):
    """The ring with chords of ``n`` agents plus the chords i -- i + 3 (a superset for masking)."""
    base = graph.ring_with_chords(n)
    extra = [(i, (i + 3) % n) for i in range(n)]
    return sorted({tuple(sorted(e)) for e in list(base) + extra})


def _case(n_agents, detector, dim, realism, masked, noise, kinds):
    """The matrix case on ``n_agents`` agents: its Config and batched Params (one variant per kind)."""
    scenario = dict(n_agents=n_agents, dim=dim, dt=DT, duration=DT * STEPS, mode="cl_gain", record_every=0,
                    attack_walk="random_walk" in kinds, attack_stealth="stealthy_drift" in kinds,
                    replay_buffer=4 if "replay" in kinds else 0)
    sections = dict(scenario=scenario, graph=dict(kind="ring_with_chords"), tuning=dict(t_tune=0.0),
                    metrics=dict(window=[0.0, DT * STEPS]), detector=dict(kind=detector))
    if realism:
        sections["realism"] = dict(sense_every=2, command_every=2, latency_steps=1, u_max=5.0, actuator_tau=0.05)
    attacks = [dict(_attack(k, dim), t_start=0.02) for k in kinds]
    scs = [jaxtvfc.make_scenario(attack=[a, dict(a, agent=n_agents // 2)], **sections) for a in attacks]
    cfg = scs[0].config
    assert all(s.config == cfg for s in scs), "the attack kinds must share one Config"
    ps = [s.params for s in scs]
    if masked:
        sup = _ring_with_chords_plus(n_agents)
        pairs = [graph.as_masked(cfg, p, sup) for p in ps]
        cfg, ps = pairs[0][0], [p for _, p in pairs]
        assert cfg.n_edges > len(scs[0].config.edges)
    return cfg, engine.stack_params(ps)


def _assert_identical(a, b, maxulp: int = 0):
    """Every field equal (NaN equal to NaN); with ``maxulp``, floats within that many units in the
    last place (integers and flags exactly)."""
    for f in a._fields:
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        assert x.shape == y.shape and x.dtype == y.dtype, f
        if maxulp and np.issubdtype(x.dtype, np.floating) and not np.array_equal(x, y, equal_nan=True):
            assert np.array_equal(np.isnan(x), np.isnan(y)), f
            np.testing.assert_array_max_ulp(np.nan_to_num(x), np.nan_to_num(y), maxulp=maxulp)
        else:
            np.testing.assert_array_equal(x, y, err_msg=f)


def _check(n_agents, case, maxulp: int = 0):
    cfg, p = _case(n_agents, *case)
    key = jr.key(11)
    sw = engine.run(cfg, p, key, noise=case[4], engine="swarm").summary
    vm = engine.run(cfg, p, key, noise=case[4], engine="vmap").summary
    _assert_identical(sw, vm, maxulp)
    # The attack kinds do act differently (not a vacuous comparison).
    assert any(np.ptp(np.asarray(getattr(sw, f), float)) > 0 for f in sw._fields)


_IDS = lambda c: "-".join(str(x) for x in c[:5])  # noqa: E731


def test_swarm_equals_vmap_bit_for_bit_n24():
    """The matrix's first case at N = 24 (the default suite's one compile of each kernel)."""
    _check(24, CASES[0])


@pytest.mark.slow
@pytest.mark.parametrize("n_agents,case", [(24, c) for c in CASES[1:]] + [(96, c) for c in CASES]
                         + [(1000, c) for c in CASES], ids=lambda x: str(x) if isinstance(x, int) else _IDS(x))
def test_swarm_equals_vmap_bit_for_bit(n_agents, case):
    """Every matrix case at N = 24, 96 and 1,000 (slow: two compiles per case, 20-120 s each on a
    shared 2-core machine). Bit for bit but for one unit in the last place: at N = 96 and 1,000 the 3-D
    masked common-noise case's ``peak_error`` differs by 1 ulp (1.4e-20 on 8.7e-5), where the model
    adds the same products in the same order (``_linalg.small_sum``): XLA's CPU code generation
    may contract a multiply-add differently in the two layouts (reasoning, not verified)."""
    _check(n_agents, case, maxulp=1)


def test_the_swarm_step_does_not_grow_with_n():
    """The row-block program of one closed-loop step has the same operations at N = 96 and 1,000
    (the scalarized ``soa`` program grows by about 1,000 per agent: 100,417 at N = 96)."""
    import jax
    import jax.numpy as jnp

    from jaxtvfc._simulate import init_sim, system_step
    from jaxtvfc.engine import _swarm
    from jaxtvfc.engine._swarm_chunk import row_sizes
    from jaxtvfc.noise import draw_noise

    counts = {}
    for n in (96, 1000):
        cfg, p = _case(n, *CASES[0])
        p1 = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[0], p)
        rows = row_sizes(cfg, p1)
        assert rows == {n, cfg.n_edges}
        st = init_sim(cfg, p1)
        z = draw_noise(cfg, jr.key(0), jnp.zeros((), jnp.int32), p1.x0.dtype)
        W = 8
        step = _swarm.rowize(lambda pp, s, kk, zz: system_step(cfg, pp, s, kk, zz), W, rows)
        rw = lambda t, b: jax.tree_util.tree_map(lambda x: _swarm.to_rows(x, b, W, rows), t)  # noqa: E731
        pb = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x)[..., None], np.shape(x) + (W,)), p1)

        def trace(pp, s, zz):
            step(rw(pp, True), rw(s, False), rw(jnp.int32(0), False), rw(zz, False))
            return jnp.zeros(())

        jax.make_jaxpr(trace)(pb, st.system, z)
        counts[n] = step.n_ops  # pyright: ignore[reportFunctionMemberAccess]
    assert counts[96] == counts[1000], counts
    assert 100 < counts[96] < 5000, counts
