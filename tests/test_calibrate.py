"""Calibration on a tiny member, and ``gsa --method sobol`` end to end.

The tiny 2-D member (mode ``none``, 30 steps, its two attacks, noise on): targets are two
objectives at known ``gains.kappa_g`` and ``gains.kappa_f`` averaged over 4 seeds of master seed 7;
``calibrate`` fits on 4 seeds of master seed 0 (disjoint draws: the targets and the fit never share
noise) from a Sobol design and trf least squares, and must land near the truth with every target
within tolerance. The design's values are checked against independent ``jaxtvfc.simulate`` runs,
the forward-mode Jacobian against central finite differences, the unpaired Rbar_s^exp against its
NumPy formula. The ``calibrate`` command and ``gsa``'s Morris method are ``tests/test_cli.py``'s.
"""

from __future__ import annotations

import json

import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
import tomli_w

import jaxtvfc
from jaxtvfc import cli
from jaxtvfc.engine import seed_keys, unpaired_rbar
from jaxtvfc.errors import ScenarioError
from jaxtvfc.sensitivity import calibrate as C, calibrate_report, calibrate_study
from jaxtvfc.sensitivity import derivatives as S
from tests import tiny

MEMBER = "2d_none_gen"
TRUTH = {"gains.kappa_g": 1.3, "gains.kappa_f": 2.2}
BOUNDS = {"gains.kappa_g": (0.5, 3.0), "gains.kappa_f": (0.8, 4.0)}
METRICS = ("rbar_exp", "restoration_window")
SEEDS = 4
TARGET_SEED = 7  # the targets' noise; the fit uses seed 0 and holds out seed 1


def _mean_objectives(sc, params, seed: int) -> dict:
    """The objectives averaged over ``SEEDS`` keys of ``seed``, from independent ``simulate`` runs."""
    keys = seed_keys(seed, SEEDS)
    out = {m: [] for m in METRICS}
    for k in keys:
        s = jaxtvfc.simulate(sc, k, params=params).summary
        out["rbar_exp"].append(float(s.modified_restoration))
        out["restoration_window"].append(float(s.restoration_window))
    return {m: float(np.mean(v)) for m, v in out.items()}


@pytest.fixture(scope="module")
def problem(tmp_path_factory):
    doc = tiny.sections(MEMBER)
    sc = tiny.scenario(MEMBER)
    free = [C.make_free(doc, sc.params, k, *BOUNDS[k]) for k in TRUTH]
    truth_p = C.apply_free(sc.params, free, jnp.asarray(list(TRUTH.values())))
    targets = _mean_objectives(sc, truth_p, TARGET_SEED)
    path = tmp_path_factory.mktemp("calibrate") / "tiny.toml"
    path.write_bytes(tomli_w.dumps(doc).encode())
    return doc, sc, free, targets, path


def test_recovers_known_numbers_from_other_seeds(problem):
    doc, sc, free, targets, _ = problem
    rows = [C.Row("tiny", sc.config, sc.params, doc, targets)]
    opts = C.CalibrateOptions(design=8, seeds=SEEDS, seed=0, holdout_seed=1, starts=2, max_nfev=6, rel_tol=0.05,
                              mechanism_points=4, slice_key="gains.kappa_g", slice_points=2)
    rep = C.calibrate(rows, free, opts, mechanisms=[C.Mechanism("global gain", ("gains.kappa_g",))])
    # The solver ran and says how it ended; the best start is the lowest loss.
    assert len(rep["starts"]) == 2 and all(s["status"] >= 0 and s["nfev"] >= 1 for s in rep["starts"])
    assert rep["best"]["loss"] == min(s["loss"] for s in rep["starts"])
    assert rep["best"]["loss"] <= min(rep["design"]["loss"])  # trf does not end worse than its start
    kg, kf = rep["best"]["theta"]
    assert abs(kg - TRUTH["gains.kappa_g"]) < 0.05, kg  # the targets pin kappa_g down (other seeds: not exact)
    assert all(abs(t["residual"]) < 1 for t in rep["targets"])
    # The reported fitted values are the objectives at the fitted numbers on the fit seeds (independent runs).
    fitted = _mean_objectives(sc, C.apply_free(sc.params, free, jnp.asarray(rep["best"]["theta"])), 0)
    for t in rep["targets"]:
        assert t["fitted"] == pytest.approx(fitted[t["label"].split(":")[1]], rel=1e-9, abs=1e-12)
    # The held-out check: the default numbers (kappa_g = kappa_f = 2) fit worse than the calibrated ones.
    ck = rep["check"]["loss"]
    assert ck["calibrated_held_out"] < ck["default_held_out"] and ck["calibrated_fit"] < ck["default_fit"]
    # Tolerance set and slice are present and labelled; the mechanism reaches every row alone.
    assert "not a confidence region" in rep["tolerance"]["definition"]
    assert len(rep["tolerance"]["slice"]["values"]) == 2  # 2 x 4 lanes: the check's compiled shape
    for t in rep["targets"]:
        reach = rep["mechanisms"][0]["rows"][t["label"]]
        assert reach["min"] <= reach["closest"] <= reach["max"] and set(reach["at"]) == {"gains.kappa_g"}
    assert calibrate_report.report_markdown("tiny", rep).startswith("## tiny")


