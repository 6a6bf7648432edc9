"""Thousands of agents: the step holds no O(N^2) value; the swarm paths on small inputs.

The graph tables are O(N k) (tests/test_graph.py, tests/test_scenario.py); these tests look at what
the traced step and the sweep planner do with them at large N (jaxprs and host tables only: nothing
here compiles the closed loop), and check the vectorized swarm forms (``metrics.segment_end`` by a
sort, the perimeter points) against the plain forms they replaced. The memory model against the
measured peak (N = 1,000-10,000) is a ``jaxtvfc bench`` target, not a test.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxtvfc import io as _io
from jaxtvfc import metrics
from jaxtvfc._simulate import simulate_one
from jaxtvfc.scenario import build_scenario, read_toml


def _swarm(n_agents: int, kind: str = "ring_with_chords"):
    spec, _ = read_toml(_io.sweeps_dir() / "studies" / "base_sim.toml")
    spec["scenario"].update(n_agents=n_agents, duration=0.05)
    spec["graph"] = {"kind": kind, **({"k": 4} if kind == "knn" else {})}
    spec["metrics"]["window"] = [0.01, 0.04]
    spec["attack"][0]["t_start"] = 0.02
    return build_scenario(spec)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_segment_end_by_sort_is_the_pairwise_minimum(dtype):
    """The two forms of ``metrics.segment_end`` give the same numbers: random onsets, tied onsets,
    agents not attacked, onsets at the float's overflow (``inf``), a single agent."""
    rng = np.random.default_rng(7)
    big = jnp.asarray(np.finfo(dtype).max, dtype)
    pairs_fn, sorted_fn = jax.jit(metrics._segment_end_pairs), jax.jit(metrics._segment_end_sorted)
    for trial in range(60):
        n = (1, 5, 64, 199)[trial % 4]  # one compile per size
        if trial % 3 == 0:
            ts = rng.uniform(0.0, 60.0, n)
        else:
            ts = rng.choice(np.array([-3.0, 0.0, 5.0, 15.0, 15.0, 30.0, 1e300]), n)
        with np.errstate(over="ignore"):
            t = jnp.asarray(ts.astype(dtype))
        on = jnp.asarray(rng.random(n) < rng.random())
        pairs, srt = np.asarray(pairs_fn(t, on, big)), np.asarray(sorted_fn(t, on, big))
        assert pairs.dtype == srt.dtype == np.dtype(dtype)
        np.testing.assert_array_equal(pairs, srt, err_msg=f"trial {trial}, N = {n}")


@pytest.mark.parametrize("kind", ["ring_with_chords", "knn"])
def test_the_step_holds_no_agent_by_agent_value(kind):
    """No value of the closed loop's jaxpr (sub-jaxprs included) has N^2 or more elements at
    N = 300: every per-step cost and temporary is O(N k) (an (N, N) temporary is 800 MB at
    N = 10,000)."""
    n_agents = 300
    sc = _swarm(n_agents, kind)
    closed = jax.make_jaxpr(lambda p, k: simulate_one(sc.config, p, k, 1))(sc.params, jr.key(0))
    worst: list = []

    def walk(jx):
        for eqn in jx.eqns:
            for v in eqn.outvars:
                size = int(np.prod(getattr(v.aval, "shape", ()), dtype=np.int64))
                if size >= n_agents ** 2:
                    worst.append((str(eqn.primitive), v.aval.shape, str(eqn.source_info.traceback)[-200:]))
            for value in eqn.params.values():
                for sub in value if isinstance(value, (tuple, list)) else (value,):
                    inner = getattr(sub, "jaxpr", sub)
                    if hasattr(inner, "eqns"):
                        walk(inner)

    walk(closed.jaxpr)
    assert not worst, worst[:3]


def test_planning_a_swarm_sweep_never_builds_the_complete_graph(monkeypatch):
    """The sweep plan groups Configs that differ only in their edges by every other field: at
    N = 10,000 a copy on the complete graph had 5e7 edges (318 s and 10.4 GB for 64 variants)."""
    from jaxtvfc import graph
    from jaxtvfc.analysis import bench

    def refuse(n_agents):
        raise AssertionError(f"graph.complete({n_agents}) called while planning")

    monkeypatch.setattr(graph, "complete", refuse)
    _, pl = bench.workload_plan(modes=(bench.HEADLINE_MODE,), n_agents=500)
    assert pl.n_variants == 64 and {g.config.n_agents for g in pl.groups} == {500}


def _perimeter_points_loop(vertices, n_points):  # the per-point loop the vectorized form replaced
    v = np.asarray(vertices, dtype=float)
    seg = np.roll(v, -1, axis=0) - v
    lengths = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    out = []
    for s in np.arange(n_points) * cum[-1] / n_points:
        k = min(int(np.searchsorted(cum, s, side="right") - 1), len(v) - 1)
        out.append(v[k] + seg[k] * (s - cum[k]) / lengths[k])
    return np.array(out)


@pytest.mark.parametrize("n_points", [1, 2, 3, 5, 6, 7, 64, 1001])
def test_perimeter_points_are_the_per_point_loop_bit_for_bit(n_points):
    from jaxtvfc import trajectories

    rng = np.random.default_rng(n_points)
    for vertices in (np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]),
                     np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 1.0], [1.0, 3.0, -1.0]]),
                     rng.normal(size=(7, 2))):
        np.testing.assert_array_equal(trajectories._perimeter_points(vertices, n_points),
                                      _perimeter_points_loop(vertices, n_points).reshape(n_points, -1))
