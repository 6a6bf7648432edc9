"""Heavier checks (``pytest -m slow``): the paper's own scenario files at full length vs the NumPy
reference, on the same noise."""

from pathlib import Path

import numpy as np
import pytest

import jaxtvfc
from tests.helpers import assert_tree_allclose, run_kernel
from tests.reference import closed_loop_np as ref

PAPER = Path(__file__).resolve().parents[1] / "sweeps" / "paper"

pytestmark = pytest.mark.slow


def _check(sc, n_steps, seed, rtol):
    cfg, p = sc.config, sc.params
    noise = ref.standard_noise(cfg, n_steps, seed=seed)
    got = run_kernel(cfg, p, noise, n_steps)
    want = ref.run_reference(cfg, p, ref.noise_fn_from(noise), n_steps)
    assert_tree_allclose(
        {k: got[k] for k in ref.STEP_FIELDS}, {k: want[k] for k in ref.STEP_FIELDS},
        rtol=rtol, atol=1e-9, name="step",
    )
    assert_tree_allclose(
        {k: got["summary"][k] for k in ref.SUMMARY_FIELDS},
        {k: np.asarray(want["summary"][k]) for k in ref.SUMMARY_FIELDS},
        rtol=rtol, atol=1e-9, name="summary",
    )
    return got


def test_figs_9_12_cl_gain_full_length_matches_reference():
    """60 s of the Figs. 9-12 case (additive on 1, unstable on 4, cl_gain, twin), 6000 steps."""
    sc = jaxtvfc.load_scenario(PAPER / "sim_res_unstable_cl_gain.toml")
    got = _check(sc, sc.config.n_steps, seed=1, rtol=1e-7)
    assert not bool(got["summary"]["diverged"])
    assert np.asarray(got["summary"]["detected"])[[0, 3]].all()


def test_table1_realism_layer_matches_reference():
    """Table I's realism-on configuration (1/600 s, 120/100 Hz hold, 20 ms latency, lag, saturation)."""
    sc = jaxtvfc.load_scenario(PAPER / "exp_s1_add_unstable_clgain_real.toml")
    cfg = sc.config
    assert cfg.latency_steps > 0 and cfg.sense_every > 1 and cfg.command_every > 1
    start = float(np.min(np.asarray(sc.params.attack_t_start)))
    n_steps = int(round((start + 2.0) / cfg.dt))  # through the first attack's onset
    _check(sc, n_steps, seed=2, rtol=1e-7)
