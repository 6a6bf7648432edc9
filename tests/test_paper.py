"""``jaxtvfc paper``: the quick run produces every file, and the paper's qualitative claims hold.

All assertions are on metrics computed here (never on saved numbers). The quick run is shared by
the tests through a session fixture (``tests/conftest.py``); the dt-convergence and growth-rate checks run their own short
noise-free / fine-step scenarios derived from the shipped ``sweeps/paper`` files.
"""

from __future__ import annotations

import json
import math

import jax.random as jr
import numpy as np
import pandas as pd
import pytest

import jaxtvfc
from jaxtvfc.analysis import paper
from jaxtvfc import engine

FIGURES = [
    "fig3_index_snapshots",
    "fig4_attack_comparison",
    "fig9_resilient_index",
    "fig10_kl",
    "fig11_beta",
    "fig12_kappa",
    "fig13_exp_s1",
    "fig14_16_exp_s2",
    "fig_unstable_growth",
]
FILES = [f"{f}.{e}" for f in FIGURES for e in ("png", "pdf")] + [
    "REPORT.md",
    "table1.md",
    "table1.csv",
    "metrics_mc.md",
    "metrics_mc.csv",
    "run_info.json",
]


@pytest.fixture(scope="module")
def quick(paper_quick):
    """The session's shared ``paper --quick`` run (``tests/conftest.py``)."""
    return paper_quick


@pytest.mark.slow  # 103 s in the measured default run: out of the few-minute suite
def test_quick_writes_every_file_with_finite_metrics(quick):
    out, res = quick
    for f in FILES:
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    mc = pd.read_csv(out / "metrics_mc.csv")
    assert set(mc["case"]) == {c.name for c in paper.CASES}
    assert np.all(np.isfinite(mc[["mean", "ci_lo", "ci_hi", "p2_5", "p97_5"]].to_numpy()))
    t1 = pd.read_csv(out / "table1.csv")
    assert len(t1) == 8 and np.all(np.isfinite(t1["rbar_pct_mean"]))
    report = (out / "REPORT.md").read_text()
    for c in res["claims"]:
        assert c["id"] in report
    assert "Every choice the paper left open" in report
    # Timings are recorded (speed itself is measured by `jaxtvfc bench`, not asserted by a test): the
    # run's wall time (rounded to 0.1 s) is at most the fixture's own clock around the whole call, and
    # at least the simulation time it reports.
    info = json.loads((out / "run_info.json").read_text())
    assert (info["quick"], info["seeds"]) == (True, 2)
    assert info["simulate_s"] <= info["wall_s"] <= res["fixture_wall_s"] + 0.05


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_claims_come_from_the_registry(quick):
    """One registry entry per claim (C1..C19 in report order), each rendered into REPORT.md with a
    verdict its rule gave on this run's numbers."""
    out, res = quick
    assert [c.id for c in paper.CLAIMS] == [f"C{i}" for i in range(1, 20)]
    assert [c["id"] for c in res["claims"]] == [c.id for c in paper.CLAIMS]
    report = (out / "REPORT.md").read_text()
    for entry, c in zip(paper.CLAIMS, res["claims"]):
        assert c["claim"] == entry.statement and c["verdict"] in ("supported", "partly", "contradicted", "not reproduced under our reading")
        cells = [str(c[k]).replace("|", "\\|") for k in ("id", "figure", "claim", "ours", "verdict")]
        assert "| " + " | ".join(cells) + " |" in report, c["id"]
    ev = paper.Evidence(res["scenarios"], res["results"], res["fit"])
    c1 = next(c for c in paper.CLAIMS if c.id == "C1")
    numbers = c1.measure(ev)
    assert c1.verdict(numbers) == ("supported" if numbers["min_index"] > 0.99 else "contradicted")
    assert c1.verdict(dict(numbers, min_index=0.5)) == "contradicted"


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_attack_free_index_near_one(quick):
    _, res = quick
    tr = res["results"]["sim_fig3a_no_attack"]["traj"]
    after = tr["time"][0] >= 2.0
    assert tr["index"][:, after].min() > 0.99


