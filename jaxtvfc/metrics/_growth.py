r"""The ``growth`` group: the stability exponents. The exact exponent these fits measure is :mod:`jaxtvfc.stability`'s
(the engine's sampled-data loop; :math:`\sigma(\kappa_g c_a - 1)` only for :math:`\delta = 1`, Sec.
III-B's Lyapunov derivative, NOTES item 1). With :math:`e_k = \max_i\|\tilde x_i(t_k)\|` the largest true
tracking error, a step is *in the band* when it is inside an attack window (some agent attacked), the run
has not diverged, and ``growth_floor`` :math:`\le e_k \le c` with :math:`c = \min(` ``growth_ceiling``,
``divergence_bound``, :math:`10^{12})`. The band is cut into :data:`GROWTH_LEVELS` levels of equal
width in :math:`\ln e`; each level carries its own regression sums of :math:`y = \ln e` on
:math:`s = t - t_a` (memory does not grow with the horizon). At the end:

* **the fit set** is the levels within :data:`GROWTH_FIT_DECADES` decades below the top of the highest
  level the run reached. The forced transient is what keeps the early error off the asymptotic
  exponential: an attack's forcing :math:`(\delta - 1)h + \Delta + r(t - t_s)` (see
  :mod:`jaxtvfc.stability`) drives a bounded response of the size of the attack (metres in the
  studies), and slower modes decay relative to the dominant one as the error grows. Fitting only the
  top three decades of a run that reaches the default ceiling (1e6 m) keeps every point at >= 1e3 m,
  where a metre-sized forced response is <= 1e-3 of the error (reasoning). Measured on the study base
  (seed 0, U-hybrid, Delta = [-2, -2]): +0.008..+0.03 % off the exact exponent, against +7.8..+13.6 %
  with the earlier whole band [0.05, 1e4] m (docs/metrics.md; the U-hybrid map in
  ``results/studies/REPORT.md``);
* ``growth_rate`` :math:`\hat\lambda = S_{sy}/S_{ss}` over the fit set (1/s; NaN with fewer than 3 points),
  ``growth_points`` its n;
* ``growth_rate_se``: the *batch-means* error of :math:`\hat\lambda`. The levels are consecutive
  stretches of the trajectory; a level's slope :math:`b_j` is the mean of :math:`d\ln e/dt` over its
  stretch, and over equal-width levels the fit is close to the mean of the :math:`b_j`, so
  :math:`\mathrm{se} = \mathrm{sd}(b_j)/\sqrt m` over the :math:`m` fitted levels with >= 3 points
  (NaN with m < 2). Unlike the iid least-squares error it sees the serial correlation of the steps and
  any curvature left in the band;
* ``growth_rate_lo`` :math:`\hat\lambda - t_{0.975, m-1}\,\mathrm{se}` (the lower 95 % bound) and
  ``unstable`` :math:`=` ``growth_rate_lo`` :math:`>` ``growth_tol`` (default 0): a test, False where
  nothing was fitted;
* ``growth_detect`` the detection floor (1/s): the smallest exponent that, from the error at the
  first onset :math:`e(t_a)`, fills two levels (the least a batch-means interval needs) by the end of
  the run, :math:`\ln(\text{floor}\cdot r^2/e(t_a))/(T - t_a)`, :math:`r` the level ratio (0 when
  the error starts above it). Slower growth cannot be called unstable by this run;
* ``peak_error`` :math:`\max_{t\ge t_a} e` (m).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxtvfc._linalg import safe_norm
from jaxtvfc._types import Array, Float, Scalar
from jaxtvfc.config import Config, Params
from jaxtvfc.metrics._common import Group, StepInputs, attack_onset

__all__ = ["GROWTH", "GROWTH_CEILING_MAX", "GROWTH_FIT_DECADES", "GROWTH_LEVELS", "GROWTH_NAN"]

GROWTH_NAN = ("growth_rate", "growth_rate_se", "growth_rate_lo", "growth_detect")
"""The Summary fields that are NaN where nothing was fitted (every other computed field is finite)."""
GROWTH_LEVELS = 16
"""Levels of equal width in ln e between ``growth_floor`` and the ceiling (module docstring)."""
GROWTH_FIT_DECADES = 3.0
"""The fit set: the levels within this many decades below the top of the highest level reached."""
GROWTH_CEILING_MAX = 1e12
"""The band's ceiling is capped here (float64 keeps every digit of x - h far below 1e15)."""



def _t975() -> tuple:
    # Student's t 0.975 quantiles for 1..GROWTH_LEVELS - 1 degrees of freedom (scipy.stats.t.ppf).
    from scipy import stats

    return tuple(float(stats.t.ppf(0.975, df)) for df in range(1, GROWTH_LEVELS))


_T975 = _t975()

class GrowthState(NamedTuple):
    """Regression sums of y = ln e per level of the band (s = t - t_a), e at the onset, the peak."""

    g_n: Float[Array, " levels"]
    g_s: Float[Array, " levels"]
    g_ss: Float[Array, " levels"]
    g_y: Float[Array, " levels"]
    g_sy: Float[Array, " levels"]
    g_yy: Float[Array, " levels"]
    g_e0: Scalar
    peak_error: Scalar


def _growth_init(cfg: Config, params: Params) -> GrowthState:
    dt = params.kappa_f.dtype
    z = jnp.zeros((), dt)
    zl = jnp.zeros((GROWTH_LEVELS,), dt)
    return GrowthState(g_n=zl, g_s=zl, g_ss=zl, g_y=zl, g_sy=zl, g_yy=zl, g_e0=z, peak_error=z)


