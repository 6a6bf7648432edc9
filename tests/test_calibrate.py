"""Calibration (issue 23): recover known numbers from targets the model itself generated.

A short 2-D scenario (mode ``none``, additive attack at 2 s, window [2, 6) s): targets are the
objectives at known ``gains.kappa_g`` and ``gains.kappa_f``; ``calibrate`` starts from a Sobol
design of the box and must land within its reported profile intervals of the truth, with small
residuals; the CLI writes the same report and refuses bad input with one ``ERROR:`` line.
"""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import cli
from jaxtvfc.scenario import build_scenario, read_toml
from jaxtvfc.sensitivity import calibrate as C
from jaxtvfc.sensitivity import derivatives as S

TRUTH = {"gains.kappa_g": 1.3, "gains.kappa_f": 2.2}
BOUNDS = {"gains.kappa_g": (0.5, 3.0), "gains.kappa_f": (0.8, 4.0)}
METRICS = ("rbar_exp", "mean_error", "soft_min_index")


def _doc(tmp_path=None):
    doc, _ = read_toml(jaxtvfc.io.scenario_file("studies/base_sim.toml"))
    doc["scenario"].update(duration=6.0, dt=0.02)
    doc["metrics"]["window"] = [2.0, 6.0]
    doc["attack"][0]["t_start"] = 2.0
    doc["formation"]["keyframes"] = [{"shape": "hexagon", "reach": 0.0}]
    return doc


@pytest.fixture(scope="module")
def problem():
    doc = _doc()
    sc = build_scenario(doc)
    free = [C.make_free(doc, sc.params, k, *BOUNDS[k]) for k in TRUTH]
    truth = jnp.asarray(list(TRUTH.values()))
    p = C.apply_free(sc.params, free, truth)
    vals = np.asarray(S.run_objectives(sc.config, p, S.seeds_keys(0, 1)[0]))
    targets = {m: float(vals[S.OBJECTIVES.index(m)]) for m in METRICS}
    return doc, sc, free, targets


@pytest.mark.slow  # 36 s in the measured default run: out of the few-minute suite
def test_recovers_known_numbers_within_reported_intervals(problem):
    doc, sc, free, targets = problem
    rows = [C.Row("short", sc.config, sc.params, doc, targets)]
    rep = C.calibrate(rows, free, starts=3, steps=60, lr=0.08, seeds=1, seed=0)
    assert rep["best"]["loss"] < 1e-2
    for iv, truth in zip(rep["identifiability"]["intervals"], TRUTH.values()):
        assert np.isfinite(iv["half_width"])
        assert iv["lo"] <= truth <= iv["hi"], (iv, truth)
        assert iv["half_width"] < 0.5 * (iv["hi"] - iv["lo"] + 2 * iv["half_width"])
    assert all(abs(t["residual"]) < 0.1 for t in rep["targets"])
    assert min(rep["identifiability"]["eigenvalues"]) > 0


@pytest.mark.slow  # 20 s in the measured default run: out of the few-minute suite
def test_cli_calibrate_writes_report_and_refuses_bad_input(problem, tmp_path, capsys):
    import tomli_w

    doc, _, _, targets = problem
    path = tmp_path / "short.toml"
    path.write_bytes(tomli_w.dumps(doc).encode())
    out = tmp_path / "cal"
    args = ["calibrate", str(path), "--target", f"rbar_exp={targets['rbar_exp']!r}",
            "--target", f"mean_error={targets['mean_error']!r}", "--free", "gains.kappa_g=0.5:3",
            "--starts", "2", "--steps", "3", "--out", str(out)]
    assert cli.main(args) == 0
    rep = json.loads((out / "calibration.json").read_text())
    assert [t["label"].split(":")[1] for t in rep["targets"]] == ["rbar_exp", "mean_error"]
    assert (out / "calibration.md").read_text().startswith("# Calibration")
    assert cli.main(["calibrate", str(path), "--target", "nope=1", "--free", "gains.kappa_g=0.5:3",
                     "--out", str(out)]) == 2
    assert cli.main(["calibrate", str(path), "--target", "rbar_exp=0.1", "--free", "gains.kappa_g=3:1",
                     "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "ERROR: --target" in err and "ERROR: --free" in err


@pytest.mark.slow  # 11 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("method", ["morris", "sobol"])
def test_gsa_saves_samples_that_reanalyse_to_the_same_indices(problem, tmp_path, method):
    import tomli_w
    from SALib.analyze import morris as morris_analyze
    from SALib.analyze import sobol as sobol_analyze

    doc = problem[0]
    path = tmp_path / "short.toml"
    path.write_bytes(tomli_w.dumps(doc).encode())
    out = tmp_path / method
    args = ["gsa", str(path), "--vary", "gains.kappa_g=0.5:3", "--vary", "gains.kappa_f=0.8:4", "--method", method,
            "--objective", "rbar_exp", "--out", str(out), "--r", "4", "--n", "8", "--seeds", "2"]
    if method == "sobol":
        args.append("--second-order")
    assert cli.main(args) == 0
    z = np.load(out / "samples.npz")
    rep = json.loads((out / "gsa.json").read_text())
    problem_d = dict(num_vars=2, names=list(z["names"]), bounds=z["bounds"].tolist())
    assert rep["noise"].startswith("averaged over 2")
    if method == "morris":
        assert z["X"].shape == (4 * 3, 2)
        si = morris_analyze.analyze(problem_d, z["X"], z["Y"], num_levels=4, seed=0)
        np.testing.assert_allclose([r["mu_star"] for r in rep["rows"]], si["mu_star"], rtol=1e-12)
        assert all(r["mu_star"] > 0 for r in rep["rows"])
    else:
        assert z["X"].shape == (8 * 6, 2)
        si = sobol_analyze.analyze(problem_d, z["Y"], calc_second_order=True, seed=0)
        np.testing.assert_allclose([r["ST"] for r in rep["rows"]], si["ST"], rtol=1e-12)
        assert rep["S2"][0]["keys"] == ["gains.kappa_g", "gains.kappa_f"]
        np.testing.assert_allclose(rep["S2"][0]["S2"], si["S2"][0, 1], rtol=1e-12)
