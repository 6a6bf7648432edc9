"""The metric groups (``jaxtvfc.metrics.GROUPS``): a run computes only the groups it is asked for,
and every field it computes is the all-groups run's, bit for bit.

* The table: every :class:`~jaxtvfc.metrics.Summary` field in exactly one group, the selection's
  closure and its refusals, :func:`~jaxtvfc.metrics.groups_for` of the paper's three metrics, of a
  study's default list and of host-side columns.
* Bit identity on the engine matrix's cases (``tests/test_engine_matrix.py``: 3 agents, 8 steps,
  one variant per attack kind), both engines: the paper's selection ``(core, restoration)`` and its
  complement (every other group) each give the all-groups run's bytes in every field they compute,
  and :data:`~jaxtvfc.metrics.BLANK` (NaN / False, same shape and dtype) in every other. The
  growth floor is lowered and the significance gate opened so that the growth fit and the IRM
  hold numbers, not NaN (no vacuous comparison; asserted). The same check compared against a deliberately
  mismatched claim of what was computed fails (the test can fail). Slow: every single group, every
  matrix case, both engines.
* Slow: ``simulate`` (a tiny oracle member) with the complement selection: the same bytes.
"""

from __future__ import annotations

import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import engine, metrics, stability
from jaxtvfc.sweep import spec as sweep_spec
from tests import test_engine_matrix as matrix
from tests import tiny

PAPER = metrics.groups_for(("restoration", "time_to_recover", "min_index"))  # the paper's three: R_s, t_r - t_a, min I
REST = metrics.selection(g for g in metrics.ALL_GROUPS if g != "restoration")


def test_every_summary_field_is_in_exactly_one_group():
    owners = {}
    for g in metrics.GROUPS.values():
        for f in g.fields:
            owners.setdefault(f, []).append(g.name)
    assert {f: o for f, o in owners.items() if len(o) != 1} == {}
    assert set(owners) == set(metrics.Summary._fields)
    assert metrics.computed_fields(None) == metrics.Summary._fields
    assert set(metrics.computed_fields(PAPER)) | set(metrics.computed_fields(REST)) == set(metrics.Summary._fields)


def test_selection_and_groups_for():
    assert metrics.selection(None) == metrics.ALL_GROUPS == tuple(sorted(metrics.GROUPS))
    assert metrics.selection(["family"]) == ("core", "family")  # closed over what it needs, sorted
    assert metrics.selection(("window", "window", "detection")) == ("core", "detection", "window")
    assert PAPER == ("core", "restoration")
    assert metrics.groups_for(sweep_spec.DEFAULT_METRICS) == ("core", "detection", "restoration", "window")
    assert metrics.groups_for(["growth_exact", "irm"], stability.SWEEP_COLUMNS) == ("core", "family")
    assert metrics.groups_for(sweep_spec.METRICS, stability.SWEEP_COLUMNS) == metrics.ALL_GROUPS
    with pytest.raises(metrics.MetricGroupError, match=r"unknown group 'familly' \(did you mean 'family'\?\).*one of core"):
        metrics.selection(["familly"])
    with pytest.raises(metrics.MetricGroupError, match="got the string 'family'"):
        metrics.selection("family")
    with pytest.raises(metrics.MetricGroupError, match=r"unknown metric 'irn' \(did you mean 'irm'\?\)"):
        metrics.groups_for(["irn"])
    with pytest.raises(metrics.MetricGroupError, match="unknown metric 'growth_exact'"):
        metrics.groups_for(["growth_exact"])  # a host-side column only where the caller says so


def test_a_state_without_a_selected_group_is_refused():
    sc = tiny.scenario("2d_cl_gain_iso")
    cfg, p = sc.config, sc.params
    m = metrics.init_metrics(cfg, p, PAPER)
    assert m.family is None and m.growth is None and m.restoration is not None
    with pytest.raises(metrics.MetricGroupError, match="computes group 'detection' but the state does not carry it"):
        metrics.finalize(cfg, p, m, 3)


def _open(p):
    """Numbers that make the growth fit and the IRM non-NaN on 8 steps (Params only: no recompile)."""
    return p._replace(growth_floor=jnp.full_like(p.growth_floor, 1e-6), dip_min_depth=jnp.zeros_like(p.dip_min_depth))


def _differing(got, full, fields) -> list:
    """The fields among ``fields`` whose bytes (dtype, shape, values) differ between two Summaries."""
    out = []
    for f in fields:
        a, b = np.asarray(getattr(got, f)), np.asarray(getattr(full, f))
        if a.dtype != b.dtype or a.shape != b.shape or a.tobytes() != b.tobytes():
            out.append(f)
    return out


def _check_selection(got, full, sel):
    computed = metrics.computed_fields(sel)
    assert _differing(got, full, computed) == []
    for f in metrics.Summary._fields:
        if f in computed:
            continue
        a, b = np.asarray(getattr(got, f)), np.asarray(getattr(full, f))
        assert a.shape == b.shape and a.dtype == b.dtype, f
        assert (np.all(np.isnan(a)) if metrics.BLANK[f] != metrics.BLANK[f] else not np.any(a)), f


def _not_vacuous(full):
    s = full
    assert np.all(np.asarray(s.growth_points) > 0) and np.any(np.isfinite(np.asarray(s.growth_rate)))
    assert np.all(np.isfinite(np.asarray(s.irm))) and np.any(np.asarray(s.robustness) > 0)
    assert np.any(np.asarray(s.detected)) and np.any(np.asarray(s.restoration_window) > 0)


