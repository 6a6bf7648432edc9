"""The sweep's own rows: the headline through the sweep path, and the sweep's kernel beside it.

Sections (in report order): ``headline`` (the shipped strength x gain sweep chunk by chunk through
:func:`jaxtvfc.sweep.run.run_chunks`, every structure group, and the headline group with the
paper's three metrics, the study's list and every metric side by side), ``independent``,
``agents``, ``vector_width``, ``swarm``, ``swarm_memory`` and ``batch`` (the sweep's kernel,
:func:`jaxtvfc.engine.run` as the sweep calls it, fewer steps: the kernel is a ``lax.scan``).
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import numpy as np

from jaxtvfc.analysis.bench_core import (
    BATCH_SIZES, HEADLINE_MODE, MAX_BATCH, PRESETS, SPEC, Bench, describe_axes, headline_group, precision, section,
    twin_note, workload_plan,
)
from jaxtvfc.analysis.bench_timing import (
    KernelCall, NoiseCall, alternate, kernel_rate, one_core, paired_ratios, steps_for, timed,
)

METRIC_LABELS = {"paper": "the paper's three", "study": "the study's list", "every": "every metric"}
"""How the report names each ``metrics`` list of the headline (:data:`bench_core.METRIC_LISTS`)."""


def _render_headline(b: Bench, rows: list) -> list:
    L = ["| dtype | group (mode) | metrics | devices | cores | variants per chunk | twin | compile [s] "
         "| agent-steps/s | variants/s (60 s runs) | rate from |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        mark = "**" if r["mode"] == HEADLINE_MODE and r.get("metrics") == "paper" else ""
        L.append(f"| {r['dtype']} | {r['group']} ({r['mode']}) | {METRIC_LABELS.get(r.get('metrics'), '-')} "
                 f"({r.get('n_metrics', '-')}) | {r.get('devices', 1)} | {r.get('cores', '-')} | {r['B']} | "
                 f"{r['twin']} | {r['compile_s']:.1f} | {mark}{r['agent_steps_per_s']:.3g}{mark} | "
                 f"{r['variants_per_s']:.3g} | {r['rate_from']} |")
    if rows:
        L += ["", f"The headline is group `{HEADLINE_MODE}` with the paper's three metrics (bold), on every local "
              "device (the sweep's default); beside it the same group with the study's `metrics` list (the spec as "
              "shipped: the sweep's default list) and with every metric the kernel computes, and every other group "
              "with the study's list. Where there are several devices, the study's list runs on one device too, "
              "pinned to one core (every thread, `one_core`, like the yardstick's 1-device run: unpinned, XLA's CPU "
              "runtime spreads one device's fused loops over the thread pool). Compile = JAX's own tracing, "
              "lowering and XLA compile time during the group's first chunk (`jax.monitoring`)."]
    return L


def group_waves(b: Bench, ctx, g, ndev: int, draws, dname: str, metrics: str) -> list:
    """Run the draws ``draws`` (a count: ``0..draws-1``, or the draws' indices) of group ``g``
    chunk by chunk through the sweep path on ``ndev`` devices; one ``dict(draw, rows, wall,
    compile)`` per chunk."""
    import jax

    from jaxtvfc.sweep import run as sweep_run

    n_local = jax.local_device_count()
    devs = None if ndev == n_local else jax.local_devices()[:ndev]
    waves = []
    for d in (range(draws) if isinstance(draws, int) else draws):
        for c in ctx.chunks:
            if c["group"] != g.index or not d * g.size <= c["start"] < (d + 1) * g.size:
                continue
            frames: list = []
            with one_core() if ndev == 1 and n_local > 1 else contextlib.nullcontext():
                _, wall, comp = timed(lambda c=c, frames=frames: sweep_run.run_chunks(
                    ctx, [c], lambda _c, f, frames=frames: frames.append(f), devices=devs))
            other = sorted(str(k) for k, t in frames[0].dtypes.items() if t.kind == "f" and str(t) != dname)
            if other and metrics != "every":
                raise RuntimeError(f"{dname} sweep returned columns of another precision: {', '.join(other)}")
            if other and not any(n.startswith(f"{dname}, every metric") for n in b.notes.get("headline", [])):
                names = sorted({o.split("[")[0] for o in other})
                b.note("headline", f"{dname}, every metric: the sweep table's columns {', '.join(names)} (and their "
                       f"per-agent columns) are not {dname}; the table's other float columns are.")
            waves.append(dict(draw=d, rows=c["stop"] - c["start"], wall=wall, compile=comp))
    return waves


def run_seconds(waves: list) -> float:
    """Run time of ``waves`` (:func:`group_waves`): their walls less the compile time JAX reported in
    each (none in a warm draw; if a draw did compile, that is not run time, as in
    :class:`~jaxtvfc.analysis.bench_timing.KernelCall`). The headline rows and the paired rounds
    take their rates by this one rule."""
    return sum(w["wall"] - w["compile"] for w in waves)


def _headline_row(b: Bench, spec, ctx, g, K: int, ndev: int, dname: str, metrics: str) -> dict:
    """One row of the headline table: group ``g`` through the sweep path (draw 0 compiles; the
    rate is from the later draws of the headline group, else draw 0 minus its compile time)."""
    ndraw = min(b.P["draws"] if g.config.mode.value == HEADLINE_MODE else 1, spec.seeds)
    waves = group_waves(b, ctx, g, ndev, ndraw, dname, metrics)
    cold = [w for w in waves if w["draw"] == 0]
    warm = [w for w in waves if w["draw"] > 0]
    wall = run_seconds(warm or cold)
    n = sum(w["rows"] for w in (warm or cold))
    N, T = g.config.n_agents, g.config.n_steps
    return dict(dtype=dname, group=g.index, mode=g.config.mode.value, metrics=metrics, n_metrics=len(spec.metrics),
                devices=ndev, cores=1 if ndev == 1 else b.machine["cores"], N=N, B=K if K < g.size else g.size,
                n_steps=T, twin=twin_note(spec, g), compile_s=sum(w["compile"] for w in cold), wall_s=wall,
                agent_steps_per_s=n * N * T / wall, variants_per_s=n / wall,
                rate_from=(f"draw(s) {', '.join(str(d) for d in sorted({w['draw'] for w in warm}))}"
                           if warm else "draw 0 minus its compile time"))


@section("headline", "Headline: the shipped strength x gain sweep, through the sweep path", render=_render_headline)
def measure_headline(b: Bench) -> list:
    """Every structure group of the (scaled) shipped sweep with the study's ``metrics`` list, and
    the headline group with the paper's three metrics and with every metric, chunk by chunk
    through :func:`jaxtvfc.sweep.run.run_chunks`, full 6000-step runs."""
    import jax

    from jaxtvfc.resources import memory_budget
    from jaxtvfc.sweep import run as sweep_run

    rows = []
    n_local = jax.local_device_count()
    for dname in b.P["dtypes"]:
        with precision(dname):
            for metrics in ("paper", "study", "every"):
                modes = b.P["modes"] if metrics == "study" else (HEADLINE_MODE,)
                spec, pl = workload_plan(points=b.P["points"], modes=modes, metrics=metrics)
                K = sweep_run.choose_chunk_size(pl, memory_budget())
                ctx = sweep_run.SweepContext.build(spec, K, pl)
                if dname == b.P["dtypes"][0] and metrics == "study":
                    b.note("headline", f"Workload: `{SPEC}` ({spec.noise} noise, {spec.seeds} draws in the spec), "
                           f"axes {describe_axes(spec)} = {pl.n_variants:,} variants in {len(pl.groups)} "
                           f"structure group(s); chunk size {K} (what `jaxtvfc sweep` picks here). "
                           + ("Grid as shipped." if b.P["points"] is None else
                              f"The shipped grid has 8 x 8 points per mode, too few variants per chunk for a "
                              f"stable rate: the numeric axes run {b.P['points']} points over the same ranges."))
                for g in pl.groups:
                    pinned = metrics == "study" and g.config.mode.value == HEADLINE_MODE and n_local > 1
                    for ndev in (n_local, 1) if pinned else (n_local,):
                        r = _headline_row(b, spec, ctx, g, K, ndev, dname, metrics)
                        rows.append(r)
                        b.log(f"  {dname} group {g.index} ({r['mode']}, {metrics} metrics, {ndev} device(s)): "
                              f"{r['agent_steps_per_s']:.3g} agent-steps/s, compile {r['compile_s']:.1f} s")
    return rows


# --------------------------------------------------------------------------------------------
# Beside it: independent noise, agents, vector width, swarms, batch size (the sweep's kernel)


def _render_independent(b: Bench, rows: list) -> list:
    L = ["| dtype | N | B | n_steps | compile_s | agent_steps_per_s | reps | spread | draws alone | "
         "draws' share of the time (rounds) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        alone = f"{r['draws_alone']:.3g}" if r.get("draws_alone") else "-"
        share = (f"{100 * r['draws_share']:.0f} % ({', '.join(f'{100 * v:.0f}' for v in r['draws_share_rounds'])})"
                 if r.get("draws_share") is not None else "-")
        L.append(f"| {r['dtype']} | {r['N']} | {r['B']} | {r['n_steps']} | {r['compile_s']:.3g} | "
                 f"{r['agent_steps_per_s']:.3g} | {r['reps']} | {r['spread']:.3g} | {alone} | {share} |")
    if rows:
        L += ["", "Draws alone: the kernel's noise draws and nothing else (`bench_timing.NoiseCall`: the same keys, "
              "the same drawn channels, drawn a step ahead and carried as the kernel carries them, each normal "
              "summed so none is dead, sharded as the kernel's chunk), in agent-steps/s of the kernel they feed; "
              "timed in alternating rounds with the kernel. Share: per round, the draws' time / the kernel's "
              "(median, each round in brackets): the part of the kernel's time that the per-variant threefry "
              "stream, which the numbers require (`jaxtvfc.simulate`'s with each variant's key), takes by itself."]
    return L


@section("independent", "Independent noise (the sweep's `noise = \"independent\"`: one key per variant)",
         render=_render_independent,
         columns=("dtype", "N", "B", "n_steps", "compile_s", "agent_steps_per_s", "reps", "spread", "draws_alone",
                  "draws_share"))
def measure_independent(b: Bench) -> list:
    """The headline group with the spec's noise set to ``independent`` (per-variant keys
    ``draw_key(key(seed), draw, variant)``), at the chunk size ``jaxtvfc sweep`` picks
    for it (:func:`jaxtvfc.sweep.run.choose_chunk_size`); beside it, in alternating rounds, its
    draws alone (:class:`~jaxtvfc.analysis.bench_timing.NoiseCall`)."""
    from jaxtvfc.resources import memory_budget
    from jaxtvfc.sweep import run as sweep_run

    rows = []
    for dname in b.P["independent_dtypes"]:
        with precision(dname):
            spec, pl = workload_plan(points=b.P["points"], modes=(HEADLINE_MODE,), noise="independent")
            g = headline_group(pl)
            head = b.headline(dname)
            B = min(sweep_run.choose_chunk_size(pl, memory_budget()), g.size)
            guess = head["agent_steps_per_s"] / 3 if head else 1e6
            steps = steps_for(b.P, B * g.config.n_agents, guess)
            kernel = KernelCall(spec, g, B, steps, "independent")
            draws = NoiseCall(spec, g, B, steps, "independent")
            alternate([kernel, draws], b.P["reps"])
            shares = [d / k for d, k in zip(draws.walls, kernel.walls)]
            r = dict(dtype=dname, **kernel.row(), draws_alone=draws.row()["agent_steps_per_s"],
                     draws_share=float(np.median(shares)), draws_share_rounds=shares)
            rows.append(r)
            b.log(f"  independent {dname} B={B}: {r['agent_steps_per_s']:.3g} agent-steps/s; its draws alone "
                  f"{r['draws_alone']:.3g} ({100 * r['draws_share']:.0f} % of its time)")
    return rows


def _render_agents(b: Bench, rows: list) -> list:
    first = rows[0]["N"] if rows else 6
    L = [f"| dtype | N | B | n_steps | compile_s | agent_steps_per_s | vs N = {first} (rounds) | spread |",
         "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        pairs = r.get("vs_first_pairs") or []
        vs = (f"{r['vs_first']:.2f}x ({', '.join(f'{x:.2f}' for x in pairs)})" if r.get("vs_first") is not None
              else "-")
        L.append(f"| {r['dtype']} | {r['N']} | {r['B']} | {r['n_steps']} | {r['compile_s']:.3g} | "
                 f"{r['agent_steps_per_s']:.3g} | {vs} | {r.get('spread', 1.0):.2f} |")
    if rows:
        L += ["", f"Each N's kernel compiled first; then {rows[0].get('reps', 1)} round(s), each timing every N once "
              f"(the order reversed every other round). agent_steps_per_s: the fastest round; vs N = {first}: the "
              f"median of the rounds' ratios to N = {first} (each round's, in brackets, measured seconds apart); "
              "spread: the slowest round's time / the fastest's."]
    return L


@section("agents", "Agents: N in {6, 24, 96} (headline workload, common noise)", render=_render_agents)
def measure_agents(b: Bench) -> list:
    """The headline group (shipped grid) with ``scenario.n_agents`` set, common noise: every N
    compiled, then timed in alternating rounds (:func:`~jaxtvfc.analysis.bench_timing.alternate`),
    so that the per-agent-step ratio to the first N is measured side by side."""
    rows = []
    for dname in b.P["dtypes"]:
        with precision(dname):
            calls = []
            for N in b.P["agents"]:
                spec, pl = workload_plan(modes=(HEADLINE_MODE,), n_agents=N)
                g = headline_group(pl)
                head = b.headline(dname)
                guess = head["agent_steps_per_s"] if head else 1e6
                B = b.P["agents_B"]
                calls.append(KernelCall(spec, g, B, steps_for(b.P, B * N, guess), "common"))
                b.log(f"  N={N} {dname} B={B}: compiled in {calls[-1].compile_s:.1f} s")
            alternate(calls, b.P["reps"])
            for c in calls:
                r = dict(dtype=dname, **c.row())
                if c is not calls[0]:
                    pairs = paired_ratios(c, calls[0])
                    r.update(vs_first=float(np.median(pairs)), vs_first_pairs=pairs)
                rows.append(r)
                b.log(f"  N={c.N} {dname}: {r['agent_steps_per_s']:.3g} agent-steps/s"
                      + (f", {r['vs_first']:.2f}x N = {calls[0].N}" if "vs_first" in r else ""))
    return rows


_WIDTH_SCRIPT = r"""
import json, sys
import jax
if sys.argv[1] == "float64":
    jax.config.update("jax_enable_x64", True)
