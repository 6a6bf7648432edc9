"""The metric arithmetic (``jaxtvfc.metrics``) on hand-made index series, against NumPy and resmetric.

The public step and finalize functions (``metrics.init_metrics``, ``metrics.metrics_step``,
``metrics.finalize``) are folded over series written here by hand (60 steps of dt = 0.01 on a tiny
member's Config: only ``dt`` and N enter), so every definition of the module docstring is checked
where it can fail: recovery against the twin's index with ``recover_eps``, the fixed window's
half-open edges, the earliest onset, detection delays and false alarms, divergence, and per
attack window the resilience family against resmetric (PyPI 1.0.0rc31; arXiv 2501.18245), a
test-only dependency (the ``dev`` extra):

* ``time_below``  == ``time_below_threshold(segment, 100 theta)[-1] * dt``;
* ``robustness``  == ``Q_t_r = min(dip)`` (the robustness term of resmetric's IRM);
* ``robustness_mdd`` == ``1 + calculate_max_drawdown(dip)[0]`` (resmetric's 1 - MDD; its MDD is signed);
* ``auc``         == ``get_dip_auc(q, [dip])``;
* ``irm``         == ``get_max_dip_integrated_resilience_metric(q, [dip])`` (where the dip declines;
  ``Q_t_d / (TAPL + 1)`` where it does not, which resmetric refuses);
* ``recovery_rate`` == ``dip_to_recovery_rate((t_d, t_ns))`` in seconds.

These comparisons run with the significance gate off (``dip_min_depth = 0``); the gate itself is
checked on its own (NaN exactly where ``Q_t_d - Q_t_r`` is below it). The export to resmetric's input
(``jaxtvfc.tables.resmetric_figure``) is checked end to end on a tiny closed-loop run: resmetric's own
front door (``resmetric.plot.create_plot_from_data``, the function behind its CLI) reads the export
and its bars equal our family on the same dips.

Each window's dip is located in NumPy from its definition (from the step before the onset to the
first step from which the segment stays recovered). That the closed loop feeds these functions
the right series is the NumPy oracle's business (``tests/test_reference.py``).
"""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

import jaxtvfc
from jaxtvfc import metrics
from tests import tiny

resmetric = pytest.importorskip("resmetric.metrics")

K = 60
DT = tiny.DT
T = np.arange(K) * DT  # the step times exactly as metrics_step forms them (k dt in float64)
EPS = 1e-3
WINDOW = (0.15, 0.45)  # both edges on steps where the index moves: a closed edge would show
THETA = 0.9
NEVER = 1e9


@functools.partial(jax.jit, static_argnums=0)
def _fold(cfg, params, index, index_ref, alarm, active, diverged, x_tilde):
    """``finalize`` of ``metrics_step`` folded over the given per-step series."""

    def body(m, xs):
        k, q, r, a, act, dv, xt = xs
        return metrics.metrics_step(cfg, params, m, k, q, r, a, act, dv, xt), None

    ks = jnp.arange(index.shape[0], dtype=jnp.int32)
    m, _ = lax.scan(body, metrics.init_metrics(cfg, params), (ks, index, index_ref, alarm, active, diverged, x_tilde))
    return metrics.finalize(cfg, params, m, index.shape[0])