@pytest.mark.parametrize("kind", engine.ENGINES)
def test_selected_groups_are_bit_identical_to_every_group(kind):
    case = matrix.CASES[0]  # kl, 2-D, common noise: the cheapest compile of the matrix
    cfg, p = matrix._case(*case)
    p = _open(p)
    run = lambda sel: engine.run(cfg, p, jr.key(3), noise=case[4], engine=kind, metric_groups=sel).summary  # noqa: E731
    full = run(None)
    _not_vacuous(full)
    got = {sel: run(sel) for sel in (PAPER, REST)}
    for sel, s in got.items():
        _check_selection(s, full, sel)
    # The same check against a wrong claim of what was computed fails: the paper's run does not hold
    # the family, the growth fit or the detection numbers of the full run.
    wrong = _differing(got[PAPER], full, metrics.computed_fields(REST))
    assert {"irm", "growth_rate", "growth_points", "detection_delay", "modified_restoration"} <= set(wrong)
    with pytest.raises(AssertionError):
        _check_selection(got[PAPER], full, REST)


def test_which_selections_freeze_a_diverged_run():
    """A summary kernel freezes a diverged closed loop only where a selected group reads its state
    after the divergence (``Group.reads_state``); a group one registers keeps the freeze."""
    assert not metrics.needs_freeze(PAPER) and not metrics.needs_freeze(["family", "window"])
    assert metrics.needs_freeze(None) and metrics.needs_freeze(["detection"]) and metrics.needs_freeze(["growth"])
    assert {n for n, g in metrics.GROUPS.items() if g.reads_state} == {"detection", "growth"}
    g = metrics.GROUPS["core"]
    assert metrics.Group(g.name, g.fields, g.needs, g.init, g.step, g.finalize, g.doc).reads_state


@pytest.mark.parametrize("kind", [k if k == "soa" else pytest.param(k, marks=pytest.mark.slow) for k in engine.ENGINES])
def test_an_unfrozen_diverged_run_gives_the_frozen_runs_bits(kind):
    """Runs that diverge mid-run, after the attack onset (an initial velocity error of 10 m/s
    against a bound of 0.4 m): the paper's selection, whose kernel lets a diverged closed loop run
    on, gives the bytes of the every-group run, whose kernel freezes it (``metrics.needs_freeze``),
    in every field it computes."""
    case = matrix.CASES[0]
    cfg, p = matrix._case(*case)
    p = _open(p)._replace(v0=p.v0 + 10.0, divergence_bound=jnp.full_like(p.divergence_bound, 0.4))
    run = lambda sel: engine.run(cfg, p, jr.key(3), noise=case[4], engine=kind, metric_groups=sel).summary  # noqa: E731
    full, got = run(None), run(PAPER)
    t_div = np.asarray(full.diverged_time)
    assert np.all(np.asarray(full.diverged)) and np.all(t_div > np.asarray(full.attack_onset)), t_div
    assert np.all(t_div < DT_END), t_div  # diverged before the last step: the unfrozen loop ran on
    _check_selection(got, full, PAPER)


DT_END = matrix.DT * (matrix.STEPS - 1)


@pytest.mark.slow  # (two closed-loop compiles; the vmap engine above runs the same step functions)
def test_simulate_with_a_selection_is_bit_identical():
    sc = tiny.scenario("3d_cl_gain_iso_real")
    p = _open(sc.params)
    full = jaxtvfc.simulate(sc, seed=1, params=p, record_every=0).summary
    got = jaxtvfc.simulate(sc, seed=1, params=p, record_every=0, metric_groups=REST).summary
    assert np.asarray(full.growth_points) > 0
    _check_selection(got, full, REST)
    with pytest.raises(metrics.MetricGroupError, match="unknown group 'bogus'"):
        jaxtvfc.simulate(sc, seed=1, metric_groups=["bogus"])
    with pytest.raises(metrics.MetricGroupError, match="unknown group 'bogus'"):
        engine.run(sc.config, engine.broadcast_params(sc.params, 2), jr.key(0), metric_groups=["bogus"])


@pytest.fixture
def no_cache_writes():
    """No persistent-cache writes while the test compiles: its kernels (one per single group) are
    never loaded by another process, and serializing many large executables in one long-lived
    xdist worker crashed it twice in CI (SIGSEGV inside ``executable.serialize()``, jaxlib 0.10.1).
    Reads stay on."""
    import jax

    before = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1e9)
    yield
    jax.config.update("jax_persistent_cache_min_compile_time_secs", before)


@pytest.mark.slow
@pytest.mark.parametrize("case", matrix.CASES, ids=lambda c: "-".join(str(x) for x in c[:5]))
def test_every_single_group_on_every_matrix_case(case, no_cache_writes):
    """Each single group against the same engine's all-groups run. The engine alternates with the
    group and the case (soa / vmap), so each engine meets every group over the cases and each case
    meets every group: 8 compiles per case instead of 14 (swarm: the default test above)."""
    cfg, p = matrix._case(*case)
    p = _open(p)
    shift = matrix.CASES.index(case)
    kinds = ("soa", "vmap")
    runs = {kind: (lambda sel, kind=kind: engine.run(cfg, p, jr.key(3), noise=case[4], engine=kind,
                                                     metric_groups=sel).summary) for kind in kinds}
    full = {kind: runs[kind](None) for kind in kinds}
    for i, name in enumerate(metrics.ALL_GROUPS):
        kind = kinds[(i + shift) % 2]
        sel = metrics.selection([name])
        _check_selection(runs[kind](sel), full[kind], sel)