from jaxtvfc.analysis import bench
spec, pl = bench.workload_plan(points=128, modes=(bench.HEADLINE_MODE,))
g = bench.headline_group(pl)
r = bench.kernel_rate(spec, g, int(sys.argv[2]), int(sys.argv[3]), "common")
print(json.dumps(dict(compile_s=r["compile_s"], agent_steps_per_s=r["agent_steps_per_s"], digest=r["digest"])))
"""


def _width_run(b: Bench, dname: str, width: int, V: dict, base: list) -> Optional[dict]:
    """One fresh process of the headline kernel at SIMD width ``width``; None (and a note) on failure."""
    from jaxtvfc.resources import VECTOR_WIDTH_FLAG

    env = dict(os.environ, XLA_FLAGS=" ".join(base + [f"{VECTOR_WIDTH_FLAG}={width}"]))
    r = subprocess.run([sys.executable, "-c", _WIDTH_SCRIPT, dname, str(V["B"]), str(V["steps"])],
                       capture_output=True, text=True, timeout=600, env=env)
    if r.returncode != 0:
        b.note("vector_width", f"{dname} at {width} bits failed: {r.stderr.strip()[-300:]}")
        return None
    return json.loads(r.stdout.strip().splitlines()[-1])


@section("vector_width", "Vector width: the headline kernel with XLA's preferred SIMD width at 256 and 512 bits "
         "(fresh subprocesses side by side, the same chunk)",
         columns=("dtype", "width", "B", "n_steps", "compile_s", "agent_steps_per_s", "vs_256", "same_numbers"))
def measure_vector_width(b: Bench) -> list:
    """The evidence for :func:`jaxtvfc.resources.preferred_vector_width` on this machine: the
    headline group's kernel (one chunk, common noise) with ``--xla_cpu_prefer_vector_width`` at
    256 and 512 (everything else in ``XLA_FLAGS`` as the bench runs), alternated ``reps`` times;
    the rate is the best of the reps, and the summaries' digests must agree."""
    from jaxtvfc.resources import VECTOR_WIDTH_FLAG

    V = b.P.get("vector_width")
    if not V:
        b.note("vector_width", "Skipped in this preset.")
        return []
    base = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(VECTOR_WIDTH_FLAG)]
    rows = []
    for dname in b.P["dtypes"]:
        best: dict = {}
        for _ in range(V["reps"]):
            for width in (256, 512):
                d = _width_run(b, dname, width, V, base)
                if d and (width not in best or d["agent_steps_per_s"] > best[width]["agent_steps_per_s"]):
                    best[width] = d
        for width, d in sorted(best.items()):
            rows.append(dict(dtype=dname, width=width, B=V["B"], n_steps=V["steps"], compile_s=d["compile_s"],
                             agent_steps_per_s=d["agent_steps_per_s"],
                             vs_256=d["agent_steps_per_s"] / best[256]["agent_steps_per_s"] if 256 in best else None,
                             same_numbers=str(d["digest"] == best[256]["digest"]) if 256 in best else "-"))
            b.log(f"  {dname} {width} bits: {d['agent_steps_per_s']:.3g} agent-steps/s")
    return rows