def _case(name: str, onset: float = 0.12) -> dict:
    """A hand-made run: attack numbers, index and twin-index series, alarms, divergence (agent 1's
    onset at ``onset``; its dip from step 13 on)."""
    ref = 0.9995 - 0.0002 * np.cos(3.0 * T)
    q = ref - 0.0003  # within recover_eps of the twin: recovered
    on, ts, te = np.zeros(4), np.full(4, 15.0), np.full(4, NEVER)
    alarm = np.zeros((K, 4), bool)
    diverged = np.zeros(K, bool)
    if name in ("recovered", "unrecovered", "diverged"):
        on[[0, 1, 3]] = 1.0
        ts[[0, 1, 3]] = (onset, 0.20, 0.30)
        te[0] = 0.25  # agent 1's window ends inside the run (its segment ends at agent 2's onset)
        q[13:18] = ref[13:18] - np.array([0.05, 0.15, 0.30, 0.12, 0.01])
        # agent 2 is attacked from 0.2 s without effect: its dip is [t_d, onset], two samples
        q[31:42] = ref[31:42] - np.interp(np.arange(31, 42), [30, 35, 41], [0.0, 0.5, 0.002])
        q[45] = ref[45] - 0.0008  # a recovered step that the window's open end must leave out
        alarm[14:21, 0] = True  # detected two steps after agent 1's onset
        alarm[5, 1] = True  # agent 2 before its onset: a false alarm; never detected after it
        alarm[40, 2] = True  # agent 3, never attacked: a false alarm
        alarm[30, 3] = True  # agent 4 at its onset step: delay 0
        if name == "unrecovered":
            q[41:] = ref[41:] - 0.01  # agent 4's dip never recovers
        if name == "diverged":
            diverged[50:] = True
            q[50:] = 0.0  # the kernel scores a diverged run 0
            alarm[52:, 2] = True  # not counted: after the divergence
    elif name == "overlap":
        # Agent 1's dip is still unrecovered at agent 4's onset: agent 1's dip ends at its segment's
        # end, and agent 4's dip starts at its lowest point (no decline: the IRM's other branch).
        on[[0, 3]] = 1.0
        ts[[0, 3]] = (onset, 0.20)
        q[13:33] = ref[13:33] - np.interp(np.arange(13, 33), [12, 17, 32], [0.0, 0.4, 0.0005])
        alarm[17, 0] = True
    elif name == "no_attack":
        alarm[[7, 33], [1, 2]] = True
    else:
        raise KeyError(name)
    act = on[None, :] * ((T[:, None] >= ts[None, :]) & (T[:, None] < te[None, :]))
    rng = np.random.default_rng(7)
    x_tilde = 0.05 * rng.standard_normal((K, 4, 2))
    return dict(on=on, ts=ts, te=te, q=q, ref=ref, alarm=alarm, active=act, diverged=diverged, x_tilde=x_tilde)


CASES = ("recovered", "unrecovered", "diverged", "overlap", "no_attack")


def _run(case: dict, gate: float = 0.0, dtype=jnp.float64, window=WINDOW):
    sc = tiny.scenario("2d_none_gen")
    sc = jaxtvfc.with_params(sc, attack_on=case["on"], attack_t_start=case["ts"], attack_t_end=case["te"],
                             window=np.asarray(window), recover_eps=EPS, index_threshold=THETA,
                             dip_min_depth=gate)
    if dtype != jnp.float64:
        sc = sc._replace(params=jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype)
                                                       if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x,
                                                       sc.params))
    f = functools.partial(jnp.asarray, dtype=dtype)
    s = _fold(sc.config, sc.params, f(case["q"]), f(case["ref"]), jnp.asarray(case["alarm"]), f(case["active"]),
              jnp.asarray(case["diverged"]), f(case["x_tilde"]))
    return sc, {k: np.asarray(v) for k, v in s._asdict().items()}


def _reference(case: dict, window=WINDOW) -> dict:
    """The scalar summaries from the module docstring's definitions, in NumPy."""
    q, ref, on, ts = case["q"], case["ref"], case["on"] > 0, case["ts"]
    alarm, act, div = case["alarm"], case["active"], case["diverged"]
    t_a = ts[on].min() if on.any() else window[0]
    after = T >= t_a
    unrec = np.nonzero(after & (q < ref - EPS))[0]
    last = unrec[-1] if unrec.size else -1
    k = np.arange(K)
    in_w = (T >= window[0]) & (T < window[1])
    first_alarm = np.array([np.argmax(alarm[:, i] & (act[:, i] > 0)) if np.any(alarm[:, i] & (act[:, i] > 0))
                            else -1 for i in range(4)])
    first_active = np.array([np.argmax(act[:, i] > 0) if np.any(act[:, i] > 0) else -1 for i in range(4)])
    clean = ((~on[None, :]) | (T[:, None] < ts[None, :])) & ~div[:, None]
    e = np.linalg.norm(case["x_tilde"], axis=-1).max(axis=-1)
    return dict(
        attack_onset=t_a,
        restoration=np.sum((1.0 - q)[after & (k <= last)]) * DT,
        recovered=last < K - 1,
        time_to_recover=max((last + 1) * DT - t_a, 0.0) if last >= 0 else 0.0,
        min_index=min(1.0, q[after].min()),
        modified_restoration=np.sum((ref - q)[in_w]) / np.sum(ref[in_w]),
        restoration_window=np.sum((1.0 - q)[in_w]) * DT,
        mean_index_window=np.sum(q[in_w]) * DT / (window[1] - window[0]),
        detected=first_alarm >= 0,
        detection_delay=np.where(first_alarm >= 0, (first_alarm - first_active) * DT, -1.0),
        false_alarm_rate=np.sum(clean & alarm) / max(np.sum(clean), 1),
        diverged=bool(div.any()),
        diverged_time=np.argmax(div) * DT if div.any() else -1.0,
        peak_error=e[after & ~div].max(),
    )


