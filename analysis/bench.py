r"""``jaxtvfc bench``: throughput of the closed loop, side by side, and how close to the machine.

Writes ``REPORT.md``, ``throughput.csv`` and ``throughput.png`` under ``--out`` (default
``results/bench``) and prints the report. Everything is one run on one machine:

* **throughput** in agent-steps/s (variants x agents x steps / wall time, compile excluded and
  reported separately) of the full pipeline — noise on (independent per variant), EIF + KL
  detector + ``cl_gain`` + the attack-free twin, summary mode — for B x N x dtype; the kernel is
  :func:`jaxtvfc.batch.run_batch_fast`'s compiled chunk, run for ``n_steps`` steps (throughput is
  per step; a 6000-step run takes ``6000 / n_steps`` times as long);
* the same loop in the plain NumPy reference the tests use (:mod:`jaxtvfc.analysis.closed_loop_np`)
  and in :mod:`jaxtvfc.analysis.numpy_batched`, with ratios (and a check that both agree with the kernel);
* ablations of the kernel (noise modes, RNG implementation, twin off) = the profile of the step,
  plus an XLA profiler breakdown of the step's fusions;
* compile time per structure group and the no-recompile check across chunks;
* peak RSS of 1e4 and 1e5 variants in summary mode (fresh subprocesses);
* a roofline line: XLA ``cost_analysis()`` operations per agent-step vs a measured elementwise
  peak.

Float64 is enabled by the CLI before this module is imported; float32 rows cast the Params.
"""

from __future__ import annotations

import csv
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import jax.random as jr
import jax.tree_util as jtu
import numpy as np

import jaxtvfc
from jaxtvfc import batch

PRESETS = {
    "full": dict(Bs=(1, 100, 1000, 10000), Ns=(6, 24, 96), dtypes=("float64", "float32"),
                 target_s=0.6, min_steps=8, max_steps=2000, rss=(10_000, 100_000), rss_chunk=10_000,
                 np_plain_steps=300, np_batched=((6, 1000, 60), (6, 10000, 10), (24, 1000, 20), (96, 1000, 6)),
                 ablate=(6, 10000), profile=(6, 1000), roofline=(6, 1000)),
    "quick": dict(Bs=(1, 1000), Ns=(6,), dtypes=("float64", "float32"), target_s=0.3,
                  min_steps=8, max_steps=300, rss=(1_000, 10_000), rss_chunk=1_000,
                  np_plain_steps=100, np_batched=((6, 1000, 20),), ablate=None, profile=None,
                  roofline=None),
    "tiny": dict(Bs=(4,), Ns=(6,), dtypes=("float64", "float32"), target_s=0.05, min_steps=5,
                 max_steps=20, rss=None, rss_chunk=4, np_plain_steps=10, np_batched=((6, 4, 5),),
                 ablate=None, profile=None, roofline=None),
}

MODE = "cl_gain"


def _reference():
    """The plain NumPy reference of the closed loop (shipped, so the bench runs from a wheel)."""
    from jaxtvfc.analysis import closed_loop_np

    return closed_loop_np


def scenario(n_agents: int, twin: bool = True, noise: bool = True):
    """The benchmark scenario: N agents, full pipeline (cl_gain), an additive attack on agent 1."""
    dim = 2
    return jaxtvfc.make_scenario(
        scenario=dict(n_agents=n_agents, dim=dim, mode=MODE, duration=60.0, record_every=0,
                      reference_twin=twin, noise=noise),
        attack=[dict(agent=1, kind="additive", t_start=15.0, t_end=35.0, bias=[1.0, -1.0])],
    )


def _cast(params, dtype):
    return jtu.tree_map(lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, params)


def batch_params(sc, B: int, dtype, seed: int = 0, attack_only: bool = False):
    """B variants: attack bias and the global gain swept (everything else shared); with
    ``attack_only`` the attack bias alone (the twin is then shared under CRN)."""
    rng = np.random.default_rng(seed)
    p = _cast(sc.params, dtype)
    pb = batch.broadcast_params(p, B)
    N = sc.config.n_agents
    bias = rng.uniform(-2.0, 2.0, size=(B, N, 2)) * np.asarray(p.attack_on)[None, :, None]
    kg = rng.uniform(1.5, 2.5, size=(B, 1)) * np.ones((1, N))
    if attack_only:
        return pb._replace(attack_bias=jnp.asarray(bias, dtype))
    return pb._replace(attack_bias=jnp.asarray(bias, dtype), kappa_g=jnp.asarray(kg, dtype),
                       kappa_g_max=jnp.asarray(kg.max(axis=1), dtype))


def compile_chunk(cfg, pb, noise="independent", key=None, n_steps=100, unroll=1):
    """Lower and compile the fast chunk for batched Params ``pb``: (compiled, args, seconds)."""
    B = batch.batch_size(pb)
    vary = batch._varying_leaves(pb)
    draw = jaxtvfc.noise.drawn_channels(cfg, pb, vary, noise)
    if key is None:
        key = jr.key(0)
    if noise != "crn":  # the kernel takes one key per variant: fold_in(master, v)
        key = batch._variant_keys(key, jnp.uint32(0), B)
    args = (batch._to_soa(pb, vary), key, jnp.asarray(True))
    kw = dict(batch=B, vary=vary, noise=noise, draw=draw, n_steps=int(n_steps), unroll=unroll)
    t0 = time.perf_counter()
    compiled = batch._fast_chunk.lower(cfg, *args, **kw).compile()
    return compiled, args, time.perf_counter() - t0