@section("swarm", "Thousands of agents: N in {1,000, 3,000, 10,000} (headline workload, common noise, sparse graph)",
         columns=("dtype", "N", "E", "B", "n_steps", "compile_s", "agent_steps_per_s", "variants_per_s", "reps",
                  "spread"))
def measure_swarm(b: Bench) -> list:
    """The headline group with ``scenario.n_agents`` = 1,000 to 10,000 (the shipped ring with
    chords: 2-3 neighbours per agent), a small batch, few steps; variants/s counts complete
    6000-step runs at this rate (the kernel is a ``lax.scan``: the cost per step is constant).
    Every N compiles first, then the preset's rounds time each N once (the order reversed every
    other round): each rate is the fastest of its N's calls, which a slow phase of the machine
    lasting seconds no longer meets all at once."""
    rows = []
    for dname in b.P.get("swarm_dtypes", ()):
        with precision(dname):
            calls, groups = [], []
            for N in b.P["swarm"]:
                spec, pl = workload_plan(modes=(HEADLINE_MODE,), n_agents=N)
                g = headline_group(pl)
                calls.append(KernelCall(spec, g, b.P["swarm_B"], b.P["swarm_steps"], "common"))
                groups.append(g)
            alternate(calls, b.P["reps"])  # each N's timed calls interleaved with the others'
            for c, g in zip(calls, groups):
                r = dict(dtype=dname, E=g.config.n_edges, **c.row())
                r["variants_per_s"] = r["agent_steps_per_s"] / (c.N * g.config.n_steps)
                rows.append(r)
                b.log(f"  N={c.N} {dname} B={c.B}: {r['agent_steps_per_s']:.3g} agent-steps/s, "
                      f"{r['variants_per_s']:.3g} variants/s (compile {r['compile_s']:.1f} s)")
    return rows


