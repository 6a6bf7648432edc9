"""float32 vs float64: the same run (same noise draws) in both precisions agrees.

Default suite: one tiny member (3-D, cl_gain, general filter, realism: every branch of the step)
in both dtypes on pre-drawn standard normals cast to each (``tests.helpers.run_kernel``, the
kernels the NumPy-oracle tests compile), every decision identical and every number within
float32 accuracy. Slow: the README's statement on the paper's 2-D and 3-D scenarios (2,000
steps: round-off accumulates over a horizon, which is what it is about).
"""

import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
import pytest

import jaxtvfc
from tests import tiny
from tests.helpers import run_kernel
from tests.reference import closed_loop_np as ref

TOL_INDEX = 2e-3  # f32 vs f64 index agreement (absolute) on the paper's scenarios, stated in the README


def _f32(params):
    return jtu.tree_map(lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, params)


def test_float32_agrees_with_float64_on_a_tiny_member():
    """Every recorded number and summary within float32 accuracy, every decision (GPS accepted,
    alarms, detections, recovery) identical."""
    sc = tiny.scenario("3d_cl_gen_real")
    p = sc.params
    # Onsets on the step grid: k dt in float32 falls an ulp short of 0.05f (5 x 0.01f < 0.05f); the
    # attack and metric windows switch on step t_start / dt all the same (``jaxtvfc._linalg.reached``).
    assert np.float32(5) * np.float32(tiny.DT) < np.float32(0.05) and float(p.attack_t_start[0]) == 0.05
    noise = ref.standard_noise(sc.config, sc.config.n_steps, seed=0)
    o64 = run_kernel(sc.config, p, noise)
    o32 = run_kernel(sc.config, _f32(p), noise)
    assert o32["index"].dtype == np.float32 and o64["index"].dtype == np.float64
    tiny.exercised(sc._replace(params=p), o64)
    for field in ("accepted", "attack_active", "diverged"):
        np.testing.assert_array_equal(o32[field], o64[field], err_msg=field)
    np.testing.assert_array_equal(o32["kl"] >= float(p.chi), o64["kl"] >= float(p.chi))
    np.testing.assert_allclose(o32["index"], o64["index"], rtol=0, atol=1e-5)
    np.testing.assert_allclose(o32["kappa_g"], o64["kappa_g"], rtol=0, atol=1e-4)
    np.testing.assert_allclose(o32["beta"], o64["beta"], rtol=0, atol=1e-3)
    np.testing.assert_allclose(o32["kl"], o64["kl"], rtol=1e-2, atol=1e-2)
    for field in ("position", "estimate", "gps", "command", "xi"):
        np.testing.assert_allclose(o32[field], o64[field], rtol=1e-4, atol=1e-5, err_msg=field)
    s32, s64 = o32["summary"], o64["summary"]
    for field in ("detected", "recovered", "diverged", "unstable", "detection_delay", "growth_points"):
        np.testing.assert_array_equal(s32[field], s64[field], err_msg=field)
    for field in ("restoration", "min_index", "modified_restoration", "restoration_window", "mean_index_window",
                  "false_alarm_rate", "time_to_recover", "peak_error", "auc", "robustness", "irm", "dip_end"):
        np.testing.assert_allclose(s32[field], s64[field], rtol=1e-4, atol=1e-5, err_msg=field)


def _paper_like(dim):
    if dim == 2:
        return jaxtvfc.make_scenario(
            scenario=dict(duration=20.0, mode="cl_gain", record_every=1),
            attack=[
                dict(agent=1, kind="additive", bias=[-2.0, -2.0], t_start=5.0, t_end=10.0),
                dict(agent=4, kind="unstable", c_a=5.0, t_start=8.0, t_end=14.0),
            ],
            tuning=dict(t_tune=2.0),
            metrics=dict(window=[5.0, 20.0]),
        )
    return jaxtvfc.make_scenario(
        scenario=dict(dim=3, duration=20.0, mode="cl_gain", record_every=1),
        trajectory=dict(kind="stationary", center=[0.0, 0.0, 0.9]),
        formation=dict(size=0.5, z_wave_amp=0.15, z_wave_omega=0.05 * np.pi),
        gains=dict(kappa_g=0.8, kappa_f=0.4, sigma=0.05),
        index=dict(vartheta=20.0, alpha=3.0),
        estimator=dict(chi=4000.0),
        tuning=dict(kappa_g_max=0.4, t_tune=2.0),
        attack=[
            dict(agent=1, kind="additive", bias=[-1.5, -2.5, -1.0], t_start=5.0),
            dict(agent=4, kind="unstable", c_a=5.0, t_start=10.0),
        ],
        metrics=dict(window=[5.0, 20.0]),
    )


@pytest.mark.slow  # the README's claim on the paper's scenarios: 2,000 steps of accumulated round-off
@pytest.mark.parametrize("dim", [2, 3])
def test_float32_agrees_with_float64_on_the_paper_scenarios(dim):
    sc = _paper_like(dim)
    noise = ref.standard_noise(sc.config, sc.config.n_steps, seed=11)
    o64 = run_kernel(sc.config, sc.params, noise)
    o32 = run_kernel(sc.config, _f32(sc.params), noise)
    s32, s64 = o32["summary"], o64["summary"]
    np.testing.assert_allclose(o32["index"], o64["index"], atol=TOL_INDEX)
    assert float(s32["modified_restoration"]) == pytest.approx(float(s64["modified_restoration"]), abs=TOL_INDEX)
    assert float(s32["min_index"]) == pytest.approx(float(s64["min_index"]), abs=TOL_INDEX)
    np.testing.assert_array_equal(s32["detected"], s64["detected"])
    np.testing.assert_allclose(o32["kappa_g"], o64["kappa_g"], atol=1e-2)
    # The attacked agents are detected at the same step in both precisions.
    np.testing.assert_allclose(s32["detection_delay"], s64["detection_delay"], atol=1e-6)
