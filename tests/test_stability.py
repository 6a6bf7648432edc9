"""Stability metrics in-jit (issue 23): ``growth_rate``, ``growth_rate_se``, ``peak_error``, ``unstable``.

The unstable attack ``x_hat = x - c_a xi`` makes the attacked agent's error grow at
``sigma (kappa_g c_a - 1)`` (NOTES item 1; the paper's Lyapunov derivative). The fitted exponent
must match it across a grid of (kappa_g, c_a), within the fit's stated error: ``3 growth_rate_se``
plus the discretisation error of the explicit step, ``dt lambda^2`` (the exact discrete exponent
of ``x_{k+1} = (1 + dt lambda) x_k`` is ``ln(1 + dt lambda)/dt = lambda - dt lambda^2/2 + ...``).
Stable cells (``kappa_g c_a < 1``) must fit no growth and be flagged stable, and the numbers must
not depend on the horizon once it covers the growth.
"""

from __future__ import annotations

import jax.random as jr
import numpy as np
import pytest

import jaxtvfc
from jaxtvfc import engine
from jaxtvfc.scenario import build_scenario, read_toml

GRID = [(2.0, 1.0), (2.0, 0.8), (1.0, 1.5), (1.5, 2.0), (0.5, 1.0), (1.0, 0.5), (0.8, 1.0)]


def _scenario(duration: float):
    spec, _ = read_toml(jaxtvfc.io.scenario_file("studies/base_unstable.toml"))
    spec["scenario"]["duration"] = duration
    return build_scenario(spec)


def _grid_params(sc):
    ps = []
    for kg, ca in GRID:
        ps.append(jaxtvfc.with_params(sc, kappa_g=kg, attack_ca=sc.params.attack_ca * 0 + ca).params)
    return engine.stack_params(ps)


@pytest.fixture(scope="module")
def runs():
    out = {}
    for T in (30.0, 40.0):
        sc = _scenario(T)
        out[T] = (sc, engine.run(sc.config, _grid_params(sc), jr.key(0), noise="independent", engine="vmap").summary)
    return out


@pytest.mark.slow  # 21 s in the measured default run: out of the few-minute suite
def test_exponent_matches_theory_across_grid(runs):
    sc, s = runs[40.0]
    sigma = float(np.asarray(sc.params.sigma).reshape(-1)[0])
    dt = sc.config.dt
    rate = np.asarray(s.growth_rate)
    se = np.asarray(s.growth_rate_se)
    for b, (kg, ca) in enumerate(GRID):
        lam = sigma * (kg * ca - 1.0)
        if lam > 0:
            tol = 3.0 * se[b] + dt * lam * lam
            assert abs(rate[b] - lam) <= tol, (kg, ca, rate[b], lam, tol)
            assert bool(s.unstable[b])
            assert s.growth_points[b] >= 10
            assert s.peak_error[b] > 1.0
        else:
            assert abs(rate[b]) <= float(sc.params.growth_tol), (kg, ca, rate[b])
            assert not bool(s.unstable[b])
            assert s.peak_error[b] < float(sc.params.growth_floor)


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_exponent_does_not_depend_on_the_horizon(runs):
    (sc, a), (_, b) = runs[30.0], runs[40.0]
    # Cells whose error left the fit band (above the ceiling) within 20 s of the onset: more
    # horizon adds no point to their fit.
    grew = np.asarray(a.peak_error) > float(sc.params.growth_ceiling)
    assert grew.sum() >= 2
    np.testing.assert_allclose(np.asarray(a.growth_rate)[grew], np.asarray(b.growth_rate)[grew], rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(a.unstable), np.asarray(b.unstable))


@pytest.mark.slow  # two compiles of the closed loop (soa, vmap); tests/test_soa.py covers every field cheaply
def test_engines_compute_stability_identically():
    sc = _scenario(14.0)
    p = _grid_params(sc)
    a = engine.run(sc.config, p, jr.key(3), noise="independent", engine="soa").summary
    b = engine.run(sc.config, p, jr.key(3), noise="independent", engine="vmap").summary
    for f in ("growth_rate", "growth_rate_se", "growth_points", "unstable", "peak_error"):
        np.testing.assert_allclose(np.asarray(getattr(a, f), float), np.asarray(getattr(b, f), float),
                                   rtol=1e-9, atol=1e-12, err_msg=f)
    assert np.any(np.asarray(a.unstable))