SWARM_SCENARIO = "studies/base_sim.toml"
"""The swarm memory rows' scenario (relative to the shipped ``sweeps/``): the studies' base, a ring
with chords, its agent count overridden."""


def _swarm_memory_run(b: Bench, base: Path, N: int, every: int) -> Optional[dict]:
    """One fresh ``jaxtvfc run`` at ``N`` agents: its memory estimate and peak (None on failure)."""
    with tempfile.TemporaryDirectory(prefix="jaxtvfc-bench-") as tmp:
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "jaxtvfc", "run", str(base), f"scenario.n_agents={N}",
               "scenario.duration=1.0", "metrics.window=[0.2, 0.8]", "attack[0].t_start=0.3",
               "--record-every", str(every), "--no-plot", "--quiet", "--out", str(out)]
        t0 = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            b.note("swarm_memory", f"N = {N:,}, record_every = {every}: the run failed ({r.stderr.strip()[-300:]})")
            return None
        info = json.loads((out / "run_info.json").read_text())
    est = info["memory_estimate_bytes"] / 2**20
    peak = (info.get("peak_rss_bytes") or float("nan")) / 2**20
    return dict(N=N, record_every=every, columns=4 + N * 13 if every else 0, estimate_mib=est,
                peak_mib=peak, estimate_over_peak=est / peak, wall_s=wall)