def _growth_step(cfg: Config, params: Params, m: GrowthState, s: StepInputs) -> GrowthState:
    dtype, t, dt = s.index.dtype, s.t, s.dt
    e = jnp.max(safe_norm(s.x_tilde))
    lo_ln, width = _growth_levels(params)
    fit = (jnp.any(s.active > 0) & ~s.diverged & (e >= params.growth_floor)
           & (e <= jnp.exp(lo_ln + GROWTH_LEVELS * width)))
    y = jnp.log(jnp.where(fit, e, 1.0))
    level = jnp.clip(jnp.floor((y - lo_ln) / width), 0, GROWTH_LEVELS - 1)
    t_a = attack_onset(params)
    sr = t - t_a
    w = (fit & (jnp.arange(GROWTH_LEVELS, dtype=dtype) == level)).astype(dtype)
    onset_step = s.after & (t - dt < t_a)
    return GrowthState(
        g_n=m.g_n + w,
        g_s=m.g_s + w * sr,
        g_ss=m.g_ss + w * sr * sr,
        g_y=m.g_y + w * y,
        g_sy=m.g_sy + w * sr * y,
        g_yy=m.g_yy + w * y * y,
        g_e0=jnp.where(onset_step, e, m.g_e0),
        peak_error=jnp.where(s.after & ~s.diverged, jnp.maximum(m.peak_error, e), m.peak_error),
    )


def _growth_levels(params: Params):
    """``(ln floor, level width in ln e)`` of the stability band (module docstring)."""
    ceiling = jnp.minimum(jnp.minimum(params.growth_ceiling, params.divergence_bound), GROWTH_CEILING_MAX)
    lo_ln = jnp.log(params.growth_floor)
    width = jnp.maximum(jnp.log(ceiling) - lo_ln, 1e-12) / GROWTH_LEVELS
    return lo_ln, width


def _slope(n, s, ss, y, sy):
    """Least-squares slope of y on s from raw sums (centred: S_ss = sum s^2 - (sum s)^2/n), NaN with
    fewer than 3 points or no spread."""
    ok = n >= 3.0
    n_safe = jnp.where(ok, n, 3.0)
    sss = ss - s * s / n_safe
    ssy = sy - s * y / n_safe
    good = ok & (sss > 0)
    return jnp.where(good, ssy / jnp.where(good, sss, 1.0), jnp.nan), good


def _growth_fit(cfg: Config, params: Params, m: GrowthState, n_steps: int) -> dict:
    r"""``growth_rate`` and its batch-means interval from the per-level sums (module docstring)."""
    dtype = m.g_n.dtype
    lo_ln, width = _growth_levels(params)
    j = jnp.arange(GROWTH_LEVELS, dtype=dtype)
    reached = m.g_n > 0
    top = jnp.max(jnp.where(reached, j, -1.0))
    span = jnp.ceil(GROWTH_FIT_DECADES * jnp.log(10.0) / width - 1e-9)
    sel = reached & (j > top - span)
    sel_w = sel.astype(dtype)
    tot = [jnp.sum(sel_w * a) for a in (m.g_n, m.g_s, m.g_ss, m.g_y, m.g_sy)]
    rate, _ = _slope(*tot)
    b, good = _slope(m.g_n, m.g_s, m.g_ss, m.g_y, m.g_sy)
    use = sel & good
    k = jnp.sum(use.astype(dtype))
    b0 = jnp.where(use, b, 0.0)
    mean_b = jnp.sum(b0) / jnp.maximum(k, 1.0)
    var_b = jnp.sum(jnp.where(use, (b0 - mean_b) ** 2, 0.0)) / jnp.maximum(k - 1.0, 1.0)
    se = jnp.where(k >= 2.0, jnp.sqrt(var_b / jnp.maximum(k, 1.0)), jnp.nan)
    tq = jnp.asarray(_T975, dtype)[jnp.clip(k.astype(jnp.int32) - 2, 0, GROWTH_LEVELS - 2)]
    lo = jnp.where(k >= 2.0, rate - tq * se, jnp.nan)
    # Detection floor: the exponent that grows e(t_a) to the top of the second level by the end.
    t_a = attack_onset(params)
    left = n_steps * jnp.asarray(cfg.dt, dtype) - t_a
    need = lo_ln + 2.0 * width - jnp.log(jnp.maximum(m.g_e0, jnp.finfo(dtype).tiny))
    detect = jnp.where(left > 0, jnp.maximum(need, 0.0) / jnp.where(left > 0, left, 1.0), jnp.nan)
    return dict(rate=rate, se=se, lo=lo, detect=detect, n=tot[0])


def _growth_finalize(cfg: Config, params: Params, m: GrowthState, n_steps: int) -> dict:
    g = _growth_fit(cfg, params, m, n_steps)
    return dict(growth_rate=g["rate"], growth_rate_se=g["se"], growth_rate_lo=g["lo"], growth_detect=g["detect"],
                growth_points=g["n"], unstable=g["lo"] > params.growth_tol, peak_error=m.peak_error)


GROWTH = Group("growth", GROWTH_NAN + ("growth_points", "unstable", "peak_error"), ("core",), _growth_init,
               _growth_step, _growth_finalize, "the stability exponents: the growth fit of the largest error")
