"""Table I under each reading of "resilient operation": gain tuning alone vs with CL feedback.

The paper calls its RO "CL-based gain tuning" (Sec. IV-C): kappa_g is tuned by the CL detector's
beta, but the text does not say whether the controller's global term then uses the raw GPS (our
mode ``gain``) or the CL estimate (mode ``cl_gain``, used by ``jaxtvfc paper``). This script runs
Table I's attacked Scenario-1 cases in both modes (and ``cl``) over 32 noise seeds.

Run: ``python examples/table1_modes.py``.
"""

import jax

jax.config.update("jax_enable_x64", True)

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import jaxtvfc  # noqa: E402
from jaxtvfc import engine, tables  # noqa: E402

ROOT = Path(__file__).resolve().parents[1] / "sweeps" / "paper"
SEEDS = 32
print(f"{'case':<28} {'mode':<8} {'Rbar_s^exp [%]':>16} {'95% CI':>18} {'min I':>7}")
for case, paper in (("exp_s1_additive_clgain", 8.48), ("exp_s1_add_unstable_clgain", 8.99)):
    base = jaxtvfc.load_scenario(ROOT / f"{case}.toml")
    for mode in ("gain", "cl", "cl_gain"):
        cfg = base.config.replace(mode=mode, record_every=0)
        res = engine.run_batch(cfg, engine.broadcast_params(base.params, SEEDS), seed=0)
        r = 100 * np.asarray(res.summary.modified_restoration)
        mean, lo, hi = tables.mean_interval(r)  # Student t, 95 %
        print(f"{case:<28} {mode:<8} {mean:16.3f} [{lo:7.3f}, {hi:7.3f}]"
              f" {np.asarray(res.summary.min_index).mean():7.4f}   (paper {paper} %)")