@section("swarm_memory", "Thousands of agents: the memory estimate against the measured peak "
         "(fresh `jaxtvfc run` processes, 100 steps, ring with chords)",
         columns=("N", "record_every", "columns", "estimate_mib", "peak_mib", "estimate_over_peak", "wall_s"))
def measure_swarm_memory(b: Bench) -> list:
    """Peak RSS of ``jaxtvfc run`` (summary only, and recording every step into
    ``timeseries.parquet``) at each N of the preset's ``swarm_memory``, beside the estimate the
    command checked before it ran; both from its ``run_info.json`` (``memory_estimate_bytes``:
    :func:`jaxtvfc.resources.check_run`; ``peak_rss_bytes``: the child's own ``VmHWM``, which a
    parent's ``wait4`` cannot give: a child started by ``vfork`` + ``exec`` reports its parent's
    peak there)."""
    from jaxtvfc import io

    rows = []
    base = io.sweeps_dir() / SWARM_SCENARIO
    for N in b.P.get("swarm_memory", ()):
        for every in (0, 1):
            r = _swarm_memory_run(b, base, N, every)
            if r is not None:
                rows.append(r)
                b.log(f"  N={N:,} record_every={every}: peak {r['peak_mib']:.0f} MiB, estimate "
                      f"{r['estimate_mib']:.0f} MiB ({r['estimate_over_peak']:.2f}x)")
    return rows