def _dips(case: dict) -> dict:
    """Attacked agent -> (segment, (t_d, t_ns)) step indices, from the definitions."""
    q, ref, on, ts = case["q"], case["ref"], case["on"] > 0, case["ts"]
    out = {}
    for w in np.nonzero(on)[0]:
        later = [ts[j] for j in np.nonzero(on)[0] if ts[j] > ts[w]]
        seg = np.nonzero((T >= ts[w]) & (T < (min(later) if later else np.inf)))[0]
        b = seg[0] - 1
        unrec = seg[q[seg] < ref[seg] - EPS]
        e = seg[0] if unrec.size == 0 else min(unrec[-1] + 1, seg[-1])
        out[int(w)] = (seg, (int(b), int(e)))
    return out


@pytest.mark.parametrize("name", CASES)
def test_scalar_summaries_equal_their_definitions(name):
    """restoration, time to recover, min index, the fixed window's metrics, detection and false
    alarms, divergence and the peak error, from each hand-made run."""
    case = _case(name)
    _, got = _run(case)
    want = _reference(case)
    for field, value in want.items():
        np.testing.assert_allclose(got[field], value, rtol=1e-12, atol=1e-15, err_msg=field)


def test_the_cases_exercise_every_branch():
    """The hand-made runs are what their names say (so the comparisons above mean something)."""
    r = {name: _reference(_case(name)) for name in CASES}
    assert r["recovered"]["recovered"] and r["recovered"]["restoration"] > 1e-3
    assert not r["unrecovered"]["recovered"] and not r["diverged"]["recovered"]
    assert r["diverged"]["diverged"] and r["diverged"]["min_index"] == 0.0
    assert list(r["recovered"]["detected"]) == [True, False, False, True]
    assert r["recovered"]["detection_delay"][0] == pytest.approx(2 * DT)
    assert r["no_attack"]["attack_onset"] == WINDOW[0] and r["no_attack"]["false_alarm_rate"] == 2 / (4 * K)
    assert r["overlap"]["time_to_recover"] == pytest.approx(0.20)


@pytest.mark.parametrize("name", CASES)
def test_resilience_family_equals_resmetric(name):
    case = _case(name)
    _, s = _run(case)
    q = case["q"]
    dips = _dips(case)
    for w, (seg, (b, e)) in dips.items():
        dip = q[b:e + 1]
        np.testing.assert_allclose(s["time_below"][w], resmetric.time_below_threshold(list(q[seg]), 100 * THETA)[-1] * DT,
                                   rtol=1e-12, atol=1e-15, err_msg="time_below")
        np.testing.assert_allclose(s["robustness"][w], dip.min(), rtol=1e-12, err_msg="robustness")
        np.testing.assert_allclose(s["robustness_mdd"][w], 1.0 + resmetric.calculate_max_drawdown(list(dip))[0],
                                   rtol=1e-12, err_msg="robustness_mdd")
        np.testing.assert_allclose(s["dip_start"][w], b * DT, rtol=1e-12, err_msg="dip_start")
        auc = resmetric.get_dip_auc(list(q), [(b, e)])[(b, e)]
        np.testing.assert_allclose(s["auc"][w], auc, rtol=1e-10, err_msg="auc")
        np.testing.assert_allclose(s["recovery_rate"][w], resmetric.dip_to_recovery_rate((b * DT, e * DT)),
                                   rtol=1e-10, err_msg="recovery_rate")
        np.testing.assert_allclose(s["dip_end"][w], e * DT, rtol=1e-12, err_msg="dip_end")
        if dip.min() < dip[0]:
            irm = resmetric.get_max_dip_integrated_resilience_metric(list(q), [(b, e)])[(b, e)]
        else:  # no decline: resmetric refuses; Q_t_d / (TAPL + 1) with TAPL = Q_t_d - auc
            irm = dip[0] / (dip[0] - auc + 1.0)
        np.testing.assert_allclose(s["irm"][w], irm, rtol=1e-9, err_msg="irm")
    for w in set(range(4)) - set(dips):
        for field in ("time_below", "robustness", "robustness_mdd", "recovery_rate", "auc", "irm"):
            assert s[field][w] == 0.0, field
        assert s["dip_end"][w] == -1.0 and s["dip_start"][w] == -1.0


