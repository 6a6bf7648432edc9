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
