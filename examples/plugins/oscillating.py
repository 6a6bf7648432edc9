r"""A slowly oscillating GPS spoof: an attack plug-in (``attack[q].kind = "oscillating"``).

Inside agent i's attack window the GPS reading is pulled along the diagonal by

.. math:: b_i(t) = A_i \sin\!\big(2\pi (t - t_{s,i}) / T_i\big)\, \tfrac{1}{\sqrt n}\mathbf 1 ,

(``osc_amplitude`` A in m, ``osc_period`` T in s): a bias that never grows, so a detector tuned
to steps and drifts sees a slow sway whose size sets its detectability. Outside the window the
reading is the true position (the library applies the window).
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxtvfc import extend


class Oscillating:
    """A slowly oscillating spoof A sin(2π (t - t_s)/T) along the diagonal."""

    name = "oscillating"
    numbers = (
        extend.Number("osc_amplitude", 0.0, "amplitude A of the sway", unit="m", lo=0.0),
        extend.Number("osc_period", 5.0, "period T of the sway", unit="s", lo=0.0, lo_open=True),
    )

    @staticmethod
    def init(cfg, p):
        return ()  # stateless: the sway is a function of time

    @staticmethod
    def step(cfg, p, state, inp):
        phase = 2.0 * jnp.pi * (inp.t - p.attack_t_start) / p.osc_period
        bias = p.osc_amplitude * jnp.sin(phase) / jnp.sqrt(float(cfg.dim))
        return state, inp.reading + bias[:, None]


extend.register(Oscillating)