def time_call(compiled, args, repeats: int = 2) -> float:
    """Best wall time of ``repeats`` calls after one warm-up call."""
    jax.block_until_ready(compiled(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def _steps_for(B, N, guess_rate, P):
    return int(np.clip(P["target_s"] * guess_rate / (B * N), P["min_steps"], P["max_steps"]))


def measure_grid(P, log):
    rows = []
    for dname in P["dtypes"]:
        dtype = jnp.dtype(dname)
        for N in P["Ns"]:
            sc = scenario(N)
            rate = 3e6 if dname == "float64" else 5e6
            for B in P["Bs"]:
                pb = batch_params(sc, B, dtype)
                steps = _steps_for(B, N, rate if B >= 100 else rate * B / 300, P)
                compiled, args, tc = compile_chunk(sc.config, pb, n_steps=steps)
                out = compiled(*args)
                wrong = {jtu.keystr(k): str(x.dtype) for k, x in jtu.tree_leaves_with_path(out)
                         if x.dtype not in (dtype, jnp.bool_)}
                if wrong:  # the report would label numbers with the wrong precision
                    raise RuntimeError(f"{dname} chunk returned leaves of another dtype: {wrong}")
                dt_out = str(out.restoration.dtype)
                wall = time_call(compiled, args, repeats=2 if B * N * steps < 5e6 else 1)
                thr = B * N * steps / wall
                if B >= 100:
                    rate = thr
                finite = bool(np.all(np.isfinite(np.asarray(out.restoration_window))))
                rows.append(dict(impl="jax", dtype=dname, N=N, B=B, n_steps=steps, wall_s=wall,
                                 agent_steps_per_s=thr, compile_s=tc, out_dtype=dt_out, finite=finite))
                log(f"  jax {dname} N={N:3d} B={B:6d} steps={steps:5d}: {thr:10.3g} agent-steps/s "
                    f"(compile {tc:.1f} s, out {dt_out})")
    return rows


def measure_numpy(P, log):
    ref = _reference()
    from jaxtvfc.analysis import numpy_batched

    rows, checks = [], {}
    # (a) plain NumPy reference: one scenario, time and agents looped in Python.
    sc = scenario(6)
    cfg, p = sc.config, sc.params
    T = P["np_plain_steps"]
    noise = ref.standard_noise(cfg, T, 0)
    t0 = time.perf_counter()
    ref.run_reference(cfg, p, ref.noise_fn_from(noise), n_steps=T)
    wall = time.perf_counter() - t0
    rows.append(dict(impl="numpy_plain", dtype="float64", N=6, B=1, n_steps=T, wall_s=wall,
                     agent_steps_per_s=6 * T / wall, compile_s=0.0, out_dtype="float64", finite=True))
    log(f"  numpy plain   N=  6 B=     1 steps={T}: {6 * T / wall:10.3g} agent-steps/s")
    # (b) batched NumPy.
    pdict = {k: np.asarray(v) for k, v in p._asdict().items()}
    for N, B, steps in P["np_batched"]:
        scN = scenario(N)
        pb = batch_params(scN, B, jnp.float64)
        pN = {k: np.asarray(v) for k, v in scN.params._asdict().items()}
        rng = np.random.default_rng(1)
        def noise_fn(k, N=N, B=B):
            return {c: rng.standard_normal((N, 2, B)) for c in ("gps", "vel", "rel", "relvel", "relres")}

        t0 = time.perf_counter()
        numpy_batched.run_batched(scN.config, pb, B, noise_fn,
                                  lambda t, c=scN.config, q=pN: ref.desired_motion(c, q, t), n_steps=steps)
        wall = time.perf_counter() - t0
        rows.append(dict(impl="numpy_batched", dtype="float64", N=N, B=B, n_steps=steps, wall_s=wall,
                         agent_steps_per_s=B * N * steps / wall, compile_s=0.0, out_dtype="float64",
                         finite=True))
        log(f"  numpy batched N={N:3d} B={B:6d} steps={steps}: {B * N * steps / wall:10.3g} agent-steps/s")
    # (c) agreement: batched NumPy and the plain reference vs the kernel, same noise (CRN).
    B, T2 = 3, 150
    pb = batch_params(sc, B, jnp.float64)
    key = jr.key(11)
    fast = batch.run_batch_fast(cfg, pb, key, noise="crn", n_steps=T2)
    draws = [jaxtvfc.noise.draw_noise(cfg, key, jnp.asarray(k, jnp.int32), jnp.float64)._asdict() for k in range(T2)]
    draws = [{a: np.asarray(b) for a, b in d.items()} for d in draws]
    nb = numpy_batched.run_batched(cfg, pb, B, lambda k: draws[k],
                                   lambda t: ref.desired_motion(cfg, pdict, t), n_steps=T2)
    checks["numpy_batched_vs_jax"] = max(
        float(np.max(np.abs(np.asarray(getattr(fast, f), float) - np.asarray(nb[f], float))))
        for f in fast._fields)
    p0 = jtu.tree_map(lambda x: x[0], pb)
    pr = ref.run_reference(cfg, p0, lambda k: draws[k], n_steps=T2)["summary"]
    checks["numpy_plain_vs_jax"] = max(
        float(np.max(np.abs(np.asarray(getattr(fast, f), float)[0] - np.asarray(pr[f], float))))
        for f in fast._fields)
    log(f"  agreement (max |diff| of summaries, {T2} steps, CRN noise): batched NumPy "
        f"{checks['numpy_batched_vs_jax']:.2e}, plain NumPy {checks['numpy_plain_vs_jax']:.2e}")
    return rows, checks


def measure_ablations(P, log):
    """Kernel variants at one size: what each part of the step costs."""
    if not P["ablate"]:
        return []
    N, B = P["ablate"]
    out = []
    cases = [
        ("independent noise (threefry), twin", dict(), "float64"),
        ("independent noise (rbg), twin", dict(key=jr.key(0, impl="rbg")), "float64"),
        ("independent noise (hash generator), twin", dict(noise="hash"), "float64"),
        ("CRN (one shared draw), twin", dict(noise="crn"), "float64"),
        ("noise off (cfg.noise=False), twin", dict(noise="crn", sc=dict(noise=False)), "float64"),
        ("independent noise, no twin", dict(sc=dict(twin=False)), "float64"),
        ("CRN, no twin", dict(noise="crn", sc=dict(twin=False)), "float64"),
        ("CRN, only attack numbers swept (one shared twin)", dict(noise="crn", attack_only=True), "float64"),
        ("independent noise (threefry), twin", dict(), "float32"),
        ("independent noise (hash generator), twin", dict(noise="hash"), "float32"),
        ("CRN (one shared draw), twin", dict(noise="crn"), "float32"),
        ("CRN, only attack numbers swept (one shared twin)", dict(noise="crn", attack_only=True), "float32"),
    ]
    for label, kw, dname in cases:
        sc = scenario(N, **kw.get("sc", {}))
        pb = batch_params(sc, B, jnp.dtype(dname), attack_only=kw.get("attack_only", False))
        steps = 20
        compiled, args, tc = compile_chunk(sc.config, pb, noise=kw.get("noise", "independent"),
                                           key=kw.get("key"), n_steps=steps)
        wall = time_call(compiled, args, repeats=1)
        thr = B * N * steps / wall
        out.append(dict(case=label, dtype=dname, N=N, B=B, n_steps=steps, agent_steps_per_s=thr,
                        ms_per_step=1e3 * wall / steps, compile_s=tc))
        log(f"  ablation {dname} {label:40s}: {thr:10.3g} agent-steps/s ({1e3 * wall / steps:.2f} ms/step)")
    return out


def profile_step(P, log):
    """XLA profiler: share of the step's time per fused kernel (one chunk call)."""
    if not P["profile"]:
        return []
    import collections
    import glob
    import shutil
    import tempfile

    N, B = P["profile"]
    sc = scenario(N)
    pb = batch_params(sc, B, jnp.float64)
    compiled, args, _ = compile_chunk(sc.config, pb, n_steps=50)
    jax.block_until_ready(compiled(*args))
    d = tempfile.mkdtemp()
    try:
        with jax.profiler.trace(d):
            jax.block_until_ready(compiled(*args))
        f = glob.glob(d + "/**/*.xplane.pb", recursive=True)[0]
        pd = jax.profiler.ProfileData.from_file(f)
        tot = collections.Counter()
        for plane in pd.planes:
            for line in plane.lines:
                if "XLAEigen" not in line.name and "XLAPjRt" not in line.name:
                    continue
                for ev in line.events:
                    if ev.name.startswith("ThunkExecutor") or ev.name.startswith("while"):
                        continue
                    tot[ev.name] += ev.duration_ns
    except Exception as err:  # profiler unavailable: report, do not fail the bench
        log(f"  profiler unavailable: {err}")
        return []
    finally:
        shutil.rmtree(d, ignore_errors=True)
    total = sum(tot.values()) or 1
    top = [dict(kernel=k, share=v / total, ms=v / 1e6) for k, v in tot.most_common(12)]
    for r in top[:6]:
        log(f"  profile {r['kernel'][:40]:40s} {100 * r['share']:5.1f} %")
    return top


def measure_peak(log):
    """This machine's measured limits for XLA elementwise code, per dtype.

    * ``ops``: XLA-counted operations per second of one fused elementwise loop, the better of a
      single dependent chain of 64 multiply-adds per element and 8 independent streams of 32
      multiply-adds (the latter keeps the FMA pipelines busy; the former is latency-bound);
    * ``bandwidth``: bytes per second of a streaming update ``x <- a x + b`` (one read, one write
      per element and step, scanned in place) for an array resident in the last-level cache
      (2 MiB) and one in DRAM (128 MiB);
    * ``normals``: standard normals per second of the kernel's generators (threefry + erf-inverse,
      the counter hash of ``noise="hash"``), drawn as the kernel draws them (one float32 block of
      the N = 6 scenario's normals per variant-step x 10^4 variants, one key per variant).
    """
    from jax import lax

    res = dict(ops={}, chain={}, streams={}, bandwidth={}, normals={})
    for dname in ("float64", "float32"):
        dtype = jnp.dtype(dname)
        a, b = jnp.asarray(1.0000001, dtype), jnp.asarray(1e-7, dtype)

        def chain(x, a, b):
            for _ in range(64):
                x = x * a + b
            return x

        def streams(xs, a, b):
            xs = list(xs)
            for _ in range(32):
                xs = [x * a + b for x in xs]
            return sum(xs[1:], xs[0])

        x = jnp.ones((1 << 16,), dtype)
        f = jax.jit(chain).lower(x, a, b).compile()
        res["chain"][dname] = f.cost_analysis()["flops"] / time_call(f, (x, a, b), 20)
        xs = tuple(jnp.full((1 << 15,), i + 1.0, dtype) for i in range(8))
        g = jax.jit(streams).lower(xs, a, b).compile()
        res["streams"][dname] = g.cost_analysis()["flops"] / time_call(g, (xs, a, b), 20)
        res["ops"][dname] = max(res["chain"][dname], res["streams"][dname])
        log(f"  elementwise peak {dname}: {res['ops'][dname] / 1e9:.2f} G XLA-ops/s "
            f"(dependent chain {res['chain'][dname] / 1e9:.2f}, 8 streams {res['streams'][dname] / 1e9:.2f})")
    for name, n in (("llc", 1 << 18), ("dram", 1 << 24)):
        steps = 20

        def stream(x):
            return lax.fori_loop(0, steps, lambda i, y: y * 1.0000001 + 1e-7, x)

        x = jnp.ones((n,), jnp.float64)
        h = jax.jit(stream).lower(x).compile()
        res["bandwidth"][name] = 2 * 8 * n * steps / time_call(h, (x,), 5)
        log(f"  stream bandwidth ({name}, {8 * n / 2**20:.0f} MiB): {res['bandwidth'][name] / 1e9:.1f} GB/s")
    size, B, steps = round(normals_per_agent_step(6) * 6), 10_000, 20
    shape = (size, B)
    keys = batch._variant_keys(jr.key(0), jnp.uint32(0), B)  # one key per variant, as the kernel
    gens = {
        "threefry": lambda k: jax.vmap(
            lambda kv: jaxtvfc.noise.standard_normal(jr.fold_in(kv, k), (size,), jnp.float32), out_axes=-1)(keys),
        "hash": lambda k: jax.vmap(
            lambda kv: jaxtvfc.noise.hash_normals(kv, k, (size,), jnp.float32), out_axes=-1)(keys),
    }
    for name, gen in gens.items():
        def draw(c, gen=gen):
            return lax.fori_loop(0, steps, lambda k, acc: acc + gen(k), c)

        c0 = jnp.zeros(shape, jnp.float32)
        h = jax.jit(draw).lower(c0).compile()
        res["normals"][name] = shape[0] * shape[1] * steps / time_call(h, (c0,), 5)
        log(f"  normals/s ({name}): {res['normals'][name]:.3g}")
    return res


_SHAPE_OPS = frozenset(
    """parameter constant bitcast get-tuple-element tuple broadcast slice fusion copy transpose
    concatenate iota reshape gather while conditional call dynamic-slice dynamic-update-slice
    custom-call pad""".split()
)


def hlo_inventory(hlo_text: str, per: int | float) -> dict:
    """Arithmetic of an optimized HLO module per ``per`` (agent-steps): element-ops by element type
    (``f64``, ``f32``, integer, predicate; data movement such as slices and broadcasts excluded) and
    the number of fused loops (kernels) in the module."""
    import re

    pat = re.compile(r"\s*(?:ROOT )?%[\w.\-]+ = (\w+)\[([\d,]*)\][^ ]* ([a-z][\w\-]*)\(")
    inv: dict = {}
    kernels = 0
    for line in hlo_text.splitlines():
        m = pat.match(line)
        if not m:
            continue
        dt, shp, op = m.groups()
        if op == "fusion":
            kernels += 1
        if op in _SHAPE_OPS:
            continue
        n = int(np.prod([int(v) for v in shp.split(",") if v])) if shp else 1
        kind = dt if dt in ("f64", "f32") else ("pred" if dt == "pred" else "int")
        inv[kind] = inv.get(kind, 0.0) + n / per
    return dict(ops=inv, kernels=kernels)


def measure_roofline(P, rows, peak, log):
    """Roofline of the compiled step: XLA ``cost_analysis()`` operations and bytes per agent-step
    (body counted once: the difference of unroll=2 and unroll=1), arithmetic intensity, and the
    attainable rate ``min(compute peak, intensity x bandwidth)`` against the measured limits."""
    if not P["roofline"]:
        return {}
    N, B = P["roofline"]
    sc = scenario(N)
    out = dict(N=N, B=B)
    for dname in ("float64", "float32"):
        pb = batch_params(sc, B, jnp.dtype(dname))
        c1, _, _ = compile_chunk(sc.config, pb, n_steps=10, unroll=1)
        c2, _, _ = compile_chunk(sc.config, pb, n_steps=10, unroll=2)
        f1, f2 = c1.cost_analysis()["flops"], c2.cost_analysis()["flops"]
        b1, b2 = c1.cost_analysis()["bytes accessed"], c2.cost_analysis()["bytes accessed"]
        ops = ((f2 - f1) if f2 > f1 else f1) / (B * N)
        bytes_ = ((b2 - b1) if b2 > b1 else b1) / (B * N)
        inv = hlo_inventory(c1.as_text(), B * N)
        r = dict(ops_per_agent_step=ops, bytes_per_agent_step=bytes_, intensity=ops / bytes_,
                 inventory=inv["ops"], kernels=inv["kernels"])
        cand = [x for x in rows if x["impl"] == "jax" and x["dtype"] == dname and x["N"] == N]
        if cand:
            best = max(cand, key=lambda x: x["B"])
            rate = best["agent_steps_per_s"]
            bw = peak["bandwidth"]["llc"]
            roof = min(peak["ops"][dname], r["intensity"] * bw)
            achieved = ops * rate
            r.update(B_rate=best["B"], rate=rate, achieved_ops_per_s=achieved,
                     achieved_bytes_per_s=bytes_ * rate, attainable_ops_per_s=roof,
                     fraction=achieved / roof, fraction_compute=achieved / peak["ops"][dname],
                     bound="memory" if r["intensity"] * bw < peak["ops"][dname] else "compute",
                     attainable_rate=roof / ops)
            log(f"  roofline {dname}: {ops:.0f} ops and {bytes_:.0f} B per agent-step "
                f"(intensity {r['intensity']:.2f} ops/B); achieved {achieved / 1e9:.2f} G ops/s = "
                f"{100 * r['fraction']:.0f} % of the {r['bound']} roof ({roof / 1e9:.2f} G ops/s), "
                f"{100 * r['fraction_compute']:.0f} % of the compute peak")
        out[dname] = r
    return out


def check_recompile(log):
    sc = scenario(6)
    cfg = sc.config
    pb = batch_params(sc, 24, jnp.float64)
    kw = dict(noise="independent", chunk_size=8, n_steps=20, vary=["attack_bias", "kappa_g", "kappa_g_max"])
    t0 = time.perf_counter()
    batch.run_batch_fast(cfg, batch.take(pb, 0, 8), **kw)
    first = time.perf_counter() - t0
    before = batch.fast_cache_size()
    pb2 = batch_params(sc, 24, jnp.float64, seed=5)
    t0 = time.perf_counter()
    batch.run_batch_fast(cfg, pb2, jr.key(3), **kw)  # 3 chunks, new numbers
    again = time.perf_counter() - t0
    ok = batch.fast_cache_size() == before
    log(f"  no-recompile: 3 new chunks with new numbers -> {'no' if ok else 'NEW'} compilation "
        f"(first call {first:.2f} s incl. compile, later call {again:.2f} s)")
    return dict(ok=ok, first_call_s=first, later_call_s=again)


_RSS_SCRIPT = r"""
import json, resource, sys, time
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np
from jaxtvfc.analysis import bench
from jaxtvfc import batch
V, chunk, steps = {V}, {chunk}, {steps}
sc = bench.scenario(6)
base = bench.batch_params(sc, chunk, jnp.float64)
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
def chunk_params(a, b):  # built on demand: host memory holds one chunk of inputs
    rng = np.random.default_rng(a)
    bias = rng.uniform(-2, 2, size=(b - a, 6, 2)) * np.asarray(sc.params.attack_on)[None, :, None]
    return batch.take(base, 0, b - a)._replace(attack_bias=jnp.asarray(bias))
t0 = time.perf_counter()
res = batch.run_batch_fast(sc.config, chunk_params, batch=V, chunk_size=chunk, n_steps=steps,
                           vary=["attack_bias", "kappa_g", "kappa_g_max"])
wall = time.perf_counter() - t0
table = sum(np.asarray(x).nbytes for x in res)
print(json.dumps(dict(V=V, rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      rss_before_mb=rss0 / 1024, table_mb=table / 2**20, wall_s=wall,
                      finite=bool(np.all(np.isfinite(res.restoration_window))))))
"""


def measure_rss(P, log):
    if not P["rss"]:
        return []
    out = []
    for V in P["rss"]:
        code = _RSS_SCRIPT.format(V=V, chunk=P["rss_chunk"], steps=10)
        env = dict(os.environ)
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                           timeout=600)
        if r.returncode != 0:
            log(f"  RSS run for {V} variants failed: {r.stderr[-400:]}")
            continue
        d = json.loads(r.stdout.strip().splitlines()[-1])
        out.append(d)
        log(f"  peak RSS {V:7d} variants (summary mode, chunks of {P['rss_chunk']}): "
            f"{d['rss_mb']:.0f} MB (result table {d['table_mb']:.1f} MB)")
    return out


def _plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for dname, ls in (("float64", "-"), ("float32", "--")):
        for N, color in zip(sorted({r["N"] for r in rows if r["impl"] == "jax"}), ("C0", "C1", "C2")):
            rr = sorted([r for r in rows if r["impl"] == "jax" and r["dtype"] == dname and r["N"] == N],
                        key=lambda r: r["B"])
            if rr:
                ax.loglog([r["B"] for r in rr], [r["agent_steps_per_s"] for r in rr], ls, marker="o",
                          color=color, label=f"JAX N={N} {dname}")
    for impl, mk in (("numpy_batched", "s"), ("numpy_plain", "^")):
        rr = [r for r in rows if r["impl"] == impl and r["N"] == 6]
        if rr:
            ax.loglog([r["B"] for r in rr], [r["agent_steps_per_s"] for r in rr], mk, color="k",
                      label=f"{impl.replace('_', ' ')} N=6")
    ax.axhline(2e7, color="0.6", lw=0.8, ls=":")
    ax.text(1.1, 2.2e7, "target f64 (N=6, B=1e4)", fontsize=7, color="0.4")
    ax.set(xlabel="batch B (variants)", ylabel="agent-steps / s",
           title="closed-loop throughput (full pipeline, summary mode)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(True, which="both", lw=0.3)
    fig.tight_layout()
    from jaxtvfc._io import save_figure

    save_figure(fig, path, dpi=120)
    plt.close(fig)


def _fmt(x):
    return f"{x:.3g}"


def _report(P, preset, env, rows, checks, ablations, prof, peak, roof, recompile, rss, wall):
    jrows = [r for r in rows if r["impl"] == "jax"]
    L = [f"# jaxtvfc benchmark ({preset} preset)", ""]
    L += [f"Machine: {env['cpu']} ({env['cores']} cores), {env['platform']}; JAX {env['jax']} on "
          f"{env['devices']}. {env['device_note']}",
          f"Whole benchmark: {wall:.0f} s. Timings are best-of-few wall times; "
          f"{env['load_note']}", ""]
    L += ["Scenario: N agents on a ring with chords, 2-D lemniscate, mode `cl_gain` (EIF + KL detector "
          "+ gain tuning + estimate-fed control), attack-free twin on, measurement noise on "
          "(independent per variant, one threefry draw per step for the whole batch; the "
          "zero-std relative-velocity channel is not drawn), summary mode. Variants differ in the "
          "attack bias and the global gain. Throughput = B x N x steps / wall time of the compiled "
          "chunk (compile excluded); runs use fewer than 6000 steps (column `steps`): throughput "
          "is per step.", ""]
    L += ["## Throughput (agent-steps/s)", "",
          "| dtype | N | B=" + " | B=".join(str(b) for b in P["Bs"]) + " | compile [s] |",
          "|---|---|" + "---|" * len(P["Bs"]) + "---|"]
    for dname in P["dtypes"]:
        for N in P["Ns"]:
            rr = {r["B"]: r for r in jrows if r["dtype"] == dname and r["N"] == N}
            cells = [_fmt(rr[b]["agent_steps_per_s"]) if b in rr else "-" for b in P["Bs"]]
            comp = ", ".join(f"{rr[b]['compile_s']:.1f}" for b in P["Bs"] if b in rr)
            L.append(f"| {dname} | {N} | " + " | ".join(cells) + f" | {comp} |")
    L += ["", "Compile time per structure group (one Config x dtype x chunk size) is the last column, "
          "one value per B.", ""]
    # NumPy comparisons
    L += ["## Against NumPy", "", "| implementation | N | B | steps | agent-steps/s |", "|---|---|---|---|---|"]
    for r in rows:
        if r["impl"] != "jax":
            L.append(f"| {r['impl']} | {r['N']} | {r['B']} | {r['n_steps']} | {_fmt(r['agent_steps_per_s'])} |")
    head = _headline(P, jrows)
    plain = [r for r in rows if r["impl"] == "numpy_plain"]
    nb = {(r["N"], r["B"]): r for r in rows if r["impl"] == "numpy_batched"}
    ratios = {}
    if head:
        hN, hB = head["N"], head["B"]
        if plain:
            ratios["vs_plain"] = head["agent_steps_per_s"] / plain[0]["agent_steps_per_s"]
        comp = nb.get((hN, hB)) or next((r for (n_, b_), r in sorted(nb.items(), key=lambda kv: -kv[0][1]) if n_ == hN), None)
        if comp:
            ratios["vs_batched"] = head["agent_steps_per_s"] / comp["agent_steps_per_s"]
            ratios["batched_B"] = comp["B"]
        L += ["", f"Ratios at N={hN}, B={hB}, float64 (JAX {_fmt(head['agent_steps_per_s'])}): "
              f"**{ratios.get('vs_batched', float('nan')):.1f}x** batched NumPy (B={ratios.get('batched_B')}), "
              f"**{ratios.get('vs_plain', float('nan')):.0f}x** the plain NumPy reference."]
    L += ["", f"Agreement with the kernel on the same noise (max |diff| over all summary fields): "
          f"batched NumPy {checks.get('numpy_batched_vs_jax', float('nan')):.1e}, plain NumPy reference "
          f"{checks.get('numpy_plain_vs_jax', float('nan')):.1e}.", ""]
    # recompile
    L += ["## Compilation", "",
          f"No-recompile check: a call of 3 chunks with new numbers after a first call compiled "
          f"{'nothing new (OK)' if recompile['ok'] else 'AGAIN (FAIL)'} "
          f"(first call {recompile['first_call_s']:.2f} s incl. compile, later {recompile['later_call_s']:.2f} s).", ""]
    # memory
    L += ["## Peak memory (summary mode)", ""]
    if rss:
        L += ["| variants | chunk | peak RSS [MB] | RSS before run [MB] | result table [MB] | wall [s] |",
              "|---|---|---|---|---|---|"]
        for d in rss:
            L.append(f"| {d['V']} | {P['rss_chunk']} | {d['rss_mb']:.0f} | {d['rss_before_mb']:.0f} | "
                     f"{d['table_mb']:.2f} | {d['wall_s']:.1f} |")
        if len(rss) == 2:
            grow = rss[1]["rss_mb"] - rss[0]["rss_mb"]
            tgrow = rss[1]["table_mb"] - rss[0]["table_mb"]
            L += ["", f"Growth from {rss[0]['V']} to {rss[1]['V']} variants: {grow:.0f} MB of RSS for "
                  f"{tgrow:.1f} MB more result table: memory is bounded by the chunk, not the variant "
                  f"count (inputs are built per chunk; nothing per step is stored)."]
    else:
        L.append("(skipped in this preset)")
    L.append("")
    # roofline
    L += ["## Roofline", ""]
    L += ["Measured limits of this machine for XLA elementwise code (`measure_peak`): "
          + "; ".join(f"{d} {peak['ops'][d] / 1e9:.1f} G ops/s (8 independent multiply-add streams; "
                      f"a single dependent chain reaches {peak['chain'][d] / 1e9:.1f})" for d in peak["ops"])
          + f"; stream bandwidth {peak['bandwidth']['llc'] / 1e9:.1f} GB/s for a 2 MiB array "
          f"(last-level cache), {peak['bandwidth']['dram'] / 1e9:.1f} GB/s for 128 MiB (DRAM); "
          f"standard normals {peak['normals']['threefry']:.3g}/s (threefry + erf-inverse) and "
          f"{peak['normals']['hash']:.3g}/s (counter hash), drawn as the kernel draws them.", ""]
    if roof:
        L += [f"Compiled step at N={roof['N']}, B={roof['B']} (XLA `cost_analysis()`, body counted once: "
              "unroll=2 minus unroll=1; XLA counts every elementwise op, the generator's integer ops, "
              "compares and selects included; the twin doubles the step). Attainable = min(compute "
              "peak, intensity x cache bandwidth); achieved = ops per agent-step x the measured "
              "throughput at the largest B of the grid.", "",
              "| dtype | ops / agent-step | bytes / agent-step | ops / byte | fused loops in the module "
              "| element-ops / agent-step (f64, f32, int, pred) | achieved | attainable | of roof "
              "| of compute peak |",
              "|---|---|---|---|---|---|---|---|---|---|"]
        for dname in ("float64", "float32"):
            r = roof.get(dname)
            if not r or "rate" not in r:
                continue
            inv = r["inventory"]
            mix = ", ".join(f"{inv.get(k, 0.0):.0f}" for k in ("f64", "f32", "int", "pred"))
            L.append(f"| {dname} | {r['ops_per_agent_step']:.0f} | {r['bytes_per_agent_step']:.0f} | "
                     f"{r['intensity']:.2f} | {r['kernels']} | {mix} | "
                     f"{r['achieved_ops_per_s'] / 1e9:.2f} G ops/s, {r['achieved_bytes_per_s'] / 1e9:.1f} GB/s "
                     f"(B={r['B_rate']}) | {r['attainable_ops_per_s'] / 1e9:.2f} G ops/s ({r['bound']}) | "
                     f"**{100 * r['fraction']:.0f} %** | {100 * r['fraction_compute']:.0f} % |")
    else:
        L.append("(compiled-step roofline skipped in this preset)")
    L.append("")
    # ablations / profile
    L += ["## Profile of the step", ""]
    if ablations:
        L += ["Kernel variants at the headline size (20 steps each):", "",
              "| dtype | variant | agent-steps/s | ms/step |", "|---|---|---|---|"]
        for a in ablations:
            L.append(f"| {a['dtype']} | {a['case']} | {_fmt(a['agent_steps_per_s'])} | {a['ms_per_step']:.2f} |")
        L.append("")
    if prof:
        L += [f"XLA profiler, one chunk (N={P['profile'][0]}, B={P['profile'][1]}, f64, independent "
              "noise): share of kernel time per fused XLA kernel:", "",
              "| kernel | share |", "|---|---|"]
        for r in prof:
            L.append(f"| `{r['kernel'][:60]}` | {100 * r['share']:.1f} % |")
        L.append("")
    L += _targets(P, head, jrows, ratios, roof, ablations, peak)
    return "\n".join(L) + "\n", ratios, head


def _headline(P, jrows):
    cand = [r for r in jrows if r["dtype"] == "float64" and r["N"] == 6]
    if not cand:
        return None
    return max(cand, key=lambda r: r["B"])


def _targets(P, head, jrows, ratios, roof, ablations, peak):
    L = ["## Targets (issue 4)", ""]
    if not head:
        return L
    f32 = [r for r in jrows if r["dtype"] == "float32" and r["N"] == head["N"] and r["B"] == head["B"]]
    comp = max((r["compile_s"] for r in jrows), default=float("nan"))

    def line(name, val, target, ok):
        return f"| {name} | {val} | {target} | {'met' if ok else '**not met**'} |"

    L += ["| target | measured | required | |", "|---|---|---|---|"]
    L.append(line(f"f64 N=6 B={head['B']}", _fmt(head["agent_steps_per_s"]), ">= 2e7", head["agent_steps_per_s"] >= 2e7))
    if f32:
        L.append(line(f"f32 N=6 B={head['B']}", _fmt(f32[0]["agent_steps_per_s"]), ">= 4e7",
                      f32[0]["agent_steps_per_s"] >= 4e7))
    if roof.get("float64"):
        fr = roof["float64"]["fraction"]
        L.append(line("roofline (f64)", f"{100 * fr:.1f} %", ">= 50 %", fr >= 0.5))
    if "vs_batched" in ratios:
        L.append(line("vs batched NumPy", f"{ratios['vs_batched']:.1f}x", ">= 10x", ratios["vs_batched"] >= 10))
    if "vs_plain" in ratios:
        L.append(line("vs plain NumPy", f"{ratios['vs_plain']:.0f}x", ">= 5000x", ratios["vs_plain"] >= 5000))
    L.append(line("compile per structure group", f"{comp:.1f} s", "< 10 s", comp < 10))
    L += ["", "### Gap analysis (computed from the measurements above)", ""]
    L += _gap_lines(head, f32[0] if f32 else None, roof, ablations, peak)
    L += ["* What was done (each measured when it was introduced): batch-last structure-of-arrays "
          "evaluation of the one-scenario step (`batch.batch_last`; vmap with `in_axes=-1` relayouts "
          "everything batch-major), fences that stop XLA from recomputing transcendentals "
          "(desired-trajectory sin/cos, the generator) inside broadcasting fusions, one materialized "
          "noise draw per step, batch-level RNG, shared (unbatched) Params leaves, unrolled tiny "
          "sums instead of dots/reductions, summaries in the carry, closed-form / isotropic EIF, "
          "noise drawn in float32,"
          " one attack-free twin per chunk when only attack numbers vary under CRN.",
          "* What would close more of it: a step that XLA compiles to a few fused loops (fewer "
          "bytes per agent-step), aggregating the per-edge relative noise into its two sufficient "
          "statistics per agent (exact in distribution; fewer normals), a GPU.", ""]
    return L


def _abl(ablations, dname, case):
    for a in ablations or ():
        if a["dtype"] == dname and a["case"] == case:
            return a
    return None


def normals_per_agent_step(n_agents: int) -> float:
    """Standard normals one agent-step of the benchmark scenario draws (zero-std channels skipped)."""
    sc = scenario(n_agents)
    pb = batch.broadcast_params(sc.params, 1)
    draw = jaxtvfc.noise.drawn_channels(sc.config, pb, batch._varying_leaves(pb), "independent")
    return jaxtvfc.noise._drawn_prefix(sc.config, draw) / n_agents  # what _batch_noise draws


def _gap_lines(head, f32row, roof, ablations, peak):
    """The gap to the targets, each line a computation on measured numbers."""
    L = []
    per = normals_per_agent_step(head["N"])
    for dname, row, target in (("float64", head, 2e7), ("float32", f32row, 4e7)):
        r = roof.get(dname) if roof else None
        if not row or not r or "rate" not in r:
            continue
        need_ops = target * r["ops_per_agent_step"]
        need_bw = target * r["bytes_per_agent_step"]
        L.append(f"* **{dname}: the op count of the compiled step sets the ceiling.** "
                 f"{target:.0e} agent-steps/s x {r['ops_per_agent_step']:.0f} ops = "
                 f"{need_ops / 1e9:.1f} G ops/s, {need_ops / peak['ops'][dname]:.1f}x the measured "
                 f"compute peak; x {r['bytes_per_agent_step']:.0f} B = {need_bw / 1e9:.0f} GB/s, "
                 f"{need_bw / peak['bandwidth']['llc']:.1f}x the cache stream bandwidth. Even at the "
                 f"roof this step would reach {r['attainable_rate']:.3g} agent-steps/s; the kernel "
                 f"achieves {100 * r['fraction']:.0f} % of that ({row['agent_steps_per_s']:.3g}).")
    ind = _abl(ablations, "float64", "independent noise (threefry), twin")
    crn = _abl(ablations, "float64", "CRN (one shared draw), twin")
    notwin = _abl(ablations, "float64", "CRN, no twin")
    hsh = _abl(ablations, "float64", "independent noise (hash generator), twin")
    if ind and crn:
        share = 1.0 - crn["ms_per_step"] / ind["ms_per_step"]
        line = (f"* **Random numbers: {100 * share:.0f} % of the independent-noise step** "
                f"({ind['ms_per_step']:.1f} ms/step with threefry vs {crn['ms_per_step']:.1f} ms with one "
                f"shared draw). At {peak['normals']['threefry']:.3g} threefry normals/s and {per:.0f} normals "
                f"per agent-step, the generator alone caps the pipeline at "
                f"{peak['normals']['threefry'] / per:.3g} agent-steps/s")
        if hsh:
            line += (f"; the counter hash ({peak['normals']['hash']:.3g}/s) lifts that cap to "
                     f"{peak['normals']['hash'] / per:.3g} and the step to {hsh['agent_steps_per_s']:.3g}")
        L.append(line + ".")
    if crn and notwin:
        line = (f"* **The attack-free twin: {100 * (1 - notwin['ms_per_step'] / crn['ms_per_step']):.0f} % "
                f"of the CRN step** ({crn['ms_per_step']:.1f} vs {notwin['ms_per_step']:.1f} ms/step): it "
                "is a second closed loop, needed for the recovery test and Rbar_s^exp")
        shared = _abl(ablations, "float64", "CRN, only attack numbers swept (one shared twin)")
        if shared:
            line += (f"; when only attack numbers are swept under CRN the twin is one computation for "
                     f"the whole chunk: {shared['ms_per_step']:.1f} ms/step, "
                     f"{shared['agent_steps_per_s']:.3g} agent-steps/s")
        L.append(line + ".")
    r = roof.get("float64") if roof else None
    if r and "rate" in r:
        L.append(f"* **Below the roof: {r['kernels']} fused loops in the compiled chunk** (nearly all "
                 f"of them the step's). XLA's CPU backend splits the step into loops over the batch "
                 f"that exchange "
                 f"{r['bytes_per_agent_step']:.0f} B per agent-step through memory and run far below "
                 f"the streaming rate (slices of the neighbour-slot arrays, broadcasts and selects in "
                 f"their index arithmetic); the profile above lists the largest.")
    return L


def device_note(devices) -> str:
    """One sentence on what the numbers ran on, from the devices JAX detected at run time.

    Args:
        devices: ``jax.devices()`` (anything with ``platform`` and ``device_kind``), the default
            device first.

    Returns:
        The detected devices by platform and kind, and whether an accelerator was among them.
    """
    counts: dict = {}
    for d in devices:
        counts[(d.platform, d.device_kind)] = counts.get((d.platform, d.device_kind), 0) + 1
    listed = ", ".join(f"{n} x {plat} ({kind})" for (plat, kind), n in counts.items())
    first = devices[0]
    if all(d.platform == "cpu" for d in devices):
        return (f"Devices detected by JAX: {listed}. **No GPU or other accelerator was detected**: "
                "every number is CPU.")
    return (f"Devices detected by JAX: {listed}. The JAX rows ran on the default device, "
            f"{first.platform} ({first.device_kind}); the NumPy rows on the host CPU.")


def run(out, preset: str = "full", log=print) -> dict:
    """Run the benchmark with a preset (``full``, ``quick`` or ``tiny``); returns the numbers."""
    P = PRESETS[preset]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    try:
        load = os.getloadavg()
        load_note = (f"load average at start {load[0]:.1f} on {os.cpu_count()} cores"
                     + (" (the machine was shared: numbers are noisy and pessimistic)." if load[0] > 0.7 * (os.cpu_count() or 1) else "."))
    except OSError:
        load_note = ""
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    env = dict(cpu=cpu, cores=os.cpu_count(), platform=platform.platform(), jax=jax.__version__,
               devices=", ".join(str(d) for d in jax.devices()), device_note=device_note(jax.devices()),
               load_note=load_note)
    log(f"jaxtvfc bench ({preset}): {cpu}, {os.cpu_count()} cores, JAX {jax.__version__}, {jax.devices()}")
    log("throughput grid:")
    rows = measure_grid(P, log)
    log("NumPy:")
    np_rows, checks = measure_numpy(P, log)
    rows += np_rows
    log("compile / recompile:")
    recompile = check_recompile(log)
    log("ablations:")
    ablations = measure_ablations(P, log)
    prof = profile_step(P, log)
    log("roofline:")
    peak = measure_peak(log)
    roof = measure_roofline(P, rows, peak, log)
    log("memory:")
    rss = measure_rss(P, log)
    wall = time.perf_counter() - t_start
    report, ratios, head = _report(P, preset, env, rows, checks, ablations, prof, peak, roof, recompile, rss, wall)
    from jaxtvfc import _io

    keys = ["impl", "dtype", "N", "B", "n_steps", "wall_s", "agent_steps_per_s", "compile_s", "out_dtype", "finite"]
    with _io.atomic_path(out / "throughput.csv") as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: r[k] for k in keys})
    _plot(rows, out / "throughput.png")
    _io.atomic_write_text(out / "REPORT.md", report)
    data = dict(preset=preset, env=env, rows=rows, checks=checks, ablations=ablations, profile=prof,
                peak=peak, roofline=roof, recompile=recompile, rss=rss, ratios=ratios, wall_s=wall)
    _io.atomic_write_text(out / "bench.json", json.dumps(data, indent=1, default=str))  # written last
    log("")
    log(report)
    return data