@functools.lru_cache(maxsize=2)
def _memory_basis(x64: Optional[bool] = None):
    """(Config, one variant's Params, its bytes) of the headline group, per precision (cached)."""
    del x64  # the cache key: the plan's dtype follows the precision
    _, pl = workload_plan(modes=(HEADLINE_MODE,))
    g = headline_group(pl)
    one = g.params._replace(**{n: getattr(g.params, n)[0] for n in g.varying})
    return g.config, one, sum(int(np.asarray(x).nbytes) for x in one)


def plan_batch_sizes(preset: str, machine: dict, max_batch: Optional[int] = None) -> tuple[tuple, list]:
    """The batch sizes of the batch-size scan, checked against the memory of the device.

    Sizes are :data:`BATCH_SIZES` below the cap plus the cap; the cap is ``max_batch`` or the
    preset's default for the machine (:data:`MAX_BATCH`: 1e6 with an accelerator). The memory of
    each size (:func:`jaxtvfc.resources.estimate_memory` of the headline group at that batch, plus
    its batched Params) is compared with the default device's memory (an accelerator's
    ``bytes_limit``, else :func:`jaxtvfc.resources.machine_memory`).

    Returns:
        ``(sizes that fit, notes)``.

    Raises:
        ResourceError: on ``--max-batch`` when it is below 1 or when the size asked for does
            not fit.
    """
    import jax

    from jaxtvfc import resources

    if max_batch is not None and int(max_batch) < 1:
        raise resources.ResourceError("--max-batch", f"must be >= 1, got {max_batch}")
    kind = "accelerator" if machine["accelerator"] else "cpu"
    cap = int(max_batch) if max_batch is not None else MAX_BATCH[preset][kind]
    sizes = [s for s in PRESETS[preset].get("batch_sizes", BATCH_SIZES) if s < cap] + [cap]
    cfg, one, per_params = _memory_basis(bool(jax.config.read("jax_enable_x64")))
    dev = machine["devices"][0]
    budget = dev["memory"] if dev["platform"] != "cpu" and dev["memory"] else resources.machine_memory()
    where = (f"of {dev['platform']} ({dev['kind']})" if dev["platform"] != "cpu" and dev["memory"]
             else "available on this machine")
    fit, notes = [], []
    for B in sizes:
        est = resources.estimate_memory(cfg, one, record_every=0, batch=B)
        need = est.total + 2 * B * per_params  # the batched Params on the host and on the device
        if budget is None or need <= budget:
            fit.append(B)
            continue
        msg = (f"B = {B:,} needs about {resources.format_size(need)} (scan carry {resources.format_size(est.carry)}, "
               f"batched Params {resources.format_size(2 * B * per_params)}, working set "
               f"{resources.format_size(est.baseline)}), more than the {resources.format_size(budget)} {where}")
        if max_batch is not None and B == cap:
            raise resources.ResourceError("--max-batch", f"{msg}; use a smaller --max-batch")
        notes.append(f"Skipped: {msg}.")
    return tuple(fit), notes


