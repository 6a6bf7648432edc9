"""Calibration (issue 23) on a tiny member: recover known numbers from targets the model itself
generated, and ``gsa --method sobol`` end to end.

The tiny 2-D member (mode ``none``, 30 steps, its two attacks): targets are five objectives at
known ``gains.kappa_g`` and ``gains.kappa_f``; ``calibrate`` starts from a Sobol design of the box
and must land within its reported profile intervals of the truth, with small residuals; over 0.3 s
kappa_g is pinned down tightly and kappa_f only loosely, which the intervals must say. ``gsa``
saves samples whose outputs are the runs' objectives and which re-analyse to its indices. The
``calibrate`` command and ``gsa``'s Morris method are ``tests/test_cli.py``'s.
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
from jaxtvfc.sensitivity import calibrate as C
from jaxtvfc.sensitivity import derivatives as S
from tests import tiny

MEMBER = "2d_none_gen"
TRUTH = {"gains.kappa_g": 1.3, "gains.kappa_f": 2.2}
BOUNDS = {"gains.kappa_g": (0.5, 3.0), "gains.kappa_f": (0.8, 4.0)}
METRICS = ("rbar_exp", "restoration_window", "mean_error", "final_error", "mean_kl")
STARTS = 3  # the fixture's probe and the fit share one compiled row kernel (starts are a vmapped axis)


@pytest.fixture(scope="module")
def problem(tmp_path_factory):
    doc = tiny.sections(MEMBER)
    sc = tiny.scenario(MEMBER)
    free = [C.make_free(doc, sc.params, k, *BOUNDS[k]) for k in TRUTH]
    truth = np.asarray(list(TRUTH.values()))
    probe = C.Row("probe", sc.config, sc.params, doc, {m: 1.0 for m in METRICS})
    r, _, _, ys = C.residuals_and_jacobian([probe], free, np.tile(truth, (STARTS, 1)), S.seeds_keys(0, 1))
    targets = {m: float(y + s * r[0, i]) for i, (m, (y, s)) in enumerate(zip(METRICS, ys))}
    path = tmp_path_factory.mktemp("calibrate") / "tiny.toml"
    path.write_bytes(tomli_w.dumps(doc).encode())
    return doc, sc, free, targets, path


def test_targets_are_the_objectives_of_the_true_numbers(problem):
    doc, sc, free, targets, _ = problem
    p = C.apply_free(sc.params, free, jnp.asarray(list(TRUTH.values())))
    assert float(p.kappa_f) == pytest.approx(TRUTH["gains.kappa_f"], rel=1e-15)
    assert float(jnp.max(p.kappa_g)) == pytest.approx(TRUTH["gains.kappa_g"], rel=1e-15)
    s = jaxtvfc.simulate(sc, S.seeds_keys(0, 1)[0], params=p).summary
    assert targets["rbar_exp"] == pytest.approx(float(s.modified_restoration), rel=1e-11)
    assert targets["restoration_window"] == pytest.approx(float(s.restoration_window), rel=1e-11)


def test_recovers_known_numbers_within_reported_intervals(problem):
    doc, sc, free, targets, _ = problem
    rows = [C.Row("tiny", sc.config, sc.params, doc, targets)]
    rep = C.calibrate(rows, free, starts=STARTS, steps=30, lr=0.1, seeds=1, seed=0)
    assert rep["best"]["loss"] < 1e-2
    ident = rep["identifiability"]
    F = np.asarray(ident["fisher"])
    assert min(ident["eigenvalues"]) > 0
    half = np.sqrt(C.CHI2_1_95 * np.diag(np.linalg.pinv(F)))
    for iv, (key, truth), hw, f in zip(ident["intervals"], TRUTH.items(), half, free):
        assert iv["key"] == key and iv["lo"] <= truth <= iv["hi"], (iv, truth)
        np.testing.assert_allclose(iv["half_width"], hw, rtol=1e-8)
        assert iv["lo"] == pytest.approx(max(f.lo, iv["value"] - hw)) and iv["hi"] == pytest.approx(min(f.hi, iv["value"] + hw))
    kg, kf = ident["intervals"]
    assert kg["half_width"] < 0.3 and abs(kg["value"] - TRUTH["gains.kappa_g"]) < 0.01
    assert kf["half_width"] > kf["hi"] - kf["lo"]  # over 0.3 s kappa_f is barely identified: cut to the box
    assert all(abs(t["residual"]) < 0.1 for t in rep["targets"])
    # The reported fits are the runs' objectives at the fitted numbers (an independent run).
    s = jaxtvfc.simulate(sc, S.seeds_keys(0, 1)[0], params=C.apply_free(sc.params, free, jnp.asarray(rep["best"]["theta"])))
    fitted = {t["label"].split(":")[1]: t["fitted"] for t in rep["targets"]}
    assert fitted["rbar_exp"] == pytest.approx(float(s.summary.modified_restoration), rel=1e-9)
    assert fitted["restoration_window"] == pytest.approx(float(s.summary.restoration_window), rel=1e-9)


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
