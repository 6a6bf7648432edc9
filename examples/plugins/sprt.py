r"""Wald's repeated SPRT on the GPS innovation: a detector plug-in (``detector.kind = "sprt"``).

Under H0 the innovation of a matched filter is :math:`\nu \sim \mathcal N(0, S)`; under H1 (a
spoof) its spread is inflated, :math:`\nu \sim \mathcal N(0, \lambda S)`, :math:`\lambda > 1`. With
:math:`\epsilon = \nu^T S^{-1}\nu` (the NIS, dimension n) the log-likelihood ratio of one step is

.. math:: \ell_k = \tfrac12\,(1 - 1/\lambda)\,\epsilon_k - \tfrac n2 \ln\lambda,

and Wald's test accumulates :math:`L_k = L_{k-1} + \ell_k`, deciding H1 (alarm) at
:math:`L_k \ge A = \ln\frac{1-\beta}{\alpha}` and H0 at :math:`L_k \le B = \ln\frac{\beta}{1-\alpha}`;
the *repeated* test restarts at :math:`L = 0` after either decision (Wald 1945; the design error
rates :math:`\alpha, \beta` give the thresholds). The statistic is :math:`L_k` before the restart,
the threshold A.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxtvfc import extend


class SPRT:
    """Wald's repeated SPRT on the GPS innovation (variance inflation lambda under H1)."""

    name = "sprt"
    numbers = (
        extend.Number("sprt_lambda", 4.0, "variance inflation λ of the innovation under H1", lo=1.0, lo_open=True),
        extend.Number("sprt_alpha", 1e-3, "design false-alarm probability α (threshold A = ln((1-β)/α))",
                      lo=0.0, hi=0.5, lo_open=True, hi_open=True),
        extend.Number("sprt_beta", 0.1, "design missed-detection probability β (lower bound B = ln(β/(1-α)))",
                      lo=0.0, hi=0.5, lo_open=True, hi_open=True),
    )

    @staticmethod
    def init(cfg, p):
        return jnp.zeros((cfg.n_agents,), p.x0.dtype)  # L_0 = 0 per agent

    @staticmethod
    def step(cfg, p, state, inp):
        nu = inp.innovation  # s_GPS - x(k|k-1), (N, n)
        if cfg.isotropic_filter:  # the prior's information is 1/p per agent: S = p + r
            nis = jnp.sum(nu * nu, axis=-1) / (1.0 / inp.prior[1] + p.R_gps[0, 0])
        else:  # S = P^- + R (jnp.linalg: the soa engine does not cover it, so vmap runs this path)
            S = jnp.linalg.inv(inp.prior[1]) + p.R_gps[None]
            nis = jnp.einsum("ki,kij,kj->k", nu, jnp.linalg.inv(S), nu)
        lam = p.sprt_lambda
        llr = 0.5 * (1.0 - 1.0 / lam) * nis - 0.5 * cfg.dim * jnp.log(lam)
        stat = state + llr
        upper = SPRT.threshold(cfg, p)
        lower = jnp.log(p.sprt_beta / (1.0 - p.sprt_alpha))
        decided = (stat >= upper) | (stat <= lower)
        return jnp.where(decided, 0.0, stat), stat

    @staticmethod
    def threshold(cfg, p):
        return jnp.log((1.0 - p.sprt_beta) / p.sprt_alpha)

    @staticmethod
    def stealth(cfg, p, state, forms):
        """The stealthy attacker's inverse: L_{k-1} + c NIS - (n/2) ln λ = s A, c = (1 - 1/λ)/2,
        is the quadratic form NIS = mu^T S^-1 mu = (s A - L_{k-1} + (n/2) ln λ) / c."""
        lam = p.sprt_lambda
        c = 0.5 * (1.0 - 1.0 / lam)
        return forms.S_inv, (forms.target * SPRT.threshold(cfg, p) - state + 0.5 * cfg.dim * jnp.log(lam)) / c


extend.register(SPRT)
