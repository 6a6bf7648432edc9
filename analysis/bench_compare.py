"""The comparators: the engines side by side, batched NumPy, and the yardstick.

Sections (in report order): ``engines`` (one chunk of the headline group through
:func:`jaxtvfc.engine.run` on each engine), ``numpy`` (the batched NumPy implementation
:mod:`jaxtvfc.analysis.numpy_batched` on the same work and the same noise) and ``yardstick``
(``../shared/perf/proto_jax.py`` as subprocesses, when it is there), and ``pairs`` (the
headline and the yardstick timed in turn, round by round: the targets' ratio side by side).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any, Optional

import numpy as np

from jaxtvfc.analysis.bench_core import (
    HEADLINE_MODE, YARDSTICK, YARDSTICK_ARGS, Bench, headline_group, precision, section, workload_plan,
)
from jaxtvfc.analysis.bench_timing import (
    ENGINE_CASES, chunk_params, engine_rate, noise_keys, pin_child_to_one_core, steps_for, timed,
)


def _max_rel_diff(out, ref) -> float:
    """The largest relative difference of any summary field of ``out`` from ``ref``'s."""
    return max(float(np.nanmax(np.abs(np.asarray(a, float) - np.asarray(c, float))
                               / (1e-12 + np.abs(np.asarray(c, float)))))
               for a, c in zip(out, ref) if np.asarray(c).size)


@section("engines", "Engines: one chunk of the headline group evaluated three ways (common noise, "
         "attack numbers only swept so that every engine shares one twin, one device)",
         columns=("dtype", "engine", "N", "B", "n_steps", "compile_s", "agent_steps_per_s", "vs_soa",
                  "max_rel_diff"))
def measure_engines(b: Bench) -> list:
    """The engines side by side in one run on the same chunk through :func:`jaxtvfc.engine.run`:
    the headline group's variants with the gains fixed to their first value (one twin for all),
    ``b.P["engines_B"]`` variants, the same common-noise draw, on the first local device.
    ``max_rel_diff``: the largest relative difference of any summary field from the ``soa``
    engine's."""
    import jax
    import jax.random as jr

    rows = []
    for dname in b.P["engine_dtypes"]:
        with precision(dname):
            spec, pl = workload_plan(modes=(HEADLINE_MODE,))
            g = headline_group(pl)
            B = b.P["engines_B"]
            params = chunk_params(g, B)
            params = params._replace(**{f: getattr(params, f)[:1].repeat(B, axis=0)
                                        for f in ("kappa_g", "kappa_g_max")})
            head = b.headline(dname)
            steps = steps_for(b.P, B * g.config.n_agents, head["agent_steps_per_s"] if head else 1e6)
            ref = None
            for engine, _ in ENGINE_CASES:
                r = engine_rate(g.config, params, jr.key(spec.seed), engine, steps, devices=jax.local_devices()[:1])
                out = r.pop("summary")
                diff = 0.0 if ref is None else _max_rel_diff(out, ref)
                ref = out if ref is None else ref
                rows.append(dict(dtype=dname, engine=engine, max_rel_diff=diff, **r))
                b.log(f"  engine {engine} {dname} B={B}: {r['agent_steps_per_s']:.3g} agent-steps/s "
                      f"(compile {r['compile_s']:.1f} s)")
            soa = rows[-len(ENGINE_CASES)]["agent_steps_per_s"]
            for r in rows[-len(ENGINE_CASES):]:
                r["vs_soa"] = r["agent_steps_per_s"] / soa
    for key, text in ENGINE_CASES:
        b.note("engines", f"`{key}`: {text}.")
    return rows


def _desired_table(cfg, params, n_steps: int) -> list:
    """The library's desired motion (:func:`jaxtvfc.trajectories.desired`) at steps ``0..n_steps-1``
    as NumPy ``(h, h_dot, h_ddot)`` per step, computed before any NumPy comparator is timed (the
    batched NumPy implementation takes the shared desired motion as an input)."""
    import jax
    import jax.numpy as jnp

    from jaxtvfc import trajectories

    dtype = params.x0.dtype
    t = jnp.arange(n_steps, dtype=dtype) * jnp.asarray(cfg.dt, dtype)
    h, hd, hdd = (np.asarray(a, np.float64) for a in
                  jax.jit(jax.vmap(lambda s: trajectories.desired(cfg, params, s)))(t))
    return [(h[k], hd[k], hdd[k]) for k in range(n_steps)]