DEFAULT_OUT = "results/bench"
QUICK_OUT = "results/quick/bench"  # gitignored: a smoke run never overwrites the committed report


def main(args) -> int:
    """CLI entry (``jaxtvfc bench [--out DIR] [--quick] [--force]``).

    ``--quick`` writes to ``results/quick/bench`` by default and refuses a directory holding a full
    benchmark (its ``bench.json`` says ``preset: full``) unless ``--force``; ``--out`` is probed
    writable before anything is measured.
    """
    from jaxtvfc import _io

    quick = bool(getattr(args, "quick", False))
    out = Path(getattr(args, "out", None) or (QUICK_OUT if quick else DEFAULT_OUT))
    _io.check_out_dir(out, create=False)
    if quick and not getattr(args, "force", False) and (out / "bench.json").is_file():
        try:
            previous = json.loads((out / "bench.json").read_text()).get("preset")
        except (OSError, ValueError, AttributeError):
            previous = None
        if previous == "full":
            raise _io.OutputError("--out", f"{out} holds a full benchmark (bench.json: preset = full); --quick "
                                  f"would overwrite it: choose another --out (the default for --quick is "
                                  f"{QUICK_OUT}) or pass --force")
    _io.check_out_dir(out)
    run(out, "quick" if quick else "full")
    return 0
