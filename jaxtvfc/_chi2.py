r"""Exact chi-square tail probabilities and quantiles for integer degrees of freedom (host side).

The detectors' thresholds come from a false-alarm probability :math:`\alpha` through the
chi-square quantile :math:`\tau = F^{-1}_{\chi^2_k}(1 - \alpha)` (:mod:`jaxtvfc.detector`). scipy
is only a development dependency, so the quantile is computed here, exactly (to rounding), from
the closed forms of the regularized upper incomplete gamma function :math:`Q(k/2, x/2)` for
integer k (Abramowitz & Stegun 26.4.4-26.4.5):

.. math:: k \text{ even}:\ Q = e^{-x/2}\sum_{i=0}^{k/2-1}\frac{(x/2)^i}{i!},\qquad
          k \text{ odd}:\ Q = \mathrm{erfc}\sqrt{x/2} + e^{-x/2}\sum_{i=1}^{(k-1)/2}
          \frac{(x/2)^{i-1/2}}{\Gamma(i+1/2)},

summed in log space (no under/overflow for large k or x), and inverted by bisection (the survival
function is strictly decreasing). Wilson-Hilferty would be an approximation; this is not.
"""

from __future__ import annotations

import math

__all__ = ["chi2_sf", "chi2_isf"]


def chi2_sf(x: float, k: int) -> float:
    """:math:`P(\\chi^2_k > x)` for integer ``k >= 1``."""
    if k < 1 or int(k) != k:
        raise ValueError(f"chi2_sf: integer dof >= 1 needed, got {k!r}")
    k = int(k)
    if x <= 0:
        return 1.0
    h = 0.5 * x
    if k % 2 == 0:
        logs = [i * math.log(h) - h - math.lgamma(i + 1) for i in range(k // 2)]
        head = 0.0
    else:
        logs = [(i - 0.5) * math.log(h) - h - math.lgamma(i + 0.5) for i in range(1, (k - 1) // 2 + 1)]
        head = math.erfc(math.sqrt(h))
    return min(1.0, head + math.fsum(math.exp(v) for v in logs))


def chi2_isf(alpha: float, k: int) -> float:
    """The upper quantile :math:`x` with :math:`P(\\chi^2_k > x) = \\alpha`, ``0 < alpha < 1``."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"chi2_isf: alpha must lie in (0, 1), got {alpha!r}")
    lo, hi = 0.0, max(1.0, float(k))
    while chi2_sf(hi, k) > alpha:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if chi2_sf(mid, k) > alpha:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