@section("numpy", "NumPy comparator on the same work (float64, rate per step)",
         columns=("case", "N", "B", "n_steps", "wall_s", "agent_steps_per_s", "headline_over_this"))
def measure_numpy(b: Bench) -> list:
    """The headline group (its chunk of variants, common noise: the kernel's draws of draw 0) in
    batched NumPy (:mod:`jaxtvfc.analysis.numpy_batched`, shipped with the package), then its
    agreement with the kernel on the same noise (max |difference| over every summary field both
    compute). It is fed the library's desired motion (:func:`_desired_table`, computed before the
    timing)."""
    import jax.numpy as jnp
    import jax.tree_util as jtu

    from jaxtvfc import engine, noise
    from jaxtvfc.analysis import numpy_batched

    P = b.P
    with precision("float64"):
        spec, pl = workload_plan(points=P["points"], modes=(HEADLINE_MODE,))
        g = headline_group(pl)
        cfg = g.config
        head = b.headline("float64")
        B = head["B"] if head else g.size
        pb = chunk_params(g, B)
        key = noise_keys(spec, 0, B, "common")
        T = max(P["np_batched_steps"], P["agree_steps"])
        draws = [{a: np.asarray(z) for a, z in noise.draw_noise(cfg, key, jnp.asarray(k, jnp.int32), jnp.float64)
                  ._asdict().items()} for k in range(T)]
        table = _desired_table(cfg, jtu.tree_map(lambda x: x[0], pb), T)

        def desired(t):
            return table[int(round(t / cfg.dt))]

        steps = P["np_batched_steps"]
        _, wall, _ = timed(lambda: numpy_batched.run_batched(cfg, pb, B, lambda k: draws[k], desired, n_steps=steps))
        row = dict(case="numpy_batched", dtype="float64", N=cfg.n_agents, B=B, n_steps=steps, wall_s=wall,
                   agent_steps_per_s=B * cfg.n_agents * steps / wall)
        row["headline_over_this"] = head["agent_steps_per_s"] / row["agent_steps_per_s"] if head else float("nan")
        b.log(f"  numpy_batched B={B} {steps} steps: {row['agent_steps_per_s']:.3g} agent-steps/s")
        # Agreement on the same noise: three variants, a short run.
        n3, T2 = min(3, B), P["agree_steps"]
        p3 = engine.take(pb, 0, n3)
        fast = engine.run(cfg, p3, key, vary=g.varying, noise="common", record=engine.Record(n_steps=T2)).summary
        nb = numpy_batched.run_batched(cfg, p3, n3, lambda k: draws[k], desired, n_steps=T2)
        # The summary fields both compute (the NumPy implementation predates the growth/resilience
        # metrics, which it does not carry).
        row["max_abs_diff_vs_kernel"] = max(
            float(np.max(np.abs(np.asarray(getattr(fast, f), float) - np.asarray(nb[f], float))))
            for f in fast._fields if f in nb)
        b.note("numpy", f"Agreement with the kernel on the same noise ({n3} variants, {T2} steps, max |diff| "
               f"over the summary fields both compute): {row['max_abs_diff_vs_kernel']:.1e}. The plain NumPy "
               "reference (the test suite's oracle) is not timed here: the bench uses only what the package "
               "ships.")
    return [row]


# --------------------------------------------------------------------------------------------
# The yardstick


def find_yardstick(path=None) -> tuple[Optional[Path], str]:
    """The yardstick script: ``path``, else :data:`YARDSTICK` relative to the repository root
    (the checkout jaxtvfc is imported from) or to the current directory.

    Returns:
        ``(path or None, where it was looked for)``.
    """
    if path is not None:
        p = Path(path)
        return (p if p.is_file() else None), str(p)
    roots = [Path(__file__).resolve().parents[1], Path.cwd()]
    tried = []
    for root in roots:
        p = (root / YARDSTICK).resolve()
        tried.append(str(p))
        if p.is_file():
            return p, str(p)
    return None, " or ".join(dict.fromkeys(tried))