@section("batch", "Batch size (headline workload, common noise, one chunk of B variants)",
         columns=("dtype", "N", "B", "n_steps", "compile_s", "agent_steps_per_s", "reps", "spread"))
def measure_batch(b: Bench) -> list:
    """The headline group at the batch sizes of :func:`plan_batch_sizes` (one chunk each)."""
    from jaxtvfc.sweep.run import MAX_CHUNK

    rows = []
    for dname in b.P["batch_dtypes"]:
        with precision(dname):
            spec, pl = workload_plan(modes=(HEADLINE_MODE,))
            g = headline_group(pl)
            head = b.headline(dname)
            guess = head["agent_steps_per_s"] if head else 1e6
            for B in b.batch_sizes:
                r = dict(dtype=dname, **kernel_rate(spec, g, B, steps_for(b.P, B * g.config.n_agents, guess),
                                                    "common", b.P["reps"]))
                rows.append(r)
                b.log(f"  B={B} {dname}: {r['agent_steps_per_s']:.3g} agent-steps/s")
        mine = [r for r in rows if r["dtype"] == dname]
        head = b.headline(dname)
        if mine and head:
            best = max(mine, key=lambda r: r["agent_steps_per_s"])
            b.note("batch", f"{dname}: the best rate, {best['agent_steps_per_s']:.3g} at B = {best['B']:,}, is "
                   f"{best['agent_steps_per_s'] / head['agent_steps_per_s']:.2f}x the headline's "
                   f"({head['agent_steps_per_s']:.3g} with chunks of {head['B']:,}; `jaxtvfc sweep` caps "
                   f"chunks at {MAX_CHUNK:,}, or fewer to fit its memory budget).")
    return rows