def test_the_family_cases_cover_each_dip_shape():
    """Declining dips, a two-sample dip (no effect), a dip cut at its segment's end and one
    with no decline: each shape of the family's definitions is met above."""
    shapes = set()
    for name in CASES:
        case = _case(name)
        for w, (seg, (b, e)) in _dips(case).items():
            dip = case["q"][b:e + 1]
            if e == seg[0]:
                shapes.add("two samples")
            elif e == seg[-1]:
                shapes.add("cut at the segment end")
            elif dip.min() < dip[0]:
                shapes.add("declines")
            else:
                shapes.add("no decline")
    assert shapes == {"two samples", "cut at the segment end", "declines", "no decline"}


def test_the_dip_starts_the_step_before_an_onset_at_0_1_s():
    """An onset on the step grid where ``t_d + dt`` rounds below it (``0.09 + 0.01 < 0.1`` in float64):
    the dip starts at step 9, the step before the onset (it was located at step 10)."""
    assert 0.09 + 0.01 < 0.1  # the rounding this test is about
    case = _case("recovered", onset=0.10)
    _, s = _run(case)
    (b, e) = _dips(case)[0][1]
    assert b == 9
    np.testing.assert_allclose(s["dip_start"][0], 0.09, rtol=1e-12)
    np.testing.assert_allclose(s["recovery_rate"][0], 1.0 / ((e - b) * DT), rtol=1e-12)
    dip = case["q"][b:e + 1]
    np.testing.assert_allclose(s["auc"][0], resmetric.get_dip_auc(list(case["q"]), [(b, e)])[(b, e)], rtol=1e-10)
    np.testing.assert_allclose(s["irm"][0], resmetric.get_max_dip_integrated_resilience_metric(
        list(case["q"]), [(b, e)])[(b, e)], rtol=1e-9)
    assert dip.min() < dip[0]


def test_float32_windows_open_on_the_onset_step():
    """In float32 ``k dt`` falls an ulp short of onsets and window edges on the grid (``5 x 0.01f <
    0.05f``, ``30 x 0.01f < 0.3f``): the metric windows open on step ``t / dt`` all the same, so the
    float32 fold equals the float64 one (onsets 0.05, 0.2, 0.3 s, the fixed window from 0.3 s)."""
    assert np.float32(5) * np.float32(DT) < np.float32(0.05) and np.float32(30) * np.float32(DT) < np.float32(0.3)
    case = _case("recovered", onset=0.05)
    case["ts"] = np.array([0.05, 0.20, 15.0, 0.30])
    case["active"] = case["on"][None, :] * ((T[:, None] >= case["ts"][None, :] - 1e-9)
                                          & (T[:, None] < case["te"][None, :] - 1e-9))
    _, s64 = _run(case, window=(0.30, 0.45))
    _, s32 = _run(case, dtype=jnp.float32, window=(0.30, 0.45))
    want = _reference(case, window=(0.30, 0.45))
    for field in ("restoration", "time_to_recover", "modified_restoration", "restoration_window", "false_alarm_rate",
                  "attack_onset", "time_below", "robustness", "robustness_mdd", "recovery_rate", "auc", "irm",
                  "dip_start", "dip_end", "detection_delay"):
        np.testing.assert_allclose(s32[field], s64[field], rtol=2e-5, atol=1e-6, err_msg=field)
    for field in ("recovered", "detected"):
        np.testing.assert_array_equal(s32[field], s64[field], err_msg=field)
    np.testing.assert_allclose(s64["restoration_window"], want["restoration_window"], rtol=1e-12)
    np.testing.assert_allclose(s64["dip_start"][[0, 1, 3]], [0.04, 0.19, 0.29], rtol=1e-12)