def _yardstick_runs(b: Bench) -> list:
    Y = b.P["yardstick"]
    base = [*YARDSTICK_ARGS, "--B", str(Y["B"]), "--T", str(Y["T"]), "--budget", str(Y["budget"]),
            "--reps", str(Y["reps"])]
    runs = [("soa tuple, crn (best single-process layout)", "float32", 1, base),
            ("soa tuple, crn (best single-process layout)", "float64", 1, [*base, "--x64"])]
    if b.machine["devices"][0]["platform"] == "cpu" and (b.machine["cores"] or 1) >= 2:
        runs += [("same, 2 host devices (shard_map)", "float32", 2, [*base, "--devices", "2"]),
                 ("same, 2 host devices (shard_map)", "float64", 2, [*base, "--x64", "--devices", "2"])]
    else:
        b.note("yardstick", "2-device run skipped: it needs a CPU default device and at least 2 cores.")
    return runs


def _yardstick_row(b: Bench, case: str, dname: str, ndev: int, args: list) -> dict:
    """One yardstick subprocess: its JSON line as a row (``status`` says when it failed)."""
    assert b.yardstick is not None
    cmd = [sys.executable, str(b.yardstick), *args]
    row: dict[str, Any] = dict(case=case, dtype=dname, devices=ndev, B=b.P["yardstick"]["B"], command=" ".join(cmd[1:]))
    try:
        pin = ndev == 1 and (b.machine["cores"] or 1) > 1  # like the headline's 1-device row
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=b.P["yardstick"]["timeout"],
                           cwd=str(b.yardstick.parent), preexec_fn=pin_child_to_one_core if pin else None)
        lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
        if r.returncode != 0 or not lines:
            raise RuntimeError(f"exit {r.returncode}: {(r.stderr or r.stdout).strip()[-300:]}")
        d = json.loads(lines[-1])
        head = b.headline(dname, ndev, "paper") or b.headline(dname, ndev)
        row.update(n_steps=d["T"], compile_s=d["compile_s"], agent_steps_per_s=d["agent_steps_per_s"],
                   cores_used=d.get("cores_used"),
                   headline_over_this=(head["agent_steps_per_s"] / d["agent_steps_per_s"]) if head else float("nan"),
                   status="ok" if d.get("clean", True) else "ok (machine busy during the best rep)")
    except (RuntimeError, subprocess.TimeoutExpired, ValueError, KeyError) as err:
        row.update(status=f"failed: {str(err).splitlines()[-1][:200] if str(err) else type(err).__name__}")
    return row


@section("yardstick", "Yardstick (`../shared/perf/proto_jax.py`, subprocesses)",
         columns=("case", "dtype", "devices", "cores_used", "B", "n_steps", "compile_s", "agent_steps_per_s",
                  "headline_over_this", "status"))
def measure_yardstick(b: Bench) -> list:
    """The yardstick as subprocesses (its own JSON line per run); ratio = headline with the paper's
    three metrics / yardstick at the same precision and the same device count (``-`` where the
    headline did not run on that many devices with that list)."""
    if not b.P["yardstick"]:
        b.note("yardstick", "Skipped in this preset.")
        return []
    if b.yardstick is None:
        b.note("yardstick", f"The yardstick is absent (looked for {b.machine.get('yardstick_looked', YARDSTICK)}): "
               "no yardstick rows in this run.")
        return []
    rows = []
    for case, dname, ndev, args in _yardstick_runs(b):
        row = _yardstick_row(b, case, dname, ndev, args)
        rows.append(row)
        b.log(f"  yardstick {case} {dname}: {row.get('agent_steps_per_s', float('nan')):.3g} ({row['status']})")
    return rows


def _render_pairs(b: Bench, rows: list) -> list:
    L = ["| dtype | devices | round | order | headline agent-steps/s | yardstick agent-steps/s | headline / yardstick |",
         "|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['dtype']} | {r['devices']} | {r['round']} | {r['order']} | {r['headline']:.3g} | "
                 f"{r['yardstick']:.3g} | {r['ratio']:.2f} |")
    for dname, (med, lo, hi, n) in pair_medians(rows).items():
        L.append("")
        L.append(f"{dname}: headline / yardstick, median of {n} round(s) **{med:.2f}x** (range {lo:.2f}-{hi:.2f}).")
    if rows:
        L += ["", "Each round times one warm draw of the headline group (the paper's three metrics, through the sweep "
              "path, every chunk of the draw: what the headline table's bold rows time) and one yardstick subprocess "
              "(its best clean repetition of one, `--reps 1`), in turn, the order reversed every other round, so the "
              "two rates of a round are seconds apart where the headline and yardstick tables are minutes apart. The "
              "targets' ratio is the median over the rounds."]
    return L


