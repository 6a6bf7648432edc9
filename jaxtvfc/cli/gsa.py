"""``jaxtvfc gsa``: global sensitivity, completed (issue 23): Morris screening or Sobol indices
with second order, the sample matrix and outputs saved in the run directory.

``jaxtvfc gsa SCENARIO.toml --vary KEY=LO:HI ... --method morris|sobol [--second-order]
[--seeds K] --out DIR`` writes ``DIR/gsa.json`` (the indices, SALib's key names), ``DIR/gsa.md``,
``DIR/samples.npz`` (``X``, ``Y``, names, bounds: re-analyse with SALib directly) and
``DIR/run_info.json`` (the command, wall time). The noise is averaged over ``--seeds`` draws
(common to every sample; default 1, one fixed draw): the indices are those of the seed-averaged
objective, not of the noise (:mod:`jaxtvfc.sensitivity.sobol`). ``jaxtvfc sobol`` is unchanged.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from jaxtvfc import io
from jaxtvfc.cli._common import enable_precision, load_scenario_doc

__all__ = ["GsaCommand"]


def _f(x) -> float:
    return float(x) if x is not None else float("nan")


class GsaCommand:
    """Morris screening or Sobol indices (first, total, second order) of an objective over scenario keys."""

    name = "gsa"

    @staticmethod
    def register_parser(sub):
        p = sub.add_parser(GsaCommand.name, help=GsaCommand.__doc__, description=__doc__)
        p.add_argument("scenario", help="scenario TOML file")
        p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="dotted overrides (values are TOML)")
        p.add_argument("--vary", action="append", required=True, metavar="KEY=LO:HI",
                       help="a scalar key and its uniform range (repeat)")
        p.add_argument("--method", choices=("morris", "sobol"), default="morris")
        p.add_argument("--second-order", action="store_true", help="sobol: also S2 (n (2D + 2) runs)")
        p.add_argument("--objective", default="restoration_window")
        p.add_argument("--n", type=int, default=64, help="sobol: SALib base sample size (a power of 2)")
        p.add_argument("--r", type=int, default=10, help="morris: trajectories")
        p.add_argument("--levels", type=int, default=4, help="morris: grid levels")
        p.add_argument("--seeds", type=int, default=1, help="noise draws averaged per sample")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--out", required=True, help="run directory")
        return p

    @staticmethod
    def run(args) -> int:
        enable_precision(args)
        import jax.random as jr
        import numpy as np

        from jaxtvfc.cli.calibrate import _bounds
        from jaxtvfc.errors import ScenarioError
        import jaxtvfc.sensitivity.sobol as G
        from jaxtvfc.sensitivity.derivatives import OBJECTIVES

        triples = _bounds(args.vary, "--vary")
        keys, bounds = [k for k, _, _ in triples], [[lo, hi] for _, lo, hi in triples]
        if args.objective not in OBJECTIVES:
            raise ScenarioError("--objective", f"unknown objective {args.objective!r}; allowed: {', '.join(OBJECTIVES)}")
        for flag in ("n", "r", "levels", "seeds"):
            if getattr(args, flag) < 1:
                raise ScenarioError(f"--{flag}", f"must be an integer >= 1, got {getattr(args, flag)}")
        doc, sc = load_scenario_doc(args.scenario, args.overrides)
        f, _ = G.scenario_model(doc, sc, keys, args.objective, jr.key(args.seed), seeds=args.seeds)
        problem = dict(num_vars=len(keys), names=keys, bounds=bounds)
        t0 = time.perf_counter()
        rows: list[dict[str, Any]] = []
        if args.method == "morris":
            Si, X, Y = G.morris_indices(problem, f, args.r, levels=args.levels, seed=args.seed)
            for j, k in enumerate(keys):
                rows.append(dict(key=k, bounds=bounds[j], mu=_f(Si["mu"][j]), mu_star=_f(Si["mu_star"][j]),
                                 sigma=_f(Si["sigma"][j]), mu_star_conf=_f(Si["mu_star_conf"][j])))
            lines = ["| key | range | mu* [95 % conf] | mu | sigma |", "|---|---|---|---|---|"]
            lines += [f"| `{r['key']}` | [{r['bounds'][0]:g}, {r['bounds'][1]:g}] | {r['mu_star']:.4g} ± "
                      f"{r['mu_star_conf']:.2g} | {r['mu']:.4g} | {r['sigma']:.4g} |" for r in rows]
            extra = {}
        else:
            Si, X, Y = G.sobol_indices(problem, f, args.n, seed=args.seed, second_order=args.second_order)
            for j, k in enumerate(keys):
                rows.append(dict(key=k, bounds=bounds[j], S1=_f(Si["S1"][j]), S1_conf=_f(Si["S1_conf"][j]),
                                 ST=_f(Si["ST"][j]), ST_conf=_f(Si["ST_conf"][j])))
            lines = ["| key | range | S1 [95 % conf] | ST [95 % conf] |", "|---|---|---|---|"]
            lines += [f"| `{r['key']}` | [{r['bounds'][0]:g}, {r['bounds'][1]:g}] | {r['S1']:.3f} ± {r['S1_conf']:.3f} | "
                      f"{r['ST']:.3f} ± {r['ST_conf']:.3f} |" for r in rows]
            extra = {}
            if args.second_order:
                S2 = np.asarray(Si["S2"], float)
                S2c = np.asarray(Si["S2_conf"], float)
                pairs: list[dict[str, Any]] = [dict(keys=[keys[i], keys[j]], S2=float(S2[i, j]), S2_conf=float(S2c[i, j]))
                         for i in range(len(keys)) for j in range(i + 1, len(keys))]
                extra = dict(S2=pairs)
                lines += ["", "| pair | S2 [95 % conf] |", "|---|---|"]
                lines += [f"| `{p['keys'][0]}` x `{p['keys'][1]}` | {p['S2']:.3f} ± {p['S2_conf']:.3f} |" for p in pairs]
        wall = time.perf_counter() - t0
        noise = (f"averaged over {args.seeds} noise draws" if args.seeds > 1 else "one fixed noise draw") + \
            " (common to every sample)"
        head = [f"# {args.method} indices of `{args.objective}` ({len(Y)} runs, {noise})", ""]
        text = "\n".join(head + lines) + "\n"
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        meta = dict(objective=args.objective, method=args.method, seeds=args.seeds, seed=args.seed,
                    second_order=bool(args.second_order), scenario=str(args.scenario), overrides=list(args.overrides))
        G.save_samples(out / "samples.npz", problem, X, Y, args.method, meta)
        io.atomic_write_text(out / "gsa.json", json.dumps(dict(**meta, runs=int(len(Y)), noise=noise, rows=rows,
                                                               **extra), indent=2) + "\n")
        io.atomic_write_text(out / "gsa.md", text)
        io.atomic_write_text(out / "run_info.json", json.dumps(dict(argv=sys.argv, wall_s=wall), indent=2) + "\n")
        print(text)
        return 0