@pytest.mark.parametrize("gate", [0.0, 0.1, 0.2, 0.5])
def test_the_significance_gate_nans_irm_and_recovery_rate_below_its_depth(gate):
    """``irm`` and ``recovery_rate`` are NaN exactly on the dips with ``Q_t_d - Q_t_r < dip_min_depth``;
    the rest of the family does not move."""
    case = _case("recovered")
    _, off = _run(case)
    _, on = _run(case, gate=gate)
    q = case["q"]
    depths = {w: q[b] - q[b:e + 1].min() for w, (_, (b, e)) in _dips(case).items()}
    assert sorted(np.round(list(depths.values()), 3)) == [0.0, 0.3, 0.5]  # the cases straddle the gates
    for w, depth in depths.items():
        for field in ("irm", "recovery_rate"):
            if depth < gate:
                assert np.isnan(on[field][w]), (field, w)
            else:
                assert on[field][w] == off[field][w], (field, w)
    for field in ("time_below", "robustness", "robustness_mdd", "auc", "dip_start", "dip_end"):
        np.testing.assert_array_equal(on[field], off[field], err_msg=field)
    for w in set(range(4)) - set(depths):
        assert on["irm"][w] == 0.0 and on["recovery_rate"][w] == 0.0


def test_float32_attack_window_opens_and_closes_on_its_steps():
    """``attacks.attack_active`` shares the grid rule (``jaxtvfc._linalg.reached``): in float32 an
    attack from 0.05 s to 0.3 s at dt = 0.01 is active from step 5 through step 29, as in float64."""
    from jaxtvfc import attacks

    p = tiny.scenario("2d_none_gen").params
    p = p._replace(attack_on=jnp.asarray([1.0, 0.0, 0.0, 0.0]), attack_t_start=jnp.full(4, 0.05),
                   attack_t_end=jnp.full(4, 0.30))
    for dtype in (jnp.float32, jnp.float64):
        q = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)
                                   else x, p)
        on = [float(attacks.attack_active(q, jnp.asarray(k, dtype) * jnp.asarray(DT, dtype))[0]) for k in range(40)]
        assert np.nonzero(on)[0].tolist() == list(range(5, 30)), dtype


# --- the export to resmetric's input, end to end ---------------------------------------------------


def _export_run(gain: float):
    """A tiny closed-loop run (the ``2d_none_gen`` member's Config, its start on the formation:
    same kernel) with two recovering dips: agent 1 attacked over [0.05, 0.10) s, agent 3 over
    [0.15, 0.20) s, the gains scaled by ``gain`` so the index recovers inside 30 steps."""
    sec = tiny.sections("2d_none_gen")
    del sec["initial"]
    sc = jaxtvfc.make_scenario(**sec)
    assert sc.config == tiny.scenario("2d_none_gen").config
    p = sc.params
    sc = jaxtvfc.with_params(sc, attack_on=np.array([1.0, 0.0, 1.0, 0.0]), dip_min_depth=0.0, index_threshold=0.99,
                             attack_t_start=np.array([0.05, 1.0, 0.15, 1.0]), attack_t_end=np.array([0.10, 9.0, 0.20, 9.0]),
                             sigma=np.asarray(p.sigma) * gain, kappa_g=np.asarray(p.kappa_g) * gain / 2)
    return sc, jax.device_get(jaxtvfc.simulate(sc, seed=3))