@pytest.mark.slow  # reads the shared quick run (slow, like its other readers)
def test_attack_free_summaries_agree_with_their_records(quick):
    """Each attack-free case's summary is the kernel's (every step), consistent with its 0.1 s
    records: the minimum over every step is at most the records' minimum, and the window's loss
    integral matches the records' over the window the (cut) run actually covers."""
    _, res = quick
    for c in paper.CASES:
        if c.twin_of is None:
            continue
        r = res["results"][c.name]
        s, tr = r["summary"], r["traj"]
        w0, w1 = (float(w) for w in res["scenarios"][c.name].params.window)
        t = tr["time"][0]
        rec = tr["index"][:, t >= w0]
        assert np.all(s["min_index"] <= rec.min(axis=1) + 1e-12), c.name
        assert np.all(s["min_index"] >= rec.min(axis=1) - 1e-3), c.name
        inw = (t >= w0) & (t < w1)
        dt_rec = float(t[1] - t[0])
        loss = ((1.0 - tr["index"][:, inw]) * dt_rec).sum(axis=1)
        np.testing.assert_allclose(s["restoration_window"], loss, rtol=0.2, atol=1e-3, err_msg=c.name)
        assert np.all(s["recovered"]) and not np.any(s["diverged"]), c.name


@pytest.mark.slow  # 10 s in the measured default run: out of the few-minute suite
def test_attack_free_gap_is_first_order_in_dt():
    """Noise-free, attack-free: 1 - I is the O(dt) zero-order-hold bias; halving dt halves it."""
    base = jaxtvfc.load_scenario(paper.SWEEPS / "sim_fig3a_no_attack.toml")
    gaps = []
    for dt in (0.01, 0.005):
        cfg = base.config.replace(dt=dt, duration=10.0, noise=False, reference_twin=False, record_every=0)
        sc = jaxtvfc.with_params(base._replace(config=cfg), window=[2.0, 10.0])
        s = jaxtvfc.simulate(sc, jr.key(0), record_every=0).summary
        assert float(s.min_index) > 0.99
        gaps.append(1.0 - float(s.mean_index_window))
    ratio = gaps[0] / gaps[1]
    assert 1.8 < ratio < 2.2, (gaps, ratio)


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_resilient_operation_halves_rbar_scenario1(quick):
    _, res = quick
    r = res["results"]
    for suf in ("", "_real"):
        none = np.mean(r[f"exp_s1_additive_none{suf}"]["summary"]["modified_restoration"])
        clg = np.mean(r[f"exp_s1_additive_clgain{suf}"]["summary"]["modified_restoration"])
        assert none > 0 and clg < none / 2, (suf, none, clg)


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("kind", ["unstable", "uhybrid"])
def test_kappa_g_drops_and_recovers(quick, kind):
    _, res = quick
    name = f"sim_res_{kind}_cl_gain"
    tr = res["results"][name]["traj"]
    p = res["scenarios"][name].params
    t = tr["time"][0]
    k = tr["kappa_g"]  # (S, T, N)
    kmax = float(p.kappa_g_max)
    t0, t1 = float(p.attack_t_start[0]), float(p.attack_t_end[0])
    during = (t >= t0 + 5.0) & (t < t1)
    assert k[:, during, 0].max() < 0.05
    back = paper.kappa_recovery(tr, 0, t1, kmax)
    assert np.all(back <= 10.0), back
    attacked = np.asarray(p.attack_on) > 0
    assert k[:, :, ~attacked].min() >= 0.9 * kmax


@pytest.mark.slow  # 10 s in the measured default run: out of the few-minute suite
def test_unstable_growth_rate_matches_lyapunov():
    r"""Mode none, unstable c_a = 5 on agent 4: d log|xi_4|/dt = sigma (kappa_g c_a - 1) within 2 %.

    A fine step (dt = 2 ms) keeps the ZOH discretisation error of the rate well below 2 % (at
    dt = 10 ms it is ~3 %, reported by ``jaxtvfc paper``); noise on sets the growth off (NOTES 2).
    """
    base = jaxtvfc.load_scenario(paper.SWEEPS / "sim_res_unstable_none.toml")
    cfg = base.config.replace(dt=0.002, duration=7.0, reference_twin=False)
    sc = jaxtvfc.with_params(
        base._replace(config=cfg),
        attack_t_start=[3.0] * 6, attack_t_end=[1e9] * 6, attack_on=[0, 0, 0, 1, 0, 0], attack_bias=np.zeros((6, 2)),
    )
    res = engine.run_batch(cfg, engine.broadcast_params(sc.params, 2), engine.seed_keys(0, 2), record_every=5)
    traj = {k: np.asarray(v) for k, v in res.trajectory._asdict().items()}
    slopes, n = paper.xi_growth_rate(traj, 3, 3.0)
    p = sc.params
    pred = float(p.sigma[3, 0, 0]) * (float(p.kappa_g[3]) * float(p.attack_ca[3]) - 1.0)
    assert np.all(n >= 10), n
    assert np.all(np.abs(slopes - pred) <= 0.02 * pred), (slopes, pred)
    assert math.isclose(pred, 9.0)
