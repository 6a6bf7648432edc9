"""Gradient-based attack-strength sensitivity: d R_s / d(delta, |Delta|, c_a) across attack strengths.

Run: ``python examples/sensitivity.py``. Uses ``jax.vmap(jax.grad(...))`` over the windowed
restoration ``int_W (1 - I) dt`` (smooth in the attack numbers), noise on, one compiled kernel.
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import jax.random as jr  # noqa: E402
import numpy as np  # noqa: E402

import jaxtvfc  # noqa: E402

sc = jaxtvfc.make_scenario(
    scenario=dict(duration=30.0, mode="none", record_every=0),
    attack=[dict(agent=1, kind="custom", delta=1.0, bias=[-1.0, -1.0], c_a=0.1, t_start=15.0, t_end=25.0)],
    metrics=dict(window=[15.0, 30.0]),
)
cfg, p0 = sc.config, sc.params
key = jr.key(0)


def restoration(scale, bias_gain, ca):
    p = p0._replace(
        attack_scale=p0.attack_scale.at[0].set(scale),
        attack_bias=p0.attack_bias.at[0].multiply(bias_gain),
        attack_ca=p0.attack_ca.at[0].set(ca),
    )
    return jaxtvfc.simulate_one(cfg, p, key, 0).summary.restoration_window


grad_fn = jax.jit(jax.vmap(jax.value_and_grad(restoration, argnums=(0, 1, 2))))
scales = jnp.linspace(0.8, 2.0, 7)
(vals, (d_scale, d_bias, d_ca)) = grad_fn(scales, jnp.ones_like(scales), jnp.full_like(scales, 0.1))
print(f"{'delta':>6} {'R_s(W)':>9} {'dR/d delta':>11} {'dR/d|Delta|':>12} {'dR/dc_a':>9}")
for row in zip(*(np.asarray(a) for a in (scales, vals, d_scale, d_bias, d_ca))):
    print("{:6.2f} {:9.4f} {:11.4f} {:12.4f} {:9.4f}".format(*row))