def test_design_values_are_the_runs_and_jacobian_is_finite_differences(problem):
    doc, sc, free, targets, _ = problem
    rows = [C.Row("tiny", sc.config, sc.params, doc, targets)]
    theta = np.asarray([1.7, 1.5])
    ev = C.evaluate(rows, free, theta[None], seed_keys(0, SEEDS))
    ref = _mean_objectives(sc, C.apply_free(sc.params, free, jnp.asarray(theta)), 0)
    for m in METRICS:
        assert ev[(0, m)][0][0] == pytest.approx(ref[m], rel=1e-9, abs=1e-12), m
    # Forward-mode Jacobian w.r.t. the unit-box coordinates against central differences.
    keys = seed_keys(0, SEEDS)
    r, G, _, _ = C.residuals_and_jacobian(rows, free, theta, keys, rel_tol=0.05)
    u = C._to_unit(free, theta)
    h = 1e-5
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        rp = C.residuals_and_jacobian(rows, free, C._to_value(free, u + e), keys, rel_tol=0.05)[0]
        rm = C.residuals_and_jacobian(rows, free, C._to_value(free, u - e), keys, rel_tol=0.05)[0]
        np.testing.assert_allclose(G[:, j], (rp - rm) / (2 * h), rtol=1e-5, atol=1e-7)


def test_unpaired_reference_and_options():
    rng = np.random.default_rng(3)
    a = rng.uniform(0.8, 0.9, (2, 5))
    b = rng.uniform(0.98, 0.99, (2, 5))
    np.testing.assert_allclose(unpaired_rbar(a, b, shift=0), 1 - a / b, rtol=1e-15)
    np.testing.assert_allclose(unpaired_rbar(a, b), 1 - a / b[:, [1, 2, 3, 4, 0]], rtol=1e-15)
    for kw, field in ((dict(holdout_seed=0), "calibrate.holdout_seed"), (dict(design=12), "calibrate.design"),
                      (dict(starts=0), "calibrate.starts")):
        with pytest.raises(ScenarioError) as e:
            C.CalibrateOptions(**kw)
        assert e.value.field == field
    with pytest.raises(ScenarioError, match="unknown key"):
        calibrate_study.study_options(dict(lr=0.1))


def test_gsa_sobol_second_order_over_two_draws(problem, tmp_path):
    """``gsa --method sobol --second-order --seeds 2`` (without the attack-free twin: half the kernel
    to compile; restoration_window does not read it): each saved output is the two draws' mean
    objective of its sample's run, and the samples re-analyse with SALib to the reported first,
    total and second-order indices. (Morris and the ``calibrate`` command: tests/test_cli.py.)"""
    from SALib.analyze import sobol as sobol_analyze

    doc, sc, _, _, path = problem
    out = tmp_path / "sobol"
    assert cli.main(["gsa", str(path), "scenario.reference_twin=false", "--vary", "gains.kappa_g=0.5:3", "--vary",
                     "gains.kappa_f=0.8:4", "--method", "sobol", "--second-order", "--objective", "restoration_window",
                     "--n", "8", "--seeds", "2", "--out", str(out)]) == 0
    z = np.load(out / "samples.npz")
    rep = json.loads((out / "gsa.json").read_text())
    assert z["X"].shape == (8 * 6, 2) and rep["noise"].startswith("averaged over 2 noise draws")
    keys = jr.split(jr.key(0), 2)  # the gsa's draws: split from jr.key(seed)
    inputs = S.resolve_keys(doc, sc.params, ["gains.kappa_g", "gains.kappa_f"])
    for j in (0, 17, len(z["Y"]) - 1):
        p = S.apply_inputs(sc.params, inputs, jnp.asarray(z["X"][j]))
        y = np.mean([float(jaxtvfc.simulate(sc, k, params=p).summary.restoration_window) for k in keys])
        assert z["Y"][j] == pytest.approx(y, rel=1e-10)
    problem_d = dict(num_vars=2, names=list(z["names"]), bounds=z["bounds"].tolist())
    si = sobol_analyze.analyze(problem_d, z["Y"], calc_second_order=True, seed=0)
    np.testing.assert_allclose([r["S1"] for r in rep["rows"]], si["S1"], rtol=1e-12)
    np.testing.assert_allclose([r["ST"] for r in rep["rows"]], si["ST"], rtol=1e-12)
    assert rep["S2"][0]["keys"] == ["gains.kappa_g", "gains.kappa_f"]
    np.testing.assert_allclose(rep["S2"][0]["S2"], si["S2"][0, 1], rtol=1e-12)


def test_table1_reference_rows_on_hand_made_summaries():
    """``jaxtvfc paper``'s Table I under both references: the paired column is the mean of the
    per-seed Rbar_s^exp, the unpaired one divides seed s by the twin of seed s + 1 (NumPy here)."""
    from jaxtvfc.analysis import paper

    rng = np.random.default_rng(0)
    results = {}
    for base, _, _ in paper.TABLE1_ROWS:
        for suf, _ in paper.READINGS:
            r = rng.uniform(0.0, 0.2, 6) if base != "exp_s1_normal" else np.zeros(6)
            results[base + suf] = dict(summary=dict(modified_restoration=r, mean_index_window=rng.uniform(0.8, 0.99, 6)))
    rows = paper.table1_reference_rows(None, results)
    assert len(rows) == len(paper.TABLE1_ROWS) * len(paper.READINGS)
    for row in rows:
        s = results[row["case"]]["summary"]
        a, r = s["mean_index_window"], s["modified_restoration"]
        ref = a / (1 - r)
        assert row["paired_pct_mean"] == pytest.approx(100 * r.mean(), rel=1e-12, abs=1e-12)
        assert row["unpaired_pct_mean"] == pytest.approx(100 * np.mean(1 - a / np.roll(ref, -1)), rel=1e-12)
        assert row["attack_free_index_mean"] == pytest.approx(ref.mean(), rel=1e-12)