def pair_medians(rows: list) -> dict:
    """Per dtype of the ``pairs`` rows: ``(median ratio, lowest, highest, rounds)``."""
    out = {}
    for dname in dict.fromkeys(r["dtype"] for r in rows):
        v = [r["ratio"] for r in rows if r["dtype"] == dname]
        out[dname] = (float(np.median(v)), min(v), max(v), len(v))
    return out


def _with_reps(args: list, reps: int) -> list:
    """The yardstick's arguments with ``--reps`` set to ``reps``."""
    a = list(args)
    if "--reps" in a:
        a[a.index("--reps") + 1] = str(reps)
    else:
        a += ["--reps", str(reps)]
    return a


@section("pairs", "The headline and the yardstick, paired (timed in turn, round by round)", render=_render_pairs)
def measure_pairs(b: Bench) -> list:
    """The targets' ratio side by side: for each dtype, ``b.P["pairs"]`` rounds of one warm draw
    of the headline group with the paper's three metrics on every local device (the bold rows of
    the headline table) and one yardstick subprocess on as many devices, alternating which goes
    first. A round whose yardstick failed is left out (and noted)."""
    import jax

    from jaxtvfc.analysis.bench_sweep import group_waves, run_seconds
    from jaxtvfc.resources import memory_budget
    from jaxtvfc.sweep import run as sweep_run

    if not b.P.get("pairs") or not b.P["yardstick"] or b.yardstick is None:
        b.note("pairs", "Skipped in this preset or without the yardstick.")
        return []
    ndev = jax.local_device_count()
    runs = {(d, n): (case, args) for case, d, n, args in _yardstick_runs(b)}
    rows = []
    for dname in b.P["dtypes"]:
        if (dname, ndev) not in runs:
            b.note("pairs", f"{dname}: no yardstick run on {ndev} device(s).")
            continue
        case, args = runs[(dname, ndev)]
        with precision(dname):
            spec, pl = workload_plan(points=b.P["points"], modes=(HEADLINE_MODE,), metrics="paper")
            K = sweep_run.choose_chunk_size(pl, memory_budget())
            ctx = sweep_run.SweepContext.build(spec, K, pl)
            g = headline_group(pl)
            N, T = g.config.n_agents, g.config.n_steps
            # Warm: the first chunk compiles the kernel unless the headline section did (one chunk,
            # not a whole draw: the rounds time every chunk of their draw).
            sweep_run.run_chunks(ctx, ctx.chunks[:1], lambda _c, _f: None)
            for rnd in range(b.P["pairs"]):
                draw = 1 + rnd % max(spec.seeds - 1, 1) if spec.seeds > 1 else 0
                got: dict = {}
                order = ("headline", "yardstick") if rnd % 2 == 0 else ("yardstick", "headline")
                for who in order:
                    if who == "headline":
                        waves = group_waves(b, ctx, g, ndev, [draw], dname, "paper")
                        got["headline"] = sum(w["rows"] for w in waves) * N * T / run_seconds(waves)
                    else:
                        y = _yardstick_row(b, case, dname, ndev, _with_reps(args, 1))
                        got["yardstick"] = y.get("agent_steps_per_s") if y["status"].startswith("ok") else None
                if not got["yardstick"]:
                    b.note("pairs", f"{dname}, round {rnd}: the yardstick failed ({y['status']}); round left out.")
                    continue
                rows.append(dict(dtype=dname, devices=ndev, round=rnd, order=" then ".join(order), draw=draw,
                                 headline=got["headline"], yardstick=got["yardstick"],
                                 ratio=got["headline"] / got["yardstick"]))
                b.log(f"  pair {dname} round {rnd}: {got['headline']:.3g} / {got['yardstick']:.3g} = "
                      f"{rows[-1]['ratio']:.2f}x")
    return rows
