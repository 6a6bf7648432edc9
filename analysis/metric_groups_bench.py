"""What the metric groups cost: the headline sweep kernel with three metric lists, side by side.

The kernel ``jaxtvfc sweep`` runs for the ``cl_gain`` group of ``sweeps/studies/strength_x_gain.toml``
(float64, common noise, the shared numbers baked in, the chunk size the sweep picks), its numeric
axes scaled to ``--points`` points each, run for ``--steps`` steps (``engine.Record(n_steps=...)``)
with the metric groups of

* ``paper``: the paper's three metrics (``restoration``, ``time_to_recover``, ``min_index``);
* ``default``: the study's list (it names none: :data:`jaxtvfc.sweep.spec.DEFAULT_METRICS`);
* ``all``: every group (what ``jaxtvfc run`` and the Python API compute by default);

each plus the table's flags (:data:`jaxtvfc.sweep.store.ALWAYS`), as the sweep asks. One process:
the three compile in turn (compile seconds from ``jax.monitoring``), twice: in this order and,
after ``jax.clear_caches()``, in the reverse one (the first compile of a process pays one-time
costs; the compile time reported is the mean of the two); then the three run in turn ``--reps``
times (interleaved, so a change of the machine's load hits all three alike); the rate is the
median over the repetitions. Also printed: the running-summary elements each variant
carries per step (``init_metrics`` of the selection). Usage::

    python analysis/metric_groups_bench.py [--points 48] [--steps 300] [--reps 5] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=48, help="points per numeric axis (shipped grid: 8)")
    ap.add_argument("--steps", type=int, default=300, help="steps per run")
    ap.add_argument("--reps", type=int, default=5, help="timed repetitions of each selection")
    ap.add_argument("--out", default=None, help="write the numbers as JSON here")
    a = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.random as jr

    from jaxtvfc import engine, metrics, stability
    from jaxtvfc.resources import memory_budget
    from jaxtvfc.sweep import run as sweep_run
    import jaxtvfc.sweep as sweep_spec
    from jaxtvfc.sweep import store

    from jaxtvfc.analysis import bench

    spec, pl = bench.workload_plan(points=a.points, modes=[bench.HEADLINE_MODE])
    g = bench.headline_group(pl)
    K = min(sweep_run.choose_chunk_size(pl, memory_budget()), g.size)
    p = bench.chunk_params(g, K)
    key = jr.key(0)
    lists = {"paper": ("restoration", "time_to_recover", "min_index"), "default": sweep_spec.DEFAULT_METRICS,
             "all": sweep_spec.METRICS}
    sels = {name: metrics.groups_for(tuple(m) + store.ALWAYS, stability.SWEEP_COLUMNS) for name, m in lists.items()}
    kind = engine.choose_engine(g.config, work=float(g.size) * g.config.n_agents * g.config.n_steps)

    def run(sel):
        s = engine.run(g.config, p, key, vary=g.varying, noise=spec.noise,
                       engine=engine.Engine(kind, bake_shared=True), chunks=engine.Chunks(K),
                       record=engine.Record(n_steps=a.steps), metric_groups=sel).summary
        return s

    out = dict(workload=dict(spec=bench.SPEC, group=bench.HEADLINE_MODE, variants=K, N=g.config.n_agents,
                             steps=a.steps, engine=kind, noise=spec.noise, dtype="float64",
                             devices=len(jax.local_devices()), reps=a.reps),
               machine=dict(load_before=list(np.round(_load(), 2))), rows={})
    results = {}
    for name, sel in sels.items():
        one = jax.eval_shape(lambda q: metrics.init_metrics(g.config, q, sel),
                             jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), p))
        carried = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(one))
        out["rows"][name] = dict(groups=list(sel), compiles_s=[], carried_elements=carried, walls=[])
    for order in (list(sels), list(sels)[::-1]):
        jax.clear_caches()
        for name in order:
            _, wall, comp = bench.timed(lambda sel=sels[name]: run(sel))
            out["rows"][name]["compiles_s"].append(comp)
    for r in out["rows"].values():
        r["compile_s"] = statistics.mean(r["compiles_s"])
    for _ in range(a.reps):
        for name, sel in sels.items():
            t0 = time.perf_counter()
            results[name] = run(sel)
            out["rows"][name]["walls"].append(time.perf_counter() - t0)
    for name in sels:
        r = out["rows"][name]
        w = statistics.median(r["walls"])
        r["wall_s"] = w
        r["agent_steps_per_s"] = K * g.config.n_agents * a.steps / w
        r["variants_per_s"] = K / w
    base = out["rows"]["all"]
    for name, r in out["rows"].items():
        r["rate_vs_all"] = r["agent_steps_per_s"] / base["agent_steps_per_s"]
        r["compile_vs_all"] = r["compile_s"] / base["compile_s"]
    _check_same(metrics, sels, results)
    out["machine"]["load_after"] = list(np.round(_load(), 2))
    _print(out)
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(out, fh, indent=1)
    return out


def _check_same(metrics, sels: dict, results: dict) -> None:
    """The computed fields agree bit for bit across the selections (the shared ones)."""
    for name, sel in sels.items():
        for f in metrics.computed_fields(sel):
            x, y = np.asarray(getattr(results[name], f)), np.asarray(getattr(results["all"], f))
            assert x.tobytes() == y.tobytes(), (name, f)


def _print(out: dict) -> None:
    for name, r in out["rows"].items():
        print(f"{name:8s} groups={','.join(r['groups']):45s} carried={r['carried_elements']:4d} "
              f"compile={r['compile_s']:6.2f} s ({', '.join(f'{c:.1f}' for c in r['compiles_s'])})  rate={r['agent_steps_per_s']:.3e} agent-steps/s "
              f"(x{r['rate_vs_all']:.2f} of all; walls {', '.join(f'{w:.2f}' for w in r['walls'])} s)")
    print(f"load average before {out['machine']['load_before']}, after {out['machine']['load_after']}")


def _load():
    import os

    return os.getloadavg()


if __name__ == "__main__":
    main()