@pytest.mark.parametrize("gain", [8.0, 15.0])
def test_export_read_by_resmetric_reproduces_the_family(gain):
    """``tables.resmetric_figure`` -> JSON -> resmetric's front door (``create_plot_from_data`` with our
    dips as manual dips) -> its bars equal our in-jit family on the same dips: auc, irm, recovery rate
    (per sample / dt), time below (its count x dt over the segment), robustness (its IRM's Q_t_r) to
    1e-12; ``robustness_mdd`` to 1e-12 where the dip's highest sample before its trough is its first
    (gain 8), and otherwise equal to resmetric's own rule, reproduced here in NumPy (gain 15: its
    ``extract_mdd_from_dip`` takes ``dip[j]``, j the *rank* of the highest local maximum before the
    trough among the maxima, not its sample index)."""
    import json

    from jaxtvfc import tables
    from jaxtvfc.analysis import resmetric_check

    sc, r = _export_run(gain)
    fig = json.loads(json.dumps(tables.resmetric_figure(r.summary, r.trajectory, sc.config.dt, index_threshold=0.99)))
    y = np.asarray(fig["data"][0]["y"])
    np.testing.assert_array_equal(y, np.asarray(r.trajectory.index))
    assert fig["data"][0]["x"] == list(range(K // 2))
    assert fig["layout"]["meta"]["jaxtvfc"]["dips"] == {"1": [4, 14], "3": [14, 29]}
    res = resmetric_check.reproduce(fig)
    assert res["skipped"] == [] and len(res["rows"]) == 12
    for row in res["rows"]:
        if row["field"] == "robustness_mdd" and not res["peak_first"][row["agent"]]:
            b, e = (int(v) for v in row["dip"].strip("()").split(","))
            dip = y[b:e + 1]
            trough = int(np.argmin(dip))
            maxima = resmetric.detect_peaks(dip[:trough])
            peak = dip[int(np.argmax(dip[maxima]))]  # resmetric 1.0.0rc31's indexing
            np.testing.assert_allclose(row["resmetric"], 1.0 - (peak - dip.min()) / peak, rtol=1e-12)
            assert abs(row["ours"] - row["resmetric"]) > 1e-3  # the conventions differ here
            continue
        np.testing.assert_allclose(row["ours"], row["resmetric"], rtol=1e-12, atol=1e-15, err_msg=str(row))
    irm = [row["ours"] for row in res["rows"] if row["field"] == "irm"]
    below = [row["ours"] for row in res["rows"] if row["field"] == "time_below"]
    assert max(irm) > 0.1 and min(below) > 0.05  # not vacuous: a recovering dip, steps below theta
    assert res["peak_first"] == ({1: True, 3: True} if gain == 8.0 else {1: True, 3: False})


# --- the family in sweeps, tables and heatmaps -----------------------------------------------------


FAMILY_SPEC = """
[sweep]
base = "base.toml"
seeds = 2
metrics = ["irm", "recovery_rate", "time_below", "robustness", "robustness_mdd", "auc", "dip_start", "dip_end",
           "restoration"]
[[sweep.grid]]
key = "attack[0].bias"
values = [[0.5, 0.5], [2, 2]]
[[sweep.grid]]
key = "metrics.dip_min_depth"
values = [0.0, 0.5]
"""


def test_worst_window_columns_of_the_family():
    """``store.metric_columns`` on hand-made summaries: per-agent columns NaN where not attacked, the
    summary column the worst attacked window (min IRM, max time below), gated NaN windows left out."""
    from jaxtvfc.sweep import store

    on = np.array([[1, 0, 1], [1, 1, 0], [0, 0, 0]], float)
    irm = np.array([[0.4, 0.0, 0.2], [np.nan, 0.3, 0.0], [0.0, 0.0, 0.0]])
    below = np.array([[0.1, 0.0, 0.3], [0.2, 0.0, 0.0], [0.0, 0.0, 0.0]])
    summary = dict(restoration=np.zeros(3), recovered=np.ones(3, bool), diverged=np.zeros(3, bool), irm=irm,
                   time_below=below)
    cols = store.summary_metric_columns(summary, on, ("irm", "time_below"), 4)
    np.testing.assert_array_equal(cols["irm"], [0.2, 0.3, np.nan])
    np.testing.assert_array_equal(cols["time_below"], [0.3, 0.2, np.nan])
    np.testing.assert_array_equal(cols["irm[1]"], [0.4, np.nan, np.nan])
    np.testing.assert_array_equal(cols["irm[3]"], [0.2, np.nan, np.nan])
    assert np.isnan(cols["irm[4]"]).all() and np.isnan(cols["irm[2]"][[0, 2]]).all()


def test_the_family_is_swept_tabled_and_mapped(tmp_path):
    """A sweep asks for the family: its per-agent columns are ``jaxtvfc.simulate``'s numbers of each
    row's variant under the row's stream; ``jaxtvfc table`` reports the gated metrics as distributions
    (median, 5-95 % quantiles, NaN count) and ``jaxtvfc heatmap`` maps them; an unknown metric is
    refused naming the family among the allowed values."""
    import jax.random as jr
    import pandas as pd

    from jaxtvfc.cli._common import load_scenario
    from jaxtvfc.errors import SweepError
    from jaxtvfc.sweep.spec import load_spec
    from tests.test_sweep_cli import BASE, run_cli, write_sweep

    path = write_sweep(tmp_path, FAMILY_SPEC, BASE)
    out = tmp_path / "out"
    r = run_cli("sweep", path, "--out", out, "--quiet")
    assert r.returncode == 0, r.stderr
    table = pd.read_parquet(out / "table.parquet")
    fields = ("irm", "recovery_rate", "time_below", "robustness", "robustness_mdd", "auc", "dip_start", "dip_end")
    for f in fields:
        assert f in table.columns and f"{f}[1]" in table.columns and np.isnan(table[f"{f}[2]"]).all(), f
        np.testing.assert_array_equal(table[f], table[f"{f}[1]"], err_msg=f)  # one attacked agent: its window
    for _, row in table.iterrows():
        bias = row["attack[0].bias"]
        sc = load_scenario(tmp_path / "base.toml", [f"attack[0].bias={bias}",
                                                    f"metrics.dip_min_depth={row['metrics.dip_min_depth']}"])
        s = jax.device_get(jaxtvfc.simulate(sc, jr.fold_in(jr.key(0), int(row["draw"])), record_every=0).summary)
        for f in fields:
            np.testing.assert_allclose(row[f"{f}[1]"], np.asarray(getattr(s, f))[0], rtol=1e-12, err_msg=f)
    deep = table["metrics.dip_min_depth"] == 0.5
    assert table.loc[~deep, "irm"].notna().all() and table.loc[deep, "irm"].isna().all()  # the gate, swept

    r = run_cli("table", out, "--by", "metrics.dip_min_depth", "--metric", "irm,recovery_rate,time_below", "--json")
    assert r.returncode == 0, r.stderr
    agg = pd.DataFrame(json.loads(r.stdout)["rows"])
    assert {"irm_median", "irm_q05", "irm_q95", "irm_nan", "recovery_rate_nan"} <= set(agg.columns)
    assert "time_below_nan" not in agg.columns  # only the gated metrics
    assert agg["irm_nan"].tolist() == [0, 4] and agg["n_runs"].tolist() == [4, 4]
    shallow = table.loc[~deep, "irm"]
    np.testing.assert_allclose(agg.loc[0, ["irm_median", "irm_q05", "irm_q95"]].to_numpy(float),
                               [np.median(shallow), np.quantile(shallow, 0.05), np.quantile(shallow, 0.95)], rtol=1e-12)

    r = run_cli("heatmap", out, "--x", "attack[0].bias", "--y", "metrics.dip_min_depth", "--metric", "robustness_mdd")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("wrote ") and "heatmap_robustness_mdd" in r.stdout

    (tmp_path / "bad.toml").write_text(FAMILY_SPEC.replace('"irm",', '"irmm",'))
    with pytest.raises(SweepError) as err:
        load_spec(tmp_path / "bad.toml")
    msg = str(err.value)
    assert "sweep.metrics[0]" in msg and "'irmm'" in msg and "irm" in msg.split("allowed:")[1], msg
    for f in fields:
        assert f in msg.split("allowed:")[1], f


def test_run_command_exports_for_resmetric(tmp_path):
    """``jaxtvfc run BASE --out DIR --export-resmetric``: ``DIR/resmetric.json`` holds every step's
    index (the run's ``timeseries.parquet``), and our dips and family (``metrics.json``'s numbers);
    a decimated trajectory is refused naming the flag."""
    import pandas as pd

    from tests.test_sweep_cli import BASE, run_cli

    (tmp_path / "base.toml").write_text(BASE)
    out = tmp_path / "run"
    r = run_cli("run", tmp_path / "base.toml", "--out", out, "--export-resmetric", "--no-plot", "--quiet")
    assert r.returncode == 0, r.stderr
    fig = json.loads((out / "resmetric.json").read_text())
    m = json.loads((out / "metrics.json").read_text())
    ts = pd.read_parquet(out / "timeseries.parquet")
    np.testing.assert_array_equal(fig["data"][0]["y"], ts["index"].to_numpy())
    assert fig["data"][0]["x"] == list(range(len(ts))) and len(ts) == 100
    meta = fig["layout"]["meta"]["jaxtvfc"]
    assert meta["dips"] == {"1": [round(m["dip_start"][0] / 0.01), round(m["dip_end"][0] / 0.01)]}
    assert meta["dips"]["1"][0] == 29  # the step before the onset at 0.3 s
    for f, v in meta["family"]["1"].items():
        assert v == m[f][0], f
    assert meta["resmetric_cli"].startswith(f'resmetric-cli {out / "resmetric.json"} --manual-dips "[(29, ')
    r = run_cli("run", tmp_path / "base.toml", "--out", out, "--export-resmetric", "--record-every", "5")
    assert r.returncode == 2 and r.stderr.startswith("ERROR: --export-resmetric: needs every step recorded"), r.stderr
