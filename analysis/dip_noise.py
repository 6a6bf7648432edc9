r"""The index's own fluctuation, the yardstick of the dip-significance gate.

``metrics.dip_min_depth`` (default 0.01) gates ``irm`` and ``recovery_rate``: a dip whose depth
``Q(t_d) - min Q`` is below it gets NaN. This measures how deep a "dip" the noise alone digs: the
paper's Figs. 9-12 scenario with every attack off, ``--seeds`` noise draws (common seeds 0..S-1 of
``jr.key(seed)``, every step recorded), and for every start step k0 in the fixed window
(``metrics.window``, [15, 40] s) and a span of L steps the fall ``I(k0) - min_{k0..k0+L} I``::

    python -m jaxtvfc.analysis.dip_noise [SCENARIO.toml] [--seeds 16]

prints, per span (0.1, 1, 3 and 10 s), the median, 99th percentile and maximum fall over all
starts and seeds, and the index's standard deviation over the window (mean over seeds).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

__all__ = ["falls", "main"]

SPANS_S = (0.1, 1.0, 3.0, 10.0)


def falls(path: str, seeds: int = 16, seed: int = 0) -> dict:
    """``{"sd": ..., "spans": {L_s: (median, p99, max)}}`` of the attack-free index of ``path``."""
    import jax
    import jax.numpy as jnp
    import jax.random as jr

    import jaxtvfc
    from jaxtvfc._simulate import simulate_one

    sc = jaxtvfc.load_scenario(path)
    cfg = sc.config
    p = sc.params._replace(attack_on=jnp.zeros_like(sc.params.attack_on))
    keys = jax.vmap(lambda d: jr.fold_in(jr.key(seed), d))(jnp.arange(seeds))
    run = jax.jit(jax.vmap(lambda k: simulate_one(cfg, p, k, record_every=1).trajectory.index))
    index = np.asarray(jax.device_get(run(keys)))  # (seeds, steps)
    k0, k1 = (int(round(float(w) / cfg.dt)) for w in np.asarray(p.window))
    out = {"sd": float(index[:, k0:k1].std(axis=1).mean()), "spans": {}}
    for span in SPANS_S:
        L = int(round(span / cfg.dt))
        starts = np.arange(k0, k1 - L)
        # the running minimum of the next L steps from every start, vectorised over starts
        win = np.lib.stride_tricks.sliding_window_view(index[:, k0:k1], L + 1, axis=1)
        fall = (index[:, starts][:, :, None] - win[:, : len(starts)]).max(axis=2)
        out["spans"][span] = (float(np.median(fall)), float(np.quantile(fall, 0.99)), float(fall.max()))
    return out


def main(argv=None) -> int:
    """Print the table (Markdown)."""
    ap = argparse.ArgumentParser(prog="python -m jaxtvfc.analysis.dip_noise", description=__doc__.split("\n")[0])
    ap.add_argument("scenario", nargs="?", default="sweeps/paper/sim_res_uhybrid_cl_gain.toml")
    ap.add_argument("--seeds", type=int, default=16)
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    r = falls(args.scenario, args.seeds)
    print(f"attack-free index of {args.scenario}, {args.seeds} seeds, window starts every step: "
          f"sd over the window {r['sd']:.2e}")
    print("\n| span (s) | median fall | 99th percentile | max |\n|---:|---:|---:|---:|")
    for span, (med, p99, mx) in r["spans"].items():
        print(f"| {span:g} | {med:.2e} | {p99:.2e} | {mx:.2e} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
